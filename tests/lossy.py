"""A busy Wi-Fi link between a quadruped and its tail, as a loss pattern over datagrams.

Shared by the lossy-link test (lock-step) and the soak benchmark (wall clock): once every
``every`` datagrams a burst of ``burst`` consecutive ones is lost at a random phase, and on
top of that each datagram is lost with probability ``rate``.
"""

from __future__ import annotations

import numpy as np


class LossyLink:
    def __init__(self, seed: int = 0, burst: int = 4, every: int = 50, rate: float = 0.05) -> None:
        self.rng = np.random.default_rng(seed)
        self.burst, self.every, self.rate = burst, every, rate
        self._window = -1
        self._burst_at = 0
        self.lost_count = 0

    def lost(self, i: int) -> bool:
        """Whether datagram ``i`` (0, 1, 2, … in sending order) is lost."""
        window, phase = divmod(i, self.every)
        if window != self._window:
            self._window = window
            self._burst_at = int(self.rng.integers(0, self.every - self.burst + 1))
        lost = self._burst_at <= phase < self._burst_at + self.burst
        lost = bool(self.rng.random() < self.rate) or lost
        self.lost_count += lost
        return lost
