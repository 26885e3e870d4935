"""Acquisition protocols: what pressure set-points to send, tick by tick, to collect data.

The paper's protocol (§III.C, Eq. 2): each segment has 4 basic bending states, each in 5
rotations (the 5 chambers sit at 72°), plus the initial state, so a tail state is one of
S = (4·5 + 1)² = 441 pairs. A state only decides, per chamber, inflate / deflate / no-action;
every 1 s cycle picks a random state, then a random pressure per chamber within its
condition's range (inflate 101–150 kPa, deflate 50–101 kPa, no-action 101 kPa). A set is 60
cycles; the paper recorded 18 sets. Channels 0–4 are segment 1, 5–9 segment 2.

Variants for labs that want other excitations: ``chirp`` (the bending direction of each
segment circles with a frequency sweep), ``steps`` (each channel holds random levels for
random durations) and ``paths`` (random task-space paths through the open-loop PPC, the
regime the tail is used in: `tailctl.learn.paths`). Every schedule is a pure function of
(protocol, set index, seed) — and for ``paths`` the models — so a set can be re-made exactly
when a recording resumes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

N_CHANNELS = 10
CHAMBERS = 5
TICK_S = 0.02
AMBIENT_KPA = 101.0
INFLATE_KPA = (101.0, 150.0)
DEFLATE_KPA = (50.0, 101.0)
PROTOCOLS = ("paper", "chirp", "steps", "paths")

INFLATE, NO_ACTION, DEFLATE = 1, 0, -1

# Basic states of one segment before rotation (chamber 0 first): bend away from one chamber
# by inflating it against the opposite pair, the reverse, and a wider bend with two adjacent
# chambers inflated against the other two, and its reverse. No two are rotations of each other.
_BASIC = np.array(
    [
        [INFLATE, NO_ACTION, DEFLATE, DEFLATE, NO_ACTION],
        [DEFLATE, NO_ACTION, INFLATE, INFLATE, NO_ACTION],
        [INFLATE, INFLATE, NO_ACTION, DEFLATE, DEFLATE],
        [DEFLATE, DEFLATE, NO_ACTION, INFLATE, INFLATE],
    ],
    dtype=np.int8,
)


def segment_states() -> np.ndarray:
    """The 21 conditions of one segment, [21, 5]: the initial state, then 4 basic × 5 turns."""
    turned = [np.roll(basic, k) for basic in _BASIC for k in range(CHAMBERS)]
    return np.stack([np.zeros(CHAMBERS, dtype=np.int8), *turned])


def tail_states() -> np.ndarray:
    """All (4·5+1)² = 441 tail states, [441, 10]: segment 1 conditions, then segment 2."""
    seg = segment_states()
    return np.array([np.concatenate([a, b]) for a in seg for b in seg], dtype=np.int8)


@dataclass(frozen=True)
class Schedule:
    """One set of the protocol: a set-point row per tick and which cycle it belongs to."""

    protocol: str
    set_index: int
    seed: int
    setpoints: np.ndarray  # [n, 10] kPa abs
    cycle: np.ndarray  # [n] int, cycle (or segment) number of each tick
    states: np.ndarray  # [n_cycles] int, tail state index per cycle (-1 when not state-based)

    @property
    def ticks(self) -> int:
        return len(self.setpoints)

    @property
    def duration_s(self) -> float:
        return self.ticks * TICK_S


def set_rng(seed: int, set_index: int, protocol: str) -> np.random.Generator:
    """The draws of one set of ``protocol``: apart from every other set's and protocol's."""
    tag = PROTOCOLS.index(protocol)
    return np.random.default_rng([seed, set_index, tag])


def condition_pressures(conditions: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Random pressures for per-chamber conditions (the paper's ranges)."""
    low = np.where(conditions == INFLATE, INFLATE_KPA[0], DEFLATE_KPA[0])
    high = np.where(conditions == INFLATE, INFLATE_KPA[1], DEFLATE_KPA[1])
    p = rng.uniform(low, high)
    return np.where(conditions == NO_ACTION, AMBIENT_KPA, p)


def paper_schedule(
    set_index: int, seed: int = 0, cycles: int = 60, cycle_s: float = 1.0
) -> Schedule:
    rng = set_rng(seed, set_index, "paper")
    states = tail_states()
    per_cycle = round(cycle_s / TICK_S)
    picks = rng.integers(0, len(states), size=cycles)
    rows = np.stack([condition_pressures(states[s], rng) for s in picks])
    return Schedule(
        protocol="paper",
        set_index=set_index,
        seed=seed,
        setpoints=np.repeat(rows, per_cycle, axis=0),
        cycle=np.repeat(np.arange(cycles), per_cycle),
        states=picks.astype(np.int64),
    )


def chirp_schedule(
    set_index: int,
    seed: int = 0,
    duration_s: float = 60.0,
    f0_hz: float = 0.05,
    f1_hz: float = 1.5,
) -> Schedule:
    """Each segment's bending direction turns with a linear frequency sweep f0 → f1; the
    amplitude and the segments' relative phase are drawn per set."""
    rng = set_rng(seed, set_index, "chirp")
    n = round(duration_s / TICK_S)
    t = np.arange(n) * TICK_S
    phase = 2 * np.pi * (f0_hz * t + 0.5 * (f1_hz - f0_hz) / duration_s * t**2)
    angles = 2 * np.pi * np.arange(CHAMBERS) / CHAMBERS
    amplitude = rng.uniform(25.0, 49.0, size=2)
    offset = np.array([0.0, rng.uniform(0, 2 * np.pi)])
    direction = np.array([1.0, rng.choice([-1.0, 1.0])])
    cols = []
    for seg in range(2):
        arg = direction[seg] * phase[:, None] + offset[seg] - angles[None, :]
        cols.append(AMBIENT_KPA + amplitude[seg] * np.cos(arg))
    sp = np.clip(np.concatenate(cols, axis=1), DEFLATE_KPA[0], INFLATE_KPA[1])
    return Schedule(
        "chirp", set_index, seed, sp, np.zeros(n, dtype=np.int64), np.full(1, -1, dtype=np.int64)
    )


def steps_schedule(
    set_index: int,
    seed: int = 0,
    duration_s: float = 60.0,
    hold_s: tuple[float, float] = (0.2, 2.0),
) -> Schedule:
    """Every channel on its own: a random level in 50–150 kPa held for a random time."""
    rng = set_rng(seed, set_index, "steps")
    n = round(duration_s / TICK_S)
    sp = np.empty((n, N_CHANNELS))
    for ch in range(N_CHANNELS):
        i = 0
        while i < n:
            hold = max(1, round(rng.uniform(*hold_s) / TICK_S))
            sp[i : i + hold, ch] = rng.uniform(DEFLATE_KPA[0], INFLATE_KPA[1])
            i += hold
    cycle = np.arange(n) // round(1.0 / TICK_S)
    return Schedule("steps", set_index, seed, sp, cycle, np.full(1, -1, dtype=np.int64))


def make_schedule(protocol: str, set_index: int, seed: int = 0, cycles: int = 60) -> Schedule:
    """The schedule of one set; ``cycles`` is the set length in 1 s cycles for every
    protocol."""
    if protocol == "paper":
        return paper_schedule(set_index, seed, cycles)
    if protocol == "chirp":
        return chirp_schedule(set_index, seed, duration_s=float(cycles))
    if protocol == "steps":
        return steps_schedule(set_index, seed, duration_s=float(cycles))
    if protocol == "paths":
        raise ValueError(
            "protocol 'paths' needs models to turn its paths into set-points: "
            "tailctl.learn.paths.paths_schedule"
        )
    raise ValueError(f"unknown protocol {protocol!r} (expected one of {PROTOCOLS})")
