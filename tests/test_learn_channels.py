"""Any channel count end to end: a 3-channel CSV arm trains, exports and loads; the valve bank
(10 channels) refuses it by name; bad input is one line."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from tailctl.cli import main
from tailctl.learn.baseline import fit_fir, lagged
from tailctl.learn.export import _session, run_stream
from tailctl.ppc.models import load_net
from tailctl.ppc.pipeline import load_models


def _arm_csv(path: Path, seed: int, seconds: float = 40.0, rate_hz: float = 12.0) -> None:
    """A 3-input arm logged at 12 Hz: smooth random pressures, a lagged tip (any units)."""
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, seconds, 1 / rate_hz)
    p = 1.0 + 0.3 * np.sin(np.outer(t, rng.uniform(0.2, 1.5, 3)) + rng.uniform(0, 6, 3))
    tip = np.zeros((len(t), 2))
    for i in range(1, len(t)):
        tip[i] = 0.7 * tip[i - 1] + 0.3 * np.array([p[i, 0] - p[i, 1], p[i, 2] ** 2])
    rows = ["t,a,b,c,x,y"] + [
        ",".join(f"{v:.5f}" for v in (ti, *pi, *yi)) for ti, pi, yi in zip(t, p, tip, strict=True)
    ]
    path.write_text("\n".join(rows) + "\n")


def arm_dataset(d: Path, seeds: range, seconds: float = 40.0) -> Path:
    """One 12 Hz CSV run per seed in ``d`` → ``d/data.npz`` (the last run for test)."""
    files = []
    for k in seeds:
        _arm_csv(d / f"run{k}.csv", k, seconds)
        files.append(str(d / f"run{k}.csv"))
    out = d / "data.npz"
    args = ["dataset", "build", "--csv", *files, "--out", str(out), "--test-sets", "1"]
    args += ["--time-col", "t", "--pressure-cols", "a,b,c", "--tip-cols", "x,y"]
    assert main(args) == 0
    return out


@pytest.fixture(scope="module")
def arm_data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return arm_dataset(tmp_path_factory.mktemp("arm"), range(4))


def test_three_channel_fk_trains_exports_and_loads(arm_data, tmp_path, capsys):
    run, models = tmp_path / "run", tmp_path / "models"
    args = ["train", "fk", "--data", str(arm_data), "--run", str(run), "--hidden", "8"]
    args += ["--fc1", "8", "--max-epochs", "2", "--threads", "1"]
    assert main(args) == 0
    printed = capsys.readouterr().out
    assert "vs FIR" in printed and "ratio" in printed
    assert main(["export", "fk", "--run", str(run), "--out", str(models)]) == 0

    net = load_net(models, "fk")
    assert net.meta.inputs == ["p0_kpa", "p1_kpa", "p2_kpa"] and net.n_out == 2
    assert load_net(models, "fk", form="sequence").meta.channels == 3
    meta = json.loads((models / "fk.json").read_text())
    base = meta["baseline"]
    assert base["kind"] == "fir" and set(base["ratio"]) == {"y_mm", "z_mm"}
    for k in ("y_mm", "z_mm"):
        assert base["ratio"][k] == pytest.approx(meta["test_rmse"][k] / base["test_rmse"][k])
    # The loaded streaming graph runs on 3-channel rows from the zero state.
    y = run_stream(_session(models / "fk.onnx"), np.full((5, 3), 1.0), net.meta.state_size)
    assert y.shape == (5, 2) and np.all(np.isfinite(y))

    # The daemon's pipeline drives 10 valves: it refuses the net and says why.
    loaded = load_models(models, ("fk",))
    assert "fk" not in loaded.nets
    assert "3 pressure channels, the valve bank drives 10" in loaded.errors["fk"]


def test_export_without_checkpoint_is_one_line(tmp_path, capsys):
    (tmp_path / "run").mkdir()
    code = main(["export", "ik", "--run", str(tmp_path / "run"), "--out", str(tmp_path / "m")])
    err = capsys.readouterr().err
    assert code == 1 and err.count("\n") == 1 and "no checkpoint" in err


def test_train_on_a_file_that_is_not_a_data_set_is_one_line(tmp_path, capsys):
    bogus = tmp_path / "data.npz"
    bogus.write_text("not a data set")
    assert main(["train", "fk", "--data", str(bogus), "--run", str(tmp_path / "r")]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "not a tailctl data set" in err


def test_fir_baseline_recovers_a_known_filter() -> None:
    rng = np.random.default_rng(0)
    x = rng.normal(size=(2000, 2))
    y = (0.5 * x[:, :1] + np.concatenate([[[0.0]], 0.25 * x[:-1, 1:]])) + 3.0
    fir = fit_fir([(x, y)], taps=4, alpha=1e-9)
    assert np.max(np.abs(fir.predict(x) - y)[4:]) < 1e-4  # after the repeated first rows
    assert lagged(x[:3], 2).tolist() == [[*x[0], *x[0]], [*x[1], *x[0]], [*x[2], *x[1]]]
