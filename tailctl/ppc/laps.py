"""Learning per lap: when the target repeats, the aims learn from the earlier laps' tip error.

A tail often traces one path again and again (a swing timed to the gait, a shape a lab
streams in a loop). The online model of the chain (`tailctl.ppc.feedback`) is affine in the
aim, so what it cannot represent, the corners of a square or a circle's second harmonic at
speed, comes back on every lap. Iterative learning control over repeated runs
(`tailctl.evaluation.oracle`) showed that aims exist which halve that error; this is its
online form. While the stream repeats with a period of L ticks, a correction per phase
(tick mod L) is added to the feedback's aim, and every observed tick's tip error, smoothed
over a centred window and taken a few ticks earlier, is added to the correction of its phase:
the next lap aims better where this one missed. Smoothing and the shift are what keep the
learning stable on a loop with a residual lag (unfiltered, the oracle did not converge).

The period is found from the targets alone: a lap repeats when the targets L ticks apart
agree over a stretch of ticks while the path moves. When they stop agreeing (another path, a
pause, a gap) the corrections are dropped: they belong to one path and one phase.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class LapTuning:
    """Constants measured on the twin (docs/results.md, *Choosing the constants*)."""

    min_period_ticks: int = 50  # 1 s at 50 Hz
    max_period_ticks: int = 1000  # 20 s
    match_mm: float = 0.5  # targets one period apart agree within this …
    match_ticks: int = 25  # … over this many ticks in a row, to lock
    min_travel_mm: float = 5.0  # a hold is not a lap: within a period the path goes this far
    search_every: int = 10  # ticks between searches while unlocked
    gain: float = 0.6  # share of the smoothed error added to the phase's correction
    smooth_ticks: int = 13  # centred moving average of the error
    shift_ticks: int = 2  # the error of tick j corrects the aim of tick j + shift
    max_mm: float = 35.0  # largest correction of a phase


class LapLearner:
    """Period detection on the aimed targets and the per-phase corrections."""

    def __init__(self, tuning: LapTuning | None = None) -> None:
        self.tuning = tuning or LapTuning()
        t = self.tuning
        n = self._size = t.max_period_ticks + t.match_ticks + t.smooth_ticks + 8
        # Rings by tick. What every tick reads and writes element by element is plain lists
        # (an element of a numpy array costs several times more to touch); the search reads
        # the targets at once, from a numpy copy kept up to date only while it searches.
        self._aimed: list[tuple[float, float]] = [(0.0, 0.0)] * n
        self._aimed_tick = [-1] * n
        self._targets = np.zeros((n, 2))
        self._target_tick = np.full(n, -1, dtype=np.int64)
        self._copied = True  # the numpy copy holds every target aimed
        self._error_y = [0.0] * n  # by axis: scalars for the kept sums, columns for numpy
        self._error_z = [0.0] * n
        self._error_tick = [-1] * n
        # The newest run of consecutive ticks that all have an error, and the sums of the
        # errors of its last window (`_learn_one`): one tick in, one out, not a window's worth
        # of ring reads a tick.
        self._run = (0, -1)
        self._sums = (0.0, 0.0)
        self._clipped = [False] * n
        self._corr: list[tuple[float, float]] = [(0.0, 0.0)] * t.max_period_ticks
        self.period = 0  # ticks; 0 = not locked
        self._learned = -1  # newest tick whose error went into a correction
        self._misses = 0
        self.locks = 0
        self._newest = -1  # the newest tick aimed at
        self._searched = -(1 << 62)

    def reset(self) -> None:
        """The path no longer continues: nothing learned of it applies."""
        self._target_tick.fill(-1)
        self._aimed_tick = [-1] * self._size
        self._error_tick = [-1] * self._size
        self._run, self._sums = (0, -1), (0.0, 0.0)
        self._newest, self._searched = -1, -(1 << 62)
        self._unlock()

    def _unlock(self) -> None:
        self.period = 0
        self._corr = [(0.0, 0.0)] * self.tuning.max_period_ticks
        self._learned = -1
        self._misses = 0

    # -------------------------------------------------------------------- aiming

    def correction(self, tick: int, target: tuple[float, float]) -> tuple[float, float]:
        """Record the target aimed at for ``tick`` and return the correction for that aim
        (the period is searched for in `learn`)."""
        row = tick % self._size
        if not self.period:
            targets = self._targets
            targets[row, 0] = target[0]  # two scalars: a row from a tuple costs 3× as much
            targets[row, 1] = target[1]
            self._target_tick[row] = tick
        self._aimed[row] = target
        self._aimed_tick[row] = tick
        self._clipped[row] = False
        if tick > self._newest:
            self._newest = tick
        if self.period:
            self._check(tick, target)
        if not self.period:
            return (0.0, 0.0)
        return self._corr[tick % self.period]

    def _check(self, tick: int, target: tuple[float, float]) -> None:
        """Still the same lap? A few ticks off is noise in the stream; more is another path."""
        before = (tick - self.period) % self._size
        if self._aimed_tick[before] != tick - self.period:
            self._unlock()
            return
        a = self._aimed[before]
        if math.hypot(target[0] - a[0], target[1] - a[1]) > self.tuning.match_mm:
            self._misses += 1
            if self._misses > self.tuning.match_ticks // 5:
                self._unlock()
        else:
            self._misses = 0

    def _search(self, tick: int) -> None:
        """The shortest period over which the last `match_ticks` targets repeat, if any: the
        lags at which the newest target recurs after the path went `min_travel_mm` away from
        it (a hold is not a lap), then those over which the whole stretch does."""
        t = self.tuning
        if not self._copied:  # what was aimed while locked
            self._targets[:] = self._aimed
            self._target_tick[:] = self._aimed_tick
            self._copied = True
        back = tick - np.arange(t.max_period_ticks + 1)
        rows = back % self._size
        known = self._target_tick[rows] == back
        d = np.abs(self._targets[rows] - self._targets[rows[0]])
        # Column by column: a reduction over an axis of two is many times slower in numpy.
        away = np.maximum(d[:, 0], d[:, 1]) * known
        reach = np.maximum.accumulate(away)  # how far the path went within each lag
        lags = np.arange(t.min_period_ticks, t.max_period_ticks + 1)
        near = known[lags] & (away[lags] <= t.match_mm) & (reach[lags] >= t.min_travel_mm)
        recent = back[: t.match_ticks]
        if not near.any() or not known[: t.match_ticks].all():
            return
        stretch = self._targets[rows[: t.match_ticks]]
        before = recent[None, :] - lags[near][:, None]  # [candidates, match_ticks]
        rows_before = before % self._size
        gap = np.abs(self._targets[rows_before] - stretch[None]).reshape(len(before), -1)
        same = (self._target_tick[rows_before] == before).all(axis=1) & (
            gap.max(axis=1) <= t.match_mm
        )
        if same.any():
            self.period = int(lags[near][same][0])  # the shortest
            self._copied = False
            self.locks += 1
            self._learned = tick - self.period - t.smooth_ticks  # learn the lap just run

    # ----------------------------------------------------------------- learning

    def clipped(self, tick: int) -> None:
        """The aim at ``tick`` needed a set-point beyond a pressure limit: its error is not the
        aim's to correct (no windup against a limit)."""
        self._clipped[tick % self._size] = True

    def learn(self, tick: int, tip: tuple[float, float]) -> None:
        """The tip as it was at ``tick``: its error against that tick's target is kept, and
        every tick whose smoothing window has ended since the last call goes into its phase's
        correction (at a lock, the whole lap before it: the next lap is already corrected)."""
        row = tick % self._size
        if self._aimed_tick[row] != tick:
            return
        target = self._aimed[row]
        ey, ez = target[0] - tip[0], target[1] - tip[1]
        self._keep_sums(tick, row, ey, ez)
        self._error_y[row], self._error_z[row] = ey, ez
        self._error_tick[row] = tick
        if not self.period and self._newest - self._searched >= self.tuning.search_every:
            # Here, after the valve write, not on the aim's path: a search reads a period of
            # targets (≈ 0.1 ms on the 2-core VM).
            self._searched = self._newest
            self._search(self._newest)
        newest = tick - self.tuning.smooth_ticks // 2
        if self.period and newest > self._learned:
            first = max(self._learned + 1, newest - self.period + 1)
            self._learned = newest
            if first == newest:
                self._learn_one(newest)  # every tick: scalar, a numpy call costs more here
            else:
                self._learn_range(first, newest)

    def _keep_sums(self, tick: int, row: int, ey: float, ez: float) -> None:
        """The run and its last window's sums, for the error (ey, ez) of ``tick`` about to be
        kept in ``row``."""
        first, last = self._run
        n = self.tuning.smooth_ticks // 2 * 2 + 1
        sy, sz = self._sums
        if tick == last + 1:
            out = tick - n
            if out >= first:
                r = out % self._size
                sy, sz = sy - self._error_y[r], sz - self._error_z[r]
            self._run, self._sums = (first, tick), (sy + ey, sz + ez)
        elif tick > last:
            self._run, self._sums = (tick, tick), (ey, ez)
        elif first <= tick and last - n < tick:  # a second frame of a tick in the window
            self._sums = (sy + ey - self._error_y[row], sz + ez - self._error_z[row])

    def _learn_one(self, centre: int) -> None:
        """`_learn_range` for one tick, without numpy (a numpy call costs more here): the
        newest window of a run of consecutive errors from the kept sums."""
        t = self.tuning
        half = t.smooth_ticks // 2
        size = self._size
        if self._clipped[centre % size]:
            return
        lo, hi = centre - half, centre + half
        first, last = self._run
        if first <= lo and hi == last:
            n = 2 * half + 1
            sy, sz = self._sums
        else:
            n, sy, sz = 0, 0.0, 0.0
            error_tick, error_y, error_z = self._error_tick, self._error_y, self._error_z
            for k in range(lo, hi + 1):
                r = k % size
                if error_tick[r] == k:
                    n, sy, sz = n + 1, sy + error_y[r], sz + error_z[r]
            if n <= half:
                return
        phase = (centre + t.shift_ticks) % self.period
        oy, oz = self._corr[phase]
        cy, cz = oy + t.gain * sy / n, oz + t.gain * sz / n
        length = math.hypot(cy, cz)
        if length > t.max_mm:
            cy, cz = cy * t.max_mm / length, cz * t.max_mm / length
        self._corr[phase] = (cy, cz)

    def _learn_range(self, first: int, last: int) -> None:
        """Ticks ``first``…``last``: the mean of the errors kept around each (more than half
        its window), added to the correction of its phase ``shift_ticks`` on."""
        t = self.tuning
        half = t.smooth_ticks // 2
        centres = np.arange(first, last + 1)
        window = centres[:, None] + np.arange(-half, half + 1)[None, :]
        rows = window % self._size
        error_tick, clipped = np.array(self._error_tick), np.array(self._clipped)
        have = (error_tick[rows] == window) & ~clipped[centres % self._size][:, None]
        count = have.sum(axis=1)
        errors = np.column_stack((self._error_y, self._error_z))
        total = (errors[rows] * have[..., None]).sum(axis=1)
        use = count > half  # too few frames around a tick (a camera drop-out): not learned
        if not use.any():
            return
        mean = total[use] / count[use][:, None]
        phases = (centres[use] + t.shift_ticks) % self.period
        corr = np.array(self._corr)[phases] + t.gain * mean
        size = np.hypot(corr[:, 0], corr[:, 1])
        over = size > t.max_mm
        corr[over] *= (t.max_mm / size[over])[:, None]
        for phase, (cy, cz) in zip(phases.tolist(), corr.tolist(), strict=True):
            self._corr[phase] = (cy, cz)

    def figures(self) -> dict[str, object]:
        """For `tailctl status`: the period in effect and the size of its corrections."""
        corr = np.array(self._corr[: self.period]).reshape(-1, 2)
        rms = float(np.sqrt((corr**2).sum(axis=1).mean())) if self.period else 0.0
        return {
            "period_ticks": self.period,
            "correction_rms_mm": round(rms, 2),
            "locks": self.locks,
        }
