"""The twin's characterisation protocols: step, workspace, hysteresis sweep, benchmark.

Each runs a `SimRig` in lock-step through the real drivers, the way the bench tail is run:
a 50 Hz tick reads the sensors, decides the valves with the daemon's bang-bang controller
(`tailctl.control.valves`) and writes them. Results are plain dataclasses of arrays and
figures; `tailctl sim …` prints and plots them.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from tailctl.config import Config
from tailctl.control.metrics import hysteresis_rate, rise_time
from tailctl.control.valves import ValveController
from tailctl.hal.valves import ValveState
from tailctl.sim.analysis import enclosing_circle, peak_speed
from tailctl.sim.base import MovingBase
from tailctl.sim.params import CHAMBERS_PER_SEGMENT, N_CHANNELS
from tailctl.sim.plant import PlantParams
from tailctl.sim.rig import SimRig

TICK_S = 0.02
SETTLE_S = 1.0


@dataclass
class Record:
    """One run sampled at the tick: time, measured and true pressure, set-points, true tip."""

    t: list[float] = field(default_factory=list)
    kpa: list[np.ndarray] = field(default_factory=list)
    true_kpa: list[np.ndarray] = field(default_factory=list)
    setpoints: list[np.ndarray] = field(default_factory=list)
    tip: list[np.ndarray] = field(default_factory=list)

    def arrays(self) -> dict[str, np.ndarray]:
        return {name: np.array(getattr(self, name)) for name in self.__dataclass_fields__}


class TickLoop:
    """The daemon's tick in miniature: read → decide → write → let the twin run one tick."""

    def __init__(self, rig: SimRig) -> None:
        self.rig = rig
        self.controller = ValveController(rig.cfg.control, rig.cfg.limits)
        self.record = Record()

    def tick(self, setpoints: np.ndarray | None = None, states: list[ValveState] | None = None):
        """One tick under pressure control (``setpoints``) or with fixed valve ``states``."""
        twin, hw = self.rig.twin, self.rig.hardware
        reading = hw.read()
        if states is None:
            if setpoints is None:
                raise ValueError("a tick needs set-points or valve states")
            states = self.controller.decide(twin.time, reading.kpa, setpoints)
        hw.valves.write(states)
        rec = self.record
        rec.t.append(twin.time)
        rec.kpa.append(reading.kpa)
        rec.true_kpa.append(twin.pressures_kpa.copy())
        rec.setpoints.append(np.full(N_CHANNELS, np.nan) if setpoints is None else setpoints)
        rec.tip.append(twin.tip_mm)
        twin.step(TICK_S)


def _settle(loop: TickLoop, seconds: float = SETTLE_S) -> None:
    for _ in range(round(seconds / TICK_S)):
        loop.tick(states=[ValveState.HOLD] * N_CHANNELS)


# ----------------------------------------------------------------------------- step


@dataclass(frozen=True)
class StepResult:
    channel: int
    t90_s: float
    initial_kpa: float
    final_kpa: float
    tip_shift_mm: tuple[float, float]
    arrays: dict[str, np.ndarray]


def step_response(
    cfg: Config,
    channel: int,
    seconds: float = 4.0,
    params: PlantParams | None = None,
    seed: int = 0,
) -> StepResult:
    """Open one channel's inflate valve and hold it open: pressure rise and tip response."""
    if not 0 <= channel < N_CHANNELS:
        raise ValueError(f"channel {channel} out of range 0..{N_CHANNELS - 1}")
    with SimRig(cfg, params, seed) as rig:
        loop = TickLoop(rig)
        _settle(loop)
        t_start = rig.twin.time
        states = [ValveState.HOLD] * N_CHANNELS
        states[channel] = ValveState.INFLATE
        for _ in range(round(seconds / TICK_S)):
            loop.tick(states=states)
        a = loop.record.arrays()
    kpa = a["kpa"][:, channel]
    initial = float(kpa[a["t"] <= t_start][-1])
    final = float(np.mean(kpa[-max(1, len(kpa) // 10) :]))
    shift = a["tip"][-1] - a["tip"][a["t"] <= t_start][-1]
    return StepResult(
        channel=channel,
        t90_s=rise_time(a["t"], kpa, t_start),
        initial_kpa=initial,
        final_kpa=final,
        tip_shift_mm=(float(shift[0]), float(shift[1])),
        arrays=a,
    )


# ------------------------------------------------------------------------ workspace


def bending_states(directions: int = 20, threshold: float = 0.35) -> list[tuple[int, ...]]:
    """Per-segment chamber conditions of the paper's Fig. 5(b–c): +1 inflate, −1 deflate, 0.

    The four basic bends (up, down, left, right) times the five rotations of a segment give
    bends towards 20 directions 18° apart; chambers facing away from the bend inflate, those
    facing it deflate, the ones beside it take no action. Index 0 is the initial state.
    """
    states: list[tuple[int, ...]] = [(0,) * CHAMBERS_PER_SEGMENT]
    for m in range(directions):
        away = 2.0 * math.pi * m / directions + math.pi
        cosines = [
            math.cos(2.0 * math.pi * j / CHAMBERS_PER_SEGMENT - away)
            for j in range(CHAMBERS_PER_SEGMENT)
        ]
        states.append(tuple(int(c > threshold) - int(c < -threshold) for c in cosines))
    return states


def random_pressures(
    rng: np.random.Generator, ambient_kpa: float, low_kpa: float = 50.0, high_kpa: float = 150.0
) -> np.ndarray:
    """One random cycle of the paper's acquisition: a state per segment, then pressures.

    Inflated chambers draw from U(ambient, high), deflated from U(low, ambient), the rest
    stay at ambient — 21² = 441 states for the two segments.
    """
    states = bending_states()
    out = np.empty(N_CHANNELS)
    for segment in range(N_CHANNELS // CHAMBERS_PER_SEGMENT):
        pattern = states[int(rng.integers(len(states)))]
        for j, condition in enumerate(pattern):
            if condition > 0:
                p = rng.uniform(ambient_kpa, high_kpa)
            elif condition < 0:
                p = rng.uniform(low_kpa, ambient_kpa)
            else:
                p = ambient_kpa
            out[segment * CHAMBERS_PER_SEGMENT + j] = p
    return out


@dataclass(frozen=True)
class WorkspaceResult:
    diameter_mm: float
    centre_mm: tuple[float, float]
    sag_mm: float
    peak_speed_mm_s: float
    mocap: np.ndarray  # (n, 3): t, y, z
    arrays: dict[str, np.ndarray]


def workspace(
    cfg: Config,
    cycles: int = 60,
    cycle_s: float = 1.0,
    params: PlantParams | None = None,
    seed: int = 0,
) -> WorkspaceResult:
    """Random pressure cycles (paper §III.C): tip cloud, its circumscribed circle, speeds."""
    rng = np.random.default_rng(seed)
    with SimRig(cfg, params, seed) as rig:
        frames: list[tuple[float, float, float]] = []
        rig.twin.on_mocap(lambda t, y, z: frames.append((t, y, z)))
        loop = TickLoop(rig)
        _settle(loop, 2.0)
        rest = rig.twin.tip_mm
        for _ in range(cycles):
            target = random_pressures(rng, cfg.sensors.ambient_kpa)
            for _ in range(round(cycle_s / TICK_S)):
                loop.tick(setpoints=target)
        a = loop.record.arrays()
    mocap = np.array(frames)
    moving = mocap[mocap[:, 0] > 2.0]
    centre, radius = enclosing_circle(moving[:, 1:])
    driven = a["t"] > 2.0
    return WorkspaceResult(
        diameter_mm=2.0 * radius,
        centre_mm=(float(centre[0]), float(centre[1])),
        sag_mm=float(-rest[1]),
        peak_speed_mm_s=peak_speed(a["t"][driven], a["tip"][driven]),
        mocap=mocap,
        arrays=a,
    )


# ----------------------------------------------------------------------- hysteresis


@dataclass(frozen=True)
class HysteresisResult:
    horizontal_pct: float
    vertical_pct: float
    hysteresis_pct: float
    range_mm: tuple[float, float]
    # axis → (measured drive kPa, displacement mm, rising branch of the command)
    loops: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]


def _sweep_pattern(direction_rad: float) -> np.ndarray:
    """Pressure weights per channel that bend both segments towards ``direction_rad``."""
    away = direction_rad + math.pi
    weights = [
        math.cos(2.0 * math.pi * j / CHAMBERS_PER_SEGMENT - away)
        for j in range(CHAMBERS_PER_SEGMENT)
    ]
    return np.array(weights * (N_CHANNELS // CHAMBERS_PER_SEGMENT))


def _sweep(
    cfg: Config,
    direction_rad: float,
    amplitude_kpa: float,
    period_s: float,
    cycles: int,
    params: PlantParams | None,
    seed: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    pattern = _sweep_pattern(direction_rad)
    ambient = cfg.sensors.ambient_kpa
    with SimRig(cfg, params, seed) as rig:
        loop = TickLoop(rig)
        _settle(loop)
        t0 = rig.twin.time
        rising = []
        for i in range(round(cycles * period_s / TICK_S)):
            phase = (i * TICK_S / period_s + 0.25) % 1.0  # start at zero, rising
            triangle = 4.0 * phase - 1.0 if phase < 0.5 else 3.0 - 4.0 * phase
            rising.append(phase < 0.5)
            loop.tick(setpoints=ambient + amplitude_kpa * triangle * pattern)
        a = loop.record.arrays()
    n = len(rising)  # the sweep's ticks are the record's last n
    t, kpa, tip = a["t"][-n:], a["kpa"][-n:], a["tip"][-n:]
    keep = t >= t0 + period_s  # the first cycle starts from the virgin curve
    # The drive is the measured pressure projected on the sweep pattern.
    drive = (kpa[keep] - ambient) @ pattern / (pattern @ pattern)
    axis = np.array([math.cos(direction_rad), math.sin(direction_rad)])
    return drive, tip[keep] @ axis, np.array(rising)[keep]


def hysteresis(
    cfg: Config,
    amplitude_kpa: float = 6.0,
    period_s: float = 8.0,
    cycles: int = 4,
    params: PlantParams | None = None,
    seed: int = 0,
) -> HysteresisResult:
    """Reciprocating sweeps along Y (horizontal) and Z (vertical); paper §IV.E rate."""
    loops = {
        "horizontal": _sweep(cfg, 0.0, amplitude_kpa, period_s, cycles, params, seed),
        "vertical": _sweep(cfg, math.pi / 2, amplitude_kpa, period_s, cycles, params, seed),
    }
    rates = {k: hysteresis_rate(u, y, rising) for k, (u, y, rising) in loops.items()}
    spans = {k: float(y.max() - y.min()) for k, (_, y, _) in loops.items()}
    return HysteresisResult(
        horizontal_pct=rates["horizontal"],
        vertical_pct=rates["vertical"],
        hysteresis_pct=(rates["horizontal"] + rates["vertical"]) / 2.0,
        range_mm=(spans["horizontal"], spans["vertical"]),
        loops=loops,
    )


# ---------------------------------------------------------------------------- bench


@dataclass(frozen=True)
class BenchResult:
    sim_s: float
    twin_wall_s: float
    loop_wall_s: float
    realtime_factor: float
    loop_realtime_factor: float
    steps_per_s: float
    # Twin steps in this process's CPU time: on a shared machine the wall clock also counts
    # the time other processes had the core.
    cpu_realtime_factor: float


def bench(
    cfg: Config,
    seconds: float = 20.0,
    params: PlantParams | None = None,
    seed: int = 0,
    base: MovingBase | None = None,
):
    """Lock-step speed with all 20 valves switching: twin alone and with the drivers' tick
    (on ``base``, a moving torso, when given)."""
    rng = np.random.default_rng(seed)
    with SimRig(cfg, params, seed, base=base) as rig:
        twin, hw = rig.twin, rig.hardware
        twin.step(TICK_S)  # compile and warm up outside the timing
        twin_wall = twin_cpu = 0.0
        start = time.perf_counter()
        for _ in range(round(seconds / TICK_S)):
            hw.read()
            hw.valves.write([ValveState(int(s)) for s in rng.integers(0, 3, N_CHANNELS)])
            t, c = time.perf_counter(), time.process_time()
            twin.step(TICK_S)
            twin_wall += time.perf_counter() - t
            twin_cpu += time.process_time() - c
        loop_wall = time.perf_counter() - start
        sim_s = twin.time - TICK_S
        steps = sim_s / twin.dt
    return BenchResult(
        sim_s=sim_s,
        twin_wall_s=twin_wall,
        loop_wall_s=loop_wall,
        realtime_factor=sim_s / twin_wall,
        loop_realtime_factor=sim_s / loop_wall,
        steps_per_s=steps / twin_wall,
        cpu_realtime_factor=sim_s / twin_cpu,
    )
