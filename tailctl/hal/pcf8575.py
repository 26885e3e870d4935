"""PCF8575 16-bit I/O expander driver.

The chip has no registers: a write is two raw data bytes (P07–P00, then P17–P10) and a read
returns pin levels, not the latch. The driver therefore keeps a shadow of the latch that
starts at the power-on value 0xFFFF and always writes whole words from it.
"""

from __future__ import annotations

import errno
import os
import time
from collections.abc import Callable

from tailctl.hal.bus import HardwareError, I2CBus

POWER_ON = 0xFFFF
RETRYABLE = frozenset({errno.EREMOTEIO, errno.EIO, errno.ETIMEDOUT, errno.EAGAIN})


class ExpanderError(HardwareError):
    """An expander that kept failing past its retries."""

    def __init__(self, bus_number: int, address: int, attempts: int, cause: OSError) -> None:
        reason = os.strerror(cause.errno) if cause.errno else str(cause)
        super().__init__(
            f"PCF8575 on i2c-{bus_number} at {address:#04x}: no answer after {attempts} "
            f"attempt{'s' if attempts != 1 else ''} ({reason})"
        )
        self.bus_number = bus_number
        self.address = address


class PCF8575:
    """One expander: whole-word writes from a shadow register, bounded retries on NACK."""

    def __init__(
        self,
        bus: I2CBus,
        address: int,
        retries: int = 3,
        retry_delay_s: float = 200e-6,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        self.bus = bus
        self.address = address
        self.retries = retries
        self.retry_delay_s = retry_delay_s
        self.shadow = POWER_ON
        self.retried = 0
        self._sleep = sleep

    def _attempt(self, action: Callable[[], bytes | None]) -> bytes | None:
        attempts = self.retries + 1
        for attempt in range(attempts):
            try:
                return action()
            except OSError as exc:
                if exc.errno not in RETRYABLE or attempt == attempts - 1:
                    raise ExpanderError(
                        self.bus.bus_number, self.address, attempt + 1, exc
                    ) from exc
                self.retried += 1
                if self.retry_delay_s:
                    self._sleep(self.retry_delay_s)
        raise AssertionError("unreachable")  # pragma: no cover

    def write_word(self, word: int) -> None:
        """Latch ``word`` on P17–P00; the shadow follows only once the chip has taken it."""
        data = bytes((word & 0xFF, (word >> 8) & 0xFF))
        self._attempt(lambda: self.bus.write(self.address, data))
        self.shadow = word & 0xFFFF

    def set_pins(self, mask: int, levels: int) -> None:
        """Change the pins in ``mask`` to ``levels``, keeping every other pin as latched."""
        word = (self.shadow & ~mask) | (levels & mask)
        if word != self.shadow:
            self.write_word(word)

    def read_pins(self) -> int:
        data = self._attempt(lambda: self.bus.read(self.address, 2))
        assert data is not None
        return data[0] | (data[1] << 8)
