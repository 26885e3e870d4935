"""Absolute-deadline pacing for the bench verbs (never ``sleep(period)``, which drifts)."""

from __future__ import annotations

import time
from collections.abc import Iterator


def paced(rate_hz: float, count: int | None = None) -> Iterator[float]:
    """Yield monotonic times at ``rate_hz``, ``count`` times (None: until interrupted)."""
    period = 1.0 / rate_hz
    deadline = time.monotonic()
    n = 0
    while count is None or n < count:
        now = time.monotonic()
        if deadline > now:
            time.sleep(deadline - now)
        yield time.monotonic()
        n += 1
        deadline += period
        # After an overrun, skip the missed deadlines instead of bursting to catch up.
        now = time.monotonic()
        if deadline < now:
            deadline += period * ((now - deadline) // period + 1)


def hold_for(seconds: float | None, rate_hz: float) -> Iterator[float]:
    """Paced times for ``seconds`` (None: forever)."""
    if seconds is None:
        yield from paced(rate_hz)
        return
    end = time.monotonic() + seconds
    for t in paced(rate_hz):
        if t >= end:
            return
        yield t
