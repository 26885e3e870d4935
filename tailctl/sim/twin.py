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
from functools import partial

import mujoco
import numpy as np

from tailctl.config import Config
from tailctl.hal.rig import MockBuses
from tailctl.hal.valves import valve_openings
from tailctl.sim.base import TILT_PERIOD_S, MovingBase
from tailctl.sim.mocap import MocapCallback, MocapStream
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


class TailTwin:
    """The digital twin of the soft tail behind ``buses`` (see `tailctl.sim` for the API)."""

    def __init__(
        self,
        cfg: Config,
        buses: MockBuses,
        params: TwinParams | None = None,
        seed: int = 0,
        base: MovingBase | None = None,
    ) -> None:
        self.cfg = cfg
        self.base = base
        self._tilted_at = -math.inf
        self.buses = buses
        self.params = params or TwinParams()
        self.mech = TailMechanics.build(self.params)
        self.dt = self.mech.model.opt.timestep
        self.layout = StateLayout(len(self.params.hysteresis_thresholds_kpa))
        self._x = initial_state(self.params)
        self._scalars, self._elements, self._leak = kernel_parameters(self.params)
        self._plumbing = np.asarray(self.params.plumbing, dtype=np.int64)
        self._command = np.zeros(2 * N_CHANNELS)
        self._steps = 0
        self._requested = 0.0
        rng = np.random.default_rng(np.random.SeedSequence(seed))
        p = self.params
        self.mocap = MocapStream(p.mocap_rate_hz, p.mocap_noise_mm, p.mocap_latency_s, rng)
        self._inflate_chip = buses.expanders[cfg.valves.inflate_address]
        self._deflate_chip = buses.expanders[cfg.valves.deflate_address]
        self._tilt()
        self._publish_sensors()

    # ------------------------------------------------------------------ what others read

    @property
    def time(self) -> float:
        """Twin time in seconds (a whole number of physics steps)."""
        return self._steps * self.dt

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

    def on_mocap(self, callback: MocapCallback, frame: str = "base") -> None:
        """Call ``callback(t_capture, y_mm, z_mm)`` for every mocap frame as it is delivered,
        in the tail-base frame or (on a moving base) in the world frame."""
        if frame not in ("base", "world") or (frame == "world" and self.base is None):
            raise ValueError(f"mocap frame {frame!r}: base, or world on a moving base")
        (self.mocap.listeners if frame == "base" else self.mocap.world_listeners).append(callback)

    def _world_yz(self, tip_mm: np.ndarray) -> np.ndarray:
        assert self.base is not None
        return self.base.world_mm(self.time, tip_mm)[1:]

    def _tilt(self) -> None:
        """Gravity in the tail-base frame for the torso's pose now (every `TILT_PERIOD_S`)."""
        if self.base is not None and not self.time - self._tilted_at < TILT_PERIOD_S:
            self.mech.model.opt.gravity[:] = self.base.gravity(self.time)
            self._tilted_at = self.time

    # ------------------------------------------------------------------ stepping

    def read_valves(self) -> None:
        """Take the valve commands from the expanders' pin levels (what the coils see)."""
        inflate, deflate = valve_openings(
            self.cfg.valves, self._inflate_chip.pin_levels(), self._deflate_chip.pin_levels()
        )
        self._command[:N_CHANNELS] = inflate
        self._command[N_CHANNELS:] = deflate

    def step(self, seconds: float) -> None:
        """Advance the twin by ``seconds`` (rounded to whole steps, the remainder carried)."""
        if not seconds >= 0.0 or not math.isfinite(seconds):
            raise ValueError(f"step needs a finite non-negative duration, got {seconds!r}")
        self.read_valves()
        self._requested += seconds
        end = math.floor(self._requested / self.dt + 1e-6)
        model, data = self.mech.model, self.mech.data
        qpos, qvel, ctrl = data.qpos, data.qvel, data.ctrl
        site_xpos = data.site_xpos
        tip = self.mech.tip_site
        args = (self._x, self._command, self._scalars, self._elements, self._leak)
        plumbing, coef, dt = self._plumbing, self.mech.coef, self.dt
        base = self.base
        while self._steps < end:  # bursts up to the next mocap event
            self._tilt()
            due = math.ceil(self.mocap.next_event() / dt - 1e-6)
            burst = max(1, min(end, due) - self._steps)
            for _ in range(burst):
                coupled_step(*args, plumbing, coef, qpos, qvel, ctrl, dt)
                mujoco.mj_step(model, data)
            self._steps += burst
            if self._steps >= due:
                mujoco.mj_kinematics(model, data)
                q = site_xpos[tip] * 1e3
                world = None if base is None else partial(self._world_yz, q)
                self.mocap.advance(self.time, q[1:], world)
        self._publish_sensors()

    def _publish_sensors(self) -> None:
        self.buses.set_sensor_kpa(self.cfg, self.pressures_kpa)

    # ------------------------------------------------------------------ state

    def state(self) -> TwinState:
        model, data = self.mech.model, self.mech.data
        physics = np.empty(mujoco.mj_stateSize(model, _STATE_SIG))
        mujoco.mj_getState(model, data, physics, _STATE_SIG)
        return TwinState(
            steps=self._steps,
            requested_s=self._requested,
            physics=physics,
            pneumatic=self._x.copy(),
            command=self._command.copy(),
            mocap=self.mocap.state(),
            adc_rng=tuple(adc.rng.bit_generator.state for adc in self.buses.adcs),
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
        self.mocap.restore(s.mocap)
        for adc, rng_state in zip(self.buses.adcs, s.adc_rng, strict=True):
            adc.rng.bit_generator.state = rng_state
        self._publish_sensors()
