"""The 20 valves as 10 channels of inflate / deflate / hold, on two PCF8575 expanders.

A channel's state is one `ValveState`, so "inflate and deflate open at once" cannot even be
expressed. Writes close before they open, so no transition passes through that state either.
"""

from __future__ import annotations

from collections.abc import Sequence
from enum import IntEnum

import numpy as np

from tailctl.config import N_CHANNELS, LimitsConfig, ValvesConfig
from tailctl.hal.bus import HardwareError
from tailctl.hal.pcf8575 import PCF8575


class ValveState(IntEnum):
    HOLD = 0  # both valves shut: the chamber keeps its air
    INFLATE = 1  # supply valve open
    DEFLATE = 2  # vacuum valve open


ALL_HOLD: tuple[ValveState, ...] = (ValveState.HOLD,) * N_CHANNELS


def _mask(pins: Sequence[int]) -> int:
    word = 0
    for pin in pins:
        word |= 1 << pin
    return word


def open_word(cfg: ValvesConfig, role: str, open_channels: Sequence[bool]) -> int:
    """Pin levels (within the role's mask) that open exactly ``open_channels``."""
    energised = _mask(
        [getattr(p, role) for p, on in zip(cfg.map, open_channels, strict=True) if on]
    )
    mask = _mask([getattr(p, role) for p in cfg.map])
    return (mask & ~energised) if cfg.active_low else energised


def valve_openings(
    cfg: ValvesConfig, inflate_latch: int, deflate_latch: int
) -> tuple[np.ndarray, np.ndarray]:
    """Which valves the latched pin levels physically energise (inflate[10], deflate[10])."""

    def energised(latch: int, role: str) -> np.ndarray:
        levels = np.array([(latch >> getattr(p, role)) & 1 for p in cfg.map], dtype=bool)
        return ~levels if cfg.active_low else levels

    return energised(inflate_latch, "inflate"), energised(deflate_latch, "deflate")


def guard_states(
    states: Sequence[ValveState], kpa: np.ndarray, limits: LimitsConfig
) -> tuple[ValveState, ...]:
    """Never inflate at or above the upper limit, never deflate at or below the lower one."""
    out = []
    for state, p in zip(states, kpa, strict=True):
        if (state is ValveState.INFLATE and p >= limits.max_kpa) or (
            state is ValveState.DEFLATE and p <= limits.min_kpa
        ):
            state = ValveState.HOLD
        out.append(state)
    return tuple(out)


class ValveBank:
    """Drives the channel states onto the two expanders; `all_off()` first and last.

    20 valves need both expanders (16 pins each), so inflate and deflate are separate chips.
    """

    def __init__(self, inflate: PCF8575, deflate: PCF8575, cfg: ValvesConfig) -> None:
        if inflate is deflate:
            raise ValueError("inflate and deflate valves need two expanders")
        self.inflate = inflate
        self.deflate = deflate
        self.cfg = cfg
        self._inflate_mask = _mask([p.inflate for p in cfg.map])
        self._deflate_mask = _mask([p.deflate for p in cfg.map])
        self.states: tuple[ValveState, ...] = ALL_HOLD
        self.writes = 0

    @property
    def bits(self) -> int:
        """Bit k: inflate valve k open; bit 10 + k: deflate valve k open."""
        word = 0
        for k, state in enumerate(self.states):
            if state is ValveState.INFLATE:
                word |= 1 << k
            elif state is ValveState.DEFLATE:
                word |= 1 << (N_CHANNELS + k)
        return word

    def _apply(self, states: Sequence[ValveState]) -> None:
        inflating = [s is ValveState.INFLATE for s in states]
        deflating = [s is ValveState.DEFLATE for s in states]
        self.inflate.set_pins(self._inflate_mask, open_word(self.cfg, "inflate", inflating))
        self.deflate.set_pins(self._deflate_mask, open_word(self.cfg, "deflate", deflating))
        self.writes += 1

    def write(self, states: Sequence[ValveState], refresh: bool = False) -> None:
        """Set all 10 channels; channels that change direction are shut in between.

        With ``refresh`` an expander whose word did not change gets it again, so a dead
        expander shows within one write and a corrupted latch is restored.
        """
        if len(states) != N_CHANNELS:
            raise ValueError(f"expected {N_CHANNELS} channel states, got {len(states)}")
        target = tuple(ValveState(s) for s in states)
        before = (self.inflate.shadow, self.deflate.shadow)
        if target != self.states:
            self._transition(target)
        if refresh:
            for chip, word in zip((self.inflate, self.deflate), before, strict=True):
                if chip.shadow == word:
                    chip.write_word(word)

    def _transition(self, target: tuple[ValveState, ...]) -> None:
        reversing = [
            old is not ValveState.HOLD and new is not ValveState.HOLD and old is not new
            for old, new in zip(self.states, target, strict=True)
        ]
        if any(reversing):
            between = tuple(
                ValveState.HOLD if rev else new for rev, new in zip(reversing, target, strict=True)
            )
            # Between the two expander writes the closing one must land first.
            self._apply(between)
            self.states = between
        self._apply(target)
        self.states = target

    def set_channel(self, channel: int, state: ValveState) -> None:
        if not 0 <= channel < N_CHANNELS:
            raise ValueError(f"channel {channel} out of range 0..{N_CHANNELS - 1}")
        states = list(self.states)
        states[channel] = state
        self.write(states)

    def all_off(self) -> None:
        """Every valve shut, on both expanders, even if one of them fails."""
        self.states = ALL_HOLD
        first_error: HardwareError | None = None
        for chip, mask in ((self.inflate, self._inflate_mask), (self.deflate, self._deflate_mask)):
            levels = mask if self.cfg.active_low else 0
            try:
                chip.write_word((chip.shadow & ~mask) | levels)
            except HardwareError as exc:
                first_error = first_error or exc
        self.writes += 1
        if first_error is not None:
            raise first_error

    def open(self) -> None:
        self.all_off()

    def close(self) -> None:
        self.all_off()
