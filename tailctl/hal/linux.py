"""The real buses: smbus2 for I²C (raw `i2c_rdwr` messages) and spidev for SPI.

Imported only when the config asks for real hardware, so a laptop without spidev can still
run everything against the mock buses.
"""

from __future__ import annotations

import errno
import os
from typing import Any

from tailctl.hal.bus import HardwareError


def _open_error(device: str, exc: OSError, hint: str) -> HardwareError:
    reason = os.strerror(exc.errno) if exc.errno else str(exc)
    extra = f" — {hint}" if exc.errno in (errno.ENOENT, errno.EACCES) else ""
    return HardwareError(f"cannot open {device}: {reason}{extra}")


class SMBusI2C:
    """One `SMBus` per bus; every transaction is a raw message (no register byte)."""

    def __init__(self, bus_number: int) -> None:
        try:
            from smbus2 import SMBus, i2c_msg
        except ImportError as exc:
            raise HardwareError("the real I²C bus needs smbus2 (pip install smbus2)") from exc
        self.bus_number = bus_number
        self._msg = i2c_msg
        try:
            self._bus: Any = SMBus(bus_number)
        except OSError as exc:
            raise _open_error(
                f"/dev/i2c-{bus_number}",
                exc,
                "enable I²C (raspi-config → Interface Options) and join group i2c",
            ) from exc

    def write(self, address: int, data: bytes) -> None:
        self._bus.i2c_rdwr(self._msg.write(address, list(data)))

    def read(self, address: int, length: int) -> bytes:
        msg = self._msg.read(address, length)
        self._bus.i2c_rdwr(msg)
        return bytes(list(msg))

    def close(self) -> None:
        self._bus.close()


class SpiDevSPI:
    """One spidev chip select, opened with the configured mode and clock."""

    def __init__(self, bus_number: int, chip_select: int, mode: int, max_speed_hz: int) -> None:
        try:
            import spidev
        except ImportError as exc:
            raise HardwareError("the real SPI bus needs spidev (Linux only)") from exc
        self.bus_number = bus_number
        self.chip_select = chip_select
        self._spi: Any = spidev.SpiDev()
        try:
            self._spi.open(bus_number, chip_select)
        except OSError as exc:
            raise _open_error(
                f"/dev/spidev{bus_number}.{chip_select}",
                exc,
                "enable SPI (raspi-config → Interface Options) and join group spi",
            ) from exc
        self._spi.mode = mode
        self._spi.max_speed_hz = max_speed_hz

    def transfer(self, data: bytes) -> bytes:
        return bytes(self._spi.xfer2(list(data)))

    def close(self) -> None:
        self._spi.close()
