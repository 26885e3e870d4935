"""Builds the hardware from the config: real buses on the Pi, or the mock rig in tests.

`open_hardware` is the one place that chooses a backend (config or `--mock`, never an
import-time guess). The mock rig is a set of emulated chips wired like the real board:
CONVST from an expander pin or a GPIO line reaches both ADCs, sensors sit at ambient until
something (the digital twin, a test) drives their input volts.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from tailctl.config import N_CHANNELS, Config, LineConfig
from tailctl.hal.ad7606 import AD7606
from tailctl.hal.bus import I2CBus, SPIBus
from tailctl.hal.closing import Closing
from tailctl.hal.lines import ExpanderPinLine, GpiodLine, Line, NoLine
from tailctl.hal.mock import MockAD7606, MockI2CBus, MockLine, MockPCF8575, MockSPIBus
from tailctl.hal.pcf8575 import PCF8575
from tailctl.hal.pressure import PressureReading, PressureSensor, load_offsets, ssc_volts
from tailctl.hal.valves import ValveBank

SENSOR_NOISE_KPA = 0.3
LINE_ROLES = ("convst", "busy", "reset")


def expander_addresses(cfg: Config) -> list[int]:
    addresses = [cfg.valves.inflate_address, cfg.valves.deflate_address]
    for role in LINE_ROLES:
        line: LineConfig = getattr(cfg.adc, role)
        if line.backend == "expander":
            addresses.append(line.address)
    return sorted(set(addresses))


@dataclass
class MockBuses:
    """The emulated chips of one rig, for a twin or a test to drive and inspect.

    The sensors sit in front of the ADC inputs: ``sensor_offsets_kpa`` is each one's zero
    error, and a channel in ``stuck_kpa`` reads as if its chamber stayed at that pressure
    whatever it does (a stuck sensor, or one whose line is blocked).
    """

    i2c: MockI2CBus
    spi: list[MockSPIBus]
    expanders: dict[int, MockPCF8575]
    adcs: list[MockAD7606]
    lines: dict[str, MockLine] = field(default_factory=dict)
    sensor_offsets_kpa: np.ndarray = field(default_factory=lambda: np.zeros(N_CHANNELS))
    stuck_kpa: dict[int, float] = field(default_factory=dict)

    def set_sensor_kpa(self, cfg: Config, kpa: np.ndarray) -> None:
        """Drive each channel's ADC input with the SSC output for ``kpa``."""
        seen = np.array(kpa, dtype=float)
        for k, stuck in self.stuck_kpa.items():
            seen[k] = stuck
        seen += self.sensor_offsets_kpa
        volts = ssc_volts(seen, cfg.sensors.supply_v, cfg.sensors.full_scale_kpa)
        for k, ch in enumerate(cfg.sensors.map):
            self.adcs[ch.device].inputs[ch.channel] = volts[k]


def _rising(line: LineConfig, pin: int, action: Callable[[], None]):
    bit = 1 << pin

    def on_change(old: int, new: int) -> None:
        before, after = bool(old & bit) != line.active_low, bool(new & bit) != line.active_low
        if after and not before:
            action()

    return on_change


def mock_buses(cfg: Config, seed: int = 0) -> MockBuses:
    i2c = MockI2CBus(cfg.i2c.bus)
    expanders = {a: i2c.attach(MockPCF8575(a)) for a in expander_addresses(cfg)}
    adcs = [
        MockAD7606(
            range_v=cfg.adc.range_v,
            oversampling=cfg.adc.oversampling,
            external_convst=cfg.adc.convst.backend == "none",
        )
        for _ in cfg.adc.devices
    ]
    noise_v = float(ssc_volts(SENSOR_NOISE_KPA, cfg.sensors.supply_v, cfg.sensors.full_scale_kpa))
    noise_v -= float(ssc_volts(0.0, cfg.sensors.supply_v, cfg.sensors.full_scale_kpa))
    for i, adc in enumerate(adcs):
        adc.noise_v = noise_v
        adc.rng = np.random.default_rng(seed + i)
    spi = [MockSPIBus(d.bus, d.cs, adc) for d, adc in zip(cfg.adc.devices, adcs, strict=True)]
    buses = MockBuses(i2c=i2c, spi=spi, expanders=expanders, adcs=adcs)

    def convert_all() -> None:
        for adc in adcs:
            adc.convst()

    def any_busy() -> bool:
        return any(adc.busy for adc in adcs)

    convst, busy = cfg.adc.convst, cfg.adc.busy
    if convst.backend == "expander":
        expanders[convst.address].on_change.append(_rising(convst, convst.pin, convert_all))
    elif convst.backend == "gpiod":
        buses.lines["convst"] = MockLine(on_rising=convert_all)
    if busy.backend == "expander":
        # BUSY high while converting; the expander pin reads the level it drives.
        expanders[busy.address].drivers[busy.pin] = lambda: any_busy() != busy.active_low
    elif busy.backend == "gpiod":
        buses.lines["busy"] = MockLine(source=any_busy)
    if cfg.adc.reset.backend == "gpiod":
        buses.lines["reset"] = MockLine()
    buses.set_sensor_kpa(cfg, np.full(len(cfg.sensors.map), cfg.sensors.ambient_kpa))
    return buses


GpioFactory = Callable[[str, LineConfig], Line]


class Hardware(Closing):
    """Valves, ADCs and sensors of one rig, opened with every valve off."""

    def __init__(
        self,
        cfg: Config,
        i2c: I2CBus,
        spis: list[SPIBus],
        gpio: GpioFactory,
    ) -> None:
        self.cfg = cfg
        self.i2c = i2c
        retry_delay_s = cfg.i2c.retry_delay_us * 1e-6
        self.expanders = {
            a: PCF8575(i2c, a, retries=cfg.i2c.retries, retry_delay_s=retry_delay_s)
            for a in expander_addresses(cfg)
        }
        self.valves = ValveBank(
            self.expanders[cfg.valves.inflate_address],
            self.expanders[cfg.valves.deflate_address],
            cfg.valves,
        )
        lines: dict[str, Line] = {}
        for role in LINE_ROLES:
            line_cfg: LineConfig = getattr(cfg.adc, role)
            if line_cfg.backend == "expander":
                lines[role] = ExpanderPinLine(
                    self.expanders[line_cfg.address], line_cfg.pin, line_cfg.active_low
                )
            elif line_cfg.backend == "gpiod":
                lines[role] = gpio(role, line_cfg)
            else:
                lines[role] = NoLine()
        self.adc = AD7606(
            spis,
            range_v=cfg.adc.range_v,
            convst=lines["convst"],
            busy=lines["busy"],
            reset=lines["reset"],
            oversampling=cfg.adc.oversampling,
            busy_timeout_s=cfg.adc.busy_timeout_us * 1e-6,
        )
        offsets = None
        if cfg.sensors.calibration_file:
            offsets = load_offsets(cfg.resolve(cfg.sensors.calibration_file))
        names = [f"AD7606 on spidev{d.bus}.{d.cs}" for d in cfg.adc.devices]
        self.sensors = PressureSensor(cfg.sensors, offsets, names)
        self._open = False
        self._closed = False

    def open(self) -> Hardware:
        # The latches survive a crash of whoever ran before: the first write shuts every valve.
        self.valves.open()
        self._open = True
        self.adc.reset()
        return self

    def read(self) -> PressureReading:
        return self.sensors.convert(self.adc.sample())

    def close(self) -> None:
        """Valves off first; the buses are released even if that fails. Idempotent."""
        if self._closed:
            return
        self._closed = True
        try:
            if self._open:
                self.valves.close()
        finally:
            self._open = False
            self.adc.close()
            self.i2c.close()


@dataclass
class BusSet:
    """The raw buses of a rig, before any driver: what `Hardware` and the HIL probes use."""

    i2c: I2CBus
    spis: list[SPIBus]
    gpio: GpioFactory


def mock_bus_set(buses: MockBuses) -> BusSet:
    def mock_gpio(role: str, _line: LineConfig) -> Line:
        return buses.lines[role]

    return BusSet(buses.i2c, list(buses.spi), mock_gpio)


def real_bus_set(cfg: Config) -> BusSet:
    from tailctl.hal.linux import SMBusI2C, SpiDevSPI

    i2c = SMBusI2C(cfg.i2c.bus)
    try:
        spis: list[SPIBus] = [
            SpiDevSPI(d.bus, d.cs, cfg.adc.spi_mode, cfg.adc.spi_hz) for d in cfg.adc.devices
        ]
    except BaseException:
        i2c.close()
        raise

    def real_gpio(role: str, line: LineConfig) -> Line:
        return GpiodLine(line, output=role != "busy")

    return BusSet(i2c, spis, real_gpio)


def open_on(cfg: Config, bus_set: BusSet) -> Hardware:
    """Drivers on ``bus_set``, opened (valves off); the buses are released if that fails."""
    hw = Hardware(cfg, bus_set.i2c, bus_set.spis, bus_set.gpio)
    try:
        return hw.open()
    except BaseException:
        hw.close()
        raise


def open_hardware(cfg: Config, mock: MockBuses | None = None) -> Hardware:
    """Open the rig the config names; ``mock`` (or backend "mock") uses emulated chips."""
    if mock is None and cfg.hardware.backend == "mock":
        mock = mock_buses(cfg)
    return open_on(cfg, mock_bus_set(mock) if mock is not None else real_bus_set(cfg))
