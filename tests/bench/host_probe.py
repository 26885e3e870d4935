"""What the host and the daemon's own threads were doing when a tick started late.

The soak installs these probes around the real runtime (they wrap calls, they change no
behaviour) and, after the run, names a cause for every tick that started later than
``LATE_S``:

* the collector: ``gc.callbacks`` gives the start and end of every collection, its
  generation and the thread that ran it;
* the recorder's and anyone's ``os.fsync``, the log writer's writes, the live view's flush:
  each call's start and end and its thread;
* the host: ``/proc/stat`` sampled every ``CPU_PERIOD_S`` for CPU steal (a hypervisor took
  the cores) and for the busy time of other processes (``/proc/self/stat`` is ours).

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
