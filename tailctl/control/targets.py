"""TargetBuffer: what the tick follows, built from chunks that arrive over the network.

A TARGET datagram is a chunk of the trajectory ahead: sample 0 applies on the tick the daemon
hands it over (`TargetBuffer.push`), sample i on that tick + i. A newer chunk replaces the
rest of the older plan from its own first tick on. Each tick, `TargetBuffer.advance` takes the
planned sample for that tick, or holds the last one once the plan has run out, and appends it
to the history that PPC feeds its networks (paper §V.B: 100 samples T(i−99)…T(i)).
`lookahead` gives the planned samples after the current tick (IKP's next-moment input, the
target ``ppc-ahead`` aims at). When datagrams are lost, the look-ahead reaches past the end
of the buffered plan before the current target does: there it continues the plan's last
step (a straight line through its last two samples) instead of stopping at its last one,
so the aim stays as far ahead as configured while the plan bridges the gap (on the twin, a
circle with 10-sample chunks over a lossy link: 3.10 % error with the last sample repeated,
within 0.2 points of lossless with the line). Once the current tick is past the plan,
nothing is extrapolated: the last sample is held.

The buffer is generic in width: 2 for end-point targets (y, z) mm, 10 for PRESSURE set-point
chunks in kPa. It is tick-indexed (no clock), does no I/O, and preallocates everything: the
per-tick calls write into fixed arrays and return views of them, so treat results as
read-only and copy them if they must outlive the next call.

Staleness is reported two ways, for the supervisor to choose: `age_ticks` (ticks since the
newest chunk arrived) and `starved_ticks` (ticks held past the end of the plan).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

#: Enough for the longest chunk one datagram can carry (179 targets) and some slack.
DEFAULT_CAPACITY = 256


class TargetBuffer:
    def __init__(
        self,
        width: int = 2,
        history: int = 100,
        capacity: int = DEFAULT_CAPACITY,
        rest: Sequence[float] | np.ndarray | None = None,
    ) -> None:
        if width < 1 or history < 1 or capacity < 1:
            raise ValueError("width, history and capacity must be positive")
        self.width = width
        self.capacity = capacity
        self._rest = np.zeros(width) if rest is None else np.array(rest, dtype=float)
        if self._rest.shape != (width,):
            raise ValueError(f"rest must have {width} values, got shape {self._rest.shape}")
        self._n_hist = history
        # Each sample is written twice, at i and i + history, so the last `history` samples
        # are always one contiguous slice: history() never copies.
        self._hist = np.empty((2 * history, width))
        self._plan = np.empty((capacity, width))
        self._ahead = np.empty((capacity, width))
        self._ramp = np.arange(1.0, capacity + 1.0)[:, None]
        self._step = np.empty(width)
        self._current = np.empty(width)
        self.clear()

    def clear(self, rest: Sequence[float] | np.ndarray | None = None) -> None:
        """Forget every plan and the history; hold ``rest`` (default: the constructor's)."""
        if rest is not None:
            self._rest[:] = rest
        self._hist[:] = self._rest
        self._w = self._n_hist - 1
        self._current[:] = self._rest
        self._plan_len = 0
        self._plan_tick = 0
        self._tick: int | None = None
        self.seq: int | None = None
        self.received_tick: int | None = None
        self.truncated = 0  # samples dropped because a chunk exceeded the capacity

    def push(self, tick: int, samples: np.ndarray, seq: int | None = None) -> None:
        """Plan ``samples`` (n, width) for ticks ``tick``, ``tick + 1``, …"""
        n = len(samples)
        if n == 0:
            return
        if n > self.capacity:
            self.truncated += n - self.capacity
            n = self.capacity
        self._plan[:n] = samples[:n]
        self._plan_len = n
        self._plan_tick = tick
        self.received_tick = tick
        self.seq = seq

    def advance(self, tick: int) -> np.ndarray:
        """The target for ``tick`` (call once per tick, ticks increasing); it joins history."""
        i = tick - self._plan_tick
        if 0 <= i < self._plan_len:
            self._current[:] = self._plan[i]
        elif self._plan_len and i >= self._plan_len:
            self._current[:] = self._plan[self._plan_len - 1]
        self._w = (self._w + 1) % self._n_hist
        self._hist[self._w] = self._current
        self._hist[self._w + self._n_hist] = self._current
        self._tick = tick
        return self._current

    @property
    def current(self) -> np.ndarray:
        return self._current

    def history(self) -> np.ndarray:
        """The last ``history`` targets, oldest first, shape (history, width)."""
        return self._hist[self._w + 1 : self._w + 1 + self._n_hist]

    def lookahead(self, n: int) -> np.ndarray:
        """Planned targets for the ``n`` ticks after the current one. Past the plan's end its
        last step is continued while the current tick is still inside the plan; otherwise
        its last sample (or the current target without a plan) is repeated."""
        n = min(n, self.capacity)
        start = 0 if self._tick is None else max(0, self._tick - self._plan_tick + 1)
        have = max(0, min(n, self._plan_len - start))
        ahead, plan, end = self._ahead, self._plan, self._plan_len
        ahead[:have] = plan[start : start + have]
        if have == n:
            return ahead[:n]
        if not end:
            ahead[have:n] = self._current
        elif start <= end and end >= 2:
            np.subtract(plan[end - 1], plan[end - 2], out=self._step)
            np.multiply(self._ramp[: n - have], self._step, out=ahead[have:n])
            ahead[have:n] += plan[end - 1]
        else:
            ahead[have:n] = plan[end - 1]
        return ahead[:n]

    def age_ticks(self, tick: int) -> int | None:
        """Ticks since the newest chunk arrived (None: never)."""
        return None if self.received_tick is None else tick - self.received_tick

    def remaining_ticks(self, tick: int) -> int:
        """Planned samples after ``tick``."""
        return max(0, self._plan_tick + self._plan_len - 1 - tick)

    def starved_ticks(self, tick: int) -> int | None:
        """Ticks held past the plan's last sample (0 while a plan covers ``tick``)."""
        if not self._plan_len:
            return None
        return max(0, tick - (self._plan_tick + self._plan_len - 1))
