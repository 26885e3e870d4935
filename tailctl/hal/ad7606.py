"""AD7606 driver: start a simultaneous conversion, wait for it, read N devices over SPI."""

from __future__ import annotations

import errno
import os
import time
from collections.abc import Callable, Sequence

import numpy as np

from tailctl.hal.bus import HardwareError, SPIBus
from tailctl.hal.lines import Line, NoLine

FRAME_BYTES = 16  # 8 channels × 16 bit, V1 first, big-endian two's complement
CONVERSION_S = 4e-6


class ADCError(HardwareError):
    """An ADC that failed to convert or to answer on SPI."""


def codes_to_volts(codes: np.ndarray, range_v: float) -> np.ndarray:
    return codes.astype(np.float64) * (range_v / 32768.0)


def decode_frame(frame: bytes) -> np.ndarray:
    return np.frombuffer(frame, dtype=">i2").astype(np.int64)


class AD7606:
    """Two (or N) AD7606 sharing CONVST, one chip select each."""

    def __init__(
        self,
        spis: Sequence[SPIBus],
        range_v: float = 5.0,
        convst: Line | None = None,
        busy: Line | None = None,
        reset: Line | None = None,
        oversampling: int = 0,
        busy_timeout_s: float = 1e-3,
        retries: int = 2,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.spis = list(spis)
        self.range_v = range_v
        self.convst = convst or NoLine()
        self.busy = busy or NoLine()
        self.reset_line = reset or NoLine()
        self.oversampling = oversampling
        self.busy_timeout_s = busy_timeout_s
        self.retries = retries
        self._clock = clock
        self._silence = bytes(FRAME_BYTES)
        self._externally_clocked = isinstance(self.convst, NoLine)
        self._busy_seen = not isinstance(self.busy, NoLine)

    def reset(self) -> None:
        """The RESET pulse the datasheet asks for after power-up."""
        self.reset_line.set(True)
        self.reset_line.set(False)

    def convert(self) -> None:
        """CONVST rising edge, then wait for BUSY to fall (or the datasheet's time)."""
        if self._externally_clocked:
            return
        self.convst.set(False)
        self.convst.set(True)
        wait = CONVERSION_S * (2**self.oversampling)
        if not self._busy_seen:
            end = self._clock() + wait
            while self._clock() < end:
                pass
            return
        deadline = self._clock() + self.busy_timeout_s
        while self.busy.get():
            if self._clock() > deadline:
                raise ADCError(
                    f"AD7606 BUSY still high {self.busy_timeout_s * 1e6:.0f} µs after CONVST"
                )

    def _read_frame(self, spi: SPIBus) -> bytes:
        for attempt in range(self.retries + 1):
            try:
                frame = spi.transfer(self._silence)
            except OSError as exc:
                if attempt == self.retries:
                    reason = os.strerror(exc.errno or errno.EIO)
                    raise ADCError(
                        f"AD7606 on spidev{spi.bus_number}.{spi.chip_select}: "
                        f"transfer failed after {attempt + 1} attempts ({reason})"
                    ) from exc
                continue
            if len(frame) != FRAME_BYTES:
                raise ADCError(
                    f"AD7606 on spidev{spi.bus_number}.{spi.chip_select}: "
                    f"{len(frame)} bytes read, expected {FRAME_BYTES}"
                )
            return frame
        raise AssertionError("unreachable")  # pragma: no cover

    def read_codes(self) -> np.ndarray:
        """Codes of the last conversion, shape (devices, 8)."""
        return np.stack([decode_frame(self._read_frame(spi)) for spi in self.spis])

    def sample(self) -> np.ndarray:
        """Convert and read: input volts, shape (devices, 8)."""
        self.convert()
        return codes_to_volts(self.read_codes(), self.range_v)

    def close(self) -> None:
        for line in (self.convst, self.busy, self.reset_line):
            line.close()
        for spi in self.spis:
            spi.close()
