"""The notch a ringing loop's aims go through (`tailctl.ppc.notch`): it takes out the loop's
oscillation and passes a path's own frequencies."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tailctl.ppc.feedback import FeedbackTuning, TipFeedback
from tailctl.ppc.learned import Learned
from tailctl.ppc.notch import Notch

PERIOD_S = 0.02


def _response(hz: float, notch: Notch, seconds: float = 20.0) -> tuple[float, float]:
    """Steady-state gain and phase lag (degrees) of ``notch`` for a sine at ``hz``."""
    n = round(seconds / PERIOD_S)
    t = np.arange(n) * PERIOD_S
    x = np.sin(2 * math.pi * hz * t)
    y = np.array([notch.step(float(v), 0.0)[0] for v in x])
    half = n // 2
    basis = np.column_stack((np.sin(2 * math.pi * hz * t), np.cos(2 * math.pi * hz * t)))[half:]
    (s, c), *_ = np.linalg.lstsq(basis, y[half:], rcond=None)
    return math.hypot(s, c), math.degrees(math.atan2(-c, s))


def test_the_notch_takes_out_its_frequency_and_passes_a_paths() -> None:
    tuning = FeedbackTuning()
    gain, _ = _response(tuning.notch_hz, Notch(tuning.notch_hz, tuning.notch_q, PERIOD_S))
    assert gain < 0.02
    for hz, most_deg in ((0.2, 7.0), (0.3, 10.0), (0.5, 17.0)):
        gain, lag = _response(hz, Notch(tuning.notch_hz, tuning.notch_q, PERIOD_S))
        assert gain == pytest.approx(1.0, abs=0.05)
        assert 0.0 < lag < most_deg


def test_a_constant_goes_through_unchanged_from_the_first_sample() -> None:
    notch = Notch(2.5, 0.7, PERIOD_S)
    assert np.allclose([notch.step(12.5, -3.0) for _ in range(50)], [(12.5, -3.0)] * 50)
    notch.reset()
    assert np.allclose(notch.step(-7.0, 4.0), (-7.0, 4.0))


@pytest.mark.parametrize(("hz", "q"), [(0.0, 0.7), (25.0, 0.7), (30.0, 0.7), (2.5, 0.0)])
def test_a_notch_that_cannot_be_sampled_is_refused(hz: float, q: float) -> None:
    with pytest.raises(ValueError, match="notch at"):
        Notch(hz, q, PERIOD_S)


def _wobble(ringing: bool, hz: float) -> float:
    """RMS (mm) of the aims' correction about its mean over the last 10 of 20 s, the target
    held and the model's offset wobbling 5 mm at ``hz``, with the loop known to have rung or
    not (nothing is learned: no tip is observed)."""
    fb = TipFeedback("estimate")
    fb.restore(Learned((0.8, 0.0, 0.0, 0.8, 0.0, 0.0), (1e-4,) * 9, (0.0, 0.0), ringing, False))
    target = np.array([20.0, -10.0])
    out = []
    for tick in range(1000):
        wobble = 0.05 * math.sin(2 * math.pi * hz * tick * PERIOD_S)  # 5 mm, in units of 100
        fb._model = ([0.8, 0.0, 0.0, 0.8, wobble, 0.0], fb._model[1])
        out.append(fb.aim(tick, target)[0] - target[0])
    return float(np.std(out[500:]))


def test_once_the_loop_has_rung_its_oscillation_leaves_the_aims() -> None:
    hz = FeedbackTuning().notch_hz
    # Through the inverse gain (1 / 0.8) the wobble is 6.25 mm: 4.4 mm RMS.
    assert _wobble(False, hz) == pytest.approx(6.25 / math.sqrt(2), rel=0.02)
    assert _wobble(True, hz) < 0.1
    # A path's frequency goes through.
    assert _wobble(True, 0.3) == pytest.approx(6.25 / math.sqrt(2), rel=0.05)
