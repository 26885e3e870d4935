"""The pressure directions a tip shows: found from data, used by the IK family's loss, and
the floor and the task-space figures every IK report carries."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from tailctl.cli import main
from tailctl.learn import observable, pipeline
from tailctl.learn.dataset import Dataset, SetData
from tailctl.learn.nets import DEFAULT, NetSpec, build
from tailctl.learn.train import TrainConfig, fit, stream_mse
from tailctl.ppc.models import SHIPPED_MODELS

GAIN = np.array([[1.0, 0.0], [0.5, 1.0], [0.0, -1.0], [-0.5, 0.5], [0.0, 0.0], [0.2, 0.0]])


def _outside(basis: np.ndarray, vectors: np.ndarray) -> float:
    """How much of ``vectors`` lies off the span of ``basis`` (relative norm)."""
    off = vectors - basis @ (basis.T @ vectors)
    return float(np.linalg.norm(off) / np.linalg.norm(vectors))


def test_tip_directions_span_the_pressures_that_move_the_tip() -> None:
    rng = np.random.default_rng(0)
    kpa = 100 + 20 * rng.normal(size=(4000, 6))
    tip = kpa @ GAIN + 0.1 * rng.normal(size=(4000, 2))
    basis = observable.tip_directions(kpa, tip)
    assert basis.shape == (6, 2)
    assert np.allclose(basis.T @ basis, np.eye(2), atol=1e-9)
    assert _outside(basis, GAIN) < 1e-3
    # A direction that does not move the tip is orthogonal to the basis.
    still = np.linalg.svd(GAIN.T)[2][-1]
    assert np.linalg.norm(basis.T @ still) < 1e-3


def test_directions_in_scaled_units_are_the_scaled_gain() -> None:
    rng = np.random.default_rng(1)
    scale = np.array([1.0, 2.0, 5.0, 0.5, 1.0, 3.0])
    kpa = 100 + scale * rng.normal(size=(4000, 6))
    tip = kpa @ GAIN
    basis = observable.tip_directions(kpa, tip, scale)
    # tip = (kpa / scale) · (scale · G): in scaled units the gain is diag(scale) · G.
    assert _outside(basis, scale[:, None] * GAIN) < 1e-3
    assert _outside(observable.tip_directions(kpa, tip), scale[:, None] * GAIN) > 0.05


def test_loss_matrix_keeps_the_seen_error_and_scales_the_rest() -> None:
    basis = np.linalg.qr(GAIN)[0]
    m = observable.loss_matrix(basis, 0.1)
    seen = basis @ np.array([0.3, -2.0])
    hidden = np.linalg.svd(GAIN.T)[2][-1]
    assert np.allclose(seen @ m, seen)
    assert np.allclose(hidden @ m, 0.1 * hidden)
    assert np.allclose(observable.loss_matrix(basis, 1.0), np.eye(6))


def test_unseen_spread_is_what_the_tip_cannot_show() -> None:
    rng = np.random.default_rng(2)
    basis = np.linalg.qr(GAIN)[0]
    hidden = np.linalg.svd(GAIN.T)[2][-1]  # one unit direction the tip does not see
    mean = np.full(6, 120.0)
    seen_part = rng.normal(size=(5000, 2)) @ basis.T * 30.0
    hidden_part = np.outer(rng.normal(size=5000) * 8.0, hidden)
    only_seen = mean + seen_part
    assert observable.unseen_spread([only_seen], mean, basis) < 1e-9
    both = [
        mean + seen_part[:2500] + hidden_part[:2500],
        mean + seen_part[2500:] + hidden_part[2500:],
    ]
    # A spread of 8 kPa along one unit direction is 8 / √6 per channel.
    assert observable.unseen_spread(both, mean, basis) == pytest.approx(8 / np.sqrt(6), rel=0.03)


def _tail_sets(n_sets: int = 4, ticks: int = 600) -> Dataset:
    """Six channels; the tip follows two pressure directions with a lag, and the pressures
    also wander along a direction the tip does not see (std 6 kPa)."""
    rng = np.random.default_rng(3)
    hidden = np.linalg.svd(GAIN.T)[2][-1]
    sets = []
    for k in range(n_sets):
        t = np.arange(ticks) * 0.02
        drive = np.stack([np.sin(0.9 * t + k), np.cos(1.7 * t + 2 * k)], axis=1)
        wander = np.cumsum(rng.normal(size=ticks))
        wander = 6.0 * (wander - wander.mean()) / wander.std()
        kpa = 120 + 25 * drive @ np.linalg.pinv(GAIN) + np.outer(wander, hidden)
        tip = np.zeros((ticks, 2))
        for i in range(1, ticks):
            tip[i] = 0.8 * tip[i - 1] + 0.2 * (kpa[i] - 120) @ GAIN
        sets.append(SetData(f"set-{k:02d}", kpa, tip, np.full_like(kpa, np.nan)))
    return Dataset(sets, test=[n_sets - 1], pressure_names=[f"p{i}_kpa" for i in range(6)])


SMALL = TrainConfig(max_epochs=3, stream_ticks=200, window_ticks=50, max_seconds=30.0)


def test_ik_report_carries_its_floor_and_its_task_space_figures(tmp_path: Path) -> None:
    torch.set_num_threads(1)
    ds = _tail_sets()
    said: list[str] = []
    fk_spec = NetSpec(8, 8, 0.01)
    pipeline.train_recorded("fk", ds, tmp_path, SMALL, "test", fk_spec, said.append)
    ik_spec = NetSpec(8, 8, 0.01, unseen_weight=0.1)
    info = pipeline.train_recorded("ik", ds, tmp_path, SMALL, "test", ik_spec, said.append)
    assert any("loss weight 0.1" in line for line in said)
    assert any("floor" in line and "tip through the FK" in line for line in said)
    base = info["baseline"]
    # The test set wanders 6 kPa along one direction out of six: 6 / √6 per channel (the
    # static fit's directions are estimated, so the figure is close, not exact).
    assert base["unseen_kpa"] == pytest.approx(6 / np.sqrt(6), rel=0.1)
    ts = base["task_space"]  # scored through the run's FK, trained first
    for key in ("net_mm", "fir_mm", "recorded_mm"):
        assert all(np.isfinite(v) and v > 0 for v in ts[key].values())
    for axis in ("y_mm", "z_mm"):
        assert ts["ratio"][axis] == pytest.approx(ts["net_mm"][axis] / ts["fir_mm"][axis])


def test_the_weighted_loss_is_what_training_scores() -> None:
    """Validation under a loss matrix that ignores an output does not see that output."""
    torch.manual_seed(0)
    ds = _tail_sets(n_sets=2, ticks=200)
    x, y = ds.sets[0].tip, ds.sets[0].kpa
    net = build("ik", x, y, NetSpec(4, 4, 0.01))
    keep_first = np.zeros((6, 6))
    keep_first[0, 0] = 1.0
    noisy = y.copy()
    noisy[:, 1:] += 50.0  # wrong everywhere but output 0
    w = torch.as_tensor(keep_first, dtype=torch.float32)
    assert stream_mse(net, [(x, noisy)], weight=w) == pytest.approx(
        stream_mse(net, [(x, y)], weight=w)
    )
    assert stream_mse(net, [(x, noisy)]) > 10 * stream_mse(net, [(x, y)])
    hist = fit(net, [(x, y)], [(x, noisy)], SMALL, lambda _: None, "ik", (), keep_first)
    assert np.isfinite(hist.best_val) and hist.best_val < 5.0  # the 50 kPa offsets unseen


def test_default_ik_family_weights_the_unseen_directions() -> None:
    for name in ("ik", "ikp", "ik_gru"):
        assert DEFAULT[name].unseen_weight < 1.0
    assert DEFAULT["fk"].unseen_weight == 1.0


def test_train_all_refuses_an_outside_fk(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    ds = _tail_sets(n_sets=2, ticks=100)
    data = tmp_path / "d.npz"
    ds.save(data)
    code = main(["train", "all", "--data", str(data), "--run", str(tmp_path), "--fk", "models"])
    assert code == 2
    assert "--fk is for one net" in capsys.readouterr().err


def test_an_fk_of_another_channel_count_is_one_line(tmp_path: Path, capsys) -> None:
    ds = _tail_sets(n_sets=2, ticks=100)  # six channels; the shipped FK takes ten
    data = tmp_path / "d.npz"
    ds.save(data)
    args = ["train", "ik", "--data", str(data), "--run", str(tmp_path), "--fk", str(SHIPPED_MODELS)]
    assert main(args) == 2
    assert "its FK takes 10 pressures" in capsys.readouterr().err
