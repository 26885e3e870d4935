"""Secure by default: the service's shipped config signs every datagram with the installed key,
an open daemon on a reachable address refuses to start, and every client reads the key file."""

from __future__ import annotations

import getpass
import json
import os
import stat
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import yaml

from tailctl.cli import main
from tailctl.config import from_dict, load
from tailctl.net.client import TailClient
from tailctl.net.keyfile import KeyFileError, read_key, write_key
from tailctl.net.protocol import Command
from tailctl.net.server import exposure_problem

TAILCTL = [sys.executable, "-m", "tailctl"]
REFUSAL = (
    "tailctl: config error: net.key_file: net.bind 0.0.0.0 is reachable from other hosts and "
    "unsigned with no net.allow: set net.key_file (a key from `tailctl keygen`), or net.allow, "
    "or net.insecure: true\n"
)


def install(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> tuple[Path, Path]:
    """`tailctl install-service` into a temp root (systemctl and usermod recorded, not run)."""
    monkeypatch.setattr(
        "tailctl.commands.deploy.subprocess.run",
        lambda argv, **_kw: subprocess.CompletedProcess(argv, 0, "", ""),
    )
    argv = ["install-service", "--user", getpass.getuser()]
    argv += ["--unit-dir", str(tmp_path / "units"), "--config-dir", str(tmp_path / "etc")]
    assert main(argv) == 0
    return tmp_path / "etc" / "tailctl.yaml", tmp_path / "etc" / "tailctl.key"


def test_install_service_writes_a_private_key_and_a_signed_config(tmp_path, monkeypatch, capsys):
    config_path, key_path = install(tmp_path, monkeypatch)
    out = capsys.readouterr().out
    info = key_path.stat()
    assert stat.S_IMODE(info.st_mode) == 0o600 and info.st_uid == os.getuid()
    key = read_key(key_path)
    assert len(key) == 64 and int(key, 16) >= 0  # 32 random bytes as hex, as keygen writes
    assert key.decode() not in out  # the key is never printed
    cfg = load(config_path)
    assert (cfg.net.bind, cfg.net.key_file, cfg.net.insecure) == ("0.0.0.0", str(key_path), False)
    assert cfg.viz.bind == "127.0.0.1"  # the read-only live view stays on the Pi
    # A second run keeps the key (senders hold copies of it) and the config.
    assert main(["install-service", "--user", getpass.getuser(), "--unit-dir",
                 str(tmp_path / "units"), "--config-dir", str(tmp_path / "etc")]) == 0  # fmt: skip
    assert read_key(key_path) == key
    assert f"kept the existing key {key_path}" in capsys.readouterr().out


def test_install_service_says_what_an_open_kept_config_needs(tmp_path, monkeypatch, capsys):
    etc = tmp_path / "etc"
    etc.mkdir()
    (etc / "tailctl.yaml").write_text("net: {bind: 0.0.0.0}\n")
    _, key_path = install(tmp_path, monkeypatch)
    out = capsys.readouterr().out
    assert key_path.exists()  # made for the person to point net.key_file at
    assert f"set net.key_file: {key_path} in it" in out
    assert (etc / "tailctl.yaml").read_text() == "net: {bind: 0.0.0.0}\n"


def test_keygen_makes_a_key_every_client_reads_and_never_overwrites(tmp_path, capsys):
    path = tmp_path / "quadruped.key"
    assert main(["keygen", str(path)]) == 0
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    key = read_key(path)
    assert TailClient("127.0.0.1", 9, key_file=path).key == key
    cfg = from_dict({"net": {"key_file": str(path)}})
    assert exposure_problem(cfg.net, key) is None
    assert main(["keygen", str(path)]) == 1
    assert capsys.readouterr().err == f"tailctl: {path} exists: remove it first to make a new key\n"
    assert read_key(path) == key
    with pytest.raises(KeyFileError, match="exists"):
        write_key(path)


@pytest.mark.parametrize(
    ("net", "refused"),
    [
        ({"bind": "0.0.0.0"}, True),
        ({"bind": "::"}, True),
        ({"bind": "10.1.2.3"}, True),
        ({"bind": "0.0.0.0", "insecure": True}, False),
        ({"bind": "0.0.0.0", "allow": ["10.0.0.0/24"]}, False),
        ({"bind": "127.0.0.1"}, False),
        ({"bind": "localhost"}, False),
        ({"bind": "::1"}, False),
        ({}, False),  # the embedded default is loopback: run --sim and demo are unchanged
    ],
)
def test_what_counts_as_open(net, refused) -> None:
    assert (exposure_problem(from_dict({"net": net}).net, None) is not None) == refused


def test_an_open_daemon_on_every_address_exits_1_with_the_key_to_set(tmp_path, capsys):
    path = tmp_path / "open.yaml"
    path.write_text("net: {bind: 0.0.0.0, port: 0}\n")
    assert main(["run", "--mock", "-c", str(path)]) == 1
    assert capsys.readouterr().err == REFUSAL


def test_config_check_refuses_an_open_config_as_the_daemon_would(tmp_path, capsys):
    """The unit's ExecStartPre is `config check`: the refusal is in the journal before start."""
    path = tmp_path / "open.yaml"
    path.write_text("net: {bind: 0.0.0.0, port: 0}\n")
    assert main(["config", "check", str(path)]) == 1
    assert capsys.readouterr().err == REFUSAL
    path.write_text("net: {bind: 0.0.0.0, port: 0, insecure: true}\n")
    assert main(["config", "check", str(path)]) == 0


class Service:
    """`tailctl run --mock` on the installed config (only ``net.port`` 0: a free port)."""

    def __init__(self, config_path: Path) -> None:
        data = yaml.safe_load(config_path.read_text())
        data["net"]["port"] = 0
        config_path.write_text(yaml.safe_dump(data))
        self.proc = subprocess.Popen(
            [*TAILCTL, "run", "--mock", "-c", str(config_path)],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )
        self.events: list[dict] = []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.proc.stderr is not None
        for line in self.proc.stderr:
            self.events.append(json.loads(line))

    def port(self) -> int:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and self.proc.poll() is None:
            for e in list(self.events):
                if e["event"] == "net.listening":
                    assert e["address"].startswith("0.0.0.0:") and e["signed"] is True
                    return int(e["address"].rsplit(":", 1)[1])
            time.sleep(0.02)
        raise AssertionError(f"the daemon did not listen: {self.events[-5:]}")

    def stop(self) -> None:
        self.proc.terminate()
        self.proc.wait(10)


def test_shipped_config_drops_unsigned_and_moves_for_the_installed_key(tmp_path, monkeypatch):
    config_path, key_path = install(tmp_path, monkeypatch)
    service = Service(config_path)
    try:
        port = service.port()
        with TailClient("127.0.0.1", port) as stranger:  # no key: a host on the lab network
            stranger.command(Command.RESUME)
            for _ in range(4):
                stranger.pressure([130.0] * 10)
        with TailClient("127.0.0.1", port, key_file=key_path) as owner:
            before = owner.status()
            assert before["state"] == "IDLE"
            assert before["net"]["dropped"] == {"missing_tag": 5}
            assert before["net"]["accepted"]["PRESSURE"] == 0
            argv = ["send", "pressure", "120", "--resume", "--for", "0.3"]
            argv += ["--port", str(port), "--key", str(key_path)]
            assert main(argv) == 0
            owner.subscribe()
            frame = owner.telemetry(timeout=2.0)
            after = owner.status()
        assert frame is not None and frame.setpoint_kpa.tolist() == [120.0] * 10
        assert after["state"] != "IDLE" and after["ticks"] > before["ticks"]
        assert after["mode"] == "pressure" and after["net"]["accepted"]["PRESSURE"] >= 10
        assert sum(after["valve_switches"]) > 0  # the inflate valves opened towards 120 kPa
        assert after["net"]["dropped"] == {"missing_tag": 5}
    finally:
        service.stop()
