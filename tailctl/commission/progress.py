"""The progress line: the stage, its share of the whole, how far it is, and an ETA.

In a terminal one line is rewritten in place (``\\r``); under systemd or CI (no TTY) a plain
line is printed when a stage starts or ends and at most every `PLAIN_EVERY_S` in between,
so a journal gets a readable trail rather than thousands of carriage returns. The ETA
scales the planned seconds still to go by how fast the run has gone against its plan.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Sequence
from typing import TextIO

PLAIN_EVERY_S = 30.0
TICK_S = 1.0


def _clock(seconds: float) -> str:
    seconds = max(0, round(seconds))
    h, rest = divmod(seconds, 3600)
    return f"{h}:{rest // 60:02d}:{rest % 60:02d}" if h else f"{rest // 60}:{rest % 60:02d}"


class Progress:
    """Planned seconds per stage; `start` a stage with a callable giving its fraction done."""

    def __init__(self, plan: Sequence[tuple[str, float]], out: TextIO) -> None:
        self.plan = dict(plan)
        self.order = [name for name, _ in plan]
        self.total = sum(self.plan.values()) or 1.0
        self.out = out
        self.tty = out.isatty()
        self.done: set[str] = set()
        self.stage: str | None = None
        self.fraction: Callable[[], float] = lambda: 0.0
        self.t_run = time.monotonic()
        self.planned_run = 0.0  # planned seconds of the stages run (not skipped) so far
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._last_plain = 0.0

    def skip(self, name: str) -> None:
        """A stage found done by an earlier run: counted as done, not in the speed."""
        self.done.add(name)

    def start(self, name: str, fraction: Callable[[], float]) -> None:
        self.stage, self.fraction = name, fraction
        self.t_stage = time.monotonic()
        self._emit(force=True)
        self._stop.clear()
        self._thread = threading.Thread(target=self._loop, name="progress", daemon=True)
        self._thread.start()

    def end(self, seconds: float) -> None:
        self._halt()
        assert self.stage is not None
        self.done.add(self.stage)
        self.planned_run += self.plan[self.stage]
        if self.tty:
            self.out.write("\r\033[K")
        self.out.write(f"commission: {self.stage} done in {_clock(seconds)}\n")
        self.out.flush()
        self.stage = None

    def interrupted(self) -> None:
        self._halt()
        if self.tty:
            self.out.write("\n")
            self.out.flush()

    def _halt(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
            self._thread = None

    def _loop(self) -> None:
        while not self._stop.wait(TICK_S):
            self._emit()

    def line(self) -> str:
        assert self.stage is not None
        frac = min(1.0, max(0.0, self.fraction()))
        planned = self.plan[self.stage]
        done_s = sum(self.plan[n] for n in self.done) + frac * planned
        elapsed = time.monotonic() - self.t_run
        ran = self.planned_run + frac * planned
        # Until the run has measured itself, trust the plan.
        rate = elapsed / ran if ran > 0.05 * self.total else 1.0
        eta = (self.total - done_s) * rate
        index = self.order.index(self.stage) + 1
        return (
            f"commission: stage {index}/{len(self.order)} {self.stage} "
            f"({100 * planned / self.total:.0f} % of the whole) {100 * frac:3.0f} %, "
            f"all {100 * done_s / self.total:3.0f} %, ETA {_clock(eta)}"
        )

    def _emit(self, force: bool = False) -> None:
        now = time.monotonic()
        if self.tty:
            self.out.write("\r\033[K" + self.line())
        elif force or now - self._last_plain >= PLAIN_EVERY_S:
            self.out.write(self.line() + "\n")
            self._last_plain = now
        else:
            return
        self.out.flush()
