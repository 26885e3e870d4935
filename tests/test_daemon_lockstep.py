"""The daemon's tick against the twin, in lock-step: real drivers, mock buses, no sleeping."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from tailctl.config import Config, load, with_backend
from tailctl.control.safety import Command, State
from tailctl.daemon import Daemon, LockStep, LoopStats
from tailctl.hal.rig import MockBuses, mock_buses, open_hardware
from tailctl.hal.valves import valve_openings
from tailctl.sim.twin import TailTwin

SETPOINTS = np.array([120.0, 80.0, 150.0, 60.0, 101.0, 130.0, 90.0, 110.0, 70.0, 140.0])


def rig(cfg: Config | None = None) -> tuple[Config, MockBuses, TailTwin, Daemon, LockStep]:
    cfg = cfg or with_backend(load(None), "mock")
    buses = mock_buses(cfg)
    twin = TailTwin(cfg, buses)
    daemon = Daemon(cfg, open_hardware(cfg, buses))
    return cfg, buses, twin, daemon, LockStep(daemon, twin.step)


def interlock_violations(cfg: Config, buses: MockBuses) -> int:
    """Instants at which some channel had both valves energised, from the latch histories."""
    events = sorted(
        [(t, "i", w) for t, w in buses.expanders[cfg.valves.inflate_address].history]
        + [(t, "d", w) for t, w in buses.expanders[cfg.valves.deflate_address].history]
    )
    inflate = deflate = 0xFFFF
    bad = 0
    for _, role, word in events:
        if role == "i":
            inflate = word
        else:
            deflate = word
        i_open, d_open = valve_openings(cfg.valves, inflate, deflate)
        bad += int(np.any(i_open & d_open))
    return bad


def test_pressure_setpoints_drive_twin_chambers_into_deadband():
    cfg, buses, twin, daemon, steps = rig()
    daemon.inputs.put_command(Command.RESUME, steps.now)
    for _ in range(200):  # the tail takes ~3 s to fill and settle
        daemon.inputs.put_pressure(SETPOINTS, steps.now)
        record = steps.tick()
    assert record.state is State.RUN
    band = cfg.control.deadband_kpa
    # The true chamber pressures (not just the sensor readings) sit at the set-points.
    assert np.all(np.abs(twin.pressures_kpa - SETPOINTS) <= band + 0.6), twin.pressures_kpa
    assert np.all(np.abs(record.kpa - SETPOINTS) <= band + 1.5)
    assert interlock_violations(cfg, buses) == 0
    assert np.all(daemon.controller.switches > 0)


def test_idle_buffers_setpoints_until_resume():
    _, _, twin, daemon, steps = rig()
    daemon.inputs.put_pressure(SETPOINTS, steps.now)
    records = steps.run(seconds=0.5)
    assert {r.state for r in records} == {State.IDLE} and all(r.valves == 0 for r in records)
    inflate_open, deflate_open = twin.valve_open
    assert not inflate_open.any() and not deflate_open.any()
    daemon.inputs.put_command(Command.RESUME, steps.now)
    daemon.inputs.put_pressure(SETPOINTS, steps.now)
    record = steps.tick()
    assert record.state is State.RUN and record.valves != 0
    assert np.allclose(record.setpoints, SETPOINTS)


def test_setpoints_outside_limits_are_clamped():
    _, _, _, daemon, steps = rig()
    daemon.inputs.put_command(Command.RESUME, steps.now)
    daemon.inputs.put_pressure(np.array([500.0, 0.0] + [101.0] * 8), steps.now)
    record = steps.tick()
    assert record.setpoints[0] == 210.0 and record.setpoints[1] == 40.0


def test_stale_setpoints_hold_within_100ms_then_safe_after_second_timeout():
    _, _, twin, daemon, steps = rig()
    daemon.inputs.put_command(Command.RESUME, steps.now)
    for _ in range(50):
        daemon.inputs.put_pressure(SETPOINTS, steps.now)
        steps.tick()
    last_input = steps.now - daemon.period
    records = steps.run(seconds=3.0, until=lambda r: r.state is State.SAFE)
    hold = next(r for r in records if r.state is State.HOLD)
    assert hold.t - last_input <= 0.100
    # HOLD keeps controlling to the last set-points.
    assert np.allclose(hold.setpoints, SETPOINTS)
    safe = records[-1]
    assert safe.state is State.SAFE and "stale" in safe.reason
    assert safe.t - hold.t == pytest.approx(daemon.cfg.safety.stale_safe_s, abs=0.021)
    assert safe.valves == 0
    # SAFE shuts the valves: the chambers keep their air.
    kept = twin.pressures_kpa.copy()
    steps.run(seconds=0.5)
    assert np.allclose(twin.pressures_kpa, kept, atol=1.0)


def test_persistent_nack_on_an_expander_goes_safe_within_three_ticks():
    cfg, buses, _, daemon, steps = rig()
    daemon.inputs.put_command(Command.RESUME, steps.now)
    daemon.inputs.put_pressure(SETPOINTS, steps.now)
    steps.run(ticks=10)
    buses.i2c.detach(cfg.valves.inflate_address)  # the expander stops answering: NACK
    daemon.inputs.put_pressure(SETPOINTS, steps.now)
    records = steps.run(ticks=3)
    assert records[-1].state is State.SAFE, [r.state for r in records]
    assert "bus error" in records[-1].reason and "0x20" in records[-1].reason
    assert not any(r.healthy for r in records)
    # The deflate expander still answers and has every valve shut.
    deflate = buses.expanders[cfg.valves.deflate_address]
    _, d_open = valve_openings(cfg.valves, 0xFFFF, deflate.latch)
    assert not d_open.any()


def test_over_pressure_trips_safe_on_that_tick():
    cfg, buses, twin, daemon, steps = rig()
    daemon.inputs.put_command(Command.RESUME, steps.now)
    daemon.inputs.put_pressure(np.full(10, 150.0), steps.now)
    steps.run(ticks=20)
    # A failed regulator: channel 4 reads above the limit after this twin step.
    twin.step(0.0)
    kpa = twin.pressures_kpa.copy()
    kpa[4] = cfg.limits.max_kpa + 3.0
    buses.set_sensor_kpa(cfg, kpa)
    record = daemon.tick(steps.now)
    assert record.state is State.SAFE and "channel 4" in record.reason
    assert record.valves == 0
    i_open, d_open = valve_openings(
        cfg.valves,
        buses.expanders[cfg.valves.inflate_address].latch,
        buses.expanders[cfg.valves.deflate_address].latch,
    )
    assert not i_open.any() and not d_open.any()


def test_stop_request_trips_and_shuts_every_valve():
    cfg, buses, _, daemon, steps = rig()
    daemon.inputs.put_command(Command.RESUME, steps.now)
    daemon.inputs.put_pressure(SETPOINTS, steps.now)
    steps.run(ticks=3)
    assert daemon.latest is not None and daemon.latest.valves != 0
    daemon.inputs.request_stop("SIGTERM")
    record = steps.tick()
    assert daemon.stopped and record.state is State.SAFE and record.reason == "SIGTERM"
    assert record.valves == 0 and interlock_violations(cfg, buses) == 0


def test_vent_regulates_to_ambient_and_neutral_until_new_input():
    cfg, _, twin, daemon, steps = rig()
    ambient = cfg.sensors.ambient_kpa
    daemon.inputs.put_command(Command.RESUME, steps.now)
    for _ in range(40):
        daemon.inputs.put_pressure(SETPOINTS, steps.now)
        steps.tick()
    daemon.inputs.put_command(Command.NEUTRAL, steps.now)
    record = steps.tick()
    assert record.state is State.RUN and np.allclose(record.setpoints, ambient)
    daemon.inputs.put_pressure(SETPOINTS, steps.now)
    assert np.allclose(steps.tick().setpoints, SETPOINTS)
    daemon.inputs.put_command(Command.VENT, steps.now)
    records = steps.run(seconds=3.0)
    assert {r.state for r in records} == {State.VENT}
    assert np.all(np.abs(twin.pressures_kpa - ambient) <= cfg.control.deadband_kpa + 0.6)


def test_target_input_refused_without_ppc_and_pressure_mode_keeps_working():
    _, _, _, daemon, steps = rig()
    daemon.inputs.put_command(Command.RESUME, steps.now)
    daemon.inputs.put_pressure(SETPOINTS, steps.now)
    steps.tick()
    assert daemon.inputs.put_targets(np.array([[10.0, 20.0]]), steps.now) is False
    assert daemon.inputs.refused["no-ppc"] == 1 and daemon.inputs.mode == "pressure"
    assert np.allclose(steps.tick().setpoints, SETPOINTS)


class _FailingPipeline:
    lookahead = 0

    def step(self, tick, target, ahead):
        raise RuntimeError("onnx session lost")

    def reset(self):
        pass

    def estimate(self, kpa):
        return np.full(2, np.nan)

    def observe(self, tick, estimate, mocap):
        pass

    feedback_source = "off"


def test_failing_pipeline_trips_safe_not_the_loop():
    cfg = with_backend(load(None), "mock")
    buses = mock_buses(cfg)
    twin = TailTwin(cfg, buses)
    daemon = Daemon(cfg, open_hardware(cfg, buses), pipeline=_FailingPipeline())
    steps = LockStep(daemon, twin.step)
    daemon.inputs.put_command(Command.RESUME, steps.now)
    assert daemon.inputs.put_targets(np.array([[10.0, 20.0]]), steps.now)
    record = steps.tick()
    assert record.state is State.SAFE and "onnx session lost" in record.reason
    assert record.valves == 0


def test_lockstep_is_deterministic():
    def run() -> np.ndarray:
        cfg = dataclasses.replace(with_backend(load(None), "mock"))
        _, _, _, daemon, steps = rig(cfg)
        daemon.inputs.put_command(Command.RESUME, steps.now)
        daemon.inputs.put_pressure(SETPOINTS, steps.now)
        return np.array([r.kpa for r in steps.run(ticks=30)])

    assert np.array_equal(run(), run())


def test_failing_publisher_does_not_stop_control():
    cfg = with_backend(load(None), "mock")
    buses = mock_buses(cfg)
    twin = TailTwin(cfg, buses)

    def broken(record):
        raise OSError("disk full")

    daemon = Daemon(cfg, open_hardware(cfg, buses), on_tick=broken)
    steps = LockStep(daemon, twin.step)
    daemon.inputs.put_command(Command.RESUME, steps.now)
    for _ in range(5):
        daemon.inputs.put_pressure(SETPOINTS, steps.now)
        record = steps.tick()
    assert record.state is State.RUN and record.valves != 0
    assert daemon.publish_errors == 5 and "disk full" in daemon.last_publish_error


def test_command_flood_between_ticks_is_bounded_and_counted():
    _, _, _, daemon, steps = rig()
    for _ in range(300):
        daemon.inputs.put_command(Command.HOLD, steps.now)
    assert len(daemon.inputs.commands) == 256
    assert daemon.inputs.refused["command_queue_full"] == 44
    steps.tick()
    assert not daemon.inputs.commands


def test_pressure_chunk_is_a_plan_one_row_per_tick():
    _, _, _, daemon, steps = rig()
    daemon.inputs.put_command(Command.RESUME, steps.now)
    plan = np.array([np.full(10, 100.0 + 5 * i) for i in range(3)])
    daemon.inputs.put_pressure(plan, steps.now)
    got = [steps.tick().setpoints[0] for _ in range(4)]
    assert got == [100.0, 105.0, 110.0, 110.0]  # the last row holds once the plan runs out


def test_loop_lateness_ring_keeps_the_newest_in_order_without_growing():
    stats = LoopStats(lateness_s=np.zeros(5))
    assert np.isnan(stats.lateness_us()["p50"])
    for late in range(1, 4):
        stats.add_lateness(float(late))
    assert stats.recent_lateness_s().tolist() == [1.0, 2.0, 3.0]
    ring = stats.lateness_s
    for late in range(4, 9):
        stats.add_lateness(float(late))
    assert stats.lateness_s is ring and ring.shape == (5,)
    assert stats.recent_lateness_s().tolist() == [4.0, 5.0, 6.0, 7.0, 8.0]
    assert stats.last_lateness_s == 8.0 and stats.max_lateness_s == 8.0
    assert stats.lateness_us()["max"] == 8e6 and stats.lateness_us()["p50"] == 6e6
