"""Deadline-loop lateness with the PPC on: the daemon's tick thread following TARGET input.

``.venv/bin/python tests/bench/ppc_loop.py --models models --seconds 20`` runs the real
`DeadlineLoop` at 50 Hz on the twin (wall-clock, mock buses, real drivers) with the PPC
pipeline in TARGET mode, a feeder thread putting a 16-sample chunk of a circle into the
daemon's input slot every tick (the slot the UDP server fills), and prints one JSON object:
tick lateness p50/p99/max (µs), overruns, and the PPC's own time per tick (step + FK
estimate, µs). `tailctl bench loop --input target` runs the loop with TARGET input over
UDP on mock buses, without the twin and without the PPC's own timing.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from tailctl.config import load, with_backend
from tailctl.control.safety import Command
from tailctl.daemon import SWITCH_INTERVAL_S, Daemon, DeadlineLoop
from tailctl.ppc import trajectories
from tailctl.ppc.models import SHIPPED_MODELS
from tailctl.ppc.pipeline import Pipeline, open_pipeline
from tailctl.sim import SimRig, WallClockRunner


class TimedPipeline:
    """The pipeline, with the time each call takes on the tick thread recorded."""

    def __init__(self, pipeline: Pipeline) -> None:
        self.pipeline = pipeline
        self.ns: list[int] = []

    @property
    def lookahead(self) -> int:
        return self.pipeline.lookahead

    def step(self, tick: int, target: np.ndarray, ahead: np.ndarray) -> Any:
        t0 = time.perf_counter_ns()
        out = self.pipeline.step(tick, target, ahead)
        self.ns.append(time.perf_counter_ns() - t0)
        return out

    def estimate(self, kpa: np.ndarray) -> np.ndarray:
        t0 = time.perf_counter_ns()
        out = self.pipeline.estimate(kpa)
        self.ns[-1:] = [self.ns[-1] + time.perf_counter_ns() - t0] if self.ns else []
        return out

    def observe(self, tick: int, estimate: np.ndarray, mocap: Any) -> None:
        t0 = time.perf_counter_ns()
        self.pipeline.observe(tick, estimate, mocap)
        self.ns[-1:] = [self.ns[-1] + time.perf_counter_ns() - t0] if self.ns else []

    @property
    def feedback_source(self) -> str:
        return self.pipeline.feedback_source

    def reset(self) -> None:
        self.pipeline.reset()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--models", type=Path, default=SHIPPED_MODELS)
    ap.add_argument("--mode", default="ppc")
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument(
        "--frozen-twin",
        action="store_true",
        help="do not run the twin's wall-clock thread (isolates its GIL share)",
    )
    args = ap.parse_args()
    cfg = with_backend(load(None), "mock")
    pipeline = TimedPipeline(
        open_pipeline(args.models, args.mode, cfg.limits.min_kpa, cfg.limits.max_kpa)
    )
    path = trajectories.circle(repeat=1 + round(args.seconds / 5))
    stop = threading.Event()
    with SimRig(cfg) as rig:
        daemon = Daemon(rig.cfg, rig.hardware, pipeline=pipeline)
        loop = DeadlineLoop(daemon)

        def feed() -> None:
            i = 0
            daemon.inputs.put_command(Command.RESUME, time.monotonic())
            while not stop.wait(daemon.period):
                daemon.inputs.put_targets(
                    path[i % len(path) : i % len(path) + 16], time.monotonic(), seq=i
                )
                i += 1

        feeder = threading.Thread(target=feed, daemon=True)
        sys.setswitchinterval(SWITCH_INTERVAL_S)  # as the daemon's Runtime does
        runner = WallClockRunner(rig.twin)
        if not args.frozen_twin:
            runner.start()
        try:
            loop.start()
            feeder.start()
            time.sleep(args.seconds)
            stop.set()
            feeder.join()
            daemon.inputs.request_stop("bench done")
            loop.join()
        finally:
            if runner.running:
                runner.stop()
    lat = daemon.loop.lateness_us()
    ppc = np.asarray(pipeline.ns[10:], dtype=float) / 1e3
    print(
        json.dumps(
            {
                "rate_hz": cfg.control.rate_hz,
                "seconds": args.seconds,
                "ticks": daemon.ticks,
                "mode": args.mode,
                "sched": loop.sched,
                "twin_running": not args.frozen_twin,
                "lateness_p50_us": round(lat["p50"], 1),
                "lateness_p99_us": round(lat["p99"], 1),
                "lateness_max_us": round(lat["max"], 1),
                "overruns": daemon.loop.overruns,
                "ppc_ticks": int(ppc.size),
                "ppc_tick_median_us": round(float(np.median(ppc)), 1) if ppc.size else None,
                "ppc_tick_p99_us": round(float(np.percentile(ppc, 99)), 1) if ppc.size else None,
            }
        )
    )


if __name__ == "__main__":
    main()
