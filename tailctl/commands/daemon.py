"""`tailctl run | monitor | status | bench loop`: the daemon and the tools that watch it.

``bench`` is a verb group other modules extend: ``bench_group(sub).add_parser("ppc", …)``
returns the same group whichever module registers first.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import resource
import socket
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from tailctl.cli import EXIT_FAULT, EXIT_OK, UsageError, config_from_args
from tailctl.config import N_CHANNELS, Config, with_backend
from tailctl.daemon import Runtime, TickRecord, recording_header
from tailctl.hal.rig import Hardware, open_hardware
from tailctl.net.protocol import STATE_NAMES, Command, Kind, encode_command, encode_samples
from tailctl.ppc import trajectories
from tailctl.telemetry import logs
from tailctl.telemetry.recorder import Recorder
from tailctl.telemetry.sdnotify import Notifier

_BENCH_GROUPS: dict[int, Any] = {}
WARMUP_TICKS = 10


def bench_group(sub: Any) -> Any:
    """The ``bench`` verb's sub-commands group (created on first use)."""
    parser = sub.choices.get("bench")
    if parser is None:
        parser = sub.add_parser("bench", help="benchmarks that print figures")
        group = parser.add_subparsers(dest="bench_what", metavar="WHAT")
        group.required = True
        _BENCH_GROUPS[id(parser)] = group
    return _BENCH_GROUPS[id(parser)]


# ------------------------------------------------------------------------------ run


def _pipeline(cfg: Config) -> tuple[Any, str | None]:
    """The PPC pipeline for TARGET mode (shipped models unless ``ppc.models_dir`` is set), or
    None and why not: PRESSURE mode runs either way."""
    from tailctl.ppc.models import ModelError
    from tailctl.ppc.pipeline import PipelineError, pipeline_from_config

    try:
        return pipeline_from_config(cfg), None
    except (PipelineError, ModelError, OSError) as exc:
        return None, f"ppc unavailable: {exc}"


def _recorder(cfg: Config, record: str | None) -> Recorder | None:
    if record is None and not cfg.recorder.enabled:
        return None
    if record is not None:
        path = Path(record)
    else:
        path = cfg.resolve(cfg.recorder.dir) / time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    return Recorder(
        path, recording_header(cfg), chunk_s=cfg.recorder.chunk_s, rate_hz=cfg.control.rate_hz
    )


def _run(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    logs.configure(cfg.logging.level, cfg.logging.format)
    runner = None
    try:
        if args.sim:
            from tailctl.sim import SimRig, WallClockRunner

            rig = SimRig(cfg)
            cfg, hardware = rig.cfg, rig.hardware
        else:
            hardware = open_hardware(cfg)
        try:
            pipeline, why_not = _pipeline(cfg)
            recorder = _recorder(cfg, args.record)
            runtime = Runtime(
                cfg, hardware, pipeline=pipeline, ppc_unavailable=why_not, recorder=recorder
            )
            if args.sim:
                inputs = runtime.daemon.inputs
                rig.twin.on_mocap(lambda _t, y, z: inputs.put_mocap((y, z), time.monotonic()))
                runner = WallClockRunner(rig.twin).start()
            try:
                code = asyncio.run(runtime.run())
            finally:
                if recorder is not None:
                    recorder.close()
        finally:
            hardware.close()
            if runner is not None:
                runner.stop()
    finally:
        logs.flush()
    return code


# -------------------------------------------------------------------- status, monitor


def _client(args: argparse.Namespace) -> Any:
    from tailctl.net.client import TailClient
    from tailctl.net.keyfile import load_key

    cfg = config_from_args(args)
    port = args.port if args.port is not None else cfg.net.port
    return TailClient(args.host, port, key=load_key(cfg), timeout=args.timeout)


def _status(args: argparse.Namespace) -> int:
    with _client(args) as client:
        try:
            status = client.status()
        except TimeoutError as exc:
            print(f"tailctl: {exc}", file=sys.stderr)
            return EXIT_FAULT
    if args.json:
        print(json.dumps(status, indent=2, sort_keys=True))
        return EXIT_OK
    net = status.get("net", {})
    lat = status.get("lateness_us", {})
    print(f"state      {status.get('state')}  ({status.get('reason')})")
    print(f"mode       {status.get('mode')}   ppc: {status.get('ppc')}")
    print(
        f"ticks      {status.get('ticks')} at {status.get('rate_hz')} Hz, "
        f"{status.get('overruns')} overruns, {status.get('skipped')} skipped"
    )
    print(f"lateness   p50 {lat.get('p50')} µs  p99 {lat.get('p99')} µs  max {lat.get('max')} µs")
    print(f"accepted   {net.get('accepted')}")
    print(f"dropped    {net.get('dropped_total')} {net.get('dropped')}")
    print(f"restarts   {net.get('restarts')} senders restarted with a fresh seq")
    gaps = status.get("gaps", {})
    print(f"gaps       {gaps.get('bridged')} bridged, longest {gaps.get('longest_ms')} ms")
    print(f"refused    {status.get('refused')}")
    print(f"switches   {status.get('valve_switches')}")
    if "recorder" in status:
        print(f"recorder   {status['recorder']}")
    return EXIT_OK


def _fmt(values: np.ndarray) -> str:
    return " ".join("  --  " if not math.isfinite(v) else f"{v:6.1f}" for v in values)


def monitor_table(t: Any) -> str:
    """One screen of a TELEMETRY record (`tailctl.net.protocol.Telemetry`)."""
    inflate = "".join("I" if t.valve_bits >> k & 1 else "." for k in range(N_CHANNELS))
    deflate = "".join("D" if t.valve_bits >> (N_CHANNELS + k) & 1 else "." for k in range(10))
    age = "none" if t.target_age_ms == 0xFFFF else f"{t.target_age_ms} ms"
    return "\n".join(
        [
            f"tick {t.tick:>9}  state {t.state_name:<5} {t.reason}",
            "channel   " + " ".join(f"{k:>6}" for k in range(N_CHANNELS)),
            "kPa       " + _fmt(t.measured_kpa),
            "set-point " + _fmt(t.setpoint_kpa),
            f"valves    inflate {inflate}  deflate {deflate}",
            f"target    {_fmt(np.asarray(t.target))}  estimate {_fmt(np.asarray(t.estimate))}"
            f"  input age {age}",
            f"lateness  {t.lateness_us:7.1f} µs  skipped {t.overruns}  net drops {t.net_drops}",
        ]
    )


def _monitor(args: argparse.Namespace) -> int:
    shown = 0
    with _client(args) as client:
        try:
            lease = client.subscribe()
        except (TimeoutError, ConnectionRefusedError) as exc:
            print(f"tailctl: {exc}", file=sys.stderr)
            return EXIT_FAULT
        renew_at = time.monotonic() + lease / 2
        next_show = 0.0
        while args.count is None or shown < args.count:
            frame = client.telemetry(timeout=args.timeout)
            now = time.monotonic()
            if now >= renew_at:
                renew_at = now + client.subscribe() / 2
            if frame is None:
                print(f"tailctl: no telemetry for {args.timeout:g} s", file=sys.stderr)
                return EXIT_FAULT
            if now < next_show:
                continue
            next_show = now + 1.0 / args.rate
            clear = "\x1b[H\x1b[2J" if sys.stdout.isatty() else ""
            print(clear + monitor_table(frame), flush=True)
            shown += 1
    return EXIT_OK


# ---------------------------------------------------------------------- bench loop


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


def _cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def bench_loop(
    cfg: Config,
    seconds: float,
    rate_hz: float,
    realtime_priority: int | None = None,
    hardware: Hardware | None = None,
    targets: bool = False,
) -> dict[str, Any]:
    """Run the daemon with a local sender and subscriber; return the figures.

    On mock buses unless ``hardware`` is given (the HIL timing check passes the real rig);
    with ``targets`` the input is TARGET chunks and the PPC (shipped or configured) runs.
    """
    import dataclasses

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
    cfg = dataclasses.replace(cfg, net=dataclasses.replace(cfg.net, telemetry=(listen,)))
    if hardware is None:
        hardware = open_hardware(cfg)
    pipeline = None
    if targets:
        pipeline, why_not = _pipeline(cfg)
        if pipeline is None:
            hardware.close()
            raise UsageError(f"bench loop --input target: {why_not}")
    runtime = Runtime(cfg, hardware, pipeline=pipeline, notifier=Notifier({}))
    daemon = runtime.daemon
    latencies: list[float] = []
    last_applied: list[Any] = [None]
    publish = daemon.on_tick
    assert publish is not None

    def on_tick(record: TickRecord) -> None:
        publish(record)
        applied = record.applied
        if applied is not None and applied is not last_applied[0]:
            last_applied[0] = applied
            latencies.append(record.written_at - applied.stamp_us / 1e6)

    daemon.on_tick = on_tick
    stop = threading.Event()
    figures: dict[str, Any] = {}

    async def main() -> int:
        task = asyncio.ensure_future(runtime.run())
        while runtime.publisher is None:
            await asyncio.sleep(0.01)
        sender = _Sender(runtime.server.address, rate_hz, stop, targets)
        sender.start()
        wall0, cpu0 = time.monotonic(), _cpu_s()
        drained = 0
        while time.monotonic() - wall0 < seconds:
            await asyncio.sleep(0.1)
            with_data = True
            while with_data:
                try:
                    subscriber.recv(2048)
                    drained += 1
                except BlockingIOError:
                    with_data = False
        stop.set()
        sender.join()
        wall, cpu = time.monotonic() - wall0, _cpu_s() - cpu0 - sender.cpu_s
        daemon.inputs.request_stop("bench done")
        code = await task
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
        return code

    try:
        code = asyncio.run(main())
    finally:
        hardware.close()
        subscriber.close()
    if code != 0:
        raise RuntimeError(f"the daemon's tick loop failed: {runtime.loop_thread.error}")
    return figures


def _bench_loop(args: argparse.Namespace) -> int:
    if args.seconds <= 0 or not 1.0 <= args.rate <= 500.0:
        raise UsageError("--seconds must be positive and --rate within 1..500 Hz")
    logs.configure("warning", "json")
    figures = bench_loop(
        config_from_args(args),
        args.seconds,
        args.rate,
        args.realtime,
        targets=args.input == "target",
    )
    logs.flush()
    if args.json:
        print(json.dumps(figures))
    else:
        for key, value in figures.items():
            print(f"{key:22} {value}")
    return EXIT_OK


# ------------------------------------------------------------------------ register


def register(sub: Any, common: argparse.ArgumentParser) -> None:
    p = sub.add_parser("run", parents=[common], help="run the control daemon")
    p.add_argument("--sim", action="store_true", help="mock buses with the digital twin")
    p.add_argument("--record", metavar="DIR", help="record every tick into DIR (new)")
    p.set_defaults(func=_run)

    def client_options(parser: argparse.ArgumentParser) -> None:
        parser.add_argument("--host", default="127.0.0.1", help="daemon address")
        parser.add_argument("--port", type=int, help="daemon UDP port (default: net.port)")
        parser.add_argument("--timeout", type=float, default=1.0, metavar="S")

    p = sub.add_parser("status", parents=[common], help="the running daemon's counters")
    client_options(p)
    p.add_argument("--json", action="store_true", help="print the raw JSON")
    p.set_defaults(func=_status)

    p = sub.add_parser("monitor", parents=[common], help="live table of the daemon's telemetry")
    client_options(p)
    p.add_argument("--rate", type=float, default=10.0, help="screen updates per second")
    p.add_argument("--count", type=int, help="stop after this many updates")
    p.set_defaults(func=_monitor)

    p = bench_group(sub).add_parser(
        "loop", parents=[common], help="deadline-loop timing on mock buses"
    )
    p.add_argument("--json", action="store_true", help="one JSON object")
    p.add_argument("--rate", type=float, default=50.0, metavar="HZ")
    p.add_argument("--seconds", type=float, default=20.0, metavar="S")
    p.add_argument(
        "--realtime",
        type=int,
        metavar="PRIO",
        help="SCHED_FIFO priority of the tick thread, 0 = off (default: control.realtime_priority)",
    )
    p.add_argument(
        "--input",
        choices=("pressure", "target"),
        default="pressure",
        help="PRESSURE set-points (UDP → valve latency), or TARGET chunks with the PPC on",
    )
    p.set_defaults(func=_bench_loop)
