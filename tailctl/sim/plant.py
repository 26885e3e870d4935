"""A plant behind the mock buses: what the chain twin and the continuum tail both are.

`SimRig`, the wall-clock runner, the lock-step daemon, recording and evaluation drive a plant
only through `Plant`: it reads the valve expanders' pin levels, runs its physics, writes the
sensor volts to the mock ADCs and feeds a `MocapStream`. Which family a run gets follows
from its parameters (`TwinParams`: the MuJoCo chain; `ContinuumParams`: the continuum tail),
so a caller that passes parameters around needs no other switch. ``--plant chain|continuum``
on the verbs picks them with `nominal`, `seeded` and `per_set` below.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from tailctl.sim.continuum_params import ContinuumParams, continuum_tail, randomised_continuum
from tailctl.sim.params import Randomisation, TwinParams, randomised, seeded_tail

if TYPE_CHECKING:
    from tailctl.config import Config
    from tailctl.hal.rig import MockBuses
    from tailctl.sim.base import MovingBase
    from tailctl.sim.mocap import MocapCallback, MocapStream

PlantParams = TwinParams | ContinuumParams

PLANTS = ("chain", "continuum")


class Plant(Protocol):
    """A tail behind the buses, advanced in lock-step or by `WallClockRunner`."""

    params: Any  # TwinParams or ContinuumParams: both carry mocap_latency_s
    dt: float  # internal time step, s
    mocap: MocapStream

    @property
    def time(self) -> float: ...  # s, whole steps
    @property
    def pressures_kpa(self) -> np.ndarray: ...  # true kPa abs per air line
    @property
    def valve_open(self) -> tuple[np.ndarray, np.ndarray]: ...  # after dead times
    @property
    def tip_mm(self) -> np.ndarray: ...  # (y, z), tail-base frame
    @property
    def tip_world_mm(self) -> np.ndarray: ...  # (y, z), world frame on a moving base

    def on_mocap(self, callback: MocapCallback, frame: str = "base") -> None: ...
    def read_valves(self) -> None: ...
    def step(self, seconds: float) -> None: ...
    def state(self) -> Any: ...
    def restore(self, s: Any) -> None: ...


def make_plant(
    cfg: Config,
    buses: MockBuses,
    params: PlantParams | None = None,
    seed: int = 0,
    base: MovingBase | None = None,
) -> Plant:
    """The plant family ``params`` describe (the chain twin when None), attached to ``buses``."""
    if isinstance(params, ContinuumParams):
        from tailctl.sim.continuum import ContinuumTail

        return ContinuumTail(cfg, buses, params, seed=seed, base=base)
    from tailctl.sim.twin import TailTwin

    return TailTwin(cfg, buses, params=params, seed=seed, base=base)


def _check(plant: str) -> None:
    if plant not in PLANTS:
        raise ValueError(f"unknown plant {plant!r}: {' or '.join(PLANTS)}")


def nominal(plant: str) -> PlantParams:
    """The family's default tail (the chain: the tuned twin; the continuum: no mismatch)."""
    _check(plant)
    if plant == "chain":
        return TwinParams()
    return ContinuumParams()


def seeded(plant: str, seed: int) -> PlantParams:
    """The family's tail of ``seed``: what ``--plant PLANT --tail SEED`` runs."""
    _check(plant)
    if plant == "chain":
        return seeded_tail(seed)
    return continuum_tail(seed)


def per_set(plant: str, rng: np.random.Generator) -> PlantParams:
    """A fresh random tail of the family (domain randomisation, one per recorded set)."""
    _check(plant)
    if plant == "chain":
        return randomised(TwinParams(), rng, Randomisation())
    return randomised_continuum(rng)
