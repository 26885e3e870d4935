"""The IK's linear trend (`tailctl.ppc.reach`), along which aims past its bound go on."""

from __future__ import annotations

import numpy as np
import pytest

from tailctl.ppc.linear import LinearMap
from tailctl.ppc.models import SHIPPED_MODELS, load_net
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
