"""Figures of merit computed from recorded twin runs: pure functions on arrays.

- `enclosing_circle`: the workspace as the paper's Fig. 5(d) draws it, the smallest circle
  containing every tip position (Welzl's incremental algorithm).
- `peak_speed`: the largest tip speed of a sampled trajectory.

Rise time and hysteresis rate live in `tailctl.control.metrics` (the HIL checks use them on
a Pi, where the simulator is not installed).
"""

from __future__ import annotations

import numpy as np


def _circle_two(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, float]:
    centre = (a + b) / 2.0
    return centre, float(np.hypot(*(a - centre)))


def _circle_three(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, float]:
    bx, by = b - a
    cx, cy = c - a
    d = 2.0 * (bx * cy - by * cx)
    if abs(d) < 1e-12:  # collinear: the two farthest apart span the circle
        pairs = [(a, b), (a, c), (b, c)]
        return max((_circle_two(p, q) for p, q in pairs), key=lambda cr: cr[1])
    ux = (cy * (bx * bx + by * by) - by * (cx * cx + cy * cy)) / d
    uy = (bx * (cx * cx + cy * cy) - cx * (bx * bx + by * by)) / d
    return a + np.array([ux, uy]), float(np.hypot(ux, uy))


def enclosing_circle(points: np.ndarray, seed: int = 0) -> tuple[np.ndarray, float]:
    """Centre (2,) and radius of the smallest circle containing all ``points`` (n, 2)."""
    pts = np.asarray(points, dtype=float)
    if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) == 0:
        raise ValueError("enclosing_circle needs an (n, 2) array of at least one point")
    pts = pts[np.random.default_rng(seed).permutation(len(pts))]
    slack = 1e-9

    def outside(p: np.ndarray, centre: np.ndarray, radius: float) -> bool:
        return float(np.hypot(*(p - centre))) > radius + slack

    centre, radius = pts[0].copy(), 0.0
    for i in range(1, len(pts)):
        if not outside(pts[i], centre, radius):
            continue
        centre, radius = pts[i].copy(), 0.0
        for j in range(i):
            if not outside(pts[j], centre, radius):
                continue
            centre, radius = _circle_two(pts[i], pts[j])
            for k in range(j):
                if outside(pts[k], centre, radius):
                    centre, radius = _circle_three(pts[i], pts[j], pts[k])
    return centre, radius


def peak_speed(t: np.ndarray, yz: np.ndarray) -> float:
    """Largest speed (units of yz per second) by central differences of a sampled path."""
    t, yz = np.asarray(t, dtype=float), np.asarray(yz, dtype=float)
    velocity = np.gradient(yz, t, axis=0)
    return float(np.max(np.hypot(velocity[:, 0], velocity[:, 1])))
