"""The torso the twin's tail rides on (paper §V.A, Fig. 10(a)): a quadruped that stands still
and yaws and pitches its torso about its centre of mass.

The tail model stays in its own base frame (MuJoCo's world is the tail-base frame: root at
the origin, tail along −X, Z up) and the torso's motion reaches it the two ways that matter:
gravity, which acts in the world frame, is turned into the base frame every physics burst
(so pitch changes the sag and the bent tail's load), and the tip is carried to the world
through the mounting geometry of `mount` (COM → root → tip)::

    Q_world = R1 · (t1 + M p) − t1,  then M again

with ``p`` the tip in the tail-base frame, ``t1 = mount.com_to_root_mm``, ``R1`` the torso's
rotation (`tailctl.control.torso.rotation`) and ``M`` the Y flip of ``mount.mirror_y``. The
world frame is the tail-base frame of the robot standing at rest, so at rest both frames
agree and ``q0`` of the paper is the target (0, 0).

The torso's own angular velocity and acceleration are left out (a kinematic base, as a
MuJoCo mocap body would be): at the paper's 2.6 °/s they are below 0.1 % of g, and at
20.8 °/s the tangential acceleration 0.5 m from the COM is ≈ 0.7 m/s² against a tail whose
whole gravity sag is 3 mm.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from tailctl.config import MountConfig
from tailctl.control.torso import rotation

#: Twin seconds → (yaw, pitch) degrees of the torso.
TorsoMotion = Callable[[float], tuple[float, float]]
GRAVITY = np.array([0.0, 0.0, -9.81])


def still(yaw_deg: float = 0.0, pitch_deg: float = 0.0) -> TorsoMotion:
    """A torso held at one pose (the base-angle study: a tail mounted at a pitch)."""
    return lambda _t: (yaw_deg, pitch_deg)


def sway(
    motion: str,
    amplitude_deg: float,
    rate_deg_s: float,
    cycles: int,
    start_s: float = 0.0,
) -> TorsoMotion:
    """The paper's §V.C torso motion: ``cycles`` sinusoids of ±``amplitude_deg`` in yaw, in
    pitch or in both together (in phase), at mean angular speed ``rate_deg_s`` (one cycle
    sweeps 4 × amplitude), at rest before ``start_s`` and after the last cycle."""
    if motion not in MOTIONS:
        raise ValueError(f"motion {motion!r}: expected one of {', '.join(MOTIONS)}")
    period = 4.0 * amplitude_deg / rate_deg_s
    end = start_s + cycles * period

    def pose(t: float) -> tuple[float, float]:
        if not start_s < t < end:
            return (0.0, 0.0)
        a = amplitude_deg * math.sin(2.0 * math.pi * (t - start_s) / period)
        return (a if motion != "pitch" else 0.0, a if motion != "yaw" else 0.0)

    return pose


MOTIONS = ("yaw", "pitch", "both")


@dataclass(frozen=True)
class MovingBase:
    """The mounting geometry and the torso's trajectory, in the twin's clock."""

    mount: MountConfig
    motion: TorsoMotion

    @property
    def _flip(self) -> np.ndarray:
        return np.array([1.0, -1.0 if self.mount.mirror_y else 1.0, 1.0])

    def rotation(self, t: float) -> np.ndarray:
        yaw, pitch = self.motion(t)
        return rotation(np.array([yaw]), np.array([pitch]))[0]

    def gravity(self, t: float) -> np.ndarray:
        """World gravity in the tail-base frame at ``t`` (m/s²)."""
        return self._flip * (self.rotation(t).T @ GRAVITY)

    def world_mm(self, t: float, tip_base_mm: np.ndarray) -> np.ndarray:
        """A tail-base point (x, y, z) mm in the world frame at ``t``."""
        t1 = np.asarray(self.mount.com_to_root_mm, dtype=float)
        flip = self._flip
        return flip * (self.rotation(t) @ (t1 + flip * tip_base_mm) - t1)
