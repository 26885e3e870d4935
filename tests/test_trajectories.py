"""Shapes, speeds and workspace containment of the target trajectory generators."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tailctl.ppc import trajectories as tr


def test_circle_has_the_radius_and_traces_at_the_asked_speed() -> None:
    path = tr.circle(60.0, 75.0, period_s=0.02, centre=(10.0, -5.0))
    r = np.hypot(path[:, 0] - 10.0, path[:, 1] + 5.0)
    assert np.allclose(r, 60.0)
    speeds = tr.path_speeds(np.vstack((path, path[:1])))
    # Chord vs arc and rounding to whole ticks: within half a sample per loop.
    assert speeds.max() == pytest.approx(speeds.min())
    assert abs(speeds.mean() - 75.0) < 75.0 / len(path) + 0.01
    assert len(path) == round(2 * math.pi * 60 / 1.5)


def test_circle_repeats_identical_loops() -> None:
    one = tr.circle(repeat=1)
    three = tr.circle(repeat=3)
    assert len(three) == 3 * len(one)
    assert np.allclose(three[len(one) : 2 * len(one)], one)


@pytest.mark.parametrize(("sides", "fn"), [(6, tr.hexagon), (4, tr.square)])
def test_polygon_points_lie_on_edges_within_circumscribed_circle(sides, fn) -> None:
    path = fn(60.0, 75.0)
    r = np.hypot(path[:, 0], path[:, 1])
    apothem = 60.0 * math.cos(math.pi / sides)
    assert r.max() <= 60.0 + 1e-9
    assert r.min() >= apothem - 1e-9
    assert r.max() == pytest.approx(60.0)  # the path starts on a vertex
    step = tr.path_speeds(path) * 0.02
    # Along an edge consecutive samples are one step apart; across a corner the chord is shorter.
    assert step.max() == pytest.approx(
        tr.loop_speed(sides * 2 * 60 * math.sin(math.pi / sides), 75) * 0.02
    )
    assert step.min() > 0.5 * step.max()


def test_square_default_has_axis_parallel_edges() -> None:
    v = tr.polygon_vertices(4, 60.0, rotation_deg=45.0)
    assert np.allclose(np.sort(np.abs(v[:, 0])), [60 / math.sqrt(2)] * 4)
    path = tr.square()
    assert np.abs(path).max() == pytest.approx(60 / math.sqrt(2))


def test_quasi_static_polygon_dwells_at_every_point() -> None:
    dwell = tr.polygon_dwell_points(6, 60.0, points_per_edge=3)
    assert dwell.shape == (24, 2)
    path = tr.quasi_static_polygon(6, 60.0, speed_mm_s=15.0, dwell_s=1.0)
    for p in dwell:
        at = np.all(np.isclose(path, p), axis=1)
        assert at.sum() >= 50  # 1 s at 20 ms
    assert np.allclose(path[0], path[-1])
    assert tr.path_speeds(path).max() <= 15.0 + 1e-9


def test_line_reaches_the_end_without_exceeding_speed() -> None:
    seg = tr.line((0.0, 0.0), (60.0, 0.0), 75.0)
    assert np.allclose(seg[0], (0, 0)) and np.allclose(seg[-1], (60, 0))
    assert tr.path_speeds(seg).max() <= 75.0 + 1e-9
    assert len(tr.line((1.0, 2.0), (1.0, 2.0), 10.0)) == 2


@pytest.mark.parametrize("seed", range(5))
def test_random_curve_is_smooth_inside_the_workspace_and_at_speed(seed: int) -> None:
    rng = np.random.default_rng(seed)
    path = tr.random_curve(rng, 20.0, 100.0, speed_mm_s=60.0, start=(0.0, 0.0))
    assert path.shape == (1000, 2)
    assert np.hypot(path[:, 0], path[:, 1]).max() <= 90.0 + 1e-9
    assert np.allclose(path[0], (0.0, 0.0))
    speeds = tr.path_speeds(path)
    assert speeds.max() <= 60.0 + 1e-6
    assert np.median(speeds) > 58.0
    # Smooth: heading turns only a little per tick.
    d = np.diff(path, axis=0)
    heading = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    assert np.abs(np.diff(heading)).max() < 0.6


def test_random_curve_is_reproducible_from_the_generator() -> None:
    a = tr.random_curve(np.random.default_rng(7), 5.0, 100.0)
    b = tr.random_curve(np.random.default_rng(7), 5.0, 100.0)
    c = tr.random_curve(np.random.default_rng(8), 5.0, 100.0)
    assert np.array_equal(a, b) and not np.array_equal(a, c)


def _closest_repeat_mm(path: np.ndarray, lags: range, stretch: int) -> float:
    """The smallest, over ``lags``, of the largest gap (either axis) between targets one lag
    apart within any ``stretch`` ticks in a row: below the lap learner's ``match_mm`` at some
    lag means a lap it could lock onto."""
    closest = math.inf
    for lag in lags:
        gap = np.abs(path[lag:] - path[:-lag]).max(axis=1)
        worst = np.lib.stride_tricks.sliding_window_view(gap, stretch).max(axis=1)
        closest = min(closest, float(worst.min()))
    return closest


def test_aperiodic_never_repeats_within_its_length() -> None:
    from tailctl.ppc.laps import LapLearner

    path = tr.aperiodic()
    learner = LapLearner()
    t = learner.tuning
    # Every period the lap learner searches: ten times its tolerance apart, at the closest.
    searched = range(t.min_period_ticks, t.max_period_ticks + 1)
    assert _closest_repeat_mm(path, searched, t.match_ticks) > 10 * t.match_mm
    # Any longer lag within the path too, though no lap that long could be locked onto.
    longer = range(t.max_period_ticks, len(path) - t.match_ticks)
    assert _closest_repeat_mm(path, longer, t.match_ticks) > 4 * t.match_mm
    for tick, target in enumerate(path):  # the learner itself, tracking perfectly
        learner.correction(tick, (target[0], target[1]))
        learner.learn(tick, (target[0], target[1]))
    assert learner.locks == 0 and learner.period == 0


def test_aperiodic_stays_in_the_shapes_circle_at_its_mean_speed_from_rest() -> None:
    path = tr.aperiodic(duration_s=40.0, mean_speed_mm_s=50.0)
    assert len(path) == 2000
    assert np.hypot(path[:, 0], path[:, 1]).max() <= tr.DEFAULT_RADIUS_MM + 1e-9
    assert np.abs(path).max() > 0.95 * tr.DEFAULT_RADIUS_MM / math.sqrt(2)  # it fills it
    speeds = tr.path_speeds(path)
    assert speeds.mean() == pytest.approx(50.0, abs=0.1)
    assert 1.3 * 50.0 < speeds.max() < 1.7 * 50.0  # the speed varies along it
    assert np.array_equal(path[0], [0.0, 0.0]) and speeds[0] < 1.0  # at the centre, still
    # Smooth: the velocity changes by little from tick to tick (no corner, no jump).
    accel = np.linalg.norm(np.diff(path, 2, axis=0), axis=1) / 0.02**2
    assert accel.max() < 200.0


@pytest.mark.parametrize(
    "call",
    [
        lambda: tr.aperiodic(duration_s=0.0),
        lambda: tr.aperiodic(mean_speed_mm_s=0.0),
        lambda: tr.aperiodic(ramp_s=float("nan")),
        lambda: tr.circle(radius_mm=0.0),
        lambda: tr.circle(speed_mm_s=-1.0),
        lambda: tr.circle(speed_mm_s=float("nan")),
        lambda: tr.polygon(2),
        lambda: tr.hexagon(repeat=0),
        lambda: tr.random_curve(np.random.default_rng(0), 1.0, 100.0, start=(95.0, 0.0)),
    ],
)
def test_bad_arguments_are_rejected(call) -> None:
    with pytest.raises(ValueError):
        call()
