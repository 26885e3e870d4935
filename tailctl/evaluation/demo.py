"""The main-job demonstration: the daemon on the twin, driven over UDP like the quadruped would.

In one process: the twin paced by the wall clock behind the mock buses, the real daemon
(`tailctl.daemon.Runtime`: UDP server, deadline loop, PPC) on a loopback port, and a client
thread that streams TARGET chunks at 50 Hz — a circle, then a hexagon, then a square — with
`tailctl.net.client.TailClient`, exactly as a remote sender would. The daemon's tick records
are paired with the twin's true tip (read under the runner's lock), so the table shows how
well the tail tracked, and how close the FK estimate in telemetry came to the truth.
"""

from __future__ import annotations

import asyncio
import dataclasses
import socket
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tailctl.config import Config, with_backend
from tailctl.evaluation import evaluate, scoring
from tailctl.ppc.feedback import SOURCES
from tailctl.ppc.pipeline import feedback_from_config, open_pipeline

SHAPES = ("circle", "hexagon", "square")


@dataclass
class Sample:
    tick: int
    target: tuple[float, float]
    tip: np.ndarray
    estimate: tuple[float, float]
    feedback: str


@dataclass(frozen=True)
class ShapeResult:
    run: evaluate.Run
    estimate_rmse_mm: tuple[float, float]  # FK estimate vs true tip over the scored part
    telemetry_frames: int


@dataclass(frozen=True)
class LoopFigures:
    """How the deadline loop kept time while the twin, the client and the daemon shared the
    process: a tick that overran shows here, not only in a log line."""

    ticks: int
    overruns: int
    skipped: int
    lateness_us: dict[str, float]

    def line(self) -> str:
        late = self.lateness_us
        return (
            f"deadline loop: {self.ticks} ticks, {self.overruns} overruns "
            f"({self.skipped} ticks skipped), start lateness p50 / p99 / max "
            f"{late['p50']:.0f} / {late['p99']:.0f} / {late['max']:.0f} µs"
        )


@dataclass(frozen=True)
class DemoResult:
    shapes: list[ShapeResult]
    loop: LoopFigures


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def demo_config(cfg: Config, port: int | None) -> Config:
    """Mock buses, loopback only, no telemetry list (the client subscribes), quiet logs."""
    cfg = with_backend(cfg, "mock")
    net = dataclasses.replace(
        cfg.net, bind="127.0.0.1", port=port or _free_port(), allow=("127.0.0.1",), telemetry=()
    )
    return dataclasses.replace(
        cfg, net=net, logging=dataclasses.replace(cfg.logging, level="warning")
    )


def _stream_shapes(
    cfg: Config,
    plans: list[evaluate.Plan],
    marks: list[tuple[int, int]],
    count: Callable[[], int],
    frames: list[int],
    stop: Callable[[str], None],
    errors: list[BaseException],
) -> None:
    """Client thread: RESUME, then every plan at the tick rate, one chunk per tick."""
    from tailctl.net.client import TailClient
    from tailctl.net.pacing import paced
    from tailctl.net.protocol import Command

    try:
        with TailClient("127.0.0.1", cfg.net.port, timeout=0.2) as client:
            for _ in range(50):  # the server needs a moment to bind
                try:
                    client.status()
                    break
                except TimeoutError:
                    continue
            client.subscribe(timeout=1.0)
            client.command(Command.RESUME)
            for p in plans:
                padded = np.concatenate(
                    (p.targets, np.repeat(p.targets[-1:], evaluate.CHUNK, axis=0))
                )
                first = count()
                for i, _ in enumerate(paced(cfg.control.rate_hz, len(p.targets))):
                    client.targets(padded[i : i + evaluate.CHUNK])
                    while client.telemetry(timeout=0.001) is not None:
                        frames[0] += 1
                marks.append((first, count()))
    except BaseException as exc:  # reported by the main thread after the daemon stopped
        errors.append(exc)
    finally:
        stop("demo finished")


def run(
    cfg: Config,
    models_dir: Path,
    mode: str = "ppc",
    speed_mm_s: float = 75.0,
    loops: int = 2,
    port: int | None = None,
    shapes: tuple[str, ...] = SHAPES,
    mocap: bool = False,
    plant: str = "chain",
) -> DemoResult:
    """Run the daemon on the twin, stream the shapes over UDP, score each one.

    The task-space feedback is the config's (``ppc.feedback``); with ``mocap`` the twin's
    camera sends its frames to the daemon as MOCAP datagrams, as a lab's mocap host would.
    ``plant`` is the twin's family (`tailctl.sim.plant`), its nominal tail.
    """
    from tailctl.control.safety import State
    from tailctl.daemon import Runtime, TickRecord
    from tailctl.net.client import TailClient
    from tailctl.sim import SimRig, WallClockRunner
    from tailctl.sim.mocap import mocap_datagrams
    from tailctl.sim.plant import nominal
    from tailctl.telemetry import logs

    cfg = demo_config(cfg, port)
    logs.configure(cfg.logging.level, "console")
    pipeline = open_pipeline(
        models_dir,
        mode,
        cfg.limits.min_kpa,
        cfg.limits.max_kpa,
        ahead_ticks=cfg.ppc.ahead_ticks,
        feedback=feedback_from_config(cfg),
    )
    camera = TailClient("127.0.0.1", cfg.net.port) if mocap else None
    cases = [evaluate.Case(shape, speed_mm_s, loops) for shape in shapes]
    plans = [evaluate.plan(c) for c in cases]
    samples: list[Sample] = []
    marks: list[tuple[int, int]] = []
    frames = [0]
    errors: list[BaseException] = []
    with SimRig(cfg, params=nominal(plant)) as rig:
        runner = WallClockRunner(rig.twin)
        runtime = Runtime(rig.cfg, rig.hardware, pipeline=pipeline, viz_default=True)
        publish = runtime.daemon.on_tick
        assert publish is not None

        def on_tick(record: TickRecord) -> None:
            publish(record)
            if record.mode == "target" and record.state is State.RUN:
                # The runner's snapshot, not the twin under its lock: the tick must not wait
                # out a burst of the twin's physics (up to a few ms on a busy machine).
                samples.append(
                    Sample(
                        record.tick, record.target, runner.tip_mm, record.estimate, record.feedback
                    )
                )

        runtime.daemon.on_tick = on_tick
        client = threading.Thread(
            target=_stream_shapes,
            name="demo-client",
            args=(
                rig.cfg,
                plans,
                marks,
                lambda: len(samples),
                frames,
                runtime.daemon.inputs.request_stop,
                errors,
            ),
            daemon=True,
        )
        if camera is not None:
            rig.twin.on_mocap(mocap_datagrams(camera))
        rig.twin.step(rig.twin.dt)  # compile the twin's kernels before the clock starts
        runner.start()
        client.start()
        try:
            code = asyncio.run(runtime.run())
        finally:
            runner.stop()
            client.join(timeout=5.0)
            if camera is not None:
                camera.close()
    if errors:
        raise RuntimeError(f"demo client failed: {errors[0]}") from errors[0]
    if code != 0:
        raise RuntimeError(f"the daemon stopped with exit code {code}: {runtime.exit_reason}")
    stats = runtime.daemon.loop
    loop = LoopFigures(runtime.daemon.ticks, stats.overruns, stats.skipped, stats.lateness_us())
    scored = [
        _score(case, p, samples[a:b], frames[0] // len(cases), mode)
        for case, p, (a, b) in zip(cases, plans, marks, strict=True)
    ]
    return DemoResult(scored, loop)


def _score(
    case: evaluate.Case, p: evaluate.Plan, got: list[Sample], frames: int, mode: str
) -> ShapeResult:
    """The scored part: the last loops of the shape, from the daemon's own targets."""
    n = p.scored.stop - p.scored.start
    part = got[-n:] if len(got) >= n else got
    target = np.array([s.target for s in part])
    tip = np.array([s.tip for s in part])
    est = np.array([s.estimate for s in part])
    # What was in effect for most of the scored part (mocap can start late or drop out).
    used = max(SOURCES, key=[s.feedback for s in part].count)
    ik = "ikp" if mode == "ppc-ikp" else "ik"
    run = evaluate.Run("udp_demo", case, mode, ik, target, tip, feedback=used)
    return ShapeResult(run, scoring.rmse_yz(tip, est), frames)


def table(results: list[ShapeResult]) -> str:
    lines = [
        "| shape | mm/s | mode | feedback | RMSE Y mm | RMSE Z mm | nRMSE % | estimate vs tip mm |",
        "|---|---:|---|---|---:|---:|---:|---|",
    ]
    for r in results:
        row = r.run.row()
        ey, ez = r.estimate_rmse_mm
        lines.append(
            f"| {row['shape']} | {row['speed_mm_s']:g} | {row['mode']} | {row['feedback']} | "
            f"{row['rmse_y_mm']:.2f} | {row['rmse_z_mm']:.2f} | {row['nrmse_pct']:.2f} |"
            f" ({ey:.1f}, {ez:.1f}) |"
        )
    return "\n".join(lines)
