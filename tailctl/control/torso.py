"""End-point compensation for torso motion (paper §V.A, §V.C): TORSO angles → tail targets.

The paper models the tail root as ``o2 = T1·R1·o1`` and the tip of the inactive (straight)
tail as ``q = T2·o2``, with ``o1`` the torso's centre of mass, ``R1 = Rx·Ry·Rz`` the torso's
rotation and ``T1``, ``T2`` the translations COM → root → tip, which ride on the torso. In
vectors, with ``t1 = mount.com_to_root_mm`` and ``t2 = mount.root_to_tip_mm`` in the torso
frame (X forward, Y left, Z up)::

    q  = o1 + R1 · (t1 + t2)       tip when the torso is rotated
    q0 = o1 + (t1 + t2)            tip in the initial standing pose
    q1 = q0 − q                    counter-movement that keeps Q at q0

``o1`` cancels (the robot stands; only its torso twists). The paper sends the lateral and
vertical parts of ``q1`` as the tail's target; that is first order only, because the target
is in the tail-base frame, which turns with the torso, and a bent tail is shorter along its
axis. At 13° of yaw with the default mount the two effects leave Q ≈ 5 mm off q0, so the
target is solved exactly instead: the tail-base point ``p`` whose world position is the aim,
``R1 · (t1 + p) − t1 = w`` in (y, z), with ``p``'s axial part from a constant-curvature arc
of the tail's length (a few fixed-point steps from the paper's ``q1``).

Frames: the **world frame** is the tail-base frame of the robot standing at rest (so ``q0``
is (0, 0)); TARGET is in the tail-base frame, TARGET_WORLD in the world frame, TORSO in
degrees. Angles follow the right-hand rule: yaw about +Z (positive turns the nose left),
pitch about +Y (positive tips the nose down), roll is zero (TORSO carries yaw and pitch
only). ``mount.mirror_y`` flips y for a tail whose base frame has Y pointing right. A target
outside the workspace disc is pulled radially onto its rim (the tail does what it can) and
counted in ``clamped``.
"""

from __future__ import annotations

from collections import deque

import numpy as np

from tailctl.config import MountConfig

_ARC_STEPS = 4  # fixed-point steps of the exact target; the axial part moves little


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


def _remaining(rows: np.ndarray, at: float, now: float, period_s: float) -> np.ndarray:
    """The rows of a plan that arrived at ``at`` from ``now`` on (its last row held)."""
    skip = min(max(round((now - at) / period_s), 0), len(rows) - 1)
    return rows[skip:]


class TorsoCompensation:
    """Targets in the tail-base frame from the torso's pose and an aim in the world frame.

    Streaming use (the daemon's `route`): `on_torso` and `on_world` each return the chunk of
    tail-base targets to follow from now, composed from the newest torso pose (extrapolated
    ahead when it is one sample) and the newest world plan (Q held at ``q0`` without one).
    """

    def __init__(
        self, mount: MountConfig, workspace_radius_mm: float, period_s: float = 0.02
    ) -> None:
        self._t1 = np.asarray(mount.com_to_root_mm, float)
        self._t2 = np.asarray(mount.root_to_tip_mm, float)
        self._lever = self._t1 + self._t2
        self._y_sign = -1.0 if mount.mirror_y else 1.0
        self._radius = workspace_radius_mm
        self.period_s = period_s
        self._predict = round(mount.predict_ms / 1000.0 / period_s)
        self._window_s = mount.rate_window_ms / 1000.0
        length = float(np.linalg.norm(self._t2))
        phi = np.linspace(1e-6, 2.3, 400)  # arc angle; chord offset grows monotonically here
        self._arc_offset = length * (1.0 - np.cos(phi)) / phi
        self._arc_axial = np.sin(phi) / phi  # axial length / straight length
        self._samples: deque[tuple[float, np.ndarray]] = deque(maxlen=256)
        self._torso: tuple[np.ndarray, float] = (np.zeros((1, 2)), 0.0)
        self._world: tuple[np.ndarray, float] = (np.zeros((1, 2)), 0.0)
        self.clamped = 0

    def displacement(self, angles_deg: np.ndarray) -> np.ndarray:
        """The paper's ``q1 = q0 − q`` in mm, shape (n, 3), for rows of (yaw, pitch) degrees."""
        a = np.asarray(angles_deg, dtype=float).reshape(-1, 2)
        q = rotation(a[:, 0], a[:, 1]) @ self._lever
        return self._lever - q

    def targets(self, angles_deg: np.ndarray, world_yz: np.ndarray | None = None) -> np.ndarray:
        """Tail (y, z) targets in mm, shape (n, 2), that put Q at ``world_yz`` (default
        ``q0``) for each row of torso angles, clamped into the workspace disc."""
        a = np.asarray(angles_deg, dtype=float).reshape(-1, 2)
        r = rotation(a[:, 0], a[:, 1])
        aim = np.zeros((len(a), 2)) if world_yz is None else np.array(world_yz, float)
        aim = aim.reshape(-1, 2) * (self._y_sign, 1.0)  # into the torso frame
        t1, t2 = self._t1, self._t2
        p = aim + self.displacement(a)[:, 1:]  # the paper's first-order target
        rhs = aim + t1[1:]
        for _ in range(_ARC_STEPS):
            bend = np.hypot(*(p - t2[1:]).T)
            axial = t2[0] * np.interp(bend, self._arc_offset, self._arc_axial)
            ax = t1[0] + axial
            lateral = np.linalg.solve(r[:, 1:, 1:], (rhs - r[:, 1:, 0] * ax[:, None])[..., None])
            p = lateral[..., 0] - t1[1:]
        yz = p * (self._y_sign, 1.0)
        radius = np.hypot(yz[:, 0], yz[:, 1])
        over = radius > self._radius
        if over.any():
            yz[over] *= (self._radius / radius[over])[:, None]
            self.clamped += int(over.sum())
        return yz

    # ------------------------------------------------------------------ streaming

    def on_torso(self, rows: np.ndarray, now: float, stamp_us: int = 0) -> np.ndarray:
        """A TORSO datagram: its tail-base target chunk. One sample is extrapolated
        ``mount.predict_ms`` ahead at the rate fitted over ``mount.rate_window_ms``."""
        angles = np.asarray(rows, dtype=float).reshape(-1, 2)
        at = stamp_us / 1e6 if stamp_us else now
        samples = self._samples
        if samples and at <= samples[-1][0]:
            samples.clear()  # a restarted sender clock: the old rate means nothing
        samples.append((at, angles[0]))
        while at - samples[0][0] > self._window_s:
            samples.popleft()
        if len(angles) == 1 and self._predict and len(samples) > 1:
            t = np.array([s[0] for s in samples]) - at
            y = np.array([s[1] for s in samples])
            rate = np.polyfit(t, y, 1)[0]  # deg/s, both angles at once
            ahead = np.arange(self._predict + 1)[:, None] * self.period_s
            angles = angles[0] + rate * ahead
        self._torso = (angles, now)
        return self._compose(now)

    def on_world(self, rows: np.ndarray, now: float) -> np.ndarray:
        """A TARGET_WORLD datagram: its tail-base target chunk under the newest torso pose."""
        self._world = (np.asarray(rows, dtype=float).reshape(-1, 2), now)
        return self._compose(now)

    def on_base(self) -> None:
        """A TARGET datagram (tail-base frame) takes over: the world plan is forgotten, so a
        later TORSO holds Q at ``q0`` again."""
        self._world = (np.zeros((1, 2)), 0.0)

    def _compose(self, now: float) -> np.ndarray:
        torso = _remaining(*self._torso, now, self.period_s)
        world = _remaining(*self._world, now, self.period_s)
        n = max(len(torso), len(world))
        index = np.arange(n)
        return self.targets(
            torso[np.minimum(index, len(torso) - 1)], world[np.minimum(index, len(world) - 1)]
        )
