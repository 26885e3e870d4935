"""The plant's side of the mock buses, shared by every plant family (`tailctl.sim.plant`).

A plant takes its valve commands from the expanders' pin levels, as the coils see them, at
the start of every `step()`, runs its physics in bursts up to the next camera event, writes
the sensor volts to the mock ADCs at the end, and hands mocap frames to listeners in the
tail-base frame or, on a moving base, the world frame. `BusPlant` does all of that around a
family's physics, so the families differ only in what they simulate.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from functools import partial
from typing import TYPE_CHECKING, Any

import numpy as np

from tailctl.hal.valves import valve_openings
from tailctl.sim.base import TILT_PERIOD_S
from tailctl.sim.mocap import MocapStream
from tailctl.sim.params import N_CHANNELS

if TYPE_CHECKING:
    from tailctl.config import Config
    from tailctl.hal.rig import MockBuses
    from tailctl.sim.base import MovingBase
    from tailctl.sim.mocap import MocapCallback


def read_valve_command(cfg: Config, buses: MockBuses, command: np.ndarray) -> None:
    """Valve commands from the expanders' pin levels (what the coils see) into
    ``command``: inflate 0–9, deflate 10–19."""
    inflate, deflate = valve_openings(
        cfg.valves,
        buses.expanders[cfg.valves.inflate_address].pin_levels(),
        buses.expanders[cfg.valves.deflate_address].pin_levels(),
    )
    command[:N_CHANNELS] = inflate
    command[N_CHANNELS:] = deflate


def listen(mocap: MocapStream, callback: MocapCallback, frame: str, on_moving_base: bool) -> None:
    """Register a mocap listener in the tail-base frame, or the world frame on a moving base."""
    if frame not in ("base", "world") or (frame == "world" and not on_moving_base):
        raise ValueError(f"mocap frame {frame!r}: base, or world on a moving base")
    (mocap.listeners if frame == "base" else mocap.world_listeners).append(callback)


class BusPlant:
    """The buses, the clock and the camera around a plant family's physics.

    A family sets the attributes below in its ``__init__`` and provides `pressures_kpa`,
    `_tilt` (gravity for the torso's pose now) and a `step` that hands `_advance` its burst
    of physics steps and its tip.
    """

    cfg: Config
    buses: MockBuses
    base: MovingBase | None
    mocap: MocapStream
    dt: float
    _steps: int
    _requested: float
    _command: np.ndarray
    _tilted_at: float

    def _attach(
        self, cfg: Config, buses: MockBuses, base: MovingBase | None, seed: int, params: Any
    ) -> None:
        """The bus, clock and camera state at time 0 (``params`` carry the camera's figures)."""
        self.cfg = cfg
        self.buses = buses
        self.base = base
        self._tilted_at = -math.inf
        self._command = np.zeros(2 * N_CHANNELS)
        self._steps = 0
        self._requested = 0.0
        rng = np.random.default_rng(np.random.SeedSequence(seed))
        p = params
        self.mocap = MocapStream(p.mocap_rate_hz, p.mocap_noise_mm, p.mocap_latency_s, rng)

    @property
    def time(self) -> float:
        """Plant time in seconds (a whole number of physics steps)."""
        return self._steps * self.dt

    @property
    def pressures_kpa(self) -> np.ndarray:
        raise NotImplementedError

    def on_mocap(self, callback: MocapCallback, frame: str = "base") -> None:
        """Call ``callback(t_capture, y_mm, z_mm)`` for every mocap frame as it is delivered,
        in the tail-base frame or (on a moving base) in the world frame."""
        listen(self.mocap, callback, frame, self.base is not None)

    def read_valves(self) -> None:
        """Take the valve commands from the expanders' pin levels (what the coils see)."""
        read_valve_command(self.cfg, self.buses, self._command)

    def _tilt(self) -> None:
        raise NotImplementedError

    def _tilt_due(self) -> bool:
        """True (and the tilt stamped now) when gravity must be turned for a moving base."""
        if self.base is not None and not self.time - self._tilted_at < TILT_PERIOD_S:
            self._tilted_at = self.time
            return True
        return False

    def _world_yz(self, tip_mm: np.ndarray) -> np.ndarray:
        assert self.base is not None
        return self.base.world_mm(self.time, tip_mm)[1:]

    def _advance(
        self,
        seconds: float,
        burst: Callable[[int], None],
        tip_xyz_mm: Callable[[], np.ndarray],
    ) -> None:
        """Read the valves, run ``burst(n)`` up to each camera event (``tip_xyz_mm()`` is the
        tip it captures) until ``seconds`` more have passed, then publish the sensors."""
        if not seconds >= 0.0 or not math.isfinite(seconds):
            raise ValueError(f"step needs a finite non-negative duration, got {seconds!r}")
        self.read_valves()
        self._requested += seconds
        dt = self.dt
        end = math.floor(self._requested / dt + 1e-6)
        base = self.base
        while self._steps < end:  # bursts up to the next mocap event
            self._tilt()
            due = math.ceil(self.mocap.next_event() / dt - 1e-6)
            n = max(1, min(end, due) - self._steps)
            burst(n)
            self._steps += n
            if self._steps >= due:
                q = tip_xyz_mm()
                world = None if base is None else partial(self._world_yz, q)
                self.mocap.advance(self.time, q[1:], world)
        self._publish_sensors()

    def _publish_sensors(self) -> None:
        self.buses.set_sensor_kpa(self.cfg, self.pressures_kpa)

    def _bus_state(self) -> tuple[tuple, tuple[dict, ...]]:
        """The camera's and the ADCs' noise state, for a family's `state()`."""
        return self.mocap.state(), tuple(adc.rng.bit_generator.state for adc in self.buses.adcs)

    def _restore_bus(self, mocap: tuple, adc_rng: tuple[dict, ...]) -> None:
        self.mocap.restore(mocap)
        for adc, rng_state in zip(self.buses.adcs, adc_rng, strict=True):
            adc.rng.bit_generator.state = rng_state
        self._publish_sensors()
