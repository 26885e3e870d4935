"""Learning per lap: period detection on the aimed targets, and the per-phase corrections."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from tailctl.config import Config, with_backend
from tailctl.evaluation import evaluate
from tailctl.ppc.feedback import FeedbackTuning, TipFeedback
from tailctl.ppc.laps import LapLearner, LapTuning
from tailctl.ppc.models import models_dir
from tailctl.ppc.pipeline import feedback_from_config, load_models

PERIOD = 120


def _lap(period: int = PERIOD, radius: float = 40.0) -> np.ndarray:
    phase = 2 * np.pi * np.arange(period) / period
    return np.stack([radius * np.cos(phase), radius * np.sin(phase)], 1)


def _aim(learner: LapLearner, path: np.ndarray, start: int = 0) -> list[tuple[float, float]]:
    """Every target of ``path`` aimed at from tick ``start`` and reached (no error); the
    corrections returned."""
    out = []
    for i, (y, z) in enumerate(path):
        out.append(learner.correction(start + i, (float(y), float(z))))
        learner.learn(start + i, (float(y), float(z)))
    return out


def test_a_repeating_path_locks_at_its_period_once_a_lap_has_repeated() -> None:
    learner = LapLearner()
    _aim(learner, np.tile(_lap(), (2, 1))[: PERIOD + 20])
    assert learner.period == 0  # 20 ticks into the second lap: not yet the 25 in a row
    _aim(learner, np.tile(_lap(), (2, 1))[PERIOD + 20 :], start=PERIOD + 20)
    assert learner.period == PERIOD
    assert learner.figures()["locks"] == 1


@pytest.mark.parametrize(
    "path",
    [
        np.full((400, 2), 10.0),  # a hold repeats at every lag, but is not a lap
        np.stack([np.linspace(-50, 50, 400), np.zeros(400)], 1),  # a path that never returns
        np.tile(_lap(), (4, 1)) * np.linspace(1.0, 1.3, 4 * PERIOD)[:, None],  # a spiral
    ],
)
def test_paths_that_do_not_repeat_never_lock(path: np.ndarray) -> None:
    learner = LapLearner()
    assert all(c == (0.0, 0.0) for c in _aim(learner, path))
    assert learner.period == 0


def test_another_path_unlocks_and_drops_the_corrections() -> None:
    learner = LapLearner()
    path = np.tile(_lap(), (3, 1))
    _aim(learner, path[: 2 * PERIOD])
    for tick in range(2 * PERIOD, 3 * PERIOD):
        learner.correction(tick, tuple(path[tick]))
        learner.learn(tick, (0.0, 0.0))  # the tip stuck at the centre
    assert learner.period == PERIOD and learner.figures()["correction_rms_mm"] > 1.0
    square = np.repeat(np.array([[30.0, 30.0], [-30.0, 30.0]]), 60, axis=0)
    _aim(learner, square, start=3 * PERIOD)
    assert learner.period == 0
    assert learner.figures()["correction_rms_mm"] == 0.0


def test_a_lap_learns_its_error_a_few_ticks_on_smoothed() -> None:
    """A tip 10 mm short in Y at one tick: the correction of its phase and its neighbours,
    ``shift_ticks`` on, grows by gain × 10 / window; nothing else moves."""
    tuning = LapTuning(gain=0.5, smooth_ticks=5, shift_ticks=2)
    learner = LapLearner(tuning)
    path = np.tile(_lap(), (3, 1))
    _aim(learner, path[: 2 * PERIOD])
    assert learner.period == PERIOD
    for tick in range(2 * PERIOD, 3 * PERIOD):
        learner.correction(tick, tuple(path[tick]))
        tip = path[tick] - ((10.0, 0.0) if tick == 2 * PERIOD + 50 else (0.0, 0.0))
        learner.learn(tick, (float(tip[0]), float(tip[1])))
    corr = np.array([learner.correction(3 * PERIOD + k, tuple(path[k])) for k in range(PERIOD)])
    moved = np.flatnonzero(np.abs(corr).max(axis=1) > 1e-9)
    # Phase 50's error lands on phases 48-52 (window 5), each 2 on: phases 50-54.
    np.testing.assert_array_equal(moved, np.arange(50, 55))
    np.testing.assert_allclose(corr[50:55], np.tile([[1.0, 0.0]], (5, 1)))


class _SummedAfresh(LapLearner):
    """Every window summed from the ring: the kept sums are never used."""

    def _keep_sums(self, tick: int, row: int, ey: float, ez: float) -> None:
        return None


def test_the_kept_window_sums_learn_what_summing_each_window_afresh_learns() -> None:
    """Camera-like frames: some ticks without one, some with a second (another tip), a gap.
    The corrections match a learner that sums every window from the ring."""
    rng = np.random.default_rng(3)
    path = np.tile(_lap(), (5, 1))
    learners = [LapLearner(LapTuning(gain=0.5)), _SummedAfresh(LapTuning(gain=0.5))]
    for tick, (y, z) in enumerate(path):
        frames = 0 if 300 <= tick < 306 or rng.random() < 0.1 else 1 + (rng.random() < 0.1)
        tips = [(y - rng.normal(3.0, 2.0), z + rng.normal(0.0, 2.0)) for _ in range(frames)]
        for learner in learners:
            learner.correction(tick, (float(y), float(z)))
            for tip in tips:
                learner.learn(tick, (float(tip[0]), float(tip[1])))
    kept, afresh = (np.array(learner._corr[:PERIOD]) for learner in learners)
    assert learners[0].period == PERIOD and np.abs(kept).max() > 1.0
    np.testing.assert_allclose(kept, afresh, rtol=0, atol=1e-9)


def test_at_the_lock_the_lap_before_is_learned_at_once() -> None:
    """The errors of the first lap were kept before the period was known: the second lap is
    corrected from its start, not from the third lap on."""
    learner = LapLearner(LapTuning(gain=0.5))
    path = np.tile(_lap(), (2, 1))
    for tick, (y, z) in enumerate(path[: PERIOD + 40]):
        learner.correction(tick, (float(y), float(z)))
        learner.learn(tick, (float(y) - 4.0, float(z)))  # the tip 4 mm short in Y throughout
    assert learner.period == PERIOD
    ahead = learner.correction(PERIOD + 50, tuple(path[50]))
    assert ahead == pytest.approx((2.0, 0.0))


def test_clipped_aims_teach_nothing_and_corrections_stay_bounded() -> None:
    learner = LapLearner(LapTuning(gain=1.0, max_mm=3.0))
    path = np.tile(_lap(), (4, 1))
    _aim(learner, path[: 2 * PERIOD])
    for tick in range(2 * PERIOD, 4 * PERIOD):
        learner.correction(tick, tuple(path[tick]))
        if tick % PERIOD < 60:
            learner.clipped(tick)  # half the lap against a pressure limit
        learner.learn(tick, (float(path[tick][0]) - 5.0, float(path[tick][1])))
    corr = np.array([learner.correction(4 * PERIOD + k, tuple(path[k])) for k in range(PERIOD)])
    size = np.hypot(corr[:, 0], corr[:, 1])
    assert size.max() == pytest.approx(3.0)
    # The clipped half's errors were not learned (phases 2 on: the shift).
    assert size[10:60].max() == 0.0 and size[70:118].min() == pytest.approx(3.0)


def test_the_feedback_adds_the_lap_correction_only_while_it_is_in_effect() -> None:
    laps = LapLearner(LapTuning(gain=1.0))
    fb = TipFeedback("mocap", FeedbackTuning(max_mm=10.0), laps=laps)
    path = np.tile(_lap(), (3, 1))
    for tick in range(2 * PERIOD):
        fb.aim(tick, path[tick])
    laps._corr = [(30.0, 0.0)] * len(laps._corr)  # a correction beyond the bound, as if learned
    # No mocap yet: the setting `mocap` is not in effect, and the aims are the targets.
    np.testing.assert_array_equal(fb.aim(2 * PERIOD, path[0]), path[0])
    fb.mocap(2 * PERIOD, path[0], now=2 * PERIOD)
    assert fb.source == "mocap"
    aimed = fb.aim(2 * PERIOD + 1, path[1])
    np.testing.assert_allclose(aimed - path[1], (10.0, 0.0))  # bounded with the model's own
    assert fb.figures()["laps"]["period_ticks"] == PERIOD
    fb.reset()
    assert laps.period == 0


def test_the_config_turns_lap_learning_on_and_off() -> None:
    on = feedback_from_config(Config())
    assert on is not None and on.laps is not None
    assert on.laps.tuning.max_mm == Config().ppc.feedback_max_mm
    cfg = Config()
    off = feedback_from_config(
        dataclasses.replace(cfg, ppc=dataclasses.replace(cfg.ppc, lap_learning=False))
    )
    assert off is not None and off.laps is None


def test_lap_learning_takes_the_square_at_85_mm_s_below_one_percent_with_mocap() -> None:
    """The shipped nets on the default twin, the default config with and without it (measured
    0.98 % without, 0.81 % with; with the chain shipped before, 1.14 % and 0.92 %)."""
    models = load_models(models_dir(None))
    cfg = with_backend(Config(), "mock")
    case = evaluate.Case("square", 85.0)
    without = dataclasses.replace(cfg, ppc=dataclasses.replace(cfg.ppc, lap_learning=False))
    runs = [
        evaluate.closed_loop(c, models, case, c.ppc.mode, feedback="mocap") for c in (cfg, without)
    ]
    learned, plain = (r.row()["nrmse_pct"] for r in runs)
    assert learned < 1.0 and learned < plain - 0.1
