"""Byte-accurate emulations of the PCF8575 and AD7606 behind mock I²C and SPI buses.

Mocks are instance-scoped (no class-level registries) and keep timestamped histories, so a
test asserts on exactly the bytes a driver sent; a history keeps its newest `KEPT` entries,
so a daemon on the twin (`tailctl run --sim`) does not grow for as long as it runs. The
digital twin in `tailctl.sim` reads the expanders' latches and drives the ADCs' input volts
through the same objects.
"""

from __future__ import annotations

import errno
import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TypeVar

import numpy as np

from tailctl.hal.imu import Attitude, angle_packet

Clock = Callable[[], float]
T = TypeVar("T")

#: Entries a history keeps: 1000 s of valve writes at 50 Hz, a few MB.
KEPT = 50_000


class Journal(list[T]):
    """A list that forgets its oldest entries beyond `KEPT` (trimmed in batches, so an
    append stays O(1) amortised); otherwise a plain list for the tests that read it."""

    def append(self, item: T) -> None:
        super().append(item)
        if len(self) >= 2 * KEPT:
            del self[:-KEPT]


def _nack(bus_number: int, address: int) -> OSError:
    return OSError(
        errno.EREMOTEIO, os.strerror(errno.EREMOTEIO), f"i2c-{bus_number}@{address:#04x}"
    )


@dataclass
class FaultPlan:
    """Faults a mock bus injects: a NACK on every Nth transfer, or the next few transfers."""

    nack_every: int = 0
    fail_next: int = 0
    fail_errno: int = errno.EREMOTEIO
    transfers: int = 0

    def check(self) -> int | None:
        """Count one transfer; return the errno it fails with, or None."""
        self.transfers += 1
        if self.fail_next > 0:
            self.fail_next -= 1
            return self.fail_errno
        if self.nack_every and self.transfers % self.nack_every == 0:
            return errno.EREMOTEIO
        return None


class MockPCF8575:
    """A PCF8575: 16 quasi-bidirectional pins, power-on latch 0xFFFF.

    A write transaction is a stream of data bytes that alternate P07–P00, P17–P10, P07–P00…;
    each completed pair updates the latch. A read returns pin levels: a pin latched high is
    a weak pull-up, so anything wired to it (``external_low``) pulls it low.
    """

    def __init__(self, address: int, clock: Clock = time.monotonic) -> None:
        self.address = address
        self.latch = 0xFFFF
        self.external_low = 0x0000
        # Pins driven from outside (an ADC's BUSY output): pin → level now.
        self.drivers: dict[int, Callable[[], bool]] = {}
        self.history: Journal[tuple[float, int]] = Journal()
        self.on_change: list[Callable[[int, int], None]] = []
        self._clock = clock

    def receive(self, data: bytes) -> None:
        lo: int | None = None
        for i, byte in enumerate(data):
            if i % 2 == 0:
                lo = byte
                continue
            assert lo is not None
            self._latch_word(lo | (byte << 8))
        # A trailing odd byte drives P07–P00 only; P17–P10 keep their value.
        if len(data) % 2 == 1:
            self._latch_word((self.latch & 0xFF00) | data[-1])

    def _latch_word(self, word: int) -> None:
        old = self.latch
        self.latch = word
        self.history.append((self._clock(), word))
        if word != old:
            for callback in self.on_change:
                callback(old, word)

    def pin_levels(self) -> int:
        levels = self.latch & ~self.external_low & 0xFFFF
        for pin, level in self.drivers.items():
            # A quasi-bidirectional pin latched high is only a weak pull-up: a driver wins.
            if self.latch >> pin & 1 and not level():
                levels &= ~(1 << pin)
        return levels

    def transmit(self, length: int) -> bytes:
        levels = self.pin_levels()
        pair = bytes((levels & 0xFF, levels >> 8))
        return bytes(pair[i % 2] for i in range(length))


class MockI2CBus:
    """An I²C bus carrying emulated chips; an address with no chip NACKs like real hardware."""

    def __init__(self, bus_number: int = 1, clock: Clock = time.monotonic) -> None:
        self.bus_number = bus_number
        self.chips: dict[int, MockPCF8575] = {}
        self.faults = FaultPlan()
        self.history: Journal[tuple[float, int, bytes]] = Journal()
        self.closed = False
        self._clock = clock

    def attach(self, chip: MockPCF8575) -> MockPCF8575:
        self.chips[chip.address] = chip
        return chip

    def detach(self, address: int) -> None:
        self.chips.pop(address, None)

    def _chip(self, address: int) -> MockPCF8575:
        if self.closed:
            raise OSError(errno.EBADF, "bus closed")
        failure = self.faults.check()
        if failure is not None:
            raise OSError(failure, os.strerror(failure), f"i2c-{self.bus_number}@{address:#04x}")
        chip = self.chips.get(address)
        if chip is None:
            raise _nack(self.bus_number, address)
        return chip

    def write(self, address: int, data: bytes) -> None:
        chip = self._chip(address)
        self.history.append((self._clock(), address, bytes(data)))
        chip.receive(bytes(data))

    def read(self, address: int, length: int) -> bytes:
        return self._chip(address).transmit(length)

    def writes_to(self, address: int) -> list[bytes]:
        return [data for _, addr, data in self.history if addr == address]

    def close(self) -> None:
        self.closed = True


class MockAD7606:
    """An AD7606: 8 simultaneously sampled channels, 16-bit two's complement, ±5 V or ±10 V.

    A CONVST rising edge samples all inputs and holds BUSY high for the conversion time; a
    serial read clocks out V1…V8 big-endian. With ``external_convst`` the chip is clocked from
    outside the Pi, so every read finds a fresh conversion. ``noise_v`` is the conversion
    noise (rms volts; `lsb_v` for LSB), ``stopped`` a chip that no longer converts and hands
    out its last frame on every read.
    """

    CONVERSION_S = 4e-6

    def __init__(
        self,
        range_v: float = 5.0,
        oversampling: int = 0,
        clock: Clock = time.monotonic,
        external_convst: bool = False,
    ) -> None:
        self.range_v = range_v
        self.oversampling = oversampling
        self.external_convst = external_convst
        self.inputs = np.zeros(8)
        self.noise_v = 0.0
        self.rng = np.random.default_rng(0)
        self.stopped = False
        self.conversions = 0
        self._codes = np.zeros(8, dtype=np.int64)
        self._busy_until = 0.0
        self._clock = clock

    @property
    def lsb_v(self) -> float:
        return self.range_v / 32768.0

    def set_input_volts(self, channel: int, volts: float) -> None:
        self.inputs[channel] = volts

    def set_inputs(self, volts: Sequence[float]) -> None:
        self.inputs[:] = volts

    def volts_to_codes(self, volts: np.ndarray) -> np.ndarray:
        codes = np.round(np.asarray(volts) * 32768.0 / self.range_v)
        return np.clip(codes, -32768, 32767).astype(np.int64)

    def convst(self) -> None:
        """A rising edge on CONVST: sample every input now."""
        if self.stopped:
            return
        sampled = self.inputs
        if self.noise_v:
            sampled = sampled + self.rng.normal(0.0, self.noise_v, 8)
        self._codes = self.volts_to_codes(sampled)
        self.conversions += 1
        self._busy_until = self._clock() + self.CONVERSION_S * (2**self.oversampling)

    @property
    def busy(self) -> bool:
        return self._clock() < self._busy_until

    def transmit(self, length: int) -> bytes:
        if self.external_convst:
            self.convst()
        words = (self._codes & 0xFFFF).astype(">u2").tobytes()
        return bytes(words[i % 16] for i in range(length))


@dataclass
class MockSPIBus:
    """One chip select of an SPI bus, carrying one emulated AD7606."""

    bus_number: int
    chip_select: int
    chip: MockAD7606 | None
    faults: FaultPlan = field(default_factory=FaultPlan)
    transfers: Journal[tuple[float, bytes]] = field(default_factory=Journal)
    clock: Clock = time.monotonic
    closed: bool = False

    def transfer(self, data: bytes) -> bytes:
        if self.closed:
            raise OSError(errno.EBADF, "bus closed")
        failure = self.faults.check()
        if failure is not None:
            raise OSError(
                failure, os.strerror(failure), f"spidev{self.bus_number}.{self.chip_select}"
            )
        self.transfers.append((self.clock(), bytes(data)))
        if self.chip is None:
            # Nothing drives MISO: the line floats high.
            return b"\xff" * len(data)
        return self.chip.transmit(len(data))

    def close(self) -> None:
        self.closed = True


class MockLine:
    """A GPIO line of the Pi (gpiod backend) wired to emulated chips."""

    def __init__(
        self, on_rising: Callable[[], None] | None = None, source: Callable[[], bool] | None = None
    ) -> None:
        self.level = False
        self.history: Journal[bool] = Journal()
        self._on_rising = on_rising
        self._source = source

    def set(self, high: bool) -> None:
        if high and not self.level and self._on_rising is not None:
            self._on_rising()
        self.level = high
        self.history.append(high)

    def get(self) -> bool:
        return self._source() if self._source is not None else self.level

    def close(self) -> None:
        pass


class MockSerialIMU:
    """A WitMotion IMU on a serial port: angle packets at ``rate_hz`` from ``attitude()``."""

    def __init__(
        self,
        attitude: Callable[[], tuple[float, float, float]],
        rate_hz: float = 100.0,
        clock: Clock = time.monotonic,
    ) -> None:
        self._attitude = attitude
        self._period = 1.0 / rate_hz
        self._clock = clock
        self._start = clock()
        self._pending = bytearray()
        self.corrupt_every = 0
        self.silent = False  # a dead IMU or a broken RX line
        self.sent = 0
        self.closed = False

    def _produce(self) -> None:
        # Sample n is due at start + n·period (computed, so the rate never drifts).
        due = math.floor((self._clock() - self._start) / self._period + 1e-9) + 1
        while self.sent < due and not self.silent:
            packet = bytearray(angle_packet(Attitude(*self._attitude())))
            self.sent += 1
            if self.corrupt_every and self.sent % self.corrupt_every == 0:
                packet[5] ^= 0xFF
            self._pending += packet

    @property
    def in_waiting(self) -> int:
        self._produce()
        return len(self._pending)

    def read(self, size: int = 1) -> bytes:
        self._produce()
        out = bytes(self._pending[:size])
        del self._pending[:size]
        return out

    def close(self) -> None:
        self.closed = True
