"""The oracle: iterative learning control of the aims over repeated runs of one case."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from ppc_nets import export_set

from tailctl.cli import main
from tailctl.config import Config, load, with_backend
from tailctl.evaluation import evaluate, oracle
from tailctl.ppc.feedback import FeedbackTuning, TipFeedback
from tailctl.ppc.models import models_dir
from tailctl.ppc.pipeline import load_models


def test_learning_adds_the_smoothed_error_a_few_ticks_later_on_scored_ticks_only() -> None:
    tuning = oracle.OracleTuning(gain=0.5, smooth_ticks=5, shift_ticks=2)
    n, scored = 60, slice(20, 60)
    aims = np.arange(2 * n, dtype=float).reshape(n, 2)
    targets = np.zeros((n, 2))
    achieved = np.zeros((40, 2))
    achieved[20] = (-10.0, 5.0)  # tick 40: the tip 10 mm short in Y, 5 mm over in Z
    out = oracle.learn_aims(aims, targets, achieved, scored, tuning)
    added = out - aims
    np.testing.assert_array_equal(added[:20], 0.0)  # the unscored ticks keep their aims
    # The error of tick 40, averaged over 5 ticks (38–42), moves the aims of ticks 40–44.
    np.testing.assert_allclose(added[40:45], np.tile([[1.0, -0.5]], (5, 1)))
    assert np.abs(added[:40]).max() == 0.0 and np.abs(added[45:]).max() == 0.0


def test_learning_with_a_constant_error_moves_every_scored_aim_past_the_shift() -> None:
    tuning = oracle.OracleTuning(gain=0.3, smooth_ticks=13, shift_ticks=2)
    n, scored = 50, slice(10, 50)
    targets = np.tile([[4.0, -2.0]], (n, 1))
    out = oracle.learn_aims(targets, targets, np.zeros((40, 2)), scored, tuning)
    np.testing.assert_allclose(out[12:] - targets[12:], np.tile([[1.2, -0.6]], (38, 1)))
    np.testing.assert_array_equal(out[:12], targets[:12])


def _feedback(kind: type[TipFeedback]) -> TipFeedback:
    return kind("mocap", FeedbackTuning(max_mm=10.0))


def test_replayed_aims_are_the_tables_within_the_feedbacks_bound() -> None:
    fb = _feedback(oracle.ReplayedAims)
    assert isinstance(fb, oracle.ReplayedAims)
    fb.table, fb.sent = {5: np.array([3.0, 4.0]), 6: np.array([30.0, 40.0])}, {}
    own = _feedback(TipFeedback)
    target = np.array([1.0, 2.0])
    # No entry: the feedback's own aim (no mocap yet, so the target itself).
    np.testing.assert_array_equal(fb.aim(4, target), own.aim(4, target))
    np.testing.assert_array_equal(fb.aim(5, target), [3.0, 4.0])
    # 29 / 38 mm from the target is beyond the 10 mm bound: 10 mm along the same line.
    shift = fb.aim(6, target) - target
    assert np.hypot(*shift) == pytest.approx(10.0)
    np.testing.assert_allclose(shift / np.hypot(*shift), np.array([29.0, 38.0]) / np.hypot(29, 38))
    assert sorted(fb.sent) == [4, 5, 6]


def test_the_first_run_is_the_feedback_and_a_run_is_needed(tmp_path: Path) -> None:
    models = load_models(export_set(tmp_path / "m"))
    cfg = with_backend(load(None), "mock")
    case = evaluate.Case("circle", 85.0, loops=2)
    result = oracle.iterate(cfg, models, case, oracle.OracleTuning(runs=2))
    alone = evaluate.closed_loop(cfg, models, case, cfg.ppc.mode, feedback="mocap")
    assert result.nrmse_pct[0] == alone.row()["nrmse_pct"]
    assert result.nrmse_pct[1] != result.nrmse_pct[0]
    row = result.row()
    assert row["feedback_nrmse_pct"] == result.nrmse_pct[0]
    assert row["oracle_best_nrmse_pct"] == min(result.nrmse_pct)
    assert row["oracle_last_nrmse_pct"] == result.nrmse_pct[1]
    with pytest.raises(ValueError, match="at least one run"):
        oracle.iterate(cfg, models, case, oracle.OracleTuning(runs=0))


def test_learned_aims_track_the_fast_circle_better_than_the_feedback() -> None:
    """With the shipped nets on the default twin: three runs of learning take the circle at
    85 mm/s below the feedback's figure (measured 0.676 → 0.621, 0.627, 0.591 %: not
    monotone, the bang-bang valves turn small changes of the aims into hundredths)."""
    models = load_models(models_dir(None))
    cfg = with_backend(Config(), "mock")
    case = evaluate.Case("circle", 85.0)
    result = oracle.iterate(cfg, models, case, oracle.OracleTuning(runs=4))
    assert min(result.nrmse_pct[1:]) < 0.9 * result.nrmse_pct[0]


def test_eval_oracle_rows(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    models = export_set(tmp_path / "m")
    args = ["eval", "--sim", "--json", "--models", str(models), "--out", str(tmp_path / "r")]
    assert main([*args, "--oracle", "1", "--speeds", "85", "--loops", "2"]) == 0
    rows = [json.loads(x) for x in capsys.readouterr().out.splitlines()]
    assert [(r["where"], r["shape"], r["speed_mm_s"]) for r in rows] == [
        ("oracle", s, 85.0) for s in evaluate.NON_STATIC
    ]
    assert all(len(r["runs_nrmse_pct"]) == 1 for r in rows)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--oracle"], "--oracle re-runs cases on the twin: add --sim"),
        (["--sim", "--oracle", "0"], "--oracle wants at least 1 run, got 0"),
    ],
)
def test_eval_refuses_an_oracle_it_cannot_run(
    args: list[str], message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["eval", *args]) == 2
    assert message in capsys.readouterr().err
