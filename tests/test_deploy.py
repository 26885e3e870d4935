"""install-service: the dry run shows the plan, a real run applies it, a second run is a no-op."""

from __future__ import annotations

import getpass
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from tailctl.cli import main
from tailctl.config import load
from tailctl.deploy.install import TEMPLATE_BIN, render_unit, unit_template

ROOT = Path(__file__).resolve().parents[1]
TAILCTL = Path(sys.executable).with_name("tailctl")


def test_shipped_unit_is_the_repository_unit() -> None:
    assert (ROOT / "systemd" / "tailctl.service").read_text() == unit_template()


def test_dry_run_prints_exactly_what_it_would_write(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    user = getpass.getuser()
    argv = [
        "install-service",
        "--dry-run",
        "--user",
        user,
        "--unit-dir",
        str(tmp_path / "units"),
        "--config-dir",
        str(tmp_path / "etc"),
    ]
    assert main(argv) == 0
    out = capsys.readouterr().out
    unit = render_unit(TAILCTL, tmp_path / "etc" / "tailctl.yaml", user)
    assert (
        f"would write {tmp_path / 'units' / 'tailctl.service'} (mode 644, {len(unit)} bytes):"
        in out
    )
    assert "".join(f"    {line}\n" for line in unit.splitlines()) in out
    assert f"would write {tmp_path / 'etc' / 'tailctl.yaml'} (mode 640" in out
    assert "would run: systemctl daemon-reload" in out
    assert not (tmp_path / "units").exists() and not (tmp_path / "etc").exists()


def test_install_is_idempotent_and_keeps_the_config(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    user = getpass.getuser()
    ran: list[list[str]] = []

    def fake_run(argv, **_kw):
        ran.append(list(argv))
        return subprocess.CompletedProcess(argv, 0, "", "")

    # systemctl and usermod act on the machine itself; the test records them instead.
    monkeypatch.setattr("tailctl.commands.deploy.subprocess.run", fake_run)
    argv = [
        "install-service",
        "--user",
        user,
        "--unit-dir",
        str(tmp_path / "units"),
        "--config-dir",
        str(tmp_path / "etc"),
    ]
    assert main(argv) == 0
    unit_path, config_path = (
        tmp_path / "units" / "tailctl.service",
        tmp_path / "etc" / "tailctl.yaml",
    )
    assert load(config_path).valves.inflate_address == 0x20
    assert f"ExecStart={TAILCTL} run -c {config_path}" in unit_path.read_text()
    assert ["systemctl", "daemon-reload"] in ran
    config_path.write_text(config_path.read_text() + "# edited by the lab\n")
    ran.clear()
    capsys.readouterr()
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert "kept the existing" in out and "is up to date" in out
    assert ran == [r for r in ran if r[0] == "usermod"]  # no unit rewrite, no reload
    assert config_path.read_text().endswith("# edited by the lab\n")


def test_written_unit_passes_systemd_analyze_verify(tmp_path: Path) -> None:
    assert shutil.which("systemd-analyze"), "install systemd (apt-get install systemd)"
    unit = tmp_path / "tailctl.service"
    config = tmp_path / "tailctl.yaml"
    unit.write_text(render_unit(TAILCTL, config, "root"))
    assert TEMPLATE_BIN not in unit.read_text()
    proc = subprocess.run(
        ["systemd-analyze", "verify", str(unit)], capture_output=True, text=True, check=False
    )
    assert proc.returncode == 0, proc.stderr
    assert "tailctl.service" not in proc.stderr, proc.stderr
