"""The task-space feedback's constants (`tailctl.ppc.feedback`), each with what chose it."""

from __future__ import annotations

from dataclasses import dataclass

from tailctl.config import PPCConfig


@dataclass(frozen=True)
class FeedbackTuning:
    """Constants chosen by measurement on twin tails, and for reach on continuum tails 3 and 7
    too (docs/results.md, *Choosing the constants* and *Reach*)."""

    lag_ticks: int = 8  # set-point → tip: an aim at tick j is observed at tick j
    max_mm: float = PPCConfig.feedback_max_mm  # largest correction |c − T|
    process: float = 3e-6  # random-walk variance of each parameter per tick
    noise: float = 1e-4  # measurement variance, in (mm / 100)², of the estimate (one a tick)
    #: The same for a mocap frame (the daemon hands the newest one a tick). The camera sees the
    #: tip's ringing, which the estimate from the pressures smooths away: on an underdamped
    #: continuum tail, learning at the estimate's variance took the tail's ringing for a turn
    #: of the chain (camera 4.47 % worst against 1.95 % with the estimate, docs/results.md).
    mocap_noise: float = 3e-4
    prior: float = 1e-2  # initial parameter variance
    leak: float = 1e-3  # pull towards the identity per update from the estimate (one a tick)
    mocap_leak: float = 3e-4  # the same per mocap frame: the truth needs less of a prior
    handover: float = 0.02  # smoothing of mocap − estimate per observed tick
    workspace_mm: float = 120.0  # mocap frames outside this radius are dropped
    #: The range of an axis' gain A_yy, A_zz the model may take, and the largest cross gain:
    #: the chain measured 0.66–1.0 turned by 6–14° (85 and 75 mm/s). Beyond them it is an
    #: axis the aims do not move, wandering with the offset (a torso yawing leaves Z still):
    #: a gain of 0.1 there made the inversion refuse (det < 0.1) and the aims jump back to
    #: the raw targets. So does a hold, whose one aim cannot tell a gain from an offset.
    gain_range: tuple[float, float] = (0.4, 1.6)
    max_cross: float = 0.5
    #: Ringing (the module's docstring): the innovation through two stages of a high-pass (the
    #: signal less its one-pole average at ``ring_smooth`` a tick, ≈ 3 Hz), RMS over ≈ 1 s,
    #: over ``ring_mm`` for ``ring_ticks`` in a row. On the twin's tails a start or the bucket
    #: pick stays above 4 mm for at most 52 ticks; the continuum's ringing loop stays above it
    #: (docs/results.md). Then the pairs are low-passed by two stages of ``smooth`` a tick
    #: (≈ 1 Hz).
    ring_mm: float = 4.0
    ring_ticks: int = 100  # … for this many ticks in a row: a start or a big move is shorter
    ring_smooth: float = 0.3
    smooth: float = 0.118
    smooth_settle: int = 30  # ticks of consecutive pairs before a smoothed pair is used
    smooth_leak: float = 7e-4  # the pull towards the identity per smoothed pair (one a tick)
    #: … and the aims' correction goes through a notch (`tailctl.ppc.notch`) where the camera
    #: loop oscillated on the continuum tails with the shipped models (2–3 Hz, below the
    #: tail's 3.5 Hz mode): wide, to take in the spread between tails.
    notch_hz: float = 2.5
    notch_q: float = 0.7
    #: Reach (the module's docstring): the largest correction once the model's own aim has
    #: been beyond ``max_mm`` for ``reach_ticks`` in a row, lately by ``reach_excess_mm`` on
    #: average (``reach_mm`` ≤ ``max_mm``: never). A twin tail's start goes 40 mm beyond for
    #: under 50 ticks; a stiffer twin near its airflow limit 4–11 mm for longer; the
    #: continuum's gain shortfall 11–86 mm for 100–1000 ticks (docs/results.md).
    #: The bound goes ``reach_step_mm`` further each time (35 → 60 → 85 → 100 by default): a
    #: tail 0.44 short of its aims (the continuum's, on the twin's models) needs 75–100 mm.
    reach_mm: float = PPCConfig.feedback_reach_mm
    reach_step_mm: float = 25.0
    reach_ticks: int = 100
    reach_excess_mm: float = 12.0
    #: A target faster than this says nothing of the chain's reach (faster than the twin's
    #: airflow lets its tip go, ≈ 98 mm/s at peak: its aims run away at any bound), and
    #: restarts the run; past the first step, faster than ``step_speed_mm_s`` does: a twin
    #: 1.5–1.75× stiffer, near its airflow limit on the square at 85 mm/s, ran its aims to
    #: each further bound and lost 0.34 points (docs/results.md, *Reach in steps*).
    reach_speed_mm_s: float = 90.0
    step_speed_mm_s: float = 80.0
    #: A further step is kept when the tip's error over ``trial_ticks``, from
    #: ``trial_settle_ticks`` after it, is under ``trial_keep`` of the run's before it
    #: (`tailctl.ppc.reach_bound`).
    trial_settle_ticks: int = 50
    trial_ticks: int = 150
    trial_keep: float = 0.9
    step_error_mm: float = 8.0
