"""Drivers against the byte-accurate mock chips: PCF8575, AD7606, ValveBank, PressureSensor."""

from __future__ import annotations

import errno

import numpy as np
import pytest

from tailctl.config import Config, LimitsConfig, from_dict
from tailctl.hal.ad7606 import AD7606, ADCError
from tailctl.hal.mock import MockAD7606, MockI2CBus, MockLine, MockPCF8575, MockSPIBus
from tailctl.hal.pcf8575 import PCF8575, ExpanderError
from tailctl.hal.pressure import (
    CalibrationError,
    PressureSensor,
    ssc_kpa,
    ssc_volts,
    zero_offsets,
)
from tailctl.hal.rig import mock_buses, open_hardware
from tailctl.hal.valves import ValveBank, ValveState, guard_states, valve_openings


def test_mock_pcf8575_alternates_ports_and_reads_pin_levels() -> None:
    bus = MockI2CBus()
    chip = bus.attach(MockPCF8575(0x20))
    assert chip.latch == 0xFFFF
    bus.write(0x20, bytes([0x12, 0x34, 0x56]))  # third byte goes to P07–P00 again
    assert chip.latch == 0x3456
    chip.external_low = 0x0010  # something pulls P04 low
    chip.latch = 0xFFFF
    assert bus.read(0x20, 2) == bytes([0xEF, 0xFF])
    with pytest.raises(OSError) as err:
        bus.write(0x27, b"\xff\xff")
    assert err.value.errno == errno.EREMOTEIO


def test_pcf8575_shadow_starts_at_power_on_value() -> None:
    bus = MockI2CBus()
    bus.attach(MockPCF8575(0x20))
    drv = PCF8575(bus, 0x20)
    drv.set_pins(1 << 3, 0)  # one active-low valve on: the other 15 pins stay high
    assert bus.writes_to(0x20) == [bytes([0xF7, 0xFF])]


def test_pcf8575_retries_then_names_bus_and_address() -> None:
    bus = MockI2CBus()
    bus.attach(MockPCF8575(0x20))
    bus.faults.fail_next = 2
    drv = PCF8575(bus, 0x20, retries=3, retry_delay_s=0)
    drv.write_word(0x1234)
    assert drv.retried == 2 and drv.shadow == 0x1234
    absent = PCF8575(bus, 0x22, retries=3, retry_delay_s=0)
    with pytest.raises(ExpanderError, match=r"i2c-1 at 0x22: no answer after 4 attempts"):
        absent.write_word(0xFFFF)
    bus.faults.fail_next, bus.faults.fail_errno = 1, errno.EINVAL  # not a bus glitch: no retry
    with pytest.raises(ExpanderError, match="after 1 attempt "):
        drv.write_word(0)


def test_ad7606_decodes_big_endian_twos_complement() -> None:
    chips = [MockAD7606(range_v=5.0), MockAD7606(range_v=5.0)]
    spis = [MockSPIBus(0, cs, chip) for cs, chip in enumerate(chips)]
    chips[0].set_inputs([-5.0, -2.5, -0.0001, 0.0, 1.0, 2.5, 4.99, 5.5])
    chips[1].set_inputs(np.linspace(0.5, 4.5, 8))
    line = MockLine(on_rising=lambda: [c.convst() for c in chips])
    adc = AD7606(spis, range_v=5.0, convst=line)
    volts = adc.sample()
    assert spis[0].transfers[-1][1] == bytes(16)
    assert volts.shape == (2, 8)
    assert volts[0, 0] == -5.0 and volts[0, 7] == pytest.approx(5.0, abs=2e-4)  # clipped at +FS
    np.testing.assert_allclose(volts[0, 1:7], [-2.5, -0.0001, 0.0, 1.0, 2.5, 4.99], atol=5 / 32768)
    np.testing.assert_allclose(volts[1], np.linspace(0.5, 4.5, 8), atol=5 / 32768)
    assert line.history == [False, True]


def test_ad7606_converts_only_on_convst() -> None:
    chip = MockAD7606()
    line = MockLine(on_rising=chip.convst)
    adc = AD7606([MockSPIBus(0, 0, chip)], convst=line)
    chip.set_inputs([1.0] * 8)
    adc.sample()
    chip.set_inputs([2.0] * 8)
    assert adc.read_codes()[0, 0] == round(1.0 * 32768 / 5)  # still the held conversion
    assert adc.sample()[0, 0] == pytest.approx(2.0, abs=2e-4)


def test_ad7606_busy_timeout_and_dead_spi() -> None:
    stuck = MockLine(source=lambda: True)
    adc = AD7606(
        [MockSPIBus(0, 0, MockAD7606())], convst=MockLine(), busy=stuck, busy_timeout_s=1e-4
    )
    with pytest.raises(ADCError, match="BUSY still high"):
        adc.convert()
    spi = MockSPIBus(0, 1, MockAD7606())
    spi.faults.fail_next = 10
    with pytest.raises(ADCError, match=r"spidev0\.1: transfer failed after 3 attempts"):
        AD7606([spi]).read_codes()


def test_busy_on_expander_pin_is_waited_for() -> None:
    cfg = from_dict({"adc": {"busy": {"backend": "expander", "address": 0x21, "pin": 11}}})
    buses = mock_buses(cfg)
    with open_hardware(cfg, mock=buses) as hw:
        reading = hw.read()
    assert not reading.faults
    assert all(adc.conversions == 1 for adc in buses.adcs)
    np.testing.assert_allclose(reading.kpa, 101.325, atol=2.0)


def test_ssc_transfer_function() -> None:
    assert ssc_volts(0.0) == pytest.approx(0.5)
    assert ssc_volts(413.685) == pytest.approx(4.5)
    kpa = np.array([40.0, 101.325, 210.0])
    np.testing.assert_allclose(ssc_kpa(ssc_volts(kpa)), kpa)


def test_pressure_sensor_faults() -> None:
    cfg = Config().sensors
    sensor = PressureSensor(cfg)
    volts = np.full((2, 8), float(ssc_volts(101.325)))
    volts[0, 3] = 0.1  # open wire
    volts[1, 1] = 4.9  # short to supply
    faults = sensor.convert(volts).faults
    assert any(f.startswith("sensor 3 out of range: 0.100 V") for f in faults)
    assert any(f.startswith("sensor 9 out of range: 4.900 V") for f in faults)
    # One channel that never moves (a quiet sensor at rest) is healthy; a whole frame that
    # stops moving is an ADC that stopped converting.
    fresh = PressureSensor(cfg, adc_names=["ADC-A", "ADC-B"])
    steady = np.full((2, 8), 1.5)
    for i in range(cfg.frozen_samples):
        jitter = steady + (np.arange(1, 17).reshape(2, 8) * 1e-4 * (i % 2))
        jitter[0, 6] = 1.5  # channel 6 never moves
        jitter[1] = 1.5  # the second ADC returns the same frame every time
        reading = fresh.convert(jitter)
        if i < cfg.frozen_samples - 1:
            assert reading.faults == ()
    assert reading.faults == (
        f"ADC-B stopped converting: the same frame for {cfg.frozen_samples} samples (sensors 8, 9)",
    )
    jitter[1, 5] += 1e-4  # it converts again: healthy at once
    assert fresh.convert(jitter).faults == ()


def test_zero_calibration_refuses_channels_off_ambient() -> None:
    mean = np.full(10, 101.0)
    np.testing.assert_allclose(zero_offsets(mean, 101.325), -0.325)
    mean[7] = 130.0
    with pytest.raises(CalibrationError, match=r"channel 7 reads 130\.0 kPa"):
        zero_offsets(mean, 101.325)


def _bank() -> tuple[MockI2CBus, ValveBank, Config]:
    cfg = Config()
    bus = MockI2CBus()
    for a in (0x20, 0x21):
        bus.attach(MockPCF8575(a))
    bank = ValveBank(PCF8575(bus, 0x20), PCF8575(bus, 0x21), cfg.valves)
    return bus, bank, cfg


def test_valve_bank_words_and_bits() -> None:
    bus, bank, cfg = _bank()
    bank.open()
    states = [ValveState.HOLD] * 10
    states[0], states[9], states[4] = ValveState.INFLATE, ValveState.INFLATE, ValveState.DEFLATE
    bank.write(states)
    assert bus.chips[0x20].latch == 0xFFFF & ~(1 << 0) & ~(1 << 9)
    assert bus.chips[0x21].latch == 0xFFFF & ~(1 << 4)
    assert bank.bits == (1 << 0) | (1 << 9) | (1 << (10 + 4))
    inflate, deflate = valve_openings(cfg.valves, bus.chips[0x20].latch, bus.chips[0x21].latch)
    assert list(np.flatnonzero(inflate)) == [0, 9] and list(np.flatnonzero(deflate)) == [4]
    bank.close()
    assert bus.chips[0x20].latch == 0xFFFF and bus.chips[0x21].latch == 0xFFFF


def test_reversing_a_channel_shuts_it_in_between() -> None:
    bus, bank, cfg = _bank()
    bank.open()
    bank.set_channel(2, ValveState.INFLATE)
    bank.set_channel(2, ValveState.DEFLATE)
    bank.set_channel(2, ValveState.INFLATE)
    # Replay every latch change in bus order: channel 2 is never open both ways.
    latches = {0x20: 0xFFFF, 0x21: 0xFFFF}
    for _, address, data in bus.history:
        latches[address] = data[0] | data[1] << 8
        inflate, deflate = valve_openings(cfg.valves, latches[0x20], latches[0x21])
        assert not np.any(inflate & deflate)
    assert bank.states[2] is ValveState.INFLATE


def test_guard_blocks_flow_past_the_limits() -> None:
    limits = LimitsConfig(min_kpa=40.0, max_kpa=210.0)
    states = [ValveState.INFLATE] * 5 + [ValveState.DEFLATE] * 5
    kpa = np.array([100, 210, 220, 100, 100, 100, 40, 30, 100, 100], dtype=float)
    guarded = guard_states(states, kpa, limits)
    names = [s.name for s in guarded]
    assert names[:5] == ["INFLATE", "HOLD", "HOLD", "INFLATE", "INFLATE"]
    assert names[5:] == ["DEFLATE", "HOLD", "HOLD", "DEFLATE", "DEFLATE"]


def test_refresh_rewrites_unchanged_latches() -> None:
    bus, bank, _ = _bank()
    bank.open()
    bank.set_channel(1, ValveState.INFLATE)
    writes = len(bus.history)
    bank.write(bank.states)  # nothing changed: no transaction
    assert len(bus.history) == writes
    bus.chips[0x21].latch = 0x0000  # a glitch corrupted the deflate latch
    bank.write(bank.states, refresh=True)
    assert bus.chips[0x21].latch == 0xFFFF and bus.chips[0x20].latch == 0xFFFF & ~(1 << 1)
    bus.detach(0x21)
    with pytest.raises(ExpanderError, match="0x21"):
        bank.write(bank.states, refresh=True)


def test_a_mock_history_keeps_its_newest_entries_and_stays_bounded() -> None:
    """A daemon on the twin runs for hours: the histories must not grow without end."""
    from tailctl.hal.mock import KEPT

    bus = MockI2CBus()
    bus.attach(MockPCF8575(0x20))
    for i in range(2 * KEPT + 10):
        bus.write(0x20, bytes((i & 0xFF, 0xFF)))
    assert KEPT <= len(bus.history) < 2 * KEPT
    assert len(bus.chips[0x20].history) < 2 * KEPT
    newest = [data for _, _, data in bus.history[-3:]]
    assert newest == [bytes(((2 * KEPT + k) & 0xFF, 0xFF)) for k in (7, 8, 9)]
