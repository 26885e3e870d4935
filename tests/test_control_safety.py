"""The supervisor's latched state machine: transitions, reasons, idempotent trip."""

from __future__ import annotations

import numpy as np

from tailctl.config import LimitsConfig, SafetyConfig
from tailctl.control.safety import Command, State, Supervisor, TickHealth

SAFETY = SafetyConfig(stale_hold_ms=60.0, stale_safe_s=1.0, overrun_streak=3, bus_error_ticks=2)
LIMITS = LimitsConfig(min_kpa=40.0, max_kpa=210.0)
OK = np.full(10, 101.0)


def running(t: float = 0.0) -> tuple[Supervisor, list]:
    seen: list = []
    s = Supervisor(SAFETY, LIMITS, on_transition=seen.append)
    s.start(t)
    s.command(t, Command.RESUME)
    return s, seen


def test_starts_idle_and_resume_enters_run_with_reasons():
    s, seen = running()
    assert [(tr.old, tr.new) for tr in seen] == [(State.INIT, State.IDLE), (State.IDLE, State.RUN)]
    assert "resume" in seen[1].reason and s.state is State.RUN


def test_trip_is_idempotent_and_keeps_first_reason():
    s, seen = running()
    s.trip(1.0, "first")
    s.trip(1.1, "second")
    assert s.state is State.SAFE and s.reason == "first" and s.trips == 2
    assert sum(tr.new is State.SAFE for tr in seen) == 1


def test_safe_is_left_only_by_resume():
    s, _ = running()
    s.trip(0.0, "x")
    for cmd in (Command.HOLD, Command.NEUTRAL):
        s.command(0.1, cmd)
        assert s.state is State.SAFE
    s.command(0.2, Command.RESUME)
    assert s.state is State.RUN


def test_over_pressure_trips_on_that_tick():
    s, _ = running()
    kpa = OK.copy()
    kpa[7] = 210.5
    assert s.supervise(0.02, TickHealth(kpa=kpa, input_at=0.02)) is State.SAFE
    assert "channel 7" in s.reason and "210.5" in s.reason


def test_sensor_fault_trips_with_its_message():
    s, _ = running()
    s.supervise(0.02, TickHealth(kpa=OK, sensor_faults=("sensor 3 frozen",), input_at=0.02))
    assert s.state is State.SAFE and "sensor 3 frozen" in s.reason


def test_bus_errors_trip_after_consecutive_ticks_counted_once_per_tick():
    s, _ = running()
    s.bus_error(0.02, "nack")
    s.bus_error(0.02, "nack again in the same tick")
    assert s.state is State.RUN
    s.bus_ok()
    s.bus_error(0.04, "nack")
    assert s.state is State.RUN
    s.bus_error(0.06, "nack")
    assert s.state is State.SAFE and "2 consecutive ticks" in s.reason


def test_read_error_counts_as_bus_error():
    s, _ = running()
    s.supervise(0.02, TickHealth(kpa=None, read_error="spi dead", input_at=0.02))
    s.supervise(0.04, TickHealth(kpa=None, read_error="spi dead", input_at=0.04))
    assert s.state is State.SAFE and "spi dead" in s.reason


def test_overrun_streak_trips():
    s, _ = running()
    s.supervise(0.02, TickHealth(kpa=OK, input_at=0.02, overrun_streak=2))
    assert s.state is State.RUN
    s.supervise(0.04, TickHealth(kpa=OK, input_at=0.04, overrun_streak=3))
    assert s.state is State.SAFE and "overrun" in s.reason


def test_stale_input_holds_then_recovers_then_goes_safe():
    s, seen = running(0.0)
    t = 0.0
    while s.state is State.RUN:
        t += 0.02
        s.supervise(t, TickHealth(kpa=OK, input_at=0.0))
    assert s.state is State.HOLD and 0.06 < t <= 0.1
    # Fresh input → back to RUN.
    s.supervise(t + 0.02, TickHealth(kpa=OK, input_at=t + 0.01))
    assert s.state is State.RUN and seen[-1].reason == "targets fresh again"
    last = t + 0.01
    while s.state is not State.SAFE:
        t += 0.02
        s.supervise(t, TickHealth(kpa=OK, input_at=last))
    hold_at = next(tr.t for tr in reversed(seen) if tr.new is State.HOLD)
    assert 1.0 < t - hold_at <= 1.02 + 1e-9
    assert "stale" in s.reason


def test_commanded_hold_is_not_left_by_fresh_input():
    s, _ = running(0.0)
    s.command(0.01, Command.HOLD)
    s.supervise(0.02, TickHealth(kpa=OK, input_at=0.02))
    s.supervise(5.0, TickHealth(kpa=OK, input_at=4.99))
    assert s.state is State.HOLD and s.reason == "COMMAND hold"


def test_input_buffered_before_resume_does_not_count_as_fresh():
    s = Supervisor(SAFETY, LIMITS)
    s.start(0.0)
    s.command(10.0, Command.RESUME)  # input last seen at t=1: stale only 60 ms after resume
    s.supervise(10.04, TickHealth(kpa=OK, input_at=1.0))
    assert s.state is State.RUN
    s.supervise(10.08, TickHealth(kpa=OK, input_at=1.0))
    assert s.state is State.HOLD


def test_vent_and_command_safe():
    s, _ = running()
    s.command(0.1, Command.VENT)
    assert s.state is State.VENT
    s.supervise(5.0, TickHealth(kpa=OK, input_at=None))  # no staleness in VENT
    assert s.state is State.VENT
    s.command(5.1, Command.SAFE)
    assert s.state is State.SAFE and s.reason == "COMMAND safe"


def test_a_plan_bridges_gaps_and_holds_only_after_it_ran_out():
    s, seen = running(0.0)
    # A 10-row chunk at t = 0.1 plans until 0.1 + 9 ticks = 0.28: RUN through 0.28 + 60 ms.
    for i in range(1, 13):
        s.supervise(0.1 + 0.02 * i, TickHealth(kpa=OK, input_at=0.1, plan_until=0.28))
    assert s.state is State.RUN
    s.supervise(0.1 + 0.02 * 13, TickHealth(kpa=OK, input_at=0.1, plan_until=0.28))
    assert s.state is State.HOLD
    assert seen[-1].reason == "targets stale: 80 ms past the plan's last row, none for 260 ms"


def test_bridged_gaps_are_counted_with_the_longest():
    s, _ = running(0.0)
    arrivals = [0.02, 0.04, 0.16, 0.18, 0.20, 0.30, 0.32]  # gaps of 120 and 100 ms
    for tick in range(1, 17):
        t = 0.02 * tick
        at = max(a for a in arrivals if a <= t + 1e-9)
        s.supervise(t, TickHealth(kpa=OK, input_at=at, plan_until=at + 0.18))
    assert s.state is State.RUN
    assert s.gaps_bridged == 2 and abs(s.longest_gap_s - 0.12) < 1e-9
    # A gap that ended in HOLD was not bridged.
    s.supervise(1.0, TickHealth(kpa=OK, input_at=0.32, plan_until=0.5))
    s.supervise(1.02, TickHealth(kpa=OK, input_at=1.01, plan_until=1.2))
    assert s.state is State.RUN and s.gaps_bridged == 2
