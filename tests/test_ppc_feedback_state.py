"""The feedback's state file (`tailctl.ppc.feedback_state`): what one daemon learned of the tail
warms the next start on the twin; a file for other models or config, a corrupt or unreadable
one, is refused with one warning and changes nothing; the file is written atomically."""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import numpy as np
import pytest
from structlog.testing import capture_logs

from tailctl.config import Config, with_backend
from tailctl.control.safety import Command, State
from tailctl.daemon import Daemon, LockStep
from tailctl.evaluation import evaluate
from tailctl.evaluation.scoring import nrmse_pct, rmse_yz
from tailctl.ppc.feedback import TipFeedback
from tailctl.ppc.feedback_state import FILENAME, FORMAT, STATE_DIR, FeedbackMemory, state_path
from tailctl.ppc.models import SHIPPED_MODELS
from tailctl.ppc.pipeline import Models, Pipeline, load_models, pipeline_from_config
from tailctl.sim import SimRig
from tailctl.sim.plant import nominal

CIRCLE = evaluate.Case("circle", 75.0, 2)
SQUARE = evaluate.Case("square", 75.0, 2)


@pytest.fixture(scope="module")
def models() -> Models:
    return load_models(SHIPPED_MODELS)


@pytest.fixture
def cfg() -> Config:
    return with_backend(Config(), "mock")


def _memory(cfg: Config, pipeline: Pipeline, path: Path) -> FeedbackMemory:
    memory = FeedbackMemory.for_pipeline(
        dataclasses.replace(cfg, ppc=dataclasses.replace(cfg.ppc, feedback_state=str(path))),
        pipeline,
    )
    assert memory is not None and memory.path == path
    return memory


def _session(
    cfg: Config, pipeline: Pipeline, cases: list[evaluate.Case], stiffness: float = 16.0
) -> tuple[list[float], list[np.ndarray]]:
    """One daemon start on the twin with mocap: every case after the other, each held at its
    first point for the settle time and scored over all its loops (the first path after a
    start is judged as a whole). nRMSE % per case, and every tick's set-points."""
    params = dataclasses.replace(nominal("chain"), joint_stiffness_nm_rad=stiffness)
    scores, setpoints = [], []
    with SimRig(cfg, params=params) as rig:
        daemon = Daemon(rig.cfg, rig.hardware, pipeline=pipeline)
        steps = LockStep(daemon, rig.twin.step)
        inputs, late = daemon.inputs, rig.twin.params.mocap_latency_s
        rig.twin.on_mocap(lambda t, y, z: inputs.put_mocap((y, z), t + late))
        inputs.put_command(Command.RESUME, steps.now)
        settle = round(evaluate.SETTLE_S / 0.02)
        for case in cases:
            targets = evaluate.plan(case).targets
            padded = np.concatenate((targets, np.repeat(targets[-1:], 16, axis=0)))
            achieved = np.empty_like(targets)
            for i in range(len(targets)):
                achieved[i] = rig.twin.tip_mm
                inputs.put_targets(padded[i : i + 16], steps.now)
                record = steps.tick()
                assert record.state is State.RUN, record.reason
                setpoints.append(record.setpoints)
            scores.append(nrmse_pct(*rmse_yz(targets[settle:], achieved[settle:])))
    return scores, setpoints


def test_a_state_saved_by_one_daemon_warms_the_next_start_on_the_twin(
    cfg: Config, models: Models, tmp_path: Path
) -> None:
    """A twin tail 1.5× stiffer than the shipped models know: a daemon that loads what the
    first one saved after a circle and a square starts from that model, not from the
    identity (its set-points differ from a cold start's), and tracks its first circle as the
    first daemon tracked its circle after the square (the issue's margin, 0.2 points).

    Measured: cold 1.06 %, after the square 1.22 %, restarted 1.29 %: the restarted daemon,
    not the first, found that this tail needs reach (1.15 % with reach turned off).
    With the chain shipped before, 1.54 / 1.41 / 1.32: a P-comp fitted through the FK left
    that model less to learn, and what it learns from a square does not help a circle."""
    path = tmp_path / FILENAME
    first = pipeline_from_config(cfg, models)
    memory = _memory(cfg, first, path)
    assert memory.load() is False and memory.why_not == "none yet"
    (_, _, warm), cold_start = _session(cfg, first, [CIRCLE, SQUARE, CIRCLE], stiffness=24.0)
    assert memory.save() is True
    assert [p.name for p in tmp_path.iterdir()] == [FILENAME]  # no temp file left
    saved = first.feedback.learned()  # type: ignore[union-attr]

    second = pipeline_from_config(cfg, models)
    restarted = _memory(cfg, second, path)
    assert restarted.load() is True
    assert second.feedback.learned() == saved  # type: ignore[union-attr]
    (again,), setpoints = _session(cfg, second, [CIRCLE], stiffness=24.0)
    assert abs(again - warm) <= 0.2  # the margin: within 0.2 points of the path before
    first_circle = np.array(cold_start[: len(setpoints)])
    assert np.abs(np.array(setpoints) - first_circle).max() > 1.0  # kPa: not a cold start


def test_without_a_usable_state_file_a_start_is_the_cold_start_bit_for_bit(
    cfg: Config, models: Models, tmp_path: Path
) -> None:
    """No file, or one that is refused: the set-points are those of a daemon that never had
    a state file, tick for tick."""
    _, never = _session(cfg, pipeline_from_config(cfg, models), [CIRCLE])
    missing = pipeline_from_config(cfg, models)
    assert _memory(cfg, missing, tmp_path / FILENAME).load() is False
    _, no_file = _session(cfg, missing, [CIRCLE])
    (tmp_path / "junk.json").write_text("{not json")
    refused = pipeline_from_config(cfg, models)
    assert _memory(cfg, refused, tmp_path / "junk.json").load() is False
    _, junk = _session(cfg, refused, [CIRCLE])
    np.testing.assert_array_equal(np.array(no_file), np.array(never))
    np.testing.assert_array_equal(np.array(junk), np.array(never))


def _saved_state(memory: FeedbackMemory) -> dict:
    """A state the feedback could have learned: the model moved off the identity a little."""
    fb = memory.feedback
    for tick in range(200):
        fb.aim(tick + 8, np.array([40.0 * np.cos(tick / 20), 40.0 * np.sin(tick / 20)]))
        if tick >= 8:
            fb.observe(tick, np.array([0.8 * 40.0 * np.cos((tick - 8) / 20), 2.0]))
    assert memory.save(now=1_000.0)
    return json.loads(memory.path.read_text())


def _warnings(logs: list[dict]) -> list[dict]:
    return [e for e in logs if e["log_level"] == "warning"]


@pytest.mark.parametrize(
    ("change", "why", "detail"),
    [
        (
            lambda c: dataclasses.replace(c, ahead_ticks=10),
            "other config",
            "ppc.ahead_ticks 6 → 10",
        ),
        (lambda c: dataclasses.replace(c, mode="ppc"), "other config", "ppc.mode 'ppc-ahead'"),
    ],
)
def test_a_state_learned_on_another_basis_is_refused_with_one_warning(
    cfg: Config, models: Models, tmp_path: Path, change, why: str, detail: str
) -> None:
    path = tmp_path / FILENAME
    _saved_state(_memory(cfg, pipeline_from_config(cfg, models), path))
    other = dataclasses.replace(cfg, ppc=change(cfg.ppc))
    pipeline = pipeline_from_config(other, models)
    memory = _memory(other, pipeline, path)
    before = pipeline.feedback.learned()  # type: ignore[union-attr]
    with capture_logs() as logs:
        assert memory.load() is False
        assert memory.reload_if_changed() is False  # the same file again: no second warning
    (warning,) = _warnings(logs)
    assert warning["event"] == "feedback.state_refused" and warning["path"] == str(path)
    assert warning["reason"].startswith(f"{why}: ") and detail in warning["reason"]
    assert memory.status(now=1_060.0) == {"loaded": False, "why": why}
    assert pipeline.feedback.learned() == before  # type: ignore[union-attr]


def test_a_state_for_other_models_names_them(cfg: Config, models: Models, tmp_path: Path) -> None:
    path = tmp_path / FILENAME
    pipeline = pipeline_from_config(cfg, models)
    assert pipeline.uses == ("ik", "fk", "pcomp", "estimator")
    memory = _memory(cfg, pipeline, path)
    ik = memory.basis["models"]["ik"]
    assert ik["sha256"] == models.nets["ik"].meta.onnx["sha256"]["ik.onnx"]
    assert ik["data"] == models.nets["ik"].meta.data["fingerprint"]
    data = _saved_state(memory)
    data["basis"]["models"]["pcomp"]["data"] = "sha256:another-tail"
    path.write_text(json.dumps(data))
    fresh = _memory(cfg, pipeline_from_config(cfg, models), path)
    with capture_logs() as logs:
        assert fresh.load() is False
    (warning,) = _warnings(logs)
    assert warning["reason"] == "other models: pcomp"


def _corrupt(data: dict, how: str) -> bytes | None:
    """``data`` (a saved state) spoiled one way; None: replaced by a folder (unreadable)."""
    learned = data["learned"]
    if how == "not JSON":
        return b'{"format": "tailctl-feedback-state/1", "lea'  # a write cut short
    if how == "not UTF-8":
        return b"\xff\xfe\x00garbage"
    if how == "format":
        data["format"] = "something-else/1"
    elif how == "nan":
        learned["theta"][0] = float("nan")
    elif how == "gain":
        learned["theta"][3] = 3.0
    elif how == "cov":
        learned["cov"] = [0.0] * 9
    elif how == "short":
        learned["cov"] = learned["cov"][:4]
    elif how == "text":
        learned["handover_mm"] = ["0", "1"]
    elif how == "saved_at":
        del data["saved_at"]
    elif how == "ringing":
        learned["ringing"] = "yes"
    elif how == "no ringing":
        del learned["ringing"]
    elif how == "no reach":
        del learned["reach_mm"]
    elif how == "reach":
        learned["reach_mm"] = -60.0
    elif how == "reach flag":
        learned["reach_mm"] = True
    elif how == "folder":
        return None
    return json.dumps(data).encode()


@pytest.mark.parametrize(
    ("how", "reason"),
    [
        ("not JSON", "corrupt: not JSON"),
        ("not UTF-8", "corrupt: not JSON"),
        ("format", f"corrupt: not a {FORMAT} file"),
        ("nan", "corrupt: a number is not finite"),
        ("gain", "corrupt: gains"),
        ("cov", "corrupt: cov is not symmetric positive definite"),
        ("short", "corrupt: learned needs theta[6], cov[9], handover_mm[2]"),
        ("text", "corrupt: learned needs theta[6], cov[9], handover_mm[2]"),
        ("saved_at", "corrupt: saved_at is not a time"),
        ("ringing", "corrupt: learned.ringing is not true or false"),
        ("no ringing", "corrupt: learned.ringing is not true or false"),
        ("no reach", "corrupt: learned.reach_mm is not a distance in mm"),
        ("reach", "corrupt: learned.reach_mm is not a distance in mm"),
        ("reach flag", "corrupt: learned.reach_mm is not a distance in mm"),
        ("folder", "unreadable: Is a directory"),
    ],
)
def test_a_corrupt_or_unreadable_state_is_refused_with_one_warning(
    cfg: Config, models: Models, tmp_path: Path, how: str, reason: str
) -> None:
    path = tmp_path / FILENAME
    spoilt = _corrupt(_saved_state(_memory(cfg, pipeline_from_config(cfg, models), path)), how)
    if spoilt is None:
        path.unlink()
        path.mkdir()
    else:
        path.write_bytes(spoilt)
    pipeline = pipeline_from_config(cfg, models)
    memory = _memory(cfg, pipeline, path)
    with capture_logs() as logs:
        assert memory.load() is False
    (warning,) = _warnings(logs)
    assert warning["event"] == "feedback.state_refused" and warning["reason"].startswith(reason)
    fb = pipeline.feedback
    assert isinstance(fb, TipFeedback)
    assert fb.learned() == TipFeedback("auto", fb.tuning).learned()  # the identity, untouched


@pytest.mark.parametrize(("key", "none", "showed"), [("ringing", False, True), ("reach_mm", 0, 85)])
def test_what_a_tail_showed_it_needs_is_kept_across_a_restart(
    cfg: Config, models: Models, tmp_path: Path, key: str, none: object, showed: object
) -> None:
    """Whether the loop rang on this tail (it then learns from low-passed pairs) and how far
    it needs reach (aims past ``max_mm`` go on in pressure space) are kept: both hold from the
    first tick after a restart."""
    path = tmp_path / FILENAME
    memory = _memory(cfg, pipeline_from_config(cfg, models), path)
    assert _saved_state(memory)["learned"][key] == none
    fb = memory.feedback
    fb.restore(dataclasses.replace(fb.learned(), **{key: showed}))
    assert memory.save(now=2_000.0)
    assert json.loads(path.read_text())["learned"][key] == showed
    pipeline = pipeline_from_config(cfg, models)
    assert _memory(cfg, pipeline, path).load() is True
    assert isinstance(pipeline.feedback, TipFeedback)
    assert getattr(pipeline.feedback.learned(), key) == showed


def test_the_state_is_written_atomically_and_a_failed_write_keeps_the_old_one(
    cfg: Config, models: Models, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = tmp_path / FILENAME
    memory = _memory(cfg, pipeline_from_config(cfg, models), path)
    assert memory.load() is False  # a first start: cold
    old = _saved_state(memory)
    assert memory.save() is False  # nothing learned since: no write
    fb = memory.feedback
    fb.observe(300, np.array([5.0, 5.0]))
    fb.aim(308, np.array([10.0, 0.0]))
    fb.observe(308, np.array([3.0, 1.0]))  # one more update: something new to save

    def crash(fd: int) -> None:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "fsync", crash)  # the write dies after the temp file's bytes
    with capture_logs() as logs:
        assert memory.save(now=2_000.0) is False
        assert memory.save(now=2_030.0) is False  # the same failure: no second warning
    (warning,) = _warnings(logs)
    assert warning["event"] == "feedback.state_unsaved"
    assert warning["reason"] == "No space left on device"
    assert json.loads(path.read_text()) == old  # the old state, whole
    assert [p.name for p in tmp_path.iterdir()] == [FILENAME]  # and no temp file
    assert memory.status(now=2_030.0) == {
        "loaded": False,
        "why": "none yet",
        "age_s": 1030,
        "unsaved": True,
    }
    monkeypatch.undo()
    # A writer killed mid-write leaves its temp file: the next save replaces it, the load
    # never reads it.
    (tmp_path / (FILENAME + ".tmp")).write_text('{"half')
    assert memory.save(now=2_060.0) is True
    assert [p.name for p in tmp_path.iterdir()] == [FILENAME]
    assert memory.status(now=2_060.0) == {"loaded": False, "why": "none yet", "age_s": 0}
    fresh = pipeline_from_config(cfg, models)
    assert _memory(cfg, fresh, path).load() is True
    assert fresh.feedback.learned() == fb.learned()  # type: ignore[union-attr]


def test_a_state_put_there_while_paused_is_taken_up_at_the_resume(
    cfg: Config, models: Models, tmp_path: Path
) -> None:
    """The file changes while the daemon holds: the next RESUME (its reset) takes it up, not
    a tick earlier; the daemon's own saves are never read back."""
    from tailctl.daemon import Runtime
    from tailctl.net.protocol import Kind, Message

    path = tmp_path / FILENAME
    donor = _memory(cfg, pipeline_from_config(cfg, models), tmp_path / "donor.json")
    _saved_state(donor)
    pipeline = pipeline_from_config(cfg, models)
    with SimRig(cfg) as rig:
        memory = _memory(rig.cfg, pipeline, path)
        runtime = Runtime(rig.cfg, rig.hardware, pipeline=pipeline, memory=memory)
        steps = LockStep(runtime.daemon, rig.twin.step)
        assert memory.load() is False  # nothing there at start
        assert memory.reload_if_changed() is False
        os.replace(tmp_path / "donor.json", path)  # copied in while IDLE
        steps.tick()
        resume = Message(Kind.COMMAND, 1, 0, Command.RESUME)
        runtime._on_message(resume, ("127.0.0.1", 1), steps.now)
        assert pipeline.feedback.learned() != donor.feedback.learned()  # type: ignore[union-attr]
        record = steps.tick()  # the tick takes the resume: reset, then PRESSURE mode
        assert record.state is State.RUN
        assert pipeline.feedback.learned() == donor.feedback.learned()  # type: ignore[union-attr]
        assert runtime.status()["feedback"]["state"]["loaded"] is True
        assert memory.reload_if_changed() is False  # unchanged since read


def test_where_the_state_is_kept(tmp_path: Path) -> None:
    cfg = Config()  # the Pi's buses
    ppc = cfg.ppc
    assert ppc.feedback_state == "auto"
    assert state_path(cfg) == STATE_DIR / FILENAME  # the shipped models are package data
    mine = dataclasses.replace(cfg, ppc=dataclasses.replace(ppc, models_dir=str(tmp_path)))
    assert state_path(mine) == tmp_path / FILENAME
    assert state_path(with_backend(mine, "mock")) is None  # the twin is not the tail
    read_only = tmp_path / "ro"
    read_only.mkdir()
    read_only.chmod(0o555)
    locked = dataclasses.replace(cfg, ppc=dataclasses.replace(ppc, models_dir=str(read_only)))
    if not os.access(read_only, os.W_OK):  # root may write anywhere
        assert state_path(locked) == STATE_DIR / FILENAME
    named = dataclasses.replace(cfg, ppc=dataclasses.replace(ppc, feedback_state="fb.json"))
    named = dataclasses.replace(named, source=str(tmp_path / "tailctl.yaml"))
    assert state_path(named) == tmp_path / "fb.json"  # beside the config file
    assert state_path(with_backend(named, "mock")) == tmp_path / "fb.json"  # asked for: kept
    off = dataclasses.replace(cfg, ppc=dataclasses.replace(ppc, feedback_state=None))
    assert state_path(off) is None
    no_feedback = dataclasses.replace(cfg, ppc=dataclasses.replace(ppc, feedback="off"))
    assert state_path(no_feedback) is None


def test_the_running_daemon_loads_at_start_saves_while_running_and_at_stop_and_says_how_old(
    cfg: Config, models: Models, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Real time on mock buses: the state on disk is in effect from the first tick, status
    says so with its age, what is learned while tracking reaches the disk while running
    (every `SAVE_EVERY_S`, here shortened) and at SIGTERM's path (a stop request), with no
    temp file left."""
    import asyncio
    import threading
    import time

    from tailctl.commands.daemon import state_line
    from tailctl.daemon import Runtime, runtime
    from tailctl.hal.rig import open_hardware
    from tailctl.telemetry.sdnotify import Notifier

    monkeypatch.setattr(runtime, "SAVE_EVERY_S", 0.05)
    path = tmp_path / FILENAME
    donor = _memory(cfg, pipeline_from_config(cfg, models), path)
    _saved_state(donor)
    local = dataclasses.replace(cfg, net=dataclasses.replace(cfg.net, bind="127.0.0.1", port=0))
    pipeline = pipeline_from_config(local, models)
    memory = _memory(local, pipeline, path)
    rt = Runtime(
        local, open_hardware(local), pipeline=pipeline, notifier=Notifier({}), memory=memory
    )
    seen: dict[str, object] = {}

    def drive() -> None:
        while rt.publisher is None:
            time.sleep(0.005)
        seen["at_start"] = pipeline.feedback.learned()  # type: ignore[union-attr]
        seen["status"] = rt.status()["feedback"]["state"]
        inputs = rt.daemon.inputs
        inputs.put_command(Command.RESUME, time.monotonic())
        ticks = rt.daemon.ticks
        k = 0
        while rt.daemon.ticks < ticks + 25:  # tracking: the estimate teaches the model
            inputs.put_targets(
                np.array([[30.0 * np.cos(k / 9), 30.0 * np.sin(k / 9)]] * 16), time.monotonic()
            )
            k += 1
            time.sleep(0.01)
        deadline = time.monotonic() + 30.0  # a bound on a broken saver, not a figure
        while json.loads(path.read_text())["saved_at"] == 1_000.0:
            assert time.monotonic() < deadline, "no periodic save"
            time.sleep(0.01)
        seen["periodic"] = json.loads(path.read_text())["learned"]["theta"]
        inputs.request_stop("test done")

    driver = threading.Thread(target=drive)
    driver.start()
    code = asyncio.run(rt.run())
    driver.join()
    rt.daemon.hw.close()
    assert code == 0
    assert seen["at_start"] == donor.feedback.learned()
    status = seen["status"]
    assert isinstance(status, dict) and status["loaded"] is True
    assert status["age_s"] == pytest.approx(time.time() - 1_000.0, abs=60)
    assert "unsaved" not in status
    saved = json.loads(path.read_text())
    assert saved["saved_at"] > 1_000.0 and memory.status()["age_s"] <= 60
    assert tuple(saved["learned"]["theta"]) == pipeline.feedback.learned().theta  # type: ignore[union-attr]
    assert tuple(saved["learned"]["theta"]) != donor.feedback.learned().theta
    assert seen["periodic"] != list(donor.feedback.learned().theta)  # saved while running
    assert [p.name for p in tmp_path.iterdir()] == [FILENAME]
    assert state_line(status).startswith("loaded from the state file; the state on disk is ")
    line = state_line({"loaded": False, "why": "other models", "unsaved": True})
    assert line == (
        "cold start (other models); the last save FAILED (the daemon's log: feedback.state_unsaved)"
    )


def test_an_empty_state_path_is_a_config_error() -> None:
    from tailctl.config import ConfigError, from_dict

    with pytest.raises(ConfigError, match=r"ppc\.feedback_state: ' ' names no file"):
        from_dict({"ppc": {"feedback_state": " "}})


def test_a_busy_daemons_status_with_the_state_fits_one_signed_datagram(
    cfg: Config, models: Models, tmp_path: Path
) -> None:
    """The state's few bytes on top of everything else a busy daemon reports (mocap, a locked
    lap, a recorder, the live view, a refused file): still one STATUS reply."""
    from tailctl.daemon import Runtime
    from tailctl.daemon.runtime import recording_header
    from tailctl.net import protocol
    from tailctl.ppc.trajectories import circle
    from tailctl.telemetry.recorder import Recorder

    path = tmp_path / FILENAME
    path.write_text("{}")
    with SimRig(cfg) as rig:
        pipeline = pipeline_from_config(rig.cfg, models)
        memory = _memory(rig.cfg, pipeline, path)
        assert memory.load() is False
        name = tmp_path / "recordings" / "20261218T201700Z"
        recorder = Recorder(name, recording_header(rig.cfg), rate_hz=rig.cfg.control.rate_hz)
        runtime = Runtime(
            rig.cfg, rig.hardware, pipeline=pipeline, memory=memory, recorder=recorder
        )
        steps = LockStep(runtime.daemon, rig.twin.step)
        inputs = runtime.daemon.inputs
        inputs.put_command(Command.RESUME, steps.now)
        loop = circle(speed_mm_s=75.0)
        for i in range(700):
            inputs.put_targets(loop[(i + np.arange(16)) % len(loop)], steps.now, seq=i)
            inputs.put_mocap(tuple(rig.twin.tip_mm), steps.now)
            steps.tick()
        recorder.close()
        body = {"request_seq": 10**6, "net": runtime.server.counters(), **runtime.status()}
    fb = body["feedback"]
    assert fb["laps"]["locks"] == 1 and fb["state"] == {"loaded": False, "why": "corrupt"}
    body["viz"] = {"clients": 4, "sent": 10**7, "dropped": 10**5, "rejected": 100}
    reply = protocol.encode_status_reply(body, 1, 2, b"k" * 32)  # raises if it does not fit
    assert len(reply) <= protocol.MAX_DATAGRAM
