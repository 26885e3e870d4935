"""`tailctl run | monitor | status | bench loop`: the daemon and the tools that watch it.

``bench`` is a verb group other modules extend: ``bench_group(sub).add_parser("ppc", …)``
returns the same group whichever module registers first.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from tailctl.bench.loop import bench_loop
from tailctl.cli import (
    EXIT_FAULT,
    EXIT_OK,
    UsageError,
    add_plant_option,
    bench_group,
    config_from_args,
)
from tailctl.config import N_CHANNELS, Config
from tailctl.daemon import Runtime, recording_header
from tailctl.hal.rig import open_hardware
from tailctl.net.protocol import TelemetryFlag
from tailctl.ppc.feedback_state import FeedbackMemory
from tailctl.ppc.pipeline import pipeline_or_reason
from tailctl.telemetry import logs
from tailctl.telemetry.recorder import Recorder, is_recording
from tailctl.telemetry.retention import DiskGuard, Policy

# ------------------------------------------------------------------------------ run


def open_recorder(cfg: Config, record: str | None) -> Recorder | None:
    """The run's recorder, after retention and the free-space margin (ConfigError: one line).

    ``--record DIR`` is the person's own folder: its free space is watched, nothing is deleted
    and it is not split; ``recorder.enabled`` records into ``recorder.dir`` under retention.
    """
    rec = cfg.recorder
    if record is None and not rec.enabled:
        return None
    if record is not None:
        path = Path(record)
        disk = DiskGuard(path, Policy.from_config(rec), is_recording, retain=False)
    else:
        root = cfg.resolve(rec.dir)
        path = root / time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
        disk = DiskGuard(root, Policy.from_config(rec), is_recording)
    disk.check_start()
    return Recorder(
        path,
        recording_header(cfg),
        chunk_s=rec.chunk_s,
        rate_hz=cfg.control.rate_hz,
        format=rec.format,
        disk=disk,
        segment_s=0.0 if record is not None else rec.segment_min * 60.0,
    )


def _run(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    logs.configure(cfg.logging.level, cfg.logging.format)
    runner = None
    try:
        if args.sim:
            from tailctl.sim import SimRig, WallClockRunner
            from tailctl.sim.plant import nominal

            rig = SimRig(cfg, params=nominal(args.plant))
            cfg, hardware = rig.cfg, rig.hardware
        else:
            hardware = open_hardware(cfg)
        try:
            pipeline, why_not = pipeline_or_reason(cfg)
            recorder = open_recorder(cfg, args.record)
            runtime = Runtime(
                cfg,
                hardware,
                pipeline=pipeline,
                ppc_unavailable=why_not,
                recorder=recorder,
                viz_default=args.sim,
                memory=None if pipeline is None else FeedbackMemory.for_pipeline(cfg, pipeline),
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
    from tailctl.net.keyfile import key_for

    cfg = config_from_args(args)
    port = args.port if args.port is not None else cfg.net.port
    return TailClient(args.host, port, key=key_for(cfg, args.key), timeout=args.timeout)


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
    fb = status.get("feedback", {})
    print(f"mode       {status.get('mode')}   ppc: {status.get('ppc')}")
    print(f"feedback   {fb.get('in_effect')} (ppc.feedback: {fb.get('setting')})")
    if "state" in fb:
        print(f"learned    {state_line(fb['state'])}")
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
        print(f"recorder   {recorder_line(status['recorder'])}")
    if "viz" in status:
        print(f"live view  {status['viz']}")
    return EXIT_OK


def _age(seconds: float) -> str:
    for unit, size in (("d", 86_400), ("h", 3_600), ("min", 60)):
        if seconds >= size:
            return f"{seconds / size:.1f} {unit}"
    return f"{seconds:.0f} s"


def state_line(state: dict[str, Any]) -> str:
    """The feedback's state file in one line of `tailctl status`: loaded or why not, and how
    old the state on disk is."""
    line = (
        "loaded from the state file" if state.get("loaded") else f"cold start ({state.get('why')})"
    )
    age = state.get("age_s")
    if age is not None:
        line += f"; the state on disk is {_age(float(age))} old"
    if state.get("unsaved"):
        line += "; the last save FAILED (the daemon's log: feedback.state_unsaved)"
    return line


def recorder_line(rec: dict[str, Any]) -> str:
    """The recorder's state and its disk in one line of `tailctl status`."""
    state = rec.get("state", "?")
    if state == "stopped":
        line = f"STOPPED ({rec.get('error')}) at {rec.get('path')}"
    else:
        line = f"{state} {rec.get('path')}, {rec.get('chunks')} chunks"
    if "free_mb" in rec:
        line += (
            f"; disk {rec.get('free_mb')} MB free, recordings {rec.get('used_mb')} MB, "
            f"{rec.get('deleted')} deleted"
        )
    return line


def _fmt(values: np.ndarray) -> str:
    return " ".join("  --  " if not math.isfinite(v) else f"{v:6.1f}" for v in values)


def _feedback(flags: int) -> str:
    if flags & TelemetryFlag.FEEDBACK_MOCAP:
        return "mocap"
    return "estimate" if flags & TelemetryFlag.FEEDBACK_ESTIMATE else "off"


def monitor_table(t: Any) -> str:
    """One screen of a TELEMETRY record (`tailctl.net.protocol.Telemetry`)."""
    inflate = "".join("I" if t.valve_bits >> k & 1 else "." for k in range(N_CHANNELS))
    deflate = "".join("D" if t.valve_bits >> (N_CHANNELS + k) & 1 else "." for k in range(10))
    age = "none" if t.target_age_ms == 0xFFFF else f"{t.target_age_ms} ms"
    return "\n".join(
        [
            f"tick {t.tick:>9}  state {t.state_name:<5} {t.reason}  feedback {_feedback(t.flags)}",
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


def _bench_loop(args: argparse.Namespace) -> int:
    if args.seconds <= 0 or not 1.0 <= args.rate <= 500.0:
        raise UsageError("--seconds must be positive and --rate within 1..500 Hz")
    cfg = config_from_args(args)
    pipeline = None
    if args.input == "target":
        pipeline, why_not = pipeline_or_reason(cfg)
        if pipeline is None:
            raise UsageError(f"bench loop --input target: {why_not}")
    logs.configure("warning", "json")
    figures = bench_loop(
        cfg, args.seconds, args.rate, args.realtime, pipeline=pipeline, viz_client=args.viz_client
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
    add_plant_option(p)
    p.add_argument("--record", metavar="DIR", help="record every tick into DIR (new)")
    p.set_defaults(func=_run)

    def client_options(parser: argparse.ArgumentParser) -> None:
        parser.add_argument("--host", default="127.0.0.1", help="daemon address")
        parser.add_argument("--port", type=int, help="daemon UDP port (default: net.port)")
        parser.add_argument("--timeout", type=float, default=1.0, metavar="S")
        parser.add_argument("--key", metavar="FILE", help="key file (default: net.key_file)")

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
    p.add_argument(
        "--viz-client",
        action="store_true",
        help="live view on; alternating 5 s windows without / with a subscribed Foxglove client",
    )
    p.set_defaults(func=_bench_loop)
