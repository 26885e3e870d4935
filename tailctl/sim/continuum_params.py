"""Parameters of the continuum plant family (`tailctl.sim.continuum`) and their draws per tail.

A second tail family, built unlike the MuJoCo chain so that what the learners do on it says
something about a lab's tail: two constant-curvature segments, light damping, Bouc–Wen
hysteresis between chamber pressure and moment, a chamber ring rotated by an unknown angle,
per-channel gain and flow mismatch, per-valve dead times and, on some tails, two leaking
channels. The nominal tail (`ContinuumParams()`) has no rotation and no mismatch; every
physical tail is a draw, `continuum_tail(seed)`, which `tailctl … --plant continuum --tail SEED`
runs. SI units (m, kg, s, Pa) except where a name says otherwise.

Channel mapping as on the chain (DESIGN §3): channels 0–4 drive segment 1 (proximal), 5–9
segment 2 (distal); channel ``5·s + j`` is the chamber at ``72°·j + ring_rotation_deg[s]``
around the segment's axis, from +Y towards +Z. Inflating a chamber lengthens it and bends the
segment away from it.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from tailctl.sim.params import CHAMBERS_PER_SEGMENT, N_CHANNELS

N_SEGMENTS = 2
N_VALVES = 2 * N_CHANNELS


def _ones(n: int) -> tuple[float, ...]:
    return (1.0,) * n


@dataclass(frozen=True)
class ContinuumParams:
    """One continuum tail. Defaults: the nominal tail, each number with why it is what it is."""

    # --- geometry and mass: the paper's tail (§III.A): 2 × 120 mm, 222.4 g, tapering, so the
    # proximal segment carries more of the mass.
    segment_length_m: float = 0.120
    segment_mass_kg: tuple[float, float] = (0.125, 0.0974)
    # Chamber axes' distance from the backbone (the chain's 26 → 24 mm, per segment here).
    chamber_radius_m: tuple[float, float] = (0.026, 0.024)
    # Unknown per tail: the ring of five chambers as glued, relative to the nominal 72°·j.
    ring_rotation_deg: tuple[float, float] = (0.0, 0.0)
    # --- bending (per segment, on its two bending angles): k puts the first mode at ≈ 3.5 Hz
    # with the masses above (a soft silicone tail; the gravity sag that goes with a few Hz is
    # ≈ g/ω², here 30 mm at the tip), and c leaves it lightly damped (ζ ≈ 0.12, the second
    # mode, ≈ 16 Hz, at 0.47): ≈ 80 % overshoot after a 60 ms inflate pulse, ringing for
    # about a second.
    bending_stiffness_nm_rad: tuple[float, float] = (1.1, 0.45)
    bending_damping_nms_rad: tuple[float, float] = (0.012, 0.004)
    # Pressurised walls stiffen: k·(1 + stiffening · mean positive gauge / 100 kPa).
    pressure_stiffening: float = 0.3
    # Rotary inertia of the lumped discs, per bending angle (≈ 4 discs · m r²/4): keeps the
    # mass matrix well conditioned when the tail is straight.
    disc_inertia_kgm2: float = 2e-5
    discs_per_segment: int = 4
    # --- chambers: one per channel running the whole segment (not three per channel, as on
    # the chain), smaller and with compliant walls: ambient to supply (t90) in ≈ 0.8 s, the
    # chain's ≈ 1.5 s. The area is the effective end-cap area of a 72° ring sector; with it
    # random paper-protocol pressures span ≈ ±100 mm of tip, as on the chain.
    chamber_area_m2: float = 4.5e-4
    chamber_volume_m3: float = 28e-6
    tube_volume_m3: float = 6e-6
    wall_compliance_m3_pa: float = 6e-11  # 3 mL more at +50 kPa: the walls balloon
    polytropic_index: float = 1.25
    air_temperature_k: float = 293.15
    # Under vacuum the chamber walls buckle and pull less than they push.
    vacuum_moment_gain: float = 0.6
    # Per-channel moment gain: chambers cast by hand differ.
    channel_gain: tuple[float, ...] = field(default_factory=lambda: _ones(N_CHANNELS))
    # --- Bouc–Wen hysteresis on each chamber's gauge pressure x: the walls' internal
    # friction z follows x and saturates at ±z0, and the effective gauge is x − κ·z, so the
    # moment lags the pressure by up to κ·z0 (≈ 20 % of the displacement range over the
    # paper's 50–150 kPa). β is the loop's fatness (γ = 1 − β); the exponent n = 3 rounds
    # the loop's corners less than n = 1 and keeps the tail's own ringing (a dither of a few
    # kPa in a shut chamber) from wiping the memory out within a second.
    bw_friction_fraction: float = 0.5  # κ
    bw_z0_kpa: float = 14.0
    bw_beta: float = 0.5
    bw_exponent: float = 3.0
    # --- valves and lines, ISO 6358; supply and vacuum are the config's (`safety`).
    ambient_kpa: float = 101.325
    critical_ratio: float = 0.35
    inflate_conductance_m3_spa: float = 3.4e-10
    deflate_conductance_m3_spa: float = 3.8e-10
    inflate_flow_factor: tuple[float, ...] = field(default_factory=lambda: _ones(N_CHANNELS))
    deflate_flow_factor: tuple[float, ...] = field(default_factory=lambda: _ones(N_CHANNELS))
    # Per valve (inflate 0–9, deflate 10–19): this plant's valves are slower than the chain's.
    valve_open_delay_s: tuple[float, ...] = (0.008,) * N_VALVES
    valve_close_delay_s: tuple[float, ...] = (0.006,) * N_VALVES
    # Leak to ambient per channel: a shut chamber at ≈ +25 kPa loses ≈ 0.2 kPa/s, a leaking
    # one (×80, `ContinuumSpread.leak_factor`) ≈ 3 kPa/s: the daemon must keep topping it up.
    leak_conductance_m3_spa: tuple[float, ...] = (2e-13,) * N_CHANNELS
    # --- motion capture, as the chain's camera
    mocap_rate_hz: float = 120.0
    mocap_noise_mm: float = 0.2
    mocap_latency_s: float = 0.010
    # --- integration: semi-implicit Euler; ω·dt ≈ 0.1 at the second mode, and valve dead
    # times resolved to 1 ms as on the chain.
    timestep_s: float = 0.001

    def __post_init__(self) -> None:
        per_channel = (
            self.channel_gain,
            self.inflate_flow_factor,
            self.deflate_flow_factor,
            self.leak_conductance_m3_spa,
        )
        if any(len(v) != N_CHANNELS or min(v) < 0 for v in per_channel):
            raise ValueError("per-channel gains, flow factors and leaks: 10 non-negative each")
        if len(self.valve_open_delay_s) != N_VALVES or len(self.valve_close_delay_s) != N_VALVES:
            raise ValueError("valve delays: 20 each (inflate 0-9, deflate 10-19)")
        pairs = (
            self.segment_mass_kg,
            self.chamber_radius_m,
            self.ring_rotation_deg,
            self.bending_stiffness_nm_rad,
            self.bending_damping_nms_rad,
        )
        if any(len(v) != N_SEGMENTS for v in pairs):
            raise ValueError("segment masses, radii, rotations, stiffness, damping: 2 each")
        if min(*self.segment_mass_kg, *self.bending_stiffness_nm_rad) <= 0:
            raise ValueError("segment masses and stiffness must be positive")
        if not 0.0 <= self.bw_friction_fraction < 1.0 or not 0.0 <= self.bw_beta <= 1.0:
            raise ValueError("Bouc-Wen: friction fraction in [0, 1), beta in [0, 1]")
        if self.bw_z0_kpa <= 0 or self.bw_exponent < 1.0:
            raise ValueError("Bouc-Wen: z0 > 0 and exponent >= 1")
        if self.discs_per_segment < 1 or self.timestep_s <= 0:
            raise ValueError("need at least one disc per segment and a positive timestep")


@dataclass(frozen=True)
class ContinuumSpread:
    """How much one tail differs from the nominal one (relative, uniform in ±spread)."""

    ring_rotation_deg: float = 36.0  # absolute; ±36° covers every ring offset modulo 72°
    stiffness: float = 0.2  # cast silicone: wall thickness and cure vary by this much
    damping: float = 0.3  # damping is the least repeatable property of an elastomer
    gain: float = 0.2  # per channel: chambers cast and glued by hand
    flow: float = 0.2  # per valve: fittings, tube lengths, valve-to-valve scatter
    conductance: float = 0.2  # all valves together: another valve model or supply line
    dead_time: float = 0.5  # per valve: solenoid valves' dead times scatter widely
    hysteresis_z0: float = 0.3  # the elastomer's friction, per tail
    leaking_probability: float = 0.5  # half the tails have two leaking channels
    leak_factor: float = 80.0  # a cracked fitting: a few kPa/s, as the chain's leak fault


def randomised_continuum(
    rng: np.random.Generator,
    spread: ContinuumSpread | None = None,
    base: ContinuumParams | None = None,
) -> ContinuumParams:
    """A tail drawn around ``base``: ring rotation, mismatch, dead times, maybe two leaks."""
    s = spread or ContinuumSpread()
    b = base or ContinuumParams()

    def scale(rel: float, n: int) -> np.ndarray:
        return rng.uniform(1.0 - rel, 1.0 + rel, n)

    def tup(a: np.ndarray) -> tuple[float, ...]:
        return tuple(float(v) for v in a)

    leak = np.asarray(b.leak_conductance_m3_spa, dtype=float)
    if rng.random() < s.leaking_probability:
        leak[rng.choice(N_CHANNELS, 2, replace=False)] *= s.leak_factor
    conductance = float(scale(s.conductance, 1)[0])
    rotation = rng.uniform(-s.ring_rotation_deg, s.ring_rotation_deg, N_SEGMENTS)

    def scaled(values: tuple[float, ...], rel: float) -> tuple[float, ...]:
        return tup(np.asarray(values) * scale(rel, len(values)))

    return dataclasses.replace(
        b,
        ring_rotation_deg=tup(np.asarray(b.ring_rotation_deg) + rotation),
        bending_stiffness_nm_rad=scaled(b.bending_stiffness_nm_rad, s.stiffness),
        bending_damping_nms_rad=scaled(b.bending_damping_nms_rad, s.damping),
        channel_gain=scaled(b.channel_gain, s.gain),
        inflate_conductance_m3_spa=b.inflate_conductance_m3_spa * conductance,
        deflate_conductance_m3_spa=b.deflate_conductance_m3_spa * conductance,
        inflate_flow_factor=scaled(b.inflate_flow_factor, s.flow),
        deflate_flow_factor=scaled(b.deflate_flow_factor, s.flow),
        valve_open_delay_s=scaled(b.valve_open_delay_s, s.dead_time),
        valve_close_delay_s=scaled(b.valve_close_delay_s, s.dead_time),
        bw_z0_kpa=b.bw_z0_kpa * float(scale(s.hysteresis_z0, 1)[0]),
        leak_conductance_m3_spa=tup(leak),
    )


def continuum_tail(seed: int) -> ContinuumParams:
    """The continuum tail of ``seed``: what ``--plant continuum --tail SEED`` runs."""
    return randomised_continuum(np.random.default_rng([seed, 2512]))


def leaking_channels(params: ContinuumParams) -> list[int]:
    """Channels whose leak is well above the nominal tail's (the drawn leaking pair)."""
    nominal = ContinuumParams().leak_conductance_m3_spa[0]
    return [k for k, c in enumerate(params.leak_conductance_m3_spa) if c > 4 * nominal]


def chamber_angles_rad(params: ContinuumParams) -> np.ndarray:
    """Angle of each channel's chamber around its segment, from +Y towards +Z."""
    j = np.arange(N_CHANNELS) % CHAMBERS_PER_SEGMENT
    rotation = np.repeat(np.radians(params.ring_rotation_deg), CHAMBERS_PER_SEGMENT)
    return 2.0 * np.pi * j / CHAMBERS_PER_SEGMENT + rotation
