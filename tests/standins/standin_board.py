"""The emulated board that the stand-in smbus2 and spidev modules talk to.

Tests put `tests/standins` first on sys.path, so the real-bus adapters in
`tailctl.hal.linux` import these modules instead of the real ones and drive byte-accurate
chips. A test installs a board with `install(mock_buses(cfg))`.
"""

from __future__ import annotations

from tailctl.hal.rig import MockBuses

BOARD: MockBuses | None = None
OPENED: list[str] = []


def install(buses: MockBuses) -> MockBuses:
    global BOARD
    BOARD = buses
    OPENED.clear()
    return buses


def board() -> MockBuses:
    if BOARD is None:
        raise FileNotFoundError(2, "No such file or directory (no stand-in board installed)")
    return BOARD
