"""A lean streaming form of an exported net: normalisation and both FC layers folded away.

The exporter writes each net as ``Sub(mean) → Div(std) → Transpose → LSTM|GRU → Squeeze →
Transpose → MatMul+Add (FC1) → MatMul+Add (FC2) → Mul(std) → Add(mean)``: a dozen nodes, most
of them trivial for one sample, and each costs a kernel launch (≈0.5–1 µs) per tick. For a
``[1, 1, F]`` input the layout ops are identities, the input normalisation folds into the
recurrent layer's input weights and bias, and FC1 → FC2 → de-normalisation (linear, no
activation between; dropout is the identity at inference) is one affine map. What remains is
``RNN → MatMul → Add``: the same function, three nodes.

`lean_net` recognises exactly that pattern and returns the folded weights, or None for any
other graph (which is then spliced unchanged); the fused graph built from lean nets is checked
against the unmodified sessions before it is used (`tailctl.ppc.chain`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import onnx
from onnx import helper, numpy_helper

from tailctl.ppc.models import LoadedNet

_BODY = [
    "Sub",
    "Div",
    "Transpose",
    "RNN",
    "Squeeze",
    "Transpose",
    "MatMul",
    "Add",
    "MatMul",
    "Add",
    "Mul",
    "Add",
]


@dataclass(frozen=True)
class LeanNet:
    op: str  # "LSTM" | "GRU"
    attributes: dict[str, object]
    w: np.ndarray  # [1, G·H, F], input normalisation folded in
    r: np.ndarray  # [1, G·H, H]
    b: np.ndarray  # [1, 2·G·H]
    m: np.ndarray  # [H, O]: FC1 · FC2 · output std
    c: np.ndarray  # [O]


def _const(graph: onnx.GraphProto, name: str) -> np.ndarray | None:
    for t in graph.initializer:
        if t.name == name:
            return numpy_helper.to_array(t).astype(np.float64)
    for node in graph.node:
        if node.op_type == "Constant" and node.output[0] == name:
            return numpy_helper.to_array(node.attribute[0].t).astype(np.float64)
    return None


def _other(graph: onnx.GraphProto, node: onnx.NodeProto, flowing: str) -> np.ndarray | None:
    """The constant operand of a binary node whose other operand is ``flowing``."""
    names = list(node.input)
    if len(names) != 2 or flowing not in names:
        return None
    return _const(graph, names[1 - names.index(flowing)])


@dataclass(frozen=True)
class PlainLayers:
    """The exported paper net's parts as they are in its graph (ONNX layouts, float64)."""

    op: str  # "LSTM" | "GRU"
    attributes: dict[str, object]
    x_mean: np.ndarray  # [F]
    x_std: np.ndarray
    w: np.ndarray  # [1, G·H, F], ONNX gate order
    r: np.ndarray  # [1, G·H, H]
    b: np.ndarray  # [1, 2·G·H]
    fc1_w: np.ndarray  # [H, N] (MatMul's operand: FC1's weight transposed)
    fc1_b: np.ndarray  # [N]
    fc2_w: np.ndarray  # [N, O]
    fc2_b: np.ndarray  # [O]
    y_std: np.ndarray  # [O]
    y_mean: np.ndarray


def plain_layers(net: LoadedNet) -> PlainLayers | None:
    """The parts of ``net``'s streaming graph, or None if it is not the paper net's pattern.

    Also what fine-tuning starts from (`tailctl.learn.warmstart`)."""
    g = net.proto.graph
    body = [n for n in g.node if n.op_type != "Constant"]
    ops = ["RNN" if n.op_type in ("LSTM", "GRU") else n.op_type for n in body]
    if ops != _BODY:
        return None
    sub, div, _, rnn, _, _, mm1, add1, mm2, add2, mul, add3 = body
    flow = [sub.input[0] == "x", div.input[0] == sub.output[0], add3.output[0] == "y"]
    if not all(flow) or any(a.name == "direction" and a.s != b"forward" for a in rnn.attribute):
        return None
    mean, std = _other(g, sub, "x"), _other(g, div, sub.output[0])
    m1, b1 = _other(g, mm1, mm1.input[0]), _other(g, add1, mm1.output[0])
    m2, b2 = _other(g, mm2, add1.output[0]), _other(g, add2, mm2.output[0])
    y_std, y_mean = _other(g, mul, add2.output[0]), _other(g, add3, mul.output[0])
    w, r = _const(g, rnn.input[1]), _const(g, rnn.input[2])
    b = _const(g, rnn.input[3]) if len(rnn.input) > 3 and rnn.input[3] else None
    parts = (mean, std, m1, b1, m2, b2, y_std, y_mean, w, r)
    if any(p is None for p in parts) or mm1.input[0] == "x":
        return None
    assert mean is not None and std is not None and w is not None and r is not None
    assert m1 is not None and b1 is not None and m2 is not None and b2 is not None
    assert y_std is not None and y_mean is not None
    if b is None:
        b = np.zeros((1, 2 * w.shape[1]))
    attributes = {a.name: helper.get_attribute_value(a) for a in rnn.attribute}
    return PlainLayers(rnn.op_type, attributes, mean, std, w, r, b, m1, b1, m2, b2, y_std, y_mean)


def lean_net(net: LoadedNet) -> LeanNet | None:
    """The folded form of ``net``'s streaming graph, or None if it is not the known pattern."""
    p = plain_layers(net)
    if p is None:
        return None
    gates_h = p.w.shape[1]
    w_fold = p.w / p.x_std[None, None, :]
    b_fold = p.b.copy()
    b_fold[0, :gates_h] -= w_fold[0] @ p.x_mean
    m = (p.fc1_w @ p.fc2_w) * p.y_std[None, :]
    c = (p.fc1_b @ p.fc2_w + p.fc2_b) * p.y_std + p.y_mean
    return LeanNet(
        p.op,
        p.attributes,
        w_fold.astype(np.float32),
        p.r.astype(np.float32),
        b_fold.astype(np.float32),
        m.astype(np.float32),
        c.astype(np.float32),
    )


def lean_nodes(
    lean: LeanNet, tag: str, x: str, states_in: list[str], states_out: list[str]
) -> tuple[list[onnx.NodeProto], list[onnx.TensorProto]]:
    """Nodes computing ``{tag}_y`` [1, 1, O] from ``x`` [1, 1, F] (seq = batch = 1)."""
    names = {k: f"{tag}_{k}" for k in ("W", "R", "B", "M", "C", "Y", "yh")}
    rnn_inputs = [x, names["W"], names["R"], names["B"], "", *states_in]
    # Y (all steps) is unused for one step: the new hidden state is the FC input.
    rnn = helper.make_node(
        lean.op, rnn_inputs, [names["Y"], *states_out], name=f"{tag}_rnn", **lean.attributes
    )
    fc = [
        helper.make_node("MatMul", [states_out[0], names["M"]], [names["yh"]], name=f"{tag}_fc"),
        helper.make_node("Add", [names["yh"], names["C"]], [f"{tag}_y"], name=f"{tag}_bias"),
    ]
    inits = [
        numpy_helper.from_array(a, names[k])
        for k, a in (("W", lean.w), ("R", lean.r), ("B", lean.b), ("M", lean.m), ("C", lean.c))
    ]
    return [rnn, *fc], inits
