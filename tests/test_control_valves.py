"""Bang-bang with deadband and dwell: the decisions the paper's §II.B describes."""

from __future__ import annotations

import numpy as np
import pytest

from tailctl.config import ControlConfig, LimitsConfig
from tailctl.control.valves import ValveController, bang_bang, clamp_setpoints
from tailctl.hal.valves import ValveState

LIMITS = LimitsConfig(min_kpa=40.0, max_kpa=210.0)
H, INF, DEF = ValveState.HOLD, ValveState.INFLATE, ValveState.DEFLATE


def test_bang_bang_three_states_with_deadband():
    kpa = np.array([100.0, 100.0, 100.0, 100.0, 100.0, 100.0, np.nan, 100.0, 100.0, 100.0])
    sp = np.array([110.0, 90.0, 101.4, 98.6, 101.6, 98.4, 100.0, np.nan, 100.0, 100.0])
    got = bang_bang(kpa, sp, 1.5).tolist()
    assert got == [INF, DEF, H, H, INF, DEF, H, H, H, H]


def test_setpoints_clamped_into_limits_nan_kept():
    out = clamp_setpoints(np.array([0.0, 500.0, 120.0, np.nan] + [100.0] * 6), LIMITS)
    assert out[:3].tolist() == [40.0, 210.0, 120.0] and np.isnan(out[3])


def test_controller_clamps_before_deciding():
    c = ValveController(ControlConfig(deadband_kpa=1.0, min_dwell_ms=0.0), LIMITS)
    kpa = np.full(10, 209.5)
    states = c.decide(0.0, kpa, np.full(10, 1000.0))  # clamped to 210: inside the band
    assert states == [H] * 10


def test_minimum_dwell_holds_a_state_and_counts_switches():
    c = ValveController(ControlConfig(deadband_kpa=1.0, min_dwell_ms=40.0), LIMITS)
    sp = np.full(10, 100.0)
    low, high = np.full(10, 90.0), np.full(10, 110.0)
    assert c.decide(0.00, low, sp)[0] is INF
    # 20 ms later the pressure overshoots, but the dwell keeps the inflate valve open.
    assert c.decide(0.02, high, sp)[0] is INF
    # 40 ms after the change the channel may reverse: two valves toggle.
    assert c.decide(0.04, high, sp)[0] is DEF
    assert c.decide(0.06, np.full(10, 100.0), sp)[0] is DEF
    assert c.decide(0.08, np.full(10, 100.0), sp)[0] is H
    # HOLD→INFLATE 1, INFLATE→DEFLATE 2, DEFLATE→HOLD 1
    assert c.switches.tolist() == [4] * 10


def test_dwell_of_one_period_allows_switching_every_tick():
    c = ValveController(ControlConfig(deadband_kpa=1.0, min_dwell_ms=20.0), LIMITS)
    sp = np.full(10, 100.0)
    t = 0.0
    seen = []
    for k in range(6):
        kpa = np.full(10, 90.0 if k % 2 == 0 else 110.0)
        seen.append(c.decide(t, kpa, sp)[0])
        t += 0.02  # summed floats: 0.06 is not exactly 3 × 0.02
    assert seen == [INF, DEF, INF, DEF, INF, DEF]


def test_close_all_ignores_dwell():
    c = ValveController(ControlConfig(deadband_kpa=1.0, min_dwell_ms=500.0), LIMITS)
    c.decide(0.0, np.full(10, 50.0), np.full(10, 100.0))
    assert c.close_all(0.001) == [H] * 10
    assert c.switches.tolist() == [2] * 10


@pytest.mark.parametrize("seed", range(5))
def test_never_both_open_under_random_input(seed):
    rng = np.random.default_rng(seed)
    c = ValveController(ControlConfig(deadband_kpa=1.5, min_dwell_ms=20.0), LIMITS)
    for k in range(200):
        states = c.decide(k * 0.02, rng.uniform(0, 300, 10), rng.uniform(-100, 400, 10))
        assert all(isinstance(s, ValveState) for s in states)
