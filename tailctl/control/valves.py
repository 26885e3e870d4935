"""Per-channel three-state bang-bang pressure control (paper §II.B) with deadband and dwell.

Above the set-point the deflate valve opens, below it the inflate valve opens, and within
``deadband_kpa`` both stay shut. A channel keeps its state for at least ``min_dwell_ms`` after
a change, which bounds valve chatter (each switch wears a valve and kicks the airflow). The
controller never emits "both open": its output is a `ValveState` per channel, and the driver
cannot represent anything else.
"""

from __future__ import annotations

import numpy as np

from tailctl.config import ControlConfig, LimitsConfig
from tailctl.hal.valves import ValveState

N_CHANNELS = 10
# Tick times are sums of a float period; a dwell of exactly one period must not miss by an ulp.
_DWELL_SLACK_S = 1e-6

HOLD, INFLATE, DEFLATE = int(ValveState.HOLD), int(ValveState.INFLATE), int(ValveState.DEFLATE)

# Valves that change between two states: HOLD↔INFLATE or HOLD↔DEFLATE toggle one valve,
# INFLATE↔DEFLATE toggle two.
_TOGGLES = np.array([[0, 1, 1], [1, 0, 2], [1, 2, 0]], dtype=np.int64)


def clamp_setpoints(setpoints: np.ndarray, limits: LimitsConfig) -> np.ndarray:
    """Set-points inside the hard limits; NaN (no set-point) stays NaN."""
    return np.clip(np.asarray(setpoints, dtype=float), limits.min_kpa, limits.max_kpa)


def bang_bang(kpa: np.ndarray, setpoints: np.ndarray, deadband_kpa: float) -> np.ndarray:
    """The state each channel asks for: INFLATE below the band, DEFLATE above, else HOLD.

    A NaN pressure or set-point gives HOLD: without both numbers nothing should move.
    """
    error = np.asarray(kpa, dtype=float) - np.asarray(setpoints, dtype=float)
    wanted = np.full(error.shape, HOLD, dtype=np.int64)
    with np.errstate(invalid="ignore"):
        wanted[error < -deadband_kpa] = INFLATE
        wanted[error > deadband_kpa] = DEFLATE
    return wanted


class ValveController:
    """Bang-bang decisions with minimum dwell, and the count of valve switches per channel."""

    def __init__(self, control: ControlConfig, limits: LimitsConfig) -> None:
        self.deadband_kpa = control.deadband_kpa
        self.min_dwell_s = control.min_dwell_ms / 1000.0
        self.limits = limits
        self.states = np.full(N_CHANNELS, HOLD, dtype=np.int64)
        self.changed_at = np.full(N_CHANNELS, -np.inf)
        self.switches = np.zeros(N_CHANNELS, dtype=np.int64)

    def decide(self, now: float, kpa: np.ndarray, setpoints: np.ndarray) -> list[ValveState]:
        """Next valve states; set-points are clamped into the limits first."""
        wanted = bang_bang(kpa, clamp_setpoints(setpoints, self.limits), self.deadband_kpa)
        settled = now - self.changed_at >= self.min_dwell_s - _DWELL_SLACK_S
        self._apply(now, np.where(settled, wanted, self.states))
        return self.current()

    def close_all(self, now: float) -> list[ValveState]:
        """Every valve shut, at once: safety does not wait for a dwell to run out."""
        self._apply(now, np.full(N_CHANNELS, HOLD, dtype=np.int64))
        return self.current()

    def _apply(self, now: float, states: np.ndarray) -> None:
        moved = states != self.states
        if moved.any():
            self.switches += _TOGGLES[self.states, states]
            self.changed_at[moved] = now
            self.states = states.astype(np.int64)

    def current(self) -> list[ValveState]:
        return [ValveState(int(s)) for s in self.states]
