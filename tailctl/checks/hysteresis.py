"""Hysteresis check (paper §IV.E): reciprocating pressure sweeps, tip motion from the IMU.

Each sweep bends the whole tail towards one direction and back, three times, slowly; the
tip IMU's bend angle gives the end-point displacement along the constant-curvature arc, and
the hysteresis rate is the widest gap between the loading and unloading branches of
displacement against the *measured* drive pressure, over the displacement range
(`tailctl.control.metrics.hysteresis_rate`) — so valve lag does not count as hysteresis.
"""

from __future__ import annotations

import math

import numpy as np

from tailctl.checks.bench import Bench, run_pressure
from tailctl.checks.report import CheckResult
from tailctl.config import N_CHANNELS
from tailctl.control.metrics import hysteresis_rate
from tailctl.hal.imu import arc_tip_displacement_mm

TAIL_LENGTH_MM = 240.0
AMPLITUDE_KPA = 25.0
CYCLE_S = 8.0
CYCLES = 3
MIN_RANGE_MM = 10.0
MIN_SAMPLE_FRACTION = 0.9
# Chamber j of each segment sits at 72°·j from +Y towards +Z (channels 5·s + j).
CHAMBER_ANGLES = np.radians(72.0 * (np.arange(N_CHANNELS) % 5))
DIRECTIONS = {"horizontal": (0.0, 2), "vertical": (math.pi / 2, 1)}  # (bend towards, IMU axis)


def triangle(t: float, period: float) -> float:
    """0 → 1 → 0 over one period."""
    phase = (t / period) % 1.0
    return 2.0 * phase if phase < 0.5 else 2.0 * (1.0 - phase)


def sweep_setpoints(u: float, direction_rad: float, ambient_kpa: float) -> np.ndarray:
    """Chambers facing away from ``direction`` inflate, those facing it deflate (by u)."""
    return ambient_kpa - u * AMPLITUDE_KPA * np.cos(CHAMBER_ANGLES - direction_rad)


def drive_fraction(kpa: np.ndarray, direction_rad: float, ambient_kpa: float) -> np.ndarray:
    """The sweep fraction u that the measured pressures [n, 10] realise (least squares)."""
    pattern = AMPLITUDE_KPA * np.cos(CHAMBER_ANGLES - direction_rad)
    return (ambient_kpa - kpa) @ pattern / float(pattern @ pattern)


def run(bench: Bench) -> CheckResult:
    cfg = bench.cfg
    result = CheckResult("hysteresis", passed=True, summary="")
    imu = bench.imu()
    ambient = cfg.sensors.ambient_kpa
    try:
        with bench.open() as hw:
            for name, (direction, axis) in DIRECTIONS.items():
                angle_log: list[float] = []
                received = [0]
                imu.poll()

                def observe(_t: float, angle_log=angle_log, received=received, axis=axis) -> None:
                    samples = imu.poll()
                    received[0] += len(samples)
                    latest = imu.latest
                    angle_log.append(
                        math.nan
                        if latest is None
                        else (latest.roll_deg, latest.pitch_deg, latest.yaw_deg)[axis]
                    )

                def setpoints(t: float, direction=direction) -> np.ndarray:
                    return sweep_setpoints(triangle(t, CYCLE_S), direction, ambient)

                trace = run_pressure(bench, hw, setpoints, CYCLES * CYCLE_S, observe=observe)
                run_pressure(bench, hw, np.full(N_CHANNELS, ambient), 3.0, until_settled=True)
                expected = CYCLES * CYCLE_S * cfg.imu.rate_hz
                angles = np.array(angle_log)
                seen = ~np.isnan(angles)
                disp = np.array([arc_tip_displacement_mm(a, TAIL_LENGTH_MM) for a in angles[seen]])
                u = drive_fraction(trace.kpa[seen], direction, ambient)
                span = float(disp.max() - disp.min()) if len(disp) else 0.0
                # Branches by the sweep command: the sign of a measured u's slope is noise.
                rising = (trace.t[seen] / CYCLE_S) % 1.0 < 0.5
                rate = hysteresis_rate(u, disp, rising) if len(disp) > 10 else float("nan")
                result.figures[name] = {
                    "hysteresis_pct": round(rate, 2),
                    "range_mm": round(span, 1),
                    "imu_samples": received[0],
                    "imu_expected": int(expected),
                }
                if received[0] < MIN_SAMPLE_FRACTION * expected:
                    result.problems.append(
                        f"{name}: IMU sent {received[0]} samples of {int(expected)} expected "
                        f"at {cfg.imu.rate_hz:g} Hz (port {cfg.imu.device}, baud rate?)"
                    )
                elif span < MIN_RANGE_MM:
                    result.problems.append(
                        f"{name}: the tip moved only {span:.1f} mm (expected ≥ {MIN_RANGE_MM:g}): "
                        "IMU mounting or the sweep did not reach the tail"
                    )
    finally:
        imu.close()
    result.figures["imu_bad_packets"] = imu.parser.bad_packets
    result.passed = not result.problems
    h, v = (result.figures[d]["hysteresis_pct"] for d in DIRECTIONS)
    result.summary = f"hysteresis rate {h:.1f} % horizontal, {v:.1f} % vertical (pressure sweep)"
    return result
