"""The evaluation of the PPC modes the way the paper does it, plus closed loop on the twin.

Two places a mode's set-points can go:

- ``fk_sim``: into the FK net used as the simulator (paper §IV.B, Fig. 6(d), Table III
  "Simulation"). The PPC's own FK is that simulator, so this measures how well P-comp undoes
  the IK's error under the nets' own model of the tail.
- ``closed_loop``: into the real daemon (`tailctl.daemon.Daemon`, lock-step) through the
  real valve controller, drivers and mock buses to the digital twin; the achieved end-point
  is the twin's tip (Table III "Experiment", on the twin instead of the tail).

Every run follows one plan: hold the shape's first point for `SETTLE_S` (the tail travels
there from rest and the nets' state warms up), then trace the shape ``loops`` times; the
first loop is a warm-up and the rest is scored. Quasi-static polygons (paper §IV.C) run one
loop, all scored. Reciprocating sweeps give the hysteresis rate (paper §IV.E). The
non-repeating path (`APERIODIC`) has no lap to warm up on and no lap for learning per lap to
lock onto: it starts at the centre from rest and is scored from its first tick, so what the
feedback knows of the tail when it starts counts.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from tailctl.config import Config
from tailctl.evaluation import scoring
from tailctl.ppc import trajectories
from tailctl.ppc.chain import net_stream
from tailctl.ppc.feedback import SOURCES, TipFeedback
from tailctl.ppc.pipeline import Models, Pipeline, feedback_from_config

if TYPE_CHECKING:
    from tailctl.sim.plant import PlantParams

SETTLE_S = 2.0
#: Targets sent ahead of the current tick in every TARGET chunk (covers IKP's 10).
CHUNK = 16
#: Paper §IV.E reciprocating ranges: horizontal −35…20 mm, vertical −25…30 mm.
SWEEPS = {"sweep-y": (0, -35.0, 20.0), "sweep-z": (1, -25.0, 30.0)}
SWEEP_PERIOD_S = 4.0
#: The smooth path that never repeats (`trajectories.aperiodic`): its length and mean speed.
#: Its peak (76 mm/s) stays under the fastest of `SPEEDS`, the twin's airflow limit.
APERIODIC = "aperiodic"
APERIODIC_S = 40.0
APERIODIC_SPEED_MM_S = 50.0


@dataclass(frozen=True)
class Case:
    """A shape (circle, hexagon, square, hexagon-qs, square-qs, sweep-y, sweep-z or
    aperiodic) at a speed (aperiodic: its mean), traced ``loops`` times (aperiodic: once)."""

    shape: str
    speed_mm_s: float
    loops: int = 3


@dataclass(frozen=True)
class Plan:
    """Targets for every tick of a run and the slice of ticks that is scored."""

    targets: np.ndarray  # (n, 2) mm
    scored: slice


@dataclass(frozen=True)
class Run:
    where: str
    case: Case
    mode: str
    ik: str
    target: np.ndarray  # scored part, (m, 2)
    achieved: np.ndarray
    feedback: str = "off"  # what the aims were corrected from: off | estimate | mocap
    tail: str = "default"  # the twin's parameters: default | held-out
    noise: int = 0  # the twin's draw of sensor and camera noise (its seed)

    def row(self) -> dict[str, object]:
        ry, rz = scoring.rmse_yz(self.target, self.achieved)
        return {
            "where": self.where,
            "shape": self.case.shape,
            "speed_mm_s": round(self.case.speed_mm_s, 2),
            "mode": self.mode,
            "rmse_y_mm": round(ry, 3),
            "rmse_z_mm": round(rz, 3),
            "nrmse_pct": round(scoring.nrmse_pct(ry, rz), 3),
            "ik": self.ik,
            "feedback": self.feedback,
            "tail": self.tail,
            "noise": self.noise,
        }


def _loop(shape: str, speed: float) -> np.ndarray:
    if shape == "circle":
        return trajectories.circle(speed_mm_s=speed)
    if shape == "hexagon":
        return trajectories.hexagon(speed_mm_s=speed)
    if shape == "square":
        return trajectories.square(speed_mm_s=speed)
    if shape in ("hexagon-qs", "square-qs"):
        sides = 6 if shape == "hexagon-qs" else 4
        rotation = 0.0 if sides == 6 else 45.0
        return trajectories.quasi_static_polygon(sides, speed_mm_s=speed, rotation_deg=rotation)
    if shape in SWEEPS:
        axis, lo, hi = SWEEPS[shape]
        n = round(SWEEP_PERIOD_S / trajectories.TICK_S)
        phase = np.arange(n) / n
        value = lo + (hi - lo) * (1 - np.abs(2 * phase - 1))  # triangle lo → hi → lo
        out = np.zeros((n, 2))
        out[:, axis] = value
        return out
    raise ValueError(f"unknown shape {shape!r}")


def plan(case: Case) -> Plan:
    if case.shape == APERIODIC:
        path = trajectories.aperiodic(APERIODIC_S, case.speed_mm_s)
        return Plan(path, slice(0, len(path)))
    loop = _loop(case.shape, case.speed_mm_s)
    settle = np.repeat(loop[:1], round(SETTLE_S / trajectories.TICK_S), axis=0)
    loops = np.concatenate([loop] * case.loops)
    warmup = len(loop) if case.loops > 1 else 0
    start = len(settle) + warmup
    return Plan(np.concatenate((settle, loops)), slice(start, len(settle) + len(loops)))


def _pipeline(models: Models, mode: str, ik: str, cfg: Config, feedback: str = "off") -> Pipeline:
    """The mode's pipeline; ``feedback`` estimate or mocap runs ``ppc.feedback: auto`` (the
    run decides whether a camera is there)."""
    setting = "off" if feedback == "off" else "auto"
    fb = feedback_from_config(
        dataclasses.replace(cfg, ppc=dataclasses.replace(cfg.ppc, feedback=setting))
    )
    return Pipeline(
        models,
        mode,
        cfg.limits.min_kpa,
        cfg.limits.max_kpa,
        ik=ik,
        ahead_ticks=cfg.ppc.ahead_ticks,
        feedback=fb,
    )


def _ahead(targets: np.ndarray, i: int, k: int) -> np.ndarray:
    return targets[min(i + k, len(targets) - 1)]


# ------------------------------------------------------------------------------ FK-sim


def fk_sim(models: Models, case: Case, mode: str, ik: str = "ik", ppc: Config | None = None) -> Run:
    """The mode's set-points, tick by tick, through a fresh FK stream as the simulator."""
    fk = models.nets["fk"]
    simulator = net_stream(fk)
    pipeline = _pipeline(models, mode, ik, ppc or Config())
    p = plan(case)
    la = pipeline.lookahead
    achieved = np.empty_like(p.targets)
    for i, t in enumerate(p.targets):
        out = pipeline.step(i, t, _ahead(p.targets, i, la))
        (y,) = simulator.step({"x": out.p_cp.astype(np.float32).reshape(1, 1, -1)})
        achieved[i] = y.reshape(-1)
    return Run("fk_sim", case, mode, _ik_label(mode, ik), p.targets[p.scored], achieved[p.scored])


# ------------------------------------------------------------------------- closed loop


def closed_loop(
    cfg: Config,
    models: Models,
    case: Case,
    mode: str,
    ik: str = "ik",
    seed: int = 0,
    feedback: str = "off",
    tail: str = "default",
    chunk: int = CHUNK,
    lost: Callable[[int], bool] | None = None,
    tip_feedback: TipFeedback | None = None,
    plant: str = "chain",
) -> Run:
    """Run the daemon in lock-step against a fresh twin, a TARGET chunk every tick.

    The chunks carry the next ``chunk`` targets, as a client streaming the trajectory would;
    the achieved point of tick i is the twin's tip when tick i starts. ``feedback``: off (open
    loop), estimate (no camera: the FK estimate), mocap (the twin's emulated camera sends
    frames, 120 Hz, 10 ms late, as MOCAP datagrams would). ``tail``: the default twin or
    `HELD_OUT`, whose parameters no training set had. ``lost(i)`` true means tick i's chunk
    never arrives (a lossy link): the daemon must follow the plan it has buffered, and
    leaving RUN is an error either way. ``tip_feedback`` replaces the feedback the config
    would build (`tailctl.evaluation.oracle` replays its own aims through it).
    """
    from tailctl.control.safety import Command, State
    from tailctl.daemon import Daemon, LockStep
    from tailctl.sim import SimRig

    pipeline = _pipeline(models, mode, ik, cfg, feedback)
    if tip_feedback is not None:
        pipeline.feedback = tip_feedback
    p = plan(case)
    padded = np.concatenate((p.targets, np.repeat(p.targets[-1:], chunk, axis=0)))
    if pipeline.lookahead >= chunk:
        raise ValueError(f"look-ahead {pipeline.lookahead} needs chunks longer than {chunk}")
    achieved = np.empty_like(p.targets)
    with SimRig(cfg, params=twin_params(tail, plant), seed=seed) as rig:
        daemon = Daemon(rig.cfg, rig.hardware, pipeline=pipeline)
        steps = LockStep(daemon, rig.twin.step)
        if feedback == "mocap":
            inputs, late = daemon.inputs, rig.twin.params.mocap_latency_s
            # Stamped when the frame would arrive (capture + the camera's latency), as the
            # daemon stamps a MOCAP datagram: not at the start of the lock-step interval.
            rig.twin.on_mocap(lambda t, y, z: inputs.put_mocap((y, z), t + late))
        daemon.inputs.put_command(Command.RESUME, steps.now)
        for i in range(len(p.targets)):
            achieved[i] = rig.twin.tip_mm
            if lost is None or not lost(i):
                daemon.inputs.put_targets(padded[i : i + chunk], steps.now, seq=i)
            record = steps.tick()
            if record.state is not State.RUN:
                raise RuntimeError(
                    f"daemon left RUN at tick {i}: {record.state.name} ({record.reason})"
                )
    used = pipeline.feedback_source
    if feedback != "off" and used != feedback:
        raise RuntimeError(f"asked for {feedback} feedback, the daemon ended on {used}")
    return Run(
        "closed_loop",
        case,
        mode,
        _ik_label(mode, ik),
        p.targets[p.scored],
        achieved[p.scored],
        feedback,
        tail,
        seed,
    )


#: A twin tail none of the training sets had: randomised from a seed the recordings never use.
HELD_OUT_SEED = 20_261_216


def twin_params(tail: str, plant: str = "chain") -> PlantParams:
    """The default twin, the held-out one, or ``tail-SEED``: the tail that
    `tailctl record --sim --tail SEED` records (a lab's one tail, fine-tuned on), of the
    ``plant`` family (`tailctl.sim.plant`: chain or continuum)."""
    from tailctl.sim.plant import nominal, per_set, seeded

    if tail == "default":
        return nominal(plant)
    if tail == "held-out":
        return per_set(plant, np.random.default_rng(HELD_OUT_SEED))
    seed = tail.removeprefix("tail-")
    if tail.startswith("tail-") and seed.isdigit():
        return seeded(plant, int(seed))
    raise ValueError(f"unknown tail {tail!r}: default, held-out or tail-SEED")


# ------------------------------------------------------------------------------- suite

NON_STATIC = ("circle", "hexagon", "square")
SPEEDS = (60.0, 75.0, 85.0)  # 85 mm/s: near the twin's airflow limit (docs/results.md)
QUASI_STATIC = ("hexagon-qs", "square-qs")
MODES = ("ik-only", "ppc", "ppc-ahead", "ppc-ikp", "linear", "linear-ahead")


@dataclass(frozen=True)
class Item:
    """One run of the evaluation: a case, a mode and its IK, the feedback, the tail."""

    case: Case
    mode: str
    ik: str = "ik"
    feedback: str = "off"
    tail: str = "default"
    noise: int = 0


def suite(
    speeds: tuple[float, ...] = SPEEDS,
    loops: int = 3,
    default_mode: str = "ppc-ahead",
    held_out: str = "held-out",
    noise_draws: int = 1,
) -> Iterator[Item]:
    """The whole evaluation, in report order: every mode open loop (the paper's Table III and
    the baselines, and the non-repeating path), then the default mode with feedback from the
    FK estimate and from mocap, on the default twin and on a tail no training set had
    (``held_out``: see `twin_params`). The feedback runs are repeated on ``noise_draws``
    draws of the twin's sensor and camera noise: a bang-bang loop amplifies small
    differences, and one draw moves a figure by a few hundredths of a point."""
    for shape in NON_STATIC:
        for speed in speeds:
            case = Case(shape, speed, loops)
            for mode in MODES:
                yield Item(case, mode)
            yield Item(case, "ik-only", "ik_gru")
    aperiodic = Case(APERIODIC, APERIODIC_SPEED_MM_S, 1)
    for mode in MODES:
        yield Item(aperiodic, mode)
    qs = [Case(shape, trajectories.QUASI_STATIC_SPEED_MM_S, 1) for shape in QUASI_STATIC]
    for case in qs:
        for mode in ("ik-only", "ppc", "ppc-ahead"):
            yield Item(case, mode)
    for shape in SWEEPS:
        for mode in ("ik-only", "ppc", "ppc-ahead"):
            yield Item(
                Case(shape, 2 * (SWEEPS[shape][2] - SWEEPS[shape][1]) / SWEEP_PERIOD_S, loops), mode
            )
    shaped = [Case(shape, speed, loops) for shape in NON_STATIC for speed in speeds]
    shaped += [*qs, aperiodic]
    for tail in ("default", held_out):
        for case in shaped:
            for feedback in SOURCES:
                for noise in range(noise_draws):
                    if tail == "default" and feedback == "off" and noise == 0:
                        continue  # already above
                    yield Item(case, default_mode, feedback=feedback, tail=tail, noise=noise)


def run_suite(
    models: Models,
    cfg: Config | None,
    speeds: tuple[float, ...] = SPEEDS,
    loops: int = 3,
    progress: Callable[[Run], None] | None = None,
    held_out: str = "held-out",
    noise_draws: int = 1,
    plant: str = "chain",
) -> list[Run]:
    """FK-sim for every open-loop case on the default tail; closed loop for every item too
    when ``cfg`` is given (``--sim``), the feedback items on ``noise_draws`` noise draws.

    Items whose models are not in ``models`` (no GRU variant, no linear map) are left out.
    """
    runs: list[Run] = []
    default_mode = (cfg or Config()).ppc.mode
    if noise_draws < 1:
        raise ValueError(f"noise draws must be at least 1, got {noise_draws}")
    for item in suite(speeds, loops, default_mode, held_out, noise_draws):
        if models.why_not(item.mode, item.ik) is not None:
            continue
        here = []
        if item.feedback == "off" and item.tail == "default" and item.noise == 0:
            here.append(fk_sim(models, item.case, item.mode, item.ik, cfg))
        if cfg is not None:
            here.append(
                closed_loop(
                    cfg,
                    models,
                    item.case,
                    item.mode,
                    item.ik,
                    seed=item.noise,
                    feedback=item.feedback,
                    tail=item.tail,
                    plant=plant,
                )
            )
        for run in here:
            runs.append(run)
            if progress is not None:
                progress(run)
    return runs


def _ik_label(mode: str, ik: str) -> str:
    """Which inverse net produced P_md ("" for the linear baselines)."""
    if mode.startswith("linear"):
        return ""
    return "ikp" if mode == "ppc-ikp" else ik


def hysteresis_pct(run: Run) -> float:
    """Hysteresis rate of a sweep run (achieved vs target on the swept axis), paper §IV.E."""
    from tailctl.control.metrics import hysteresis_rate

    axis = SWEEPS[run.case.shape][0]
    return hysteresis_rate(run.target[:, axis], run.achieved[:, axis])
