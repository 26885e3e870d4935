"""The PPC pipeline: composition, modes, look-ahead, clipping, state resets, FK estimate."""

from __future__ import annotations

import dataclasses
import shutil
from collections import Counter
from pathlib import Path

import numpy as np
import onnx
import pytest
from onnx import helper, numpy_helper
from ppc_nets import export_seqnet, export_set

from tailctl.learn.nets import DEFAULT
from tailctl.learn.ridge import fit_ridge
from tailctl.ppc import chain
from tailctl.ppc.chain import FusedChain, SeparateChain, lean_stream, net_stream
from tailctl.ppc.feedback import FeedbackTuning, TipFeedback
from tailctl.ppc.lean import lean_net
from tailctl.ppc.learned import Learned
from tailctl.ppc.models import SHIPPED_MODELS, LoadedNet, load_net, open_session
from tailctl.ppc.pipeline import Pipeline, PipelineError, load_models
from tailctl.ppc.reach import kpa_per_mm
from tailctl.ppc.stream import StreamingSession

LO, HI = 40.0, 210.0


@pytest.fixture(scope="module")
def models_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = export_set(tmp_path_factory.mktemp("models"))
    rng = np.random.default_rng(1)
    t = rng.uniform(-80, 80, (200, 2))
    p = 101 + t @ rng.normal(size=(2, 10)) * 0.3
    fit_ridge(t, p, alpha=1e-3).write(d)
    return d


def _circle(n: int, phase: float = 0.0) -> np.ndarray:
    k = np.arange(n) / 25 + phase
    return np.stack((60 * np.cos(k), 60 * np.sin(k)), axis=1)


def _net_stream(models, name: str) -> StreamingSession:  # type: ignore[no-untyped-def]
    net = models.nets[name]
    return StreamingSession(
        net.session,
        dict(zip(net.state_inputs, net.state_outputs, strict=True)),
        dict.fromkeys(net.state_inputs, net.state_shape),
        ["y"],
    )


def _run(p: Pipeline, traj: np.ndarray, start_tick: int = 0) -> np.ndarray:
    la = p.lookahead
    out = []
    for i in range(len(traj) - la):
        out.append(p.step(start_tick + i, traj[i], traj[i + la]).p_cp)
    return np.array(out)


@pytest.mark.parametrize("fused", [True, False])
def test_ppc_is_ik_plus_pcomp_of_the_fk_error(models_dir: Path, fused: bool) -> None:
    """P_cp = IK(T) + Pcomp(T − FK(IK(T))), each net streamed on its own: the paper's Fig. 2."""
    models = load_models(models_dir)
    p = Pipeline(models, "ppc", LO, HI, fused=fused)
    ik, fk, pc = (_net_stream(models, n) for n in ("ik", "fk", "pcomp"))
    for i, t in enumerate(_circle(40)):
        x = t.astype(np.float32).reshape(1, 1, 2)
        (p_md,) = ik.step({"x": x})
        (t_md,) = fk.step({"x": p_md})
        (dp,) = pc.step({"x": x - t_md})
        out = p.step(i, t, t)
        np.testing.assert_allclose(out.p_md, p_md.ravel(), atol=1e-4)
        np.testing.assert_allclose(out.t_md, t_md.ravel(), atol=1e-4)
        np.testing.assert_allclose(out.p_cp, np.clip((p_md + dp).ravel(), LO, HI), atol=1e-4)


@pytest.mark.parametrize("mode", ["ik-only", "ppc", "ppc-ikp"])
def test_fused_graph_equals_separate_sessions(models_dir: Path, mode: str) -> None:
    models = load_models(models_dir)
    traj = _circle(60)
    a = _run(Pipeline(models, mode, LO, HI, fused=True), traj)
    b = _run(Pipeline(models, mode, LO, HI, fused=False), traj)
    np.testing.assert_allclose(a, b, atol=1e-4)


def test_ppc_ikp_feeds_the_target_ten_ticks_ahead_to_ikp_only(models_dir: Path) -> None:
    models = load_models(models_dir)
    p = Pipeline(models, "ppc-ikp", LO, HI)
    assert p.lookahead == 10
    ikp, fk, pc = (_net_stream(models, n) for n in ("ikp", "fk", "pcomp"))
    traj = _circle(50)
    for i in range(40):
        now = traj[i].astype(np.float32).reshape(1, 1, 2)
        ahead = traj[i + 10].astype(np.float32).reshape(1, 1, 2)
        (p_md,) = ikp.step({"x": ahead})
        (t_md,) = fk.step({"x": p_md})
        (dp,) = pc.step({"x": now - t_md})
        out = p.step(i, traj[i], traj[i + 10])
        np.testing.assert_allclose(out.p_cp, np.clip((p_md + dp).ravel(), LO, HI), atol=1e-4)


def test_ik_only_and_the_gru_variant(models_dir: Path) -> None:
    models = load_models(models_dir)
    traj = _circle(20)
    for ik_name in ("ik", "ik_gru"):
        p = Pipeline(models, "ik-only", LO, HI, ik=ik_name)
        s = _net_stream(models, ik_name)
        for i, t in enumerate(traj):
            (want,) = s.step({"x": t.astype(np.float32).reshape(1, 1, 2)})
            out = p.step(i, t, t)
            np.testing.assert_allclose(out.p_cp, np.clip(want.ravel(), LO, HI), atol=1e-4)
            assert np.isnan(out.t_md).all()


def test_setpoints_are_clipped_to_the_limits(models_dir: Path) -> None:
    models = load_models(models_dir)
    free = Pipeline(models, "ppc", -1e6, 1e6)
    raw = _run(free, _circle(30))
    lo, hi = np.percentile(raw, 30), np.percentile(raw, 70)
    clipped = _run(Pipeline(models, "ppc", lo, hi), _circle(30))
    assert clipped.min() >= lo - 1e-4 and clipped.max() <= hi + 1e-4
    np.testing.assert_allclose(clipped, np.clip(raw, lo, hi), atol=1e-3)
    assert (raw < lo).any() and (raw > hi).any()  # the clip had something to do


def test_a_gap_in_ticks_resets_the_state(models_dir: Path) -> None:
    models = load_models(models_dir)
    traj = _circle(40)
    p = Pipeline(models, "ppc", LO, HI)
    _run(p, traj[:20])
    after_gap = _run(p, traj[20:], start_tick=25)  # ticks 20..24 missing
    fresh = _run(Pipeline(models, "ppc", LO, HI), traj[20:])
    np.testing.assert_allclose(after_gap, fresh, atol=1e-5)
    # Without a gap the state carries over and the outputs differ from a fresh start.
    q = Pipeline(models, "ppc", LO, HI)
    _run(q, traj[:20])
    carried = _run(q, traj[20:], start_tick=20)
    assert np.abs(carried - fresh).max() > 1e-3


def test_reset_and_mode_change_restart_from_zero_state(models_dir: Path) -> None:
    models = load_models(models_dir)
    traj = _circle(30)
    p = Pipeline(models, "ppc", LO, HI)
    first = _run(p, traj)
    p.reset()
    np.testing.assert_allclose(_run(p, traj, start_tick=30), first, atol=1e-5)
    p.set_mode("ik-only")
    p.set_mode("ppc")
    np.testing.assert_allclose(_run(p, traj, start_tick=60), first, atol=1e-5)


def test_linear_modes_use_the_ridge_map(models_dir: Path) -> None:
    models = load_models(models_dir)
    assert models.linear is not None
    traj = _circle(30)
    p = Pipeline(models, "linear", LO, HI)
    np.testing.assert_allclose(_run(p, traj), np.clip(models.linear.predict(traj), LO, HI))
    p.set_mode("linear-ahead")
    assert p.lookahead == 10
    np.testing.assert_allclose(_run(p, traj), np.clip(models.linear.predict(traj[10:]), LO, HI))


def test_unavailable_mode_is_refused_with_the_reason(models_dir: Path, tmp_path: Path) -> None:
    d = Path(shutil.copytree(models_dir, tmp_path / "m"))
    (d / "pcomp.onnx").unlink()
    models = load_models(d)
    assert "pcomp.onnx: ONNX file missing" in models.errors["pcomp"]
    with pytest.raises(PipelineError, match=r"mode ppc unavailable: .*pcomp\.onnx"):
        Pipeline(models, "ppc", LO, HI)
    p = Pipeline(models, "ik-only", LO, HI)  # what does not need P-comp still runs
    with pytest.raises(PipelineError, match="ppc-ikp unavailable"):
        p.set_mode("ppc-ikp")
    assert p.mode == "ik-only"
    with pytest.raises(PipelineError, match="unknown mode"):
        p.set_mode("magic")


@pytest.mark.parametrize("estimator", ["estimator", "fk"])
def test_the_estimate_streams_the_measured_pressures_through_the_estimator(
    models_dir: Path, tmp_path: Path, estimator: str
) -> None:
    """The estimator net when the folder has one; a folder without one (made before it)
    estimates through the chain's FK."""
    directory = models_dir
    if estimator == "fk":
        directory = tmp_path / "models"
        shutil.copytree(models_dir, directory)
        for f in directory.glob("estimator.*"):
            f.unlink()
    models = load_models(directory)
    p = Pipeline(models, "ppc", LO, HI)
    assert p.estimator == estimator
    # left out is not an error: the estimator is optional
    assert "estimator" not in models.errors and p.estimator_error is None
    net = _net_stream(models, estimator)
    rng = np.random.default_rng(3)
    for _ in range(15):
        kpa = rng.uniform(60, 140, 10)
        (want,) = net.step({"x": kpa.astype(np.float32).reshape(1, 1, 10)})
        np.testing.assert_allclose(p.estimate(kpa), want.ravel(), atol=1e-5)


def test_a_broken_estimator_falls_back_to_the_fk_and_says_why(
    models_dir: Path, tmp_path: Path
) -> None:
    directory = tmp_path / "models"
    shutil.copytree(models_dir, directory)
    (directory / "estimator.onnx").write_bytes(b"not onnx")
    p = Pipeline(load_models(directory), "ppc", LO, HI)
    assert p.estimator == "fk"
    assert p.estimator_error is not None and "estimator.onnx" in p.estimator_error


def test_non_finite_target_is_an_error_not_a_setpoint(models_dir: Path) -> None:
    p = Pipeline(load_models(models_dir), "ppc", LO, HI)
    with pytest.raises(PipelineError, match="non-finite"):
        p.step(0, np.array([np.nan, 0.0]), np.array([np.nan, 0.0]))


def test_lean_fusion_folds_the_standard_export(models_dir: Path) -> None:
    """Normalisation and both FC layers fold away: 3 nodes a net, same set-points."""
    from collections import Counter

    from tailctl.ppc.chain import FusedChain, SeparateChain

    models = load_models(models_dir)
    ik, fk, pc = (models.nets[n] for n in ("ik", "fk", "pcomp"))
    lean = FusedChain(ik, fk, pc, LO, HI)
    assert lean.folded == ("ik", "fk", "pcomp")
    ops = Counter(n.op_type for n in lean.proto.graph.node)
    assert ops["LSTM"] == 3 and ops["MatMul"] == 3 and "Transpose" not in ops and "Div" not in ops
    spliced = FusedChain(ik, fk, pc, LO, HI, lean=False)
    assert len(spliced.proto.graph.node) > 3 * len(lean.proto.graph.node) // 2
    sep = SeparateChain(ik, fk, pc, LO, HI)
    for t in _circle(50):
        want = sep.step(t, t).p_cp
        np.testing.assert_allclose(lean.step(t, t).p_cp, want, atol=1e-3)
        np.testing.assert_allclose(spliced.step(t, t).p_cp, want, atol=1e-4)


def test_an_unknown_graph_shape_is_spliced_unchanged(models_dir: Path) -> None:
    """A ReLU between FC1 and FC2 is not the foldable pattern: used as exported."""
    import dataclasses

    import onnx
    from onnx import helper

    from tailctl.ppc.chain import FusedChain, SeparateChain
    from tailctl.ppc.lean import lean_net
    from tailctl.ppc.models import open_session

    models = load_models(models_dir)
    ik = models.nets["ik"]
    proto = onnx.ModelProto()
    proto.CopyFrom(ik.proto)
    nodes = list(proto.graph.node)
    add1 = next(n for n in nodes if n.op_type == "Add")
    mm2 = [n for n in nodes if n.op_type == "MatMul"][1]
    relu = helper.make_node("Relu", [add1.output[0]], ["fc1_relu"])
    mm2.input[list(mm2.input).index(add1.output[0])] = "fc1_relu"
    del proto.graph.node[:]
    for n in nodes:
        proto.graph.node.append(n)
        if n is add1:
            proto.graph.node.append(relu)
    relu_ik = dataclasses.replace(ik, proto=proto, session=open_session(proto.SerializeToString()))
    assert lean_net(relu_ik) is None
    fused = FusedChain(relu_ik, None, None, LO, HI)
    assert fused.folded == ()
    sep = SeparateChain(relu_ik, None, None, LO, HI)
    plain = SeparateChain(ik, None, None, LO, HI)
    differs = False
    for t in _circle(20):
        want = sep.step(t, t).p_cp
        np.testing.assert_allclose(fused.step(t, t).p_cp, want, atol=1e-4)
        differs |= not np.allclose(plain.step(t, t).p_cp, want, atol=1e-3)
    assert differs  # the ReLU changed the function, and the fused graph kept it


@pytest.fixture(scope="module")
def shipped() -> dict[str, LoadedNet]:
    return {n: load_net(SHIPPED_MODELS, n) for n in ("ik", "fk", "pcomp", "estimator")}


def _turning_circle(n: int, radius: float) -> np.ndarray:
    """A circle that turns back halfway, so every pressure the IK makes of it reverses."""
    k = np.minimum(np.arange(n), n - np.arange(n)) / 12
    return radius * np.stack((np.cos(k), np.sin(k)), axis=1)


def _turned(net: LoadedNet, x: np.ndarray) -> set[float]:
    """The play half-widths of ``net`` whose operator moved both ways on some input of x."""
    xn = (x - net.meta.norm("input_mean")) / net.meta.norm("input_std")
    turned = set()
    for r in net.meta.architecture["play"]:
        z = np.zeros(xn.shape[1])
        up = down = np.zeros(xn.shape[1], bool)
        for row in xn:
            new = np.maximum(row - r, np.minimum(row + r, z))
            up, down, z = up | (new > z), down | (new < z), new
        if (up & down).any():
            turned.add(r)
    return turned


def _same_ticks(a: FusedChain, b: SeparateChain, path: np.ndarray) -> np.ndarray:
    """Asserts both chains give the same set-points, IK pressures and FK tips (1e-3 kPa, mm)
    on ``path``; returns the IK pressures."""
    p_md = []
    for t in path:
        got, want = a.step(t, t), b.step(t, t)
        np.testing.assert_allclose(got.p_cp, want.p_cp, atol=1e-3)
        np.testing.assert_allclose(got.p_md, want.p_md, atol=1e-3)
        np.testing.assert_allclose(got.t_md, want.t_md, atol=1e-3)
        p_md.append(want.p_md)
    return np.array(p_md)


def _replaced(net: LoadedNet, proto: onnx.ModelProto) -> LoadedNet:
    return dataclasses.replace(net, proto=proto, session=open_session(proto.SerializeToString()))


def test_lean_fusion_folds_the_shipped_front_end_fk(shipped: dict[str, LoadedNet]) -> None:
    """The shipped FK's play operators and linear path fold and its LSTM, read out by zeros,
    goes: same set-points as the separate sessions over 240 ticks that fill the FIR's
    history and turn play operators of every width."""
    ik, fk, pcomp = (shipped[n] for n in ("ik", "fk", "pcomp"))
    fused = FusedChain(ik, fk, pcomp, LO, HI)
    assert fused.folded == ("ik", "fk", "pcomp")
    ops = Counter(n.op_type for n in fused.proto.graph.node)
    assert ops["LSTM"] == 2 and "Slice" not in ops and "Reshape" not in ops
    widths = {
        i.name: i.type.tensor_type.shape.dim[2].dim_value
        for i in fused.proto.graph.input
        if i.name.startswith("fk_")
    }
    # 10 inputs + 50 play outputs and 31 ticks × 2 outputs of partial sums, not 2 × 1924
    assert widths == {"fk_play0": 60, "fk_fir0": 62}
    p_md = _same_ticks(fused, SeparateChain(ik, fk, pcomp, LO, HI), _turning_circle(240, 85))
    assert _turned(fk, p_md) == set(fk.meta.architecture["play"])


def test_a_front_end_fk_with_a_recurrent_read_out_folds_it_too(
    shipped: dict[str, LoadedNet],
) -> None:
    """FC2 made non-zero: the folded FK keeps its LSTM beside the linear path, and agrees."""
    ik, fk, pcomp = (shipped[n] for n in ("ik", "fk", "pcomp"))
    proto = onnx.ModelProto()
    proto.CopyFrom(fk.proto)
    fc2 = [n for n in proto.graph.node if n.op_type == "MatMul"][1]  # FC1, FC2, the linear path
    weight = next(t for t in proto.graph.initializer if t.name == fc2.input[1])
    rng = np.random.default_rng(0)
    shape = numpy_helper.to_array(weight).shape
    weight.CopyFrom(
        numpy_helper.from_array(rng.normal(0, 0.05, shape).astype(np.float32), weight.name)
    )
    read_out = _replaced(fk, proto)
    folded, shipped_form = lean_net(read_out), lean_net(fk)
    assert folded is not None and folded.rnn is not None
    assert shipped_form is not None and shipped_form.rnn is None
    fused = FusedChain(ik, read_out, pcomp, LO, HI)
    assert fused.folded == ("ik", "fk", "pcomp")
    assert Counter(n.op_type for n in fused.proto.graph.node)["LSTM"] == 3
    path = _turning_circle(200, 70)
    _same_ticks(fused, SeparateChain(ik, read_out, pcomp, LO, HI), path)
    shipped_fk = SeparateChain(ik, fk, pcomp, LO, HI)
    fused.reset()
    moved = max(np.abs(fused.step(t, t).t_md - shipped_fk.step(t, t).t_md).max() for t in path)
    assert moved > 0.1  # mm: the LSTM's read-out is in the tip


@pytest.mark.parametrize(
    "front",
    [
        {"cell": "gru"},  # play operators and the linear path
        {"taps": 0},  # play operators alone
        {"play": (), "cell": "gru"},  # the linear path alone
    ],
    ids=["play+fir gru", "play lstm", "fir gru"],
)
def test_every_front_end_the_trainer_exports_folds_and_reproduces_its_net(
    tmp_path: Path, front: dict[str, object]
) -> None:
    """Play operators and/or the linear path, LSTM or GRU, a recurrent read-out: folded, the
    same tips over a random walk of pressures."""
    spec = dataclasses.replace(DEFAULT["fk"], hidden=6, fc1=5, **front)
    net = load_net(export_seqnet(tmp_path, spec), "fk")
    lean = lean_net(net)
    assert lean is not None and lean.rnn is not None  # random weights: a read-out
    assert (lean.fir is not None) == bool(spec.taps) and lean.play_r.size == 10 * len(spec.play)
    alone, plain = lean_stream(net), net_stream(net)
    assert "net_h0" in alone.state()  # the lean form, not the net's own graph
    rng = np.random.default_rng(1)
    kpa = 100 + np.cumsum(rng.normal(0, 8, (200, 10)), axis=0)  # a random walk: it turns
    for x in kpa.astype(np.float32).reshape(-1, 1, 1, 10):
        np.testing.assert_allclose(alone.step({"x": x})[0], plain.step({"x": x})[0], atol=1e-3)


def test_a_front_end_graph_it_does_not_know_is_spliced_unchanged(
    shipped: dict[str, LoadedNet],
) -> None:
    """A ReLU on the play outputs is not a pattern `lean_net` knows: the FK is used as
    exported, the other two still folded."""
    ik, fk, pcomp = (shipped[n] for n in ("ik", "fk", "pcomp"))
    proto = onnx.ModelProto()
    proto.CopyFrom(fk.proto)
    nodes = list(proto.graph.node)
    play = next(n for n in nodes if n.op_type == "Max")
    for n in nodes:
        n.input[:] = ["play_relu" if i == play.output[0] else i for i in n.input]
    del proto.graph.node[:]
    for n in nodes:
        proto.graph.node.append(n)
        if n is play:
            proto.graph.node.append(helper.make_node("Relu", [play.output[0]], ["play_relu"]))
    relu_fk = _replaced(fk, proto)
    assert lean_net(relu_fk) is None and lean_stream(relu_fk).state().keys() == {"h0", "c0"}
    fused = FusedChain(ik, relu_fk, pcomp, LO, HI)
    assert fused.folded == ("ik", "pcomp")
    path = _turning_circle(100, 60)
    _same_ticks(fused, SeparateChain(ik, relu_fk, pcomp, LO, HI), path)
    fused.reset()
    plain = SeparateChain(ik, fk, pcomp, LO, HI)
    assert max(np.abs(fused.step(t, t).t_md - plain.step(t, t).t_md).max() for t in path) > 0.1


@pytest.mark.parametrize("wrong", ["widest play 2 % wider", "oldest tap dropped"])
def test_a_lean_form_that_does_not_reproduce_its_net_is_not_used(
    shipped: dict[str, LoadedNet], monkeypatch: pytest.MonkeyPatch, wrong: str
) -> None:
    """A fold a little off (on the check's inputs by 0.03 mm, a play width 2 % out, or 1.5 mm,
    the oldest tap dropped) is caught before use: that FK is spliced as exported."""
    ik, fk, pcomp = (shipped[n] for n in ("ik", "fk", "pcomp"))
    right = lean_net(fk)
    assert right is not None and right.fir is not None
    if wrong.startswith("widest"):
        play_r = right.play_r.copy()
        play_r[-10:] *= 1.02
        bad = dataclasses.replace(right, play_r=play_r)
    else:
        fir = right.fir.copy()
        fir[:, -2:] = 0.0  # the weights of the features 31 ticks back
        bad = dataclasses.replace(right, fir=fir)
    monkeypatch.setattr(chain, "lean_net", lambda net: bad if net is fk else lean_net(net))
    assert chain.checked_lean(fk) is None
    assert FusedChain(ik, fk, pcomp, LO, HI).folded == ("ik", "pcomp")


def test_the_shipped_estimator_streams_folded_with_the_same_estimates(
    shipped: dict[str, LoadedNet],
) -> None:
    """The tip estimate runs the estimator folded (its LSTM, read out by zeros, gone): the
    same estimates over swings wider than every play operator."""
    net = shipped["estimator"]
    lean = lean_stream(net)
    assert lean.state().keys() == {"net_play0", "net_fir0"}  # its LSTM is read out by zeros
    plain = net_stream(net)
    t = np.arange(300)[:, None]
    # Every pressure swings ±2.5 std (wider than every play operator) and back, in turn.
    swing = 2.5 * np.sin(2 * np.pi * t / 60 + np.arange(10)) * np.minimum(1, t / 100)
    kpa = net.meta.norm("input_mean") + net.meta.norm("input_std") * swing
    assert _turned(net, kpa) == set(net.meta.architecture["play"])
    p = Pipeline(load_models(SHIPPED_MODELS), "ppc", LO, HI)
    assert p.estimator == "estimator"
    for x in kpa:
        feed = {"x": x.astype(np.float32).reshape(1, 1, 10)}
        (want,) = plain.step(feed)
        np.testing.assert_allclose(lean.step(feed)[0], want, atol=1e-3)
        np.testing.assert_allclose(p.estimate(x), want.ravel(), atol=1e-3)


def test_ppc_ahead_aims_the_whole_ppc_at_the_target_k_ticks_on(models_dir: Path) -> None:
    models = load_models(models_dir)
    ahead = Pipeline(models, "ppc-ahead", LO, HI, ahead_ticks=6)
    assert ahead.lookahead == 6
    plain = Pipeline(models, "ppc", LO, HI)
    traj = _circle(50)
    for i in range(44):
        got = ahead.step(i, traj[i], traj[i + 6])
        want = plain.step(i, traj[i + 6], traj[i + 6])
        np.testing.assert_allclose(got.p_cp, want.p_cp, atol=1e-5)
        np.testing.assert_allclose(got.t_md, want.t_md, atol=1e-5)


def test_an_aim_past_the_iks_bound_goes_on_along_the_iks_trend() -> None:
    """A tail that needs reach, on a chain of half the gain: the set-points are those of the
    IK's part of each aim plus the rest along the IK's trend, clipped to the limits."""
    models = load_models(SHIPPED_MODELS)
    learned = Learned((0.5, 0.0, 0.0, 0.5, 0.0, -0.1), tuple(np.eye(3).ravel() * 1e-4), (0.0, 0.0))
    aimer, shadow = (TipFeedback("estimate", FeedbackTuning(lag_ticks=6)) for _ in range(2))
    for fb in (aimer, shadow):
        fb.restore(dataclasses.replace(learned, reach_mm=60.0))
    reaching = Pipeline(models, "ppc-ahead", LO, HI, ahead_ticks=6, feedback=aimer)
    plain = Pipeline(models, "ppc-ahead", LO, HI, ahead_ticks=6)
    trend = kpa_per_mm(models.nets["ik"])
    traj = _circle(80)
    for i in range(74):
        ik_part = shadow.aim(i + 6, traj[i + 6])
        beyond, shift = np.array(shadow.beyond), ik_part - traj[i + 6]
        assert np.linalg.norm(beyond) > 20.0  # 60 mm circles at half the gain
        got = reaching.step(i, traj[i], traj[i + 6])
        ik_only = plain.step(i, traj[i] + shift, traj[i + 6] + shift)
        np.testing.assert_allclose(got.p_cp, np.clip(ik_only.p_cp + beyond @ trend, LO, HI))
        np.testing.assert_allclose(got.p_md, ik_only.p_md)


def test_pipeline_from_config_uses_the_configured_folder_mode_and_limits(
    models_dir: Path,
) -> None:
    import dataclasses

    from tailctl.config import load
    from tailctl.ppc.models import SHIPPED_MODELS
    from tailctl.ppc.models import models_dir as resolve
    from tailctl.ppc.pipeline import pipeline_from_config

    cfg = load(None)
    cfg = dataclasses.replace(
        cfg,
        ppc=dataclasses.replace(
            cfg.ppc, models_dir=str(models_dir), mode="ppc-ahead", ahead_ticks=5
        ),
        limits=dataclasses.replace(cfg.limits, min_kpa=90.0, max_kpa=110.0),
    )
    p = pipeline_from_config(cfg)
    assert p.mode == "ppc-ahead" and p.lookahead == 5
    out = _run(p, _circle(30))
    assert out.min() >= 90.0 - 1e-4 and out.max() <= 110.0 + 1e-4
    assert resolve(None) == SHIPPED_MODELS  # unset: the shipped models
