"""Valve click-through: each of the 20 valves in turn, heard by a person and seen by its sensor.

The pressure check catches what the ear cannot: a valve wired to another channel's pin, or
sensor lines swapped, shows up as the wrong sensor moving.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from tailctl.checks.bench import Bench, run_pressure, sample
from tailctl.checks.report import CheckResult
from tailctl.config import N_CHANNELS
from tailctl.hal.valves import ValveState

OPEN_S = 0.3
MIN_MOVE_KPA = 3.0
RESTORE_S = 2.0

Confirm = Callable[[str], bool]


def run(bench: Bench, confirm: Confirm | None = None) -> CheckResult:
    cfg = bench.cfg
    result = CheckResult("valves", passed=True, summary="")
    moved: dict[str, list[float]] = {}
    ambient = np.full(N_CHANNELS, cfg.sensors.ambient_kpa)
    with bench.open() as hw:
        run_pressure(bench, hw, ambient, RESTORE_S, until_settled=True)
        for k in range(N_CHANNELS):
            for state, sign in ((ValveState.INFLATE, 1.0), (ValveState.DEFLATE, -1.0)):
                role = state.name.lower()
                address = getattr(cfg.valves, f"{role}_address")
                pin = getattr(cfg.valves.map[k], role)
                label = f"channel {k} {role} valve (expander {address:#04x} pin {pin})"
                before = sample(bench, hw, 0.1).kpa.mean(axis=0)
                hw.valves.set_channel(k, state)
                bench.advance(OPEN_S)
                hw.valves.all_off()
                after = sample(bench, hw, 0.1).kpa.mean(axis=0)
                delta = after - before
                moved[f"{k}_{role}"] = [round(float(d), 1) for d in delta]
                if confirm is not None and not confirm(f"{label}: did you hear it click?"):
                    result.problems.append(f"{label}: not heard")
                biggest = int(np.argmax(sign * delta))
                problems = len(result.problems)
                if biggest != k and sign * delta[biggest] >= MIN_MOVE_KPA:
                    result.problems.append(
                        f"{label} moved sensor {biggest} ({delta[biggest]:+.1f} kPa) instead of "
                        f"sensor {k} ({delta[k]:+.1f} kPa): swapped wiring or tubes between "
                        f"channels {k} and {biggest}"
                    )
                elif sign * delta[k] < MIN_MOVE_KPA:
                    result.problems.append(
                        f"{label}: sensor {k} moved only {delta[k]:+.1f} kPa "
                        f"(expected {sign * MIN_MOVE_KPA:+.0f} or more): valve, tube or supply"
                    )
                if len(result.problems) == problems:
                    restore = np.full(N_CHANNELS, np.nan)
                    restore[k] = ambient[k]
                    run_pressure(bench, hw, restore, RESTORE_S, until_settled=True)
                else:
                    # The sensor can't be trusted to steer this channel back: undo open-loop.
                    opposite = ValveState.DEFLATE if sign > 0 else ValveState.INFLATE
                    hw.valves.set_channel(k, opposite)
                    bench.advance(OPEN_S)
                    hw.valves.all_off()
    result.figures["delta_kpa"] = moved
    result.passed = not result.problems
    result.summary = f"{2 * N_CHANNELS} valves clicked, {len(result.problems)} problem(s)"
    return result
