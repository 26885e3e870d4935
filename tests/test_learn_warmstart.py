"""Fine-tuning (`tailctl train NET --from DIR`): the shipped nets read back from their ONNX
graphs compute what the graphs compute; training starts from them and keeps the start unless
it does better; what cannot be started from is one line."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
import torch

from tailctl.cli import main
from tailctl.learn import warmstart
from tailctl.learn.pipeline import load_checkpoint
from tailctl.ppc.models import SHIPPED_MODELS, load_net


def _sequence_onnx(name: str, x: np.ndarray) -> np.ndarray:
    """The full-sequence export (a graph the reader never sees) over x [T, F]."""
    net = load_net(SHIPPED_MODELS, name, form="sequence")
    feeds = {i.name: np.zeros(net.state_shape, np.float32) for i in net.session.get_inputs()}
    feeds["x"] = x.astype(np.float32)[None]
    return net.session.run(["y"], feeds)[0][0].astype(np.float64)


@pytest.mark.parametrize("name", ["fk", "ik", "ik_gru", "pcomp"])
def test_a_shipped_net_read_back_computes_what_its_graph_does(name: str) -> None:
    torch.set_num_threads(1)
    seq = warmstart.from_models(SHIPPED_MODELS, name)
    rng = np.random.default_rng(3)
    mean, std = seq.x_mean.double().numpy(), seq.x_std.double().numpy()
    x = mean + std * np.sin(np.outer(np.arange(300) / 50.0, rng.uniform(0.5, 3.0, len(mean))))
    got, want = seq.run(x), _sequence_onnx(name, x)
    assert np.max(np.abs(got - want) / seq.y_std.double().numpy()) < 1e-4
    assert seq.spec.cell == ("gru" if name == "ik_gru" else "lstm")
    assert np.ptp(want, axis=0).min() > 0  # a real response, not a constant


def _tail_csv(path: Path, seed: int, seconds: float = 30.0) -> None:
    """Ten smooth pressure channels around the shipped nets' range, a tip that follows them."""
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, seconds, 0.02)
    p = 100.0 + 40.0 * np.sin(np.outer(t, rng.uniform(0.3, 1.2, 10)) + rng.uniform(0, 6, 10))
    drive = (p[:, :5].mean(1) - p[:, 5:].mean(1), p[:, ::2].mean(1) - p[:, 1::2].mean(1))
    tip = np.zeros((len(t), 2))
    for i in range(1, len(t)):
        tip[i] = 0.9 * tip[i - 1] + 0.1 * np.array(drive)[:, i] * 3.0
    cols = [f"p{k}" for k in range(10)]
    rows = [",".join(["t", *cols, "y", "z"])] + [
        ",".join(f"{v:.4f}" for v in (ti, *pi, *yi)) for ti, pi, yi in zip(t, p, tip, strict=True)
    ]
    path.write_text("\n".join(rows) + "\n")


def _csv_dataset(d: Path, writer, channels: int) -> Path:
    files = []
    for k in range(3):
        writer(d / f"set{k}.csv", k)
        files.append(str(d / f"set{k}.csv"))
    out = d / "data.npz"
    cols = ",".join(f"p{k}" for k in range(channels))
    args = ["dataset", "build", "--csv", *files, "--out", str(out), "--test-sets", "1"]
    assert main([*args, "--time-col", "t", "--pressure-cols", cols, "--tip-cols", "y,z"]) == 0
    return out


@pytest.fixture(scope="module")
def tail_data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _csv_dataset(tmp_path_factory.mktemp("tail"), _tail_csv, 10)


@pytest.mark.parametrize("name", ["fk", "ik"])
def test_fine_tuning_starts_from_the_shipped_net_and_keeps_it_unless_beaten(
    name: str, tail_data: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Both kinds of shipped net: the FK (play front end and linear path) and the IK (Table I's
    plain LSTM, whose read-out is refitted to the new data first)."""
    import json

    run = tmp_path / "run"
    args = ["train", name, "--data", str(tail_data), "--run", str(run), "--threads", "1"]
    assert main([*args, "--from", str(SHIPPED_MODELS), "--max-epochs", "3"]) == 0
    printed = capsys.readouterr().out
    start = re.search(rf"{name} epoch   0  the net fine-tuning starts from  val ([0-9.]+)", printed)
    assert start is not None, printed
    net, ck = load_checkpoint(run / f"{name}.pt")
    arch = json.loads((SHIPPED_MODELS / f"{name}.json").read_text())["architecture"]
    # The shipped net's sizes and front end, not the recipe's for a fresh net.
    assert (net.spec.hidden, net.spec.fc1) == (arch["hidden"], arch["fc1"])
    assert (list(net.spec.play), net.spec.taps) == (arch.get("play", []), arch.get("taps", 0))
    assert ck["history"]["best_val"] <= float(start.group(1)) + 1e-4
    assert f"--from {SHIPPED_MODELS}" in ck["command"]
    refit = re.search(
        rf"{name} epoch   0  read-out refitted to this data  val ([0-9.]+)  \((kept|not better)",
        printed,
    )
    assert (refit is not None) == (net.linear is None), printed
    kept = refit is not None and refit.group(2) == "kept"
    if kept:  # a better read-out (FC2 refitted) is the new start
        assert float(refit.group(1)) < float(start.group(1))
    shipped = warmstart.from_models(SHIPPED_MODELS, name).state_dict()
    moved = {
        k: float((v - shipped[k]).abs().max()) for k, v in net.state_dict().items() if v.numel()
    }
    if ck["history"]["best_epoch"] == 0:  # no epoch beat the start: it is what was kept
        assert all(v == 0.0 for k, v in moved.items() if not k.startswith("fc2."))
        assert (max(moved["fc2.weight"], moved["fc2.bias"]) > 0) == kept
    else:
        assert max(moved.values()) > 0.0


def _arm_csv(path: Path, seed: int) -> None:
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, 20.0, 0.02)
    p = 1.0 + 0.3 * np.sin(np.outer(t, rng.uniform(0.2, 1.5, 3)))
    rows = ["t,p0,p1,p2,y,z"] + [
        ",".join(f"{v:.5f}" for v in (ti, *pi, pi[0] - pi[1], pi[2] ** 2))
        for ti, pi in zip(t, p, strict=True)
    ]
    path.write_text("\n".join(rows) + "\n")


def _tamper_play_thresholds(onnx_path: Path, json_path: Path) -> None:
    """Doubles the graph's play thresholds and re-signs the file in its metadata."""
    import hashlib
    import json

    import onnx
    from onnx import numpy_helper

    model = onnx.load(str(onnx_path))
    for i, t in enumerate(model.graph.initializer):
        if t.name == "net.play_r":
            doubled = numpy_helper.to_array(t) * 2
            model.graph.initializer[i].CopyFrom(numpy_helper.from_array(doubled, t.name))
    onnx.save(model, str(onnx_path))
    meta = json.loads(json_path.read_text())
    meta["onnx"]["sha256"][onnx_path.name] = hashlib.sha256(onnx_path.read_bytes()).hexdigest()
    json_path.write_text(json.dumps(meta))


def test_what_cannot_be_started_from_is_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    arm = _csv_dataset(tmp_path, _arm_csv, 3)
    base = ["train", "fk", "--data", str(arm), "--threads", "1", "--max-epochs", "1"]
    # 10-channel shipped nets on a 3-channel arm
    assert main([*base, "--run", str(tmp_path / "a"), "--from", str(SHIPPED_MODELS)]) != 0
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "maps 10 → 2 features, this data set 3 → 2" in err, err
    # the estimator (play front end and linear path) is read back from its exported graph
    # as well as from its run folder, and both starts are the same net
    est = ["train", "estimator", "--data", str(arm), "--threads", "1", "--max-epochs", "1"]
    run, models = tmp_path / "run", tmp_path / "models"
    assert main([*est, "--run", str(run), "--hidden", "8", "--fc1", "8"]) == 0
    assert main(["export", "estimator", "--run", str(run), "--out", str(models)]) == 0
    capsys.readouterr()
    back, (trained, _) = (
        warmstart.from_models(models, "estimator"),
        load_checkpoint(run / "estimator.pt"),
    )
    x = np.random.default_rng(1).normal(1.0, 0.3, (120, 3))
    np.testing.assert_allclose(back.run(x), trained.run(x), atol=1e-4)
    assert back.spec.play == trained.spec.play and back.spec.taps == trained.spec.taps
    assert main([*est, "--run", str(tmp_path / "b"), "--from", str(models)]) == 0
    assert "estimator: fine-tuning" in capsys.readouterr().out
    assert main([*est, "--run", str(tmp_path / "c"), "--from", str(run)]) == 0
    assert "estimator: fine-tuning" in capsys.readouterr().out
    # a graph whose play thresholds are not its declared half-widths is refused in one line
    _tamper_play_thresholds(models / "estimator.onnx", models / "estimator.json")
    assert main([*est, "--run", str(tmp_path / "e"), "--from", str(models)]) != 0
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "play thresholds differ" in err, err
    assert main([*base, "--run", str(tmp_path / "d"), "--from", str(tmp_path / "none")]) != 0
    assert "neither fk.pt nor fk.json" in capsys.readouterr().err
