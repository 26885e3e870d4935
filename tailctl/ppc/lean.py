"""A lean streaming form of an exported net: what one tick needs, with the constants folded.

The exporter writes the paper net as ``Sub(mean) → Div(std) → Transpose → LSTM|GRU → Squeeze →
Transpose → MatMul+Add (FC1) → MatMul+Add (FC2) → Mul(std) → Add(mean)``: a dozen nodes, most
of them trivial for one sample, and each costs a kernel launch (≈0.5–1 µs) per tick. For a
``[1, 1, F]`` input the layout ops are identities, the input normalisation folds into the
recurrent layer's input weights and bias, and FC1 → FC2 → de-normalisation (linear, no
activation between; dropout is the identity at inference) is one affine map. What remains is
``RNN → MatMul → Add``: the same function, three nodes.

A net with the front end of `tailctl.learn.nets.SeqNet` (play operators, a linear path, or
both) keeps the front end's memory in the tail of its state (1924 floats for the shipped FK),
and each tick its graph splits, slices and concatenates that history. Folded:

- the play operators run on ``u = x − mean`` with half-widths ``r · std`` (u itself is one
  of width 0, so one Min and one Max make every feature), and the weights that read the
  features are divided by each one's std. The mean is not folded into a bias: the play
  operators and the history start at the training mean, where the lean state's zero must be;
- the linear path runs in transposed form: each tick ``V = f_t @ [A_0 | … | A_{taps−1}]``
  (``A_j`` the weights of the features j ticks back, the output std folded in), and the
  state is the ``(taps − 1) · O`` partial sums of the outputs still to come instead of the
  ``(taps − 1) · (F + P)`` past features;
- the recurrent branch is folded as above, or left out when its read-out FC1 · FC2 · std is
  exactly zero (the linear path's start, `SeqNet.set_linear`: the shipped FK and estimator
  are their linear paths), its constant kept.

The shipped FK becomes 8 nodes carrying 60 + 62 floats, against 31 (and 17 Constants)
carrying 2 × 1924.

`lean_net` recognises exactly these exports and returns the folded weights, or None for any
other graph (which is then spliced unchanged). A lean form's state is not the net's (`State`
says its names and shapes); it is checked against the net's own session before it is used
(`tailctl.ppc.chain`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import onnx
from onnx import helper, numpy_helper

from tailctl.ppc.models import LoadedNet


class _Mismatch(Exception):
    """The graph is not the pattern being matched."""


def _need(condition: bool) -> None:
    if not condition:
        raise _Mismatch


def _tensor(graph: onnx.GraphProto, name: str) -> np.ndarray | None:
    for t in graph.initializer:
        if t.name == name:
            return numpy_helper.to_array(t)
    for node in graph.node:
        if node.op_type == "Constant" and node.output[0] == name:
            return numpy_helper.to_array(node.attribute[0].t)
    return None


class _Walk:
    """An exported graph read back from its outputs. Each match checks every operand of the
    nodes it takes, so no node it did not check can reach the outputs."""

    def __init__(self, graph: onnx.GraphProto) -> None:
        self._graph = graph
        self._made = {o: n for n in graph.node if n.op_type != "Constant" for o in n.output}

    def is_const(self, name: str) -> bool:
        return _tensor(self._graph, name) is not None

    def const(self, name: str) -> np.ndarray:
        value = _tensor(self._graph, name)
        _need(value is not None)
        assert value is not None
        return value.astype(np.float64)

    def ints(self, name: str) -> list[int]:
        return [int(v) for v in self.const(name).ravel()]

    def made_by(self, name: str) -> str | None:
        node = self._made.get(name)
        return None if node is None else node.op_type

    def node(
        self, name: str, ops: str | tuple[str, ...], arity: int | None = None
    ) -> onnx.NodeProto:
        """The node making ``name``, which must be one of ``ops`` (with ``arity`` inputs)."""
        node = self._made.get(name)
        _need(node is not None and node.op_type in ((ops,) if isinstance(ops, str) else ops))
        assert node is not None
        _need(arity is None or len(node.input) == arity)
        return node

    @staticmethod
    def attr(node: onnx.NodeProto, name: str, default: object = None) -> object:
        found = (helper.get_attribute_value(a) for a in node.attribute if a.name == name)
        return next(found, default)

    def binary(self, name: str, op: str) -> tuple[str, np.ndarray]:
        """(flowing operand, constant operand) of the ``op`` node making ``name``."""
        a, b = self.node(name, op, 2).input
        if op in ("Add", "Mul") and self.is_const(a):
            a, b = b, a
        _need(not self.is_const(a))
        return a, self.const(b)

    def pair(self, name: str, op: str) -> tuple[str, str]:
        """Both operands of the ``op`` node making ``name``, in its order."""
        a, b = self.node(name, op, 2).input
        return a, b

    def concat(self, name: str, arity: int | None = None) -> list[str]:
        """The parts of ``name``, made by a Concat on the feature axis."""
        node = self.node(name, "Concat", arity)
        _need(self.attr(node, "axis") in (2, -1))
        return list(node.input)

    def view(self, name: str, source: str, width: int) -> np.ndarray:
        """Which elements of ``source`` [1, 1, width] ``name`` holds, in order: it is made
        from ``source`` by Reshapes to [1, 1, n] and single-axis Slices of step 1."""
        chain: list[onnx.NodeProto] = []
        while name != source:
            node = self.node(name, ("Reshape", "Slice"))
            chain.append(node)
            name = node.input[0]
        at = np.arange(width)
        for node in reversed(chain):
            if node.op_type == "Reshape":
                _need(len(node.input) == 2 and self.ints(node.input[1]) == [1, 1, len(at)])
                continue
            spec = [self.ints(i) for i in node.input[1:]]
            _need(
                len(spec) in (3, 4) and all(len(v) == 1 for v in spec) and spec[3:] in ([], [[1]])
            )
            (start,), (end,), (axis,) = spec[:3]
            if axis % 3 == 2:
                at = at[start:end]
            else:  # an axis of length 1: a slice that keeps its element is the identity
                _need(len(range(1)[start:end]) == 1)
        return at


@dataclass(frozen=True)
class PlainLayers:
    """The exported paper net's parts as they are in its graph (ONNX layouts, float64)."""

    op: str  # "LSTM" | "GRU"
    attributes: dict[str, object]
    x_mean: np.ndarray  # [F]
    x_std: np.ndarray
    w: np.ndarray  # [1, G·H, F], ONNX gate order ([1, G·H, F + P] behind play operators)
    r: np.ndarray  # [1, G·H, H]
    b: np.ndarray  # [1, 2·G·H]
    fc1_w: np.ndarray  # [H, N] (MatMul's operand: FC1's weight transposed)
    fc1_b: np.ndarray  # [N]
    fc2_w: np.ndarray  # [N, O]
    fc2_b: np.ndarray  # [O]
    y_std: np.ndarray  # [O]
    y_mean: np.ndarray


@dataclass(frozen=True)
class FrontEnd:
    """A `SeqNet` front end as its graph has it (float64). The features are the normalised
    input and the play operators' outputs on it."""

    play_r: np.ndarray  # [K·F] input std, threshold k of input j at k·F + j; empty: none
    fir_w: np.ndarray | None  # [taps·F', O] on the window of F' features, oldest first
    fir_b: np.ndarray  # [O], zero without a linear path


_Head = tuple[onnx.NodeProto, np.ndarray, np.ndarray, np.ndarray, np.ndarray]


def _head(walk: _Walk, name: str) -> _Head:
    """(recurrent node, FC1 weight, FC1 bias, FC2 weight, FC2 bias) behind FC2's output."""
    fc1, fc2_b = walk.binary(name, "Add")
    fc1, fc2_w = walk.binary(fc1, "MatMul")
    seq, fc1_b = walk.binary(fc1, "Add")
    seq, fc1_w = walk.binary(seq, "MatMul")
    transpose = walk.node(seq, "Transpose", 1)
    _need(walk.attr(transpose, "perm") == [1, 0, 2])
    squeeze = walk.node(transpose.input[0], "Squeeze", 2)
    _need(walk.ints(squeeze.input[1]) == [1])
    rnn = walk.node(squeeze.input[0], ("LSTM", "GRU"))
    _need(rnn.output[0] == squeeze.input[0])
    return rnn, fc1_w, fc1_b, fc2_w, fc2_b


def _match(net: LoadedNet) -> tuple[PlainLayers, FrontEnd | None]:
    """The parts of ``net``'s streaming graph; `_Mismatch` if it is no export `_match` knows:
    the paper net, or a `SeqNet` with play operators and/or a linear path."""
    walk = _Walk(net.proto.graph)
    total, y_mean = walk.binary("y", "Add")
    total, y_std = walk.binary(total, "Mul")
    fir: tuple[str, np.ndarray, np.ndarray] | None = None
    if walk.made_by(total) == "Add" and not any(map(walk.is_const, walk.pair(total, "Add"))):
        a, b = walk.pair(total, "Add")  # the recurrent branch and the linear path, either order
        try:
            head = _head(walk, a)
        except _Mismatch:
            a, b = b, a
            head = _head(walk, a)
        window, fir_b = walk.binary(b, "Add")
        window, fir_w = walk.binary(window, "MatMul")
        fir = (window, fir_w, fir_b)
    else:
        head = _head(walk, total)
    rnn, fc1_w, fc1_b, fc2_w, fc2_b = head
    lstm = rnn.op_type == "LSTM"
    _need(len(rnn.input) == (7 if lstm else 6) and rnn.input[4] == "")
    _need(len(rnn.output) == (3 if lstm else 2))
    _need(walk.attr(rnn, "direction", b"forward") == b"forward")
    w, r = walk.const(rnn.input[1]), walk.const(rnn.input[2])
    b = walk.const(rnn.input[3]) if rnn.input[3] else np.zeros((1, 2 * w.shape[1]))
    hidden = r.shape[2]

    transpose = walk.node(rnn.input[0], "Transpose", 1)
    _need(walk.attr(transpose, "perm") == [1, 0, 2])
    inp = transpose.input[0]
    play_r, z_prev = np.zeros(0), None
    if walk.made_by(inp) == "Concat":  # [normalised x, play outputs]
        xn, z = walk.concat(inp, 2)
        low, capped = walk.pair(z, "Max")
        high, z_prev = walk.pair(capped, "Min")
        copies, play_r = walk.binary(low, "Sub")
        copies_too, play_r_too = walk.binary(high, "Add")
        _need(copies_too == copies and np.array_equal(play_r, play_r_too))
        repeated = walk.concat(copies)
        _need(all(c == xn for c in repeated))
    else:
        xn, repeated = inp, []
    centred, x_std = walk.binary(xn, "Div")
    x, x_mean = walk.binary(centred, "Sub")
    n_in, n_out, n_play = net.n_in, net.n_out, len(repeated) * net.n_in
    n_feat, n_fc = n_in + n_play, fc1_b.size
    _need(x == "x" and x_mean.shape == x_std.shape == (n_in,) and play_r.shape == (n_play,))
    _need(w.shape[2] == n_feat and fc1_w.shape == (hidden, n_fc) and fc2_w.shape == (n_fc, n_out))
    _need(fc1_b.shape == (n_fc,) and fc2_b.shape == y_std.shape == y_mean.shape == (n_out,))
    layers = PlainLayers(
        rnn.op_type,
        {a.name: helper.get_attribute_value(a) for a in rnn.attribute},
        *(x_mean, x_std, w, r, b, fc1_w, fc1_b, fc2_w, fc2_b, y_std, y_mean),
    )

    h0, c0 = (*net.state_inputs, "")[:2]
    h1, c1 = (*net.state_outputs, "")[:2]
    if z_prev is None and fir is None:  # the paper net: the state is the cell's alone
        _need(rnn.input[5] == h0 and rnn.output[1] == h1)
        _need(not lstm or (rnn.input[6] == c0 and rnn.output[2] == c1))
        return layers, None

    # The state is [cell | memory], the memory the linear path's history (oldest first),
    # else the play outputs; c carries a copy of the memory that nothing reads.
    split = walk.node(rnn.input[5], "Split", 2)
    sizes = walk.ints(split.input[1])
    _need(split.input[0] == h0 and len(split.output) == 2 and split.output[0] == rnn.input[5])
    _need(walk.attr(split, "axis") in (2, -1) and len(sizes) == 2 and sizes[0] == hidden)
    memory, n_memory = split.output[1], sizes[1]
    cell_h, carried = walk.concat(h1, 2)
    _need(cell_h == rnn.output[1])
    if lstm:
        _need(np.array_equal(walk.view(rnn.input[6], c0, hidden + n_memory), np.arange(hidden)))
        _need(walk.concat(c1) == [rnn.output[2], carried])
    if z_prev is not None:
        last = np.arange(n_memory - n_play, n_memory)
        _need(np.array_equal(walk.view(z_prev, memory, n_memory), last))
    if fir is None:  # play operators alone: they are the memory
        _need(n_memory == n_play)
        shifted, width, kept = inp, n_feat, n_in
    else:
        window, fir_w, fir_b = fir
        history, newest = walk.concat(window, 2)
        _need(newest == inp and fir_w.shape == (n_memory + n_feat, n_out))
        _need(np.array_equal(walk.view(history, memory, n_memory), np.arange(n_memory)))
        _need(n_memory % n_feat == 0 and fir_b.shape == (n_out,))
        shifted, width, kept = window, n_memory + n_feat, n_feat
    _need(np.array_equal(walk.view(carried, shifted, width), np.arange(kept, width)))
    return layers, FrontEnd(play_r, *((fir[1], fir[2]) if fir else (None, np.zeros(n_out))))


def plain_layers(net: LoadedNet) -> PlainLayers | None:
    """The parts of ``net``'s streaming graph, or None if it is not the paper net's pattern.

    Also what fine-tuning starts from (`tailctl.learn.warmstart`)."""
    try:
        layers, front = _match(net)
    except _Mismatch:
        return None
    return layers if front is None else None


@dataclass(frozen=True)
class LeanRNN:
    """The recurrent branch, ``RNN(f) @ m``, its input scaling folded into ``w`` and ``b``."""

    op: str  # "LSTM" | "GRU"
    attributes: dict[str, object]
    w: np.ndarray  # [1, G·H, F']
    r: np.ndarray  # [1, G·H, H]
    b: np.ndarray  # [1, 2·G·H]
    m: np.ndarray  # [H, O]: FC1 · FC2 · output std


@dataclass(frozen=True)
class LeanNet:
    """``y = FIR(f) + RNN(f) @ m + c`` over the F' features f: x (the paper net), or ``u = x −
    mean`` and, with play operators, their outputs on u."""

    x_mean: np.ndarray | None  # [F] subtracted first; None: folded into the RNN's bias
    play_r: np.ndarray  # [K·F] half-widths on u repeated K times; empty: no play operators
    fir: np.ndarray | None  # [F', taps·O]: the features j ticks back at columns j·O…
    rnn: LeanRNN | None  # None: its read-out is exactly zero
    c: np.ndarray  # [O]


def lean_net(net: LoadedNet) -> LeanNet | None:
    """The folded form of ``net``'s streaming graph, or None if it is not a known pattern."""
    try:
        p, front = _match(net)
    except _Mismatch:
        return None
    m = (p.fc1_w @ p.fc2_w) * p.y_std[None, :]
    c = (p.fc1_b @ p.fc2_w + p.fc2_b) * p.y_std + p.y_mean
    if front is None:
        w = p.w / p.x_std[None, None, :]
        b = p.b.copy()
        b[0, : p.w.shape[1]] -= w[0] @ p.x_mean
        return LeanNet(None, np.zeros(0), None, LeanRNN(p.op, p.attributes, w, p.r, b, m), c)
    copies = len(front.play_r) // len(p.x_std)
    scale = np.tile(p.x_std, 1 + copies)  # each feature's std: its input's
    fir = None
    if front.fir_w is not None:
        taps = front.fir_w.shape[0] // len(scale)
        oldest_first = front.fir_w.reshape(taps, len(scale), -1) / scale[None, :, None]
        fir = (oldest_first[::-1] * p.y_std).transpose(1, 0, 2).reshape(len(scale), -1)
    c = c + front.fir_b * p.y_std
    rnn = LeanRNN(p.op, p.attributes, p.w / scale[None, None, :], p.r, p.b, m)
    keep = fir is None or bool(m.any())
    return LeanNet(p.x_mean, front.play_r * np.tile(p.x_std, copies), fir, rnn if keep else None, c)


@dataclass(frozen=True)
class State:
    """A tensor carried from tick to tick: fed as ``input``, returned as ``output``, zero at
    the start."""

    input: str
    output: str
    shape: tuple[int, ...]


def lean_nodes(
    lean: LeanNet, tag: str, x: str, y: str
) -> tuple[list[onnx.NodeProto], list[onnx.TensorProto], list[State]]:
    """Nodes computing ``y`` [1, 1, O] from ``x`` [1, 1, F] (seq = batch = 1), their constants
    and their state, every other name prefixed by ``tag``."""
    nodes: list[onnx.NodeProto] = []
    constants: list[onnx.TensorProto] = []
    states: list[State] = []

    def const(key: str, value: np.ndarray | Sequence[int], dtype: type = np.float32) -> str:
        constants.append(numpy_helper.from_array(np.asarray(value, dtype), f"{tag}_{key}"))
        return f"{tag}_{key}"

    def node(op: str, inputs: list[str], outputs: str | list[str], **attributes: object) -> str:
        outs = [outputs] if isinstance(outputs, str) else outputs
        nodes.append(helper.make_node(op, inputs, outs, name=f"{tag}_{len(nodes)}", **attributes))
        return outs[0]

    def state(key: str, width: int) -> tuple[str, str]:
        states.append(State(f"{tag}_{key}0", f"{tag}_{key}1", (1, 1, width)))
        return states[-1].input, states[-1].output

    features = x
    if lean.x_mean is not None and not lean.play_r.size:
        features = node("Sub", [x, const("mean", lean.x_mean)], f"{tag}_u")
    elif lean.x_mean is not None:
        # u itself is a play operator of width 0, so one pass makes every feature [u, z]
        # (its state's first F, the last u, are never read), the mean in the thresholds.
        r = np.concatenate((np.zeros(lean.x_mean.size), lean.play_r))
        mean = np.tile(lean.x_mean, r.size // lean.x_mean.size)
        z_prev, features = state("play", r.size)
        copies = node("Concat", [x] * (r.size // lean.x_mean.size), f"{tag}_copies", axis=2)
        low = node("Sub", [copies, const("below", mean + r)], f"{tag}_low")
        high = node("Sub", [copies, const("above", mean - r)], f"{tag}_high")
        node("Max", [low, node("Min", [high, z_prev], f"{tag}_capped")], features)
    fir_y = None
    if lean.fir is not None:
        n_out, width = lean.c.size, lean.fir.shape[1]
        due, due_next = state("fir", width - n_out)
        # State-space form: [f_t, due, 1] @ [[A_0 … A_{taps−1}], [I 0], [c 0]] adds f_t's share
        # to the outputs due from tick t on (and c to tick t's): the first is y, the rest stay.
        constant = np.zeros((1, width))
        constant[0, :n_out] = lean.c
        system = np.concatenate((lean.fir, np.eye(width - n_out, width), constant))
        one = const("one", np.ones((1, 1, 1)))
        both = node("Concat", [features, due, one], f"{tag}_fir_in", axis=2)
        total = node("MatMul", [both, const("fir", system)], f"{tag}_fir_sum")
        sizes = const("fir_split", [n_out, width - n_out], np.int64)
        fir_y = y if lean.rnn is None else f"{tag}_fir_y"
        node("Split", [total, sizes], [fir_y, due_next], axis=2)
    if lean.rnn is not None:
        rnn = lean.rnn
        hidden = rnn.r.shape[2]
        carried = [state("h", hidden), *([state("c", hidden)] if rnn.op == "LSTM" else [])]
        weights = [const(k, v) for k, v in (("W", rnn.w), ("R", rnn.r), ("B", rnn.b))]
        # Y (all steps) is not asked for: for one step it is the new hidden state.
        inputs = [features, *weights, "", *(s[0] for s in carried)]
        node(rnn.op, inputs, ["", *(s[1] for s in carried)], **rnn.attributes)
        read_out = node("MatMul", [carried[0][1], const("M", rnn.m)], f"{tag}_yh")
        bias = fir_y if fir_y is not None else const("C", lean.c)  # a FIR carries c
        node("Add", [read_out, bias], y)
    return nodes, constants, states
