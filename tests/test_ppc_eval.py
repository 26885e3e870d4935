"""Evaluation figures, runs, report and the latency benchmark's two methods."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from ppc_nets import export_set

from tailctl.bench.ppc import WindowPPC, bench
from tailctl.cli import main
from tailctl.config import load, with_backend
from tailctl.evaluation import evaluate, report, scoring
from tailctl.ppc.chain import FusedChain
from tailctl.ppc.models import load_net
from tailctl.ppc.pipeline import load_models
from tailctl.ppc.stream import StreamingSession


@pytest.fixture(scope="module")
def models_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return export_set(tmp_path_factory.mktemp("models"))


def test_rmse_per_axis_and_normalisation() -> None:
    t = np.zeros((4, 2))
    a = np.array([[3.0, 1.0], [-3.0, -1.0], [3.0, 1.0], [-3.0, -1.0]])
    assert scoring.rmse_yz(t, a) == (3.0, 1.0)
    assert scoring.nrmse_pct(3.0, 1.0) == pytest.approx(1.5)  # worse axis / 200 mm
    assert scoring.reduction_pct((4.0, 6.0), (1.0, 1.5)) == pytest.approx(75.0)
    with pytest.raises(ValueError, match="equal"):
        scoring.rmse_yz(t, a[:3])


def test_plan_holds_the_start_then_scores_all_but_the_warmup_loop() -> None:
    case = evaluate.Case("circle", 75.0, loops=3)
    p = evaluate.plan(case)
    loop = len(p.targets[p.scored]) // 2
    settle = round(evaluate.SETTLE_S / 0.02)
    assert np.all(p.targets[:settle] == p.targets[0])
    assert p.scored.start == settle + loop and p.scored.stop == len(p.targets)
    np.testing.assert_allclose(np.linalg.norm(p.targets[p.scored], axis=1), 60.0)
    sweep = evaluate.plan(evaluate.Case("sweep-z", 27.5, loops=2)).targets
    assert sweep[:, 0].max() == 0 and sweep[:, 1].min() == -25 and sweep[:, 1].max() == 30


def test_the_non_repeating_path_is_scored_from_its_first_tick_under_the_airflow_limit() -> None:
    p = evaluate.plan(evaluate.Case(evaluate.APERIODIC, evaluate.APERIODIC_SPEED_MM_S, 1))
    assert p.scored == slice(0, len(p.targets))  # no settling hold, no warm-up loop
    assert len(p.targets) * 0.02 == pytest.approx(evaluate.APERIODIC_S)
    speeds = np.linalg.norm(np.diff(p.targets, axis=0), axis=1) / 0.02
    assert speeds.mean() == pytest.approx(50.0, abs=0.1)
    assert speeds.max() < max(evaluate.SPEEDS)  # the fastest the shapes are asked for
    items = [i for i in evaluate.suite() if i.case.shape == evaluate.APERIODIC]
    assert {i.mode for i in items if i.feedback == "off" and i.tail == "default"} == set(
        evaluate.MODES
    )
    fed = {(i.feedback, i.tail) for i in items if i.mode == "ppc-ahead"}
    assert fed == {(f, t) for f in ("off", "estimate", "mocap") for t in ("default", "held-out")}


def test_the_non_repeating_path_on_the_twin_gives_the_lap_learner_nothing() -> None:
    """With mocap on the default twin: tracked from its first tick, no lap ever locked, and a
    row of its own in the feedback summary."""
    from tailctl.ppc.models import SHIPPED_MODELS
    from tailctl.ppc.pipeline import feedback_from_config

    cfg = with_backend(load(None), "mock")
    fb = feedback_from_config(cfg)
    assert fb is not None and fb.laps is not None
    case = evaluate.Case(evaluate.APERIODIC, evaluate.APERIODIC_SPEED_MM_S, 1)
    models = load_models(SHIPPED_MODELS)
    run = evaluate.closed_loop(cfg, models, case, "ppc-ahead", feedback="mocap", tip_feedback=fb)
    assert fb.laps.locks == 0
    assert run.row()["nrmse_pct"] < 1.5
    (row,) = report.feedback_summary([run])
    assert row["shapes"] == "non-repeating" and row["feedback"] == "mocap"


def test_fk_sim_feeds_the_setpoints_to_the_fk_net(models_dir: Path) -> None:
    models = load_models(models_dir)
    case = evaluate.Case("square", 80.0, loops=2)
    run = evaluate.fk_sim(models, case, "ik-only")
    p = evaluate.plan(case)
    ik, fk = (load_net(models_dir, n) for n in ("ik", "fk"))
    chain = FusedChain(ik, None, None, 40.0, 210.0)
    # Reproduce by hand: IK set-points (clipped), then FK of them from a zero state.
    fk_stream = StreamingSession(
        fk.session, {"h0": "h1", "c0": "c1"}, {"h0": fk.state_shape, "c0": fk.state_shape}, ["y"]
    )
    out = []
    for t in p.targets:
        pc = chain.step(t, t).p_cp
        out.append(fk_stream.step({"x": pc.astype(np.float32).reshape(1, 1, -1)})[0].ravel())
    np.testing.assert_allclose(run.achieved, np.array(out)[p.scored], atol=1e-4)
    assert run.row()["where"] == "fk_sim" and run.row()["mode"] == "ik-only"


def test_closed_loop_run_and_report(models_dir: Path, tmp_path: Path) -> None:
    """One closed-loop case through the daemon on the twin, then the report files."""
    models = load_models(models_dir)
    cfg = with_backend(load(None), "mock")
    case = evaluate.Case("hexagon", 85.0, loops=1)
    runs = [evaluate.closed_loop(cfg, models, case, m) for m in ("ik-only", "ppc")]
    runs += [evaluate.fk_sim(models, case, m) for m in ("ik-only", "ppc")]
    cl = runs[0]
    p = evaluate.plan(case)
    np.testing.assert_array_equal(cl.target, p.targets[p.scored])
    # The twin moved: the achieved path is not the rest pose repeated.
    assert np.ptp(cl.achieved, axis=0).max() > 1.0
    row = cl.row()
    assert set(row) >= {
        "where",
        "shape",
        "speed_mm_s",
        "mode",
        "rmse_y_mm",
        "rmse_z_mm",
        "nrmse_pct",
    }
    assert row["where"] == "closed_loop"
    written = report.write(runs, tmp_path / "rep")
    names = {p.name for p in written}
    assert {"eval.md", "eval.json", "closed_loop_hexagon.png", "fk_sim_hexagon.png"} <= names
    data = json.loads((tmp_path / "rep" / "eval.json").read_text())
    assert len(data["rows"]) == 4
    red = {(r["where"], r["mode"]): r["reduction_pct"] for r in data["reductions"]}
    ry = [scoring.rmse_yz(r.target, r.achieved) for r in runs[:2]]
    assert red[("closed_loop", "ppc")] == pytest.approx(scoring.reduction_pct(*ry), abs=0.05)
    assert "| hexagon | 85 | ppc |" in (tmp_path / "rep" / "eval.md").read_text()


def test_eval_cli_json_lines(
    models_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code = main(
        [
            "eval",
            "--json",
            "--models",
            str(models_dir),
            "--out",
            str(tmp_path),
            "--speeds",
            "70",
            "--loops",
            "1",
        ]
    )
    assert code == 0
    lines = [json.loads(x) for x in capsys.readouterr().out.splitlines()]
    assert {r["where"] for r in lines} == {"fk_sim"}
    assert {r["shape"] for r in lines} >= {"circle", "hexagon", "square"}
    modes = {(r["mode"], r["ik"]) for r in lines}
    assert ("ik-only", "ik_gru") in modes and ("ppc-ikp", "ikp") in modes
    assert not any(r["mode"].startswith("linear") for r in lines)  # no linear.json here


def test_window_method_equals_streaming_from_zero_state(models_dir: Path) -> None:
    """The paper's window run and 100 streamed steps from a zero state are the same PPC."""
    nets = {n: load_net(models_dir, n) for n in ("ik", "fk", "pcomp")}
    seq = {n: load_net(models_dir, n, "sequence") for n in ("ik", "fk", "pcomp")}
    window = WindowPPC(seq["ik"], seq["fk"], seq["pcomp"], 40.0, 210.0)
    stream = FusedChain(nets["ik"], nets["fk"], nets["pcomp"], 40.0, 210.0)
    targets = evaluate.plan(evaluate.Case("circle", 75.0, 1)).targets[100:200]
    for t in targets:
        last = stream.step(t, t).p_cp
    np.testing.assert_allclose(window.step(targets), last, atol=1e-4)


def test_bench_reports_the_documented_keys(models_dir: Path) -> None:
    figures = bench(models_dir, ticks=60, cold=10)
    for key in (
        "stream_median_us",
        "stream_p99_us",
        "window_median_us",
        "window_p99_us",
        "stream_cold_median_us",
        "stream_feedback_median_us",
        "estimate_median_us",
    ):
        assert figures[key] > 0
    assert figures["estimator"] == "estimator"  # the models folder has one
    assert figures["ratio"] == pytest.approx(
        figures["window_median_us"] / figures["stream_median_us"], rel=0.02
    )


def test_noise_draws_repeat_the_feedback_rows_only() -> None:
    """Each draw repeats every feedback run of the default mode (with the default twin's open
    loop, so the `off` figure has its draws too); the paper's tables keep one draw."""
    one = list(evaluate.suite())
    three = list(evaluate.suite(noise_draws=3))
    assert {i.noise for i in one} == {0}
    assert [i for i in three if i.noise == 0] == one
    repeated = [i for i in three if i.noise > 0]
    assert {i.mode for i in repeated} == {"ppc-ahead"}
    shaped = [i for i in one if i.case.shape not in evaluate.SWEEPS]
    feedback_runs = [i for i in shaped if i.mode == "ppc-ahead"]
    assert len(repeated) == 2 * len(feedback_runs)
    assert {(i.case, i.feedback, i.tail) for i in repeated} == {
        (i.case, i.feedback, i.tail) for i in feedback_runs
    }


def _run(
    noise: int,
    error_mm: float,
    feedback: str = "mocap",
    mode: str = "ppc-ahead",
    shape: str = "square",
) -> evaluate.Run:
    """A closed-loop run at 85 mm/s whose Z is off by ``error_mm`` throughout: its nRMSE is
    ``error_mm`` / 2 %."""
    target = np.zeros((50, 2))
    achieved = target + np.array([0.0, error_mm])
    case = evaluate.Case(shape, 85.0)
    return evaluate.Run("closed_loop", case, mode, "ik", target, achieved, feedback, noise=noise)


def test_feedback_summary_is_the_worst_over_draws_and_the_mean_of_each_draws_worst() -> None:
    # Draw 2's worst is its hexagon: the mean is over each draw's worst, not over runs.
    runs = [_run(0, 2.0), _run(1, 3.0), _run(2, 1.0), _run(2, 4.0, shape="hexagon")]
    (row,) = report.feedback_summary(runs)
    assert row["draws"] == 3 and row["runs"] == 4
    assert row["worst_nrmse_pct"] == pytest.approx(2.0)
    assert row["mean_worst_nrmse_pct"] == pytest.approx((1.0 + 1.5 + 2.0) / 3)
    assert "| default | mocap | non-static | 3 | 4 | 2.00 | 1.50 |" in report.markdown(runs)


def test_open_loop_tables_keep_the_first_noise_draw() -> None:
    """A later draw of the open loop feeds the feedback summary, never Table III's figures."""
    runs = [_run(0, 2.0, "off", "ppc"), _run(1, 9.0, "off", "ppc")]
    assert report.summary(runs)["closed_loop"]["ppc_nrmse_max_pct"] == pytest.approx(1.0)
    assert "(noise 1)" in report.markdown(runs)


def test_a_noise_draw_is_the_twins_seed(models_dir: Path) -> None:
    """Draws differ only in the twin's sensor and camera noise: another draw, another run;
    the same draw, the same run."""
    models = load_models(models_dir)
    cfg = with_backend(load(None), "mock")
    case = evaluate.Case("circle", 85.0, loops=1)
    a, b, again = (
        evaluate.closed_loop(cfg, models, case, "ppc", feedback="mocap", seed=s) for s in (0, 1, 0)
    )
    assert (a.noise, b.noise) == (0, 1)
    assert not np.array_equal(a.achieved, b.achieved)
    np.testing.assert_array_equal(a.achieved, again.achieved)
    assert a.row()["noise"] == 0 and b.row()["noise"] == 1


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--sim", "--noise-draws", "0"], "--noise-draws must be at least 1, got 0"),
        (["--noise-draws", "2"], "--noise-draws draws the twin's noise: add --sim"),
    ],
)
def test_eval_refuses_noise_draws_it_cannot_run(
    args: list[str], message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["eval", *args]) == 2
    assert message in capsys.readouterr().err
