"""The continuum plant's physics: a compiled kernel that advances it by whole time steps.

Mechanics. Two constant-curvature segments of length L, each with generalised coordinates
Θ_s = (θ_y, θ_z), the rotation vector of its end relative to its base (θ = |Θ| the bending
angle). With t = (−1, 0, 0) the tail's axis in the segment's base frame, a point at arc
fraction σ ∈ [0, 1] sits at

    p(σ) = L·(σ·t + b·[Θ]×t + c·[Θ]×²t),   R(σ) = I + a·[Θ]× + b·[Θ]×²,
    a = sin(σθ)/θ,  b = (1 − cos σθ)/θ²,  c = (σθ − sin σθ)/θ³

(series near θ = 0); segment 2 starts at segment 1's end frame. The mass is lumped in discs
at σ = i/n of each segment; with J_i = ∂p_i/∂q (central differences) and q = (Θ_1, Θ_2),

    M(q)·q̈ = τ_p + Σ m_i·J_iᵀ·g − K(p)·q − D·q̇,   M = Σ m_i·J_iᵀJ_i + I_disc

Coriolis and centrifugal terms are left out (below 1 % of the elastic torque at the tail's
≤ 0.2 m/s), so a pressure step rings at the lightly damped first mode. K is diagonal per
segment and stiffens with the segment's mean positive gauge pressure. Integration is
semi-implicit Euler.

Chambers. Chamber k of segment s sits at (y_k, z_k) = r_s·(cos ψ_k, sin ψ_k) on the ring and
runs the whole segment, so it lengthens by Δl_k = −θ_y·z_k + θ_z·y_k (exact for constant
curvature); its force F_k on Δl gives τ_p = (−z_k·F_k, y_k·F_k) on (θ_y, θ_z) of its
segment. Its volume V = V_dead + A·Δl + C_w·(p − p_amb) has compliant walls, so a polytropic
chamber (ṁ from ISO 6358 flow, `tailctl.sim.pneumatics.iso6358_mass_flow`) obeys

    ṗ·(V + n·p·C_w) = n·(R·T·ṁ − p·A·Δl̇).

Hysteresis (input side, Bouc–Wen) on the gauge pressure x = p − p_amb, with u = z/z0:

    ż = ẋ − β·|ẋ|·|u|^(n−1)·u − γ·ẋ·|u|^n,   β + γ = 1, so z saturates at ±z0,
    x_eff = x − κ·z,   F_k = g_k·A·x_eff  (× the vacuum gain when x_eff < 0):

z is the walls' internal friction, so the moment lags the pressure (a smooth loop whose
width saturates at 2·κ·z0, unlike the chain's play operators).

Valves follow their command after their own open or close delay, per valve.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from tailctl.sim.continuum_params import (
    N_SEGMENTS,
    N_VALVES,
    ContinuumParams,
    chamber_angles_rad,
)
from tailctl.sim.params import CHAMBERS_PER_SEGMENT, N_CHANNELS
from tailctl.sim.pneumatics import R_AIR, iso6358_mass_flow

N_Q = 2 * N_SEGMENTS
FD_STEP = 1e-6  # rad: central differences for the disc Jacobians

# The state vector: pressures (Pa), valves open (0/1), valve timers (s), Bouc–Wen z (Pa),
# bending angles (rad) and their rates (rad/s).
PRESSURE = slice(0, N_CHANNELS)
VALVE_OPEN = slice(PRESSURE.stop, PRESSURE.stop + N_VALVES)
VALVE_TIMER = slice(VALVE_OPEN.stop, VALVE_OPEN.stop + N_VALVES)
HYSTERESIS = slice(VALVE_TIMER.stop, VALVE_TIMER.stop + N_CHANNELS)
ANGLES = slice(HYSTERESIS.stop, HYSTERESIS.stop + N_Q)
RATES = slice(ANGLES.stop, ANGLES.stop + N_Q)
STATE_SIZE = RATES.stop

# Scalars handed to the kernel.
(
    S_AMBIENT,
    S_SUPPLY,
    S_VACUUM,
    S_B,
    S_N,
    S_T,
    S_AREA,
    S_COMPLIANCE,
    S_VACUUM_GAIN,
    S_BW_FRICTION,
    S_BW_Z0,
    S_BW_BETA,
    S_BW_EXPONENT,
    S_STIFFENING,
    S_LENGTH,
    S_INERTIA,
    N_SCALARS,
) = range(17)
# Per-channel columns.
C_IN, C_OUT, C_LEAK, C_GAIN, C_Y, C_Z, C_VDEAD, N_COLUMNS = range(8)


def kernel_arrays(
    params: ContinuumParams, supply_kpa: float, vacuum_kpa: float
) -> tuple[np.ndarray, ...]:
    """(scalars, per-channel table, valve delays [2, 20], segment K and D [2, 2], discs)."""
    p = params
    scalars = np.zeros(N_SCALARS)
    scalars[S_AMBIENT] = p.ambient_kpa * 1e3
    scalars[S_SUPPLY] = supply_kpa * 1e3
    scalars[S_VACUUM] = vacuum_kpa * 1e3
    scalars[S_B] = p.critical_ratio
    scalars[S_N] = p.polytropic_index
    scalars[S_T] = p.air_temperature_k
    scalars[S_AREA] = p.chamber_area_m2
    scalars[S_COMPLIANCE] = p.wall_compliance_m3_pa
    scalars[S_VACUUM_GAIN] = p.vacuum_moment_gain
    scalars[S_BW_FRICTION] = p.bw_friction_fraction
    scalars[S_BW_Z0] = p.bw_z0_kpa * 1e3
    scalars[S_BW_BETA] = p.bw_beta
    scalars[S_BW_EXPONENT] = p.bw_exponent
    scalars[S_STIFFENING] = p.pressure_stiffening
    scalars[S_LENGTH] = p.segment_length_m
    scalars[S_INERTIA] = p.disc_inertia_kgm2
    table = np.zeros((N_CHANNELS, N_COLUMNS))
    radius = np.repeat(p.chamber_radius_m, CHAMBERS_PER_SEGMENT)
    angle = chamber_angles_rad(p)
    table[:, C_IN] = p.inflate_conductance_m3_spa * np.asarray(p.inflate_flow_factor)
    table[:, C_OUT] = p.deflate_conductance_m3_spa * np.asarray(p.deflate_flow_factor)
    table[:, C_LEAK] = p.leak_conductance_m3_spa
    table[:, C_GAIN] = p.channel_gain
    table[:, C_Y] = radius * np.cos(angle)
    table[:, C_Z] = radius * np.sin(angle)
    table[:, C_VDEAD] = p.chamber_volume_m3 + p.tube_volume_m3
    delays = np.array([p.valve_open_delay_s, p.valve_close_delay_s])
    segments = np.array([p.bending_stiffness_nm_rad, p.bending_damping_nms_rad])
    n = p.discs_per_segment
    discs = np.array(
        [(s, (i + 1) / n, p.segment_mass_kg[s] / n) for s in range(N_SEGMENTS) for i in range(n)]
    )
    return scalars, table, delays, segments, discs


@njit(cache=True)
def _frame(ty: float, tz: float, sigma: float, length: float, rot: np.ndarray, pos: np.ndarray):
    """Rotation and position at arc fraction ``sigma`` of a segment bent by (ty, tz)."""
    th2 = ty * ty + tz * tz
    th = math.sqrt(th2)
    if th < 1e-4:
        s2 = sigma * sigma
        a = sigma - sigma * s2 * th2 / 6.0
        b = s2 / 2.0 - s2 * s2 * th2 / 24.0
        c = sigma * s2 / 6.0 - s2 * s2 * sigma * th2 / 120.0
    else:
        x = sigma * th
        a = math.sin(x) / th
        b = (1.0 - math.cos(x)) / th2
        c = (x - math.sin(x)) / (th2 * th)
    # [Θ]× = [[0, −tz, ty], [tz, 0, 0], [−ty, 0, 0]];  [Θ]×² = ΘΘᵀ − θ²·I
    rot[0, 0] = 1.0 - b * th2
    rot[0, 1] = -a * tz
    rot[0, 2] = a * ty
    rot[1, 0] = a * tz
    rot[1, 1] = 1.0 - b * tz * tz
    rot[1, 2] = b * ty * tz
    rot[2, 0] = -a * ty
    rot[2, 1] = b * ty * tz
    rot[2, 2] = 1.0 - b * ty * ty
    pos[0] = length * (-sigma + c * th2)
    pos[1] = -length * b * tz
    pos[2] = length * b * ty


@njit(cache=True)
def disc_positions(q: np.ndarray, discs: np.ndarray, length: float, out: np.ndarray) -> None:
    """Positions (m, tail-base frame) of every disc for bending angles ``q``."""
    rot1 = np.empty((3, 3))
    end1 = np.empty(3)
    rot = np.empty((3, 3))
    local = np.empty(3)
    _frame(q[0], q[1], 1.0, length, rot1, end1)
    for i in range(discs.shape[0]):
        if discs[i, 0] < 0.5:
            _frame(q[0], q[1], discs[i, 1], length, rot, out[i])
        else:
            _frame(q[2], q[3], discs[i, 1], length, rot, local)
            for r in range(3):
                out[i, r] = end1[r] + rot1[r, 0] * local[0] + rot1[r, 1] * local[1]
                out[i, r] += rot1[r, 2] * local[2]


@njit(cache=True)
def tip_position(q: np.ndarray, length: float) -> np.ndarray:
    """Tip Q (m): the centre of segment 2's end."""
    tip = np.empty((1, 3))
    disc_positions(q, np.array([[1.0, 1.0, 0.0]]), length, tip)
    return tip[0]


@njit(cache=True)
def _mass_and_gravity(
    q: np.ndarray, discs: np.ndarray, length: float, inertia: float, gravity: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """M(q) and the gravity torque Σ m_i J_iᵀ g, from central-difference disc Jacobians."""
    n = discs.shape[0]
    jac = np.empty((n, 3, N_Q))
    plus = np.empty((n, 3))
    minus = np.empty((n, 3))
    probe = q.copy()
    for j in range(N_Q):
        probe[j] = q[j] + FD_STEP
        disc_positions(probe, discs, length, plus)
        probe[j] = q[j] - FD_STEP
        disc_positions(probe, discs, length, minus)
        probe[j] = q[j]
        for i in range(n):
            for r in range(3):
                jac[i, r, j] = (plus[i, r] - minus[i, r]) / (2.0 * FD_STEP)
    mass = np.zeros((N_Q, N_Q))
    tau = np.zeros(N_Q)
    for i in range(n):
        m = discs[i, 2]
        for j in range(N_Q):
            tau[j] += m * (jac[i, 0, j] * gravity[0] + jac[i, 1, j] * gravity[1])
            tau[j] += m * jac[i, 2, j] * gravity[2]
            for k in range(N_Q):
                mass[j, k] += m * (
                    jac[i, 0, j] * jac[i, 0, k]
                    + jac[i, 1, j] * jac[i, 1, k]
                    + jac[i, 2, j] * jac[i, 2, k]
                )
    for j in range(N_Q):
        mass[j, j] += inertia
    return mass, tau


@njit(cache=True)
def _solve_spd(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """x with a·x = b for a symmetric positive definite ``a`` (Cholesky; no LAPACK needed)."""
    n = b.shape[0]
    low = np.zeros((n, n))
    for i in range(n):
        for j in range(i + 1):
            s = a[i, j]
            for k in range(j):
                s -= low[i, k] * low[j, k]
            low[i, j] = math.sqrt(s) if i == j else s / low[j, j]
    y = np.empty(n)
    for i in range(n):
        s = b[i]
        for k in range(i):
            s -= low[i, k] * y[k]
        y[i] = s / low[i, i]
    x = np.empty(n)
    for i in range(n - 1, -1, -1):
        s = y[i]
        for k in range(i + 1, n):
            s -= low[k, i] * x[k]
        x[i] = s / low[i, i]
    return x


@njit(cache=True)
def gravity_rest(
    scalars: np.ndarray, segments: np.ndarray, discs: np.ndarray, gravity: np.ndarray
) -> np.ndarray:
    """Bending angles where the unpressurised tail hangs still: K·q = τ_g(q) (fixed point)."""
    q = np.zeros(N_Q)
    for _ in range(60):
        _, tau = _mass_and_gravity(q, discs, scalars[S_LENGTH], scalars[S_INERTIA], gravity)
        for j in range(N_Q):
            q[j] = tau[j] / segments[0, j // 2]
    return q


@njit(cache=True)
def advance(
    x: np.ndarray,
    command: np.ndarray,
    scalars: np.ndarray,
    table: np.ndarray,
    delays: np.ndarray,
    segments: np.ndarray,
    discs: np.ndarray,
    gravity: np.ndarray,
    n_steps: int,
    dt: float,
) -> None:
    """Advance valves, chambers, hysteresis and the two segments by ``n_steps`` of ``dt``."""
    o_open = N_CHANNELS
    o_timer = o_open + N_VALVES
    o_z = o_timer + N_VALVES
    o_q = o_z + N_CHANNELS
    o_qd = o_q + N_Q
    ambient = scalars[S_AMBIENT]
    b = scalars[S_B]
    n_poly = scalars[S_N]
    temp = scalars[S_T]
    area = scalars[S_AREA]
    comp = scalars[S_COMPLIANCE]
    kappa = scalars[S_BW_FRICTION]
    z0 = scalars[S_BW_Z0]
    beta = scalars[S_BW_BETA]
    exponent = scalars[S_BW_EXPONENT]
    rt = R_AIR * temp
    tau = np.zeros(N_Q)
    positive = np.zeros(N_SEGMENTS)
    for _ in range(n_steps):
        for v in range(N_VALVES):
            want = command[v]
            if want != x[o_open + v]:
                held = x[o_timer + v] + dt
                if held >= delays[0 if want > 0.5 else 1, v] - 1e-9:
                    x[o_open + v] = want
                    held = 0.0
                x[o_timer + v] = held
            else:
                x[o_timer + v] = 0.0
        tau[:] = 0.0
        positive[:] = 0.0
        for k in range(N_CHANNELS):
            s = k // CHAMBERS_PER_SEGMENT
            y_k, z_k = table[k, C_Y], table[k, C_Z]
            dl = -x[o_q + 2 * s] * z_k + x[o_q + 2 * s + 1] * y_k
            dl_rate = -x[o_qd + 2 * s] * z_k + x[o_qd + 2 * s + 1] * y_k
            p = x[k]
            v_dead = table[k, C_VDEAD]
            volume = max(v_dead + area * dl + comp * (p - ambient), 0.2 * v_dead)
            m_dot = -iso6358_mass_flow(p, ambient, table[k, C_LEAK], b, temp)
            if x[o_open + k] > 0.5:
                m_dot += iso6358_mass_flow(scalars[S_SUPPLY], p, table[k, C_IN], b, temp)
            if x[o_open + N_CHANNELS + k] > 0.5:
                m_dot -= iso6358_mass_flow(p, scalars[S_VACUUM], table[k, C_OUT], b, temp)
            dp = dt * n_poly * (rt * m_dot - p * area * dl_rate) / (volume + n_poly * p * comp)
            p_new = max(p + dp, 1.0)
            x[k] = p_new
            # Bouc–Wen on the gauge pressure (dx is the step's change of it).
            dx = p_new - p
            z = x[o_z + k]
            u = z / z0
            un = abs(u) ** exponent
            z += dx - beta * abs(dx) * un * math.copysign(1.0, u) - (1.0 - beta) * dx * un
            x[o_z + k] = z
            gauge = p_new - ambient
            effective = gauge - kappa * z
            if effective < 0.0:
                effective *= scalars[S_VACUUM_GAIN]
            force = table[k, C_GAIN] * area * effective
            tau[2 * s] -= z_k * force
            tau[2 * s + 1] += y_k * force
            positive[s] += max(gauge, 0.0) / CHAMBERS_PER_SEGMENT
        q = x[o_q : o_q + N_Q]
        mass, tau_g = _mass_and_gravity(q, discs, scalars[S_LENGTH], scalars[S_INERTIA], gravity)
        for j in range(N_Q):
            s = j // 2
            stiffness = segments[0, s] * (1.0 + scalars[S_STIFFENING] * positive[s] / 1e5)
            tau[j] += tau_g[j] - stiffness * q[j] - segments[1, s] * x[o_qd + j]
        acc = _solve_spd(mass, tau)
        for j in range(N_Q):
            x[o_qd + j] += dt * acc[j]
            x[o_q + j] += dt * x[o_qd + j]
