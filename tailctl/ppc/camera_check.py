"""Which tip the feedback learns from while a camera runs: its frames, or the estimate it checks.

A camera sees the tip as it is, ringing included; the estimate from the measured pressures
sees what the chambers do, and a tail's lightly damped mode does not show in them. When the
models were trained on this tail, the estimate is right but for a slow offset, and learning
from the camera's frames feeds the tail's ringing back into the aims: with its commissioned
models, continuum tail 3 went 1.7 % from the estimate alone against 2.7 % from the camera at
85 mm/s (docs/results.md, *Camera or estimate*). So the difference camera − estimate is
watched, per frame:

- its part above ≈ 3 Hz (two stages of a high-pass, RMS over ≈ 1 s) is what the camera sees
  that the estimate does not: under 0.6 mm on the twin's tails, 1–3 mm on a ringing one;
- its part below ≈ 1 Hz, less the slow offset, is how far the estimate is from the tip over a
  path: at most 3 mm when the models fit the tail, 4–40 mm when they were trained on another.

While the first is loud and the second quiet, the feedback learns from the estimate plus the
camera's offset (followed at ≈ 1 Hz: the camera below that, the estimate above it); otherwise
from the frames. The choice is made again after every start: it takes 2 s of frames or more.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from tailctl.ppc.highpass import HighPass


@dataclass(frozen=True)
class CameraCheckTuning:
    """Thresholds measured on the twin's default and held-out tails, continuum tail 3 with its
    own models and four continuum tails with the shipped ones (docs/results.md)."""

    high_pass: float = 0.3  # the one-pole average the signal is less, per frame (≈ 3 Hz)
    power: float = 0.02  # the RMS's average per frame (≈ 1 s)
    fast: float = 0.1  # the camera's offset on the estimate, followed per frame (≈ 1 Hz)
    slow: float = 0.02  # … and the slow one it is compared with (≈ 0.2 Hz)
    drift: float = 0.01  # the average of their difference's power, per frame (≈ 2 s)
    settle_frames: int = 100  # frames before any choice: the filters start from the first
    ringing_on_mm: float = 1.0  # the camera sees this much more above 3 Hz: use the estimate …
    ringing_off_mm: float = 0.6  # … until it is under this
    estimate_off_mm: float = 3.5  # the estimate is this far from the tip below 1 Hz: frames


class CameraCheck:
    """The camera − estimate difference, frame by frame, and the choice it makes."""

    def __init__(self, tuning: CameraCheckTuning | None = None) -> None:
        self.tuning = tuning or CameraCheckTuning()
        self.reset()

    def reset(self) -> None:
        """A new start or a gap in the frames: the filters start again, the frames are used."""
        # The fast and the slow offset (y, z each), the two powers: plain floats, a handful of
        # products a frame.
        self._pass = HighPass(self.tuning.high_pass)
        self._s = [0.0] * 6
        self._frames = 0
        self._unseen = (1.0, 1.0)  # the share of each power's average not yet from frames
        self.use_estimate = False
        self.offset = (0.0, 0.0)

    def frame(self, dy: float, dz: float) -> None:
        """One frame's camera − estimate (mm), for the same tick."""
        t, s = self.tuning, self._s
        if self._frames == 0:  # the filters start from the first frame
            self._pass.start(dy, dz)
            s[:] = [dy, dz, dy, dz, 0.0, 0.0]
        self._frames += 1
        hy, hz = self._pass.step(dy, dz)
        s[4] += t.power * (hy * hy + hz * hz - s[4])
        s[0] += t.fast * (dy - s[0])
        s[1] += t.fast * (dz - s[1])
        s[2] += t.slow * (dy - s[2])
        s[3] += t.slow * (dz - s[3])
        gy, gz = s[0] - s[2], s[1] - s[3]
        s[5] += t.drift * (gy * gy + gz * gz - s[5])
        self.offset = (s[0], s[1])
        # Each power is an average started from zero: divided by the share that came from
        # frames, neither reads low over the first seconds.
        up, ud = self._unseen
        self._unseen = (up * (1.0 - t.power), ud * (1.0 - t.drift))
        if self._frames < t.settle_frames:
            return
        ringing, drift = self._rms()
        if drift > t.estimate_off_mm:
            self.use_estimate = False
        elif self.use_estimate:
            self.use_estimate = ringing >= t.ringing_off_mm
        else:
            self.use_estimate = ringing > t.ringing_on_mm

    def rms(self) -> tuple[float, float] | None:
        """What the camera sees above ≈ 3 Hz that the estimate does not, and the estimate's
        drift from the tip below ≈ 1 Hz (mm RMS); None before the first frame."""
        return self._rms() if self._frames else None

    def _rms(self) -> tuple[float, float]:
        up, ud = self._unseen
        return math.sqrt(self._s[4] / (1.0 - up)), math.sqrt(self._s[5] / (1.0 - ud))
