"""`ContinuumTail`: the continuum plant family behind the mock buses, a second twin.

Two constant-curvature segments (2 × 120 mm, 5 chambers each around a ring rotated by an
unknown angle per tail), second-order dynamics with light damping and gravity sag, Bouc–Wen
hysteresis between chamber pressure and moment, compliant chambers, per-valve dead times,
per-channel gain and flow mismatch, two leaking channels on some tails; the equations are in
`tailctl.sim.continuum_physics` and every default, with why, in
`tailctl.sim.continuum_params`. It was built unlike the MuJoCo chain the learners were
designed on (`tailctl.sim.twin`), to say what they do on a lab's tail.

It plugs in wherever the chain does (`tailctl.sim.plant.Plant`): valve commands from the
expanders' pin levels at the start of each `step()`, the sensor volts to the mock AD7606s at
its end, a `MocapStream` on its clock, `state()`/`restore()` bit for bit. Supply and vacuum
are the config's (``safety.supply_kpa`` / ``vacuum_kpa``), ideal sources with no shared
manifold. On a `MovingBase` gravity turns in the tail-base frame and the tip is carried to
the world frame as on the chain.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tailctl.config import Config
from tailctl.hal.rig import MockBuses
from tailctl.sim import continuum_physics as phys
from tailctl.sim.base import GRAVITY, MovingBase
from tailctl.sim.bus_side import BusPlant
from tailctl.sim.continuum_params import ContinuumParams
from tailctl.sim.params import N_CHANNELS


@dataclass(frozen=True)
class ContinuumState:
    """Everything needed to continue a lock-step run bit for bit from here."""

    steps: int
    requested_s: float
    x: np.ndarray
    command: np.ndarray
    gravity: np.ndarray
    mocap: tuple
    adc_rng: tuple[dict, ...]
    tilted_at: float


class ContinuumTail(BusPlant):
    """A continuum tail behind ``buses`` (the same API as `tailctl.sim.TailTwin`)."""

    def __init__(
        self,
        cfg: Config,
        buses: MockBuses,
        params: ContinuumParams | None = None,
        seed: int = 0,
        base: MovingBase | None = None,
    ) -> None:
        self.params = p = params or ContinuumParams()
        self._attach(cfg, buses, base, seed, p)
        self.dt = p.timestep_s
        self._arrays = phys.kernel_arrays(p, cfg.safety.supply_kpa, cfg.safety.vacuum_kpa)
        self._gravity = GRAVITY.copy()
        self._tilt()  # the torso's pose at time 0 on a moving base
        scalars, _, _, segments, discs = self._arrays
        self._x = np.zeros(phys.STATE_SIZE)
        self._x[phys.PRESSURE] = p.ambient_kpa * 1e3
        self._x[phys.ANGLES] = phys.gravity_rest(scalars, segments, discs, self._gravity)
        self._publish_sensors()

    # ------------------------------------------------------------------ what others read

    @property
    def pressures_kpa(self) -> np.ndarray:
        """True pressure (kPa abs) of channel k's chamber (valve pair k, sensor k)."""
        return self._x[phys.PRESSURE] / 1e3

    @property
    def valve_open(self) -> tuple[np.ndarray, np.ndarray]:
        """Valves physically open after their dead time: (inflate[10], deflate[10])."""
        opened = self._x[phys.VALVE_OPEN] > 0.5
        return opened[:N_CHANNELS], opened[N_CHANNELS:]

    @property
    def bending_angles(self) -> np.ndarray:
        """(θ_y, θ_z) of segment 1, then of segment 2 (rad)."""
        return self._x[phys.ANGLES].copy()

    def _tip_xyz_mm(self) -> np.ndarray:
        return phys.tip_position(self._x[phys.ANGLES], self.params.segment_length_m) * 1e3

    @property
    def tip_mm(self) -> np.ndarray:
        """True tip Q (y, z) in mm, tail-base frame."""
        return self._tip_xyz_mm()[1:]

    @property
    def tip_world_mm(self) -> np.ndarray:
        """True tip Q (y, z) in mm, world frame (the tail-base frame without a moving base)."""
        if self.base is None:
            return self.tip_mm
        return self.base.world_mm(self.time, self._tip_xyz_mm())[1:]

    def _tilt(self) -> None:
        """Gravity in the tail-base frame for the torso's pose now (every `TILT_PERIOD_S`)."""
        if self.base is not None and self._tilt_due():
            self._gravity[:] = self.base.gravity(self.time)

    # ------------------------------------------------------------------ stepping

    def step(self, seconds: float) -> None:
        """Advance by ``seconds`` (rounded to whole steps, the remainder carried)."""
        scalars, table, delays, segments, discs = self._arrays
        x, command, gravity, dt = self._x, self._command, self._gravity, self.dt

        def burst(n: int) -> None:
            phys.advance(x, command, scalars, table, delays, segments, discs, gravity, n, dt)

        self._advance(seconds, burst, self._tip_xyz_mm)

    # ------------------------------------------------------------------ state

    def state(self) -> ContinuumState:
        mocap, adc_rng = self._bus_state()
        return ContinuumState(
            steps=self._steps,
            requested_s=self._requested,
            x=self._x.copy(),
            command=self._command.copy(),
            gravity=self._gravity.copy(),
            mocap=mocap,
            adc_rng=adc_rng,
            tilted_at=self._tilted_at,
        )

    def restore(self, s: ContinuumState) -> None:
        self._steps = s.steps
        self._requested = s.requested_s
        self._x[:] = s.x
        self._command[:] = s.command
        self._gravity[:] = s.gravity
        self._tilted_at = s.tilted_at
        self._restore_bus(s.mocap, s.adc_rng)
