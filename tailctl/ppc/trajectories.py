"""End-point target trajectories: the paper's test shapes and random curves for training data.

Every generator returns an ``(n, 2)`` float64 array of ``(y, z)`` mm in the tail-base frame,
one row per control tick (``period_s``, 20 ms by default), so a row can go straight into a
TARGET datagram or the PPC pipeline.

- `circle`, `polygon` (`hexagon`, `square`): traced at a constant end-point speed, the radius
  being the circumscribed radius for polygons (paper §IV.B: 60 mm, 60–85 mm/s). The number of
  samples per loop is rounded to an integer so that repeated loops are identical and a
  periodic trajectory joins itself without a jump; the speed actually traced therefore differs
  from the one asked for by less than half a sample per loop (`loop_speed` tells it).
- `quasi_static_polygon`: a polygon whose edges carry evenly spaced dwell points (paper §IV.C:
  three points interpolated per edge, one second at each, 12–17 mm/s between them).
- `random_curve`: a smooth (C², uniform cubic B-spline) random path at constant speed that
  stays inside the workspace disc, because a B-spline lies in the convex hull of its control
  points and the control points are drawn inside the disc.
- `line`: a straight move at constant speed, e.g. from the rest pose to a shape's first point.
- `aperiodic`: a smooth path that never repeats (incommensurate sines in Y and Z), to judge
  tracking where no lap recurs for learning per lap to lock onto.

All functions are pure; randomness only comes from the ``numpy.random.Generator`` passed in.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence

import numpy as np

TICK_S = 0.02
#: Paper §IV.B: the non-static test shapes.
DEFAULT_RADIUS_MM = 60.0
DEFAULT_SPEED_MM_S = 75.0
#: Paper §IV.C: quasi-static motion between dwell points.
QUASI_STATIC_SPEED_MM_S = 15.0

Point = tuple[float, float]


def _check_motion(speed_mm_s: float, period_s: float) -> float:
    if not (math.isfinite(speed_mm_s) and speed_mm_s > 0):
        raise ValueError(f"speed must be a positive number of mm/s, got {speed_mm_s!r}")
    if not (math.isfinite(period_s) and period_s > 0):
        raise ValueError(f"sample period must be positive, got {period_s!r}")
    return speed_mm_s * period_s


def _check_radius(radius_mm: float) -> None:
    if not (math.isfinite(radius_mm) and radius_mm > 0):
        raise ValueError(f"radius must be a positive number of mm, got {radius_mm!r}")


def _check_repeat(repeat: int) -> None:
    if repeat < 1:
        raise ValueError(f"repeat must be at least 1, got {repeat}")


def samples_per_loop(perimeter_mm: float, speed_mm_s: float, period_s: float = TICK_S) -> int:
    """Ticks one loop of a closed path takes at ``speed_mm_s`` (rounded, at least 3)."""
    step = _check_motion(speed_mm_s, period_s)
    return max(3, round(perimeter_mm / step))


def loop_speed(perimeter_mm: float, speed_mm_s: float, period_s: float = TICK_S) -> float:
    """The speed a closed path is actually traced at after rounding to whole ticks."""
    return perimeter_mm / (samples_per_loop(perimeter_mm, speed_mm_s, period_s) * period_s)


def circle(
    radius_mm: float = DEFAULT_RADIUS_MM,
    speed_mm_s: float = DEFAULT_SPEED_MM_S,
    period_s: float = TICK_S,
    centre: Point = (0.0, 0.0),
    repeat: int = 1,
    start_deg: float = 0.0,
) -> np.ndarray:
    """A circle traced counter-clockwise (+Y towards +Z) from angle ``start_deg``."""
    _check_radius(radius_mm)
    _check_repeat(repeat)
    n = samples_per_loop(2 * math.pi * radius_mm, speed_mm_s, period_s)
    theta = math.radians(start_deg) + 2 * math.pi * np.arange(n * repeat) / n
    out = np.empty((theta.size, 2))
    out[:, 0] = centre[0] + radius_mm * np.cos(theta)
    out[:, 1] = centre[1] + radius_mm * np.sin(theta)
    return out


def polygon_vertices(
    sides: int, radius_mm: float, centre: Point = (0.0, 0.0), rotation_deg: float = 0.0
) -> np.ndarray:
    """Vertices ``(sides, 2)`` of a regular polygon of circumscribed radius ``radius_mm``."""
    if sides < 3:
        raise ValueError(f"a polygon needs at least 3 sides, got {sides}")
    _check_radius(radius_mm)
    angle = math.radians(rotation_deg) + 2 * math.pi * np.arange(sides) / sides
    return np.column_stack(
        (centre[0] + radius_mm * np.cos(angle), centre[1] + radius_mm * np.sin(angle))
    )


def _closed_polyline_at(vertices: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Points at arc lengths ``s`` (taken modulo the perimeter) along a closed polyline."""
    ends = np.roll(vertices, -1, axis=0)
    lengths = np.linalg.norm(ends - vertices, axis=1)
    cumulative = np.concatenate(([0.0], np.cumsum(lengths)))
    s = np.mod(s, cumulative[-1])
    edge = np.clip(np.searchsorted(cumulative, s, side="right") - 1, 0, len(vertices) - 1)
    frac = (s - cumulative[edge]) / lengths[edge]
    return vertices[edge] + frac[:, None] * (ends[edge] - vertices[edge])


def polygon(
    sides: int,
    radius_mm: float = DEFAULT_RADIUS_MM,
    speed_mm_s: float = DEFAULT_SPEED_MM_S,
    period_s: float = TICK_S,
    centre: Point = (0.0, 0.0),
    repeat: int = 1,
    rotation_deg: float = 0.0,
) -> np.ndarray:
    """A regular polygon traced counter-clockwise from its first vertex at constant speed."""
    _check_repeat(repeat)
    vertices = polygon_vertices(sides, radius_mm, centre, rotation_deg)
    perimeter = 2 * sides * radius_mm * math.sin(math.pi / sides)
    n = samples_per_loop(perimeter, speed_mm_s, period_s)
    return _closed_polyline_at(vertices, perimeter * np.arange(n * repeat) / n)


# A hexagon has a vertex on +Y (flat top and bottom edges); a square's edges are parallel to
# the axes (vertices at 45°, 135°, …).
hexagon = functools.partial(polygon, 6)
square = functools.partial(polygon, 4, rotation_deg=45.0)


def line(start: Point, end: Point, speed_mm_s: float, period_s: float = TICK_S) -> np.ndarray:
    """Straight move from ``start`` to ``end``, both included, at most ``speed_mm_s``."""
    step = _check_motion(speed_mm_s, period_s)
    a, b = np.asarray(start, dtype=float), np.asarray(end, dtype=float)
    n = max(1, math.ceil(float(np.linalg.norm(b - a)) / step))
    t = np.arange(n + 1) / n
    return a + t[:, None] * (b - a)


#: The golden ratio: of all frequency ratios the worst approximated by fractions, so the two
#: axes of `aperiodic` come back into step least often.
GOLDEN = (1 + math.sqrt(5)) / 2


def aperiodic(
    duration_s: float = 40.0,
    mean_speed_mm_s: float = 50.0,
    radius_mm: float = DEFAULT_RADIUS_MM,
    period_s: float = TICK_S,
    ramp_s: float = 1.0,
) -> np.ndarray:
    """``y = a sin θ, z = a sin(φ θ)``, φ the golden ratio: the axes' periods are
    incommensurate, so the path never repeats, and ``a = radius_mm / √2`` keeps it within
    ``radius_mm`` of the centre. It starts at the centre standing still (θ's rate rises from
    0 over about ``ramp_s``: a tail at rest can follow from its first tick) and θ's rate is
    chosen so the path's length is ``mean_speed_mm_s`` × ``duration_s``. The speed varies
    along it, its peak about 1.5 × the mean (76 mm/s for the default 50).
    """
    _check_motion(mean_speed_mm_s, period_s)
    _check_radius(radius_mm)
    if not (math.isfinite(duration_s) and duration_s > 0):
        raise ValueError(f"duration must be a positive number of s, got {duration_s!r}")
    if not (math.isfinite(ramp_s) and ramp_s > 0):
        raise ValueError(f"ramp must be a positive number of s, got {ramp_s!r}")
    a = radius_mm / math.sqrt(2)
    length = mean_speed_mm_s * duration_s
    # Arc length as a function of θ, on a grid reaching past it (|dp/dθ| averages ≈ 1.2 a).
    theta = np.linspace(0.0, 2.0 * length / a, 400_001)
    rate = a * np.hypot(np.cos(theta), GOLDEN * np.cos(GOLDEN * theta))
    arc = np.concatenate(([0.0], np.cumsum((rate[1:] + rate[:-1]) / 2 * np.diff(theta))))
    end = float(np.interp(length, arc, theta))  # the θ at which the path is that long
    t = np.arange(max(2, round(duration_s / period_s))) * period_s
    warped = t - ramp_s * (1.0 - np.exp(-t / ramp_s))  # θ's rate: 0 at the start, then 1
    x = end / (duration_s - ramp_s * (1.0 - math.exp(-duration_s / ramp_s))) * warped
    return np.column_stack((a * np.sin(x), a * np.sin(GOLDEN * x)))


def polygon_dwell_points(
    sides: int,
    radius_mm: float = DEFAULT_RADIUS_MM,
    points_per_edge: int = 3,
    centre: Point = (0.0, 0.0),
    rotation_deg: float = 0.0,
) -> np.ndarray:
    """Each vertex followed by ``points_per_edge`` evenly spaced points inside its edge."""
    if points_per_edge < 0:
        raise ValueError(f"points_per_edge must be >= 0, got {points_per_edge}")
    vertices = polygon_vertices(sides, radius_mm, centre, rotation_deg)
    ends = np.roll(vertices, -1, axis=0)
    t = np.arange(points_per_edge + 1) / (points_per_edge + 1)
    pts = vertices[:, None, :] + t[None, :, None] * (ends - vertices)[:, None, :]
    return pts.reshape(-1, 2)


def quasi_static_polygon(
    sides: int,
    radius_mm: float = DEFAULT_RADIUS_MM,
    speed_mm_s: float = QUASI_STATIC_SPEED_MM_S,
    dwell_s: float = 1.0,
    points_per_edge: int = 3,
    period_s: float = TICK_S,
    centre: Point = (0.0, 0.0),
    repeat: int = 1,
    rotation_deg: float = 0.0,
) -> np.ndarray:
    """Move between `polygon_dwell_points` at ``speed_mm_s``, staying ``dwell_s`` at each.

    Ends back on the first vertex, after its dwell, so ``repeat`` loops chain without a jump.
    """
    _check_repeat(repeat)
    if not (math.isfinite(dwell_s) and dwell_s >= 0):
        raise ValueError(f"dwell must be >= 0 s, got {dwell_s!r}")
    points = polygon_dwell_points(sides, radius_mm, points_per_edge, centre, rotation_deg)
    hold = max(1, round(dwell_s / period_s))
    parts: list[np.ndarray] = []
    for _ in range(repeat):
        for k, p in enumerate(points):
            parts.append(np.repeat(p[None, :], hold, axis=0))
            nxt = points[(k + 1) % len(points)]
            parts.append(line(tuple(p), tuple(nxt), speed_mm_s, period_s)[1:-1])
    parts.append(points[:1])
    return np.concatenate(parts)


def _bspline(control: np.ndarray, per_span: int) -> np.ndarray:
    """Dense samples of the uniform cubic B-spline of ``control`` (open, ≥ 4 points)."""
    u = np.arange(per_span) / per_span
    basis = (
        np.column_stack(
            ((1 - u) ** 3, 3 * u**3 - 6 * u**2 + 4, -3 * u**3 + 3 * u**2 + 3 * u + 1, u**3)
        )
        / 6.0
    )
    spans = [basis @ control[i : i + 4] for i in range(len(control) - 3)]
    return np.concatenate(spans)


def _open_polyline_at(points: np.ndarray, step: float) -> np.ndarray:
    """Resample an open polyline at equal arc-length steps ``step``, starting at its start."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    cumulative = np.concatenate(([0.0], np.cumsum(seg)))
    s = np.arange(0.0, cumulative[-1], step)
    return np.column_stack(
        (np.interp(s, cumulative, points[:, 0]), np.interp(s, cumulative, points[:, 1]))
    )


def random_curve(
    rng: np.random.Generator,
    duration_s: float,
    workspace_radius_mm: float,
    speed_mm_s: float = DEFAULT_SPEED_MM_S,
    period_s: float = TICK_S,
    wiggle_mm: float = 60.0,
    fill: float = 0.9,
    start: Point | None = None,
) -> np.ndarray:
    """A smooth random path of ``duration_s`` at ``speed_mm_s``, inside ``fill``·radius.

    ``wiggle_mm`` is the mean distance between successive B-spline control points: smaller
    makes tighter turns. ``start`` (inside the disc) pins the first control points there, so
    the path begins near it (e.g. the rest pose).
    """
    step = _check_motion(speed_mm_s, period_s)
    _check_radius(workspace_radius_mm)
    if not 0 < fill <= 1:
        raise ValueError(f"fill must be in (0, 1], got {fill}")
    if not (math.isfinite(wiggle_mm) and wiggle_mm > 0):
        raise ValueError(f"wiggle must be a positive number of mm, got {wiggle_mm!r}")
    n = max(1, round(duration_s / period_s))
    limit = fill * workspace_radius_mm
    if start is not None and math.hypot(*start) > limit:
        raise ValueError(f"start {start} is outside {limit:g} mm of the centre")
    # A control point repeated three times puts the spline's first point on it.
    first = _uniform_in_disc(rng, limit) if start is None else np.asarray(start, dtype=float)
    walk = [first] * (1 if start is None else 3)
    heading = 2 * math.pi * rng.random()
    per_span = max(8, math.ceil(4 * wiggle_mm / step))
    samples = np.empty((0, 2))
    while len(samples) < n:
        # The spline is shorter than its control polygon; grow the walk until it is long enough.
        for _ in range(max(4, math.ceil(2 * (n - len(samples)) * step / wiggle_mm))):
            point, heading = _step_in_disc(rng, walk[-1], heading, wiggle_mm, limit)
            walk.append(point)
        samples = _open_polyline_at(_bspline(np.array(walk), per_span), step)
    return samples[:n]


_MAX_TURN = math.radians(100.0)


def _uniform_in_disc(rng: np.random.Generator, radius: float) -> np.ndarray:
    r = radius * math.sqrt(rng.random())
    a = 2 * math.pi * rng.random()
    return np.array((r * math.cos(a), r * math.sin(a)))


def _step_in_disc(
    rng: np.random.Generator, prev: np.ndarray, heading: float, mean_step: float, radius: float
) -> tuple[np.ndarray, float]:
    """The next control point about ``mean_step`` from ``prev``, inside the disc.

    The heading turns by at most `_MAX_TURN` so the control polygon never doubles back, which
    would give the spline a cusp (a speed dip and a heading flip).
    """
    for _ in range(64):
        a = heading + _MAX_TURN * (2 * rng.random() - 1)
        d = mean_step * (0.5 + rng.random())
        p = prev + d * np.array((math.cos(a), math.sin(a)))
        if math.hypot(p[0], p[1]) <= radius:
            return p, a
    # Cornered at the rim: turn as far as allowed towards the centre and take a shorter step.
    inward = math.atan2(-prev[1], -prev[0])
    off = math.remainder(inward - heading, 2 * math.pi)
    a = heading + math.copysign(min(abs(off), _MAX_TURN), off)
    direction = np.array((math.cos(a), math.sin(a)))
    d = mean_step
    while d > 1e-9 and math.hypot(*(prev + d * direction)) > radius:
        d *= 0.5
    return prev + d * direction, a


def path_speeds(
    points: Sequence[Sequence[float]] | np.ndarray, period_s: float = TICK_S
) -> np.ndarray:
    """Speed (mm/s) between successive rows; useful to check a trajectory before sending it."""
    p = np.asarray(points, dtype=float)
    return np.linalg.norm(np.diff(p, axis=0), axis=1) / period_s
