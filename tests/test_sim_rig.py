"""The twin closed through the mock buses: real drivers in front, physics behind."""

from __future__ import annotations

import numpy as np
import pytest

from tailctl.config import Config
from tailctl.hal.valves import ValveState
from tailctl.sim import SimRig, TwinParams


def _only(channel: int, state: ValveState) -> list[ValveState]:
    states = [ValveState.HOLD] * 10
    states[channel] = state
    return states


@pytest.fixture
def rig() -> SimRig:
    with SimRig(Config(), seed=3) as r:
        yield r


def test_inflating_channel_0_through_the_valve_bank_raises_its_sensor_reading(rig: SimRig):
    before = rig.hardware.read().kpa
    rig.hardware.valves.write(_only(0, ValveState.INFLATE))
    readings = []
    for _ in range(25):
        rig.twin.step(0.02)
        readings.append(rig.hardware.read().kpa)
    kpa = np.array(readings)
    assert before[0] == pytest.approx(101.3, abs=1.5)
    assert kpa[-1, 0] > before[0] + 15.0
    # Rising throughout (beyond sensor noise) while the valve is open. The shut chambers of
    # the same segment only feel the bend squeezing or stretching them; the other segment
    # stays at ambient.
    assert np.all(np.diff(kpa[::5, 0]) > 2.0)
    assert np.all(np.abs(kpa[-1, 1:5] - 101.3) < 0.5 * (kpa[-1, 0] - 101.3))
    assert np.all(np.abs(kpa[-1, 5:] - 101.3) < 3.0)


def test_deflate_valve_pulls_the_chamber_towards_the_vacuum(rig: SimRig):
    rig.hardware.valves.write(_only(7, ValveState.DEFLATE))
    rig.twin.step(3.0)
    kpa = rig.hardware.read().kpa
    assert kpa[7] < 50.0
    assert kpa[7] > TwinParams().vacuum_kpa - 2.0


def test_closed_valves_hold_the_air_and_sensors_read_the_true_pressure(rig: SimRig):
    rig.hardware.valves.write(_only(4, ValveState.INFLATE))
    rig.twin.step(0.5)
    rig.hardware.valves.write(_only(4, ValveState.HOLD))
    rig.twin.step(0.05)
    held = rig.twin.pressures_kpa[4]
    rig.twin.step(1.0)
    assert rig.twin.pressures_kpa[4] == pytest.approx(held, abs=1.0)
    readings = np.array([rig.hardware.read().kpa[4] for _ in range(50)])
    assert readings.mean() == pytest.approx(rig.twin.pressures_kpa[4], abs=0.2)
    assert 0.1 < readings.std() < 0.6  # the ADC's ~0.3 kPa noise
