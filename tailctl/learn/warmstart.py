"""Where fine-tuning starts: a trained net read back as a trainable `SeqNet`.

A lab's tail is not the twins the shipped nets learned on, and a worn tail drifts from the
one that was recorded; `tailctl train NET --from DIR` starts from DIR's net instead of random
weights, so a short recording (``tailctl record --sets 3``) adapts it. DIR is a run folder
(its ``<name>.pt`` checkpoint: any recipe) or a models folder (an exported net, read back
from its streaming ONNX graph: the paper net's folded pattern, or a net with a play front end
and a linear path by the names and order our exporter gives its weights; the graph's gate
order and layouts are turned back into torch's, and the result is checked against the ONNX
session before it is used).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from onnx import numpy_helper

from tailctl.learn.export import run_stream
from tailctl.learn.nets import TABLE_I, NetSpec, SeqNet
from tailctl.learn.pipeline import load_checkpoint
from tailctl.ppc.lean import PlainLayers, plain_layers
from tailctl.ppc.metadata import MetadataError
from tailctl.ppc.models import LoadedNet, ModelError, load_net

#: ONNX gate blocks in torch's order: LSTM i,o,f,c → i,f,g,o; GRU z,r,h → r,z,n.
TORCH_GATES = {"LSTM": (0, 2, 3, 1), "GRU": (1, 0, 2)}
#: Agreement asked of the read-back net with the ONNX session, in output std.
MATCH_STD = 1e-3
#: The rate a net with a front end is fine-tuned from (times `FINE_TUNE_LR`): the estimator
#: recipe's rate when 3-set fine-tuning was measured (docs/results.md).
FRONT_END_LR = 0.003


class WarmStartError(MetadataError):
    """The net to start from cannot be read (one line, naming the file)."""


def _gates(a: np.ndarray, op: str) -> torch.Tensor:
    """Reorder the gate blocks of a [G·H, …] array from the ONNX order to torch's."""
    blocks = np.split(a, len(TORCH_GATES[op]), axis=0)
    return torch.as_tensor(
        np.concatenate([blocks[k] for k in TORCH_GATES[op]]), dtype=torch.float32
    )


@torch.no_grad()
def _set_rnn(seq: SeqNet, w: np.ndarray, r: np.ndarray, b: np.ndarray, op: str) -> None:
    """The recurrent layer from ONNX W [1, G·H, F], R [1, G·H, H], B [1, 2·G·H]."""
    gh = w.shape[1]
    seq.rnn.weight_ih_l0.copy_(_gates(w[0], op))
    seq.rnn.weight_hh_l0.copy_(_gates(r[0], op))
    seq.rnn.bias_ih_l0.copy_(_gates(b[0, :gh], op))
    seq.rnn.bias_hh_l0.copy_(_gates(b[0, gh:], op))


@torch.no_grad()
def _set_dense(layer: torch.nn.Linear, matmul: np.ndarray, bias: np.ndarray) -> None:
    """A linear layer from its ONNX MatMul operand (the weight transposed) and bias."""
    layer.weight.copy_(torch.as_tensor(matmul.T, dtype=torch.float32))
    layer.bias.copy_(torch.as_tensor(bias, dtype=torch.float32))


def _from_layers(name: str, net: LoadedNet, layers: PlainLayers) -> SeqNet:
    arch = net.meta.architecture
    cell = "lstm" if layers.op == "LSTM" else "gru"
    if layers.op == "GRU" and layers.attributes.get("linear_before_reset") != 1:
        raise WarmStartError(f"{net.path}: a GRU without linear_before_reset is not torch's")
    base = TABLE_I.get(name, TABLE_I["ik"])
    spec = NetSpec(
        hidden=int(arch["hidden"]),
        fc1=int(arch["fc1"]),
        lr=base.lr,
        cell=cell,
        dropout=float(arch.get("dropout", 0.5)),
        unseen_weight=float(arch.get("unseen_weight", 1.0)),
    )
    seq = SeqNet(spec, layers.x_mean, layers.x_std, layers.y_mean, layers.y_std)
    _set_rnn(seq, layers.w, layers.r, layers.b, layers.op)
    _set_dense(seq.fc1, layers.fc1_w, layers.fc1_b)
    _set_dense(seq.fc2, layers.fc2_w, layers.fc2_b)
    seq.eval()
    return seq


def _from_front_end(name: str, net: LoadedNet) -> SeqNet:
    """A net with a play front end and a linear path, from the weights of its exported graph:
    the named buffers and biases, the recurrent node's W, R, B and the MatMuls in graph order
    (FC1, FC2, then the linear path)."""
    g = net.proto.graph
    inits = {t.name: numpy_helper.to_array(t).astype(np.float64) for t in g.initializer}
    arch = net.meta.architecture
    rnn = next((n for n in g.node if n.op_type in ("LSTM", "GRU")), None)
    mats = [inits[i] for n in g.node if n.op_type == "MatMul" for i in n.input if i in inits]
    names = ("x_mean", "x_std", "y_mean", "y_std", "play_r", "fc1.bias", "fc2.bias")
    if rnn is None or any(f"net.{k}" not in inits for k in names) or len(mats) < 2:
        raise WarmStartError(f"{net.path}: not a graph this reader knows (no {name} weights)")
    taps = int(arch.get("taps", 0))
    if taps and (len(mats) != 3 or "net.linear.bias" not in inits):
        raise WarmStartError(f"{net.path}: no linear path in the graph, {taps} taps declared")
    spec = NetSpec(
        hidden=int(arch["hidden"]),
        fc1=int(arch["fc1"]),
        lr=FRONT_END_LR,
        cell="lstm" if rnn.op_type == "LSTM" else "gru",
        dropout=float(arch.get("dropout", 0.0)),
        play=tuple(float(r) for r in arch.get("play", [])),
        taps=taps,
    )
    v = {k: inits[f"net.{k}"] for k in names}
    seq = SeqNet(spec, v["x_mean"], v["x_std"], v["y_mean"], v["y_std"])
    if not np.allclose(seq.play_r.double().numpy(), v["play_r"], rtol=1e-6):
        raise WarmStartError(f"{net.path}: play thresholds differ from the declared half-widths")
    _set_rnn(seq, *(inits[i] for i in rnn.input[1:4]), rnn.op_type)
    _set_dense(seq.fc1, mats[0], v["fc1.bias"])
    _set_dense(seq.fc2, mats[1], v["fc2.bias"])
    if seq.linear is not None:
        _set_dense(seq.linear, mats[2], inits["net.linear.bias"])
    seq.eval()
    return seq


def _check(net: LoadedNet, seq: SeqNet) -> None:
    """Both run the same 200 ticks of inputs around the training range: they must agree."""
    rng = np.random.default_rng(0)
    mean, std = seq.x_mean.double().numpy(), seq.x_std.double().numpy()
    x = mean + std * np.cumsum(rng.normal(0.0, 0.3, (200, len(mean))), axis=0) / 5.0
    y_std = seq.y_std.double().numpy()
    exported = run_stream(net.session, x, net.state_shape[-1])
    worst = float(np.max(np.abs(seq.run(x) - exported) / y_std))
    if worst > MATCH_STD:
        raise WarmStartError(
            f"{net.path}: read back, the net differs from its ONNX graph by {worst:.2g} output "
            f"std (> {MATCH_STD}): not the layout this reader knows"
        )


def from_models(directory: str | Path, name: str) -> SeqNet:
    """The exported net ``name`` of a models folder as a `SeqNet` with the same weights."""
    try:
        net = load_net(directory, name)
    except ModelError as exc:
        raise WarmStartError(str(exc)) from exc
    layers = plain_layers(net)
    seq = _from_layers(name, net, layers) if layers is not None else _from_front_end(name, net)
    _check(net, seq)
    return seq


def start_net(directory: str | Path, name: str) -> SeqNet:
    """``directory/<name>.pt`` if there is one (a run folder), else its exported net."""
    checkpoint = Path(directory) / f"{name}.pt"
    if checkpoint.is_file():
        return load_checkpoint(checkpoint)[0]
    if not (Path(directory) / f"{name}.json").is_file():
        raise WarmStartError(f"{directory}: neither {name}.pt nor {name}.json to start from")
    return from_models(directory, name)
