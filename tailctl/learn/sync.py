"""Putting pressure and motion capture on one 50 Hz time base.

Pressures are sampled on the daemon's ticks; mocap samples arrive at their own rate (120 Hz)
stamped with their arrival time, which trails the instant the cameras saw the tip by a
roughly constant latency. `estimate_latency` finds that constant by cross-correlating the
measured tip velocity with the velocity a linear pressure → tip map predicts (the map is
fitted by least squares at each candidate lag, and the lag with the best correlation wins).
It is the total lag between chamber pressure and observed motion: camera latency plus
the tail's own mechanical response, so the data-set builder records it but never removes
it (that would delete dynamics FK has to learn); camera latency comes from the recording
header or the lab.
"""

from __future__ import annotations

import numpy as np

TICK_S = 0.02


def uniform_grid(t0: float, t1: float, period_s: float = TICK_S) -> np.ndarray:
    """``t0, t0 + period, …`` up to ``t1``. The last point may land a rounding error past
    ``t1`` (tick times are sums of periods, the grid products): it is put back on ``t1``,
    or interpolating at it gives NaN, a row every later stage chokes on."""
    n = int(np.floor((t1 - t0) / period_s + 1e-9)) + 1
    return np.minimum(t0 + period_s * np.arange(max(n, 0)), t1)


def interp_columns(t_new: np.ndarray, t: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Linear interpolation of every column of ``values`` [n, k] at ``t_new``; NaN outside."""
    out = np.empty((len(t_new), values.shape[1]))
    for j in range(values.shape[1]):
        out[:, j] = np.interp(t_new, t, values[:, j], left=np.nan, right=np.nan)
    return out


def _velocity(x: np.ndarray, period_s: float) -> np.ndarray:
    return np.gradient(x, period_s, axis=0)


def _correlation_at(
    lag_s: float, t: np.ndarray, kpa: np.ndarray, t_mocap: np.ndarray, yz: np.ndarray
) -> float:
    tip = interp_columns(t + lag_s, t_mocap, yz)
    ok = np.all(np.isfinite(tip), axis=1)
    if ok.sum() < 50:
        return -np.inf
    a = np.column_stack([kpa[ok], np.ones(ok.sum())])
    coef, *_ = np.linalg.lstsq(a, tip[ok], rcond=None)
    v_pred = _velocity(a @ coef, TICK_S)
    v_meas = _velocity(tip[ok], TICK_S)
    v_pred -= v_pred.mean(axis=0)
    v_meas -= v_meas.mean(axis=0)
    den = np.sqrt((v_pred**2).sum() * (v_meas**2).sum())
    return float((v_pred * v_meas).sum() / den) if den > 0 else -np.inf


def estimate_latency(
    t: np.ndarray,
    kpa: np.ndarray,
    t_mocap: np.ndarray,
    yz: np.ndarray,
    max_lag_s: float = 0.3,
    step_s: float = 0.002,
) -> tuple[float, float]:
    """(latency s, peak correlation): mocap arrival time minus the moment of the pose."""
    read = np.all(np.isfinite(kpa), axis=1)
    t, kpa = t[read], kpa[read]
    seen = np.all(np.isfinite(yz), axis=1)
    t_mocap, yz = t_mocap[seen], yz[seen]
    lags = np.arange(0.0, max_lag_s + step_s / 2, step_s)
    corr = np.array([_correlation_at(lag, t, kpa, t_mocap, yz) for lag in lags])
    k = int(np.argmax(corr))
    best = lags[k]
    if 0 < k < len(lags) - 1 and np.all(np.isfinite(corr[k - 1 : k + 2])):
        # Parabolic refinement between grid points.
        c0, c1, c2 = corr[k - 1 : k + 2]
        den = c0 - 2 * c1 + c2
        if den < 0:
            best += 0.5 * (c0 - c2) / den * step_s
    return float(best), float(corr[k])


def resample(
    t: np.ndarray,
    kpa: np.ndarray,
    setpoint: np.ndarray,
    t_mocap: np.ndarray,
    yz: np.ndarray,
    latency_s: float,
    period_s: float = TICK_S,
) -> dict[str, np.ndarray]:
    """Pressures, set-points and tip on a uniform grid covering both streams.

    Set-points are held (zero-order), measured values interpolated. Samples that are not
    finite (a failed sensor read, a lost marker) are skipped and the gap interpolated across;
    the grid covers only the time both streams have.
    """
    t_pose = t_mocap - latency_s
    good = np.all(np.isfinite(yz), axis=1)
    t_pose, yz = t_pose[good], yz[good]
    read = np.all(np.isfinite(kpa), axis=1)
    t_kpa, kpa = t[read], kpa[read]
    if len(t_pose) < 2 or len(t_kpa) < 2:
        raise ValueError("recording too short: need pressure ticks and mocap samples")
    t0 = max(t_kpa[0], t_pose[0])
    t1 = min(t_kpa[-1], t_pose[-1])
    if t1 - t0 < 10 * period_s:
        raise ValueError("pressure and mocap streams hardly overlap in time")
    grid = uniform_grid(t0, t1, period_s)
    held = np.clip(np.searchsorted(t, grid, side="right") - 1, 0, len(t) - 1)
    return {
        "t": grid,
        "kpa": interp_columns(grid, t_kpa, kpa),
        "setpoint": setpoint[held],
        "tip": interp_columns(grid, t_pose, yz),
    }
