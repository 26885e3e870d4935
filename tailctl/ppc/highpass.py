"""What is left of a 2-vector above a few Hz: the signal less its one-pole average, twice.

Both of the feedback's listeners use it, the ringing detector (`tailctl.ppc.feedback`) on the
innovation and `tailctl.ppc.camera_check` on camera − estimate. Plain floats: it runs on the
tick.
"""

from __future__ import annotations


class HighPass:
    """Two stages of ``x − average(x)``, each average one-pole at ``a`` a sample; starting
    from zero averages unless `start` gives the first sample."""

    def __init__(self, a: float) -> None:
        self.a = a
        self._s = [0.0, 0.0, 0.0, 0.0]  # the two stages' averages, (y, z) each

    def start(self, y: float, z: float) -> None:
        """As if ``(y, z)`` had always been the signal: the output starts at zero."""
        self._s = [y, z, 0.0, 0.0]

    def step(self, y: float, z: float) -> tuple[float, float]:
        """The next sample, high-passed."""
        s, a = self._s, self.a
        s[0] += a * (y - s[0])
        s[1] += a * (z - s[1])
        hy, hz = y - s[0], z - s[1]
        s[2] += a * (hy - s[2])
        s[3] += a * (hz - s[3])
        return hy - s[2], hz - s[3]
