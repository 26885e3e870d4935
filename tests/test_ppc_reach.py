"""The IK's linear trend (`tailctl.ppc.reach`), along which aims past its bound go on."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from ppc_nets import export_net, export_set

from tailctl.ppc.feedback import FeedbackTuning, TipFeedback
from tailctl.ppc.learned import Learned
from tailctl.ppc.linear import LinearMap
from tailctl.ppc.models import SHIPPED_MODELS, ModelError, load_net
from tailctl.ppc.pipeline import Pipeline, load_models
from tailctl.ppc.reach import kpa_per_mm


@pytest.mark.parametrize("name", ["ik", "ikp", "ik_gru"])
def test_each_shipped_iks_trend_is_the_ridge_baseline_fitted_on_the_same_data(name: str) -> None:
    """Two fits of one map from targets to pressures: the IK's steady state over a grid and
    the ridge baseline over the training sets. Measured: 2.8–4.0° apart, lengths within 4 %."""
    trend = kpa_per_mm(load_net(SHIPPED_MODELS, name))
    ridge = np.asarray(LinearMap.read(SHIPPED_MODELS).coef)
    assert trend.shape == ridge.shape == (2, 10)
    for mine, theirs in zip(trend, ridge, strict=True):
        cos = mine @ theirs / np.linalg.norm(mine) / np.linalg.norm(theirs)
        assert np.degrees(np.arccos(cos)) < 6.0
        assert np.linalg.norm(mine) == pytest.approx(np.linalg.norm(theirs), rel=0.1)


def test_an_ik_whose_pressures_ignore_the_target_has_no_trend_and_aims_stop_at_the_bound(
    tmp_path: Path,
) -> None:
    """No trend to go on along: the pipeline says why (``status`` shows it) and runs the IK's
    part of each aim alone, as without reach."""
    directory = export_set(tmp_path)
    export_net(directory, "ik", seed=5, flat=True)
    models = load_models(directory)
    with pytest.raises(ModelError, match="do not follow the target"):
        kpa_per_mm(models.nets["ik"])
    fb = TipFeedback("estimate", FeedbackTuning(lag_ticks=6))
    fb.restore(
        Learned(
            (0.5, 0.0, 0.0, 0.5, 0.0, 0.0),
            tuple(np.eye(3).ravel() * 1e-4),
            (0.0, 0.0),
            reach_mm=60.0,
        )
    )
    reaching = Pipeline(models, "ppc-ahead", 40.0, 210.0, ahead_ticks=6, feedback=fb)
    plain = Pipeline(models, "ppc-ahead", 40.0, 210.0, ahead_ticks=6)
    assert reaching.reach_error is not None and "do not follow" in reaching.reach_error
    target = np.array([50.0, 0.0])
    for tick in range(20):
        got = reaching.step(tick, target, target)
        assert np.linalg.norm(fb.beyond) > 10.0  # the aim wants more than the bound …
        ik_part = np.array((85.0, 0.0))  # … and the IK gets its 35 mm of it, nothing more
        np.testing.assert_allclose(got.p_cp, plain.step(tick, ik_part, ik_part).p_cp)
