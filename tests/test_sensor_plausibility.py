"""Sensor faults by plausibility: quiet sensors are healthy, dead ADCs and stuck sensors trip.

Lock-step on the twin with the real drivers; the faults are emulated at the chips: sensor
offsets and stuck outputs in front of the ADC inputs, conversion noise and a chip that
stopped converting inside the mock AD7606.
"""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np
import pytest

from tailctl.config import N_CHANNELS, ConfigError, SafetyConfig, from_dict, load, with_backend
from tailctl.control.plausibility import ValveResponseCheck
from tailctl.control.safety import Command, State
from tailctl.daemon import Daemon, LockStep
from tailctl.sim import SimRig

QUIET_LSB = 0.2


def quiet_rig(seed: int = 0) -> tuple[SimRig, Daemon, LockStep]:
    """Sensors off by up to ±1 kPa, an AD7606 with 0.2 LSB rms of conversion noise."""
    rig = SimRig(with_backend(load(None), "mock"), seed=seed)
    rig.buses.sensor_offsets_kpa[:] = np.random.default_rng(seed).uniform(-1.0, 1.0, N_CHANNELS)
    for adc in rig.buses.adcs:
        adc.noise_v = QUIET_LSB * adc.lsb_v
    daemon = Daemon(rig.cfg, rig.hardware)
    return rig, daemon, LockStep(daemon, rig.twin.step)


def longest_repeat(values: np.ndarray) -> int:
    """The longest run of bit-identical consecutive readings of one channel."""
    best = run = 1
    for a, b in itertools.pairwise(values):
        run = run + 1 if a == b else 1
        best = max(best, run)
    return best


def test_quiet_sensors_idle_then_holding_for_ten_minutes_raise_no_fault() -> None:
    rig, daemon, steps = quiet_rig()
    with rig:
        minute = round(60 / daemon.period)
        idle = [steps.tick() for _ in range(4 * minute)]
        daemon.inputs.put_command(Command.RESUME, steps.now)
        held = np.linspace(70.0, 150.0, N_CHANNELS)
        run = []
        for _ in range(3 * minute):
            daemon.inputs.put_pressure(held, steps.now)
            run.append(steps.tick())
        daemon.inputs.put_command(Command.HOLD, steps.now)
        hold = [steps.tick() for _ in range(3 * minute)]
    records = idle + run + hold
    assert len(records) == 10 * minute
    assert [r for r in records if r.sensor_fault or r.state is State.SAFE] == []
    assert {r.state for r in idle} == {State.IDLE}
    assert {r.state for r in run[1:]} == {State.RUN} and {r.state for r in hold} == {State.HOLD}
    # It really was quiet: a channel repeated its code for longer than frozen_samples (the
    # per-channel rule this replaces tripped on that), ...
    kpa = np.array([r.kpa for r in idle])
    repeats = max(longest_repeat(kpa[:, k]) for k in range(N_CHANNELS))
    assert repeats > rig.cfg.sensors.frozen_samples
    # ... and holding worked the valves against the leak without a response fault.
    assert np.all(np.abs(hold[-1].kpa - held) < rig.cfg.control.deadband_kpa + 1.5)
    assert daemon.controller.switches.sum() > 0


def test_an_adc_returning_its_last_frame_goes_safe_within_2_s_naming_it() -> None:
    rig, daemon, steps = quiet_rig(seed=1)
    with rig:
        daemon.inputs.put_command(Command.RESUME, steps.now)
        for _ in range(100):
            daemon.inputs.put_pressure(np.full(N_CHANNELS, 110.0), steps.now)
            assert steps.tick().state is State.RUN
        rig.buses.adcs[1].stopped = True  # CONVST ignored: every read is the last frame
        since = steps.now
        for _ in range(150):
            daemon.inputs.put_pressure(np.full(N_CHANNELS, 110.0), steps.now)
            record = steps.tick()
            if record.state is State.SAFE:
                break
    assert record.state is State.SAFE and record.valves == 0
    assert record.t - since <= 2.0
    assert "AD7606 on spidev0.1 stopped converting" in record.reason
    assert "(sensors 8, 9)" in record.reason


def test_a_sensor_stuck_while_its_inflate_valve_is_open_goes_safe_naming_both() -> None:
    rig, daemon, steps = quiet_rig(seed=2)
    with rig:
        want = np.full(N_CHANNELS, 101.3)
        daemon.inputs.put_command(Command.RESUME, steps.now)
        for _ in range(50):
            daemon.inputs.put_pressure(want, steps.now)
            before = steps.tick().kpa[3]
        rig.buses.stuck_kpa[3] = float(rig.twin.pressures_kpa[3])  # output stops following
        want[3] = 140.0
        opened = None
        for _ in range(150):
            daemon.inputs.put_pressure(want, steps.now)
            record = steps.tick()
            if opened is None and record.valves >> 3 & 1:
                opened = record.t
            if record.state is State.SAFE:
                break
        chamber = float(rig.twin.pressures_kpa[3])
    assert record.state is State.SAFE and record.valves == 0
    assert opened is not None
    assert record.t - opened <= rig.cfg.safety.verify_ms / 1000 + 0.05
    assert "channel 3 inflate valve open" in record.reason and "sensor 3" in record.reason
    assert chamber > 110.0  # the chamber did fill: it was the sensor that did not follow
    assert abs(record.kpa[3] - before) < 0.1


def test_the_same_step_with_a_healthy_sensor_is_no_fault() -> None:
    rig, daemon, steps = quiet_rig(seed=2)
    with rig:
        want = np.full(N_CHANNELS, 101.3)
        want[3] = 140.0
        daemon.inputs.put_command(Command.RESUME, steps.now)
        for _ in range(150):
            daemon.inputs.put_pressure(want, steps.now)
            record = steps.tick()
            assert record.state is State.RUN, record.reason
    assert record.kpa[3] > 130.0


SAFETY = SafetyConfig()  # verify_ms 1000, verify_kpa 3, headroom 10, supply 160, vacuum 40


def _run(check: ValveResponseCheck, kpa: np.ndarray, valves: int, ticks: int) -> tuple[str, ...]:
    """``ticks`` ticks of 20 ms with ``valves`` open and readings ``kpa(tick)``."""
    faults: tuple[str, ...] = ()
    for i in range(ticks):
        faults = check.check(i * 0.02, kpa[i], valves)
        if faults:
            return faults
    return faults


def test_deflate_must_lower_the_reading_and_a_window_that_did_restarts() -> None:
    flat = np.full((200, N_CHANNELS), 100.0)
    faults = _run(ValveResponseCheck(SAFETY), flat, 1 << (N_CHANNELS + 6), 200)
    assert len(faults) == 1 and faults[0].startswith("channel 6 deflate valve open 1000 ms")
    assert "needs -3" in faults[0]
    falling = flat - np.linspace(0.0, 40.0, 200)[:, None]  # 4 kPa/s: 4 kPa per window
    assert _run(ValveResponseCheck(SAFETY), falling, 1 << (N_CHANNELS + 6), 200) == ()
    # Rising with the deflate valve open is no response either.
    assert _run(ValveResponseCheck(SAFETY), flat + np.linspace(0, 40, 200)[:, None], 1 << 16, 200)


def test_not_judged_near_the_source_or_with_the_manifold_shared() -> None:
    near_supply = np.full((200, N_CHANNELS), SAFETY.supply_kpa - SAFETY.verify_headroom_kpa)
    assert _run(ValveResponseCheck(SAFETY), near_supply, 1 << 2, 200) == ()
    flat = np.full((200, N_CHANNELS), 100.0)
    three = (1 << 1) | (1 << 2) | (1 << 3)  # more than verify_max_open inflate valves
    assert _run(ValveResponseCheck(SAFETY), flat, three, 200) == ()
    faults = _run(ValveResponseCheck(SAFETY), flat, three & ~(1 << 1), 200)
    named = [f.split(" open")[0] for f in faults]
    assert named == ["channel 2 inflate valve", "channel 3 inflate valve"]
    # A valve that closes ends its window: short openings are never judged.
    check = ValveResponseCheck(SAFETY)
    for i in range(200):
        assert check.check(i * 0.02, flat[i], (1 << 4) if i % 40 < 30 else 0) == ()


def test_a_config_with_no_room_between_vacuum_and_supply_names_the_key() -> None:
    with pytest.raises(ConfigError, match=r"^safety\.vacuum_kpa: 150 kPa leaves no pressure"):
        from_dict({"safety": {"vacuum_kpa": 150.0}})
    cfg = from_dict({"safety": {"verify_ms": 2000, "verify_max_open": 3}})
    assert dataclasses.asdict(cfg.safety)["verify_max_open"] == 3
    with pytest.raises(ConfigError, match=r"^safety\.verify_max_open: valves 11 out of range"):
        from_dict({"safety": {"verify_max_open": 11}})
