"""Fitting the linear baseline (`tailctl.ppc.linear.LinearMap`) on a data set's training sets.

The runtime only loads and applies ``linear.json``; the fit lives here, beside the nets'
training, because it reads data sets.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from tailctl.learn.dataset import Dataset
from tailctl.ppc.linear import LinearMap
from tailctl.ppc.metadata import N_CHANNELS


def fit_ridge(
    targets: np.ndarray, pressures: np.ndarray, alpha: float = 1.0, **info: Any
) -> LinearMap:
    """Least squares with an L2 penalty ``alpha`` on the slopes (not the intercept).

    ``targets`` (n, 2) mm and ``pressures`` (n, 10) kPa are aligned samples (T_i ↔ P_i) of
    the training sets; ``info`` fills the provenance fields (data, command).
    """
    t = np.asarray(targets, dtype=np.float64)
    p = np.asarray(pressures, dtype=np.float64)
    if t.ndim != 2 or t.shape[1] != 2 or p.shape != (t.shape[0], N_CHANNELS):
        raise ValueError(
            f"need targets (n, 2) and pressures (n, {N_CHANNELS}), got {t.shape} and {p.shape}"
        )
    if t.shape[0] < 3:
        raise ValueError("need at least 3 samples to fit")
    if not (np.isfinite(t).all() and np.isfinite(p).all()):
        raise ValueError("targets and pressures must be finite")
    t_mean, p_mean = t.mean(axis=0), p.mean(axis=0)
    tc, pc = t - t_mean, p - p_mean
    w = np.linalg.solve(tc.T @ tc + alpha * np.eye(2), tc.T @ pc)
    b = p_mean - t_mean @ w
    rmse = float(np.sqrt(np.mean((t @ w + b - p) ** 2)))
    return LinearMap(
        coef=w.tolist(),
        intercept=b.tolist(),
        alpha=float(alpha),
        n_samples=int(t.shape[0]),
        train_rmse={"kpa": rmse},
        **info,
    )


def fit_dataset(ds: Dataset, alpha: float = 1.0, command: str = "") -> LinearMap:
    """The baseline on a data set's training sets (aligned T_i ↔ P_i, as the IK net)."""
    train = [ds.sets[i] for i in ds.train]
    if not train:
        raise ValueError("the data set has no training sets")
    targets = np.concatenate([s.tip for s in train])
    pressures = np.concatenate([s.kpa for s in train])
    data = {
        "fingerprint": ds.fingerprint(),
        "train_sets": [s.name for s in train],
        "test_sets": [ds.sets[i].name for i in ds.test],
        "source": ds.source,
    }
    return fit_ridge(targets, pressures, alpha, data=data, command=command)
