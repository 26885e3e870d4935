"""The bench verbs through the real-bus adapters, with stand-in smbus2/spidev on sys.path.

Nothing above the bus is replaced: `tailctl.hal.linux` opens "/dev/i2c-1" and "spidev0.x"
through the stand-ins, which carry the emulated PCF8575 and AD7606 chips of `board`.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from tailctl.cli import main
from tailctl.config import Config
from tailctl.hal.pressure import ssc_volts
from tailctl.hal.rig import MockBuses

ALL_OFF = bytes([0xFF, 0xFF])
VALVE_PINS = 0x03FF


def words(board: MockBuses, address: int) -> list[int]:
    return [d[0] | d[1] << 8 for d in board.i2c.writes_to(address)]


def test_valves_set_sends_exact_bytes(board: MockBuses) -> None:
    import standin_board

    assert main(["valves", "set", "3", "inflate", "--for", "0", "--no-guard"]) == 0
    assert {"i2c-1", "spidev0.0", "spidev0.1"} <= set(standin_board.OPENED)
    to_inflate = board.i2c.writes_to(0x20)
    assert [w for w in to_inflate if w != ALL_OFF] == [bytes([0xF7, 0xFF])]
    assert to_inflate[0] == ALL_OFF and to_inflate[-1] == ALL_OFF
    assert set(board.i2c.writes_to(0x21)) == {ALL_OFF}


def test_valves_set_with_guard_never_touches_deflate_valves(board: MockBuses) -> None:
    assert main(["valves", "set", "3", "inflate", "--for", "0.1"]) == 0
    assert bytes([0xF7, 0xFF]) in board.i2c.writes_to(0x20)
    deflate = words(board, 0x21)
    assert all(w & VALVE_PINS == VALVE_PINS for w in deflate)  # only CONVST (pin 10) toggles
    assert any(w & (1 << 10) == 0 for w in deflate)
    assert board.i2c.writes_to(0x21)[-1] == ALL_OFF


def test_sensors_read_converts_known_codes(
    board: MockBuses, capsys: pytest.CaptureFixture[str]
) -> None:
    cfg = Config()
    kpa = np.array([40.0, 55.5, 80.0, 101.325, 120.0, 150.0, 175.25, 190.0, 205.0, 209.9])
    for adc in board.adcs:
        adc.noise_v = 0.0
    board.set_sensor_kpa(cfg, kpa)
    assert main(["sensors", "read", "--json", "--count", "3", "--rate", "100"]) == 0
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert len(rows) == 3
    for row in rows:
        assert row["faults"] == []
        np.testing.assert_allclose(row["kpa"], kpa, atol=0.05)
        np.testing.assert_allclose(row["volts"], ssc_volts(kpa), atol=5 / 32768 + 1e-5)
    assert rows[1]["t"] > rows[0]["t"]


def test_sensors_read_reports_faults_with_exit_1(
    board: MockBuses, capsys: pytest.CaptureFixture[str]
) -> None:
    board.adcs[0].inputs[2] = 0.05  # sensor 2 unplugged
    assert main(["sensors", "read"]) == 1
    assert "fault: sensor 2 out of range: 0.05" in capsys.readouterr().out


def test_nack_on_every_third_transfer_is_retried(board: MockBuses) -> None:
    board.i2c.faults.nack_every = 3
    assert main(["valves", "set", "3", "inflate", "--for", "0.1"]) == 0
    assert main(["sensors", "read", "--count", "5", "--rate", "100"]) == 0
    assert main(["valves", "off"]) == 0
    assert board.i2c.faults.transfers > 20
    assert board.expanders[0x20].latch == 0xFFFF and board.expanders[0x21].latch == 0xFFFF


def test_absent_expander_is_one_line_error(
    board: MockBuses, capsys: pytest.CaptureFixture[str]
) -> None:
    board.i2c.detach(0x21)
    assert main(["valves", "off"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [
        "tailctl: hardware error: PCF8575 on i2c-1 at 0x21: no answer after 4 attempts "
        "(Remote I/O error)"
    ]
    assert board.expanders[0x20].latch == 0xFFFF  # the expander that answers was still shut


@pytest.mark.parametrize(
    "argv",
    [
        ["valves", "off"],
        ["valves", "set", "2", "deflate", "--for", "0.05"],
        ["valves", "set", "7", "inflate", "--for", "0.05", "--no-guard"],
        ["valves", "test", "--yes"],
        ["sensors", "read", "--count", "2", "--rate", "100"],
        ["sensors", "calibrate", "--seconds", "0.1"],
    ],
)
def test_valves_off_first_and_last(
    board: MockBuses, argv: list[str], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr("tailctl.commands.valves.CLICK_S", 0.005)
    if argv[:2] == ["sensors", "calibrate"]:
        argv = [*argv, "--out", str(tmp_path / "cal.json")]
    assert main(argv) == 0
    history = board.i2c.history
    assert [(a, d) for _, a, d in history[:2]] == [(0x20, ALL_OFF), (0x21, ALL_OFF)]
    assert board.i2c.writes_to(0x20)[-1] == ALL_OFF
    assert board.i2c.writes_to(0x21)[-1] == ALL_OFF


def test_valves_test_clicks_every_valve(board: MockBuses, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr("tailctl.commands.valves.CLICK_S", 0.0)
    assert main(["valves", "test", "--yes"]) == 0
    energised = {(0x20, p) for w in words(board, 0x20) for p in range(10) if not w >> p & 1}
    energised |= {(0x21, p) for w in words(board, 0x21) for p in range(10) if not w >> p & 1}
    assert energised == {(a, p) for a in (0x20, 0x21) for p in range(10)}


def test_valves_test_needs_confirmation(board: MockBuses) -> None:
    assert main(["valves", "test"]) == 2
    assert board.i2c.history == []


class Interrupt:
    """An SPI transfer that is interrupted on its nth call (Ctrl-C, or a crash)."""

    def __init__(self, spi, nth: int, exc: BaseException) -> None:
        self.spi, self.nth, self.exc, self.calls = spi, nth, exc, 0
        self.transfer_real = spi.transfer

    def __call__(self, data: bytes) -> bytes:
        self.calls += 1
        if self.calls == self.nth:
            raise self.exc
        return self.transfer_real(data)


def test_ctrl_c_and_crash_leave_all_valves_off(
    board: MockBuses, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(board.spi[0], "transfer", Interrupt(board.spi[0], 3, KeyboardInterrupt()))
    assert main(["valves", "set", "4", "inflate"]) == 130  # no --for: runs until Ctrl-C
    assert bytes([0xEF, 0xFF]) in board.i2c.writes_to(0x20)
    assert board.i2c.writes_to(0x20)[-1] == ALL_OFF and board.i2c.writes_to(0x21)[-1] == ALL_OFF

    monkeypatch.setattr(board.spi[0], "transfer", Interrupt(board.spi[0], 2, RuntimeError("boom")))
    with pytest.raises(RuntimeError, match="boom"):
        main(["valves", "set", "5", "deflate"])
    assert bytes([0xDF, 0xFF]) in board.i2c.writes_to(0x21)
    assert board.i2c.writes_to(0x20)[-1] == ALL_OFF and board.i2c.writes_to(0x21)[-1] == ALL_OFF


def test_missing_device_node_is_clear(board: MockBuses, capsys: pytest.CaptureFixture[str]) -> None:
    import standin_board

    standin_board.BOARD = None
    assert main(["valves", "off"]) == 1
    err = capsys.readouterr().err
    assert "cannot open /dev/i2c-1" in err and "enable I²C" in err
