"""Valves must move their chamber: a stuck sensor or a blocked line shows as no response.

Modelled on Klipper's ``verify_heater`` (heating must heat): a quiet, steady reading at rest
is healthy, but a valve that has been open for ``safety.verify_ms`` must have changed its
channel's reading by ``safety.verify_kpa`` in its direction (inflate up, deflate down). If
not, the sensor no longer follows the chamber (stuck, disconnected from its line) or the
line is blocked, and the bang-bang controller, seeing no progress, would keep the valve
open for ever.

The check is only judged where the valve must move air fast: while the reading is at least
``safety.verify_headroom_kpa`` from the pressure the valve connects to (``supply_kpa`` for
inflate, ``vacuum_kpa`` for deflate), and while at most ``safety.verify_max_open`` valves
draw on that manifold. Closer to the source the flow tails off; with more valves open the
shared line cannot keep the manifold at its pressure (on the twin, with every channel
stepping at once, a deflating chamber can even rise by 17 kPa in a second as the others
vent into the vacuum manifold): a slow change is then physics, not a fault. Each open run
is judged in windows of ``verify_ms``: a window that made its ``verify_kpa`` starts the
next one from where it ended.

Owns no clock and does no I/O; the per-tick call works on preallocated arrays.
"""

from __future__ import annotations

import numpy as np

from tailctl.config import N_CHANNELS, SafetyConfig

_BITS = np.arange(2 * N_CHANNELS, dtype=np.int64)
_SIDE = (1 << N_CHANNELS) - 1  # the inflate bits (the deflate ones are shifted by 10)
_CHANNEL = _BITS % N_CHANNELS  # index i: valve i // 10 (0 inflate, 1 deflate) of channel i % 10


class ValveResponseCheck:
    """Per channel and valve: when its open window began and the reading then."""

    def __init__(self, safety: SafetyConfig) -> None:
        self.window_s = safety.verify_ms / 1000.0
        self.min_kpa = safety.verify_kpa
        self.max_open = safety.verify_max_open
        # Readings beyond these are too close to the source to judge (inflate, deflate).
        self._inflate_below = safety.supply_kpa - safety.verify_headroom_kpa
        self._deflate_above = safety.vacuum_kpa + safety.verify_headroom_kpa
        self._start_t = np.full(2 * N_CHANNELS, np.nan)  # NaN: no window open
        self._start_kpa = np.zeros(2 * N_CHANNELS)
        self._last_kpa = np.full(N_CHANNELS, np.nan)
        self._last_t = np.nan
        self._judged = np.zeros(2 * N_CHANNELS, dtype=bool)

    def check(self, now: float, kpa: np.ndarray, valves: int) -> tuple[str, ...]:
        """Judge this tick's readings against the valves open since the last tick.

        ``valves`` are the bits written last tick (bit k inflate k, bit 10 + k deflate k):
        what the chambers saw between the previous reading and this one.
        """
        judged = self._judged
        np.less(kpa, self._inflate_below, out=judged[:N_CHANNELS])
        np.greater(kpa, self._deflate_above, out=judged[N_CHANNELS:])
        judged &= (valves >> _BITS) & 1 == 1
        if (valves & _SIDE).bit_count() > self.max_open:
            judged[:N_CHANNELS] = False
        if (valves >> N_CHANNELS).bit_count() > self.max_open:
            judged[N_CHANNELS:] = False
        # A window opens on the first judged tick, from the reading before the valve opened.
        fresh = judged & np.isnan(self._start_t)
        if fresh.any() and not np.isnan(self._last_t):
            self._start_t[fresh] = self._last_t
            self._start_kpa[fresh] = self._last_kpa[_CHANNEL[fresh]]
        self._start_t[~judged] = np.nan
        self._last_kpa[:] = kpa
        self._last_t = now
        due = judged & (now - self._start_t >= self.window_s - 1e-9)
        if not due.any():
            return ()
        faults = []
        for i in np.flatnonzero(due):
            k, inflate = int(_CHANNEL[i]), i < N_CHANNELS
            start = self._start_kpa[i]
            change = kpa[k] - start
            if (change if inflate else -change) >= self.min_kpa:
                self._start_t[i], self._start_kpa[i] = now, kpa[k]
                continue
            valve, sign = ("inflate", "+") if inflate else ("deflate", "-")
            faults.append(
                f"channel {k} {valve} valve open {(now - self._start_t[i]) * 1000:.0f} ms but "
                f"sensor {k} changed {change:+.2f} kPa ({start:.1f} -> {kpa[k]:.1f} kPa, "
                f"needs {sign}{self.min_kpa:g}): sensor stuck or line blocked"
            )
        return tuple(faults)
