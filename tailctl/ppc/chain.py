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

from tailctl.ppc.models import LoadedNet, ModelError, open_session
from tailctl.ppc.stream import StreamingSession


@dataclass(frozen=True)
class TickOutput:
    p_cp: np.ndarray  # (10,) set-points to the valve controller, kPa abs, clipped
    p_md: np.ndarray  # (10,) IK pressures before compensation
    t_md: np.ndarray  # (2,) FK of P_md (NaN in ik-only: not computed)


class Chain(Protocol):
    def step(self, target: np.ndarray, ik_target: np.ndarray) -> TickOutput: ...
    def reset(self) -> None: ...


_NAN2 = np.full(2, np.nan)


def _x(v: np.ndarray) -> np.ndarray:
    return np.asarray(v, dtype=np.float32).reshape(1, 1, -1)


def _stream(net: LoadedNet) -> StreamingSession:
    states = dict(zip(net.state_inputs, net.state_outputs, strict=True))
    shapes = dict.fromkeys(net.state_inputs, net.state_shape)
    return StreamingSession(net.session, states, shapes, ["y"])


class SeparateChain:
    """Three sessions, three run() calls per tick, glue in numpy."""

    def __init__(
        self, ik: LoadedNet, fk: LoadedNet | None, pcomp: LoadedNet | None, lo: float, hi: float
    ) -> None:
        self._ik = _stream(ik)
        self._fk = _stream(fk) if fk is not None else None
        self._pcomp = _stream(pcomp) if pcomp is not None else None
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


def fuse_graph(
    ik: LoadedNet, fk: LoadedNet | None, pcomp: LoadedNet | None, lo: float, hi: float
) -> onnx.ModelProto:
    """One graph: inputs target, ik_target, <net>_h0…; outputs p_cp, p_md[, t_md], states."""
    nets = [n for n in (ik, fk, pcomp) if n is not None]
    tags = ["ik", "fk", "pcomp"][: len(nets)]
    parts = [compose.add_prefix(n.proto, f"{tag}_") for n, tag in zip(nets, tags, strict=True)]
    vec2 = [1, 1, 2]
    inputs = [
        helper.make_tensor_value_info("target", onnx.TensorProto.FLOAT, vec2),
        helper.make_tensor_value_info("ik_target", onnx.TensorProto.FLOAT, vec2),
    ]
    f32 = onnx.TensorProto.FLOAT
    # Glue before each net (its x) in graph order, then the compensation and the clip.
    feeds = {
        "ik": [helper.make_node("Identity", ["ik_target"], ["ik_x"])],
        "fk": [helper.make_node("Identity", ["ik_y"], ["fk_x"])],
        "pcomp": [helper.make_node("Sub", ["target", "fk_y"], ["pcomp_x"])],
    }
    full = fk is not None
    tail = [helper.make_node("Add", ["ik_y", "pcomp_y"], ["p_sum"])] if full else []
    tail += [
        helper.make_node("Clip", ["p_sum" if full else "ik_y", "lo", "hi"], ["p_cp"]),
        helper.make_node("Identity", ["ik_y"], ["p_md"]),
    ]
    outputs = [helper.make_tensor_value_info(n, f32, [1, 1, 10]) for n in ("p_cp", "p_md")]
    if full:
        tail.append(helper.make_node("Identity", ["fk_y"], ["t_md"]))
        outputs.append(helper.make_tensor_value_info("t_md", f32, vec2))
    nodes: list[onnx.NodeProto] = []
    initializers = [helper.make_tensor(n, f32, [], [v]) for n, v in (("lo", lo), ("hi", hi))]
    value_info: list[onnx.ValueInfoProto] = []
    for part, tag in zip(parts, tags, strict=True):
        g = part.graph
        nodes.extend(feeds[tag])
        nodes.extend(g.node)
        initializers.extend(g.initializer)
        value_info.extend(g.value_info)
        inputs.extend(i for i in g.input if i.name != f"{tag}_x")
        outputs.extend(o for o in g.output if o.name != f"{tag}_y")
    nodes.extend(tail)
    graph = helper.make_graph(nodes, "ppc_fused", inputs, outputs, initializers,
                              value_info=value_info)
    model = helper.make_model(graph, opset_imports=_opset(nets))
    model.ir_version = max(n.proto.ir_version for n in nets)
    onnx.checker.check_model(model)
    return model


class FusedChain:
    """The three nets and the glue as one graph: one run() per tick."""

    def __init__(
        self, ik: LoadedNet, fk: LoadedNet | None, pcomp: LoadedNet | None, lo: float, hi: float
    ) -> None:
        self.proto = fuse_graph(ik, fk, pcomp, lo, hi)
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
        self._stream = StreamingSession(
            open_session(self.proto.SerializeToString()), states, shapes, outs
        )
        # Written in place each tick: no allocation on the tick path.
        self._inputs = {"target": np.zeros((1, 1, 2), np.float32),
                        "ik_target": np.zeros((1, 1, 2), np.float32)}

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
