"""Export: streaming ONNX equals the full-sequence ONNX, metadata matches the graph."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from tailctl.learn import export as ex
from tailctl.learn.nets import DEFAULT, TABLE_I, build
from tailctl.learn.train import TrainConfig, fit
from tailctl.ppc.lean import lean_net
from tailctl.ppc.metadata import MetadataError, ModelMetadata
from tailctl.ppc.models import load_net

torch.set_num_threads(1)


def _synthetic(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A lagged nonlinear pressure → tip response, so the net has memory to learn."""
    kpa = 101 + np.cumsum(rng.normal(0, 2, (n, 10)), axis=0).clip(-50, 50)
    w = rng.normal(0, 0.3, (10, 2))
    tip = np.zeros((n, 2))
    for i in range(1, n):
        tip[i] = 0.8 * tip[i - 1] + 0.2 * np.tanh((kpa[i] - 101) / 30) @ w * 40
    return kpa, tip


@pytest.fixture(scope="module")
def small_fk():
    rng = np.random.default_rng(0)
    x, y = _synthetic(1200, rng)
    spec = dataclasses.replace(DEFAULT["estimator"], hidden=12, fc1=10)  # with the play front end
    torch.manual_seed(0)
    net = build("fk", x, y, spec)
    fit(
        net,
        [(x[:1000], y[:1000])],
        [(x[1000:], y[1000:])],
        TrainConfig(max_epochs=2, stream_ticks=200, window_ticks=50, batch=4),
        log=lambda _m: None,
    )
    return net, x[1000:]


@pytest.fixture(scope="module")
def exported(small_fk, tmp_path_factory):
    net, x_test = small_fk
    out = tmp_path_factory.mktemp("models")
    meta = ex.export(
        net,
        "fk",
        out,
        x_test[:50],
        {"fingerprint": "sha256:test"},
        {"y_mm": 1.0, "z_mm": 1.0},
        [{"y_mm": 2.0, "z_mm": 3.0}],
        "tailctl test",
    )
    return out, meta, x_test


def test_streaming_onnx_equals_sequence_onnx_over_a_sequence(exported):
    out, meta, x_test = exported
    hidden = meta.state_size
    stream = ex.run_stream(ex._session(out / "fk.onnx"), x_test, hidden)
    whole = ex.run_sequence(ex._session(out / "fk.seq.onnx"), x_test, hidden)
    assert stream.shape == whole.shape == (200, 2)
    assert np.max(np.abs(stream - whole)) <= 1e-4
    # The carried state matters: every tick from the zero state gives something else.
    seq = ex._session(out / "fk.seq.onnx")
    stateless = np.concatenate([ex.run_sequence(seq, row[None], hidden) for row in x_test])
    assert np.max(np.abs(stateless - whole)) > 1e-2


_RUN_SEQUENCE = """
import sys
import numpy as np
import onnxruntime as ort
so = ort.SessionOptions()
so.log_severity_level = 2  # warnings and above: onnxruntime's default
sess = ort.InferenceSession(sys.argv[1], so, providers=["CPUExecutionProvider"])
n = int(sys.argv[2])
x = np.load(sys.argv[3]).astype(np.float32)[None]
state = {i.name: np.zeros((1, 1, n), np.float32) for i in sess.get_inputs()[1:]}
print(sess.run(None, {"x": x, **state})[0].shape)
"""


def test_the_sequence_graph_runs_without_onnxruntime_shape_warnings(exported, tmp_path):
    """The play front end's Loop once declared its carried output rank 3 while returning
    [1, P], and onnxruntime printed a `VerifyOutputSizes` warning on every tick of a run."""
    out, meta, x_test = exported
    np.save(tmp_path / "x.npy", x_test)
    args = [str(out / "fk.seq.onnx"), str(meta.state_size), str(tmp_path / "x.npy")]
    done = subprocess.run(
        [sys.executable, "-c", _RUN_SEQUENCE, *args], capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "(1, 200, 2)"
    assert "VerifyOutputSizes" not in done.stderr
    assert "[W:onnxruntime" not in done.stderr


def test_the_loop_carried_outputs_are_declared_as_their_inputs(exported):
    import onnx

    out, _, _ = exported
    loops = [n for n in onnx.load(str(out / "fk.seq.onnx")).graph.node if n.op_type == "Loop"]
    assert loops  # the play front end runs as a Loop over the sequence
    for node in loops:
        body = next(a.g for a in node.attribute if a.name == "body")
        for k in range(len(node.input) - 2):
            assert body.output[1 + k].type == body.input[2 + k].type


def test_metadata_describes_the_graph_and_the_runtime_accepts_it(exported):
    out, meta, _ = exported
    back = ModelMetadata.read(out / "fk.json")
    assert back == meta
    assert back.test_rmse == {"y_mm": 2.0, "z_mm": 3.0}
    assert back.onnx["stream_inputs"] == ["x", "h0", "c0"]
    back.check_files(out)
    loaded = load_net(out, "fk")
    # 12 LSTM units and the linear path's taps − 1 past cell inputs (each the 10 pressures
    # and a play operator per half-width on each).
    spec = DEFAULT["estimator"]
    assert loaded.state_shape == (1, 1, 12 + (spec.taps - 1) * 10 * (1 + len(spec.play)))
    assert back.architecture["play"] == list(DEFAULT["estimator"].play)


def test_corrupted_metadata_is_rejected_with_the_file_name(exported, tmp_path):
    out, _, _ = exported
    d = json.loads((out / "fk.json").read_text())
    d["normalisation"]["input_std"] = d["normalisation"]["input_std"][:3]
    bad = tmp_path / "fk.json"
    bad.write_text(json.dumps(d))
    with pytest.raises(MetadataError, match="input_std"):
        ModelMetadata.read(bad)


def test_export_verification_catches_a_graph_that_differs(small_fk, tmp_path):
    net, x_test = small_fk
    ex._export(net, tmp_path / "a.onnx", 1)
    ex._export(net, tmp_path / "a.seq.onnx", None)
    with torch.no_grad():
        net.fc2.bias += 0.01  # the torch net moves on, the files do not
    try:
        with pytest.raises(ex.ExportError, match="differs"):
            ex.verify(net, tmp_path / "a.onnx", tmp_path / "a.seq.onnx", x_test[:20])
    finally:
        with torch.no_grad():
            net.fc2.bias -= 0.01


def test_a_failed_export_leaves_no_model_files(small_fk, tmp_path, monkeypatch):
    net, x_test = small_fk
    monkeypatch.setattr(ex, "VERIFY_TOL", -1.0)  # no graph can pass
    with pytest.raises(ex.ExportError, match="differs"):
        ex.export(
            net,
            "fk",
            tmp_path,
            x_test[:20],
            {},
            {"y_mm": 1.0, "z_mm": 1.0},
            [{"y_mm": 1.0, "z_mm": 1.0}],
            "tailctl test",
        )
    assert list(tmp_path.iterdir()) == []


def test_gru_exports_with_hidden_state_only(tmp_path):
    rng = np.random.default_rng(1)
    kpa, tip = _synthetic(300, rng)
    spec = dataclasses.replace(TABLE_I["ik_gru"], hidden=6, fc1=5)
    net = build("ik_gru", tip, kpa, spec)
    meta = ex.export(
        net,
        "ik_gru",
        tmp_path,
        tip[:30],
        {"fingerprint": "x"},
        {"kpa": 1.0},
        [{"kpa": 1.0}],
        "tailctl test",
    )
    assert meta.onnx["stream_inputs"] == ["x", "h0"]
    sess = ex._session(tmp_path / "ik_gru.onnx")
    assert [i.name for i in sess.get_inputs()] == ["x", "h0"]
    # The paper's net keeps the exact graph the runtime folds for the fused PPC tick.
    assert lean_net(load_net(tmp_path, "ik_gru")) is not None
    a = ex.run_stream(sess, tip[:40], 6)
    b = ex.run_sequence(ex._session(tmp_path / "ik_gru.seq.onnx"), tip[:40], 6)
    assert np.max(np.abs(a - b)) <= 1e-4


def test_play_front_end_is_a_play_operator_carried_in_the_state():
    spec = dataclasses.replace(DEFAULT["estimator"], hidden=4, fc1=4, play=(0.5,))
    unit = np.array([[-1.0], [1.0]])  # mean 0, std 1: normalisation is the identity
    net = build("fk", unit, np.hstack([unit, unit]), spec)
    # Unit std: a half-width 0.5 band. Up to 2, back to 1.2: the operator stays at 1.7.
    x = torch.tensor([[[0.0], [2.0], [1.2]]])
    assert net._cell_inputs(x)[0, :, 1].tolist() == pytest.approx([0.0, 1.5, 1.5])
    # One tick at a time through the state gives the same as the whole sequence.
    state = net.zero_state(1)
    with torch.no_grad():
        whole, _ = net(x, net.zero_state(1))
        steps = []
        for t in range(3):
            y, state = net(x[:, t : t + 1], state)
            steps.append(y)
    assert torch.allclose(torch.cat(steps, 1), whole, atol=1e-6)
    assert float(state[0][0, 0, -1]) == pytest.approx(1.5)
    # What a training stream cut at row i starts from: the state after rows 0..i-1.
    assert net.play_history(x[0].numpy())[:, 0].tolist() == pytest.approx([0.0, 0.0, 1.5])


def test_the_linear_paths_ridge_penalty_is_the_one_that_validates_best():
    """Little noisy data and many FIR weights: the start is the penalty with the least
    validation loss, found as training does it, not the smallest penalty."""
    from tailctl.learn.train import RIDGE_ALPHAS, stream_mse

    rng = np.random.default_rng(5)
    x, y = _synthetic(700, rng)
    y = y + rng.normal(0, 8.0, y.shape)  # noise a 320-weight FIR would fit
    spec = dataclasses.replace(DEFAULT["estimator"], hidden=4, fc1=4)
    torch.manual_seed(0)
    net = build("estimator", x[:400], y[:400], spec)
    train, val = [(x[:400], y[:400])], [(x[400:], y[400:])]
    hist = fit(net, train, val, TrainConfig(max_epochs=0), log=lambda _m: None)
    probe = build("estimator", x[:400], y[:400], spec)
    scores = []
    for w, b in probe.linear_starts(train, RIDGE_ALPHAS):
        probe.set_linear(w, b)
        scores.append(stream_mse(probe, val, ()))
    best = int(np.argmin(scores))
    assert best != 0  # on this data the smallest penalty over-fits
    assert hist.best_val == pytest.approx(scores[best])
    w, _ = probe.linear_starts(train, [RIDGE_ALPHAS[best]])[0]
    np.testing.assert_allclose(net.linear.weight.detach().numpy(), w.numpy(), atol=1e-6)
