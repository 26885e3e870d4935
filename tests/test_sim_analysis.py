"""The figures of merit on signals whose answer is known in closed form."""

from __future__ import annotations

import numpy as np
import pytest

from tailctl.control.metrics import hysteresis_rate, rise_time
from tailctl.sim.analysis import enclosing_circle, peak_speed


def test_enclosing_circle_of_points_on_and_inside_a_known_circle():
    rng = np.random.default_rng(0)
    angles = rng.uniform(0, 2 * np.pi, 400)
    radii = 50.0 * np.sqrt(rng.uniform(0, 1, 400))
    inside = np.c_[3 + radii * np.cos(angles), -7 + radii * np.sin(angles)]
    rim = np.array(
        [[3 + 50.0, -7], [3 - 50 * 0.5, -7 + 50 * np.sqrt(3) / 2], [3 - 25, -7 - 43.30127]]
    )
    centre, radius = enclosing_circle(np.vstack([inside, rim]))
    assert radius == pytest.approx(50.0, abs=1e-3)
    np.testing.assert_allclose(centre, [3, -7], atol=1e-3)


def test_enclosing_circle_of_two_points_is_their_diameter_and_rejects_nothing_to_enclose():
    centre, radius = enclosing_circle(np.array([[0.0, 0.0], [10.0, 0.0], [5.0, 1.0]]))
    np.testing.assert_allclose(centre, [5.0, 0.0], atol=1e-9)
    assert radius == pytest.approx(5.0)
    with pytest.raises(ValueError):
        enclosing_circle(np.zeros((0, 2)))


def test_rise_time_of_a_first_order_step_is_tau_ln10():
    t = np.arange(0, 10, 0.001)
    y = np.where(t < 1.0, 100.0, 160.0 - 60.0 * np.exp(-(t - 1.0) / 0.5))
    assert rise_time(t, y, 1.0) == pytest.approx(0.5 * np.log(10), abs=0.002)


def test_hysteresis_rate_of_a_play_loop_matches_its_width():
    u = np.concatenate([np.linspace(-1, 1, 500), np.linspace(1, -1, 500)] * 2)
    rising = np.gradient(u) > 0
    y = u + np.where(rising, -0.1, 0.1)  # branches 0.2 apart, output range 2.2 (± edges)
    rate = hysteresis_rate(u, y, rising)
    assert rate == pytest.approx(100 * 0.2 / 2.2, rel=0.02)
    assert hysteresis_rate(u, u, rising) == pytest.approx(0.0, abs=1e-9)


def test_peak_speed_of_uniform_circular_motion():
    t = np.arange(0, 2, 0.01)
    path = np.c_[30 * np.cos(2 * np.pi * t), 30 * np.sin(2 * np.pi * t)]
    assert peak_speed(t, path) == pytest.approx(60 * np.pi, rel=0.01)
