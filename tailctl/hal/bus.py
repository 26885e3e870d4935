"""The two bus protocols every driver speaks, and the errors they raise.

Drivers see only these: a real adapter (smbus2, spidev) or a mock bus carrying emulated chips
satisfies the same protocol, so nothing above the driver knows which one it has.
"""

from __future__ import annotations

import errno
from typing import Protocol, runtime_checkable

EREMOTEIO = errno.EREMOTEIO  # 121: the Linux I²C core's errno for a NACK


@runtime_checkable
class I2CBus(Protocol):
    """Raw I²C transactions to a 7-bit address (no register byte)."""

    bus_number: int

    def write(self, address: int, data: bytes) -> None: ...

    def read(self, address: int, length: int) -> bytes: ...

    def close(self) -> None: ...


@runtime_checkable
class SPIBus(Protocol):
    """Full-duplex SPI transfers on one chip select of one bus."""

    bus_number: int
    chip_select: int

    def transfer(self, data: bytes) -> bytes: ...

    def close(self) -> None: ...


class HardwareError(RuntimeError):
    """A device that stays unreachable after its retries; the message names bus and address."""
