"""SCHED_FIFO for the daemon's threads: the tick at ``control.realtime_priority``, the threads
that share the GIL with it at the lowest real-time priority.

A thread that another process preempts while it holds the GIL keeps the tick waiting until the
scheduler gives it a CPU back: the soak's probe (``tests/bench/host_probe.TickWait``) found the
tick starting 5 ms late behind the asyncio thread on a busy host. At priority 1 no ordinary
process preempts them; the tick, higher, still preempts them all. What they do is bounded
(datagrams, telemetry, the recorder's chunks, log lines), and the kernel's real-time throttling
leaves ordinary processes their share of a CPU even if one of them spins.
"""

from __future__ import annotations

import os
import threading
from collections.abc import Callable, Iterable

#: The priority of the threads that share the GIL with the tick.
SHARED_PRIORITY = 1


def set_fifo(tid: int, priority: int) -> str | None:
    """SCHED_FIFO at ``priority`` for one thread (Linux schedules threads; 0 = the caller);
    the reason it was refused, or None."""
    try:
        os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, AttributeError) as exc:
        return str(exc)
    return None


def share_realtime(
    threads: Iterable[threading.Thread | None],
) -> tuple[Callable[[], None], str | None]:
    """Move ``threads`` to SCHED_FIFO at `SHARED_PRIORITY`; returns what puts them back on the
    normal scheduler, and the first refusal (None if every one moved)."""
    moved: list[int] = []
    refused = None
    for th in threads:
        tid = None if th is None else th.native_id
        if tid is None or not th.is_alive():
            continue
        error = set_fifo(tid, SHARED_PRIORITY)
        if error is None:
            moved.append(tid)
        elif refused is None:
            refused = error

    def restore() -> None:
        for tid in moved:
            try:
                os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
            except OSError:  # the thread has ended
                continue

    return restore, refused
