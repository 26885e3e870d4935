"""The ``paths`` protocol: the tail moved along random task-space paths, as it is used.

The paper's protocol steps between held pressure states, so its data are jumps and settled
poses. The estimator the camera-less loop follows (`tailctl.ppc.pipeline`) is used on slow,
continuous motion along a path, where the tip sits on a hysteresis branch the settled poses
rarely show: trained on the paper's sets alone it read the quasi-static polygons of every
twin tail measured with a lag of a few ticks and an offset of about 1 mm (docs/models.md).
This protocol records that regime: each set is a random sequence of segments — polygons at a
slow (8–25 mm/s) or a fast (25–90 mm/s) speed, and smooth closed curves of three harmonics —
joined by 1 s glides, turned into pressure set-points by the open-loop PPC of a models folder
(``ppc-ahead``, no feedback). The bang-bang controller then follows them as it follows the
paper's set-points, so recording (sim or live) is unchanged.

The path is a pure function of (set index, seed); the set-points also depend on the models.
"""

from __future__ import annotations

import numpy as np

from tailctl.config import Config
from tailctl.learn.protocol import TICK_S, Schedule, set_rng
from tailctl.ppc.pipeline import Models, Pipeline

#: Largest distance of a polygon vertex from the centre, and of a curve's coordinates (mm):
#: the eval's shapes reach ±48 mm.
REACH_MM = 48.0
SEGMENT_S = (5.0, 15.0)
GLIDE_TICKS = 50
SLOW_MM_S = (8.0, 25.0)
FAST_MM_S = (25.0, 90.0)
CURVE_PERIOD_S = (3.0, 25.0)
CURVE_SIZE_MM = (15.0, 48.0)


def _polygon(rng: np.random.Generator, n: int, start: np.ndarray) -> np.ndarray:
    """Straight lines between random vertices at one speed, slow or fast."""
    speed = rng.uniform(*SLOW_MM_S) if rng.random() < 0.5 else rng.uniform(*FAST_MM_S)
    here, out, total = start, [], 0
    while total < n:
        r, a = rng.uniform(0.0, REACH_MM), rng.uniform(0.0, 2 * np.pi)
        vertex = np.array([r * np.cos(a), r * np.sin(a)])
        m = max(1, int(np.linalg.norm(vertex - here) / speed / TICK_S))
        out.append(here + (vertex - here) * (np.arange(1, m + 1) / m)[:, None])
        here, total = vertex, total + m
    return np.concatenate(out)[:n]


def _curve(rng: np.random.Generator, n: int) -> np.ndarray:
    """A smooth closed curve: three harmonics of a random period, random size."""
    period = rng.uniform(*CURVE_PERIOD_S)
    size = rng.uniform(*CURVE_SIZE_MM)
    t = np.arange(n) * TICK_S
    out = np.zeros((n, 2))
    for k in range(1, 4):
        a = rng.normal(size=4) / k
        w = 2 * np.pi * k / period
        out[:, 0] += a[0] * np.cos(w * t) + a[1] * np.sin(w * t)
        out[:, 1] += a[2] * np.cos(w * t) + a[3] * np.sin(w * t)
    return out * (size / np.abs(out).max())


def random_path(set_index: int, seed: int, ticks: int) -> np.ndarray:
    """Targets (Y, Z) in mm for ``ticks`` ticks, [ticks, 2], starting at the centre."""
    rng = set_rng(seed, set_index, "paths")
    here, parts, total = np.zeros(2), [], 0
    while total < ticks:
        m = int(rng.uniform(*SEGMENT_S) / TICK_S)
        seg = _polygon(rng, m, here) if rng.random() < 0.5 else _curve(rng, m)
        glide = here + (seg[0] - here) * (np.arange(1, GLIDE_TICKS + 1) / GLIDE_TICKS)[:, None]
        parts += [glide, seg]
        total += len(glide) + len(seg)
        here = seg[-1]
    return np.concatenate(parts)[:ticks]


def setpoints(targets: np.ndarray, models: Models, cfg: Config) -> np.ndarray:
    """The open-loop PPC's set-points for ``targets`` (kPa abs, within the config's limits)."""
    pipeline = Pipeline(
        models,
        "ppc-ahead",
        cfg.limits.min_kpa,
        cfg.limits.max_kpa,
        ahead_ticks=cfg.ppc.ahead_ticks,
    )
    k, last = pipeline.lookahead, len(targets) - 1
    return np.stack(
        [pipeline.step(i, t, targets[min(i + k, last)]).p_cp for i, t in enumerate(targets)]
    )


def paths_schedule(set_index: int, seed: int, cycles: int, models: Models, cfg: Config) -> Schedule:
    """One set: ``cycles`` seconds of a random path, as set-points of ``models``' open loop."""
    targets = random_path(set_index, seed, round(cycles / TICK_S))
    n = len(targets)
    cycle = np.arange(n) // round(1.0 / TICK_S)
    sp = setpoints(targets, models, cfg)
    return Schedule("paths", set_index, seed, sp, cycle, np.full(1, -1, dtype=np.int64))
