"""The twin as a bench: lock-step time, seeded faults, and an emulated tip IMU."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from tailctl.checks.bench import SIM_FAULTS, Bench, replace_pins, swap_pairs
from tailctl.config import Config, ConfigError, with_backend
from tailctl.hal.imu import WitMotionIMU
from tailctl.hal.mock import MockSerialIMU
from tailctl.hal.rig import mock_bus_set, mock_buses
from tailctl.sim import TailTwin, TwinParams


def _pair(value: str, fault: str) -> tuple[int, int]:
    try:
        a, b = (int(v) for v in value.split(","))
    except ValueError:
        raise ConfigError("--sim-fault", f"{fault!r}: expected two channels, e.g. 3,5") from None
    if not (0 <= a < 10 and 0 <= b < 10 and a != b):
        raise ConfigError("--sim-fault", f"{fault!r}: channels must differ, in 0..9")
    return a, b


class TwinBench(Bench):
    sim = True

    def __init__(self, cfg: Config, faults: Sequence[str], seed: int) -> None:
        buses = mock_buses(cfg, seed=seed)
        self.imu_silent = False
        twin_cfg, params = cfg, TwinParams()
        for fault in faults:
            kind, _, value = fault.partition(":")
            if kind == "swap-sensors":
                sensors = swap_pairs(twin_cfg.sensors.map, [_pair(value, fault)])
                twin_cfg = dataclasses.replace(
                    twin_cfg, sensors=dataclasses.replace(twin_cfg.sensors, map=sensors)
                )
            elif kind == "swap-valves":
                twin_cfg = replace_pins(twin_cfg, [_pair(value, fault)])
            elif kind == "leak":
                leaks = list(params.leak_factor)
                leaks[int(value)] = 50.0
                params = dataclasses.replace(params, leak_factor=tuple(leaks))
            elif kind == "no-expander":
                buses.i2c.detach(int(value, 0))
            elif kind == "no-adc":
                buses.spi[int(value)].chip = None
            elif kind == "no-imu":
                self.imu_silent = True
            else:
                known = ", ".join(SIM_FAULTS)
                raise ConfigError("--sim-fault", f"unknown fault {fault!r} (known: {known})")
        self.twin = TailTwin(twin_cfg, buses, params=params, seed=seed)
        self.buses = buses
        super().__init__(cfg, mock_bus_set(buses))

    def now(self) -> float:
        return self.twin.time

    def advance(self, seconds: float) -> None:
        self.twin.step(seconds)

    def tip_attitude(self) -> tuple[float, float, float]:
        """Roll, pitch, yaw (deg) of the distal plate: the hinge angles summed per axis."""
        q = self.twin.joint_angles
        return 0.0, float(np.degrees(q[0::2].sum())), float(np.degrees(q[1::2].sum()))

    def imu(self) -> WitMotionIMU:
        port = MockSerialIMU(self.tip_attitude, self.cfg.imu.rate_hz, clock=lambda: self.twin.time)
        port.silent = self.imu_silent
        return WitMotionIMU(port)


def sim_bench(cfg: Config, faults: Sequence[str] = (), seed: int = 0) -> Bench:
    """The twin behind the mock buses, with optional seeded faults (see `SIM_FAULTS`)."""
    return TwinBench(with_backend(cfg, "mock"), faults, seed)
