"""The safety pre-check: the HIL checks that need no operator, and the camera's frame.

In the order a careful person would run them: the camera is there (nothing moves), the
buses answer (`tailctl check bus`), the camera's frame agrees with the tail's (`camera`, from
one inflation step per channel: the first thing that moves), no chamber leaks beyond the
threshold (`tailctl check leak`), every channel steps within t90 and overshoot
(`tailctl check step`). These are the functions behind the verbs, on the bench the
commissioning runs on: the hardware, or in ``--sim`` the tail being commissioned behind the
mock buses (``check --sim`` runs the chain's default twin only). A failed bus, camera or step
check stops the commissioning; a leak is reported in the report and the daemon's control
compensates it, as it will in service.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from tailctl.checks import bus, leak, step
from tailctl.checks.bench import Bench, CheckAbort, run_pressure
from tailctl.checks.report import CheckResult, save
from tailctl.commission import camera
from tailctl.commission.workdir import CommissionError
from tailctl.config import N_CHANNELS, Config, fingerprint
from tailctl.hal.rig import BusSet, Hardware, mock_bus_set, mock_buses, real_bus_set

#: The probe: from every chamber at ambient, one channel to PROBE_KPA, held PROBE_S.
PROBE_KPA = 150.0
PROBE_S = 2.0
#: The camera's frames averaged for one tip position, s.
SETTLED_S = 0.5
#: How long the camera is listened to before anything moves, s.
LISTEN_S = 2.0


class Rig(Bench):
    """A bench whose buses are opened afresh for each check: a check's `Hardware` closes
    them when it ends, and the commissioning runs several checks in one process."""

    def __init__(self, cfg: Config, buses: Callable[[], BusSet]) -> None:
        self.buses = buses
        super().__init__(cfg, buses())

    def open(self) -> Hardware:
        self.bus_set = self.buses()
        return super().open()


def live_bench(cfg: Config) -> Rig:
    """The configured rig: the real buses, or emulated chips with no tail (``--mock``)."""
    if cfg.hardware.backend == "mock":
        return Rig(cfg, lambda: mock_bus_set(mock_buses(cfg)))
    return Rig(cfg, lambda: real_bus_set(cfg))


class SimBench(Rig):
    """The commissioned tail (either family) behind the mock buses, its camera's frames in
    ``frames`` seen through the ``--sim-camera`` transform (``off``: no frames)."""

    sim = True

    def __init__(self, cfg: Config, params: Any, seed: int, sim_camera: str) -> None:
        from tailctl.sim.rig import SimRig  # the sim extra

        self.rig = SimRig(cfg, params=params, seed=seed)
        self.frames = camera.Frames()
        transform = camera.SIM_CAMERAS[sim_camera]
        if transform is not None:
            twin = self.rig.twin

            def seen(_t: float, y: float, z: float) -> None:
                self.frames.add(twin.time, *(transform @ np.array([y, z])))

            twin.on_mocap(seen)
        super().__init__(self.rig.cfg, self._reopened)

    def _reopened(self) -> BusSet:
        """The plant's own mock buses, open again (the plant stays wired to them)."""
        buses = self.rig.buses
        for line in (buses.i2c, *buses.spi):
            line.closed = False
        return mock_bus_set(buses)

    def now(self) -> float:
        return self.rig.twin.time

    def advance(self, seconds: float) -> None:
        self.rig.twin.step(seconds)

    def close(self) -> None:
        self._reopened()  # the rig's own drivers write "all valves off" on them
        self.rig.close()


def probe(bench: Bench, frames: camera.Frames) -> dict[str, np.ndarray]:
    """One inflation step per channel from ambient: the pressure traces and the tip
    displacement the camera saw (rows Y, Z mm)."""
    cfg = bench.cfg
    ambient = np.full(N_CHANNELS, cfg.sensors.ambient_kpa)
    moved = np.zeros((N_CHANNELS, 2))
    traces = []
    with bench.open() as hw:
        for k in range(N_CHANNELS):
            run_pressure(bench, hw, ambient, PROBE_S)
            before = frames.mean_since(bench.now() - SETTLED_S)
            target = ambient.copy()
            target[k] = PROBE_KPA
            trace = run_pressure(bench, hw, target, PROBE_S)
            after = frames.mean_since(bench.now() - SETTLED_S)
            if before is None or after is None:
                raise CommissionError(
                    f"pre-check: the camera stopped sending frames during channel {k}'s step"
                )
            moved[k] = after - before
            traces.append(trace.kpa[:, k])
        run_pressure(bench, hw, ambient, PROBE_S)
    n = min(len(t) for t in traces)
    return {
        "t_s": np.arange(n) * bench.period,
        "kpa": np.stack([t[:n] for t in traces], axis=1),
        "setpoint_kpa": np.full(N_CHANNELS, PROBE_KPA),
        "start_kpa": ambient,
        "moved_mm": moved,
    }


def listen(bench: Bench, frames: camera.Frames, live: camera.LiveCamera | None) -> int:
    """Camera frames that arrive in `LISTEN_S` with every valve off."""
    if live is not None:
        return live.wait(LISTEN_S)
    t0 = bench.now()
    bench.advance(LISTEN_S)  # the twin's valves are off from the start
    with frames.lock:
        return sum(1 for t, _, _ in frames.rows if t >= t0)


def run(
    bench: Bench,
    frames: camera.Frames,
    live: camera.LiveCamera | None,
    out: Path,
    leak_seconds: float,
    say: Callable[[str], None],
    done: Callable[[float], None],
) -> dict[str, Any]:
    """Every check into ``out``; CommissionError (one line) on what must stop the run.
    ``done(fraction)`` reports how far it is."""
    where = live.address if live is not None else "the twin's camera"
    arrived = listen(bench, frames, live)
    if arrived == 0:
        raise CommissionError(
            f"no camera frames arriving ({where}, {LISTEN_S:g} s): start the mocap host's "
            "MOCAP datagrams to the daemon's net.bind/net.port before commissioning"
        )
    say(f"pre-check: {arrived} camera frames in {LISTEN_S:g} s from {where}")
    results: dict[str, CheckResult] = {}
    config_hash = fingerprint(bench.cfg)

    def keep(result: CheckResult) -> CheckResult:
        result.config_hash, result.sim = config_hash, bench.sim
        for line in result.lines():
            say(line)
        save(result, out)
        results[result.check] = result
        return result

    if not keep(bus.run(bench)).passed:
        raise CommissionError(f"pre-check: bus check failed: {results['bus'].problems[0]}")
    done(0.1)
    try:
        traces = probe(bench, frames)
    except CheckAbort as exc:
        raise CommissionError(f"pre-check: camera probe aborted: {exc}") from None
    np.savez(out / "probe.npz", **traces)
    problem, turn = camera.check(traces["moved_mm"])
    if problem is not None:
        raise CommissionError(f"camera frame against the tail's axes: {problem}")
    say(f"pre-check: camera frame agrees with the tail's axes (turned {turn:.0f}°)")
    done(0.3)
    for name, check in (
        ("leak", lambda: leak.run(bench, seconds=leak_seconds)),
        ("step", lambda: step.run(bench)),
    ):
        try:
            keep(check())
        except CheckAbort as exc:
            raise CommissionError(f"pre-check: {name} check aborted: {exc}") from None
        done(0.65 if name == "leak" else 1.0)
    if not results["step"].passed:
        raise CommissionError(f"pre-check: step check failed: {results['step'].problems[0]}")
    summary = {
        "camera_frames": arrived,
        "camera_turn_deg": round(turn, 1),
        "camera_moved_mm": np.round(traces["moved_mm"], 2).tolist(),
        **{
            name: {"passed": r.passed, "summary": r.summary, "problems": r.problems}
            for name, r in results.items()
        },
    }
    return summary
