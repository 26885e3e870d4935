"""The two-stage high-pass the feedback's two listeners hear through (`tailctl.ppc.highpass`)."""

from __future__ import annotations

import math

import numpy as np

from tailctl.ppc.highpass import HighPass
from tailctl.ppc.trajectories import TICK_S


def _rms_out(hz: float, a: float = 0.3, n: int = 2000) -> float:
    hp = HighPass(a)
    out = [hp.step(math.sin(2 * math.pi * hz * k * TICK_S), 0.0)[0] for k in range(n)]
    return float(np.sqrt(np.mean(np.square(out[n // 2 :]))))


def test_a_mode_goes_through_and_a_path_does_not() -> None:
    unit = 1 / math.sqrt(2)  # a unit sine's RMS
    assert _rms_out(8.0) > 0.55 * unit
    assert _rms_out(3.5) > 0.35 * unit  # the continuum's mode
    assert _rms_out(1.0) < 0.1 * unit
    assert _rms_out(0.3) < 0.02 * unit  # a lap


def test_a_started_filter_holds_a_steady_signal_at_zero() -> None:
    hp = HighPass(0.3)
    hp.start(40.0, -12.0)
    assert all(hp.step(40.0, -12.0) == (0.0, 0.0) for _ in range(20))
    fresh = HighPass(0.3)
    assert fresh.step(40.0, -12.0) != (0.0, 0.0)  # unstarted, it sees the step
