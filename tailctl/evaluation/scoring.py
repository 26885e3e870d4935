"""Tracking figures of the evaluation, as the paper reports them (§IV.B, Table III).

RMSE per axis between the target and the achieved end-point, tick by tick (no time shift:
lag is part of the error, as in the paper); normalised by the 200 mm workspace diameter,
taking the worse axis (the paper: "7.1 mm in both axes, 3.6 % of the workspace"); and the
reduction of the mean (Y, Z) RMSE of one mode against another.
"""

from __future__ import annotations

import numpy as np

WORKSPACE_MM = 200.0


def rmse_yz(target: np.ndarray, achieved: np.ndarray) -> tuple[float, float]:
    """RMSE (mm) in Y and in Z over matching rows of two (n, 2) paths."""
    t, a = np.asarray(target, dtype=float), np.asarray(achieved, dtype=float)
    if t.shape != a.shape or t.ndim != 2 or t.shape[1] != 2 or len(t) == 0:
        raise ValueError(f"need two equal (n, 2) paths, got {t.shape} and {a.shape}")
    err = np.sqrt(np.mean((a - t) ** 2, axis=0))
    return float(err[0]), float(err[1])


def nrmse_pct(rmse_y: float, rmse_z: float, workspace_mm: float = WORKSPACE_MM) -> float:
    """The worse axis' RMSE as a percentage of the workspace diameter."""
    return 100.0 * max(rmse_y, rmse_z) / workspace_mm


def reduction_pct(base: tuple[float, float], better: tuple[float, float]) -> float:
    """How much ``better`` lowers the mean (Y, Z) RMSE of ``base``, in % (paper §IV.B)."""
    b, c = float(np.mean(base)), float(np.mean(better))
    return 100.0 * (1.0 - c / b) if b > 0 else float("nan")
