"""The recipe that holds across data sets (issue 25): the FIR path inside the net starts as the
ridge FIR, the auto schedule's rate and length follow the data, and a 3-channel 12 Hz arm
trains with the default command without a validation spike and beats its FIR."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from tailctl.cli import main
from tailctl.learn import schedule
from tailctl.learn.baseline import fit_fir
from tailctl.learn.nets import DEFAULT, TABLE_I, NetSpec, build
from tailctl.learn.pipeline import load_checkpoint
from tailctl.learn.train import SPIKE, TrainConfig, _streams, _Windows, fit, stream_mse
from tests.test_learn_channels import arm_dataset

TAPS = 6


def _sequences(seed: int, n: int = 3, ticks: int = 400) -> list[tuple[np.ndarray, np.ndarray]]:
    """Random 2-input sequences and a lagged nonlinear 2-D response; each sequence's first row
    is the inputs' mean, so a history repeating it (the FIR baseline's start) is the zero
    history of the net's normalised inputs."""
    rng = np.random.default_rng(seed)
    xs = [np.cumsum(rng.normal(0, 1, (ticks, 2)), axis=0) for _ in range(n)]
    mean = np.concatenate([x[1:] for x in xs]).mean(axis=0)
    for x in xs:
        x[0] = mean
    ys = []
    for x in xs:
        lag = np.concatenate([x[:2], x[:-2]])
        ys.append(np.stack([x[:, 0] + 0.5 * lag[:, 1], np.tanh(lag[:, 0] / 5)], axis=1))
    return list(zip(xs, ys, strict=True))


def test_residual_net_starts_equal_to_the_ridge_fir() -> None:
    seqs = _sequences(0)
    spec = NetSpec(8, 8, 0.01, dropout=0.0, taps=TAPS, schedule="auto")
    net = build(
        "fk", np.concatenate([x for x, _ in seqs]), np.concatenate([y for _, y in seqs]), spec
    )
    ((w, b),) = net.linear_starts(seqs, [1e-3])
    net.set_linear(w, b)
    fir = fit_fir(seqs, taps=TAPS, alpha=1e-3)
    for x, _ in seqs:
        # The net's first forward (the recurrent path adds zero) is the project's FIR baseline.
        assert np.max(np.abs(net.run(x) - fir.predict(x))) < 1e-3


def test_fit_keeps_the_fir_start_unless_validation_improves() -> None:
    seqs = _sequences(1)
    spec = NetSpec(8, 8, 0.01, dropout=0.0, taps=TAPS, schedule="auto")
    net = build("fk", seqs[0][0], seqs[0][1], spec)
    # A rate far too high for the recurrent path: training may not leave the net worse.
    cfg = TrainConfig(max_epochs=3, stream_ticks=200, window_ticks=50, lr=2.0, ticks=1)
    lines: list[str] = []
    hist = fit(net, seqs[:2], seqs[2:], cfg, log=lines.append)
    assert "linear path at its ridge solution" in lines[0]
    start = float(lines[0].split("  val ")[1].split()[0])
    assert stream_mse(net, seqs[2:]) == pytest.approx(hist.best_val, rel=1e-5)
    assert hist.best_val <= start + 5e-5 and hist.epochs == 3  # the log prints 4 decimals


def test_planned_epochs_scale_with_the_data() -> None:
    ticks = schedule.TICKS_BUDGET
    assert schedule.planned_epochs(ticks // 40, 200) == 40  # few sets: more passes
    assert schedule.planned_epochs(ticks // 40 + 1, 200) == 40  # a pass never cut short
    assert schedule.planned_epochs(ticks // 4, 200) == schedule.MIN_EPOCHS  # many: the floor
    assert schedule.planned_epochs(1_000, 30) == 30  # the max_epochs ceiling


def test_rate_warms_up_then_decays_by_a_cosine() -> None:
    f = [schedule.rate_factor(e / 10, 40) for e in range(401)]
    top = int(np.argmax(f))
    assert f[0] == pytest.approx(0.1) and f[top] == pytest.approx(1.0)
    assert top / 10 == pytest.approx(schedule.WARMUP_EPOCHS)
    assert np.all(np.diff(f[:top]) > 0) and np.all(np.diff(f[top:]) <= 0)
    assert f[-1] == pytest.approx(schedule.FINAL_FRACTION)


def test_range_test_measures_only_and_stays_below_the_ceiling() -> None:
    seqs = _sequences(2)
    net = build("fk", seqs[0][0], seqs[0][1], NetSpec(8, 8, 0.003, dropout=0.0))
    kept = {k: v.clone() for k, v in net.state_dict().items()}
    opt = torch.optim.Adam(net.parameters(), lr=0.003)
    cfg = TrainConfig(stream_ticks=100, window_ticks=20, batch=4)
    rng = np.random.default_rng(0)
    rows = [(x, y) for x, y in seqs for _ in range(8)]
    losses = _Windows(net, *_streams(rows, cfg.stream_ticks, rng), cfg, rng, None)

    def step(loss: torch.Tensor) -> None:
        opt.zero_grad()
        loss.backward()
        opt.step()

    lr, trace = schedule.find_lr(net, opt, losses, step, ceiling=0.003)
    assert schedule.LR_LO <= lr <= 0.003 and len(trace) > 10
    assert [t[0] for t in trace] == sorted(t[0] for t in trace)  # the rate rises
    assert all(torch.equal(v, kept[k]) for k, v in net.state_dict().items())
    assert opt.param_groups[0]["lr"] == 0.003


@pytest.fixture(scope="module")
def arm12(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Four 60 s runs of a 3-input arm logged at 12 Hz, one held out for test."""
    return arm_dataset(tmp_path_factory.mktemp("arm12"), range(10, 14), seconds=60.0)


def test_three_channel_12hz_arm_trains_without_a_spike(arm12: Path, tmp_path: Path) -> None:
    assert DEFAULT["fk"].schedule == "auto" and DEFAULT["fk"].taps
    run = tmp_path / "run"
    args = ["train", "fk", "--data", str(arm12), "--run", str(run), "--hidden", "8"]
    args += ["--fc1", "8", "--ticks", "40000", "--threads", "1"]
    assert main(args) == 0
    _, ck = load_checkpoint(run / "fk.pt")
    hist = ck["history"]
    assert hist["planned_epochs"] == schedule.MIN_EPOCHS and hist["lr"] <= DEFAULT["fk"].lr
    vals = hist["val"]
    best = np.minimum.accumulate(vals)
    assert all(v <= SPIKE * b for v, b in zip(vals[5:], best[5:], strict=True))
    assert hist["spikes"] == 0
    assert all(r <= 1.0 for r in ck["baseline"]["ratio"].values())  # not worse than its FIR


def test_table1_keeps_the_papers_schedule() -> None:
    assert all(spec.schedule == "plateau" and spec.taps == 0 for spec in TABLE_I.values())
