"""record → dataset → train all → export, through the CLI, on the twin (few short sets, tiny
nets), so the pipeline cannot silently rot. The full-size run is `tailctl train all`."""

from __future__ import annotations

import json

import numpy as np

from tailctl.cli import main
from tailctl.learn import acquire
from tailctl.learn.dataset import Dataset
from tailctl.ppc.models import load_net
from tailctl.telemetry.recorder import read_recording


def test_record_dataset_train_export_on_the_twin(tmp_path, capsys):
    rec, data, run, models = (tmp_path / n for n in ("rec", "data.npz", "run", "models"))
    assert (
        main(
            [
                "record",
                "--sim",
                "--protocol",
                "paper",
                "--sets",
                "3",
                "--cycles",
                "4",
                "--out",
                str(rec),
            ]
        )
        == 0
    )
    first = read_recording(rec / "set-00")
    assert len(first) == 200 and len(first.mocap["t"]) > 400  # 50 Hz ticks, 120 Hz mocap
    assert np.all(first.ticks["state"][5:] == 2)  # RUN: the set-points were acted on
    # The chambers move towards each cycle's set-points: closer at a cycle's end than at
    # its start (the valves need ~1 s for a full swing, so they need not arrive).
    gap = np.abs(first.ticks["kpa"] - first.ticks["setpoint"]).mean(axis=1)
    assert np.all(gap[49::50] < gap[1::50])

    # Resuming: a half-written set is redone, finished ones are left alone.
    (rec / "set-01").rename(rec / "set-01.partial")
    stamp = (rec / "set-00" / "recording.mcap").stat().st_mtime_ns
    assert main(["record", "--sim", "--sets", "4", "--cycles", "4", "--out", str(rec)]) == 0
    assert "resuming" in capsys.readouterr().out
    assert acquire.completed_sets(rec, 4) == [0, 1, 2, 3]
    assert (rec / "set-00" / "recording.mcap").stat().st_mtime_ns == stamp
    assert not (rec / "set-01.partial").exists()

    assert main(["dataset", "build", str(rec), "--out", str(data), "--test-sets", "1"]) == 0
    ds = Dataset.load(data)
    assert ds.train == [0, 1, 2] and ds.test == [3]
    # The twin declares its camera latency; the cross-correlation lag adds the tail's response.
    assert all(s.latency_s == 0.010 for s in ds.sets)
    assert all(0.0 < s.xcorr_lag_s <= 0.3 for s in ds.sets)

    assert (
        main(
            [
                "train",
                "all",
                "--data",
                str(data),
                "--run",
                str(run),
                "--models",
                str(models),
                "--hidden",
                "8",
                "--fc1",
                "8",
                "--max-epochs",
                "2",
                "--trajectories",
                "8",
                "--traj-ticks",
                "64",
                "--threads",
                "1",
            ]
        )
        == 0
    )
    for name in ("fk", "ik", "ikp", "ik_gru", "pcomp"):
        net = load_net(models, name)
        assert net.meta.data["fingerprint"] == ds.fingerprint()
        assert net.meta.command.startswith(f"tailctl train all --data {data}")
        load_net(models, name, form="sequence")
    assert load_net(models, "ikp").meta.lookahead == 10
    report = json.loads((run / "report.json").read_text())
    assert report["columns"] == ["train", "test1"]
    assert set(report["table_ii"]) >= {"fk_y_mm", "fk_z_mm", "ik_kpa"}
    assert all(np.isfinite(v) and v > 0 for row in report["table_ii"].values() for v in row)
    assert "Table II" in (run / "report.md").read_text()

    # Export again from the checkpoints alone: same graphs, same figures.
    again = tmp_path / "again"
    assert main(["export", "--run", str(run), "--out", str(again)]) == 0
    assert load_net(again, "fk").meta.test_rmse == load_net(models, "fk").meta.test_rmse
