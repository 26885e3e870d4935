"""Leak test: inflate one channel at a time, shut both valves, measure the pressure decay.

One at a time because the chambers are coupled through the tail: a leaking chamber bends
the segment and changes the volume, so the pressure, of its neighbours.
"""

from __future__ import annotations

import numpy as np

from tailctl.checks.bench import Bench, run_pressure, sample
from tailctl.checks.report import CheckResult
from tailctl.config import N_CHANNELS
from tailctl.control.metrics import linear_slope

TEST_KPA = 140.0
FILL_S = 15.0
SETTLE_S = 5.0
MEASURE_S = 30.0
THRESHOLD_KPA_MIN = 10.0


def run(
    bench: Bench, seconds: float = MEASURE_S, threshold_kpa_min: float = THRESHOLD_KPA_MIN
) -> CheckResult:
    cfg = bench.cfg
    result = CheckResult("leak", passed=True, summary="")
    ambient = np.full(N_CHANNELS, cfg.sensors.ambient_kpa)
    reached = np.zeros(N_CHANNELS)
    start = np.zeros(N_CHANNELS)
    leak = np.zeros(N_CHANNELS)
    fill_s = np.zeros(N_CHANNELS)
    with bench.open() as hw:
        for k in range(N_CHANNELS):
            target = ambient.copy()
            target[k] = TEST_KPA
            fill = run_pressure(bench, hw, target, FILL_S, until_settled=True)
            reached[k], fill_s[k] = fill.kpa[-1, k], fill.t[-1]
            sample(bench, hw, SETTLE_S)
            decay = sample(bench, hw, seconds, rate_hz=10.0)
            start[k] = decay.kpa[0, k]
            leak[k] = -linear_slope(decay.t, decay.kpa[:, k]) * 60.0
            run_pressure(bench, hw, ambient, FILL_S, until_settled=True)
    result.figures.update(
        test_kpa=TEST_KPA,
        fill_s=[round(float(f), 2) for f in fill_s],
        start_kpa=[round(float(p), 1) for p in start],
        leak_kpa_per_min=[round(float(v), 2) for v in leak],
        threshold_kpa_per_min=threshold_kpa_min,
        measured_s=seconds,
    )
    for k in range(N_CHANNELS):
        if abs(reached[k] - TEST_KPA) > 5 * cfg.control.deadband_kpa:
            result.problems.append(
                f"channel {k} reached only {reached[k]:.1f} kPa of {TEST_KPA:g} in {FILL_S:g} s: "
                "supply, valve or a large leak"
            )
        elif leak[k] > threshold_kpa_min:
            result.problems.append(
                f"channel {k} leaks {leak[k]:.1f} kPa/min (threshold {threshold_kpa_min:g})"
            )
    result.passed = not result.problems
    worst = int(np.argmax(leak))
    result.summary = f"worst channel {worst}: {leak[worst]:.2f} kPa/min over {seconds:g} s"
    return result
