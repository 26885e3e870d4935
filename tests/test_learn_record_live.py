"""`tailctl record` without --sim: the daemon in-process on the configured hardware (mock
chips here), wall-clock, mocap arriving as MOCAP datagrams on its UDP port."""

from __future__ import annotations

import socket
import threading
import time

import numpy as np

from tailctl.config import from_dict, with_backend
from tailctl.control.safety import State
from tailctl.learn import acquire, protocol
from tailctl.net.client import TailClient
from tailctl.telemetry.recorder import read_recording


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_one_set_through_the_running_daemon_with_mocap_datagrams(tmp_path):
    port = _free_port()
    cfg = with_backend(from_dict({"net": {"bind": "127.0.0.1", "port": port}}), "mock")
    schedule = protocol.make_schedule("paper", 0, seed=0, cycles=2)
    stop = threading.Event()

    def mocap() -> None:
        with TailClient("127.0.0.1", port) as client:
            k = 0
            while not stop.is_set():
                client.mocap([[float(k % 50), -1.0]])
                k += 1
                time.sleep(1 / 120)

    sender = threading.Thread(target=mocap, daemon=True)
    sender.start()
    try:
        path = acquire.record_set_live(cfg, schedule, tmp_path, mocap_latency_s=0.004)
    finally:
        stop.set()
        sender.join()
    assert path == tmp_path / "set-00" and not (tmp_path / "set-00.partial").exists()
    rec = read_recording(path)
    assert rec.header["mocap_latency_s"] == 0.004 and rec.header["protocol"] == "paper"
    states = rec.ticks["state"]
    run = states == int(State.RUN)
    assert 90 <= run.sum() <= 110  # 2 s of set-points at 50 Hz, in real time
    assert states[-1] == int(State.SAFE)  # the set ends with the daemon's stop
    # Every set-point the daemon acted on is the schedule's, both cycles in order.
    sp = rec.ticks["setpoint"][run]
    cycle = [
        int(schedule.cycle[np.flatnonzero(np.all(schedule.setpoints == r, axis=1))[0]]) for r in sp
    ]
    assert cycle == sorted(cycle) and set(cycle) == {0, 1}
    assert len(rec.mocap["t"]) > 150 and np.all(rec.mocap["yz"][:, 1] == -1.0)
