"""HIL checks on the twin: PASS on a healthy tail, FAIL naming the part on a seeded fault."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from tailctl.cli import main

ROOT = Path(__file__).resolve().parents[1]


def run(
    capsys: pytest.CaptureFixture[str], tmp_path: Path, check: str, *args: str
) -> tuple[int, str, dict]:
    code = main(["check", check, "--sim", "--out", str(tmp_path), *args])
    out = capsys.readouterr().out
    (result,) = [json.loads(p.read_text()) for p in tmp_path.glob(f"{check}-*.json")]
    for p in tmp_path.iterdir():
        p.unlink()
    return code, out, result


def test_bus_check(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    code, out, result = run(capsys, tmp_path, "bus")
    assert code == 0 and out.startswith("PASS bus (twin)")
    assert result["verdict"] == "PASS" and len(result["config_hash"]) == 12
    assert result["figures"]["supply_v_estimate"] == pytest.approx(5.0, abs=0.05)

    code, out, result = run(capsys, tmp_path, "bus", "--sim-fault", "no-expander:0x21")
    assert code == 1 and "FAIL: expander 0x21 (deflate valves" in out
    code, out, _ = run(capsys, tmp_path, "bus", "--sim-fault", "no-adc:1")
    assert code == 1 and "AD7606 #1 on spidev0.1 returns a constant frame" in out


def test_valve_click_through(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    code, out, result = run(capsys, tmp_path, "valves")
    assert code == 0, out
    assert result["figures"]["delta_kpa"]["7_inflate"][7] > 3.0
    code, out, _ = run(capsys, tmp_path, "valves", "--sim-fault", "swap-sensors:2,6")
    assert code == 1
    assert "channel 2 inflate valve (expander 0x20 pin 2) moved sensor 6" in out
    code, out, _ = run(capsys, tmp_path, "valves", "--sim-fault", "swap-valves:1,8")
    assert code == 1
    assert "channel 1 inflate valve (expander 0x20 pin 1) moved sensor 8" in out
    assert "deflate" not in "".join(line for line in out.splitlines() if "FAIL:" in line)


def test_leak_test(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    code, out, result = run(capsys, tmp_path, "leak", "--seconds", "10")
    assert code == 0, out
    assert max(result["figures"]["leak_kpa_per_min"]) < 5.0
    code, out, result = run(capsys, tmp_path, "leak", "--seconds", "10", "--sim-fault", "leak:4")
    fails = [line for line in out.splitlines() if "FAIL:" in line]
    assert code == 1 and fails == [fails[0]] and "channel 4 leaks" in fails[0]


def test_step_response(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    code, out, result = run(capsys, tmp_path, "step", "--channel", "0", "--channel", "9")
    assert code == 0, out
    steps = result["figures"]["steps"]
    assert set(steps) == {"0_up", "0_down", "9_up", "9_down"}
    assert all(0.2 < s["t90_s"] < 2.5 for s in steps.values())
    assert "suggested" in out


def test_hil_script_is_a_thin_wrapper(tmp_path: Path) -> None:
    proc = subprocess.run(
        [sys.executable, str(ROOT / "hil" / "01_bus_check.py"), "--sim", "--out", str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith("PASS bus (twin)")
    assert (
        (tmp_path / next(p.name for p in tmp_path.glob("bus-*.md")))
        .read_text()
        .startswith("# bus: PASS")
    )


def test_hysteresis_with_the_tip_imu(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    code, out, result = run(capsys, tmp_path, "hysteresis")
    assert code == 0, out
    for direction in ("horizontal", "vertical"):
        figures = result["figures"][direction]
        assert 10.0 < figures["hysteresis_pct"] < 35.0
        assert figures["imu_samples"] >= 0.9 * figures["imu_expected"]
    code, out, _ = run(capsys, tmp_path, "hysteresis", "--sim-fault", "no-imu")
    assert code == 1 and "horizontal: IMU sent 0 samples of 2400 expected" in out


def test_timing_and_latency_on_the_daemons_loop(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    code, out, result = run(capsys, tmp_path, "timing", "--seconds", "2")
    figures = result["figures"]
    for key in ("lateness_p99_us", "lateness_max_us", "cpu_pct", "i2c_write_us", "spi_frame_us"):
        assert figures[key] is not None
    assert figures["ticks"] >= 90
    # Scheduling lateness depends on the machine's load; nothing else may fail here.
    assert all("lateness" in p or "overrun" in p for p in result["problems"]), out
    assert (code == 0) == (not result["problems"])

    code, out, result = run(capsys, tmp_path, "latency", "--seconds", "2")
    assert result["figures"]["datagrams"] > 50
    assert result["figures"]["udp_to_valve_p50_us"] < result["figures"]["period_us"]
    assert all("UDP" in p for p in result["problems"]), out
