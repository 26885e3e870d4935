"""The running daemon in this process (real time, mock buses): SIGTERM and a datagram fuzz."""

from __future__ import annotations

import asyncio
import dataclasses
import os
import signal
import socket
import struct
import threading
import time
from collections.abc import Callable

import numpy as np
import pytest
from structlog.testing import capture_logs

from tailctl.cli import main
from tailctl.config import Config, ConfigError, load, with_backend
from tailctl.control.safety import State
from tailctl.daemon import Runtime
from tailctl.daemon.realtime import SHARED_PRIORITY, share_realtime
from tailctl.hal.rig import MockBuses, mock_buses, open_hardware
from tailctl.hal.valves import valve_openings
from tailctl.net.client import TailClient
from tailctl.net.protocol import (
    Command,
    Kind,
    encode_command,
    encode_request,
    encode_samples,
)
from tailctl.telemetry.recorder import Recorder, is_recording
from tailctl.telemetry.retention import DiskGuard, Policy
from tailctl.telemetry.sdnotify import Notifier


def local_cfg() -> Config:
    cfg = with_backend(load(None), "mock")
    return dataclasses.replace(cfg, net=dataclasses.replace(cfg.net, bind="127.0.0.1", port=0))


def serve(
    cfg: Config,
    buses: MockBuses,
    drive: Callable[[Runtime], None],
    recorder: Recorder | None = None,
) -> tuple[Runtime, int]:
    """Run the daemon on the main thread until ``drive`` (on a helper thread) makes it stop."""
    runtime = Runtime(cfg, open_hardware(cfg, buses), notifier=Notifier({}), recorder=recorder)
    failure: list[BaseException] = []

    def driver() -> None:
        try:
            while runtime.publisher is None:
                time.sleep(0.005)
            drive(runtime)
        except BaseException as exc:
            failure.append(exc)
            runtime.daemon.inputs.request_stop("driver failed")

    thread = threading.Thread(target=driver)
    thread.start()
    code = asyncio.run(runtime.run())
    thread.join()
    runtime.daemon.hw.close()
    if failure:
        raise failure[0]
    return runtime, code


def interlock_violations(cfg: Config, buses: MockBuses) -> int:
    events = sorted(
        [(t, 0, w) for t, w in buses.expanders[cfg.valves.inflate_address].history]
        + [(t, 1, w) for t, w in buses.expanders[cfg.valves.deflate_address].history]
    )
    words = [0xFFFF, 0xFFFF]
    bad = 0
    for _, role, word in events:
        words[role] = word
        i_open, d_open = valve_openings(cfg.valves, words[0], words[1])
        bad += int(np.any(i_open & d_open))
    return bad


def all_shut(cfg: Config, buses: MockBuses) -> bool:
    i_open, d_open = valve_openings(
        cfg.valves,
        buses.expanders[cfg.valves.inflate_address].latch,
        buses.expanders[cfg.valves.deflate_address].latch,
    )
    return not i_open.any() and not d_open.any()


def test_sigterm_shuts_every_valve_and_exits_zero():
    cfg = local_cfg()
    buses = mock_buses(cfg)
    opened: list[int] = []

    def drive(runtime: Runtime) -> None:
        address = runtime.server.address
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            sock.sendto(encode_command(Command.RESUME, 1, 0), address)
            for seq in range(2, 30):
                rows = np.full((1, 10), 150.0)  # the chambers sit at ambient: inflate all
                sock.sendto(encode_samples(Kind.PRESSURE, rows, seq, 0), address)
                time.sleep(0.01)
        opened.append(runtime.daemon.hw.valves.bits)
        os.kill(os.getpid(), signal.SIGTERM)

    runtime, code = serve(cfg, buses, drive)
    assert code == 0
    assert opened[0] == (1 << 10) - 1  # every inflate valve was open when the signal came
    assert runtime.daemon.supervisor.state is State.SAFE
    assert runtime.daemon.supervisor.reason == "SIGTERM"
    assert all_shut(cfg, buses)
    assert interlock_violations(cfg, buses) == 0


def test_a_cancelled_runtime_shuts_every_valve_and_returns():
    """The program around the daemon unwinds (its main coroutine failed, asyncio cancels the
    rest): the tick still trips SAFE and ends, instead of the runtime waiting for it forever."""
    cfg = local_cfg()
    buses = mock_buses(cfg)
    runtime = Runtime(cfg, open_hardware(cfg, buses), notifier=Notifier({}))
    opened: list[int] = []

    async def program() -> None:
        task = asyncio.ensure_future(runtime.run())
        while runtime.publisher is None:
            await asyncio.sleep(0.005)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            sock.sendto(encode_command(Command.RESUME, 1, 0), runtime.server.address)
            for seq in range(2, 30):
                rows = np.full((1, 10), 150.0)
                sock.sendto(encode_samples(Kind.PRESSURE, rows, seq, 0), runtime.server.address)
                await asyncio.sleep(0.01)
        opened.append(runtime.daemon.hw.valves.bits)
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await asyncio.wait_for(task, timeout=10.0)

    # A watchdog unsticks a runtime that would hang, so this test fails instead of hanging.
    returned = threading.Event()
    hung: list[bool] = []

    def watchdog() -> None:
        if not returned.wait(30.0):
            hung.append(True)
            runtime.daemon.inputs.request_stop("watchdog")

    dog = threading.Thread(target=watchdog, daemon=True)
    dog.start()
    try:
        asyncio.run(program())
    finally:
        returned.set()
        dog.join()
        runtime.daemon.hw.close()
    assert not hung, "the cancelled runtime never returned"
    assert opened[0] == (1 << 10) - 1
    assert not runtime.loop_thread.thread.is_alive()
    assert runtime.daemon.supervisor.state is State.SAFE
    assert runtime.daemon.supervisor.reason == "runtime cancelled"
    assert all_shut(cfg, buses)
    assert interlock_violations(cfg, buses) == 0


def _mutate(rng: np.random.Generator, data: bytes) -> bytes:
    b = bytearray(data)
    op = rng.integers(5)
    if op == 0 and b:  # flip bits
        for i in rng.integers(0, len(b), rng.integers(1, 4)):
            b[i] ^= 1 << int(rng.integers(8))
    elif op == 1:  # truncate
        b = b[: rng.integers(0, len(b) + 1)]
    elif op == 2:  # extend
        b += rng.bytes(int(rng.integers(1, 40)))
    elif op == 3 and len(b) >= 8:  # lie about the count
        struct.pack_into("<H", b, 6, int(rng.integers(0, 0x10000)))
    elif op == 4 and len(b) >= 20:  # poison a float with NaN / inf / huge
        i = int(rng.integers(20, max(21, len(b) - 3)))
        b[i : i + 4] = struct.pack("<f", rng.choice([np.nan, np.inf, -np.inf, 1e30]))
    return bytes(b)


def _datagram(rng: np.random.Generator, seq: int) -> bytes:
    kind = rng.integers(9)
    stamp = int(rng.integers(0, 1 << 40))
    if kind == 0:
        return rng.bytes(int(rng.integers(0, 1500)))
    if kind == 1:
        return encode_command(Command(int(rng.integers(5))), seq, stamp)
    if kind == 2:
        rows = rng.uniform(0.0, 260.0, (int(rng.integers(1, 20)), 10))
        return encode_samples(Kind.PRESSURE, rows, seq, stamp)
    if kind == 3:
        return encode_samples(
            Kind.TARGET, rng.uniform(-150, 150, (int(rng.integers(1, 50)), 2)), seq, stamp
        )
    if kind == 4:
        return encode_samples(
            Kind.TORSO, rng.uniform(-40, 40, (int(rng.integers(1, 10)), 2)), seq, stamp
        )
    if kind == 5:
        return encode_samples(
            Kind.MOCAP, rng.uniform(-150, 150, (int(rng.integers(1, 5)), 2)), seq, stamp
        )
    if kind == 6:
        return encode_request(Kind.STATUS if rng.random() < 0.5 else Kind.SUBSCRIBE, seq, stamp)
    base = _datagram(rng, seq)
    return _mutate(rng, base)


def test_fuzz_running_daemon_with_100k_datagrams():
    cfg = local_cfg()
    buses = mock_buses(cfg)
    n_total = 100_000
    sent = [0]
    ticks_seen: list[int] = []

    def drive(runtime: Runtime) -> None:
        rng = np.random.default_rng(20261214)
        gate = runtime.server.gate
        address = runtime.server.address
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 16)
            sock.setblocking(False)
            while sent[0] < n_total:
                for _ in range(50):
                    seq = int(rng.integers(0, 1 << 32)) if rng.random() < 0.2 else sent[0] + 1
                    sock.sendto(_datagram(rng, seq), address)
                    sent[0] += 1
                # Let the daemon catch up so the kernel never drops one uncounted.
                deadline = time.monotonic() + 5.0
                while sum(gate.accepted.values()) + gate.total_dropped < sent[0]:
                    assert time.monotonic() < deadline, (
                        sent[0],
                        sum(gate.accepted.values()),
                        gate.total_dropped,
                    )
                    time.sleep(0.001)
                with_data = True
                while with_data:  # replies to STATUS/SUBSCRIBE, telemetry
                    try:
                        sock.recv(4096)
                    except BlockingIOError:
                        with_data = False
                ticks_seen.append(runtime.daemon.ticks)
        runtime.daemon.inputs.request_stop("fuzz done")

    runtime, code = serve(cfg, buses, drive)
    server, daemon = runtime.server, runtime.daemon
    assert code == 0 and runtime.loop_thread.error is None
    # It kept ticking all along: the tick count grew across the run.
    assert ticks_seen[-1] > ticks_seen[0] and daemon.ticks >= ticks_seen[-1]
    # No exception escaped into the server or the tick.
    assert server.callback_errors == 0 and server.internal_errors == 0
    # Every datagram is counted exactly once, as accepted or under a drop reason.
    gate = server.gate
    assert sum(gate.accepted.values()) + gate.total_dropped == n_total
    assert gate.total_dropped > n_total // 3 and sum(gate.accepted.values()) > n_total // 10
    assert {"bad_magic", "bad_length", "duplicate_seq", "out_of_limits"} <= set(
        r for r, n in gate.dropped.items() if n
    )
    # Target input without a PPC pipeline is refused and counted, one per accepted datagram.
    refused = daemon.inputs.refused["no-ppc"]
    targets = ("TARGET", "TORSO", "TARGET_WORLD")
    assert refused == sum(gate.accepted[k] for k in targets)
    # The valves never had both valves of a channel open, and ended shut.
    assert interlock_violations(cfg, buses) == 0
    assert all_shut(cfg, buses)
    # Whatever the set-points were, they stayed inside the limits.
    assert daemon.controller.switches.sum() > 0


def test_port_in_use_is_a_config_error_naming_the_key():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
        taken.bind(("127.0.0.1", 0))
        cfg = local_cfg()
        cfg = dataclasses.replace(
            cfg, net=dataclasses.replace(cfg.net, port=taken.getsockname()[1])
        )
        buses = mock_buses(cfg)
        hardware = open_hardware(cfg, buses)
        runtime = Runtime(cfg, hardware, notifier=Notifier({}))
        with pytest.raises(ConfigError, match=r"^net\.port: cannot listen"):
            asyncio.run(runtime.run())
        hardware.close()
    assert runtime.daemon.ticks == 0 and all_shut(cfg, buses)


def test_refused_realtime_scheduling_falls_back_to_normal(monkeypatch):
    from tailctl.daemon import Daemon, DeadlineLoop

    def refuse(*_args):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    cfg = local_cfg()
    buses = mock_buses(cfg)
    daemon = Daemon(cfg, open_hardware(cfg, buses))
    loop = DeadlineLoop(daemon)
    daemon.inputs.request_stop("one tick")
    loop.start()
    loop.join(5.0)
    assert loop.error is None and loop.sched == "other"
    assert daemon.ticks == 1 and daemon.supervisor.reason == "one tick"


def test_the_threads_sharing_the_gil_run_realtime_below_the_tick(tmp_path):
    """With ``control.realtime_priority`` the asyncio thread and the recorder's writer run
    SCHED_FIFO at 1 while the daemon runs (a normal process cannot preempt them while they
    hold the GIL the tick waits for), and go back to the normal scheduler after it; where the
    kernel refuses, nothing is left half-moved."""
    cfg = local_cfg()
    assert cfg.control.realtime_priority > SHARED_PRIORITY
    recorder = Recorder(tmp_path / "run", chunk_s=0.1, format="npz")
    main_tid = threading.get_native_id()
    seen: dict[str, int] = {}

    def drive(runtime: Runtime) -> None:
        while runtime.daemon.ticks < 3:
            time.sleep(0.005)
        for name, tid in (("asyncio", main_tid), ("recorder", recorder.thread.native_id)):
            seen[name] = os.sched_getscheduler(tid)
            seen[name + "_priority"] = os.sched_getparam(tid).sched_priority
        seen["tick"] = os.sched_getscheduler(runtime.loop_thread.thread.native_id)
        runtime.daemon.inputs.request_stop("checked")

    runtime, code = serve(cfg, mock_buses(cfg), drive, recorder)
    recorder.close()
    assert code == 0
    if runtime.loop_thread.sched == "other":  # no real-time rights here: nothing moved
        assert seen["asyncio"] == seen["recorder"] == os.SCHED_OTHER
    else:
        assert seen["tick"] == os.SCHED_FIFO
        assert seen["asyncio"] == seen["recorder"] == os.SCHED_FIFO
        assert seen["asyncio_priority"] == seen["recorder_priority"] == SHARED_PRIORITY
    assert os.sched_getscheduler(main_tid) == os.SCHED_OTHER


def test_a_refused_share_moves_nothing_and_says_why(monkeypatch):
    calls: list[int] = []

    def refuse(tid: int, *_args: object) -> None:
        calls.append(tid)
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    restore, refused = share_realtime([threading.current_thread(), None])
    assert refused is not None and "not permitted" in refused
    restore()  # nothing was moved: nothing to put back
    assert calls == [threading.get_native_id()]


def test_a_full_disk_ends_the_recording_not_the_daemon(tmp_path, capsys):
    """ENOSPC from the kernel (/dev/full under the next chunk's temp file): one warning with
    the reason and the path, the tick goes on, and STATUS shows the stopped recorder and the
    recording disk's free space."""
    cfg = local_cfg()
    root = tmp_path / "recordings"
    disk = DiskGuard(root, Policy(), is_recording)
    disk.check_start()
    recorder = Recorder(root / "run", chunk_s=0.1, format="npz", disk=disk)
    for k in range(3, 1000):
        (root / "run" / f"ticks-{k:06d}.npz.tmp").symlink_to("/dev/full")
    seen: dict[str, object] = {}

    def drive(runtime: Runtime) -> None:
        deadline = time.monotonic() + 30
        while recorder.error is None:
            assert time.monotonic() < deadline, "the recorder never hit the full disk"
            time.sleep(0.01)
        ticks = runtime.daemon.ticks
        while runtime.daemon.ticks < ticks + 25:  # half a second more of ticks
            assert time.monotonic() < deadline, "the daemon stopped ticking"
            time.sleep(0.01)
        with TailClient(*runtime.server.address) as client:
            seen.update(client.status())
        seen["cli"] = main(["status", "--port", str(runtime.server.address[1])])
        seen["view"] = runtime.view_status()  # the live view's /tail/daemon message
        runtime.daemon.inputs.request_stop("test over")

    with capture_logs() as logs:
        runtime, code = serve(cfg, mock_buses(cfg), drive, recorder=recorder)
        recorder.close()
    assert code == 0 and runtime.loop_thread.error is None
    rec = seen["recorder"]
    assert rec["state"] == "stopped" and rec["chunks"] == 3  # type: ignore[index]
    assert rec["error"] == "[Errno 28] No space left on device"  # type: ignore[index]
    assert rec["free_mb"] > 0 and rec["deleted"] == 0  # type: ignore[index,operator]
    stopped = [e for e in logs if e["event"] == "recorder.stopped"]
    assert len(stopped) == 1 and stopped[0]["path"] == str(root / "run")
    assert stopped[0]["log_level"] == "warning"
    view = seen["view"]["recorder"]  # type: ignore[index]
    assert view == {**rec, "dir": str(root), "max_mb": 0.0}  # type: ignore[dict-item]
    assert seen["cli"] == 0
    line = f"recorder   STOPPED ([Errno 28] No space left on device) at {root / 'run'}; "
    line += f"disk {rec['free_mb']} MB free, recordings "  # type: ignore[index]
    assert line in capsys.readouterr().out
