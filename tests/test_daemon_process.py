"""`tailctl run --sim` as a process: set-points reach the twin, systemd notify, SIGTERM, kill -9.

Each test starts the real CLI (mock buses, the twin in wall-clock mode, UDP on 127.0.0.1)
and talks to it only from outside: datagrams, the notify socket, signals, files.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from tailctl.net.client import TailClient
from tailctl.net.protocol import Command
from tailctl.telemetry.recorder import read_recording

TAILCTL = [sys.executable, "-m", "tailctl"]
SETPOINTS = [120.0, 80.0, 150.0, 60.0, 101.0, 130.0, 90.0, 110.0, 70.0, 140.0]


class Daemon:
    """A `tailctl run --sim` child whose JSON log lines are collected as they come."""

    def __init__(
        self,
        tmp: Path,
        extra_args: list[str] = (),
        env: dict | None = None,
        cfg: dict | None = None,
    ) -> None:
        config = {"net": {"bind": "127.0.0.1", "port": 0}, "logging": {"format": "json"}}
        config.update(cfg or {})
        path = tmp / "tailctl.yaml"
        path.write_text(yaml.safe_dump(config))
        self.proc = subprocess.Popen(
            [*TAILCTL, "run", "--sim", "-c", str(path), *extra_args],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
            env={**os.environ, **(env or {})},
        )
        self.events: list[dict] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stderr is not None
        for line in self.proc.stderr:
            try:
                self.events.append(json.loads(line))
            except ValueError:
                self.events.append({"event": "raw", "line": line})

    def wait_event(self, name: str, timeout: float = 20.0) -> dict:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for e in list(self.events):
                if e.get("event") == name:
                    return e
            if self.proc.poll() is not None:
                break
            time.sleep(0.02)
        raise AssertionError(f"no {name} event; log: {self.events[-10:]}")

    def port(self) -> int:
        return int(self.wait_event("net.listening")["address"].rsplit(":", 1)[1])

    def finish(self, sig: int = signal.SIGTERM, timeout: float = 10.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        code = self.proc.wait(timeout)
        self._reader.join(5.0)
        return code


def _settled(kpa: list[float]) -> bool:
    """Every channel inside the deadband (1.5 kPa) plus the rig's sensor noise (0.3 kPa rms),
    measured through the real AD7606 driver."""
    return bool(np.all(np.abs(np.array(kpa) - SETPOINTS) <= 1.5 + 1.2))


def _stream(client: TailClient, stop: threading.Event) -> None:
    """PRESSURE set-points at 50 Hz until ``stop``."""
    while not stop.wait(0.02):
        client.pressure(SETPOINTS)


def _notify_socket(tmp: Path) -> tuple[socket.socket, str]:
    path = str(tmp / "notify.sock")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(path)
    sock.settimeout(0.1)
    return sock, path


def test_run_sim_reaches_setpoints_notifies_systemd_and_stops_on_sigterm(tmp_path):
    notify, path = _notify_socket(tmp_path)
    daemon = Daemon(tmp_path, env={"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "200000"})
    try:
        port = daemon.port()
        messages: list[str] = []
        # The CLI a person would use: resume, then re-send the set-points every tick, for
        # longer than the test can take (it is terminated below): a sender that finished
        # while a loaded machine was still filling the chambers would leave the daemon in HOLD.
        send = subprocess.Popen(
            [
                *TAILCTL,
                "send",
                "pressure",
                *map(str, SETPOINTS),
                "--resume",
                "--for",
                "60",
                "--port",
                str(port),
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )
        try:
            # Wait (bounded) until every chamber has settled; the tail needs ~3 s to fill.
            with TailClient("127.0.0.1", port) as probe:
                end = time.monotonic() + 15.0
                while time.monotonic() < end:
                    with contextlib.suppress(TimeoutError):
                        messages.append(notify.recv(4096).decode())
                    with contextlib.suppress(TimeoutError):
                        kpa = probe.status().get("kpa")
                        if kpa is not None and _settled(kpa):
                            break
            status = subprocess.run(
                [*TAILCTL, "status", "--json", "--port", str(port)],
                capture_output=True,
                text=True,
                timeout=20,
                check=True,
            )
            monitor = subprocess.run(
                [*TAILCTL, "monitor", "--count", "2", "--port", str(port)],
                capture_output=True,
                text=True,
                timeout=20,
                check=True,
            )
        finally:
            send.terminate()
            send.wait(10)
    finally:
        code = daemon.finish()
        notify.close()

    report = json.loads(status.stdout)
    assert report["state"] == "RUN", report
    assert _settled(report["kpa"]), report["kpa"]
    assert report["net"]["accepted"]["PRESSURE"] > 100
    assert report["net"]["restarts"] == 0
    assert report["gaps"]["bridged"] >= 0 and report["gaps"]["longest_ms"] >= 0.0
    assert "state RUN" in monitor.stdout and "set-point" in monitor.stdout

    assert any("READY=1" in m for m in messages), messages
    assert any(m == "WATCHDOG=1" for m in messages), messages

    assert code == 0
    stop = daemon.wait_event("daemon.stop")
    assert stop["reason"] == "SIGTERM" and stop["valves"] == 0


def test_kill_9_while_recording_leaves_readable_chunks(tmp_path):
    rec = tmp_path / "rec"
    daemon = Daemon(tmp_path, extra_args=["--record", str(rec)])
    try:
        port = daemon.port()
        with TailClient("127.0.0.1", port) as client:
            client.command(Command.RESUME)
            stop = threading.Event()
            sender = threading.Thread(target=_stream, args=(client, stop))
            sender.start()
            time.sleep(3.5)
            stop.set()
            sender.join()
            killed_at = time.monotonic()
            daemon.proc.send_signal(signal.SIGKILL)
    finally:
        code = daemon.finish()
    assert code == -signal.SIGKILL

    recording = read_recording(rec)  # ignores a chunk the kill cut off (still *.tmp)
    t = recording.ticks["t"]
    assert len(t) >= 100
    assert np.all(np.diff(recording.ticks["tick"]) == 1)  # no gap between chunks
    # CLOCK_MONOTONIC is one clock for both processes: rows lost = the unsealed chunk.
    assert killed_at - t[-1] <= 1.0 + 0.1, killed_at - t[-1]
    running = recording.ticks["state"] == 2
    assert running.any()
    assert np.allclose(recording.ticks["setpoint"][running][-1], SETPOINTS)
    assert recording.header["states"]["RUN"] == 2
    assert recording.mocap["t"].size > 0  # the twin's mocap frames were recorded too


@pytest.mark.parametrize("sig", [signal.SIGINT])
def test_sigint_also_stops_cleanly(tmp_path, sig):
    daemon = Daemon(tmp_path)
    daemon.port()
    daemon.wait_event("state")
    assert daemon.finish(sig) == 0
    assert daemon.wait_event("daemon.stop")["reason"] == "SIGINT"
