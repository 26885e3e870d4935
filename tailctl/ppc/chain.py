"""The per-tick PPC computation over streaming nets, as separate sessions or one fused graph.

For one tick, with T the target now and T_ik the IK's input (T, or T 10 ticks ahead for IKP)::

    P_md = IK(T_ik)        T_md = FK(P_md)        ΔP = Pcomp(T − T_md)
    P_cp = clip(P_md + ΔP, lo, hi)                 (ik-only: P_cp = clip(P_md, lo, hi))

`SeparateChain` runs each net in its own session and does the glue in numpy; `FusedChain`
splices the three graphs and the glue into one ONNX graph so a tick is one ``run()``. The
nets stay separate files (separately trainable); fusion happens at load time. Both give the
same numbers (tested) — fusion only saves per-call overhead.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
import onnx
from onnx import compose, helper

from tailctl.ppc.lean import lean_net, lean_nodes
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


@dataclass(frozen=True)
class _Part:
    nodes: list[onnx.NodeProto]
    initializers: list[onnx.TensorProto]
    value_info: list[onnx.ValueInfoProto]
    state_inputs: list[onnx.ValueInfoProto]
    state_outputs: list[onnx.ValueInfoProto]


def _part(net: LoadedNet, tag: str, x: str, lean: bool) -> _Part:
    """One net's nodes reading ``x`` and writing ``{tag}_y``, its names prefixed by tag."""
    folded = lean_net(net) if lean else None
    if folded is not None:
        ins = [f"{tag}_{n}" for n in net.state_inputs]
        outs = [f"{tag}_{n}" for n in net.state_outputs]
        nodes, inits = lean_nodes(folded, tag, x, ins, outs)
        f32, shape = onnx.TensorProto.FLOAT, list(net.state_shape)
        return _Part(
            nodes,
            inits,
            [],
            [helper.make_tensor_value_info(n, f32, shape) for n in ins],
            [helper.make_tensor_value_info(n, f32, shape) for n in outs],
        )
    g = compose.add_prefix(net.proto, f"{tag}_").graph
    return _Part(
        [helper.make_node("Identity", [x], [f"{tag}_x"]), *g.node],
        list(g.initializer),
        list(g.value_info),
        [i for i in g.input if i.name != f"{tag}_x"],
        [o for o in g.output if o.name != f"{tag}_y"],
    )


def fuse_graph(
    ik: LoadedNet,
    fk: LoadedNet | None,
    pcomp: LoadedNet | None,
    lo: float,
    hi: float,
    lean: bool = True,
) -> onnx.ModelProto:
    """One graph: inputs target, ik_target, <net>_h0…; outputs p_cp, p_md[, t_md], states.

    ``lean`` folds each net that has the exporter's usual shape (`tailctl.ppc.lean`); other
    nets are spliced in unchanged.
    """
    f32 = onnx.TensorProto.FLOAT
    vec2 = [1, 1, 2]
    full = fk is not None and pcomp is not None
    parts = [_part(ik, "ik", "ik_target", lean)]
    nodes = list(parts[0].nodes)
    if full:
        assert fk is not None and pcomp is not None
        parts.append(_part(fk, "fk", "ik_y", lean))
        parts.append(_part(pcomp, "pcomp", "e_t", lean))
        nodes += parts[1].nodes
        nodes.append(helper.make_node("Sub", ["target", "fk_y"], ["e_t"]))
        nodes += parts[2].nodes
        nodes.append(helper.make_node("Add", ["ik_y", "pcomp_y"], ["p_sum"]))
    nodes += [
        helper.make_node("Clip", ["p_sum" if full else "ik_y", "lo", "hi"], ["p_cp"]),
        helper.make_node("Identity", ["ik_y"], ["p_md"]),
    ]
    outputs = [helper.make_tensor_value_info(n, f32, [1, 1, ik.n_out]) for n in ("p_cp", "p_md")]
    if full:
        nodes.append(helper.make_node("Identity", ["fk_y"], ["t_md"]))
        outputs.append(helper.make_tensor_value_info("t_md", f32, vec2))
    inputs = [helper.make_tensor_value_info(n, f32, vec2) for n in ("target", "ik_target")]
    initializers = [helper.make_tensor(n, f32, [], [v]) for n, v in (("lo", lo), ("hi", hi))]
    value_info: list[onnx.ValueInfoProto] = []
    for part in parts:
        initializers += part.initializers
        value_info += part.value_info
        inputs += part.state_inputs
        outputs += part.state_outputs
    graph = helper.make_graph(
        nodes, "ppc_fused", inputs, outputs, initializers, value_info=value_info
    )
    nets = [ik, fk, pcomp] if full else [ik]
    model = helper.make_model(graph, opset_imports=_opset(nets))  # type: ignore[arg-type]
    model.ir_version = max(n.proto.ir_version for n in nets if n is not None)
    onnx.checker.check_model(model)
    return model


def _agree(a: Chain, b: Chain, ticks: int = 40) -> bool:
    """Same set-points (to 1e-3 kPa) on a 50 mm circle from a zero state."""
    k = np.arange(ticks) / 10
    path = np.stack((50 * np.cos(k), 50 * np.sin(k)), axis=1)
    ok = all(np.allclose(a.step(t, t).p_cp, b.step(t, t).p_cp, atol=1e-3) for t in path)
    a.reset()
    b.reset()
    return ok


class FusedChain:
    """The three nets and the glue as one graph: one run() per tick.

    With ``lean`` (default) the nets are folded (`tailctl.ppc.lean`), and the folded graph is
    used only if it reproduces the separate sessions; otherwise the graphs are fused as
    exported.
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
        states: dict[str, str] = {}
        shapes: dict[str, tuple[int, ...]] = {}
        for net, tag in zip((ik, fk, pcomp), ("ik", "fk", "pcomp"), strict=True):
            if net is None:
                continue
            for i, o in zip(net.state_inputs, net.state_outputs, strict=True):
                states[f"{tag}_{i}"] = f"{tag}_{o}"
                shapes[f"{tag}_{i}"] = net.state_shape
        self._full = fk is not None
        outs = ["p_cp", "p_md", "t_md"] if self._full else ["p_cp", "p_md"]
        # Written in place each tick: no allocation on the tick path.
        self._inputs = {
            "target": np.zeros((1, 1, 2), np.float32),
            "ik_target": np.zeros((1, 1, 2), np.float32),
        }

        def build(lean_graph: bool) -> tuple[onnx.ModelProto, StreamingSession]:
            proto = fuse_graph(ik, fk, pcomp, lo, hi, lean=lean_graph)
            session = open_session(proto.SerializeToString())
            return proto, StreamingSession(session, states, shapes, outs)

        nets = [n for n in (ik, fk, pcomp) if n is not None]
        #: Nets whose folded form is in the graph (the rest are spliced as exported).
        self.folded = tuple(n.name for n in nets if lean and lean_net(n) is not None)
        self.proto, self._stream = build(bool(self.folded))
        if self.folded and not _agree(self, SeparateChain(ik, fk, pcomp, lo, hi)):
            self.proto, self._stream = build(False)
            self.folded = ()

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
