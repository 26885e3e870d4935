"""Valves, chambers and hysteresis: the compiled per-step kernel coupled to the mechanics.

One call advances, by one time step: the 20 valves' dead times (a valve follows its
command only after it has been held for the open or close delay), the 10 air lines (ISO 6358
flow through the open valves and a leak to ambient; a polytropic chamber whose volume follows
the channel's tendon length), and the chambers' forces on the tendons. The force passes
through a Prandtl–Ishlinskii operator (play elements on each chamber's gauge pressure: the
rubber walls and the glued plates give way only after the pressure has moved by a threshold),
which is the twin's rate-independent hysteresis; it leaves the unpressurised tail untouched.
It writes MuJoCo's ``ctrl`` in place, so the Python loop around it only calls `mj_step`.

The whole state lives in one float vector (`StateLayout`), which makes `state()`/`restore()`
a copy and keeps the kernel's call cheap.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from tailctl.sim.params import JOINTS_PER_SEGMENT, N_CHANNELS, TwinParams

R_AIR = 287.05  # J/(kg·K)
RHO_REF = 1.185  # kg/m³, ISO 8778 reference air (20 °C, 100 kPa)
T_REF = 293.15  # K
N_VALVES = 2 * N_CHANNELS

# Indices into the parameter vector handed to the kernel.
(
    P_SUPPLY,
    P_VACUUM,
    P_AMBIENT,
    P_C_IN,
    P_C_OUT,
    P_C_LEAK,
    P_B,
    P_N,
    P_T,
    P_AREA,
    P_VDEAD,
    P_OPEN_DELAY,
    P_CLOSE_DELAY,
    P_HYST_SCALE,
    P_C_SUPPLY,
    P_C_VACUUM,
    P_V_MANIFOLD,
    N_SCALARS,
) = range(18)


@dataclass(frozen=True)
class StateLayout:
    """Where each part of the twin's pneumatic and hysteresis state sits in the vector."""

    n_elements: int

    pressure = slice(0, N_CHANNELS)  # Pa, per air line k (valve pair k, sensor k)
    valve_open = slice(N_CHANNELS, N_CHANNELS + N_VALVES)  # 0/1: inflate 0–9, deflate 10–19
    valve_timer = slice(N_CHANNELS + N_VALVES, N_CHANNELS + 2 * N_VALVES)  # s since command
    # Pa: the supply and vacuum manifolds that all inflate / all deflate valves share.
    manifolds = slice(N_CHANNELS + 2 * N_VALVES, N_CHANNELS + 2 * N_VALVES + 2)

    @property
    def plays(self) -> slice:
        """Pa: play-element outputs, n_elements per chamber channel."""
        start = self.manifolds.stop
        return slice(start, start + N_CHANNELS * self.n_elements)

    @property
    def size(self) -> int:
        return self.plays.stop


def kernel_parameters(params: TwinParams) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(scalars, per-element thresholds then weights, per-channel leak multipliers)."""
    scalars = np.zeros(N_SCALARS)
    scalars[P_SUPPLY] = params.supply_kpa * 1e3
    scalars[P_VACUUM] = params.vacuum_kpa * 1e3
    scalars[P_AMBIENT] = params.ambient_kpa * 1e3
    scalars[P_C_IN] = params.inflate_conductance_m3_spa
    scalars[P_C_OUT] = params.deflate_conductance_m3_spa
    scalars[P_C_LEAK] = params.leak_conductance_m3_spa
    scalars[P_B] = params.critical_ratio
    scalars[P_N] = params.polytropic_index
    scalars[P_T] = params.air_temperature_k
    scalars[P_AREA] = params.chamber_area_m2
    scalars[P_VDEAD] = params.tube_volume_m3 + JOINTS_PER_SEGMENT * params.chamber_volume_m3
    scalars[P_OPEN_DELAY] = params.valve_open_delay_s
    scalars[P_CLOSE_DELAY] = params.valve_close_delay_s
    scalars[P_HYST_SCALE] = params.hysteresis_scale
    scalars[P_C_SUPPLY] = params.supply_line_conductance_m3_spa
    scalars[P_C_VACUUM] = params.vacuum_line_conductance_m3_spa
    scalars[P_V_MANIFOLD] = params.manifold_volume_m3
    thresholds_pa = np.asarray(params.hysteresis_thresholds_kpa, dtype=np.float64) * 1e3
    elements = np.concatenate([thresholds_pa, params.hysteresis_weights]).astype(np.float64)
    return scalars, elements, np.asarray(params.leak_factor, dtype=np.float64)


def initial_state(params: TwinParams) -> np.ndarray:
    layout = StateLayout(len(params.hysteresis_thresholds_kpa))
    x = np.zeros(layout.size)
    x[layout.pressure] = params.ambient_kpa * 1e3
    x[layout.manifolds] = (params.supply_kpa * 1e3, params.vacuum_kpa * 1e3)
    return x


@njit(cache=True)
def iso6358_mass_flow(p1: float, p2: float, conductance: float, b: float, temp: float) -> float:
    """Mass flow (kg/s) from p1 to p2 through a restriction of sonic conductance C (ISO 6358).

    Choked (p_down/p_up ≤ b): ṁ = C·ρ₀·p_up·√(T₀/T); subsonic: times √(1 − ((r − b)/(1 − b))²).
    Negative when the flow runs from p2 to p1.
    """
    if p1 >= p2:
        up, down, sign = p1, p2, 1.0
    else:
        up, down, sign = p2, p1, -1.0
    if up <= 0.0:
        return 0.0
    ratio = down / up
    phi = 1.0
    if ratio > b:
        x = (ratio - b) / (1.0 - b)
        phi = math.sqrt(max(0.0, 1.0 - x * x))
    return sign * conductance * RHO_REF * up * math.sqrt(T_REF / temp) * phi


@njit(cache=True)
def coupled_step(
    x: np.ndarray,
    command: np.ndarray,
    scalars: np.ndarray,
    elements: np.ndarray,
    leak: np.ndarray,
    plumbing: np.ndarray,
    coef: np.ndarray,
    qpos: np.ndarray,
    qvel: np.ndarray,
    ctrl: np.ndarray,
    dt: float,
) -> None:
    """Advance valves, air lines and play elements by ``dt``; write the tendon forces."""
    n_ch = 10
    n_valves = 20
    n_hinges = coef.shape[1]
    o_open = n_ch
    o_timer = o_open + n_valves
    o_manifold = o_timer + n_valves
    o_play = o_manifold + 2
    n_el = elements.shape[0] // 2
    scale = scalars[P_HYST_SCALE]
    linear = 1.0
    for e in range(n_el):
        linear -= scale * elements[n_el + e]

    for v in range(n_valves):
        want = command[v]
        if want != x[o_open + v]:
            held = x[o_timer + v] + dt
            delay = scalars[P_OPEN_DELAY] if want > 0.5 else scalars[P_CLOSE_DELAY]
            if held >= delay - 1e-9:
                x[o_open + v] = want
                held = 0.0
            x[o_timer + v] = held
        else:
            x[o_timer + v] = 0.0

    supply = x[o_manifold]
    vacuum = x[o_manifold + 1]
    drawn = 0.0  # kg/s taken from the supply manifold
    sucked = 0.0  # kg/s pushed into the vacuum manifold
    ambient = scalars[P_AMBIENT]
    b = scalars[P_B]
    temp = scalars[P_T]
    area = scalars[P_AREA]
    v_dead = scalars[P_VDEAD]
    rt_n = R_AIR * temp * scalars[P_N]
    for k in range(n_ch):
        chamber = plumbing[k]
        length = 0.0
        rate = 0.0
        for h in range(n_hinges):
            length += coef[chamber, h] * qpos[h]
            rate += coef[chamber, h] * qvel[h]
        volume = max(v_dead + area * length, 0.2 * v_dead)
        p = x[k]
        m_dot = -iso6358_mass_flow(p, ambient, scalars[P_C_LEAK] * leak[chamber], b, temp)
        if x[o_open + k] > 0.5:
            flow = iso6358_mass_flow(supply, p, scalars[P_C_IN], b, temp)
            m_dot += flow
            drawn += flow
        if x[o_open + n_ch + k] > 0.5:
            flow = iso6358_mass_flow(p, vacuum, scalars[P_C_OUT], b, temp)
            m_dot -= flow
            sucked += flow
        # Polytropic chamber: dp/dt = n·(R·T·ṁ − p·dV/dt) / V.
        p += dt * (rt_n * m_dot - scalars[P_N] * p * area * rate) / volume
        x[k] = max(p, 1.0)
        gauge = x[k] - ambient
        effective = linear * gauge
        for e in range(n_el):
            i = o_play + chamber * n_el + e
            half = elements[e]
            y = min(max(x[i], gauge - half), gauge + half)
            x[i] = y
            effective += scale * elements[n_el + e] * y
        ctrl[chamber] = effective * area

    # The manifolds refill from the regulator and empty into the pump through their lines
    # (isothermal: they are long tubes), so many valves open at once share one flow.
    rt_over_v = R_AIR * temp / scalars[P_V_MANIFOLD]
    fed = iso6358_mass_flow(scalars[P_SUPPLY], supply, scalars[P_C_SUPPLY], b, temp)
    pumped = iso6358_mass_flow(vacuum, scalars[P_VACUUM], scalars[P_C_VACUUM], b, temp)
    x[o_manifold] = max(supply + dt * rt_over_v * (fed - drawn), 1.0)
    x[o_manifold + 1] = max(vacuum + dt * rt_over_v * (sucked - pumped), 1.0)
