"""What the host and the daemon's own threads were doing when a tick started late.

The soak installs these probes around the real runtime (they wrap calls, they change no
behaviour) and, after the run, names a cause for every tick that started later than
``LATE_S``:

* the collector: ``gc.callbacks`` gives the start and end of every collection, its
  generation and the thread that ran it;
* the recorder's and anyone's ``os.fsync``, the log writer's writes, the live view's flush:
  each call's start and end and its thread;
* the host: ``/proc/stat`` sampled every ``CPU_PERIOD_S`` for CPU steal (a hypervisor took
  the cores) and for the busy time of other processes (``/proc/self/stat`` is ours);
* the tick thread's own wait (`TickWait`): from the end of one tick to the start of the next
  it should switch out once, to sleep. More voluntary switches are waits for the GIL; a grown
  run-queue delay (``/proc/self/task/*/schedstat``) is a wait for a CPU, its own or that of
  the thread that held the GIL; neither is time the guest did not run at all.

A late tick is explained by an event that overlaps the window from one period before its
deadline to its start, or by a host sample around it with steal or a busy machine; a tick
that nothing explains is listed as such, never dropped. The soak asks for the causes every
half second and then `forget`s what is older than `KEEP_S`, so the probe's own memory is flat
from the start: a first version kept 20,000 events and was most of the soak's RSS slope
(≈ 6 MB/h) until its ring was full.
"""

from __future__ import annotations

import gc
import os
import resource
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

LATE_S = 0.005
CPU_PERIOD_S = 0.5
EVENTS_KEPT = 20_000
#: Events and samples older than this are forgotten once the soak has asked about them.
KEEP_S = 5.0
SAMPLES_KEPT = 240
#: Shorter events cannot make a tick 5 ms late on their own; they are not kept.
MIN_EVENT_S = 0.0005
#: Other processes using more than this many cores leave the tick thread waiting for one.
BUSY_CORES = 0.75
#: Steal above this share of the machine's time is the hypervisor's.
STEAL_SHARE = 0.02
#: A tick that starts this late gets its wait explained by `TickWait`.
WAIT_LATE_S = 0.002
#: Ticks between re-listings of the process's threads (they start and end).
RELIST_TICKS = 250


@dataclass(frozen=True)
class Event:
    kind: str
    start: float
    end: float
    thread: str


class HostProbe:
    """Timestamps of the events that can delay a tick, kept in bounded rings."""

    def __init__(self) -> None:
        self.events: deque[Event] = deque(maxlen=EVENTS_KEPT)
        self.cpu: deque[tuple[float, float, float, float]] = deque(maxlen=SAMPLES_KEPT)
        self._steal_s = self._total_s = self._others_s = 0.0
        self._gc_start: dict[int, float] = {}
        self._undo: list[Callable[[], None]] = []
        self._stop = threading.Event()
        self._sampler = threading.Thread(target=self._sample, name="host-probe", daemon=True)
        self.ticks_per_s = os.sysconf("SC_CLK_TCK")
        self.cores = os.cpu_count() or 1

    # ---- probes

    def _on_gc(self, phase: str, info: dict[str, Any]) -> None:
        ident = threading.get_ident()
        if phase == "start":
            self._gc_start[ident] = time.monotonic()
            return
        start = self._gc_start.pop(ident, None)
        if start is not None and time.monotonic() - start >= MIN_EVENT_S:
            name = f"gc gen {info['generation']}"
            self.events.append(
                Event(name, start, time.monotonic(), threading.current_thread().name)
            )

    def wrap(self, owner: Any, attr: str, kind: str, min_s: float = MIN_EVENT_S) -> None:
        """Time every call of ``owner.attr`` as an event of ``kind`` (kept if ≥ ``min_s``)."""
        inner = getattr(owner, attr)
        events = self.events

        def timed(*args: Any, **kw: Any) -> Any:
            start = time.monotonic()
            try:
                return inner(*args, **kw)
            finally:
                end = time.monotonic()
                if end - start >= min_s:
                    events.append(Event(kind, start, end, threading.current_thread().name))

        setattr(owner, attr, timed)
        self._undo.append(lambda: setattr(owner, attr, inner))

    def watch_tick(self, daemon: Any) -> None:
        """Explain the tick thread's late starts (`TickWait` around ``daemon.tick``)."""
        wait = TickWait(self.events)
        inner = daemon.tick

        def tick(deadline: float) -> Any:
            wait.started(deadline)
            try:
                return inner(deadline)
            finally:
                wait.ended()

        daemon.tick = tick
        self._undo.append(lambda: setattr(daemon, "tick", inner))

    def start(self) -> HostProbe:
        gc.callbacks.append(self._on_gc)
        self._undo.append(lambda: gc.callbacks.remove(self._on_gc))
        self.wrap(os, "fsync", "fsync")
        self._sampler.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._sampler.join()
        for undo in reversed(self._undo):
            undo()
        self._undo.clear()

    # ---- the host

    def _jiffies(self) -> tuple[float, float, float]:
        """(total, steal, busy of other processes) in seconds since boot, over all cores."""
        with open("/proc/stat") as f:
            fields = [int(v) for v in f.readline().split()[1:]]
        user, nice, system, idle, iowait, irq, softirq, steal = (fields + [0] * 8)[:8]
        total = user + nice + system + idle + iowait + irq + softirq + steal
        busy = user + nice + system + irq + softirq
        with open("/proc/self/stat") as f:
            own = f.read().rsplit(")", 1)[1].split()
        ours = int(own[11]) + int(own[12])  # utime, stime
        hz = self.ticks_per_s
        return total / hz, steal / hz, (busy - ours) / hz

    def _sample(self) -> None:
        last = self._jiffies()
        while not self._stop.wait(CPU_PERIOD_S):
            now = self._jiffies()
            total = max(now[0] - last[0], 1e-9)
            steal = (now[1] - last[1]) / total
            others = (now[2] - last[2]) / total * self.cores
            self.cpu.append((time.monotonic(), steal, others, total))
            self._total_s += total
            self._steal_s += steal * total
            self._others_s += others * total
            last = now

    # ---- after the run

    def forget(self, before: float) -> None:
        """Drop the events that ended, and the samples taken, before ``before``."""
        events, cpu = self.events, self.cpu
        while events and events[0].end < before:
            events.popleft()
        while cpu and cpu[0][0] < before:
            cpu.popleft()

    def causes(self, started: float, deadline: float, period: float) -> list[str]:
        """Every probe event or host condition that overlaps ``[deadline - period, started]``."""
        lo, hi = deadline - period, started
        found = []
        for ev in self.events:
            if ev.end >= lo and ev.start <= hi:
                found.append(f"{ev.kind} on {ev.thread} ({(ev.end - ev.start) * 1e3:.1f} ms)")
        for t, steal, others, _total in self.cpu:
            if t - CPU_PERIOD_S <= hi and t >= lo:
                if steal > STEAL_SHARE:
                    found.append(f"CPU steal {steal:.0%}")
                if others > BUSY_CORES:
                    found.append(f"other processes busy ({others:.2f} of {self.cores} cores)")
        return sorted(set(found))

    def host_summary(self) -> dict[str, float]:
        """The run's mean steal share and mean cores used by other processes."""
        total = max(self._total_s, 1e-9)
        return {
            "steal": round(self._steal_s / total, 4),
            "other_cores": round(self._others_s / total, 3),
        }


class TickWait:
    """What the tick thread waited for between the end of one tick and the start of the next.

    Called from the tick thread only; reads its own switch counts (``getrusage`` per thread)
    and every thread's run-queue delay through descriptors kept open (about 2 µs a thread).
    """

    def __init__(self, events: deque[Event]) -> None:
        self.events = events
        self._fds: dict[int, int] = {}
        self._ticks = 0
        self._before: tuple[resource.struct_rusage, dict[int, int]] | None = None

    def _relist(self) -> None:
        now = {int(t) for t in os.listdir("/proc/self/task")}
        for tid in set(self._fds) - now:
            os.close(self._fds.pop(tid))
        for tid in now - set(self._fds):
            try:
                self._fds[tid] = os.open(f"/proc/self/task/{tid}/schedstat", os.O_RDONLY)
            except FileNotFoundError:  # ended between the listing and the open
                continue

    def _run_delays(self) -> dict[int, int]:
        """Nanoseconds each thread has spent runnable but waiting for a CPU."""
        out = {}
        for tid, fd in self._fds.items():
            try:
                out[tid] = int(os.pread(fd, 96, 0).split()[1])
            except (OSError, IndexError):  # the thread ended
                continue
        return out

    def ended(self) -> None:
        if self._ticks % RELIST_TICKS == 0:
            self._relist()
        self._ticks += 1
        self._before = (resource.getrusage(resource.RUSAGE_THREAD), self._run_delays())

    def started(self, deadline: float) -> None:
        now = time.monotonic()
        if now - deadline < WAIT_LATE_S or self._before is None:
            return
        usage, delays = resource.getrusage(resource.RUSAGE_THREAD), self._run_delays()
        frames = sys._current_frames()
        self.events.append(Event(self._cause(usage, delays, frames), deadline, now, "tick"))

    def _cause(
        self, usage: resource.struct_rusage, delays: dict[int, int], frames: dict[int, Any]
    ) -> str:
        before_usage, before_delays = self._before or (usage, delays)
        own = threading.get_native_id()
        grown = {
            tid: (ns - before_delays[tid]) / 1e6
            for tid, ns in delays.items()
            if tid in before_delays
        }
        gil_waits = usage.ru_nvcsw - before_usage.ru_nvcsw - 1  # one switch is the sleep
        preempted = usage.ru_nivcsw - before_usage.ru_nivcsw
        own_ms = grown.pop(own, 0.0)
        if gil_waits > 0:
            tid, ms = max(grown.items(), key=lambda kv: kv[1], default=(0, 0.0))
            if ms < 0.5:
                return f"GIL wait ({gil_waits}x; no thread of ours short of a CPU)"
            name, where = _thread_at(tid, frames)
            return f"GIL wait behind {name} ({gil_waits}x; it waited {ms:.1f} ms for a CPU{where})"
        if own_ms >= 0.5 or preempted:
            return f"tick thread waiting for a CPU ({own_ms:.1f} ms, preempted {preempted}x)"
        return "guest not running (no GIL or CPU wait seen by the guest)"


def _thread_at(tid: int, frames: dict[int, Any]) -> tuple[str, str]:
    """A thread's name and the line it is at (" at file:line function"), from its native id."""
    for th in threading.enumerate():
        if th.native_id == tid:
            frame = frames.get(th.ident) if th.ident is not None else None
            if frame is None:
                return th.name, ""
            code = frame.f_code
            return (
                th.name,
                f" at {os.path.basename(code.co_filename)}:{frame.f_lineno} {code.co_name}",
            )
    return f"thread {tid} (not Python's)", ""
