"""Shared fixtures: the stand-in board behind the real-bus adapters."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from tailctl.config import Config
from tailctl.hal.rig import MockBuses, mock_buses

STANDINS = Path(__file__).parent / "standins"


@pytest.fixture
def board(monkeypatch: pytest.MonkeyPatch) -> MockBuses:
    """A default-wired board reached through stand-in smbus2/spidev modules."""
    monkeypatch.syspath_prepend(str(STANDINS))
    for name in ("smbus2", "spidev", "standin_board"):
        monkeypatch.delitem(sys.modules, name, raising=False)
    import standin_board

    return standin_board.install(mock_buses(Config()))
