"""A notch filter on a 2-vector, one sample a tick: what a ringing loop must not feed back.

Once the camera loop has rung (`tailctl.ppc.feedback`), the aims still carried the loop's
oscillation: on the continuum tails with the shipped models, 60–85 % of the tip's error was
above 1 Hz with the camera, none open loop. A notch there takes it out of the aims' correction
and passes a lap's own frequencies (0.2–0.5 Hz), late by 7–16° (the default notch): a cost on
a large correction, measured as smaller than the oscillation it removes (docs/results.md,
*A notch once the loop has rung*). A biquad (the audio cookbook's notch), in scalar
arithmetic: it runs on the tick.
"""

from __future__ import annotations

import math


class Notch:
    """``y = H(x)`` per axis, ``H`` a notch at ``hz`` of quality ``q``, sampled every
    ``period_s``; the first sample after `reset` starts it at rest on that sample."""

    def __init__(self, hz: float, q: float, period_s: float) -> None:
        w = 2.0 * math.pi * hz * period_s
        if not 0.0 < w < math.pi or q <= 0.0:
            raise ValueError(f"notch at {hz} Hz, q {q}: needs 0 < hz < {0.5 / period_s:g}, q > 0")
        alpha = math.sin(w) / (2.0 * q)
        a0 = 1.0 + alpha
        c = -2.0 * math.cos(w) / a0
        self._b = (1.0 / a0, c, 1.0 / a0)  # b0, b1, b2
        self._a = (c, (1.0 - alpha) / a0)  # a1, a2
        self.reset()

    def reset(self) -> None:
        """Start again, at rest on the next sample."""
        self._state: list[list[float]] | None = None  # per axis: x[n-1], x[n-2], y[n-1], y[n-2]

    def step(self, x0: float, x1: float) -> tuple[float, float]:
        """The next sample, filtered."""
        state = self._state
        if state is None:
            state = self._state = [[x0, x0, x0, x0], [x1, x1, x1, x1]]
        b0, b1, b2 = self._b
        a1, a2 = self._a
        out = []
        for x, s in ((x0, state[0]), (x1, state[1])):
            y = b0 * x + b1 * s[0] + b2 * s[1] - a1 * s[2] - a2 * s[3]
            s[1], s[0], s[3], s[2] = s[0], x, s[2], y
            out.append(y)
        return out[0], out[1]
