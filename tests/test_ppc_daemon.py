"""The PPC inside the daemon on the twin: real drivers, mock buses, lock-step; bad models."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from ppc_nets import export_set

from tailctl.config import Config, load, with_backend
from tailctl.control.safety import Command, State
from tailctl.control.valves import clamp_setpoints
from tailctl.daemon import Daemon, LockStep
from tailctl.ppc.pipeline import Pipeline, load_models, pipeline_or_reason
from tailctl.ppc.stream import StreamingSession
from tailctl.sim import SimRig


@pytest.fixture(scope="module")
def good(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return export_set(tmp_path_factory.mktemp("models"))


def _cfg(models: Path) -> Config:
    cfg = with_backend(load(None), "mock")
    return dataclasses.replace(cfg, ppc=dataclasses.replace(cfg.ppc, models_dir=str(models)))


def _circle(n: int) -> np.ndarray:
    k = np.arange(n) / 20
    return np.stack((50 * np.cos(k), 50 * np.sin(k)), axis=1)


def _damage(d: Path, how: str) -> str:
    """Break the P-comp net one way; returns what the error must mention."""
    if how == "missing":
        (d / "pcomp.onnx").unlink()
        return "pcomp.onnx: ONNX file missing"
    if how == "corrupt":
        (d / "pcomp.onnx").write_bytes(b"\x08\x07garbage")
        return "pcomp.onnx: sha256 differs"
    meta = json.loads((d / "pcomp.json").read_text())
    meta["normalisation"]["input_std"][0] *= 3
    (d / "pcomp.json").write_text(json.dumps(meta))
    return "normalisation.input_std of the metadata is not in the graph"


@pytest.mark.parametrize("how", ["missing", "corrupt", "mismatched"])
def test_bad_model_at_start_refuses_target_mode_and_pressure_still_works(
    good: Path, tmp_path: Path, how: str
) -> None:
    d = Path(shutil.copytree(good, tmp_path / "m"))
    expected = _damage(d, how)
    cfg = _cfg(d)
    pipeline, why_not = pipeline_or_reason(cfg)  # what `tailctl run` does at start
    assert pipeline is None
    assert (
        why_not is not None
        and f"mode {cfg.ppc.mode} unavailable" in why_not
        and expected in why_not
    )
    with SimRig(cfg) as rig:
        daemon = Daemon(rig.cfg, rig.hardware, pipeline=None)
        daemon.inputs.ppc_unavailable = why_not
        steps = LockStep(daemon, rig.twin.step)
        daemon.inputs.put_command(Command.RESUME, steps.now)
        assert daemon.inputs.put_targets(_circle(5), steps.now) is False
        assert daemon.inputs.refused["no-ppc"] == 1
        want = np.full(10, 125.0)
        for _ in range(150):
            daemon.inputs.put_pressure(want, steps.now)
            record = steps.tick()
    assert record.state is State.RUN and record.mode == "pressure"
    assert np.all(np.abs(rig.twin.pressures_kpa - want) < cfg.control.deadband_kpa + 1.0)


def _fk_stream(models, name: str = "estimator") -> StreamingSession:  # type: ignore[no-untyped-def]
    fk = models.nets[name]
    return StreamingSession(
        fk.session,
        dict(zip(fk.state_inputs, fk.state_outputs, strict=True)),
        dict.fromkeys(fk.state_inputs, fk.state_shape),
        ["y"],
    )


@pytest.mark.parametrize("mode", ["ppc", "ppc-ikp"])
def test_daemon_setpoints_are_the_pipeline_outputs(good: Path, mode: str) -> None:
    """TARGET chunks → the daemon's buffer → PPC → clamped set-points, tick for tick, and the
    telemetry estimate is the estimator net of the measured pressures."""
    cfg = _cfg(good)
    models = load_models(good)
    reference = Pipeline(models, mode, cfg.limits.min_kpa, cfg.limits.max_kpa)
    fk = _fk_stream(models)
    traj = _circle(80)
    la = reference.lookahead
    with SimRig(cfg) as rig:
        daemon = Daemon(
            rig.cfg,
            rig.hardware,
            pipeline=Pipeline(models, mode, cfg.limits.min_kpa, cfg.limits.max_kpa),
        )
        steps = LockStep(daemon, rig.twin.step)
        daemon.inputs.put_command(Command.RESUME, steps.now)
        for i in range(60):
            daemon.inputs.put_targets(traj[i : i + la + 5], steps.now, seq=i)
            record = steps.tick()
            want = reference.step(i, traj[i], traj[i + la]).p_cp
            assert record.state is State.RUN
            assert record.target == pytest.approx(tuple(traj[i]))
            np.testing.assert_allclose(
                record.setpoints, clamp_setpoints(want, cfg.limits), atol=1e-4
            )
            (est,) = fk.step({"x": record.kpa.astype(np.float32).reshape(1, 1, -1)})
            np.testing.assert_allclose(record.estimate, est.ravel(), atol=1e-4)


def test_resume_after_hold_restarts_the_streaming_state(good: Path) -> None:
    cfg = _cfg(good)
    models = load_models(good)
    traj = _circle(200)
    with SimRig(cfg) as rig:
        daemon = Daemon(
            rig.cfg,
            rig.hardware,
            pipeline=Pipeline(models, "ppc", cfg.limits.min_kpa, cfg.limits.max_kpa),
        )
        steps = LockStep(daemon, rig.twin.step)
        daemon.inputs.put_command(Command.RESUME, steps.now)
        for i in range(30):
            daemon.inputs.put_targets(traj[i : i + 5], steps.now)
            steps.tick()
        for _ in range(10):  # targets stop: the daemon holds
            record = steps.tick()
        assert record.state is State.HOLD
        daemon.inputs.put_command(Command.RESUME, steps.now)
        fresh = Pipeline(models, "ppc", cfg.limits.min_kpa, cfg.limits.max_kpa)
        for k in range(20):
            daemon.inputs.put_targets(traj[100 + k : 105 + k], steps.now)
            record = steps.tick()
            assert record.state is State.RUN
            want = fresh.step(k, traj[100 + k], traj[100 + k]).p_cp
            np.testing.assert_allclose(
                record.setpoints, clamp_setpoints(want, cfg.limits), atol=1e-4
            )
