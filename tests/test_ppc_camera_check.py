"""Which tip the feedback learns from with a camera (`tailctl.ppc.camera_check`): the frames,
or the estimate the frames calibrate when the camera sees a ringing the estimate does not."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tailctl.config import Config, with_backend
from tailctl.control.safety import Command, State
from tailctl.ppc.camera_check import CameraCheck, CameraCheckTuning
from tailctl.ppc.feedback import FeedbackTuning, TipFeedback
from tailctl.ppc.trajectories import circle
from tests.test_ppc_feedback import LAG, SHRUNK_TURNED, AffinePlant
from tests.test_ppc_feedback import _track as track

TICK_S = 0.02
CAMERA_OFFSET = np.array([2.0, -1.0])  # where the camera puts the tip, less the estimate


def _ringing(tick: int, mm: float, hz: float = 3.5) -> np.ndarray:
    w = 2.0 * math.pi * hz * tick * TICK_S
    return mm * np.array([math.sin(w), math.cos(w)])


def _differences(
    n: int, ringing_mm: float, drift_mm: float = 0.0, seed: int = 0
) -> list[tuple[float, float]]:
    """``n`` frames of camera − estimate: an offset, a ringing at 3.5 Hz, an error of the
    estimate that follows the path (0.3 Hz), and the camera's noise."""
    rng = np.random.default_rng(seed)
    out = []
    for tick in range(n):
        d = CAMERA_OFFSET + _ringing(tick, ringing_mm) + _ringing(tick, drift_mm, hz=0.3)
        d = d + rng.normal(0.0, 0.2, 2)
        out.append((float(d[0]), float(d[1])))
    return out


def _check(frames: list[tuple[float, float]]) -> list[bool]:
    check = CameraCheck()
    choices = []
    for dy, dz in frames:
        check.frame(dy, dz)
        choices.append(check.use_estimate)
    return choices


def test_a_camera_that_sees_a_ringing_the_estimate_does_not_turns_to_the_estimate() -> None:
    choices = _check(_differences(400, ringing_mm=3.0))
    settle = CameraCheckTuning().settle_frames
    assert not any(choices[: settle - 1])  # the first frames decide nothing
    assert all(choices[settle:])


def test_a_quiet_camera_keeps_the_frames() -> None:
    assert not any(_check(_differences(600, ringing_mm=0.3, drift_mm=1.0)))


def test_an_estimate_far_from_the_tip_keeps_the_frames_however_the_camera_rings() -> None:
    # Models of another tail: the estimate is wrong by tens of mm along the path.
    assert not any(_check(_differences(600, ringing_mm=3.0, drift_mm=20.0)))


def test_the_frames_come_back_once_the_ringing_has_stopped() -> None:
    frames = _differences(300, ringing_mm=3.0) + _differences(300, ringing_mm=0.0, seed=1)
    choices = _check(frames)
    assert choices[299]
    assert not choices[-1]
    # … not at the first quiet frame: the ringing's RMS is over about a second.
    assert choices[310]


def test_the_first_seconds_read_neither_power_low() -> None:
    check = CameraCheck()
    assert check.rms() is None
    early = None
    for k, (dy, dz) in enumerate(_differences(600, ringing_mm=3.0, drift_mm=8.0)):
        check.frame(dy, dz)
        if k == 60:
            early = check.rms()
    late = check.rms()
    assert early is not None and late is not None
    assert early == pytest.approx(late, rel=0.1)  # read raw, the early ones are 17 % and 35 % low


def _track(check: CameraCheckTuning, setting: str = "auto") -> tuple[float, TipFeedback]:
    """Mean tip error of the fourth lap of a circle: the estimate is the smooth tip less
    `CAMERA_OFFSET`, the camera sees the tip ringing 3 mm at 3.5 Hz around it."""
    fb = TipFeedback(setting, FeedbackTuning(lag_ticks=LAG))
    fb.camera = CameraCheck(check)
    path = circle(speed_mm_s=75.0)
    plant = AffinePlant(SHRUNK_TURNED.gain, SHRUNK_TURNED.offset + CAMERA_OFFSET)
    rng = np.random.default_rng(0)
    errors = track(
        fb,
        plant,
        path,
        loops=4,
        mocap=True,
        estimate=lambda tip: tip - CAMERA_OFFSET,
        frame=lambda tick, tip: tip + _ringing(tick, 3.0) + rng.normal(0.0, 0.2, 2),
    )
    return float(np.mean(errors[-len(path) :])), fb


def test_a_ringing_camera_calibrates_the_estimate_the_feedback_learns_from() -> None:
    error, fb = _track(CameraCheckTuning())
    assert fb.source == "mocap" and fb.learns_from == "estimate+mocap"
    ringing, drift = fb.figures()["camera_mm"]  # type: ignore[misc]
    assert ringing > CameraCheckTuning().ringing_on_mm > drift
    # The offset is followed at ≈ 1 Hz: a fifth of the 3 mm ringing still moves it.
    assert np.allclose(fb.camera.offset, CAMERA_OFFSET, atol=1.0)
    # Learning from the ringing frames instead moves the aims with the ringing.
    frames_error, frames_fb = _track(CameraCheckTuning(ringing_on_mm=math.inf))
    assert frames_fb.learns_from == "mocap"
    assert error < 0.7 < 1.5 * error < frames_error


def test_a_camera_the_user_chose_alone_is_always_learned_from() -> None:
    _, fb = _track(CameraCheckTuning(), setting="mocap")
    assert fb.learns_from == "mocap" and not fb.camera.use_estimate


def test_a_pause_starts_the_choice_again() -> None:
    _, fb = _track(CameraCheckTuning())
    fb.reset()
    assert fb.learns_from == "mocap" and "camera_mm" not in fb.figures()


@pytest.fixture
def cfg() -> Config:
    return with_backend(Config(), "mock")


def test_the_daemons_status_says_which_tip_it_learns_from(cfg: Config) -> None:
    """On the twin a camera sees no ringing the estimate misses; with the check told to turn at
    any ringing at all, the running daemon's STATUS says it now learns from the estimate."""
    from tailctl.daemon import LockStep, Runtime
    from tailctl.ppc.pipeline import pipeline_from_config
    from tailctl.sim import SimRig

    path = circle(speed_mm_s=75.0)
    seen = {}
    for name, tuning in (
        ("default", CameraCheckTuning()),
        ("eager", CameraCheckTuning(ringing_on_mm=0.0, ringing_off_mm=0.0)),
    ):
        with SimRig(cfg) as rig:
            pipeline = pipeline_from_config(rig.cfg)
            assert pipeline.feedback is not None
            pipeline.feedback.camera = CameraCheck(tuning)
            runtime = Runtime(rig.cfg, rig.hardware, pipeline=pipeline)
            inputs = runtime.daemon.inputs
            steps = LockStep(runtime.daemon, rig.twin.step)
            inputs.put_command(Command.RESUME, steps.now)
            for i in range(300):
                inputs.put_targets(path[(i + np.arange(16)) % len(path)], steps.now, seq=i)
                inputs.put_mocap(tuple(rig.twin.tip_mm), steps.now)
                record = steps.tick()
            assert record.state is State.RUN and record.feedback == "mocap"
            seen[name] = runtime.status()["feedback"]
    assert seen["default"]["in_effect"] == "mocap"
    assert seen["eager"]["in_effect"] == "estimate+mocap"
    ringing, drift = seen["default"]["camera_mm"]
    assert ringing < CameraCheckTuning().ringing_on_mm and drift < 3.5
