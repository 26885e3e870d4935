"""`SimRig`: the mock buses, the twin behind them and the real drivers in front, in one object.

What a test, the daemon's ``--sim`` mode or a data-generation run needs: the same `Hardware`
that the Pi opens, talking byte-accurately to emulated chips whose other side is the twin.
"""

from __future__ import annotations

from tailctl.config import Config, with_backend
from tailctl.hal.closing import Closing
from tailctl.hal.rig import Hardware, MockBuses, mock_buses, open_hardware
from tailctl.sim.base import MovingBase
from tailctl.sim.plant import Plant, PlantParams, make_plant


class SimRig(Closing):
    """``mock_buses(cfg)`` + a plant + ``open_hardware(cfg, mock=buses)`` (valves off).

    The plant is the chain twin (`TailTwin`) for `TwinParams` or none, the continuum tail
    (`ContinuumTail`) for `ContinuumParams`; ``twin`` names it either way."""

    def __init__(
        self,
        cfg: Config,
        params: PlantParams | None = None,
        seed: int = 0,
        base: MovingBase | None = None,
    ) -> None:
        self.cfg = with_backend(cfg, "mock")
        self.buses: MockBuses = mock_buses(self.cfg, seed=seed)
        self.twin: Plant = make_plant(self.cfg, self.buses, params, seed=seed, base=base)
        self.hardware: Hardware = open_hardware(self.cfg, mock=self.buses)

    def close(self) -> None:
        self.hardware.close()
