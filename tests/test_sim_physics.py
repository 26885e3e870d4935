"""Physical sanity of the twin, driven only through the valve bank and read through the buses."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from tailctl.config import Config
from tailctl.hal.valves import ValveState, valve_openings
from tailctl.sim import SimRig, TwinParams

INF, DEF, HOLD = ValveState.INFLATE, ValveState.DEFLATE, ValveState.HOLD


def _states(**channels: ValveState) -> list[ValveState]:
    out = [HOLD] * 10
    for name, state in channels.items():
        out[int(name[2:])] = state
    return out


def _rest(rig: SimRig) -> np.ndarray:
    rig.twin.step(1.5)
    return rig.twin.tip_mm


def _pulse(rig: SimRig, states: list[ValveState], seconds: float) -> np.ndarray:
    rig.hardware.valves.write(states)
    rig.twin.step(seconds)
    rig.hardware.valves.write([HOLD] * 10)
    rig.twin.step(1.5)
    return rig.twin.tip_mm


def test_the_unpressurised_tail_sags_under_gravity_and_not_sideways():
    with SimRig(Config()) as rig:
        rest = _rest(rig)
    assert -8.0 < rest[1] < -1.0  # a visible sag of a few mm, downwards (−Z)
    assert abs(rest[0]) < 0.05


@pytest.mark.parametrize("segment", [0, 1])
def test_equal_pressure_in_all_chambers_of_a_segment_gives_no_bending(segment: int):
    with SimRig(Config()) as rig:
        rest = _rest(rig)
        channels = {f"ch{5 * segment + j}": INF for j in range(5)}
        tip = _pulse(rig, _states(**channels), 1.0)
        kpa = rig.hardware.read().kpa[5 * segment : 5 * segment + 5]
    assert np.all(kpa > 120.0)  # really pressurised
    assert np.ptp(kpa) < 3.0
    assert np.hypot(*(tip - rest)) < 1.5  # against tens of mm for one chamber alone


def test_one_chamber_alone_at_that_pressure_bends_the_tail_by_tens_of_mm():
    with SimRig(Config()) as rig:
        rest = _rest(rig)
        tip = _pulse(rig, _states(ch0=INF), 1.0)
    assert np.hypot(*(tip - rest)) > 20.0


def test_opposite_chambers_bend_the_tail_in_opposite_directions():
    # Chamber 0 sits at +Y; chambers 2 and 3 face it from the other side (144° and 216°).
    with SimRig(Config()) as rig:
        rest = _rest(rig)
        towards_minus_y = _pulse(rig, _states(ch0=INF), 1.0) - rest
    with SimRig(Config()) as rig:
        rest = _rest(rig)
        towards_plus_y = _pulse(rig, _states(ch2=INF, ch3=INF), 1.0) - rest
    assert towards_minus_y[0] < -15.0
    assert towards_plus_y[0] > 15.0
    assert abs(towards_plus_y[1]) < 0.2 * abs(towards_plus_y[0])


def test_deflating_a_chamber_bends_the_tail_towards_it():
    with SimRig(Config()) as rig:
        rest = _rest(rig)
        tip = _pulse(rig, _states(ch5=DEF), 1.0) - rest  # distal segment, chamber at +Y
    assert tip[0] > 6.0
    assert abs(tip[1]) < 0.3 * tip[0]


def test_the_interlocked_both_open_state_never_reaches_the_valves():
    """Random commands through ValveBank: no latch word, even mid-write, opens both valves."""
    cfg = Config()
    rng = np.random.default_rng(7)
    with SimRig(cfg) as rig:
        chips = rig.buses.expanders
        inflate_chip = chips[cfg.valves.inflate_address]
        deflate_chip = chips[cfg.valves.deflate_address]
        seen = []

        def check(_old: int, _new: int) -> None:
            inflate, deflate = valve_openings(
                cfg.valves, inflate_chip.pin_levels(), deflate_chip.pin_levels()
            )
            seen.append(bool(np.any(inflate & deflate)))

        inflate_chip.on_change.append(check)
        deflate_chip.on_change.append(check)
        for _ in range(300):
            rig.hardware.valves.write([ValveState(int(s)) for s in rng.integers(0, 3, 10)])
            rig.twin.step(0.01)
            inflate, deflate = rig.twin.valve_open
            assert not np.any(inflate & deflate)
    assert len(seen) > 300 and not any(seen)


def test_valves_act_only_after_their_dead_time():
    with SimRig(Config()) as rig:
        rig.hardware.valves.write(_states(ch1=INF))
        rig.twin.step(0.004)
        assert not rig.twin.valve_open[0][1]
        start = rig.twin.pressures_kpa[1]
        rig.twin.step(0.002)
        assert rig.twin.valve_open[0][1]
        rig.twin.step(0.05)
        assert rig.twin.pressures_kpa[1] > start + 1.0


def test_a_swapped_tube_moves_the_other_chamber():
    swapped = list(range(10))
    swapped[0], swapped[2] = 2, 0
    params = dataclasses.replace(TwinParams(), plumbing=tuple(swapped))
    with SimRig(Config(), params=params) as rig:
        rest = _rest(rig)
        tip = _pulse(rig, _states(ch0=INF), 1.0) - rest
        reading = rig.hardware.read().kpa
    # Valve pair 0 and sensor 0 still agree, but the bend is chamber 2's (144°: +Y, −Z).
    assert reading[0] > 120.0
    assert tip[0] > 10.0 and tip[1] < -5.0


def test_a_leaking_chamber_loses_its_pressure():
    leaky = [1.0] * 10
    leaky[6] = 200.0
    params = dataclasses.replace(TwinParams(), leak_factor=tuple(leaky))
    with SimRig(Config(), params=params) as rig:
        rig.hardware.valves.write(_states(ch6=INF, ch7=INF))
        rig.twin.step(0.8)
        rig.hardware.valves.write([HOLD] * 10)
        rig.twin.step(0.1)
        before = rig.twin.pressures_kpa.copy()
        rig.twin.step(2.0)
        after = rig.twin.pressures_kpa
    assert before[6] - after[6] > 10.0
    assert abs(before[7] - after[7]) < 3.0
