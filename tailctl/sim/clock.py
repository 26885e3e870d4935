"""Wall-clock pacing: a background thread that keeps the twin's time level with real time.

For running the real daemon against the twin (``tailctl run --sim``): the daemon's drivers
write latches and read ADCs at their own pace while this thread advances the twin in short
chunks, so valve switching is resolved to a chunk (1 ms by default). Lock-step users call
`TailTwin.step` directly instead and never start a runner.
"""

from __future__ import annotations

import threading
import time

from tailctl.sim.plant import Plant

MAX_CATCH_UP_S = 0.05


class WallClockRunner:
    """Advances ``twin`` in real time (times ``speed``) on a daemon thread.

    ``lock`` is held while the twin steps: take it to read or save the twin's state
    consistently from another thread. ``tip_mm`` is the tip after the last burst, readable
    without the lock by a reader on a deadline (the daemon's tick): a plant's ``tip_mm`` makes
    a fresh array each time, and it is replaced, never written in place. If the machine falls
    behind, the runner catches up in bursts of at most `MAX_CATCH_UP_S` and counts the time it
    was late in ``late_s``.
    """

    def __init__(self, twin: Plant, chunk_s: float = 0.001, speed: float = 1.0) -> None:
        if chunk_s <= 0 or speed <= 0:
            raise ValueError("chunk_s and speed must be positive")
        self.twin = twin
        self.chunk_s = chunk_s
        self.speed = speed
        self.lock = threading.Lock()
        self.late_s = 0.0
        self.tip_mm = twin.tip_mm
        self.error: BaseException | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def start(self) -> WallClockRunner:
        if self.running:
            raise RuntimeError("the wall-clock runner is already running")
        self._stop.clear()
        self.error = None
        self._thread = threading.Thread(target=self._run, name="tailctl-twin", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop the thread; re-raises whatever made it die, so a broken twin is not silent."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
            self._thread = None
        if self.error is not None:
            raise RuntimeError("the twin's wall-clock thread failed") from self.error

    def _run(self) -> None:
        try:
            wall0 = time.monotonic()
            twin0 = self.twin.time
            while not self._stop.is_set():
                behind = twin0 + (time.monotonic() - wall0) * self.speed - self.twin.time
                if behind >= self.chunk_s:
                    burst = min(behind, MAX_CATCH_UP_S)
                    if behind > MAX_CATCH_UP_S:
                        self.late_s += behind - MAX_CATCH_UP_S
                        twin0 -= behind - MAX_CATCH_UP_S  # drop what cannot be caught up
                    with self.lock:
                        self.twin.step(burst)
                        self.tip_mm = self.twin.tip_mm
                else:
                    self._stop.wait((self.chunk_s - behind) / self.speed)
        except BaseException as exc:  # handed to stop(); the thread must not die silently
            self.error = exc

    def __enter__(self) -> WallClockRunner:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
