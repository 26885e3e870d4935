"""Soak: the daemon on the twin in wall clock for ``--minutes N`` under a hostile network.

``.venv/bin/python tests/bench/soak.py --minutes 30`` runs the real `Runtime` (UDP server,
deadline loop, telemetry, recorder) on the twin behind the mock buses with the shipped PPC
models, and at the same time:

* a quadruped stand-in streams a 60 mm circle at 75 mm/s as TARGET chunks of 10 samples
  every 20 ms over a lossy link (`lossy.LossyLink`: a 4-datagram burst once a second plus
  5 % at random; the lost datagrams use up their seq like real ones);
* every 100th I²C transfer is NACKed (1 %), which the expander driver's retries absorb;
* a second sender fuzzes the port with malformed, mis-sized, non-finite, out-of-range and
  outbound-kind datagrams (never a valid command: it must all be dropped and counted);
* a telemetry subscriber keeps its lease and counts frames;
* the recorder writes every tick as the service's does (`recorder.enabled` into a temporary
  ``recorder.dir``: retention, the free-space guard and a new segment every
  ``recorder.segment_min``), and the soak reads every segment back.

The mock chips keep a timestamped history of every transfer for tests to assert on (about
1 kB a tick, 3.6 MB a minute); the soak empties those histories every few seconds, so the
RSS it prints is the daemon's and the twin's, not the test rig's tape.

* a Foxglove client in its own process (`tailctl.bench.foxglove_client`) subscribes to the
  live view, as a lab's laptop would.

It prints a progress line per minute and then the figures: tick lateness p50/p99/max,
overruns and the longest overrun streak, RSS as a slope after ``--warmup-min`` (least squares
over a sample every 10 s), the collector's figures, drops by reason, HOLD/SAFE transitions with
reasons, gaps bridged, telemetry frames and how complete the recording is, and every tick that
started more than 5 ms late with what the host and the daemon's threads were doing then
(`host_probe`). ``--tracemalloc`` adds the Python heap's growth after the warm-up, by traceback.
A benchmark, not a CI test: it asserts nothing.
"""

from __future__ import annotations

import argparse
import asyncio
import gc
import json
import math
import os
import socket
import sys
import tempfile
import threading
import time
import tracemalloc
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

from tailctl.bench.loop import start_viz_client
from tailctl.commands.daemon import open_recorder
from tailctl.config import load, with_backend
from tailctl.control.safety import Command, State, Transition
from tailctl.daemon import Runtime, TickRecord
from tailctl.hal.rig import MockBuses
from tailctl.net.client import TailClient
from tailctl.net.protocol import HEADER, MAGIC, Kind, encode_command, encode_samples
from tailctl.ppc import trajectories
from tailctl.ppc.pipeline import pipeline_from_config
from tailctl.sim import SimRig, WallClockRunner
from tailctl.telemetry import logs
from tailctl.telemetry.recorder import is_recording, read_recording
from tailctl.telemetry.recording_mcap import McapSink
from tailctl.telemetry.sdnotify import Notifier

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # tests/: the shared link model
from host_probe import KEEP_S, LATE_S, HostProbe  # tests/bench/: beside this script
from lossy import LossyLink

CHUNK = 10
STOP = "soak done"
RSS_EVERY_S = 10.0


def rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return math.nan


def forget_bus_histories(buses: MockBuses) -> None:
    """Empty the mock chips' transfer histories (test instrumentation, not the daemon)."""
    buses.i2c.history.clear()
    for chip in buses.expanders.values():
        chip.history.clear()
    for spi in buses.spi:
        spi.transfers.clear()
    for line in buses.lines.values():
        line.history.clear()


def stamp() -> int:
    return time.time_ns() // 1000


def ordinary_thread() -> None:
    """The normal scheduler for a stand-in of another machine: threads inherit the policy of
    the one that starts them, and the daemon's asyncio thread runs real-time."""
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


class SoakRuntime(Runtime):
    """The daemon's runtime, also keeping every transition and each tick's lateness."""

    def __init__(self, *args: Any, ticks: int, **kw: Any) -> None:
        super().__init__(*args, **kw)
        self.transitions: list[Transition] = []
        self.lateness = np.full(ticks, np.nan)
        self.deadline = np.full(ticks, np.nan)
        self.longest_streak = 0
        publish = self.daemon.on_tick
        assert publish is not None

        def on_tick(record: TickRecord) -> None:
            publish(record)
            loop = self.daemon.loop
            if record.tick <= len(self.lateness):
                self.lateness[record.tick - 1] = loop.last_lateness_s
                self.deadline[record.tick - 1] = record.t
            self.longest_streak = max(self.longest_streak, loop.streak)

        self.daemon.on_tick = on_tick

    def _on_transition(self, tr: Transition) -> None:
        super()._on_transition(tr)
        self.transitions.append(tr)


class Quadruped(threading.Thread):
    """TARGET chunks of the circle on 20 ms deadlines, through the lossy link."""

    def __init__(self, address: tuple[str, int], stop: threading.Event, seed: int) -> None:
        super().__init__(name="soak-quadruped", daemon=True)
        self.address, self.stop_event = address, stop
        self.path = trajectories.circle(radius_mm=60.0, speed_mm_s=75.0)
        self.link = LossyLink(seed)
        self.sent = 0

    def run(self) -> None:
        ordinary_thread()
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            seq = 1
            sock.sendto(encode_command(Command.RESUME, seq, stamp()), self.address)
            deadline = time.monotonic()
            i = 0
            while not self.stop_event.is_set():
                deadline += trajectories.TICK_S
                rows = self.path[np.arange(i, i + CHUNK) % len(self.path)]
                seq += 1
                if not self.link.lost(i):
                    sock.sendto(encode_samples(Kind.TARGET, rows, seq, stamp()), self.address)
                    self.sent += 1
                i += 1
                self.stop_event.wait(max(0.0, deadline - time.monotonic()))


def fuzz_datagram(rng: np.random.Generator, seq: int) -> bytes:
    """One datagram the gate must drop: never a valid steering or command datagram."""
    good = encode_samples(Kind.TARGET, [[10.0, 20.0]], seq, stamp())
    how = int(rng.integers(0, 10))
    if how == 0:
        return rng.bytes(int(rng.integers(0, 200)))
    if how == 1:
        return good[: int(rng.integers(0, len(good)))]
    if how == 2:
        return b"XXXX" + good[4:]
    if how == 3:
        return good[:4] + bytes([7]) + good[5:]  # version 7
    if how == 4:
        return good[:5] + bytes([99]) + good[6:]  # kind 99
    if how == 5:
        return good + b"\x00" * 3  # size ≠ header + payload
    if how == 6:
        return encode_samples(Kind.TARGET, [[math.nan, 1.0]], seq, stamp())
    if how == 7:
        return encode_samples(Kind.TARGET, [[500.0, 0.0]], seq, stamp())  # off the workspace
    if how == 8:
        return encode_samples(Kind.PRESSURE, [[900.0] * 10], seq, stamp())  # beyond limits
    header = HEADER.pack(MAGIC, 1, int(Kind.COMMAND), 1, seq, stamp())
    return header + (77).to_bytes(4, "little")  # no such command


class Fuzzer(threading.Thread):
    def __init__(self, address: tuple[str, int], stop: threading.Event, seed: int) -> None:
        super().__init__(name="soak-fuzzer", daemon=True)
        self.address, self.stop_event = address, stop
        self.rng = np.random.default_rng(seed + 1000)
        self.sent = 0

    def run(self) -> None:
        ordinary_thread()
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            seq = 1
            while not self.stop_event.wait(float(self.rng.uniform(0.005, 0.045))):
                sock.sendto(fuzz_datagram(self.rng, seq), self.address)
                seq += 1
                self.sent += 1


class Subscriber(threading.Thread):
    """Keeps a telemetry lease and counts frames (and ticks it saw skipped)."""

    def __init__(self, address: tuple[str, int], stop: threading.Event) -> None:
        super().__init__(name="soak-subscriber", daemon=True)
        self.address, self.stop_event = address, stop
        self.frames = 0
        self.missed = 0
        self.last_tick: int | None = None

    def run(self) -> None:
        ordinary_thread()
        with TailClient(*self.address, timeout=1.0) as client:
            renew = 0.0
            while not self.stop_event.is_set():
                now = time.monotonic()
                if now >= renew:
                    renew = now + client.subscribe() / 2
                frame = client.telemetry(timeout=0.5)
                if frame is None:
                    continue
                if self.last_tick is not None and frame.tick > self.last_tick + 1:
                    self.missed += frame.tick - self.last_tick - 1
                self.last_tick = frame.tick
                self.frames += 1


def rss_slope_mb_h(samples: list[tuple[float, float]], after_s: float) -> float:
    """Least-squares slope of RSS (MB) over time (h), from ``after_s`` on."""
    pts = np.array([(t, mb) for t, mb in samples if t >= after_s])
    if len(pts) < 3:
        return math.nan
    return float(np.polyfit(pts[:, 0] / 3600.0, pts[:, 1], 1)[0])


def late_ticks(
    runtime: SoakRuntime, probe: HostProbe, period: float, first: int, end: int
) -> list[dict]:
    """The ticks ``first..end-1`` (0-based) that started more than `LATE_S` late, with the
    probes' causes (asked while the probes still hold that time)."""
    lat, deadline = runtime.lateness[first:end], runtime.deadline[first:end]
    out = []
    for i in np.flatnonzero(lat > LATE_S):
        d, late = float(deadline[i]), float(lat[i])
        causes = probe.causes(d + late, d, period) or ["unexplained"]
        out.append({"tick": first + int(i) + 1, "late_ms": round(late * 1e3, 2), "causes": causes})
    return out


def cause_counts(late: list[dict]) -> dict[str, int]:
    """How many late ticks each kind of cause overlapped (a tick may have several)."""
    counts: dict[str, int] = {}
    for row in late:
        for kind in {c.split(" (")[0].split(" on ")[0] for c in row["causes"]}:
            counts[kind] = counts.get(kind, 0) + 1
    return dict(sorted(counts.items(), key=lambda kv: -kv[1]))


class TimedStream:
    """The log writer's stream, each write and flush timed as a probe event."""

    def __init__(self, stream: Any, probe: HostProbe) -> None:
        self._stream = stream
        self.write = stream.write
        self.flush = stream.flush
        probe.wrap(self, "write", "log write")
        probe.wrap(self, "flush", "log write")


def heap_line(stat: tracemalloc.StatisticDiff) -> str:
    """One allocation site's growth, with the five innermost frames of its traceback."""
    frames = " <- ".join(
        f"{f.filename.split('site-packages/')[-1]}:{f.lineno}" for f in stat.traceback[:5]
    )
    return f"{stat.size_diff / 1e3:+.1f} kB in {stat.count_diff:+d} blocks: {frames}"


def gen2_types() -> Counter[str]:
    """The collector's oldest generation by type: what a growing gen2 count is made of."""
    return Counter(type(o).__name__ for o in gc.get_objects(generation=2))


def soak(
    minutes: float,
    seed: int,
    out: Path,
    warmup_min: float,
    trace: bool,
    segment_min: float | None = None,
) -> dict[str, Any]:
    import dataclasses

    cfg = with_backend(load(None), "mock")
    cfg = dataclasses.replace(
        cfg,
        net=dataclasses.replace(cfg.net, bind="127.0.0.1", port=0),
        viz=dataclasses.replace(cfg.viz, enabled=True, bind="127.0.0.1", port=0),
        recorder=dataclasses.replace(
            cfg.recorder,
            enabled=True,
            dir=str(out),
            segment_min=cfg.recorder.segment_min if segment_min is None else segment_min,
        ),
    )
    seconds = minutes * 60.0
    warmup_s = min(warmup_min * 60.0, seconds / 2)
    period = 1.0 / cfg.control.rate_hz
    rss_launch = rss_mb()
    probe = HostProbe().start()
    if logs.writer() is not None:
        logs.writer().stream = TimedStream(logs.writer().stream, probe)
    rig = SimRig(cfg, seed=seed)
    rig.buses.i2c.faults.nack_every = 100
    probe.wrap(rig.twin, "step", "twin step (test rig)", min_s=0.002)
    recorder = open_recorder(rig.cfg, None)
    assert recorder is not None
    probe.wrap(McapSink, "write", "recorder chunk write")  # every segment's
    runtime = SoakRuntime(
        rig.cfg,
        rig.hardware,
        pipeline=pipeline_from_config(rig.cfg),
        recorder=recorder,
        notifier=Notifier({}),
        ticks=int((seconds + 120) * cfg.control.rate_hz),
    )
    daemon = runtime.daemon
    probe.watch_tick(daemon)
    rig.twin.on_mocap(lambda _t, y, z: daemon.inputs.put_mocap((y, z), time.monotonic()))
    runner = WallClockRunner(rig.twin).start()
    stop = threading.Event()
    figures: dict[str, Any] = {}
    rss: list[tuple[float, float]] = []
    heap: dict[str, Any] = {}

    async def main() -> int:
        task = asyncio.ensure_future(runtime.run())
        while daemon.ticks == 0 and not task.done():
            await asyncio.sleep(0.01)
        if runtime.viz is None:
            raise RuntimeError(f"soak: the live view did not start: {runtime.viz_error}")
        probe.wrap(runtime.viz, "flush", "live-view flush")
        viewer = await start_viz_client(runtime.viz.address, seconds + 60.0)
        address = runtime.server.address
        threads = [Quadruped(address, stop, seed), Fuzzer(address, stop, seed)]
        threads.append(Subscriber(address, stop))
        for th in threads:
            th.start()
        wall0 = time.monotonic()
        next_report, next_rss = wall0 + 60.0, wall0
        gen2_start = None
        late: list[dict] = []
        checked = 0
        while (now := time.monotonic()) - wall0 < seconds and not task.done():
            await asyncio.sleep(0.5)
            forget_bus_histories(rig.buses)
            done = max(checked, daemon.ticks - 1)  # the newest tick may be mid-way
            late += late_ticks(runtime, probe, period, checked, done)
            checked = done
            probe.forget(now - KEEP_S)
            if now >= next_rss:
                next_rss += RSS_EVERY_S
                rss.append((now - wall0, rss_mb()))
            if gen2_start is None and now - wall0 >= warmup_s:
                gen2_start = gen2_types()
                if trace:
                    tracemalloc.start(8)
                    heap["start"] = tracemalloc.take_snapshot()
            if now >= next_report:
                next_report += 60.0
                # The daemon's own bounded figure: a percentile over the whole run so far
                # would grow the heap's high-water mark by ~6 MB/h (what the slope measured).
                p99 = daemon.loop.lateness_us()["p99"]
                print(
                    f"{(now - wall0) / 60:5.1f} min  state {daemon.supervisor.state.name:<4} "
                    f"ticks {daemon.ticks}  p99 {p99:.0f} µs  "
                    f"overruns {daemon.loop.overruns}  RSS {rss_mb():.1f} MB  "
                    f"transitions {len(runtime.transitions)}",
                    flush=True,
                )
        if trace and "start" in heap:
            growth = tracemalloc.take_snapshot().compare_to(heap["start"], "traceback")
            heap["top"] = [heap_line(stat) for stat in growth[:15]]
            tracemalloc.stop()
        gen2_end = gen2_types()
        stop.set()
        for th in threads:
            th.join()
        viewer.terminate()
        await viewer.wait()
        wall = time.monotonic() - wall0
        run_ticks = daemon.ticks
        daemon.inputs.request_stop(STOP)
        code = await task
        quad, fuzz, sub = threads
        assert isinstance(quad, Quadruped) and isinstance(fuzz, Fuzzer)
        assert isinstance(sub, Subscriber)
        lat = runtime.lateness[:run_ticks] * 1e6
        lat = lat[np.isfinite(lat)]
        gate = runtime.server.gate
        t0 = runtime.transitions[0].t
        late += late_ticks(runtime, probe, period, checked, run_ticks)
        figures.update(
            minutes=round(wall / 60, 2),
            ticks=daemon.ticks,
            lateness_us={
                "p50": round(float(np.percentile(lat, 50)), 1),
                "p99": round(float(np.percentile(lat, 99)), 1),
                "max": round(float(lat.max()), 1),
            },
            overruns=daemon.loop.overruns,
            skipped=daemon.loop.skipped,
            longest_overrun_streak=runtime.longest_streak,
            rss_mb={
                "launch": round(rss_launch, 1),
                f"after_{warmup_s / 60:g}_min": round(
                    next((mb for t, mb in rss if t >= warmup_s), math.nan), 1
                ),
                "end": round(rss[-1][1], 1),
                "slope_mb_per_h_after_warmup": round(rss_slope_mb_h(rss, warmup_s), 3),
            },
            gc={
                "gen2_objects_after_warmup": sum((gen2_start or Counter()).values()),
                "gen2_objects_end": sum(gen2_end.values()),
                "gen2_growth_by_type": dict((gen2_end - (gen2_start or Counter())).most_common(8)),
            },
            host=probe.host_summary(),
            late_ticks={"count": len(late), "by_cause": cause_counts(late), "ticks": late},
            target_stream={
                "datagrams": quad.link.lost_count + quad.sent,
                "lost_on_link": quad.link.lost_count,
            },
            fuzz_sent=fuzz.sent,
            accepted=gate.accepted,
            dropped={r: n for r, n in gate.dropped.items() if n},
            sender_restarts=gate.restarts,
            i2c_transfers=rig.buses.i2c.faults.transfers,
            i2c_nacks_injected=rig.buses.i2c.faults.transfers // rig.buses.i2c.faults.nack_every,
            gaps={
                "bridged": daemon.supervisor.gaps_bridged,
                "longest_ms": round(daemon.supervisor.longest_gap_s * 1000, 1),
            },
            transitions=[
                {
                    "t": round(tr.t - t0, 2),
                    "to": tr.new.name,
                    "why": tr.reason,
                }
                for tr in runtime.transitions
            ],
            holds=sum(tr.new is State.HOLD for tr in runtime.transitions),
            safes_other_than_the_stop=sum(
                tr.new is State.SAFE and tr.reason != STOP for tr in runtime.transitions
            ),
            telemetry={"frames": sub.frames, "ticks_not_seen": sub.missed},
            publish_errors=daemon.publish_errors,
            twin_late_s=round(runner.late_s, 3),
            sched=runtime.loop_thread.sched,
        )
        if "top" in heap:
            figures["python_heap_growth_after_warmup"] = heap["top"]
        return code

    try:
        code = asyncio.run(main())
    finally:
        recorder.close()
        rig.hardware.close()
        runner.stop()
        probe.stop()
    figures["gc"]["unreachable_at_exit"] = gc.collect()
    segments = [read_recording(path) for path in sorted(out.iterdir()) if is_recording(path)]
    ticks = np.concatenate([rec.ticks["tick"] for rec in segments])
    t = np.concatenate([rec.ticks["t"] for rec in segments])
    expected = figures["ticks"]
    missing = expected - len(ticks)
    figures["recording"] = {
        "rows": len(ticks),
        "daemon_ticks": expected,
        "missing_rows": int(missing),
        "missing_s": round(missing / cfg.control.rate_hz, 3),
        "tick_numbers_contiguous": bool(np.all(np.diff(ticks) == 1)),
        "span_s": round(float(t[-1] - t[0]), 2) if len(t) else 0.0,
        "mocap_rows": sum(len(rec.mocap["t"]) for rec in segments),
        "segments": len(segments),
        "error": None if recorder.error is None else str(recorder.error),
    }
    figures["exit_code"] = code
    return figures


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--minutes", type=float, default=30.0)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, help="recorder.dir (new; default: a temp dir)")
    parser.add_argument(
        "--warmup-min", type=float, default=10.0, help="minutes before the RSS slope starts"
    )
    parser.add_argument(
        "--tracemalloc", action="store_true", help="also the Python heap's growth (slower)"
    )
    parser.add_argument(
        "--segment-min",
        type=float,
        default=None,
        help="recorder.segment_min (default the service's): shorter, to see several new segments",
    )
    parser.add_argument("--json", action="store_true", help="the figures as one JSON object")
    args = parser.parse_args()
    logs.configure("warning", "json")
    with tempfile.TemporaryDirectory(prefix="tailctl-soak-") as tmp:
        out = args.out or Path(tmp) / "recordings"
        figures = soak(
            args.minutes, args.seed, out, args.warmup_min, args.tracemalloc, args.segment_min
        )
    logs.flush()
    if args.json:
        print(json.dumps(figures))
    else:
        for key, value in figures.items():
            print(f"{key:24} {value}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
