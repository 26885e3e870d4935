"""Export a trained `SeqNet` to ONNX (streaming and full-sequence forms) with its metadata.

Both forms come from one wrapper whose state is an explicit input and output, so the
streaming graph is the sequence graph at T = 1. Export checks itself: onnxruntime must
reproduce PyTorch to within 1e-4 (in units of each output's training std) for a streamed run
of 200 ticks and for a whole sequence, or the export fails and leaves no model files. The
metadata format is `tailctl.ppc.metadata`.
"""

from __future__ import annotations

import datetime as dt
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import onnxruntime as ort
import torch
from torch import nn

from tailctl import __version__
from tailctl.learn.nets import SeqNet
from tailctl.ppc import metadata as md

OPSET = 17
#: float32 LSTMs drift from PyTorch by ~1e-5 std over 200 ticks (measured: P-comp on 51 sets,
#: 1.9e-5); a wrong graph differs by orders more, and the nets' errors are ~0.1–1 std.
VERIFY_TOL = 1e-4

ROLES = {
    "fk": "forward kinematics: chamber pressures (kPa abs) -> tip Y, Z (mm)",
    "estimator": "tip estimate: measured chamber pressures (kPa abs) -> tip Y, Z (mm)",
    "ik": "inverse kinematics: tip target Y, Z (mm) -> chamber pressures (kPa abs)",
    "ikp": "inverse kinematics with look-ahead: target 10 ticks ahead -> pressures now",
    "ik_gru": "inverse kinematics, GRU cell (paper §IV.D comparison)",
    "pcomp": "pressure compensation: tip error target - FK(P_md) (mm) -> dP (kPa)",
}


class ExportError(md.MetadataError):
    """The exported graph does not reproduce the PyTorch net (so no valid model files)."""


class _Graph(nn.Module):
    """State in, state out, physical units: the DESIGN §5 interface."""

    def __init__(self, net: SeqNet) -> None:
        super().__init__()
        self.net = net

    def forward(self, x: torch.Tensor, *state: torch.Tensor) -> tuple[torch.Tensor, ...]:
        y, new_state = self.net(x, tuple(state))
        return (y, *new_state)


def _io_names(cell: str) -> tuple[list[str], list[str]]:
    if cell == "lstm":
        return ["x", "h0", "c0"], ["y", "h1", "c1"]
    return ["x", "h0"], ["y", "h1"]


def _export(net: SeqNet, path: Path, steps: int | None) -> None:
    ins, outs = _io_names(net.spec.cell)
    sample = (torch.zeros(1, steps or 4, net.n_in), *net.zero_state(1))
    axes = None if steps else {"x": {1: "T"}, "y": {1: "T"}}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            _Graph(net).eval(),
            sample,
            str(path),
            input_names=ins,
            output_names=outs,
            dynamic_axes=axes,
            opset_version=OPSET,
            dynamo=False,
        )
    # The play front end's Loop hides the state width from shape inference: state it.
    model = onnx.load(str(path))
    for value in model.graph.output[1:]:
        value.type.tensor_type.shape.dim[2].dim_value = net.state_size
    _carried_shapes(model.graph)
    onnx.save(model, str(path))


def _carried_shapes(graph: onnx.GraphProto) -> int:
    """Declare each Loop body's carried outputs with the shape of its carried inputs.

    The legacy exporter gives the play operators' carried ``z`` of a full-sequence graph a
    rank-3 shape of unknowns while each iteration returns [1, P], and onnxruntime then warns
    (``VerifyOutputSizes``) on every iteration of every run: thousands of lines for a long
    sequence. A carried value keeps its shape from one iteration to the next, so its input's
    shape is the right declaration. Returns how many outputs were restated.
    """
    fixed = 0
    for node in graph.node:
        for attr in node.attribute:
            if attr.type == onnx.AttributeProto.GRAPH:
                fixed += _carried_shapes(attr.g)
        if node.op_type != "Loop":
            continue
        body = next(a.g for a in node.attribute if a.name == "body")
        # Body inputs: iteration, condition, carried…; outputs: condition, carried…, scans.
        for k in range(len(node.input) - 2):
            src, dst = body.input[2 + k].type, body.output[1 + k].type
            if not (src.HasField("tensor_type") and dst.HasField("tensor_type")):
                continue
            if src.tensor_type.HasField("shape"):
                dst.tensor_type.shape.CopyFrom(src.tensor_type.shape)
            else:
                dst.tensor_type.ClearField("shape")
            fixed += 1
    return fixed


def _session(path: Path) -> ort.InferenceSession:
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.log_severity_level = 3
    return ort.InferenceSession(str(path), sess_options=so, providers=["CPUExecutionProvider"])


def run_stream(sess: ort.InferenceSession, x: np.ndarray, state_size: int) -> np.ndarray:
    """Step a streaming graph over x [T, F] from the zero state; outputs [T, O]."""
    ins = [i.name for i in sess.get_inputs()]
    state = [np.zeros((1, 1, state_size), np.float32) for _ in ins[1:]]
    ys = []
    for row in np.asarray(x, np.float32):
        out = sess.run(None, {"x": row[None, None], **dict(zip(ins[1:], state, strict=True))})
        ys.append(out[0][0, 0])
        state = out[1:]
    return np.asarray(ys)


def run_sequence(sess: ort.InferenceSession, x: np.ndarray, state_size: int) -> np.ndarray:
    ins = [i.name for i in sess.get_inputs()]
    feed = {"x": np.asarray(x, np.float32)[None]}
    feed.update({n: np.zeros((1, 1, state_size), np.float32) for n in ins[1:]})
    return sess.run(None, feed)[0][0]


def verify(net: SeqNet, stream: Path, sequence: Path, x: np.ndarray) -> float:
    """Largest ONNX − PyTorch difference (output std units) over both forms; raises if > tol."""
    ref = net.run(x)
    scale = net.y_std.double().numpy()
    worst = 0.0
    for path, runner in ((stream, run_stream), (sequence, run_sequence)):
        got = runner(_session(path), x, net.state_size)
        err = float(np.max(np.abs(got - ref) / scale))
        if not np.isfinite(err) or err > VERIFY_TOL:
            raise ExportError(f"{path}: ONNX differs from PyTorch by {err:.3g} (std units)")
        worst = max(worst, err)
    return worst


def export(
    net: SeqNet,
    name: str,
    directory: str | Path,
    x_check: np.ndarray,
    data: dict[str, Any],
    train_rmse: dict[str, float],
    test_rmse_sets: list[dict[str, float]],
    command: str,
    baseline: dict[str, Any] | None = None,
) -> md.ModelMetadata:
    """Write ``<name>.onnx``, ``<name>.seq.onnx`` and ``<name>.json`` into ``directory``.

    Feature names follow the net's own sizes, so a data set of any channel count exports.
    """
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    net.eval()
    stream, sequence = out / f"{name}.onnx", out / f"{name}.seq.onnx"
    channels = net.n_in if name in md.FK_NAMES else net.n_out
    std_in, std_out = md.feature_names(name, channels)
    ins, outs = _io_names(net.spec.cell)
    keys = md.rmse_keys(name)
    test_mean = {k: float(np.mean([s[k] for s in test_rmse_sets])) for k in keys}
    meta = md.ModelMetadata(
        name=name,
        role=ROLES[name],
        architecture={
            "cell": net.spec.cell,
            "hidden": net.spec.hidden,
            "fc1": net.spec.fc1,
            "dropout": net.spec.dropout,
            "layers": 1,
            "play": list(net.spec.play),
            "taps": net.spec.taps,
            "unseen_weight": net.spec.unseen_weight,
        },
        inputs=std_in,
        outputs=std_out,
        onnx={
            "stream": stream.name,
            "sequence": sequence.name,
            "opset": OPSET,
            "stream_inputs": ins,
            "stream_outputs": outs,
            "sha256": {},
        },
        state={"initial": "zeros", "shape": [1, 1, net.state_size]},
        normalisation={
            "in_graph": True,
            "input_mean": net.x_mean.double().tolist(),
            "input_std": net.x_std.double().tolist(),
            "output_mean": net.y_mean.double().tolist(),
            "output_std": net.y_std.double().tolist(),
        },
        sample_period_s=md.SAMPLE_PERIOD_S,
        lookahead=md.IKP_LOOKAHEAD if name == "ikp" else 0,
        data=data,
        train_rmse=train_rmse,
        test_rmse=test_mean,
        test_rmse_sets=test_rmse_sets,
        command=command,
        created=dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        tailctl_version=__version__,
        torch_version=torch.__version__,
        baseline=baseline or {},
    )
    # Checked before any file is written: a failing export leaves no half-made model.
    meta.validate(str(out / f"{name}.json"))
    try:
        _export(net, stream, 1)
        _export(net, sequence, None)
        verify(net, stream, sequence, x_check)
    except Exception:
        stream.unlink(missing_ok=True)
        sequence.unlink(missing_ok=True)
        raise
    meta.onnx["sha256"] = {p.name: md.sha256_file(p) for p in (stream, sequence)}
    meta.write(out)
    return meta
