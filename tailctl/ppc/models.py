"""Loading the exported networks: onnxruntime sessions checked against their metadata.

A model that is missing, corrupt (checksum, unparsable graph) or does not match its
`<name>.json` (input/output names, shapes, the normalisation baked into the graph) raises
`ModelError` with the file and the reason, so the daemon can refuse TARGET mode and say why
while PRESSURE mode keeps working. The metadata format is `tailctl.ppc.metadata`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
from onnx import numpy_helper

from tailctl.ppc.metadata import MetadataError, ModelMetadata, sha256_file

#: The folder of shipped models in a source checkout or an installed wheel's data.
SHIPPED_MODELS = Path(__file__).resolve().parents[1] / "models"


class ModelError(Exception):
    """A network that cannot be used; the message names the file and what is wrong."""


def session_options() -> ort.SessionOptions:
    """One thread, sequential, no spinning: a tick-sized job must not steal the loop's core."""
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    so.add_session_config_entry("session.inter_op.allow_spinning", "0")
    so.log_severity_level = 3
    return so


def open_session(model: bytes | str | Path) -> ort.InferenceSession:
    source = str(model) if isinstance(model, Path) else model
    return ort.InferenceSession(
        source, sess_options=session_options(), providers=["CPUExecutionProvider"]
    )


@dataclass(frozen=True)
class LoadedNet:
    """One network: its metadata, its parsed streaming graph and a session to run it."""

    meta: ModelMetadata
    path: Path
    proto: onnx.ModelProto
    session: ort.InferenceSession

    @property
    def name(self) -> str:
        return self.meta.name

    @property
    def state_inputs(self) -> list[str]:
        return list(self.meta.onnx["stream_inputs"][1:])

    @property
    def state_outputs(self) -> list[str]:
        return list(self.meta.onnx["stream_outputs"][1:])

    @property
    def state_shape(self) -> tuple[int, ...]:
        return tuple(self.meta.state["shape"])

    @property
    def n_in(self) -> int:
        return len(self.meta.inputs)

    @property
    def n_out(self) -> int:
        return len(self.meta.outputs)


def _shape(value: onnx.ValueInfoProto) -> list[int | str]:
    dims = value.type.tensor_type.shape.dim
    return [d.dim_value if d.HasField("dim_value") else (d.dim_param or "?") for d in dims]


def _check_io(
    where: str, kind: str, values: list[onnx.ValueInfoProto], expected: dict[str, list[int]]
) -> None:
    names = [v.name for v in values]
    if names != list(expected):
        raise ModelError(f"{where}: graph {kind}s are {names}, metadata says {list(expected)}")
    for v in values:
        if v.type.tensor_type.elem_type != onnx.TensorProto.FLOAT:
            raise ModelError(f"{where}: {kind} {v.name!r} is not float32")
        got = _shape(v)
        want = expected[v.name]
        matches = len(got) == len(want) and all(
            g == w if w is not None else isinstance(g, str) for g, w in zip(got, want, strict=True)
        )
        if not matches:
            shown = ["T" if w is None else w for w in want]
            raise ModelError(
                f"{where}: {kind} {v.name!r} has shape {got}, metadata implies {shown} (T dynamic)"
            )


def _graph_constants(graph: onnx.GraphProto) -> list[np.ndarray]:
    """Every float tensor the graph holds as an initializer or a Constant node."""
    tensors = [numpy_helper.to_array(t) for t in graph.initializer]
    for node in graph.node:
        if node.op_type == "Constant":
            tensors.extend(numpy_helper.to_array(a.t) for a in node.attribute if a.type == a.TENSOR)
    return [t.astype(np.float64).ravel() for t in tensors if t.dtype.kind == "f"]


def _check_normalisation(where: str, meta: ModelMetadata, graph: onnx.GraphProto) -> None:
    """The mean/std of the metadata must be the ones the graph applies (as x or 1/x)."""
    if meta.normalisation.get("in_graph") is not True:
        raise ModelError(
            f"{where}: normalisation.in_graph must be true (the runtime feeds "
            "physical units and does not normalise)"
        )
    constants = _graph_constants(graph)
    for key in ("input_mean", "input_std", "output_mean", "output_std"):
        want = meta.norm(key)
        candidates = [want, 1.0 / want] if key.endswith("std") else [want, -want]
        found = any(
            c.shape == want.shape and np.allclose(c, w, rtol=1e-5, atol=1e-6)
            for c in constants
            for w in candidates
        )
        if not found:
            raise ModelError(
                f"{where}: normalisation.{key} of the metadata is not in the graph "
                "(model and metadata come from different exports?)"
            )


def _expected_io(meta: ModelMetadata, seq: int | None) -> tuple[dict, dict]:
    """Expected input and output shapes by name; ``None`` marks a dynamic axis."""
    state = list(meta.state["shape"])
    ins = dict.fromkeys(meta.onnx["stream_inputs"], state)
    outs = dict.fromkeys(meta.onnx["stream_outputs"], state)
    ins["x"] = [1, seq, len(meta.inputs)]
    outs["y"] = [1, seq, len(meta.outputs)]
    return ins, outs


def read_metadata(directory: Path, name: str) -> ModelMetadata:
    path = directory / f"{name}.json"
    if not path.exists():
        raise ModelError(f"{path}: model metadata missing (models dir {directory})")
    try:
        meta = ModelMetadata.read(path)
    except MetadataError as exc:
        raise ModelError(str(exc)) from exc
    if meta.name != name:
        raise ModelError(f"{path}: metadata is for {meta.name!r}, not {name!r}")
    return meta


def load_net(directory: str | Path, name: str, form: str = "stream") -> LoadedNet:
    """Load ``<name>.onnx`` (``form="stream"``) or ``<name>.seq.onnx`` (``"sequence"``)."""
    directory = Path(directory)
    meta = read_metadata(directory, name)
    filename = meta.onnx.get(form)
    if not isinstance(filename, str):
        raise ModelError(f"{directory / (name + '.json')}: onnx.{form} names no file")
    path = directory / filename
    where = str(path)
    if not path.exists():
        raise ModelError(f"{where}: ONNX file missing")
    digest = meta.onnx.get("sha256", {}).get(filename)
    if digest is not None and sha256_file(path) != digest:
        raise ModelError(f"{where}: sha256 differs from the metadata (corrupt or replaced file)")
    try:
        proto = onnx.load(str(path))
        onnx.checker.check_model(proto)
    except Exception as exc:  # onnx raises several unrelated types for a bad file
        raise ModelError(f"{where}: not a valid ONNX model ({type(exc).__name__}: {exc})") from exc
    ins, outs = _expected_io(meta, 1 if form == "stream" else None)
    _check_io(where, "input", list(proto.graph.input), ins)
    _check_io(where, "output", list(proto.graph.output), outs)
    _check_normalisation(where, meta, proto.graph)
    try:
        session = open_session(proto.SerializeToString())
    except Exception as exc:  # onnxruntime's errors are not one type
        raise ModelError(f"{where}: onnxruntime cannot load it ({exc})") from exc
    return LoadedNet(meta=meta, path=path, proto=proto, session=session)


def models_dir(configured: str | Path | None) -> Path:
    """The configured models folder, or the shipped one."""
    return Path(configured).expanduser() if configured else SHIPPED_MODELS
