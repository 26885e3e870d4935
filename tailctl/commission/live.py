"""The verification on the hardware: the daemon tracks each path, scored from the camera.

As `tailctl run` would: the daemon in this process on the configured hardware with the new
models (`pipeline_or_reason`, ``ppc.models_dir`` set), its UDP server taking the mocap
host's MOCAP datagrams; a feeder thread hands it TARGET chunks on absolute deadlines as a
client streaming the path would (`evaluate.CHUNK` rows ahead), and every tick's target and
last camera frame are kept. Without the camera the daemon is told to follow its estimate
(``ppc.feedback: estimate``) while the camera keeps scoring. One daemon start per path, so
each path starts cold as in ``eval --sim``; each ends with the daemon's own stop (valves
shut), and SIGINT/SIGTERM stop it the same way.
"""

from __future__ import annotations

import asyncio
import dataclasses
import threading
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np

from tailctl.config import Config
from tailctl.control.safety import State
from tailctl.daemon import Runtime, TickRecord
from tailctl.hal.rig import open_hardware
from tailctl.learn.acquire import feed_ticks
from tailctl.ppc.pipeline import pipeline_or_reason

if TYPE_CHECKING:
    from tailctl.evaluation.evaluate import Case, Run


class VerifyError(RuntimeError):
    """A path the daemon could not track to its end (a fault, a stop, no camera)."""


def _feed(runtime: Runtime, targets: np.ndarray, chunk: int) -> None:
    """Each tick a TARGET chunk of the next ``chunk`` targets, as a streaming client sends."""
    inputs = runtime.daemon.inputs
    padded = np.concatenate((targets, np.repeat(targets[-1:], chunk, axis=0)))

    def put(i: int, now: float) -> None:
        inputs.put_targets(padded[i : i + chunk], now, seq=i)

    feed_ticks(runtime, len(targets), put, "path complete")


def track(cfg: Config, case: Case, feedback: str) -> Run:
    """One path on the hardware; achieved = the camera's last frame at each tick."""
    from tailctl.evaluation import evaluate

    setting = "mocap" if feedback == "mocap" else "estimate"
    cfg = dataclasses.replace(cfg, ppc=dataclasses.replace(cfg.ppc, feedback=setting))
    pipeline, why_not = pipeline_or_reason(cfg)
    if pipeline is None:
        raise VerifyError(f"verify: the new models do not load: {why_not}")
    plan = evaluate.plan(case)
    seen: list[tuple[float, float]] = []
    hardware = open_hardware(cfg)
    try:
        runtime = Runtime(cfg, hardware, pipeline=pipeline)
        inner = runtime.daemon.on_tick

        def on_tick(record: TickRecord) -> None:
            if inner is not None:
                inner(record)
            if record.state is State.RUN and len(seen) < len(plan.targets):
                seen.append(record.mocap)

        runtime.daemon.on_tick = on_tick
        feeder = threading.Thread(
            target=_feed, args=(runtime, plan.targets, evaluate.CHUNK), daemon=True
        )

        async def main() -> int:
            feeder.start()
            return await runtime.run()

        code = asyncio.run(main())
        feeder.join()
    finally:
        hardware.close()
    stop = runtime.daemon.inputs.stop
    if code != 0 or stop != "path complete":
        raise VerifyError(f"verify: {case.shape} not tracked to its end ({stop or code})")
    achieved = np.array(seen[: len(plan.targets)], dtype=float)
    if len(achieved) < len(plan.targets) or np.isnan(achieved[plan.scored]).any():
        raise VerifyError(f"verify: {case.shape}: the camera lost the tip during the path")
    return evaluate.Run(
        "closed_loop",
        case,
        cfg.ppc.mode,
        "ik",
        plan.targets[plan.scored],
        achieved[plan.scored],
        feedback,
        "hardware",
    )


def runs_live(
    cfg: Config, cases: list[tuple[str, Case]], done: Callable[[float], None]
) -> list[Run]:
    """Every (feedback, case) on the hardware, in order."""
    out = []
    for i, (feedback, case) in enumerate(cases):
        out.append(track(cfg, case, feedback))
        done((i + 1) / len(cases))
    return out
