"""The torso the twin's tail rides on (paper §V.A, Fig. 10(a)): a quadruped that stands still
and yaws and pitches its torso about its centre of mass.

The tail model stays in its own base frame (MuJoCo's world is the tail-base frame: root at
the origin, tail along −X, Z up) and the torso's motion reaches it the two ways that matter:
gravity, which acts in the world frame, is turned into the base frame every `TILT_PERIOD_S`
(so pitch changes the sag and the bent tail's load), and the tip is carried to the world
through the mounting geometry of `mount` (COM → root → tip)::

    Q_world = R1 · (t1 + M p) − t1,  then M again

with ``p`` the tip in the tail-base frame, ``t1 = mount.com_to_root_mm``, ``R1`` the torso's
rotation (the matrix of `tailctl.control.torso.rotation`) and ``M`` the Y flip of
``mount.mirror_y``. The world frame is the tail-base frame of the robot standing at rest,
so at rest both frames agree and ``q0`` of the paper is the target (0, 0).

The torso's own angular velocity and acceleration are left out (a kinematic base, as a
MuJoCo mocap body would be): at the paper's 2.6 °/s they are below 0.1 % of g, and at
20.8 °/s the tangential acceleration 0.5 m from the COM is ≈ 0.7 m/s² against a tail whose
whole gravity sag is 3 mm.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from tailctl.config import MountConfig

#: Gravity is turned at most this often (twin seconds): at 32 °/s, the fastest torso of the
#: evaluation, its direction is then at most 0.3° stale.
TILT_PERIOD_S = 0.01

#: Twin seconds → (yaw, pitch) degrees of the torso.
TorsoMotion = Callable[[float], tuple[float, float]]
GRAVITY = np.array([0.0, 0.0, -9.81])
MOTIONS = ("yaw", "pitch", "both")


def still(yaw_deg: float = 0.0, pitch_deg: float = 0.0) -> TorsoMotion:
    """A torso held at one pose (the base-angle study: a tail mounted at a pitch)."""
    return lambda _t: (yaw_deg, pitch_deg)


@dataclass(frozen=True)
class Sway:
    """The paper's §V.C torso motion: ``cycles`` sinusoids of ±``amplitude_deg`` in yaw or in
    pitch, or in both as a circle (yaw ``A sin φ``, pitch ``−A cos φ``: the "circular
    movements" of Fig. 11(e)), at mean angular speed ``rate_deg_s`` per angle (one cycle
    sweeps 4 × amplitude). At rest before ``start_s`` and after `end_s`; the circle is entered
    and left by a quarter-period ramp of the pitch, so the torso never jumps."""

    motion: str
    amplitude_deg: float
    rate_deg_s: float
    cycles: int
    start_s: float = 0.0

    def __post_init__(self) -> None:
        if self.motion not in MOTIONS:
            raise ValueError(f"motion {self.motion!r}: expected one of {', '.join(MOTIONS)}")

    @cached_property
    def period_s(self) -> float:
        return 4.0 * self.amplitude_deg / self.rate_deg_s

    @cached_property
    def _ramp_s(self) -> float:
        return self.period_s / 4.0 if self.motion == "both" else 0.0

    @cached_property
    def cycles_s(self) -> tuple[float, float]:
        """When the cycles run (the scored part)."""
        begin = self.start_s + self._ramp_s
        return begin, begin + self.cycles * self.period_s

    @cached_property
    def end_s(self) -> float:
        return self.cycles_s[1] + self._ramp_s

    def __call__(self, t: float) -> tuple[float, float]:
        a = self.amplitude_deg
        begin, end = self.cycles_s
        if not self.start_s < t < self.end_s:
            return (0.0, 0.0)
        if t < begin or t > end:  # the circle's ramps in and out
            edge = (t - self.start_s) if t < begin else (self.end_s - t)
            return (0.0, -a * (1.0 - math.cos(math.pi * edge / self._ramp_s)) / 2.0)
        phase = 2.0 * math.pi * (t - begin) / self.period_s
        if self.motion == "both":
            return (a * math.sin(phase), -a * math.cos(phase))
        s = a * math.sin(phase)
        return (s, 0.0) if self.motion == "yaw" else (0.0, s)


@dataclass(frozen=True)
class MovingBase:
    """The mounting geometry and the torso's trajectory, in the twin's clock."""

    mount: MountConfig
    motion: TorsoMotion

    @cached_property
    def _flip(self) -> np.ndarray:
        return np.array([1.0, -1.0 if self.mount.mirror_y else 1.0, 1.0])

    @cached_property
    def _t1(self) -> np.ndarray:
        return np.asarray(self.mount.com_to_root_mm, dtype=float)

    def rotation(self, t: float) -> np.ndarray:
        """``R1 = Ry(pitch)·Rz(yaw)`` at ``t``, the matrix of `tailctl.control.torso.rotation`
        written out for one pose: it runs for every mocap frame, where the set-up of the
        batched form would cost a tenth of the twin's speed."""
        yaw, pitch = self.motion(t)
        y, p = math.radians(yaw), math.radians(pitch)
        cz, sz, cy, sy = math.cos(y), math.sin(y), math.cos(p), math.sin(p)
        return np.array([[cy * cz, -cy * sz, sy], [sz, cz, 0.0], [-sy * cz, sy * sz, cy]])

    def gravity(self, t: float) -> tuple[float, float, float]:
        """World gravity in the tail-base frame at ``t`` (m/s²): ``R1ᵀ g``, the last row of
        ``R1`` times −g, in scalars (it runs a hundred times a simulated second)."""
        yaw, pitch = self.motion(t)
        y, p = math.radians(yaw), math.radians(pitch)
        g, flip = -GRAVITY[2], -1.0 if self.mount.mirror_y else 1.0
        sp = math.sin(p)
        return (g * sp * math.cos(y), -flip * g * sp * math.sin(y), -g * math.cos(p))

    def world_mm(self, t: float, tip_base_mm: np.ndarray) -> np.ndarray:
        """A tail-base point (x, y, z) mm in the world frame at ``t``."""
        t1, flip = self._t1, self._flip
        return flip * (self.rotation(t) @ (t1 + flip * tip_base_mm) - t1)
