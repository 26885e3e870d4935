"""Running an acquisition protocol through the daemon on the twin, one recording per set.

Each set runs the real daemon tick (supervisor, bang-bang valve control, the drivers on the
mock buses) in lock-step with the twin: every tick gets the schedule's set-points as a
PRESSURE input, mocap frames reach the daemon as they are delivered (stamped on arrival,
like MOCAP datagrams, so the camera latency is left for the data-set builder to find), and
the daemon's recorder format stores both streams. A set is written to ``set-NN.partial`` and
renamed to ``set-NN`` when complete, so an interrupted run resumes at the first missing set.
Domain randomisation draws the twin's parameters per set.

On a real tail (`record_set_live`) the same daemon runs in-process on the configured
hardware, on its wall-clock deadline loop with its UDP server (the mocap host sends MOCAP
datagrams to it), and a feeder thread hands it the schedule's set-points tick by tick; each
set ends with the daemon's own stop (valves shut), so the next starts from a fresh daemon.
"""

from __future__ import annotations

import asyncio
import dataclasses
import shutil
import threading
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from tailctl.config import Config
from tailctl.control.safety import Command
from tailctl.daemon import Daemon, LockStep, Runtime, TickRecord, recording_header
from tailctl.hal.rig import open_hardware
from tailctl.learn.protocol import Schedule
from tailctl.sim.continuum_params import ContinuumParams
from tailctl.sim.plant import PlantParams, nominal, per_set, seeded
from tailctl.telemetry.recorder import Recorder, is_recording

Progress = Callable[[int, int], None]


def set_dir(out: Path, index: int) -> Path:
    return out / f"set-{index:02d}"


def completed_sets(out: Path, n_sets: int) -> list[int]:
    return [i for i in range(n_sets) if is_recording(set_dir(out, i))]


def twin_params(
    randomise: bool,
    seed: int,
    index: int,
    tail: int | None = None,
    overrides: dict[str, float | tuple[float, ...]] | None = None,
    plant: str = "chain",
) -> PlantParams:
    """The twin of set ``index``: a fresh random tail per set, or with ``tail`` one random
    tail for every set (a held-out tail, as one lab records its one tail), then
    ``overrides`` (fields of the family's parameters, e.g. a high ``hysteresis_scale``).
    ``plant`` picks the family (`tailctl.sim.plant`: chain or continuum)."""
    if tail is not None:
        params = seeded(plant, tail)
    elif randomise:
        params = per_set(plant, np.random.default_rng([seed, index, 99]))
    else:
        params = nominal(plant)
    return dataclasses.replace(params, **(overrides or {}))


def record_set_sim(
    cfg: Config,
    schedule: Schedule,
    out: Path,
    params: PlantParams,
    seed: int,
    progress: Progress | None = None,
) -> Path:
    """Record one set on the twin (either plant family) into ``out/set-NN`` (atomically,
    via ``.partial``)."""
    final, partial = _partial(out, schedule.set_index)
    header = {
        "source": "twin",
        "protocol": schedule.protocol,
        "set_index": schedule.set_index,
        "protocol_seed": schedule.seed,
        "twin_seed": seed,
        # The twin's camera latency, declared as a mocap SDK reports it.
        "mocap_latency_s": params.mocap_latency_s,
        "twin_params": dataclasses.asdict(params),
    }
    if isinstance(params, ContinuumParams):
        header["plant"] = "continuum"
    from tailctl.sim.rig import SimRig  # the sim extra: only the twin needs it

    with SimRig(cfg, params=params, seed=seed) as rig:
        recorder = _set_recorder(cfg, partial, header)

        def on_tick(r: TickRecord) -> None:
            recorder.tick_row(
                r.t, r.tick, r.kpa, r.setpoints, r.valves, r.target, int(r.state), r.mocap
            )

        daemon = Daemon(rig.cfg, rig.hardware, on_tick=on_tick)
        twin = rig.twin

        def on_mocap(_t_capture: float, y: float, z: float) -> None:
            arrival = twin.time
            daemon.inputs.put_mocap((y, z), arrival)
            recorder.mocap_row(arrival, (y, z))

        twin.on_mocap(on_mocap)
        steps = LockStep(daemon, twin.step, t0=twin.time)
        daemon.inputs.put_command(Command.RESUME, steps.now)
        n = schedule.ticks
        every = max(1, n // 20)
        for i in range(n):
            daemon.inputs.put_pressure(schedule.setpoints[i], steps.now)
            steps.tick()
            if progress is not None and (i + 1) % every == 0:
                progress(i + 1, n)
        recorder.close()
        if recorder.error is not None:
            raise OSError(f"{partial}: recording failed: {recorder.error}")
    partial.rename(final)
    return final


def _set_recorder(cfg: Config, partial: Path, header: Mapping[str, Any]) -> Recorder:
    """One set's recorder, in the recorder's configured chunks and format."""
    return Recorder(
        partial,
        header=header,
        chunk_s=cfg.recorder.chunk_s,
        rate_hz=cfg.control.rate_hz,
        format=cfg.recorder.format,
    )


def _partial(out: Path, index: int) -> tuple[Path, Path]:
    final = set_dir(out, index)
    partial = final.with_name(final.name + ".partial")
    if partial.exists():
        shutil.rmtree(partial)
    return final, partial


def record_set_live(
    cfg: Config,
    schedule: Schedule,
    out: Path,
    mocap_latency_s: float | None = None,
    progress: Progress | None = None,
) -> Path:
    """Record one set on the configured hardware through a daemon running in this process."""
    final, partial = _partial(out, schedule.set_index)
    header = {
        **recording_header(cfg),
        "source": cfg.hardware.backend,
        "protocol": schedule.protocol,
        "set_index": schedule.set_index,
        "protocol_seed": schedule.seed,
    }
    if mocap_latency_s is not None:
        header["mocap_latency_s"] = mocap_latency_s
    recorder = _set_recorder(cfg, partial, header)
    hardware = open_hardware(cfg)
    try:
        runtime = Runtime(cfg, hardware, recorder=recorder)
        inputs = runtime.daemon.inputs
        feeder = threading.Thread(
            target=_feed, name="protocol", args=(runtime, schedule, progress), daemon=True
        )

        async def main() -> int:
            feeder.start()
            return await runtime.run()

        code = asyncio.run(main())
        feeder.join()
        if code != 0:
            raise OSError(f"{partial}: the daemon stopped with a fault ({runtime.exit_reason})")
        if inputs.stop != "set complete":
            raise OSError(f"{partial}: recording interrupted ({inputs.stop})")
    finally:
        recorder.close()
        hardware.close()
    if recorder.error is not None:
        raise OSError(f"{partial}: recording failed: {recorder.error}")
    partial.rename(final)
    return final


def feed_ticks(runtime: Runtime, ticks: int, put: Callable[[int, float], None], done: str) -> None:
    """Resume the daemon, then ``put(i, now)`` one row a tick on absolute deadlines, then
    stop it with ``done``; a stop from elsewhere (SIGINT, a fault) ends the feed early."""
    daemon, inputs = runtime.daemon, runtime.daemon.inputs
    while daemon.ticks == 0 and inputs.stop is None:
        time.sleep(daemon.period / 4)
    inputs.put_command(Command.RESUME, time.monotonic())
    deadline = time.monotonic()
    for i in range(ticks):
        if inputs.stop is not None:  # leave the run incomplete
            return
        put(i, time.monotonic())
        deadline += daemon.period
        time.sleep(max(0.0, deadline - time.monotonic()))
    inputs.request_stop(done)


def _feed(runtime: Runtime, schedule: Schedule, progress: Progress | None) -> None:
    """The schedule's set-points, one per tick."""
    inputs, n = runtime.daemon.inputs, schedule.ticks
    every = max(1, n // 20)

    def put(i: int, now: float) -> None:
        inputs.put_pressure(schedule.setpoints[i], now)
        if progress is not None and (i + 1) % every == 0:
            progress(i + 1, n)

    feed_ticks(runtime, n, put, "set complete")
