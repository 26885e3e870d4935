"""Physical parameters of the twin, with the defaults it was tuned to, and their randomisation.

Every number that shapes the twin's behaviour lives here, so a data-generation run can draw
a different tail per recording (`randomised`) and a model trained on the twin does not learn
one parameter set. SI units inside the twin (m, kg, s, Pa); the names say the unit.

Channel mapping (DESIGN §3 channels 0–9): channels 0–4 drive segment 1 (proximal joints 1–3),
channels 5–9 segment 2 (distal joints 4–6); within a segment channel ``5·s + j`` is the chamber
at angle ``72°·j`` around the tail axis, measured from +Y towards +Z (looking from the base
along the tail). Inflating a chamber lengthens it and bends the tail away from it.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

N_CHANNELS = 10
N_JOINTS = 6
JOINTS_PER_SEGMENT = 3
CHAMBERS_PER_SEGMENT = 5
AMBIENT_PA = 101_325.0


def _identity_plumbing() -> tuple[int, ...]:
    return tuple(range(N_CHANNELS))


def _unit_leaks() -> tuple[float, ...]:
    return (1.0,) * N_CHANNELS


@dataclass(frozen=True)
class TwinParams:
    """The twin's physical parameters; the defaults are the tuned tail of the paper.

    Geometry and mass follow the paper §III.A (6 joints, 240 mm, 222.4 g, plates 76 → 70.9 mm).
    Stiffness, chamber area and conductance were tuned so that the acceptance figures of the
    twin issue hold (workspace ≈ 200 mm, a few mm of sag, 60–100 mm/s peak speed, ~1 s fill,
    ~20 % hysteresis); the randomisation knobs scale exactly these.
    """

    # --- geometry and mass (paper §III.A)
    link_length_m: float = 0.040
    total_mass_kg: float = 0.2224
    plate_radius_proximal_m: float = 0.038
    plate_radius_distal_m: float = 0.03545
    # Chamber axis distance from the vertebra, proximal and distal joint (tapers linearly).
    chamber_radius_proximal_m: float = 0.026
    chamber_radius_distal_m: float = 0.024
    # --- vertebra (per hinge: two hinges per joint, bending about Y and about Z)
    joint_stiffness_nm_rad: float = 16.0
    joint_damping_nms_rad: float = 4.5
    # Rotor-like inertia added to each hinge: keeps the light distal links stable at 1 kHz.
    joint_armature_kgm2: float = 1.5e-4
    # --- rate-independent hysteresis: a Prandtl–Ishlinskii operator on each chamber's gauge
    # pressure before it becomes force: play elements of half-width threshold_i (kPa) and
    # weight_i · scale, the rest passing straight through (weights sum to at most 1).
    hysteresis_thresholds_kpa: tuple[float, ...] = (1.0, 3.0, 8.0)
    hysteresis_weights: tuple[float, ...] = (0.12, 0.12, 0.12)
    hysteresis_scale: float = 1.0
    # --- chambers (each channel feeds 3 chambers, one per joint of its segment)
    chamber_area_m2: float = 2.4e-3
    chamber_volume_m3: float = 22e-6
    tube_volume_m3: float = 8e-6
    polytropic_index: float = 1.2
    air_temperature_k: float = 293.15
    # --- valves and supply (DESIGN §3), ISO 6358 flow
    supply_kpa: float = 160.0
    vacuum_kpa: float = 40.0
    ambient_kpa: float = 101.325
    inflate_conductance_m3_spa: float = 3.0e-10
    deflate_conductance_m3_spa: float = 3.0e-10
    critical_ratio: float = 0.3
    # The regulator and the pump reach the valves through shared lines and manifolds: with
    # many valves open at once each gets less air (the paper's airflow limit above 85 mm/s).
    supply_line_conductance_m3_spa: float = 1.1e-9
    vacuum_line_conductance_m3_spa: float = 1.1e-9
    manifold_volume_m3: float = 40e-6
    leak_conductance_m3_spa: float = 5e-13
    valve_open_delay_s: float = 0.005
    valve_close_delay_s: float = 0.004
    # --- faults for hardware-in-the-loop tests
    # plumbing[k]: the chamber channel that valve pair k and sensor k are piped to
    # (identity = correct; a swapped tube is a transposition).
    plumbing: tuple[int, ...] = field(default_factory=_identity_plumbing)
    # Multiplier of the leak conductance per chamber channel (50 = a badly leaking chamber).
    leak_factor: tuple[float, ...] = field(default_factory=_unit_leaks)
    # --- motion capture (sensor noise is the mock ADC's, set by `mock_buses`)
    mocap_rate_hz: float = 120.0
    mocap_noise_mm: float = 0.2
    mocap_latency_s: float = 0.010
    # --- integration
    timestep_s: float = 0.001

    def __post_init__(self) -> None:
        if sorted(self.plumbing) != list(range(N_CHANNELS)):
            raise ValueError(f"plumbing must be a permutation of 0..9, got {self.plumbing}")
        if len(self.leak_factor) != N_CHANNELS or min(self.leak_factor) < 0:
            raise ValueError("leak_factor needs 10 non-negative multipliers")
        if len(self.hysteresis_thresholds_kpa) != len(self.hysteresis_weights):
            raise ValueError("hysteresis thresholds and weights must pair up")
        if sum(self.hysteresis_weights) * self.hysteresis_scale > 1.0:
            raise ValueError("hysteresis weights × scale must sum to at most 1")
        if not self.vacuum_kpa < self.ambient_kpa < self.supply_kpa:
            raise ValueError("need vacuum < ambient < supply pressure")
        if not 0.0 < self.critical_ratio < 1.0:
            raise ValueError("critical_ratio must lie in (0, 1)")


@dataclass(frozen=True)
class Randomisation:
    """Relative spreads of domain randomisation (uniform in ±spread around the default).

    Defaults are moderate: a tail built twice by hand differs about this much.
    """

    conductance: float = 0.25
    volume: float = 0.2
    stiffness: float = 0.15
    hysteresis: float = 0.3
    dead_time: float = 0.4
    supply_kpa: float = 10.0  # absolute spread in kPa, not relative


def randomised(base: TwinParams, rng: np.random.Generator, spread: Randomisation) -> TwinParams:
    """A plausible sibling of ``base``: each knob scaled by an independent uniform draw."""

    def scale(rel: float) -> float:
        return float(rng.uniform(1.0 - rel, 1.0 + rel))

    conductance = scale(spread.conductance)
    volume = scale(spread.volume)
    dead = scale(spread.dead_time)
    return dataclasses.replace(
        base,
        inflate_conductance_m3_spa=base.inflate_conductance_m3_spa * conductance * scale(0.05),
        deflate_conductance_m3_spa=base.deflate_conductance_m3_spa * conductance * scale(0.05),
        chamber_volume_m3=base.chamber_volume_m3 * volume,
        tube_volume_m3=base.tube_volume_m3 * volume,
        joint_stiffness_nm_rad=base.joint_stiffness_nm_rad * scale(spread.stiffness),
        hysteresis_scale=base.hysteresis_scale * scale(spread.hysteresis),
        valve_open_delay_s=base.valve_open_delay_s * dead,
        valve_close_delay_s=base.valve_close_delay_s * dead,
        supply_kpa=base.supply_kpa + float(rng.uniform(-spread.supply_kpa, spread.supply_kpa)),
    )


def seeded_tail(seed: int) -> TwinParams:
    """One randomised tail drawn from ``seed``: what `tailctl record --sim --tail SEED`
    records every set on, and `tailctl eval --sim --tail SEED` runs closed loop on."""
    return randomised(TwinParams(), np.random.default_rng([seed, 1234]), Randomisation())
