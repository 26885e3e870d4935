"""The ``paths`` protocol: random task-space paths through the open-loop PPC."""

from __future__ import annotations

import numpy as np
import pytest

from tailctl.config import Config
from tailctl.learn import paths
from tailctl.learn import protocol as pr
from tailctl.ppc.chain import net_stream
from tailctl.ppc.models import SHIPPED_MODELS
from tailctl.ppc.pipeline import load_models


def test_a_path_is_seeded_per_set_and_stays_in_reach():
    a = paths.random_path(2, 1, 3000)
    assert a.shape == (3000, 2)
    assert np.array_equal(a, paths.random_path(2, 1, 3000))
    assert not np.array_equal(a, paths.random_path(3, 1, 3000))
    assert not np.array_equal(a, paths.random_path(2, 2, 3000))
    assert np.allclose(a[0], 0.0, atol=1.0)  # it starts at the centre (a glide out of it)
    assert np.abs(a).max() <= paths.REACH_MM + 1e-9


def test_a_path_is_continuous_and_mixes_slow_and_fast_motion():
    speeds = []
    for index in range(6):
        a = paths.random_path(index, 0, 3000)
        step = np.linalg.norm(np.diff(a, axis=0), axis=1) / paths.TICK_S
        # No jumps: glides join the segments (a curve's own speed stays below ~300 mm/s).
        assert step.max() < 320.0
        speeds.append(step)
    s = np.concatenate(speeds)
    moving = s[s > 1.0]
    assert np.mean(moving < 25.0) > 0.1  # the quasi-static regime is well represented
    assert np.mean(moving > 60.0) > 0.1  # and so is tracking at speed


def test_the_schedule_is_the_open_loop_ppc_within_the_limits():
    cfg = Config()
    models = load_models(SHIPPED_MODELS)
    s = paths.paths_schedule(0, 0, 12, models, cfg)
    assert s.protocol == "paths" and s.ticks == 600 and s.setpoints.shape == (600, 10)
    assert s.setpoints.min() >= cfg.limits.min_kpa and s.setpoints.max() <= cfg.limits.max_kpa
    assert np.array_equal(s.cycle, np.arange(600) // 50)
    assert np.ptp(s.setpoints, axis=0).min() > 3.0  # every channel works


def test_the_set_points_make_the_nets_own_tail_follow_the_path_ahead():
    """Through the shipped FK (the nets' model of the tail) the set-points of tick i reach
    the target of tick i + ahead_ticks: the open-loop PPC's look-ahead, not a lagging copy."""
    cfg = Config()
    models = load_models(SHIPPED_MODELS)
    targets = paths.random_path(0, 0, 1500)
    fk = net_stream(models.nets["fk"])
    sp = paths.setpoints(targets, models, cfg)
    tip = np.array([fk.step({"x": p.astype(np.float32).reshape(1, 1, -1)})[0].ravel() for p in sp])
    k = cfg.ppc.ahead_ticks
    ahead = np.sqrt(((tip[100:-k] - targets[100 + k :]) ** 2).mean(axis=0))
    now = np.sqrt(((tip[100:] - targets[100:]) ** 2).mean(axis=0))
    assert np.all(ahead < 2.5) and np.all(targets.std(axis=0) > 10.0)
    assert np.all(now > 2 * ahead)


def test_the_models_free_schedule_maker_points_to_the_paths_one():
    with pytest.raises(ValueError, match=r"paths.*needs models.*paths_schedule"):
        pr.make_schedule("paths", 0)


def test_record_paths_on_the_twin_follows_the_chain_set_points(tmp_path):
    from tailctl.cli import main
    from tailctl.telemetry.recorder import read_recording

    out = tmp_path / "rec"
    args = ["record", "--sim", "--protocol", "paths", "--sets", "1", "--cycles", "6"]
    assert main([*args, "--seed", "1", "--out", str(out)]) == 0
    rec = read_recording(out / "set-00")
    assert rec.header["protocol"] == "paths" and len(rec) == 300
    expected = paths.paths_schedule(0, 1, 6, load_models(SHIPPED_MODELS), Config())
    assert np.allclose(rec.ticks["setpoint"][5:], expected.setpoints[5:], atol=1e-3)


def test_record_paths_names_models_that_cannot_run(tmp_path, capsys):
    from tailctl.cli import main

    cfg = tmp_path / "tailctl.yaml"
    cfg.write_text(f"ppc:\n  models_dir: {tmp_path / 'none'}\n")
    args = ["record", "--sim", "--protocol", "paths", "--sets", "1", "-c", str(cfg)]
    assert main([*args, "--out", str(tmp_path / "rec")]) == 2
    err = capsys.readouterr().err
    assert "record --protocol paths" in err and str(tmp_path / "none") in err
    assert not (tmp_path / "rec" / "set-00").exists()
