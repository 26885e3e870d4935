"""Stand-in for spidev: `SpiDev.open/xfer2`, routed to the test board's AD7606 chips."""

from __future__ import annotations

import standin_board as _board


class SpiDev:
    def __init__(self) -> None:
        self.mode = 0
        self.max_speed_hz = 0
        self._spi = None

    def open(self, bus: int, device: int) -> None:
        for spi in _board.board().spi:
            if (spi.bus_number, spi.chip_select) == (bus, device):
                self._spi = spi
                _board.OPENED.append(f"spidev{bus}.{device}")
                return
        raise FileNotFoundError(2, f"No such file or directory: '/dev/spidev{bus}.{device}'")

    def xfer2(self, data: list[int]) -> list[int]:
        assert self._spi is not None, "xfer2 before open"
        assert self.mode in (2, 3), f"AD7606 needs SPI mode 2 or 3, got {self.mode}"
        return list(self._spi.transfer(bytes(data)))

    def close(self) -> None:
        pass
