"""`tailctl bench loop`: the real daemon's deadline loop with a local sender and subscriber.

Figures: tick lateness, overruns, CPU, and UDP datagram → valve write latency. The HIL timing
check (`tailctl.checks.timing`) runs the same bench on the rig's own buses.

With ``viz_client`` the live view is on and the run alternates equal windows of about
`VIZ_WINDOW_S`, A B A B …: A with no Foxglove client, B with one
(`tailctl.bench.foxglove_client` in its own process, as a lab's laptop would be) subscribed
to every channel. Many short alternating windows of the same run keep a drift or a burst in
the machine's other load from passing for the client's cost (with four windows, run-to-run
p99 changes of −70 … +130 % were seen for the same code); lateness p99 and CPU are printed
for each kind of window, pooled over its windows.
"""

from __future__ import annotations

import asyncio
import dataclasses
import json
import resource
import socket
import sys
import threading
import time
from typing import Any

import numpy as np

from tailctl.config import N_CHANNELS, Config, with_backend
from tailctl.daemon import Runtime, SetpointPipeline, TickRecord
from tailctl.hal.rig import Hardware, open_hardware
from tailctl.net.protocol import STATE_NAMES, Command, Kind, encode_command, encode_samples
from tailctl.ppc import trajectories
from tailctl.telemetry.foxglove import FoxgloveServer
from tailctl.telemetry.sdnotify import Notifier

WARMUP_TICKS = 10
VIZ_WINDOW_S = 5.0


class _Sender(threading.Thread):
    """Datagrams at about the tick rate, at random phases, stamped with the monotonic clock:
    PRESSURE set-points (the daemon-side write time gives the UDP → valve latency), or
    TARGET chunks of a circle (the PPC runs every tick)."""

    CHUNK = 25

    def __init__(
        self, address: tuple[str, int], rate_hz: float, stop: threading.Event, targets: bool
    ) -> None:
        super().__init__(name="bench-sender", daemon=True)
        self.address, self.rate_hz, self.stop_event = address, rate_hz, stop
        self.path = trajectories.circle(period_s=1.0 / rate_hz) if targets else None
        self.cpu_s = 0.0
        self.sent = 0

    def _datagram(self, rng: np.random.Generator, seq: int) -> bytes:
        stamp = time.monotonic_ns() // 1000
        if self.path is None:
            rows = rng.uniform(60.0, 160.0, (1, N_CHANNELS))
            return encode_samples(Kind.PRESSURE, rows, seq, stamp)
        at = np.arange(self.sent, self.sent + self.CHUNK) % len(self.path)
        return encode_samples(Kind.TARGET, self.path[at], seq, stamp)

    def run(self) -> None:
        cpu0 = time.thread_time()
        rng = np.random.default_rng(1)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            seq = 1
            resume = encode_command(Command.RESUME, seq, time.monotonic_ns() // 1000)
            sock.sendto(resume, self.address)
            period = 1.0 / self.rate_hz
            while not self.stop_event.wait(period * rng.uniform(0.5, 1.5)):
                seq += 1
                sock.sendto(self._datagram(rng, seq), self.address)
                self.sent += 1
                self.cpu_s = time.thread_time() - cpu0
        self.cpu_s = time.thread_time() - cpu0


def _cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


@dataclasses.dataclass
class _Window:
    """One measured stretch of the run: wall and CPU seconds, lateness sample range."""

    wall_s: float
    cpu_s: float
    tick_cpu_s: float  # the tick thread's share
    loop_cpu_s: float  # the asyncio thread's share (network, live view)
    lateness_us: np.ndarray  # the window's ticks (the warm-up's left out)


def _window_figures(windows: list[_Window]) -> dict[str, Any]:
    parts = [w.lateness_us for w in windows]
    lat = np.concatenate(parts)
    wall = sum(w.wall_s for w in windows)
    return {
        "seconds": round(wall, 2),
        "lateness_p50_us": round(float(np.percentile(lat, 50)), 1),
        "lateness_p99_us": round(float(np.percentile(lat, 99)), 1),
        # each window's own p99: the spread is the machine's noise the pooled figure sits in
        "window_p99_us": [round(float(np.percentile(p, 99)), 1) for p in parts if p.size],
        "cpu_pct": round(100.0 * sum(w.cpu_s for w in windows) / wall, 2),
        "tick_thread_cpu_pct": round(100.0 * sum(w.tick_cpu_s for w in windows) / wall, 2),
        "event_loop_cpu_pct": round(100.0 * sum(w.loop_cpu_s for w in windows) / wall, 2),
    }


def _time_flushes(server: FoxgloveServer, spans: list[tuple[float, float]]) -> None:
    """Note when each of the live view's flushes starts and ends (this run's server only)."""
    flush = server.flush

    def timed() -> None:
        start = time.monotonic()
        flush()
        spans.append((start, time.monotonic()))

    server.flush = timed  # type: ignore[method-assign]


def _flush_figures(
    spans: list[tuple[float, float]], deadlines: list[float], spin_s: float
) -> dict[str, Any]:
    """How long flushes took, and how many ticks woke while one ran: a flush holding the
    interpreter lock from a tick's wake (``spin_s`` before its deadline) to the deadline is
    the one way publishing can make a tick late."""
    if not spans:
        return {"flushes": 0}
    start, end = np.asarray(spans).T
    ticks = np.sort(np.asarray(deadlines))
    woken = np.searchsorted(ticks, end + spin_s, "left") - np.searchsorted(ticks, start, "right")
    took = (end - start) * 1e3
    return {
        "flushes": len(spans),
        "flush_ms_p50": round(float(np.percentile(took, 50)), 3),
        "flush_ms_max": round(float(took.max()), 3),
        "ticks_woken_during_a_flush": int(np.clip(woken, 0, None).sum()),
    }


def _change_pct(before: float, after: float) -> float | None:
    return round(100.0 * (after - before) / before, 1) if before else None


async def start_viz_client(address: tuple[str, int], seconds: float) -> asyncio.subprocess.Process:
    """The Foxglove client in its own process; returns once it has subscribed."""
    proc = await asyncio.create_subprocess_exec(
        sys.executable,
        "-m",
        "tailctl.bench.foxglove_client",
        address[0],
        str(address[1]),
        "--seconds",
        str(seconds),
        stdout=asyncio.subprocess.PIPE,
    )
    assert proc.stdout is not None
    line = await asyncio.wait_for(proc.stdout.readline(), 30.0)
    if line.strip() != b"subscribed":
        raise RuntimeError(f"the Foxglove client did not subscribe: {line!r}")
    return proc


def bench_loop(
    cfg: Config,
    seconds: float,
    rate_hz: float,
    realtime_priority: int | None = None,
    hardware: Hardware | None = None,
    pipeline: SetpointPipeline | None = None,
    viz_client: bool = False,
) -> dict[str, Any]:
    """Run the daemon with a local sender and subscriber; return the figures.

    On mock buses unless ``hardware`` is given (the HIL timing check passes the real rig);
    with a ``pipeline`` the input is TARGET chunks and the PPC runs every tick; with
    ``viz_client`` the live view runs and windows with and without a client are compared.
    """
    if hardware is None:
        cfg = with_backend(cfg, "mock")
    control = dataclasses.replace(cfg.control, rate_hz=rate_hz)
    if realtime_priority is not None:
        control = dataclasses.replace(control, realtime_priority=realtime_priority)
    cfg = dataclasses.replace(
        cfg,
        control=control,
        net=dataclasses.replace(cfg.net, bind="127.0.0.1", port=0, allow=(), key_file=None),
    )
    subscriber = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    subscriber.bind(("127.0.0.1", 0))
    subscriber.setblocking(False)
    listen = f"127.0.0.1:{subscriber.getsockname()[1]}"
    cfg = dataclasses.replace(
        cfg,
        net=dataclasses.replace(cfg.net, telemetry=(listen,)),
        viz=dataclasses.replace(cfg.viz, enabled=viz_client, bind="127.0.0.1", port=0),
    )
    if hardware is None:
        hardware = open_hardware(cfg)
    targets = pipeline is not None
    runtime = Runtime(cfg, hardware, pipeline=pipeline, notifier=Notifier({}))
    daemon = runtime.daemon
    latencies: list[float] = []
    deadlines: list[float] = []
    flushes: list[tuple[float, float]] = []  # the live view's flushes, monotonic start, end
    last_applied: list[Any] = [None]
    publish = daemon.on_tick
    assert publish is not None

    def on_tick(record: TickRecord) -> None:
        publish(record)
        if viz_client:
            deadlines.append(record.t)
        applied = record.applied
        if applied is not None and applied is not last_applied[0]:
            last_applied[0] = applied
            latencies.append(record.written_at - applied.stamp_us / 1e6)

    daemon.on_tick = on_tick
    stop = threading.Event()
    figures: dict[str, Any] = {}

    async def main() -> int:
        task = asyncio.ensure_future(runtime.run())
        # Started: the publisher exists, and the live view listens (or has said why not).
        while runtime.publisher is None or (viz_client and not (runtime.viz or runtime.viz_error)):
            await asyncio.sleep(0.01)
        sender = _Sender(runtime.server.address, rate_hz, stop, targets)
        sender.start()
        drained = 0

        async def measure(span_s: float) -> _Window:
            nonlocal drained
            first, wall0 = daemon.loop.samples, time.monotonic()
            cpu0 = _cpu_s() - sender.cpu_s
            tick0, loop0 = daemon.loop.cpu_s, time.thread_time()
            while (left := span_s - (time.monotonic() - wall0)) > 0:
                await asyncio.sleep(min(0.1, left))
                with_data = True
                while with_data:
                    try:
                        subscriber.recv(2048)
                        drained += 1
                    except BlockingIOError:
                        with_data = False
            cpu = _cpu_s() - sender.cpu_s - cpu0
            tick, loop = daemon.loop.cpu_s - tick0, time.thread_time() - loop0
            wall = time.monotonic() - wall0
            recent = daemon.loop.recent_lateness_s()
            ticks = max(0, min(len(recent), daemon.loop.samples - max(first, WARMUP_TICKS)))
            return _Window(wall, cpu, tick, loop, recent[len(recent) - ticks :] * 1e6)

        windows: dict[str, list[_Window]] = {"without_client": [], "with_client": []}
        try:  # however the measuring ends, the daemon is stopped (its thread would hang on)
            client_messages = 0
            if viz_client:
                if runtime.viz is None:
                    raise RuntimeError(f"bench loop --viz-client: {runtime.viz_error}")
                _time_flushes(runtime.viz, flushes)
                pairs = max(2, round(seconds / (2 * VIZ_WINDOW_S)))
                span = seconds / (2 * pairs)
                for name in ("without_client", "with_client") * pairs:
                    client = None
                    if name == "with_client":
                        client = await start_viz_client(runtime.viz.address, span)
                    windows[name].append(await measure(span))
                    if client is not None:
                        out, _ = await client.communicate()
                        client_messages += sum(json.loads(out)["messages"].values())
                all_windows = [w for ws in windows.values() for w in ws]
            else:
                all_windows = [await measure(seconds)]
        finally:
            stop.set()
            sender.join()
            daemon.inputs.request_stop("bench done")
            code = await task
        wall = sum(w.wall_s for w in all_windows)
        cpu = sum(w.cpu_s for w in all_windows)
        lat = daemon.loop.recent_lateness_s()[WARMUP_TICKS:] * 1e6
        udp = np.asarray(latencies) * 1e6
        figures.update(
            rate_hz=rate_hz,
            input="target" if targets else "pressure",
            seconds=round(wall, 2),
            ticks=daemon.ticks,
            lateness_p50_us=round(float(np.percentile(lat, 50)), 1),
            lateness_p99_us=round(float(np.percentile(lat, 99)), 1),
            lateness_max_us=round(float(lat.max()), 1),
            overruns=daemon.loop.overruns,
            skipped=daemon.loop.skipped,
            cpu_pct=round(100.0 * cpu / wall, 2),
            udp_to_valve_p50_us=round(float(np.percentile(udp, 50)), 1) if udp.size else None,
            udp_to_valve_p99_us=round(float(np.percentile(udp, 99)), 1) if udp.size else None,
            datagrams=sender.sent,
            telemetry_received=drained,
            final_state=STATE_NAMES[int(daemon.supervisor.state)],
            sched=runtime.loop_thread.sched,
        )
        if viz_client:
            without = _window_figures(windows["without_client"])
            with_client = _window_figures(windows["with_client"])
            figures["viz"] = {
                "without_client": without,
                "with_client": with_client,
                "p99_change_pct": _change_pct(
                    without["lateness_p99_us"], with_client["lateness_p99_us"]
                ),
                "cpu_change_pct": _change_pct(without["cpu_pct"], with_client["cpu_pct"]),
                "windows": len(all_windows),
                **_flush_figures(flushes, deadlines, runtime.loop_thread.spin_s),
                "client_messages": client_messages,
                "server": runtime.viz.status() if runtime.viz else runtime.viz_error,
            }
        return code

    try:
        code = asyncio.run(main())
    finally:
        hardware.close()
        subscriber.close()
    if code != 0:
        raise RuntimeError(f"the daemon's tick loop failed: {runtime.loop_thread.error}")
    return figures
