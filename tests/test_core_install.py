"""The Pi's install: `pip install .` with no extras, driven from outside as a lab would.

The core venv (``.venv-core`` beside the checkout, or ``TAILCTL_CORE_VENV``) is made by the
README's test command; this module reinstalls the working tree into it (no dependencies:
they are there already) so it always tests the code beside it, non-editable, with the
shipped models as package data. The full install's daemon is also checked: with every extra
installed it must still never import one (``python -X importtime`` lists every import).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import yaml

from tailctl.bench.foxglove_client import FoxgloveClient
from tailctl.telemetry.recorder import read_recording

ROOT = Path(__file__).resolve().parents[1]
CORE = Path(os.environ.get("TAILCTL_CORE_VENV", ROOT / ".venv-core"))
HEAVY = ("torch", "mujoco", "numba", "matplotlib")
#: The core venv's programs see only what is installed in it, never a checkout on PYTHONPATH.
CORE_ENV = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
OFFLINE = ("tailctl.sim", "tailctl.learn", "tailctl.evaluation")


@pytest.fixture(scope="module")
def core() -> Path:
    """The core venv's bin/, with this working tree installed into it (not editable)."""
    python = CORE / "bin" / "python"
    if not python.exists():
        pytest.fail(
            f"no core venv at {CORE}: python3 -m venv {CORE} && {CORE}/bin/pip install ."
            " (the README's test command makes it)"
        )
    subprocess.run(
        [str(python), "-m", "pip", "install", "-q", "--no-deps", "--force-reinstall", str(ROOT)],
        check=True,
        capture_output=True,
    )
    found = subprocess.run(
        [
            str(python),
            "-c",
            f"import importlib.util as u; print([m for m in {HEAVY!r} if u.find_spec(m)])",
        ],
        check=True,
        capture_output=True,
        text=True,
    )
    assert found.stdout.strip() == "[]", f"the core venv has extras installed: {found.stdout}"
    return CORE / "bin"


class RunningDaemon:
    """`tailctl run --mock` as a child, its JSON log collected as it comes."""

    def __init__(self, argv: list[str], tmp: Path, cfg: dict | None = None) -> None:
        config = {"net": {"bind": "127.0.0.1", "port": 0}, "logging": {"format": "json"}}
        config.update(cfg or {})
        self.config = tmp / "tailctl.yaml"
        self.config.write_text(yaml.safe_dump(config))
        self.proc = subprocess.Popen(
            [*argv, "run", "--mock", "-c", str(self.config)],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
            cwd=tmp,
            env=CORE_ENV if Path(argv[0]).parent == CORE / "bin" else None,
        )
        self.lines: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stderr is not None
        for line in self.proc.stderr:
            self.lines.append(line)

    def events(self) -> Iterator[dict]:
        for line in list(self.lines):
            if line.startswith("{"):
                yield json.loads(line)

    def port(self, event: str = "net.listening", timeout: float = 30.0) -> int:
        """The port of the server whose ``event`` says where it listens (UDP, or the viz)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and self.proc.poll() is None:
            for e in self.events():
                if e.get("event") == event:
                    return int(e["address"].rsplit(":", 1)[1])
            time.sleep(0.05)
        raise AssertionError(f"no {event} event; stderr: {''.join(self.lines[-20:])}")

    def status(self, argv: list[str]) -> dict:
        """`tailctl status --json` run with ``argv`` (which install's CLI) against this daemon."""
        port = str(self.port())
        done = subprocess.run(
            [*argv, "status", "--json", "--port", port, "-c", str(self.config)],
            capture_output=True,
            text=True,
            timeout=30,
        )
        assert done.returncode == 0, done.stderr
        return json.loads(done.stdout)

    def stop(self) -> int:
        self.proc.send_signal(signal.SIGTERM)
        code = self.proc.wait(timeout=15)
        self._reader.join(timeout=5)
        return code


def _run(argv: list[str], tmp: Path, timeout: float = 60.0) -> subprocess.CompletedProcess:
    return subprocess.run(
        argv, capture_output=True, text=True, cwd=tmp, timeout=timeout, env=CORE_ENV
    )


def test_core_daemon_starts_answers_status_and_exits_0_on_sigterm(
    core: Path, tmp_path: Path
) -> None:
    daemon = RunningDaemon([str(core / "tailctl")], tmp_path)
    try:
        reply = daemon.status([str(core / "tailctl")])
        assert reply["state"] == "IDLE"
        assert reply["ppc"] == "ready", reply["ppc"]  # the shipped models, as package data
        assert reply["ticks"] > 0
    finally:
        code = daemon.stop()
    assert code == 0, "".join(daemon.lines[-20:])
    stop = [e for e in daemon.events() if e.get("event") == "daemon.stop"]
    assert stop and stop[0]["valves"] == 0


def test_core_missing_models_are_a_clear_reason_not_a_crash(core: Path, tmp_path: Path) -> None:
    missing = tmp_path / "no-models"
    daemon = RunningDaemon([str(core / "tailctl")], tmp_path, {"ppc": {"models_dir": str(missing)}})
    try:
        reason = daemon.status([str(core / "tailctl")])["ppc"]
        assert reason.startswith("ppc unavailable") and str(missing) in reason
    finally:
        assert daemon.stop() == 0


@pytest.mark.parametrize(
    "argv",
    [
        ["valves", "off", "--mock"],
        ["config", "show", "--defaults"],
        ["--version"],
        ["viz", "layout"],
    ],
)
def test_core_runtime_verbs_work(core: Path, tmp_path: Path, argv: list[str]) -> None:
    done = _run([str(core / "tailctl"), *argv], tmp_path)
    assert done.returncode == 0, done.stderr
    assert "Traceback" not in done.stderr


def test_core_daemon_serves_the_live_view_and_records_mcap(core: Path, tmp_path: Path) -> None:
    """Live view and MCAP recording are runtime features: no extra on the Pi."""
    cfg = {
        "viz": {"enabled": True, "bind": "127.0.0.1", "port": 0},
        "recorder": {"enabled": True, "dir": str(tmp_path / "recordings")},
    }
    daemon = RunningDaemon([str(core / "tailctl")], tmp_path, cfg)
    try:
        daemon.port()
        port = daemon.port("viz.listening")
        with FoxgloveClient("127.0.0.1", port) as client:
            assert client.recv_json()["op"] == "serverInfo"
            assert client.recv_json()["op"] == "advertise"
        assert daemon.status([str(core / "tailctl")])["viz"]["rejected"] == 0
    finally:
        assert daemon.stop() == 0
    (recording,) = (tmp_path / "recordings").iterdir()
    assert len(read_recording(recording)) > 0 and (recording / "recording.mcap").is_file()


def test_core_valves_off_shuts_every_valve(core: Path, tmp_path: Path) -> None:
    done = _run([str(core / "tailctl"), "valves", "off", "--mock"], tmp_path)
    assert done.returncode == 0 and done.stdout.strip() == "all valves off"


def test_core_bench_ppc_runs_the_shipped_models(core: Path, tmp_path: Path) -> None:
    done = _run([str(core / "tailctl"), "bench", "ppc", "--json", "--ticks", "60"], tmp_path)
    assert done.returncode == 0, done.stderr
    figures = json.loads(done.stdout)
    assert figures["stream_median_us"] > 0
    assert Path(figures["models"]).parts[-2:] == ("tailctl", "models")
    assert "site-packages" in figures["models"]  # not the checkout: the installed package data


def test_core_install_service_dry_run(core: Path, tmp_path: Path) -> None:
    done = _run([str(core / "tailctl"), "install-service", "--dry-run"], tmp_path)
    assert done.returncode == 0, done.stderr
    assert "tailctl.service" in done.stdout


@pytest.mark.parametrize(
    ("argv", "extra"),
    [
        (["sim", "workspace"], "sim"),
        (["demo"], "sim"),
        (["eval"], "sim"),
        (["run", "--sim"], "sim"),
        (["check", "bus", "--sim"], "sim"),
        (["record", "--sim", "--sets", "1"], "sim"),
        (["train", "fk", "--data", "none.npz"], "train"),
        (["export"], "train"),
    ],
)
def test_core_offline_verbs_name_their_extra(
    core: Path, tmp_path: Path, argv: list[str], extra: str
) -> None:
    done = _run([str(core / "tailctl"), *argv], tmp_path)
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1, done.stderr
    assert lines[0].startswith(
        f"tailctl {argv[0]}: needs the '{extra}' extra: pip install 'tailctl[{extra}]'"
    )


def test_core_hil_script_reaches_the_bus(core: Path, tmp_path: Path) -> None:
    """On a machine with no I²C the script gets as far as opening the bus: it loaded."""
    done = _run(
        [str(core / "python"), str(ROOT / "hil" / "01_bus_check.py"), "--out", str(tmp_path)],
        tmp_path,
    )
    if Path("/dev/i2c-1").exists():  # a Pi: the check itself ran
        assert done.stdout.startswith(("PASS", "FAIL")), done.stderr
        return
    assert done.returncode == 1
    assert done.stderr.startswith("tailctl: hardware error: cannot open /dev/i2c-1"), done.stderr
    assert len(done.stderr.strip().splitlines()) == 1


def test_full_install_daemon_never_imports_an_extra(tmp_path: Path) -> None:
    """With every extra installed, the daemon's process still loads none of them."""
    daemon = RunningDaemon([sys.executable, "-X", "importtime", "-m", "tailctl"], tmp_path)
    try:
        assert daemon.status([sys.executable, "-m", "tailctl"])["ppc"] == "ready"
    finally:
        assert daemon.stop() == 0
    imported = {
        line.split("|")[-1].strip()
        for line in daemon.lines
        if line.startswith("import time:") and "|" in line
    }
    assert "tailctl.daemon.tick" in imported and "onnxruntime" in imported  # the list is real
    heavy = sorted(m for m in imported if m.split(".")[0] in HEAVY)
    offline = sorted(m for m in imported if m.startswith(OFFLINE))
    assert heavy == [] and offline == [], (heavy, offline)
