"""Model loading: a good set loads; a missing, corrupt or mismatched model is a clear error."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import onnx
import pytest
from ppc_nets import export_net, export_set

from tailctl.ppc.metadata import sha256_file
from tailctl.ppc.models import ModelError, load_net, session_options
from tailctl.ppc.stream import StreamingSession


@pytest.fixture(scope="module")
def good(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return export_set(tmp_path_factory.mktemp("models"))


@pytest.fixture
def models(good: Path, tmp_path: Path) -> Path:
    """A private copy a test may damage."""
    return Path(shutil.copytree(good, tmp_path / "m"))


def _edit_json(path: Path, edit) -> None:  # type: ignore[no-untyped-def]
    d = json.loads(path.read_text())
    edit(d)
    path.write_text(json.dumps(d))


def test_session_options_are_single_threaded_sequential_without_spinning() -> None:
    so = session_options()
    assert so.intra_op_num_threads == 1
    assert so.inter_op_num_threads == 1
    assert so.execution_mode.name == "ORT_SEQUENTIAL"
    assert so.get_session_config_entry("session.intra_op.allow_spinning") == "0"


@pytest.mark.parametrize("name", ["fk", "ik", "ikp", "pcomp", "ik_gru"])
def test_every_standard_net_loads_in_both_forms(good: Path, name: str) -> None:
    net = load_net(good, name)
    assert net.name == name
    seq = load_net(good, name, "sequence")
    assert seq.session.get_inputs()[0].shape[1] != 1  # the sequence axis is dynamic
    expected_states = ["h0"] if name == "ik_gru" else ["h0", "c0"]
    assert net.state_inputs == expected_states


def test_streaming_steps_equal_one_sequence_run(good: Path) -> None:
    """The state carried tick to tick gives the same outputs as the whole window at once."""
    stream, seq = load_net(good, "ik"), load_net(good, "ik", "sequence")
    steps = StreamingSession(
        stream.session,
        {"h0": "h1", "c0": "c1"},
        {"h0": stream.state_shape, "c0": stream.state_shape},
        ["y"],
    )
    t = np.arange(30)
    x = np.stack((60 * np.cos(t / 5), 60 * np.sin(t / 5)), axis=1).astype(np.float32)
    streamed = np.concatenate([steps.step({"x": x[k].reshape(1, 1, 2)})[0][0] for k in t])
    zeros = np.zeros(stream.state_shape, np.float32)
    (whole,) = seq.session.run(["y"], {"x": x[None], "h0": zeros, "c0": zeros})
    np.testing.assert_allclose(streamed, whole[0], atol=1e-5)
    steps.reset()
    first = steps.step({"x": x[0].reshape(1, 1, 2)})[0]
    np.testing.assert_allclose(first[0, 0], whole[0, 0], atol=1e-5)


def test_missing_metadata_names_the_file(models: Path) -> None:
    (models / "fk.json").unlink()
    with pytest.raises(ModelError, match=r"fk\.json: model metadata missing"):
        load_net(models, "fk")


def test_missing_onnx_file(models: Path) -> None:
    (models / "pcomp.onnx").unlink()
    with pytest.raises(ModelError, match=r"pcomp\.onnx: ONNX file missing"):
        load_net(models, "pcomp")


def test_corrupt_metadata_json(models: Path) -> None:
    (models / "ik.json").write_text('{"format": "tailctl-model/1", "name": ')
    with pytest.raises(ModelError, match=r"ik\.json"):
        load_net(models, "ik")


def test_checksum_mismatch_is_corruption(models: Path) -> None:
    path = models / "ik.onnx"
    data = bytearray(path.read_bytes())
    data[-20] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(ModelError, match="sha256 differs"):
        load_net(models, "ik")


def test_unparsable_onnx_even_with_matching_checksum(models: Path) -> None:
    (models / "ik.onnx").write_bytes(b"this is not a protobuf")
    _edit_json(
        models / "ik.json",
        lambda d: d["onnx"]["sha256"].update({"ik.onnx": sha256_file(models / "ik.onnx")}),
    )
    with pytest.raises(ModelError, match="not a valid ONNX model"):
        load_net(models, "ik")


def test_hidden_size_mismatch(models: Path) -> None:
    """Metadata from one export, graph from another with a different LSTM size."""
    other = models / "other"
    other.mkdir()
    export_net(other, "fk", hidden=12, fc1=6)
    shutil.copy(other / "fk.onnx", models / "fk.onnx")
    _edit_json(models / "fk.json", lambda d: d["onnx"]["sha256"].pop("fk.onnx"))
    with pytest.raises(ModelError, match=r"input 'h0' has shape \[1, 1, 12\].*\[1, 1, 8\]"):
        load_net(models, "fk")


def test_normalisation_mismatch(models: Path) -> None:
    def shift(d: dict) -> None:
        d["normalisation"]["output_mean"][3] += 7.0

    _edit_json(models / "ik.json", shift)
    with pytest.raises(ModelError, match=r"normalisation\.output_mean .* not in the graph"):
        load_net(models, "ik")


def test_graph_output_names_must_match(models: Path) -> None:
    path = models / "pcomp.onnx"
    proto = onnx.load(str(path))
    for node in proto.graph.node:
        node.output[:] = ["c_last" if o == "c1" else o for o in node.output]
    for out in proto.graph.output:
        if out.name == "c1":
            out.name = "c_last"
    onnx.save(proto, str(path))
    _edit_json(models / "pcomp.json", lambda d: d["onnx"]["sha256"].pop("pcomp.onnx"))
    with pytest.raises(ModelError, match=r"graph outputs are \['y', 'h1', 'c_last'\]"):
        load_net(models, "pcomp")


def test_wrong_feature_count(models: Path) -> None:
    def drop(d: dict) -> None:
        d["inputs"] = d["inputs"][:9]

    _edit_json(models / "fk.json", drop)
    with pytest.raises(ModelError, match=r"fk\.json"):
        load_net(models, "fk")


def test_metadata_for_another_net(models: Path) -> None:
    shutil.copy(models / "ik.json", models / "ikp.json")
    with pytest.raises(ModelError, match="metadata is for 'ik', not 'ikp'"):
        load_net(models, "ikp")


def test_pcomp_reports_the_tip_or_in_older_files_kpa(models: Path) -> None:
    """P-comp is scored by the tip it leaves through the FK; a folder exported while it was
    fitted to ΔP targets (test RMSE in kPa) still loads, one with neither is refused."""
    path = models / "pcomp.json"
    meta = json.loads(path.read_text())
    assert set(meta["test_rmse"]) == {"y_mm", "z_mm"}
    load_net(models, "pcomp")
    meta["test_rmse"] = {"kpa": 3.84}
    path.write_text(json.dumps(meta))
    load_net(models, "pcomp")
    meta["test_rmse"] = {"z_mm": 2.0}
    path.write_text(json.dumps(meta))
    with pytest.raises(ModelError, match="test_rmse lacks 'y_mm'"):
        load_net(models, "pcomp")
