"""Step response per channel under the bang-bang controller, and a suggested deadband."""

from __future__ import annotations

import numpy as np

from tailctl.checks.bench import Bench, run_pressure, sample
from tailctl.checks.report import CheckResult
from tailctl.config import N_CHANNELS
from tailctl.control.metrics import overshoot, rise_time
from tailctl.control.valves import ValveController

LOW_KPA, HIGH_KPA = 70.0, 140.0
STEP_S = 3.0
MAX_T90_S = 2.5
MAX_OVERSHOOT_KPA = 10.0


def _step(bench: Bench, hw, k: int, start: float, target: float) -> dict[str, float]:
    controller = ValveController(bench.cfg.control, bench.cfg.limits)
    setpoints = np.full(N_CHANNELS, np.nan)
    setpoints[k] = target
    trace = run_pressure(bench, hw, setpoints, STEP_S, controller)
    y = trace.kpa[:, k]
    t90 = rise_time(trace.t, y, 0.0)
    tail = trace.t >= STEP_S - 1.0
    return {
        "t90_s": round(t90, 3),
        "overshoot_kpa": round(overshoot(y, start, target), 2),
        "final_kpa": round(float(y[tail].mean()), 2),
        "switches": int(controller.switches[k]),
        "late_switches": int(np.count_nonzero(np.diff(trace.states[tail, k]))),
    }


def run(bench: Bench, channels: list[int] | None = None) -> CheckResult:
    cfg = bench.cfg
    result = CheckResult("step", passed=True, summary="")
    channels = list(range(N_CHANNELS)) if channels is None else channels
    steps: dict[str, dict[str, float]] = {}
    with bench.open() as hw:
        noise = sample(bench, hw, 0.5).kpa.std(axis=0)
        for k in channels:
            low = np.full(N_CHANNELS, np.nan)
            low[k] = LOW_KPA
            run_pressure(bench, hw, low, STEP_S, until_settled=True)
            steps[f"{k}_up"] = _step(bench, hw, k, LOW_KPA, HIGH_KPA)
            steps[f"{k}_down"] = _step(bench, hw, k, HIGH_KPA, LOW_KPA)
        run_pressure(
            bench, hw, np.full(N_CHANNELS, cfg.sensors.ambient_kpa), STEP_S, until_settled=True
        )
    for name, s in steps.items():
        if not s["t90_s"] <= MAX_T90_S:
            result.problems.append(f"channel {name}: 90 % took {s['t90_s']} s (max {MAX_T90_S})")
        if s["overshoot_kpa"] > MAX_OVERSHOOT_KPA:
            result.problems.append(
                f"channel {name}: overshoot {s['overshoot_kpa']} kPa (max {MAX_OVERSHOOT_KPA:g})"
            )
    # A band narrower than ~4σ of the sensor noise chatters; one much wider than the
    # overshoot wastes accuracy. Suggest the wider of the two, never below the noise floor.
    overshoots = [s["overshoot_kpa"] for s in steps.values()]
    suggested = max(4.0 * float(np.max(noise)), 0.5 * float(np.median(overshoots)), 0.5)
    chatter = sum(s["late_switches"] for s in steps.values())
    result.figures.update(
        steps=steps,
        noise_kpa=round(float(np.max(noise)), 3),
        deadband_kpa=cfg.control.deadband_kpa,
        suggested_deadband_kpa=round(suggested, 1),
        late_switches=chatter,
    )
    result.notes.append(
        f"control.deadband_kpa is {cfg.control.deadband_kpa:g}; suggested {suggested:.1f} "
        f"(noise {np.max(noise):.2f} kPa, median overshoot {np.median(overshoots):.1f} kPa, "
        f"{chatter} valve switches in the last second of the holds)"
    )
    result.passed = not result.problems
    t90 = [s["t90_s"] for s in steps.values()]
    result.summary = f"{len(steps)} steps, t90 {min(t90):.2f}–{max(t90):.2f} s"
    return result
