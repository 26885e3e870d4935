"""The bound on the feedback's aims: reach in steps, a further step kept only where it helps."""

from __future__ import annotations

from tailctl.ppc.feedback_tuning import FeedbackTuning
from tailctl.ppc.reach_bound import ReachBound

TUNING = FeedbackTuning()
PERIOD_S = 0.02


def _ticks(
    rb: ReachBound, first: int, n: int, size: float, error_mm: float, speed: float = 50.0
) -> int:
    """``n`` ticks from ``first`` whose model aim is ``size`` from a target moving on at
    ``speed`` mm/s from where the last one was, the tip ``error_mm`` from its target; returns
    the next tick."""
    for tick in range(first, first + n):
        y = rb._last[0] + speed * PERIOD_S
        rb.watch(tick, y, 0.0, size)
        if rb.listening:
            rb.error(tick, error_mm**2)
    return first + n


def _far(rb: ReachBound, first: int = 0, error_mm: float = 20.0, speed: float = 50.0) -> int:
    """One run that asks for the next step: ``reach_ticks`` aims well past the bound."""
    size = rb.bound + TUNING.reach_excess_mm + 5.0
    return _ticks(rb, first, TUNING.reach_ticks, size, error_mm, speed)


def test_the_first_step_is_taken_and_kept_without_a_trial() -> None:
    rb = ReachBound(TUNING, PERIOD_S)
    assert rb.bound == TUNING.max_mm and rb.kept_mm == 0.0
    _far(rb, error_mm=1.0)  # how close the tip is does not matter for the first step
    assert rb.bound == TUNING.max_mm + TUNING.reach_step_mm
    assert rb.kept_mm == rb.bound and not rb.listening


def test_a_further_step_that_brings_the_tip_closer_is_kept_up_to_reach_mm() -> None:
    rb = ReachBound(TUNING, PERIOD_S)
    tick = _far(rb)
    first = rb.bound
    tick = _far(rb, tick, error_mm=20.0)
    assert rb.bound == first + TUNING.reach_step_mm
    assert rb.kept_mm == first  # on trial: not yet kept
    tick = _ticks(rb, tick, TUNING.trial_settle_ticks + TUNING.trial_ticks, 0.0, 10.0)
    assert rb.bound == rb.kept_mm == first + TUNING.reach_step_mm  # 10 mm against 20: kept
    for _ in range(3):
        tick = _far(rb, tick, error_mm=20.0)
        tick = _ticks(rb, tick, TUNING.trial_settle_ticks + TUNING.trial_ticks, 0.0, 10.0)
    assert rb.bound == TUNING.reach_mm  # never past it


def test_a_further_step_that_does_not_help_is_undone_for_the_rest_of_the_start() -> None:
    rb = ReachBound(TUNING, PERIOD_S)
    tick = _far(rb)
    first = rb.bound
    tick = _far(rb, tick, error_mm=20.0)
    tick = _ticks(rb, tick, TUNING.trial_settle_ticks + TUNING.trial_ticks, 0.0, 19.0)
    assert rb.bound == rb.kept_mm == first  # 19 mm against 20 is not under 0.9 of it
    tick = _far(rb, tick, error_mm=20.0)
    assert rb.bound == first and not rb.listening  # and it is not tried again
    rb.restore(rb.kept_mm)  # a new start may try again
    _far(rb, tick, error_mm=20.0)
    assert rb.bound == first + TUNING.reach_step_mm


def test_a_tip_close_to_its_target_or_a_fast_target_gets_no_further_step() -> None:
    """A twin 1.75× stiffer near its airflow limit asks as far past the bound; its tip is a
    few mm off (5.3 mm RMS on the circle at 75 mm/s), a tail short of reach 16–29 mm."""
    rb = ReachBound(TUNING, PERIOD_S)
    tick = _far(rb)
    first = rb.bound
    tick = _far(rb, tick, error_mm=TUNING.step_error_mm - 1.0)
    assert rb.bound == first and not rb.listening
    tick = _far(rb, tick, error_mm=20.0, speed=TUNING.step_speed_mm_s + 5.0)
    assert rb.bound == first
    _far(rb, tick, error_mm=20.0, speed=TUNING.step_speed_mm_s - 5.0)
    assert rb.bound == first + TUNING.reach_step_mm


def test_a_pause_during_a_trial_undoes_its_step() -> None:
    rb = ReachBound(TUNING, PERIOD_S)
    tick = _far(rb)
    first = rb.bound
    _far(rb, tick, error_mm=20.0)
    assert rb.bound > first
    rb.reset()
    assert rb.bound == rb.kept_mm == first and not rb.listening


def test_a_kept_bound_is_restored_within_this_configs_reach() -> None:
    rb = ReachBound(TUNING, PERIOD_S)
    rb.restore(85.0)
    assert rb.bound == rb.kept_mm == 85.0
    rb.restore(150.0)
    assert rb.bound == TUNING.reach_mm
    rb.restore(0.0)
    assert rb.bound == TUNING.max_mm and rb.kept_mm == 0.0
