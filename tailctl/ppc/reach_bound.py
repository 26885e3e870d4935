"""How far the feedback's aim may go from its target: raised step by step as the tail shows
it needs it, and a step kept only where the tip got closer.

The model of the chain (`tailctl.ppc.feedback`) asks for aims further from their targets the
further short of them the tail falls. Within ``max_mm`` the IK is given the aim; past it, the
rest goes on in pressure space along the IK's trend (`tailctl.ppc.reach`). The tail needs
that once the model's own aim has been past the bound for ``reach_ticks`` in a row, lately by
``reach_excess_mm`` on average, at a target speed the tail can follow: the first step, kept.

A tail far short of its aims (0.44 of them: the continuum's tails on the twin's models) asks
for 75–100 mm, so the bound steps up again on the same evidence, to ``reach_mm`` at most. But a
stiff twin near its airflow limit asks as far: there the tip is short because it cannot go
faster, and larger aims only wind up (the 1.75× stiff twin's square lost 0.7 points). So a
further step is taken only at a target slower than ``step_speed_mm_s`` and with the tip
``step_error_mm`` or more off over the run that asked for it (the stiff twin's: a few mm), and
on trial: the tip's error over ``trial_ticks`` after it (once the aims have settled) must be
under ``trial_keep`` of its error over that run, or the bound goes back and stays there until
the next start (docs/results.md, *Reach in steps*).

Scalar arithmetic: `watch` runs on the aim's path, `error` on every tick learned from while
a run or a trial is open (`listening`).
"""

from __future__ import annotations

import math

from tailctl.ppc.feedback_tuning import FeedbackTuning


class ReachBound:
    """The bound, its runs beyond and its trials."""

    def __init__(self, tuning: FeedbackTuning, period_s: float) -> None:
        self.tuning = tuning
        self._period_s = period_s
        #: How far an aim may go from its target now.
        self.bound = tuning.max_mm
        self._top = tuning.reach_mm  # a failed trial lowers it for the rest of the start
        self._trial: tuple[int, float, float] | None = None
        self.reset()

    def reset(self) -> None:
        """A pause or a gap: the run beyond starts again, and a trial open then is undone (its
        evidence is gone with the path)."""
        if self._trial is not None:
            self.bound = self._trial[1]
        self._run = [0, 0.0, 0.0, 0]  # ticks beyond, recent excess (mm), error² sum, count
        self._last = (0.0, 0.0, -2)  # the last target watched, with its tick
        # A step on trial: (its first tick counted, the bound before, the run's error RMS).
        self._trial = None
        self._after = [0.0, 0]  # error² sum, count since the trial's first tick

    def restore(self, reach_mm: float) -> None:
        """Go on from a bound a `Learned` kept (0: none), within this config's ``reach_mm``;
        only before the first tick."""
        t = self.tuning
        self.bound = min(reach_mm, t.reach_mm) if reach_mm > t.max_mm else t.max_mm
        self._top, self._trial = t.reach_mm, None

    @property
    def kept_mm(self) -> float:
        """The bound to keep across a start (0: no reach): a step on trial is not yet one."""
        bound = self._trial[1] if self._trial is not None else self.bound
        return bound if bound > self.tuning.max_mm else 0.0

    @property
    def beyond_ticks(self) -> int:
        """The ticks in a row, so far, whose model's aim was past the bound."""
        return self._run[0]

    @property
    def listening(self) -> bool:
        """Whether `error` has a use now: a run beyond is open, or a trial."""
        return self._run[0] > 0 or self._trial is not None

    def watch(self, tick: int, ty: float, tz: float, size: float) -> None:
        """The model's own aim for ``tick`` is ``size`` from its target (ty, tz): follow the run
        of such ticks past the bound, and step the bound up at its end."""
        t, run = self.tuning, self._run
        ly, lz, last = self._last
        self._last = (ty, tz, tick)
        speed = math.hypot(ty - ly, tz - lz) / self._period_s if tick == last + 1 else 0.0
        bound = self.bound
        fastest = t.reach_speed_mm_s if bound <= t.max_mm else t.step_speed_mm_s
        if size <= bound or speed > fastest or self._trial is not None or bound >= self._top:
            run[:] = [0, 0.0, 0.0, 0]
            return
        # How far beyond, over the last ≈ 0.5 s: a start's travel merges into the run after it.
        excess = size - bound
        run[1] += (excess - run[1]) * (0.04 if run[0] else 1.0)
        run[0] += 1
        if run[0] < t.reach_ticks or run[1] < t.reach_excess_mm:
            return
        if bound > t.max_mm:
            before = math.sqrt(run[2] / run[3]) if run[3] else 0.0
            if before < t.step_error_mm:
                run[:] = [0, 0.0, 0.0, 0]
                return  # a tip this close is not short of reach
            self._trial = (tick + t.trial_settle_ticks, bound, before)
            self._after = [0.0, 0]
        self.bound = min(self._top, bound + t.reach_step_mm)
        run[:] = [0, 0.0, 0.0, 0]

    def error(self, tick: int, e2: float) -> None:
        """The tip's squared distance from its target at ``tick`` (mm²): the run's evidence,
        or the trial's, which ends here once it has ``trial_ticks`` of them."""
        run = self._run
        if run[0]:
            run[2] += e2
            run[3] += 1
        trial = self._trial
        if trial is None or tick < trial[0]:
            return
        after = self._after
        after[0] += e2
        after[1] += 1
        if after[1] < self.tuning.trial_ticks:
            return
        self._trial = None
        if math.sqrt(after[0] / after[1]) >= self.tuning.trial_keep * trial[2]:
            self.bound = self._top = trial[1]
