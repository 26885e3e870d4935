"""End-point compensation for torso motion (paper §V.A, §V.C): TORSO angles → tail targets.

The paper models the tail root as ``o2 = T1·R1·o1`` and the tip of the inactive (straight)
tail as ``q = T2·o2``, with ``o1`` the torso's centre of mass, ``R1 = Rx·Ry·Rz`` the torso's
rotation and ``T1``, ``T2`` the translations COM → root → tip, which ride on the torso. In
vectors, with ``t1 = mount.com_to_root_mm`` and ``t2 = mount.root_to_tip_mm`` in the torso
frame (X forward, Y left, Z up)::

    q  = o1 + R1 · (t1 + t2)       tip when the torso is rotated
    q0 = o1 + (t1 + t2)            tip in the initial standing pose
    q1 = q0 − q                    counter-movement that keeps Q at q0

``o1`` cancels (the robot stands; only its torso twists), so ``q1`` depends on yaw and pitch
alone. Its lateral and vertical components are the tail's (y, z) target; ``mount.mirror_y``
flips y for a tail whose base frame has Y pointing right. Angles follow the right-hand rule:
yaw about +Z (positive turns the nose left), pitch about +Y (positive tips the nose down),
roll is zero (TORSO carries yaw and pitch only). A target outside the workspace disc is
pulled radially onto its rim (the tail does what it can) and counted in ``clamped``.
"""

from __future__ import annotations

import numpy as np

from tailctl.config import MountConfig


def rotation(yaw_deg: np.ndarray, pitch_deg: np.ndarray, roll_deg: float = 0.0) -> np.ndarray:
    """``R1 = Rx(roll)·Ry(pitch)·Rz(yaw)`` for arrays of angles, shape (n, 3, 3)."""
    yaw, pitch = np.radians(np.atleast_1d(yaw_deg)), np.radians(np.atleast_1d(pitch_deg))
    n = yaw.size
    cz, sz, cy, sy = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch)
    rz = np.zeros((n, 3, 3))
    rz[:, 0, 0], rz[:, 0, 1], rz[:, 1, 0], rz[:, 1, 1], rz[:, 2, 2] = cz, -sz, sz, cz, 1.0
    ry = np.zeros((n, 3, 3))
    ry[:, 0, 0], ry[:, 0, 2], ry[:, 2, 0], ry[:, 2, 2], ry[:, 1, 1] = cy, sy, -sy, cy, 1.0
    c, s = np.cos(np.radians(roll_deg)), np.sin(np.radians(roll_deg))
    rx = np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])
    return rx @ ry @ rz


class TorsoCompensation:
    def __init__(self, mount: MountConfig, workspace_radius_mm: float) -> None:
        self._lever = np.asarray(mount.com_to_root_mm, float) + np.asarray(
            mount.root_to_tip_mm, float
        )
        self._y_sign = -1.0 if mount.mirror_y else 1.0
        self._radius = workspace_radius_mm
        self.clamped = 0

    def displacement(self, angles_deg: np.ndarray) -> np.ndarray:
        """``q1 = q0 − q`` in mm, shape (n, 3), for rows of (yaw, pitch) degrees."""
        a = np.asarray(angles_deg, dtype=float).reshape(-1, 2)
        q = rotation(a[:, 0], a[:, 1]) @ self._lever
        return self._lever - q

    def targets(self, angles_deg: np.ndarray) -> np.ndarray:
        """Tail (y, z) targets in mm, shape (n, 2), clamped into the workspace disc."""
        q1 = self.displacement(angles_deg)
        yz = np.column_stack((self._y_sign * q1[:, 1], q1[:, 2]))
        r = np.hypot(yz[:, 0], yz[:, 1])
        over = r > self._radius
        if over.any():
            yz[over] *= (self._radius / r[over])[:, None]
            self.clamped += int(over.sum())
        return yz
