"""The deadline loop: `Daemon.tick` on absolute ``time.monotonic()`` deadlines in its own
thread, and the figures it keeps.

Chosen by measurement (``tests/bench/wakeup.py``, 50 Hz, the 2-core development machine):
asyncio's timer woke 0.75 ms late at p50 and 3 ms at p99; a thread sleeping to the deadline
0.15 / 0.2 ms; sleeping to 0.3 ms before it and spinning 2 / 7 µs. SCHED_FIFO for this thread
(``control.realtime_priority``) removes the multi-millisecond outliers the normal scheduler
gives on a busy machine."""

from __future__ import annotations

import contextlib
import gc
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
import structlog

from tailctl.daemon.realtime import set_fifo
from tailctl.hal.bus import HardwareError

if TYPE_CHECKING:
    from tailctl.daemon.tick import Daemon

log = structlog.get_logger("tailctl.daemon")

# The tick thread takes the GIL back within this after waking (default 5 ms is a tick's
# quarter at 50 Hz).
SWITCH_INTERVAL_S = 0.0002
SPIN_S = 300e-6


#: Ticks of lateness kept for the percentiles (33 min at 50 Hz).
LATENESS_KEPT = 100_000


def _touched(n: int) -> np.ndarray:
    """Zeros written at allocation: ``np.zeros`` maps pages lazily, so a ring filled over
    33 minutes would add its 800 kB to RSS during the run instead of at start."""
    return np.full(n, 0.0)


@dataclass
class LoopStats:
    """Deadline-loop figures, written by the loop thread, read by telemetry and benchmarks.

    Lateness goes into a preallocated ring, so the tick allocates nothing for it and the
    memory is the same after a minute and after a month (a deque of floats grew by 3.2 MB
    until it was full: the soak's RSS growth). The percentiles are taken in a scratch
    buffer of the ring's size, not in temporaries that grow with the ring while it fills:
    those moved the heap's high-water mark up with every status reply for 33 minutes.
    """

    overruns: int = 0
    skipped: int = 0
    streak: int = 0
    lateness_s: np.ndarray = field(default_factory=lambda: _touched(LATENESS_KEPT))
    samples: int = 0
    last_lateness_s: float = 0.0
    max_lateness_s: float = 0.0
    cpu_s: float = 0.0
    _scratch: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self._scratch = _touched(len(self.lateness_s))

    def add_lateness(self, late: float) -> None:
        self.lateness_s[self.samples % len(self.lateness_s)] = late
        self.samples += 1
        self.last_lateness_s = late
        self.max_lateness_s = max(self.max_lateness_s, late)

    def recent_lateness_s(self) -> np.ndarray:
        """The kept lateness figures, oldest first (a copy)."""
        ring, n = self.lateness_s, len(self.lateness_s)
        if self.samples <= n:
            return ring[: self.samples].copy()
        i = self.samples % n
        return np.concatenate((ring[i:], ring[:i]))

    def lateness_us(self) -> dict[str, float]:
        """p50, p99 and max of the kept lateness (order does not matter to them)."""
        n = min(self.samples, len(self.lateness_s))
        if not n:
            return {"p50": math.nan, "p99": math.nan, "max": math.nan}
        work = self._scratch[:n]
        np.copyto(work, self.lateness_s[:n])
        p50, p99 = np.percentile(work, [50, 99], overwrite_input=True)
        return {"p50": float(p50) * 1e6, "p99": float(p99) * 1e6, "max": float(work.max()) * 1e6}


class DeadlineLoop:
    """Runs `Daemon.tick` on absolute monotonic deadlines in its own thread.

    Sleeps until ``spin_s`` before each deadline, then spins: the kernel's sleep wakes tens to
    hundreds of µs late, the spin makes the start exact. A tick that ends past the next
    deadline is an overrun: the deadlines it made impossible are skipped and counted, and the
    streak feeds the supervisor. The collector is off; its youngest generation runs in the
    slack after a tick, older ones every few hundred ticks, never inside a tick.
    """

    def __init__(
        self,
        daemon: Daemon,
        spin_s: float = SPIN_S,
        on_overrun: Callable[[int, float, float, tuple[float, ...]], None] | None = None,
        on_exit: Callable[[], None] | None = None,
    ) -> None:
        self.daemon = daemon
        self.spin_s = spin_s
        self.on_overrun = on_overrun
        self.on_exit = on_exit
        self.done = threading.Event()
        self.error: BaseException | None = None
        self.sched = "other"
        self.thread = threading.Thread(target=self._run, name="tick", daemon=True)

    def start(self) -> None:
        self.thread.start()

    def join(self, timeout: float | None = None) -> None:
        self.thread.join(timeout)

    def _realtime(self, priority: int) -> None:
        error = set_fifo(0, priority)
        if error is None:
            self.sched = f"fifo:{priority}"
        else:
            self.sched = "other"
            log.warning("tick.realtime_refused", priority=priority, error=error)

    def _run(self) -> None:
        daemon, stats = self.daemon, self.daemon.loop
        if daemon.cfg.control.realtime_priority:
            self._realtime(daemon.cfg.control.realtime_priority)
        period = daemon.period
        clock, sleep = time.monotonic, time.sleep
        gc.disable()
        cpu0 = time.thread_time()
        deadline = clock() + period
        daemon.start(deadline - period)
        try:
            while not daemon.stopped:
                wake = deadline - self.spin_s
                t = clock()
                if wake > t:
                    sleep(wake - t)
                while clock() < deadline:
                    pass
                stats.add_lateness(clock() - deadline)
                daemon.tick(deadline)
                deadline += period
                end = clock()
                if end > deadline:
                    over = end - deadline
                    missed = int(over // period) + 1
                    stats.overruns += 1
                    stats.skipped += missed
                    stats.streak += 1
                    deadline += missed * period
                    if self.on_overrun is not None:
                        self.on_overrun(missed, over, stats.last_lateness_s, daemon.stages_s)
                else:
                    stats.streak = 0
                    self._collect(deadline - end, daemon.ticks)
                stats.cpu_s = time.thread_time() - cpu0
        except BaseException as exc:  # a bug in the tick: shut the valves, then report it
            self.error = exc
            with contextlib.suppress(HardwareError):
                daemon.hw.valves.all_off()
        finally:
            gc.enable()
            self.done.set()
            if self.on_exit is not None:
                self.on_exit()

    def _collect(self, slack_s: float, ticks: int) -> None:
        if slack_s < 4 * self.spin_s:
            return
        if ticks % 500 == 0:
            gc.collect(1)
        elif gc.get_count()[0] > 700:
            gc.collect(0)
