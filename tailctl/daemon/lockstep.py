"""The daemon and whatever sits behind the mock buses on one virtual clock (no threads, no
sleeping): data generation, closed-loop evaluation and tests."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from tailctl.control.safety import State
from tailctl.daemon.tick import Daemon, TickRecord


class LockStep:
    """Daemon tick and twin step in lock-step on a virtual clock, as fast as possible.

    ``step(dt)`` advances whatever sits behind the mock buses (the twin) by ``dt`` seconds;
    it runs after each tick, so the next tick reads the chambers one period later.
    """

    def __init__(
        self, daemon: Daemon, step: Callable[[float], Any] | None = None, t0: float = 0.0
    ) -> None:
        self.daemon = daemon
        self.step = step
        self.now = t0
        if daemon.supervisor.state is State.INIT:
            daemon.start(t0)

    def tick(self) -> TickRecord:
        record = self.daemon.tick(self.now)
        if self.step is not None:
            self.step(self.daemon.period)
        self.now += self.daemon.period
        return record

    def run(
        self,
        seconds: float | None = None,
        ticks: int | None = None,
        until: Callable[[TickRecord], bool] | None = None,
    ) -> list[TickRecord]:
        """Run ``ticks`` ticks (or ``seconds`` worth), stopping early when ``until`` holds."""
        n = ticks if ticks is not None else round((seconds or 0.0) / self.daemon.period)
        records = []
        for _ in range(n):
            record = self.tick()
            records.append(record)
            if until is not None and until(record):
                break
        return records
