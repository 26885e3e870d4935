"""Where a check runs: the real rig, or the twin behind the mock buses in lock-step.

Both give the same `Hardware` (the real drivers); they differ only in how time passes (sleep
to absolute deadlines, or step the twin) and where the tip IMU comes from.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from tailctl.config import Config
from tailctl.control.valves import ValveController
from tailctl.hal.imu import WitMotionIMU, open_serial_imu
from tailctl.hal.rig import BusSet, Hardware, open_on, real_bus_set
from tailctl.hal.valves import guard_states


class CheckAbort(RuntimeError):
    """A reading that makes going on unsafe (sensor fault, limit); valves are already off."""


class Bench:
    """The rig a check drives. ``advance`` is the only way time passes."""

    sim = False

    def __init__(self, cfg: Config, bus_set: BusSet) -> None:
        self.cfg = cfg
        self.bus_set = bus_set
        self.period = 1.0 / cfg.control.rate_hz
        self._deadline = time.monotonic()

    def open(self) -> Hardware:
        return open_on(self.cfg, self.bus_set)

    def now(self) -> float:
        return time.monotonic()

    def advance(self, seconds: float) -> None:
        """Sleep to the next absolute deadline; after a stall, start again from now."""
        self._deadline += seconds
        now = time.monotonic()
        if self._deadline > now:
            time.sleep(self._deadline - now)
        else:
            self._deadline = now

    def imu(self) -> WitMotionIMU:
        return open_serial_imu(self.cfg.imu.device, self.cfg.imu.baudrate)

    def close(self) -> None:
        """Nothing to release here: the Hardware a check opens owns the buses."""


def real_bench(cfg: Config) -> Bench:
    return Bench(cfg, real_bus_set(cfg))


@dataclass(frozen=True)
class Trace:
    t: np.ndarray  # s
    kpa: np.ndarray  # [n, 10]
    states: np.ndarray  # [n, 10] ValveState values


def run_pressure(
    bench: Bench,
    hw: Hardware,
    setpoints: np.ndarray | Callable[[float], np.ndarray],
    seconds: float,
    controller: ValveController | None = None,
    until_settled: bool = False,
    observe: Callable[[float], None] | None = None,
) -> Trace:
    """Hold set-points (NaN: leave that channel shut) under the daemon's bang-bang controller.

    Any sensor fault or reading beyond the limits shuts every valve and raises `CheckAbort`.
    With ``until_settled`` it returns as soon as every set channel is inside the deadband;
    ``observe(t)`` is called once a tick, after the valve write (to read other instruments).
    """
    cfg = bench.cfg
    controller = controller or ValveController(cfg.control, cfg.limits)
    start = bench.now()
    ts: list[float] = []
    pressures: list[np.ndarray] = []
    decided: list[list[int]] = []
    while True:
        now = bench.now()
        if now - start >= seconds:
            break
        reading = hw.read()
        target = setpoints(now - start) if callable(setpoints) else setpoints
        over = reading.kpa > cfg.limits.max_kpa
        if reading.faults or over.any():
            hw.valves.all_off()
            why = (
                reading.faults[0]
                if reading.faults
                else (f"channel {int(np.argmax(over))} above {cfg.limits.max_kpa:g} kPa")
            )
            raise CheckAbort(why)
        states = guard_states(controller.decide(now, reading.kpa, target), reading.kpa, cfg.limits)
        hw.valves.write(states)
        ts.append(now - start)
        pressures.append(reading.kpa)
        decided.append([int(s) for s in states])
        if observe is not None:
            observe(now - start)
        if until_settled:
            active = ~np.isnan(target)
            if np.all(np.abs(reading.kpa - target)[active] <= cfg.control.deadband_kpa):
                break
        bench.advance(bench.period)
    hw.valves.all_off()
    return Trace(
        np.array(ts), np.array(pressures).reshape(-1, 10), np.array(decided).reshape(-1, 10)
    )


def sample(bench: Bench, hw: Hardware, seconds: float, rate_hz: float | None = None) -> Trace:
    """Read the sensors with every valve shut."""
    hw.valves.all_off()
    nan = np.full(10, np.nan)
    period = 1.0 / (rate_hz or bench.cfg.control.rate_hz)
    start = bench.now()
    ts, pressures = [], []
    while bench.now() - start < seconds:
        ts.append(bench.now() - start)
        pressures.append(hw.read().kpa)
        bench.advance(period)
    return Trace(np.array(ts), np.array(pressures).reshape(-1, 10), np.zeros((len(ts), 10)) * nan)


def swap_pairs(items: Sequence, pairs: Sequence[tuple[int, int]]) -> tuple:
    out = list(items)
    for a, b in pairs:
        out[a], out[b] = out[b], out[a]
    return tuple(out)


SIM_FAULTS = {
    "swap-sensors:A,B": "the sensor lines of channels A and B are swapped",
    "swap-valves:A,B": "the inflate-valve wires of channels A and B are swapped",
    "leak:K": "chamber K leaks (50× the normal leak)",
    "no-expander:ADDR": "the expander at ADDR (e.g. 0x21) is missing",
    "no-adc:N": "AD7606 number N does not answer on SPI",
    "no-imu": "the tip IMU sends nothing",
}


def replace_pins(cfg: Config, pairs: Sequence[tuple[int, int]]) -> Config:
    """The config with the inflate pins of each channel pair exchanged (a wiring fault)."""
    pins = list(cfg.valves.map)
    for a, b in pairs:
        pins[a], pins[b] = (
            dataclasses.replace(pins[a], inflate=pins[b].inflate),
            dataclasses.replace(pins[b], inflate=pins[a].inflate),
        )
    return dataclasses.replace(cfg, valves=dataclasses.replace(cfg.valves, map=tuple(pins)))
