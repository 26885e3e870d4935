"""P-comp fitted through the frozen FK (paper §III.D, `tailctl.learn.pcomp`): on a small
instance with nets trained here on a synthetic tail, the net and its FIR each leave less tip
error through the FK than the IK alone, within the pressure and ΔP bounds."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from tailctl.learn import pcomp
from tailctl.learn.nets import TABLE_I, SeqNet, build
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


def _split(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fit, validation and test trajectories; the last two hold one of each family."""
    idx = np.arange(n)
    return idx[: n - 8], idx[n - 8 : n - 4], idx[n - 4 :]


def _compensator(s: pcomp.Streams) -> SeqNet:
    from tailctl.learn import pipeline

    small = dataclasses.replace(TABLE_I["pcomp"], hidden=12, fc1=8)
    return pipeline.compensator_net(s, small, 0.1)


def test_the_net_and_its_fir_each_track_better_than_the_ik_alone(nets):
    fk, ik, ws = nets
    s = pcomp.ik_streams(fk, ik, pcomp.make_trajectories(24, 150, ws, seed=1))
    fit_i, val_i, test_i = _split(24)
    cfg = pcomp.ThroughFk(lr=0.03, batch=4, max_epochs=15, patience=15)
    net = _compensator(s)
    comp = pcomp.net_compensator(net)
    # A fresh P-comp starts as no compensation.
    assert float(comp(s.error).detach().abs().max()) == 0.0
    fir = pcomp.FirCompensator(32, net.x_mean, net.x_std, net.y_std)
    alone = pcomp.tracking_mm(fk, s, test_i, None, cfg)
    for module, c in ((net, comp), (fir, fir)):
        hist = pcomp.fit_through_fk(module, c, fk, s, fit_i, val_i, cfg, log=lambda _m: None)
        assert hist.best_epoch > 0
        assert np.all(pcomp.tracking_mm(fk, s, test_i, c, cfg) < 0.9 * alone)
    # E_T is the P-comp input: target minus FK of the uncorrected IK pressures.
    t_md = pcomp.run_batch(fk, pcomp.run_batch(ik, s.targets))
    assert torch.allclose(s.error, s.targets - t_md, atol=1e-4)


def test_the_best_validation_state_is_the_one_kept(nets):
    """Far too fast a rate wrecks the net after its best epoch; what is left is that best."""
    fk, ik, ws = nets
    s = pcomp.ik_streams(fk, ik, pcomp.make_trajectories(12, 100, ws, seed=4))
    fit_i, val_i, _ = _split(12)
    cfg = pcomp.ThroughFk(lr=0.5, batch=2, max_epochs=6, patience=6)
    net = _compensator(s)
    comp = pcomp.net_compensator(net)
    hist = pcomp.fit_through_fk(net, comp, fk, s, fit_i, val_i, cfg, log=lambda _m: None)
    assert max(hist.val) > hist.best_val
    t_norm = fk.normalise_y(s.targets[val_i])
    with torch.no_grad():
        yn, _ = pcomp._compensated_tip(fk, s, val_i, comp, cfg)
    assert float(((yn - t_norm) ** 2).mean()) == pytest.approx(hist.best_val, rel=1e-5)


def test_pressures_stay_inside_their_limits_and_the_dp_bound(nets):
    fk, ik, ws = nets
    s = pcomp.ik_streams(fk, ik, pcomp.make_trajectories(4, 60, ws, seed=2))
    idx = np.arange(4)
    seen: list[torch.Tensor] = []

    def spy(p: torch.Tensor) -> torch.Tensor:
        seen.append(p.detach().clone())
        return p

    cfg = pcomp.ThroughFk(max_dp=2.0, p_limits=(60.0, 140.0))
    original = fk.normalise_x
    fk.normalise_x = lambda p: original(spy(p))  # type: ignore[method-assign]
    try:
        pcomp._compensated_tip(fk, s, idx, lambda e: torch.full((*e.shape[:2], 10), 1e3), cfg)
    finally:
        fk.normalise_x = original  # type: ignore[method-assign]
    p = seen[0]
    assert float(p.min()) >= 60.0 - 1e-4 and float(p.max()) <= 140.0 + 1e-4
    inside = (s.p_md > 62.0) & (s.p_md < 138.0)
    assert torch.allclose((p - s.p_md)[inside], torch.tensor(2.0), atol=1e-4)


def test_the_penalty_keeps_the_correction_small(nets):
    fk, ik, ws = nets
    s = pcomp.ik_streams(fk, ik, pcomp.make_trajectories(12, 100, ws, seed=6))
    fit_i, val_i, test_i = _split(12)
    rms = []
    for penalty in (0.0, 300.0):
        cfg = pcomp.ThroughFk(lr=0.01, batch=4, max_epochs=6, patience=6, penalty=penalty)
        net = _compensator(s)
        fir = pcomp.FirCompensator(32, net.x_mean, net.x_std, net.y_std)
        pcomp.fit_through_fk(fir, fir, fk, s, fit_i, val_i, cfg, log=lambda _m: None)
        with torch.no_grad():
            rms.append(float(fir(s.error[test_i]).pow(2).mean().sqrt()))
    assert rms[1] < 0.5 * rms[0]


def test_pcomp_training_stops_at_its_epoch_cap(nets, tmp_path):
    """P-comp trains at most its own cap (`ThroughFk.max_epochs`, part of `train all`'s
    budget) however long the other nets may train, and reports the tip through the FK."""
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
    pcfg = pipeline.PcompConfig(
        trajectories=6, ticks=64, through_fk=pcomp.ThroughFk(batch=2, max_epochs=2, patience=50)
    )
    small = dataclasses.replace(TABLE_I["pcomp"], hidden=8, fc1=8)
    info = pipeline.train_pcomp(
        Dataset(sets, test=[2]), tmp_path, cfg, pcfg, "test", small, lambda _m: None, fk=fk
    )
    assert info["history"]["epochs"] == 2
    assert pipeline.PcompConfig().through_fk.max_epochs == 25
    assert set(info["test_rmse_sets"][0]) == {"y_mm", "z_mm"}
    assert set(info["baseline"]["ratio"]) == {"y_mm", "z_mm"}
    sim = info["data"]["fk_sim"]
    assert set(sim) == {"ik_only_mm", "fir_mm", "ppc_mm"}


def test_pressures_in_other_units_are_not_clamped_to_the_tails_kpa_limits(tmp_path):
    """A data set of another device (pressures near 1, not 40–210 kPa): the limits widen to
    what was recorded, so P-comp's figures are of its compensation, not of a clamp."""
    from tailctl.learn import pipeline
    from tailctl.learn.dataset import Dataset, SetData

    rng = np.random.default_rng(8)
    cfg = TrainConfig(max_epochs=3, stream_ticks=250, window_ticks=50, batch=8)
    sets = []
    for k in range(3):
        kpa, tip = _synthetic_tail(1000, rng)
        sets.append(SetData(f"set-{k}", kpa / 100.0, tip, np.full_like(kpa, np.nan)))
    kpa, tip = sets[0].kpa, sets[0].tip
    small = {"hidden": 16, "fc1": 12}
    torch.manual_seed(0)
    fk = build("fk", kpa, tip, dataclasses.replace(TABLE_I["fk"], **small))
    fit(fk, [(kpa, tip)], [(sets[1].kpa, sets[1].tip)], cfg, log=lambda _m: None)
    ik = build("ik", tip, kpa, dataclasses.replace(TABLE_I["ik"], **small))
    fit(ik, [(tip, kpa)], [(sets[1].tip, sets[1].kpa)], cfg, log=lambda _m: None)
    pipeline.save_checkpoint(tmp_path / "ik.pt", ik, {"name": "ik"})
    through = pcomp.ThroughFk(batch=4, max_epochs=2)
    pcfg = pipeline.PcompConfig(trajectories=12, ticks=100, through_fk=through)
    info = pipeline.train_pcomp(
        Dataset(sets, test=[2]), tmp_path, cfg, pcfg, "test", None, lambda _m: None, fk=fk
    )
    sim = info["data"]["fk_sim"]
    for axis in ("y_mm", "z_mm"):
        assert sim["ppc_mm"][axis] <= 1.05 * sim["ik_only_mm"][axis]
