"""Figures of a pressure or motion response: rise time, overshoot, hysteresis rate.

Pure numpy, so the HIL checks on a Pi (no simulator installed), the twin's experiments and
the evaluation all measure the same way.
"""

from __future__ import annotations

import numpy as np


def rise_time(t: np.ndarray, y: np.ndarray, t_start: float, fraction: float = 0.9) -> float:
    """Seconds after ``t_start`` until ``y`` first covers ``fraction`` of its start→final way.

    The final value is the mean of the last 10 % of the record; NaN if never reached.
    """
    t, y = np.asarray(t, dtype=float), np.asarray(y, dtype=float)
    before = y[t <= t_start]
    start = float(before[-1]) if len(before) else float(y[0])
    final = float(np.mean(y[-max(1, len(y) // 10) :]))
    level = start + fraction * (final - start)
    after = t > t_start
    crossed = (y - level) * np.sign(final - start) >= 0
    hits = np.flatnonzero(after & crossed)
    return float(t[hits[0]] - t_start) if len(hits) else float("nan")


def hysteresis_rate(
    u: np.ndarray, y: np.ndarray, rising: np.ndarray | None = None, bins: int = 40
) -> float:
    """Max gap between rising-input and falling-input branches of y(u) / range of y, in %.

    ``rising`` says which samples belong to the rising branch; give it from the command when
    u is a noisy measurement (its sign of du would be noise), else it is the sign of du.
    Each branch is averaged in ``bins`` bins of u; only bins both branches visit count.
    """
    u, y = np.asarray(u, dtype=float), np.asarray(y, dtype=float)
    up_branch = np.gradient(u) > 0 if rising is None else np.asarray(rising, dtype=bool)
    edges = np.linspace(u.min(), u.max(), bins + 1)
    which = np.clip(np.digitize(u, edges) - 1, 0, bins - 1)
    gaps = []
    for b in range(bins):
        up = y[(which == b) & up_branch]
        down = y[(which == b) & ~up_branch]
        if len(up) and len(down):
            gaps.append(abs(up.mean() - down.mean()))
    span = float(y.max() - y.min())
    if not gaps or span <= 0:
        return float("nan")
    return 100.0 * max(gaps) / span


def overshoot(y: np.ndarray, start: float, target: float) -> float:
    """How far ``y`` went past ``target`` in the direction of the step (≥ 0)."""
    y = np.asarray(y, dtype=float)
    beyond = (y - target) * np.sign(target - start)
    return float(max(0.0, beyond.max())) if len(y) else 0.0


def linear_slope(t: np.ndarray, y: np.ndarray) -> float:
    """Least-squares slope dy/dt."""
    t, y = np.asarray(t, dtype=float), np.asarray(y, dtype=float)
    tc = t - t.mean()
    return float(np.dot(tc, y - y.mean()) / np.dot(tc, tc))
