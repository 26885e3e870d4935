"""The tail's mechanics as a MuJoCo model, built from `TwinParams`.

A horizontal cantilever along −X of the tail-base frame (Y lateral, Z up, gravity −Z): six
40 mm links, each hung on a universal joint (a hinge about Y, then one about Z: two bending
DOF, no twist) whose stiffness and damping stand for the Nylon vertebra. Each pneumatic
channel is a fixed tendon over the three joints of its segment whose length is the summed
elongation of that channel's three chambers, and a motor on the tendon applies the chambers'
pressure force. Five chambers at 72° have coefficients that sum to zero per hinge, so equal
pressure in a segment gives no net torque. Tip Q is a site at the centre of the distal plate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np

from tailctl.sim.params import CHAMBERS_PER_SEGMENT, N_CHANNELS, N_JOINTS, TwinParams

N_HINGES = 2 * N_JOINTS


def _taper(proximal: float, distal: float, joint: int) -> float:
    return proximal + (distal - proximal) * joint / (N_JOINTS - 1)


def chamber_radius(params: TwinParams, joint: int) -> float:
    return _taper(params.chamber_radius_proximal_m, params.chamber_radius_distal_m, joint)


def tendon_coefficients(params: TwinParams) -> np.ndarray:
    """Jacobian (10 channels × 12 hinges) of each channel's summed chamber elongation.

    A chamber at (y, z) = r·(cos θ, sin θ) on the plate lengthens by −z·φy + y·φz when the
    joint turns by φy about Y and φz about Z (the tail points along −X).
    """
    coef = np.zeros((N_CHANNELS, N_HINGES))
    for channel in range(N_CHANNELS):
        segment, chamber = divmod(channel, CHAMBERS_PER_SEGMENT)
        theta = 2.0 * math.pi * chamber / CHAMBERS_PER_SEGMENT
        for joint in range(3 * segment, 3 * segment + 3):
            r = chamber_radius(params, joint)
            coef[channel, 2 * joint] = -r * math.sin(theta)
            coef[channel, 2 * joint + 1] = r * math.cos(theta)
    return coef


def mjcf(params: TwinParams) -> str:
    """The model as MJCF text."""
    link_mass = params.total_mass_kg / N_JOINTS
    length = params.link_length_m
    coef = tendon_coefficients(params)
    bodies_open: list[str] = []
    for joint in range(N_JOINTS):
        plate = _taper(params.plate_radius_proximal_m, params.plate_radius_distal_m, joint)
        pos = "0 0 0" if joint == 0 else f"{-length:g} 0 0"
        tip = (
            f'<site name="tip" pos="{-length:g} 0 0" size="0.004"/>'
            if joint == N_JOINTS - 1
            else ""
        )
        bodies_open.append(
            f'<body name="link{joint + 1}" pos="{pos}">'
            f'<joint name="j{joint + 1}y" axis="0 1 0"/>'
            f'<joint name="j{joint + 1}z" axis="0 0 1"/>'
            f'<geom type="cylinder" fromto="0 0 0 {-length:g} 0 0" size="{plate:g}" '
            f'mass="{link_mass:g}"/>{tip}'
        )
    chain = "".join(bodies_open) + "</body>" * N_JOINTS
    tendons = []
    for channel in range(N_CHANNELS):
        terms = "".join(
            f'<joint joint="j{h // 2 + 1}{"yz"[h % 2]}" coef="{coef[channel, h]:.9g}"/>'
            for h in range(N_HINGES)
            if coef[channel, h] != 0.0
        )
        tendons.append(f'<fixed name="ch{channel}">{terms}</fixed>')
    motors = "".join(
        f'<motor name="ch{channel}" tendon="ch{channel}" gear="1"/>'
        for channel in range(N_CHANNELS)
    )
    return (
        '<mujoco model="bvsr_tail">'
        f'<option timestep="{params.timestep_s:g}" gravity="0 0 -9.81" integrator="implicitfast"/>'
        "<default>"
        f'<joint type="hinge" stiffness="{params.joint_stiffness_nm_rad:g}" '
        f'damping="{params.joint_damping_nms_rad:g}" armature="{params.joint_armature_kgm2:g}"/>'
        '<geom contype="0" conaffinity="0" rgba="0.85 0.85 0.8 1"/>'
        "</default>"
        f"<worldbody>{chain}</worldbody>"
        f"<tendon>{''.join(tendons)}</tendon>"
        f"<actuator>{motors}</actuator>"
        "</mujoco>"
    )


@dataclass
class TailMechanics:
    """A compiled model with its data and the indices the twin needs every step."""

    model: mujoco.MjModel
    data: mujoco.MjData
    tip_site: int
    coef: np.ndarray

    @classmethod
    def build(cls, params: TwinParams) -> TailMechanics:
        model = mujoco.MjModel.from_xml_string(mjcf(params))
        if model.nq != N_HINGES or model.nu != N_CHANNELS:
            raise RuntimeError(f"tail model has nq={model.nq}, nu={model.nu}")
        data = mujoco.MjData(model)
        mujoco.mj_forward(model, data)
        tip = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "tip")
        return cls(model, data, tip, tendon_coefficients(params))

    def tip_m(self) -> np.ndarray:
        """Tip Q position (x, y, z) in metres for the current qpos."""
        mujoco.mj_kinematics(self.model, self.data)
        return self.data.site_xpos[self.tip_site].copy()
