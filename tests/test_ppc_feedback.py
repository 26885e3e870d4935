"""Task-space feedback (`tailctl.ppc.feedback`) against a plant whose answer is known, and in
the daemon: which source is in effect, wild mocap frames dropped, set-points inside limits."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import numpy as np
import pytest

from tailctl.config import Config, with_backend
from tailctl.control.safety import Command, State
from tailctl.net.protocol import TelemetryFlag
from tailctl.ppc.feedback import MAX_JUMP_MM, FeedbackTuning, TipFeedback
from tailctl.ppc.trajectories import circle

LAG = 8


class AffinePlant:
    """A tail the nets got wrong: the tip goes to ``gain @ aim + offset`` ``LAG`` ticks after
    the aim was made (an exactly identifiable chain)."""

    def __init__(self, gain: np.ndarray, offset: np.ndarray) -> None:
        self.gain, self.offset = gain, offset

    def tip(self, aim: np.ndarray) -> np.ndarray:
        return self.gain @ aim + self.offset


def _whole_aim(fb: TipFeedback, tick: int, target: np.ndarray) -> np.ndarray:
    """The aim at ``tick``: the IK's part and what goes on past it in pressure space
    (`TipFeedback.beyond`, which the pipeline sends along the IK's trend)."""
    return fb.aim(tick, target) + np.array(fb.beyond)


def _track(
    fb: TipFeedback,
    plant: AffinePlant,
    path: np.ndarray,
    loops: int,
    mocap: bool = False,
    estimate: Callable[[np.ndarray], np.ndarray] | None = None,
    frame: Callable[[int, np.ndarray], np.ndarray] | None = None,
) -> np.ndarray:
    """Tip error per tick while the feedback aims along ``loops`` repeats of ``path``. The
    estimate is the true tip (or ``estimate(tip)``); with ``mocap`` a mocap frame every tick,
    the tip itself (or ``frame(tick, tip)``)."""
    targets = np.concatenate([path] * loops)
    aims: dict[int, np.ndarray] = {}
    errors = []
    for tick in range(len(targets) - LAG):
        aims[tick + LAG] = _whole_aim(fb, tick + LAG, targets[tick + LAG])
        if tick in aims:
            y = plant.tip(aims[tick])
            fb.observe(tick, y if estimate is None else estimate(y))
            if mocap:
                fb.mocap(tick, y if frame is None else frame(tick, y), now=tick)
            errors.append(np.linalg.norm(y - targets[tick]))
    return np.array(errors)


SHRUNK_TURNED = AffinePlant(
    np.array([[0.85, -0.12], [0.10, 0.9]]), np.array([3.0, -4.0])
)  # what the twin's open-loop PPC does (shrunk, turned by the lag, offset)


def test_estimate_feedback_learns_a_wrong_chain_and_removes_its_error() -> None:
    fb = TipFeedback("estimate", FeedbackTuning(lag_ticks=LAG))
    loop = len(circle(speed_mm_s=75.0))
    errors = _track(fb, SHRUNK_TURNED, circle(speed_mm_s=75.0), loops=4)
    open_loop = _track(TipFeedback("off"), SHRUNK_TURNED, circle(speed_mm_s=75.0), loops=4)
    assert open_loop[-loop:].mean() > 5.0  # the uncorrected chain misses by millimetres
    assert errors[-loop:].mean() < 0.05 * open_loop[-loop:].mean()
    assert errors[-loop:].mean() < errors[: loop // 4].mean()  # it learned, it was not given
    # On a circle a turn and a lead are the same thing, so only the corrected aims are
    # checked, not which of the model's terms took up the error.


def test_off_leaves_every_aim_alone() -> None:
    fb = TipFeedback("off")
    errors = _track(fb, SHRUNK_TURNED, circle(speed_mm_s=75.0), loops=2)
    assert fb.source == "off"
    loop = len(circle(speed_mm_s=75.0))
    assert errors[-loop:].mean() == pytest.approx(errors[:loop].mean(), rel=0.05)


class ResonantPlant:
    """A lightly damped tail (a 3.5 Hz mode, ζ 0.1, on each axis) whose lag is ``extra``
    ticks longer than the feedback's: the tip follows the aim through the mode."""

    def __init__(self, extra: int, hz: float = 3.5, zeta: float = 0.1) -> None:
        w, dt, n = 2 * math.pi * hz, 0.02, 200
        a = np.array([[0.0, 1.0], [-w * w, -2 * zeta * w]])
        step, self.a, self.b = np.eye(2) + a * dt / n, np.eye(2), np.zeros(2)
        for _ in range(n):  # the held input's exact map over a tick, to a 1/n step
            self.b = step @ self.b + np.array([0.0, w * w]) * dt / n
            self.a = step @ self.a
        self.extra, self.state = extra, np.zeros((2, 2))

    def tip(self, aim: np.ndarray) -> np.ndarray:
        for k in range(2):
            self.state[k] = self.a @ self.state[k] + self.b * aim[k]
        return self.state[:, 0].copy()


def _ringing_error(tuning: FeedbackTuning) -> tuple[float, bool]:
    """RMS tip error (mm) of the fifth lap of a circle with a camera on `ResonantPlant`, and
    whether the feedback found the loop ringing."""
    fb, plant, rng = TipFeedback("auto", tuning), ResonantPlant(extra=4), np.random.default_rng(0)
    targets = np.concatenate([circle(speed_mm_s=75.0)] * 5)
    aims: dict[int, np.ndarray] = {}
    errors = []
    for tick in range(len(targets) - LAG):
        aims[tick + LAG] = _whole_aim(fb, tick + LAG, targets[tick + LAG])
        if tick - plant.extra in aims:
            y = plant.tip(aims[tick - plant.extra])
            fb.observe(tick, y)
            fb.mocap(tick, y + rng.normal(0.0, 0.2, 2), now=tick)
            errors.append(np.linalg.norm(y - targets[tick]))
    lap = len(circle(speed_mm_s=75.0))
    return float(np.sqrt(np.mean(np.square(errors[-lap:])))), fb.ringing


def test_a_loop_that_rings_learns_from_smoothed_pairs_and_stops_ringing() -> None:
    tuning = FeedbackTuning(lag_ticks=LAG)
    error, ringing = _ringing_error(tuning)
    # Without the detector the model moves with the mode and the loop sustains it.
    deaf_error, deaf_ringing = _ringing_error(dataclasses.replace(tuning, ring_mm=math.inf))
    assert not deaf_ringing and deaf_error > 20.0
    assert ringing and error < 1.0


def _burst(ticks: int) -> TipFeedback:
    """A held target whose tip swings 30 mm at 3.5 Hz for ``ticks``, then stays still."""
    fb = TipFeedback("estimate", FeedbackTuning(lag_ticks=LAG))
    for tick in range(ticks + 300):
        fb.aim(tick, np.zeros(2))
        swing = 30.0 * math.sin(2 * math.pi * 3.5 * 0.02 * tick) if tick < ticks else 0.0
        fb.observe(tick, np.array([swing, 0.0]))
    return fb


def test_only_a_loop_loud_for_ring_ticks_in_a_row_has_rung() -> None:
    """A start or the bucket pick stays loud for at most 52 ticks on the twin's tails; the
    continuum's loops with the shipped models rang for 126 ticks, fell quiet and rang again
    (docs/results.md, *Listening for ringing sooner*)."""
    ticks = FeedbackTuning().ring_ticks
    assert not _burst(ticks // 2).ringing
    assert _burst(ticks + 40).ringing


def test_a_tail_that_does_not_ring_learns_from_every_pair() -> None:
    fb = TipFeedback("auto", FeedbackTuning(lag_ticks=LAG))
    errors = _track(fb, SHRUNK_TURNED, circle(speed_mm_s=75.0), loops=4, mocap=True)
    assert not fb.ringing and fb.figures()["ringing"] is False
    assert errors[-len(circle(speed_mm_s=75.0)) :].mean() < 0.5


def test_the_correction_is_bounded() -> None:
    hopeless = AffinePlant(np.eye(2) * 0.2, np.array([60.0, 0.0]))
    fb = TipFeedback("estimate", FeedbackTuning(lag_ticks=LAG, max_mm=15.0))
    targets = circle(speed_mm_s=60.0)
    for tick in range(3 * len(targets)):
        t = targets[tick % len(targets)]
        c = fb.aim(tick + LAG, t)
        assert np.linalg.norm(c - t) <= 15.0 + 1e-9
        if tick >= LAG:
            fb.observe(tick, hopeless.tip(t))


#: A tail of another mechanism on the twin's models, milder than the real one: short of its
#: aims, and a sag (continuum tail 3 on the shipped models went 0.44 of the aim, 18 mm low,
#: open loop), so that a 60 mm reach covers every aim of a 60 mm circle.
FAR_SHORT = AffinePlant(np.eye(2) * 0.55, np.array([0.0, -3.0]))


#: Further short still (continuum tails 3 and the continuum's held-out tail went 0.44): a
#: 60 mm circle needs aims 75 mm and more from their targets.
FURTHER_SHORT = AffinePlant(np.eye(2) * 0.44, np.array([0.0, -10.0]))


def _reach_run(
    tuning: FeedbackTuning, speed_mm_s: float = 75.0, plant: AffinePlant = FAR_SHORT
) -> tuple[np.ndarray, TipFeedback, list[int]]:
    """Five circles with a camera on ``plant``: the tip error per tick, the feedback, and
    the ticks whose aim had a part beyond the IK's bound."""
    fb = TipFeedback("auto", tuning)
    targets = np.concatenate([circle(speed_mm_s=speed_mm_s)] * 5)
    aims: dict[int, np.ndarray] = {}
    errors, beyond = [], []
    for tick in range(len(targets) - LAG):
        target = targets[tick + LAG]
        ik_part = fb.aim(tick + LAG, target)
        assert np.linalg.norm(ik_part - target) <= tuning.max_mm + 1e-9
        aims[tick + LAG] = ik_part + np.array(fb.beyond)
        assert np.linalg.norm(aims[tick + LAG] - target) <= tuning.reach_mm + 1e-9
        if fb.beyond != (0.0, 0.0):
            beyond.append(tick + LAG)
        if tick in aims:
            y = plant.tip(aims[tick])
            fb.observe(tick, y)
            fb.mocap(tick, y, now=tick)
            errors.append(np.linalg.norm(y - targets[tick]))
    return np.array(errors), fb, beyond


def test_a_tail_far_short_of_its_aims_gets_reach_and_reaches() -> None:
    """Its model's aims stay beyond the IK's bound: after ``reach_ticks`` of them in a row
    the part past the bound goes on (`beyond`), and the tail gets where the bound kept it
    from."""
    tuning = FeedbackTuning(lag_ticks=LAG)
    errors, fb, beyond = _reach_run(tuning)
    capped, capped_fb, none = _reach_run(dataclasses.replace(tuning, reach_mm=tuning.max_mm))
    lap = len(circle(speed_mm_s=75.0))
    assert fb.reach and fb.figures()["reach_mm"] == tuning.max_mm + tuning.reach_step_mm
    assert not capped_fb.reach and capped_fb.figures()["reach_mm"] is None and none == []
    assert beyond[0] >= tuning.reach_ticks  # nothing went on before the tail showed it needs it
    assert capped[-lap:].mean() > 5.0  # held to the bound, it stays millimetres short
    assert errors[-lap:].mean() < 0.1 * capped[-lap:].mean()


def test_a_tail_further_short_steps_its_reach_up_at_a_speed_it_can_follow() -> None:
    """Where the first step of reach is not enough, the bound steps up again after another
    ``reach_ticks`` past it, to ``reach_mm`` at most; not on a target faster than
    ``step_speed_mm_s`` (a stiffer twin's square at 85 mm/s, near its airflow limit, ran its
    aims to each bound and lost 0.3 points: docs/results.md, *Reach in steps*)."""
    tuning = FeedbackTuning(lag_ticks=LAG)
    errors, fb, _ = _reach_run(tuning, plant=FURTHER_SHORT)
    first, firsts, _ = _reach_run(
        dataclasses.replace(tuning, reach_mm=tuning.max_mm + tuning.reach_step_mm),
        plant=FURTHER_SHORT,
    )
    assert firsts.reach and fb.figures()["reach_mm"] > firsts.figures()["reach_mm"]
    lap = len(circle(speed_mm_s=75.0))
    assert errors[-lap:].mean() < 0.3 * first[-lap:].mean()  # 2.1 mm against 8.5
    _, fast, _ = _reach_run(tuning, speed_mm_s=85.0, plant=FURTHER_SHORT)
    assert fast.figures()["reach_mm"] == tuning.max_mm + tuning.reach_step_mm


def test_a_target_faster_than_the_tail_can_go_does_not_get_reach() -> None:
    """The same tail on circles at 120 mm/s, past what the twin's airflow lets a tip do:
    its aims are as far beyond, but at that speed they would run to any bound."""
    tuning = FeedbackTuning(lag_ticks=LAG)
    _, fb, beyond = _reach_run(tuning, speed_mm_s=120.0)
    assert not fb.reach and beyond == []
    _, slower, _ = _reach_run(dataclasses.replace(tuning, reach_speed_mm_s=150.0), 120.0)
    assert slower.reach  # the speed, not the distance, kept it off


def test_aims_a_few_mm_past_the_bound_do_not_get_reach() -> None:
    """A chain of 0.6 the gain (a stiffer twin at speed) on a 60 mm circle: its aims stay
    5 mm past the bound for good, which the bound costs little and reach would not repay."""
    fb = TipFeedback("auto", FeedbackTuning(lag_ticks=LAG))
    _track(fb, AffinePlant(np.eye(2) * 0.6, np.zeros(2)), circle(speed_mm_s=75.0), 3, mocap=True)
    assert fb.reach_bound.beyond_ticks > 2 * fb.tuning.reach_ticks  # beyond, on and on …
    assert not fb.reach and fb.beyond == (0.0, 0.0)  # … by too little


def test_a_start_from_rest_does_not_get_reach() -> None:
    """From rest to a target 60 mm off, then circles: the first second's aims go past the
    bound while the tip travels (the model takes the distance still to go for an offset), but
    not for ``reach_ticks`` in a row."""
    tuning = FeedbackTuning(lag_ticks=LAG)
    fb = TipFeedback("auto", tuning)
    hold = np.repeat(circle(speed_mm_s=75.0)[:1], 100, axis=0)
    targets = np.concatenate([hold, *[circle(speed_mm_s=75.0)] * 2])
    tip, most = np.zeros(2), 0
    aims: dict[int, np.ndarray] = {}
    for tick in range(len(targets) - LAG):
        aims[tick + LAG] = _whole_aim(fb, tick + LAG, targets[tick + LAG])
        most = max(most, fb.reach_bound.beyond_ticks)
        if tick in aims:
            # At most 100 mm/s towards where the chain puts this aim.
            step = SHRUNK_TURNED.tip(aims[tick]) - tip
            tip = tip + step * min(1.0, 2.0 / max(np.linalg.norm(step), 1e-9))
            fb.observe(tick, tip)
            fb.mocap(tick, tip, now=tick)
    assert most > 0  # the start did push past the bound …
    assert not fb.reach and most < tuning.reach_ticks  # … for a while, not for good


def test_aims_that_hit_a_pressure_limit_teach_nothing() -> None:
    fb = TipFeedback("estimate", FeedbackTuning(lag_ticks=LAG))
    for tick in range(200):
        fb.aim(tick + LAG, np.array([30.0, 0.0]))
        fb.clipped(tick + LAG)
        if tick >= LAG:
            fb.observe(tick, np.array([10.0, 0.0]))  # the tail is stuck at the limit
    assert fb.figures()["offset_mm"] == [0.0, 0.0]
    assert np.allclose(fb.figures()["gain"], np.eye(2))


def _stuck_z(tuning: FeedbackTuning) -> tuple[float, float]:
    """Y sweeps ±90 mm, the Z target is 15 mm but the tail's Z does not move (an axis the
    aims cannot excite, as a yawing torso leaves Z still): the worst Y error of the last
    sweep and the smallest Z gain the model took."""
    fb = TipFeedback("auto", tuning)
    period, sweeps = 500, 10
    t = np.arange(period * sweeps + LAG)
    targets = np.c_[90.0 * np.sin(2 * np.pi * t / period), np.full(len(t), 15.0)]
    aims: dict[int, np.ndarray] = {}
    errors, gain_z = [], []
    for tick in range(period * sweeps):
        aims[tick + LAG] = _whole_aim(fb, tick + LAG, targets[tick + LAG])
        if tick in aims:
            y = np.array([0.8 * aims[tick][0], 0.0])
            fb.observe(tick, y)
            fb.mocap(tick, y, now=tick)
            errors.append(abs(y[0] - targets[tick, 0]))
            gain_z.append(fb.figures()["gain"][1][1])
    return max(errors[-period:]), min(gain_z)


def test_an_axis_the_aims_cannot_move_does_not_switch_the_inversion_off() -> None:
    # One camera frame a tick here: a frame then counts as much as the estimate's one a tick.
    tuning = FeedbackTuning(lag_ticks=LAG, mocap_noise=FeedbackTuning.noise)
    worst, gain = _stuck_z(tuning)
    assert gain >= tuning.gain_range[0]
    # Unbounded, the Z gain falls towards 0, the inversion is refused (det < 0.1) and the
    # Y aims fall back to the raw targets: 18 mm at the ends of the sweep.
    free = dataclasses.replace(tuning, gain_range=(-1e9, 1e9), max_cross=1e9)
    worst_free, gain_free = _stuck_z(free)
    assert gain_free < 0.1 and worst_free > 15.0
    assert worst < 0.5 * worst_free


def test_a_hold_keeps_the_gains_in_range_and_the_held_tip_predicted() -> None:
    """A hold is one aim, which cannot tell a gain from an offset: the model's gains stay in
    range, and it still predicts the held tip at the aim it makes."""
    tuning = FeedbackTuning(lag_ticks=LAG)
    target, tip = np.array([40.0, 20.0]), np.array([12.0, 5.0])  # far short of the target
    fb = TipFeedback("auto", tuning)
    gains = []
    for tick in range(600):
        aim = _whole_aim(fb, tick + LAG, target)
        if tick >= LAG:
            fb.mocap(tick, tip, now=tick)
        gains.append(np.diag(np.array(fb.figures()["gain"])))
    f = fb.figures()
    predicted = np.array(f["gain"]) @ aim + np.array(f["offset_mm"])
    assert np.min(gains) == pytest.approx(tuning.gain_range[0])  # the bound was needed
    assert np.allclose(predicted, tip, atol=0.5)
    assert fb.reach  # held 30 mm short: the aims want far more than the IK's bound
    assert np.linalg.norm(aim - target) <= tuning.reach_mm + 1e-9


def _steady_error(setting: str, tuning: FeedbackTuning) -> float:
    """Mean tip error over the last of 4 circles on a badly shrunk chain, the true tip fed as
    the estimate and (``auto``) as mocap."""
    plant = AffinePlant(np.array([[0.7, -0.1], [0.1, 0.7]]), np.array([2.0, -3.0]))
    fb = TipFeedback(setting, tuning, mocap_timeout_ticks=5)
    path = circle(speed_mm_s=75.0)
    errors = _track(fb, plant, path, loops=4, mocap=setting == "auto")
    assert fb.source == ("mocap" if setting == "auto" else "estimate")
    return float(np.mean(errors[-len(path) :]))


def test_mocap_is_trusted_more_than_the_estimate() -> None:
    """The pull towards the identity costs a residual on a chain far from it; from mocap (the
    truth) the pull is weaker, so the same data leaves less of it."""
    tuning = FeedbackTuning(lag_ticks=LAG)
    assert tuning.mocap_leak < tuning.leak
    from_estimate = _steady_error("estimate", tuning)
    from_mocap = _steady_error("auto", tuning)
    assert from_mocap < 0.5 * from_estimate
    # The leak and the frame's variance are the whole difference: with the same pull and the
    # same variance (one frame a tick here) the two learn alike.
    same = dataclasses.replace(tuning, mocap_leak=tuning.leak, mocap_noise=tuning.noise)
    assert _steady_error("auto", same) == pytest.approx(from_estimate, rel=1e-3)


def test_mocap_is_used_while_fresh_then_the_estimate_takes_over() -> None:
    fb = TipFeedback("auto", FeedbackTuning(lag_ticks=LAG), mocap_timeout_ticks=5)
    fb.observe(0, np.zeros(2))
    assert fb.source == "estimate"
    fb.mocap(0, np.array([1.0, 2.0]), now=1)
    fb.observe(1, np.zeros(2))
    assert fb.source == "mocap"
    fb.observe(6, np.zeros(2))
    assert fb.source == "mocap"
    fb.observe(7, np.zeros(2))
    assert fb.source == "estimate"
    only_mocap = TipFeedback("mocap", mocap_timeout_ticks=5)
    only_mocap.observe(0, np.zeros(2))
    assert only_mocap.source == "off"  # no camera: no correction rather than a guess


@pytest.mark.parametrize(
    ("frame", "reason"),
    [((math.nan, 0.0), "non-finite"), ((130.0, 0.0), "workspace"), ((0.0, 0.0), "jump")],
)
def test_implausible_mocap_frames_are_dropped_and_counted(frame: tuple, reason: str) -> None:
    fb = TipFeedback("auto")
    fb.mocap(0, np.array([MAX_JUMP_MM + 5.0, 0.0]), now=0)
    fb.mocap(1, np.array(frame), now=1)
    assert fb.mocap_dropped[reason] == 1
    assert fb.mocap_accepted == 1


def test_a_jump_after_a_long_dropout_is_a_reacquired_marker() -> None:
    fb = TipFeedback("auto", period_s=0.02)
    fb.mocap(0, np.array([60.0, 0.0]), now=0)
    fb.mocap(100, np.array([0.0, 0.0]), now=100)  # 2 s later: a new fix, not a jump
    assert fb.mocap_accepted == 2


def test_hand_over_keeps_what_mocap_taught() -> None:
    """The nets' estimate is 6 mm off the real tip; after mocap drops out, learning from the
    estimate must not undo the correction mocap found."""
    plant = AffinePlant(np.eye(2), np.array([0.0, -6.0]))  # the real tip
    fb = TipFeedback("auto", FeedbackTuning(lag_ticks=LAG), mocap_timeout_ticks=5)
    path = circle(speed_mm_s=60.0)
    targets = np.concatenate([path] * 4)
    aims: dict[int, np.ndarray] = {}
    errors = []
    half = len(targets) // 2
    for tick in range(len(targets) - LAG):
        aims[tick + LAG] = _whole_aim(fb, tick + LAG, targets[tick + LAG])
        if tick in aims:
            y = plant.tip(aims[tick])
            estimate = aims[tick]  # what the FK net believes: the aim, reached exactly
            fb.observe(tick, estimate)
            if tick < half:
                fb.mocap(tick, y, now=tick)
            errors.append(np.linalg.norm(y - targets[tick]))
    assert fb.source == "estimate"
    assert np.mean(errors[half - 100 : half]) < 1.0  # mocap corrected the 6 mm
    assert np.mean(errors[-100:]) < 1.0  # and the estimate keeps it corrected
    assert fb.figures()["handover_mm"][1] == pytest.approx(-6.0, abs=0.5)


# --------------------------------------------------------------------- in the daemon


@pytest.fixture
def cfg() -> Config:
    return with_backend(Config(), "mock")


def test_daemon_runs_estimate_feedback_and_says_so(cfg: Config) -> None:
    from tailctl.daemon import LockStep, Runtime
    from tailctl.ppc.pipeline import pipeline_from_config
    from tailctl.sim import SimRig

    with SimRig(cfg) as rig:
        runtime = Runtime(rig.cfg, rig.hardware, pipeline=pipeline_from_config(rig.cfg))
        daemon = runtime.daemon
        steps = LockStep(daemon, rig.twin.step)
        daemon.inputs.put_command(Command.RESUME, steps.now)
        path = circle(speed_mm_s=75.0)
        for i in range(150):
            daemon.inputs.put_targets(path[(i + np.arange(16)) % len(path)], steps.now, seq=i)
            record = steps.tick()
        assert record.state is State.RUN and record.feedback == "estimate"
        flags = runtime.telemetry(record).flags
        assert flags & TelemetryFlag.FEEDBACK_ESTIMATE and not flags & TelemetryFlag.FEEDBACK_MOCAP
        status = runtime.status()["feedback"]
        assert status["setting"] == "auto" and status["in_effect"] == "estimate"
        assert status["estimator"] == "estimator"  # the shipped folder has one
        assert status["state"] == {"loaded": False, "why": "not kept"}  # no state file given


def test_wild_mocap_is_dropped_and_set_points_stay_inside_the_limits(cfg: Config) -> None:
    from tailctl.daemon import Daemon, LockStep
    from tailctl.ppc.pipeline import pipeline_from_config
    from tailctl.sim import SimRig

    tight = dataclasses.replace(cfg.limits, min_kpa=80.0, max_kpa=130.0)
    cfg = dataclasses.replace(cfg, limits=tight)
    rng = np.random.default_rng(3)
    with SimRig(cfg) as rig:
        pipeline = pipeline_from_config(rig.cfg)
        daemon = Daemon(rig.cfg, rig.hardware, pipeline=pipeline)
        steps = LockStep(daemon, rig.twin.step)
        daemon.inputs.put_command(Command.RESUME, steps.now)
        path = circle(speed_mm_s=75.0)
        for i in range(400):
            daemon.inputs.put_targets(path[(i + np.arange(16)) % len(path)], steps.now, seq=i)
            tip = rig.twin.tip_mm
            wild = (
                tip + rng.choice([-1, 1], 2) * 80.0  # a swapped marker
                if i % 7 == 0
                else (np.array([math.nan, 0.0]) if i % 11 == 0 else tip)
            )
            daemon.inputs.put_mocap(tuple(wild), steps.now)
            record = steps.tick()
            assert record.state is State.RUN
            assert np.all(record.setpoints >= 80.0) and np.all(record.setpoints <= 130.0)
        model = pipeline.feedback
        assert model is not None
        assert model.mocap_dropped["jump"] > 0 and model.mocap_dropped["non-finite"] > 0
        assert record.feedback == "mocap" and model.mocap_accepted > 200


def test_eval_closed_loop_with_feedback_beats_open_loop_on_a_held_out_tail(cfg: Config) -> None:
    """The shipped models on a twin tail no training set had: mocap feedback, then the
    estimate, each against the open-loop run of the same mode."""
    from tailctl.evaluation import evaluate
    from tailctl.ppc.models import SHIPPED_MODELS
    from tailctl.ppc.pipeline import load_models

    models = load_models(SHIPPED_MODELS)
    case = evaluate.Case("circle", 75.0, loops=2)
    rows = {
        fb: evaluate.closed_loop(
            cfg, models, case, cfg.ppc.mode, feedback=fb, tail="held-out"
        ).row()
        for fb in ("off", "estimate", "mocap")
    }
    assert {r["feedback"] for r in rows.values()} == {"off", "estimate", "mocap"}
    assert all(r["tail"] == "held-out" for r in rows.values())
    assert rows["estimate"]["nrmse_pct"] < 0.9 * rows["off"]["nrmse_pct"]
    assert rows["mocap"]["nrmse_pct"] < 0.6 * rows["off"]["nrmse_pct"]


@pytest.mark.parametrize("reach_mm", [60.0, 35.0])
def test_a_camera_takes_the_shipped_models_further_on_a_continuum_tail_with_reach(
    cfg: Config, reach_mm: float
) -> None:
    """The shipped models on continuum tail 3 (another mechanism, never trained on): its chain
    goes half as far as it is aimed, and with a camera the loop finds within the warm-up lap
    that the tail needs reach. Measured, circle at 75 mm/s: 5.5 % with reach, 9.2 % held to the
    IK's bound (``reach_mm`` 35), 14.9 % open loop."""
    from tailctl.evaluation import evaluate
    from tailctl.ppc.models import SHIPPED_MODELS
    from tailctl.ppc.pipeline import feedback_from_config, load_models

    cfg = dataclasses.replace(cfg, ppc=dataclasses.replace(cfg.ppc, feedback_reach_mm=reach_mm))
    fb = feedback_from_config(cfg)
    assert fb is not None
    run = evaluate.closed_loop(
        cfg,
        load_models(SHIPPED_MODELS),
        evaluate.Case("circle", 75.0, loops=3),
        cfg.ppc.mode,
        feedback="mocap",
        tail="tail-3",
        tip_feedback=fb,
        plant="continuum",
    )
    if reach_mm > cfg.ppc.feedback_max_mm:
        assert fb.reach and run.row()["nrmse_pct"] < 7.0
    else:
        assert not fb.reach and run.row()["nrmse_pct"] > 8.0


def test_the_config_offers_exactly_the_settings_the_feedback_knows() -> None:
    from tailctl.ppc.feedback import SETTINGS

    (field,) = [f for f in dataclasses.fields(Config().ppc) if f.name == "feedback"]
    assert tuple(field.metadata["choices"]) == SETTINGS


def test_eval_can_run_on_the_tail_record_recorded() -> None:
    """`eval --sim --tail SEED` scores the tail `record --sim --tail SEED` recorded (the one a
    lab fine-tuned on): the same parameters, and the suite's rows say which tail."""
    from tailctl.evaluation import evaluate
    from tailctl.learn.acquire import twin_params

    assert evaluate.twin_params("tail-7") == twin_params(False, 0, 0, tail=7)
    assert evaluate.twin_params("tail-7") != evaluate.twin_params("held-out")
    tails = {item.tail for item in evaluate.suite(held_out="tail-7")}
    assert tails == {"default", "tail-7"}
    with pytest.raises(ValueError, match="default, held-out or tail-SEED"):
        evaluate.twin_params("tail-seven")


def test_a_hold_before_a_path_costs_nothing_with_mocap_on_the_twin(cfg: Config) -> None:
    """The quasi-static polygons start with a 2 s hold at the first vertex. Gains moved back
    without handing their difference to the offset left the model off at the hold's aim and
    cost the held-out tail's hexagon 0.61 % with mocap (noise draw 1) instead of 0.33 %."""
    from tailctl.evaluation import evaluate as ev
    from tailctl.ppc.models import SHIPPED_MODELS
    from tailctl.ppc.pipeline import load_models
    from tailctl.ppc.trajectories import QUASI_STATIC_SPEED_MM_S

    models = load_models(SHIPPED_MODELS)
    case = ev.Case("hexagon-qs", QUASI_STATIC_SPEED_MM_S, 1)
    run = ev.closed_loop(cfg, models, case, "ppc-ahead", feedback="mocap", tail="held-out", seed=1)
    assert run.row()["nrmse_pct"] < 0.45
