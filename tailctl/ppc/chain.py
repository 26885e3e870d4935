"""The per-tick PPC computation over streaming nets, as separate sessions or one fused graph.

For one tick, with T the target now and T_ik the IK's input (T, or T 10 ticks ahead for IKP)::

    P_md = IK(T_ik)        T_md = FK(P_md)        ΔP = Pcomp(T − T_md)
    P_cp = clip(P_md + ΔP, lo, hi)                 (ik-only: P_cp = clip(P_md, lo, hi))

`SeparateChain` runs each net in its own session and does the glue in numpy; `FusedChain`
splices the three graphs and the glue into one ONNX graph so a tick is one ``run()``. The
nets stay separate files (separately trainable); fusion happens at load time. Each net goes
in in its lean form (`tailctl.ppc.lean`): the IK family and P-comp as three nodes each, a net
with the play front end and the linear path (the shipped FK) as its play operators and a
transposed FIR, carrying 60 + 62 floats instead of 2 × 1924. A lean form is used only if it
reproduces its net on its own, on inputs that turn every play operator and fill the FIR's
history (`checked_lean`), and the fused graph only if it reproduces `SeparateChain`
(`_agree`); otherwise the nets are spliced as exported. Both chains give the same numbers
(tested): fusion and folding only save per-call and per-node overhead. `lean_stream` runs one
net the same way (the daemon's tip estimate).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import onnx
from onnx import compose, helper

from tailctl.ppc.lean import LeanNet, State, lean_net, lean_nodes
from tailctl.ppc.models import LoadedNet, ModelError, open_session
from tailctl.ppc.stream import StreamingSession


@dataclass(frozen=True)
class TickOutput:
    p_cp: np.ndarray  # (N,) set-points to the valve controller, kPa abs, clipped
    p_md: np.ndarray  # (N,) IK pressures before compensation
    t_md: np.ndarray  # (2,) FK of P_md (NaN in ik-only: not computed)


class Chain(Protocol):
    def step(self, target: np.ndarray, ik_target: np.ndarray) -> TickOutput: ...
    def reset(self) -> None: ...


_NAN2 = np.full(2, np.nan)


def _x(v: np.ndarray) -> np.ndarray:
    return np.asarray(v, dtype=np.float32).reshape(1, 1, -1)


def net_stream(net: LoadedNet) -> StreamingSession:
    """One net run tick by tick from the zero state, its ``y`` out."""
    states = dict(zip(net.state_inputs, net.state_outputs, strict=True))
    shapes = dict.fromkeys(net.state_inputs, net.state_shape)
    return StreamingSession(net.session, states, shapes, ["y"])


class SeparateChain:
    """Three sessions, three run() calls per tick, glue in numpy."""

    def __init__(
        self, ik: LoadedNet, fk: LoadedNet | None, pcomp: LoadedNet | None, lo: float, hi: float
    ) -> None:
        self._ik = net_stream(ik)
        self._fk = net_stream(fk) if fk is not None else None
        self._pcomp = net_stream(pcomp) if pcomp is not None else None
        self._lo, self._hi = lo, hi

    def reset(self) -> None:
        for s in (self._ik, self._fk, self._pcomp):
            if s is not None:
                s.reset()

    def step(self, target: np.ndarray, ik_target: np.ndarray) -> TickOutput:
        (p_md,) = self._ik.step({"x": _x(ik_target)})
        if self._fk is None or self._pcomp is None:
            p = p_md.reshape(-1).astype(np.float64)
            return TickOutput(np.clip(p, self._lo, self._hi), p, _NAN2)
        (t_md,) = self._fk.step({"x": p_md})
        (dp,) = self._pcomp.step({"x": _x(target) - t_md})
        p = p_md.reshape(-1).astype(np.float64)
        p_cp = np.clip(p + dp.reshape(-1), self._lo, self._hi)
        return TickOutput(p_cp, p, t_md.reshape(-1).astype(np.float64))


def _opset(nets: list[LoadedNet]) -> list[onnx.OperatorSetIdProto]:
    domains = {tuple((o.domain, o.version) for o in n.proto.opset_import) for n in nets}
    if len(domains) != 1:
        names = ", ".join(n.name for n in nets)
        raise ModelError(f"cannot fuse {names}: they were exported with different opsets")
    return list(nets[0].proto.opset_import)


_F32 = onnx.TensorProto.FLOAT


@dataclass(frozen=True)
class _Part:
    """One net in a graph: its nodes (from its input to its output), constants, state."""

    nodes: list[onnx.NodeProto]
    initializers: list[onnx.TensorProto]
    value_info: list[onnx.ValueInfoProto]
    states: list[State]


def _part(net: LoadedNet, lean: LeanNet | None, tag: str, x: str, y: str) -> _Part:
    """``net`` reading ``x`` and writing ``y``: its lean form, else its graph as exported,
    other names prefixed by tag."""
    if lean is not None:
        nodes, initializers, states = lean_nodes(lean, tag, x, y)
        return _Part(nodes, initializers, [], states)
    g = compose.add_prefix(net.proto, f"{tag}_").graph
    pairs = zip(net.state_inputs, net.state_outputs, strict=True)
    return _Part(
        [
            helper.make_node("Identity", [x], [f"{tag}_x"]),
            *g.node,
            helper.make_node("Identity", [f"{tag}_y"], [y]),
        ],
        list(g.initializer),
        list(g.value_info),
        [State(f"{tag}_{i}", f"{tag}_{o}", net.state_shape) for i, o in pairs],
    )


def _model(
    name: str,
    nets: list[LoadedNet],
    nodes: list[onnx.NodeProto],
    inputs: list[onnx.ValueInfoProto],
    outputs: list[onnx.ValueInfoProto],
    initializers: list[onnx.TensorProto],
    parts: list[_Part],
) -> onnx.ModelProto:
    """The checked model of ``nodes`` (the parts' among them), with the parts' constants and
    their states after the ``inputs`` and ``outputs`` given."""
    value_info: list[onnx.ValueInfoProto] = []
    for part in parts:
        initializers = [*initializers, *part.initializers]
        value_info += part.value_info
        inputs = [*inputs, *(_value(s.input, s.shape) for s in part.states)]
        outputs = [*outputs, *(_value(s.output, s.shape) for s in part.states)]
    graph = helper.make_graph(nodes, name, inputs, outputs, initializers, value_info=value_info)
    model = helper.make_model(graph, opset_imports=_opset(nets))  # type: ignore[arg-type]
    model.ir_version = max(n.proto.ir_version for n in nets)
    onnx.checker.check_model(model)
    return model


def _value(name: str, shape: Sequence[int]) -> onnx.ValueInfoProto:
    return helper.make_tensor_value_info(name, _F32, list(shape))


def _stream(proto: onnx.ModelProto, states: list[State], outputs: list[str]) -> StreamingSession:
    session = open_session(proto.SerializeToString())
    carried = {s.input: s.output for s in states}
    return StreamingSession(session, carried, {s.input: s.shape for s in states}, outputs)


def _alone(net: LoadedNet, lean: LeanNet) -> StreamingSession:
    """``net``'s lean form as a graph of its own: ``x`` in, ``y`` out."""
    part = _part(net, lean, "net", "x", "y")
    model = _model(
        f"lean_{net.name}",
        [net],
        part.nodes,
        [_value("x", (1, 1, net.n_in))],
        [_value("y", (1, 1, net.n_out))],
        [],
        [part],
    )
    return _stream(model, part.states, ["y"])


def _probe(net: LoadedNet, ticks: int = 160) -> list[np.ndarray]:
    """Inputs [1, 1, F] about the net's training mean: per input a sine of its own period
    (20–47 ticks) whose amplitude grows to 3 input std, so every play operator narrower than
    that (the shipped ones are ≤ 1.6 std) turns, over 5 times the shipped FIR's 32 taps.
    Through the chain the FK sees only what the IK makes of a path: on `_agree`'s circle its
    widest play operators (1.6 std) move on 4 of its 10 inputs and turn on none."""
    mean, std = net.meta.norm("input_mean"), net.meta.norm("input_std")
    t = np.arange(ticks)[:, None]
    j = np.arange(len(mean))
    x = mean + std * 3.0 * (t / ticks) * np.sin(2 * np.pi * t / (20 + 3 * j) + j)
    return [_x(row) for row in x]


def _checked(net: LoadedNet) -> tuple[LeanNet, StreamingSession] | None:
    """``net``'s lean form and a stream of it alone, if that reproduces the net's own
    session over `_probe` (to 1e-3 in its output units, kPa or mm)."""
    lean = lean_net(net)
    if lean is None:
        return None
    alone, probe = _alone(net, lean), _probe(net)

    def run(stream: StreamingSession) -> np.ndarray:
        out = np.array([stream.step({"x": x})[0] for x in probe])
        stream.reset()
        return out

    return (lean, alone) if np.allclose(run(alone), run(net_stream(net)), atol=1e-3) else None


def checked_lean(net: LoadedNet) -> LeanNet | None:
    """``net``'s lean form (`tailctl.ppc.lean`) if it reproduces the net (`_checked`)."""
    checked = _checked(net)
    return None if checked is None else checked[0]


def lean_stream(net: LoadedNet) -> StreamingSession:
    """`net_stream` in the lean form when that reproduces the net (`checked_lean`): the
    daemon's tip estimate through the shipped estimator costs about a third."""
    checked = _checked(net)
    return net_stream(net) if checked is None else checked[1]


@dataclass(frozen=True)
class FusedGraph:
    """The fused graph, the state it carries from tick to tick, and what went in folded."""

    proto: onnx.ModelProto
    states: list[State]
    folded: tuple[str, ...]  # the nets in their lean form, in chain order


def fuse_graph(
    ik: LoadedNet,
    fk: LoadedNet | None,
    pcomp: LoadedNet | None,
    lo: float,
    hi: float,
    lean: Mapping[str, LeanNet] | None = None,
) -> FusedGraph:
    """One graph: inputs target, ik_target and the states; outputs p_cp, p_md[, t_md] and
    the states.

    ``lean``: lean forms by net name (`checked_lean`), used in place of those nets' graphs;
    the other nets are spliced in unchanged.
    """
    lean = lean or {}
    nets = [ik] if fk is None or pcomp is None else [ik, fk, pcomp]
    full = len(nets) == 3
    # (tag, input, output) of each net: p_md and t_md are graph outputs too.
    wiring = [("ik", "ik_target", "p_md"), ("fk", "p_md", "t_md"), ("pcomp", "e_t", "dp")]
    parts = [_part(n, lean.get(n.name), *w) for n, w in zip(nets, wiring, strict=False)]
    nodes = list(parts[0].nodes)
    if full:
        nodes += parts[1].nodes
        nodes.append(helper.make_node("Sub", ["target", "t_md"], ["e_t"]))
        nodes += parts[2].nodes
        nodes.append(helper.make_node("Add", ["p_md", "dp"], ["p_sum"]))
    nodes.append(helper.make_node("Clip", ["p_sum" if full else "p_md", "lo", "hi"], ["p_cp"]))
    outputs = [_value(n, (1, 1, ik.n_out)) for n in ("p_cp", "p_md")]
    if full:
        outputs.append(_value("t_md", (1, 1, 2)))
    inputs = [_value(n, (1, 1, 2)) for n in ("target", "ik_target")]
    limits = [helper.make_tensor(n, _F32, [], [v]) for n, v in (("lo", lo), ("hi", hi))]
    model = _model("ppc_fused", nets, nodes, inputs, outputs, limits, parts)
    states = [s for part in parts for s in part.states]
    return FusedGraph(model, states, tuple(n.name for n in nets if n.name in lean))


def _agree(a: Chain, b: Chain, ticks: int = 100) -> bool:
    """Same set-points, IK pressures and FK tips (to 1e-3 kPa, mm) from a zero state on a
    50 mm circle that turns back halfway: longer than the FK's taps, every pressure reversing."""
    k = np.minimum(np.arange(ticks), ticks - np.arange(ticks)) / 10
    path = np.stack((50 * np.cos(k), 50 * np.sin(k)), axis=1)

    def run(chain: Chain) -> np.ndarray:
        out = [chain.step(t, t) for t in path]
        chain.reset()
        return np.array([np.concatenate((o.p_cp, o.p_md, o.t_md)) for o in out])

    return np.allclose(run(a), run(b), atol=1e-3, equal_nan=True)


class FusedChain:
    """The three nets and the glue as one graph: one run() per tick.

    With ``lean`` (default) each net goes in folded where its lean form reproduces it
    (`checked_lean`), and the folded graph is used only if it reproduces the separate
    sessions; otherwise the graphs are fused as exported.
    """

    def __init__(
        self,
        ik: LoadedNet,
        fk: LoadedNet | None,
        pcomp: LoadedNet | None,
        lo: float,
        hi: float,
        lean: bool = True,
    ) -> None:
        self._full = fk is not None
        self._outs = ["p_cp", "p_md", "t_md"] if self._full else ["p_cp", "p_md"]
        # Written in place each tick: no allocation on the tick path.
        self._inputs = {
            "target": np.zeros((1, 1, 2), np.float32),
            "ik_target": np.zeros((1, 1, 2), np.float32),
        }
        nets = [n for n in (ik, fk, pcomp) if n is not None]
        forms = {n.name: f for n in nets if lean and (f := checked_lean(n)) is not None}
        self._use(fuse_graph(ik, fk, pcomp, lo, hi, forms))
        if forms and not _agree(self, SeparateChain(ik, fk, pcomp, lo, hi)):
            self._use(fuse_graph(ik, fk, pcomp, lo, hi))

    def _use(self, fused: FusedGraph) -> None:
        self.proto = fused.proto
        #: Nets whose folded form is in the graph (the rest are spliced as exported).
        self.folded = fused.folded
        self._stream = _stream(fused.proto, fused.states, self._outs)

    def reset(self) -> None:
        self._stream.reset()

    def step(self, target: np.ndarray, ik_target: np.ndarray) -> TickOutput:
        self._inputs["target"][0, 0] = target
        self._inputs["ik_target"][0, 0] = ik_target
        out = self._stream.step(self._inputs)
        p_cp = out[0].reshape(-1).astype(np.float64)
        p_md = out[1].reshape(-1).astype(np.float64)
        t_md = out[2].reshape(-1).astype(np.float64) if self._full else _NAN2
        return TickOutput(p_cp, p_md, t_md)
