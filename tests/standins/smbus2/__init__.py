"""Stand-in for smbus2: `SMBus.i2c_rdwr` with `i2c_msg` objects, routed to the test board."""

from __future__ import annotations

import standin_board as _board


class i2c_msg:
    def __init__(self, address: int, data: list[int] | None, length: int, read: bool) -> None:
        self.addr = address
        self.buf = list(data) if data is not None else [0] * length
        self.len = length
        self.is_read = read

    @staticmethod
    def write(address: int, data: list[int]) -> i2c_msg:
        return i2c_msg(address, data, len(data), read=False)

    @staticmethod
    def read(address: int, length: int) -> i2c_msg:
        return i2c_msg(address, None, length, read=True)

    def __iter__(self):
        return iter(self.buf)


class SMBus:
    def __init__(self, bus: int) -> None:
        b = _board.board()
        if b.i2c.bus_number != bus:
            raise FileNotFoundError(2, f"No such file or directory: '/dev/i2c-{bus}'")
        self._bus = b.i2c
        _board.OPENED.append(f"i2c-{bus}")

    def i2c_rdwr(self, *messages: i2c_msg) -> None:
        for msg in messages:
            if msg.is_read:
                msg.buf = list(self._bus.read(msg.addr, msg.len))
            else:
                self._bus.write(msg.addr, bytes(msg.buf))

    def close(self) -> None:
        _board.OPENED.append("i2c-closed")
