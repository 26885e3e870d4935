"""ΔP targets (paper §III.D): bounded by 50 kPa and lowering the FK tracking loss on every
trajectory family, on a small instance with nets trained here on a synthetic tail."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from tailctl.learn import pcomp
from tailctl.learn.nets import TABLE_I, build
from tailctl.learn.train import TrainConfig, fit

torch.set_num_threads(1)


def _synthetic_tail(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Random pressure steps and a tip that follows a saturating map of them with a lag."""
    levels = rng.uniform(50, 150, (n // 25 + 1, 10))
    kpa = np.repeat(levels, 25, axis=0)[:n]
    w = rng.normal(0, 1.0, (10, 2))
    w -= w.mean(axis=0)
    tip = np.zeros((n, 2))
    for i in range(1, n):
        tip[i] = 0.85 * tip[i - 1] + 0.15 * 30 * np.tanh((kpa[i] - 100) / 40) @ w / 3
    return kpa, tip


@pytest.fixture(scope="module")
def nets():
    rng = np.random.default_rng(0)
    kpa, tip = _synthetic_tail(3000, rng)
    cfg = TrainConfig(max_epochs=4, stream_ticks=250, window_ticks=50, batch=8)
    torch.manual_seed(0)
    fk = build("fk", kpa, tip, dataclasses.replace(TABLE_I["fk"], hidden=16, fc1=12))
    fit(fk, [(kpa[:2500], tip[:2500])], [(kpa[2500:], tip[2500:])], cfg, log=lambda _m: None)
    ik = build("ik", tip, kpa, dataclasses.replace(TABLE_I["ik"], hidden=16, fc1=12))
    fit(ik, [(tip[:2500], kpa[:2500])], [(tip[2500:], kpa[2500:])], cfg, log=lambda _m: None)
    return fk, ik, pcomp.Workspace.from_tips(tip)


def test_trajectories_cover_every_family_inside_the_workspace(nets):
    _, _, ws = nets
    trajs = pcomp.make_trajectories(16, 120, ws, seed=3)
    assert set(trajs.family) == set(range(len(pcomp.FAMILIES)))
    dist = np.linalg.norm(trajs.targets - np.asarray(ws.centre), axis=2)
    assert dist.max() <= ws.radius_mm + 1e-6
    slow = trajs.speed < 20
    assert np.all((trajs.speed[slow] >= 12) & (trajs.speed[slow] <= 17))
    assert np.all((trajs.speed[~slow] >= 60) & (trajs.speed[~slow] <= 85))
    step = np.linalg.norm(np.diff(trajs.targets, axis=1), axis=2) / 0.02
    for k in range(len(trajs.targets)):
        moving = step[k][step[k] > 1.0]  # slow polygons also dwell at their points
        assert np.median(moving) == pytest.approx(trajs.speed[k], rel=0.1)
    dwelling = (step < 1e-9).mean(axis=1)
    polygons = np.isin(trajs.family, [1, 2])
    assert np.all(dwelling[polygons & slow] > 0.2) and np.all(dwelling[~slow] == 0)


def test_delta_p_is_bounded_and_lowers_the_loss_on_every_family(nets):
    fk, ik, ws = nets
    trajs = pcomp.make_trajectories(8, 100, ws, seed=1)
    result = pcomp.delta_p_targets(fk, ik, trajs, batch=8, epochs=30, log=lambda _m: None)
    assert np.abs(result.dp).max() <= pcomp.MAX_DP_KPA + 1e-4
    assert np.all(result.p_md + result.dp >= 40.0 - 1e-4)
    assert np.all(result.p_md + result.dp <= 210.0 + 1e-4)
    for k, family in enumerate(pcomp.FAMILIES):
        mine = trajs.family == k
        assert result.loss_end[mine].mean() < 0.8 * result.loss_start[mine].mean(), family
    # E_T is the P-comp input: target minus FK of the uncorrected IK pressures.
    t_md = pcomp.run_batch(fk, pcomp.run_batch(ik, trajs.targets)).numpy()
    assert np.allclose(result.error, trajs.targets - t_md, atol=1e-3)


def test_a_tight_bound_is_respected_even_when_the_optimum_lies_beyond_it(nets):
    fk, ik, ws = nets
    trajs = pcomp.make_trajectories(4, 60, ws, seed=2)
    target = torch.as_tensor(trajs.targets, dtype=torch.float32)
    p_md = pcomp.run_batch(ik, target)
    dp, start, end, ran = pcomp.optimise_batch(
        fk, p_md, target, (40.0, 210.0), max_dp=2.0, epochs=20
    )
    assert float(dp.abs().max()) <= 2.0 + 1e-6
    assert float(dp.abs().max()) == pytest.approx(2.0, abs=1e-3)  # the bound is active
    assert ran == 20 and float(end.mean()) < float(start.mean())


def test_pcomp_training_stops_at_its_epoch_cap(nets, tmp_path):
    """P-comp trains at most `PcompConfig.max_epochs` however long the others may train:
    trained to its validation optimum it tracked worse in closed loop (docs/results.md)."""
    from tailctl.learn import pipeline
    from tailctl.learn.dataset import Dataset, SetData

    fk, ik, _ = nets
    rng = np.random.default_rng(5)
    sets = []
    for k in range(3):
        kpa, tip = _synthetic_tail(400, rng)
        sets.append(SetData(f"set-{k}", kpa, tip, np.full_like(kpa, np.nan)))
    pipeline.save_checkpoint(tmp_path / "ik.pt", ik, {"name": "ik"})
    cfg = TrainConfig(max_epochs=50, patience=50, stream_ticks=32, window_ticks=32, batch=8)
    pcfg = pipeline.PcompConfig(trajectories=6, ticks=64, dp_epochs=3, max_epochs=2)
    small = dataclasses.replace(TABLE_I["pcomp"], hidden=8, fc1=8)
    info = pipeline.train_pcomp(
        Dataset(sets, test=[2]), tmp_path, cfg, pcfg, "test", small, lambda _m: None, fk=fk
    )
    assert info["history"]["epochs"] == 2
    assert pipeline.PcompConfig().max_epochs == 25
