"""The ridge-regression baseline: fitting, shrinkage, the JSON file and its errors."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from tailctl.learn.dataset import Dataset, SetData
from tailctl.learn.ridge import fit_dataset, fit_ridge
from tailctl.ppc.linear import FILENAME, LinearMap, LinearMapError


def _data(n: int = 500, noise: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(0)
    w = rng.normal(size=(2, 10))
    t = rng.uniform(-90, 90, (n, 2))
    p = 101.3 + t @ w + noise * rng.normal(size=(n, 10))
    return t, p, w


def test_fit_recovers_an_exact_linear_map() -> None:
    t, p, w = _data()
    m = fit_ridge(t, p, alpha=1e-9)
    np.testing.assert_allclose(m.coef, w, atol=1e-6)
    np.testing.assert_allclose(m.intercept, 101.3, atol=1e-5)
    assert m.train_rmse["kpa"] < 1e-6
    np.testing.assert_allclose(m.predict(t[:5]), p[:5], atol=1e-5)


def test_alpha_shrinks_the_slopes_but_not_the_mean() -> None:
    t, p, _ = _data(noise=2.0)
    loose, tight = fit_ridge(t, p, alpha=1e-6), fit_ridge(t, p, alpha=1e7)
    assert np.abs(tight.coef).sum() < 0.2 * np.abs(loose.coef).sum()
    np.testing.assert_allclose(tight.predict(t).mean(0), p.mean(0), atol=0.5)
    assert loose.train_rmse["kpa"] < tight.train_rmse["kpa"]


def test_json_round_trip(tmp_path: Path) -> None:
    t, p, _ = _data()
    m = fit_ridge(t, p, alpha=0.5, command="tailctl train linear", data={"fingerprint": "x"})
    m.write(tmp_path)
    back = LinearMap.read(tmp_path)
    assert back == m
    np.testing.assert_array_equal(back.predict(t), m.predict(t))


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (None, "linear baseline missing"),
        ("{", "Expecting"),
        ('{"format": "other"}', "not a tailctl-linear/1 file"),
    ],
)
def test_bad_files_are_named(tmp_path: Path, content: str | None, message: str) -> None:
    if content is not None:
        (tmp_path / FILENAME).write_text(content)
    with pytest.raises(LinearMapError, match=message):
        LinearMap.read(tmp_path)


def test_wrong_shape_and_non_finite_coefficients(tmp_path: Path) -> None:
    t, p, _ = _data()
    fit_ridge(t, p).write(tmp_path)
    path = tmp_path / FILENAME
    d = json.loads(path.read_text())
    d["coef"] = d["coef"][:1]
    path.write_text(json.dumps(d))
    with pytest.raises(LinearMapError, match="coef must be 2×10"):
        LinearMap.read(tmp_path)
    d["coef"] = fit_ridge(t, p).coef
    d["intercept"][0] = float("nan")  # json writes NaN, which Python's reader accepts
    path.write_text(json.dumps(d))
    with pytest.raises(LinearMapError, match="non-finite"):
        LinearMap.read(tmp_path)


def test_fit_rejects_bad_input() -> None:
    t, p, _ = _data(10)
    with pytest.raises(ValueError, match="need targets"):
        fit_ridge(t[:, :1], p)
    bad = p.copy()
    bad[3, 2] = np.inf
    with pytest.raises(ValueError, match="finite"):
        fit_ridge(t, bad)


def test_fit_dataset_uses_only_the_training_sets() -> None:
    t, p, w = _data(300)
    sets = [
        SetData(
            f"s{i}",
            p[i * 100 : (i + 1) * 100],
            t[i * 100 : (i + 1) * 100],
            np.full((100, 10), np.nan),
        )
        for i in range(3)
    ]
    # The test set is wildly off the map: fitting on it would wreck the coefficients.
    sets[2] = dataclasses.replace(sets[2], kpa=sets[2].kpa + 500.0)
    m = fit_dataset(Dataset(sets, test=[2]), alpha=1e-9)
    np.testing.assert_allclose(m.coef, w, atol=1e-6)
    assert m.n_samples == 200
    assert m.data["train_sets"] == ["s0", "s1"] and m.data["test_sets"] == ["s2"]
    assert m.data["fingerprint"].startswith("sha256:")
