"""The unit file passes `systemd-analyze verify` and keeps the service contract of DESIGN §6."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

UNIT = Path(__file__).resolve().parents[1] / "systemd" / "tailctl.service"
INSTALLED = "/opt/tailctl/venv/bin/tailctl"


def _settings(text: str) -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    for line in text.splitlines():
        line = line.strip()
        if line and not line.startswith(("#", "[")) and "=" in line:
            key, value = line.split("=", 1)
            out.setdefault(key, []).append(value)
    return out


def test_unit_verifies_cleanly(tmp_path):
    analyze = shutil.which("systemd-analyze")
    assert analyze, "systemd-analyze missing: apt-get install systemd"
    # verify checks that ExecStart binaries exist: point them at this checkout's tailctl.
    tailctl = Path(sys.executable).with_name("tailctl")
    assert tailctl.exists()
    unit = tmp_path / "tailctl.service"
    unit.write_text(UNIT.read_text().replace(INSTALLED, str(tailctl)))
    result = subprocess.run([analyze, "verify", str(unit)], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    # verify exits 0 on unknown keys or bad values, but says so on stderr.
    assert result.stderr.strip() == "", result.stderr


def test_verify_would_catch_a_broken_unit(tmp_path):
    analyze = shutil.which("systemd-analyze")
    assert analyze
    tailctl = Path(sys.executable).with_name("tailctl")
    unit = tmp_path / "tailctl.service"
    text = (
        UNIT.read_text()
        .replace(INSTALLED, str(tailctl))
        .replace("WatchdogSec=2s", "WatchdogSec=soon")
    )
    unit.write_text(text)
    result = subprocess.run([analyze, "verify", str(unit)], capture_output=True, text=True)
    assert "WatchdogSec" in result.stderr or "sec value" in result.stderr


def test_unit_keeps_the_service_contract():
    s = _settings(UNIT.read_text())
    assert s["Type"] == ["notify"]
    assert s["Restart"] == ["on-failure"]
    assert s["WatchdogSec"] and s["NotifyAccess"] == ["main"]
    assert s["ExecStartPre"] == [f"{INSTALLED} config check -c /etc/tailctl/tailctl.yaml"]
    assert s["ExecStart"][0].startswith(f"{INSTALLED} run ")
    assert s["ExecStopPost"] == [f"{INSTALLED} valves off -c /etc/tailctl/tailctl.yaml"]
    assert s["User"] == ["tailctl"] and s["User"] != ["root"]
    assert set(s["SupplementaryGroups"][0].split()) == {"i2c", "spi", "gpio"}
    for key, value in [
        ("NoNewPrivileges", "yes"),
        ("ProtectSystem", "strict"),
        ("ProtectHome", "yes"),
        ("PrivateTmp", "yes"),
    ]:
        assert s[key] == [value], key


@pytest.mark.parametrize("verb", [["config", "check"], ["valves", "off"]])
def test_the_units_helper_commands_exist(verb, tmp_path):
    """ExecStartPre / ExecStopPost run these with -c FILE; on mock buses they succeed."""
    cfg = tmp_path / "tailctl.yaml"
    cfg.write_text("hardware:\n  backend: mock\n")
    result = subprocess.run(
        [sys.executable, "-m", "tailctl", *verb, "-c", str(cfg)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode == 0, result.stderr
