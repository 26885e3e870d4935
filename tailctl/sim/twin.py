"""`TailTwin`: mechanics + pneumatics + sensors + mocap, attached to a `MockBuses`.

Each physics step reads nothing from the buses: valve commands are taken from the expander
pin levels at the start of every `step()` call (a valve write lands between calls in
lock-step mode, and between short chunks under the wall-clock runner), and the sensor
volts are written to the mock ADCs at the end of it. The drivers above the buses cannot
tell the twin from a tail. On a `MovingBase` the torso turns gravity in the tail-base frame
and carries the tip to the world frame (`tip_world_mm`, world-frame mocap).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np

from tailctl.config import Config
from tailctl.hal.rig import MockBuses
from tailctl.sim.base import MovingBase
from tailctl.sim.bus_side import BusPlant
from tailctl.sim.model import TailMechanics
from tailctl.sim.params import N_CHANNELS, TwinParams
from tailctl.sim.pneumatics import (
    StateLayout,
    coupled_step,
    initial_state,
    kernel_parameters,
)

_STATE_SIG = mujoco.mjtState.mjSTATE_INTEGRATION


@dataclass(frozen=True)
class TwinState:
    """Everything needed to continue a lock-step run bit for bit from here."""

    steps: int
    requested_s: float
    physics: np.ndarray
    pneumatic: np.ndarray
    command: np.ndarray
    mocap: tuple
    adc_rng: tuple[dict, ...]
    tilted_at: float = -math.inf  # when gravity was last turned (moving base)


class TailTwin(BusPlant):
    """The digital twin of the soft tail behind ``buses`` (see `tailctl.sim` for the API)."""

    def __init__(
        self,
        cfg: Config,
        buses: MockBuses,
        params: TwinParams | None = None,
        seed: int = 0,
        base: MovingBase | None = None,
    ) -> None:
        self.params = params or TwinParams()
        self._attach(cfg, buses, base, seed, self.params)
        self.mech = TailMechanics.build(self.params)
        self.dt = self.mech.model.opt.timestep
        self.layout = StateLayout(len(self.params.hysteresis_thresholds_kpa))
        self._x = initial_state(self.params)
        self._scalars, self._elements, self._leak = kernel_parameters(self.params)
        self._plumbing = np.asarray(self.params.plumbing, dtype=np.int64)
        self._tilt()
        self._publish_sensors()

    # ------------------------------------------------------------------ what others read

    @property
    def pressures_kpa(self) -> np.ndarray:
        """True pressure (kPa abs) of air line k: valve pair k, sensor k, chamber plumbing[k]."""
        return self._x[self.layout.pressure] / 1e3

    @property
    def valve_open(self) -> tuple[np.ndarray, np.ndarray]:
        """Valves physically open after their dead time: (inflate[10], deflate[10])."""
        opened = self._x[self.layout.valve_open] > 0.5
        return opened[:N_CHANNELS], opened[N_CHANNELS:]

    @property
    def tip_mm(self) -> np.ndarray:
        """True tip Q (y, z) in mm, tail-base frame."""
        return self.mech.tip_m()[1:] * 1e3

    @property
    def joint_angles(self) -> np.ndarray:
        """Hinge angles (rad): joint i about Y at 2i, about Z at 2i + 1."""
        return self.mech.data.qpos.copy()

    @property
    def tip_world_mm(self) -> np.ndarray:
        """True tip Q (y, z) in mm, world frame (the tail-base frame without a moving base)."""
        if self.base is None:
            return self.tip_mm
        return self.base.world_mm(self.time, self.mech.tip_m() * 1e3)[1:]

    def _tilt(self) -> None:
        """Gravity in the tail-base frame for the torso's pose now (every `TILT_PERIOD_S`)."""
        if self.base is not None and self._tilt_due():
            self.mech.model.opt.gravity[:] = self.base.gravity(self.time)

    # ------------------------------------------------------------------ stepping

    def step(self, seconds: float) -> None:
        """Advance the twin by ``seconds`` (rounded to whole steps, the remainder carried)."""
        model, data = self.mech.model, self.mech.data
        qpos, qvel, ctrl = data.qpos, data.qvel, data.ctrl
        site_xpos = data.site_xpos
        tip = self.mech.tip_site
        args = (self._x, self._command, self._scalars, self._elements, self._leak)
        plumbing, coef, dt = self._plumbing, self.mech.coef, self.dt

        def burst(n: int) -> None:
            for _ in range(n):
                coupled_step(*args, plumbing, coef, qpos, qvel, ctrl, dt)
                mujoco.mj_step(model, data)

        def tip_xyz_mm() -> np.ndarray:
            mujoco.mj_kinematics(model, data)
            return site_xpos[tip] * 1e3

        self._advance(seconds, burst, tip_xyz_mm)

    # ------------------------------------------------------------------ state

    def state(self) -> TwinState:
        model, data = self.mech.model, self.mech.data
        physics = np.empty(mujoco.mj_stateSize(model, _STATE_SIG))
        mujoco.mj_getState(model, data, physics, _STATE_SIG)
        mocap, adc_rng = self._bus_state()
        return TwinState(
            steps=self._steps,
            requested_s=self._requested,
            physics=physics,
            pneumatic=self._x.copy(),
            command=self._command.copy(),
            mocap=mocap,
            adc_rng=adc_rng,
            tilted_at=self._tilted_at,
        )

    def restore(self, s: TwinState) -> None:
        model, data = self.mech.model, self.mech.data
        mujoco.mj_setState(model, data, s.physics, _STATE_SIG)
        self._steps = s.steps
        self._tilted_at = s.tilted_at
        if self.base is not None and math.isfinite(s.tilted_at):
            model.opt.gravity[:] = self.base.gravity(s.tilted_at)
        mujoco.mj_forward(model, data)
        self._requested = s.requested_s
        self._x[:] = s.pneumatic
        self._command[:] = s.command
        self._restore_bus(s.mocap, s.adc_rng)
