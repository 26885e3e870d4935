"""`tailctl commission` on the twin, on a reduced budget (2 sets of 60 s, one epoch a net).

One uninterrupted run is the reference; runs killed with SIGKILL during recording and during
training, then rerun, must end with the same recordings and the same exported model bytes.
Bad input (a mirrored or turned camera, no camera, another tail's folder, a full disk, a core
install) must be one line and a non-zero exit before the stage it concerns writes anything.
Hardware is mocked at the bus level only: the twin behind the mock buses, the real drivers.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import shutil
import signal
import subprocess
import sys
import time
import types
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from tailctl import cli
from tailctl.commission import camera, progress, run, stages
from tailctl.learn import dataset
from tailctl.ppc.pipeline import load_models

ROOT = Path(__file__).resolve().parents[1]
CORE_PYTHON = ROOT / ".venv-core" / "bin" / "python"
FAST = [
    "--sim",
    "--plant",
    "chain",
    "--tail",
    "21",
    "--sets",
    "2",
    "--cycles",
    "60",
    "--leak-seconds",
    "1",
    "--threads",
    "1",
    "--max-epochs",
    "1",
    "--max-seconds",
    "1000",
    "--trajectories",
    "4",
    "--traj-ticks",
    "100",
    "--loops",
    "1",
    "--speed",
    "85",
]


def _argv(folder: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "tailctl", "commission", str(folder), *FAST, *extra]


def _run(folder: Path, *extra: str) -> tuple[int, str, str]:
    """The command in this process: exit code, stdout, stderr."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = cli.main(["commission", str(folder), *FAST, *extra])
    return code, out.getvalue(), err.getvalue()


def _seed(reference: Path, folder: Path, done: list[str]) -> None:
    """A folder whose first stages are the reference's (same fingerprint)."""
    folder.mkdir()
    shutil.copy(reference / "commission.json", folder)
    for name in done:
        shutil.copytree(reference / name, folder / name)


def _kill_when(
    folder: Path, ready: Callable[[], bool], *extra: str, sig: int = signal.SIGKILL
) -> tuple[int, str]:
    """Start the command, send ``sig`` once ``ready()``; its exit code and stderr."""
    argv = _argv(folder, *extra)
    proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while not ready():
        assert proc.poll() is None, proc.stderr.read() if proc.stderr else ""
        assert time.monotonic() < deadline
        time.sleep(0.02)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=60)
    return proc.returncode, err


def _onnx(models: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(models.glob("*.onnx"))}


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("commission") / "full"
    code, out, err = _run(folder)
    assert code == 0, err
    (folder / "stdout.txt").write_text(out)
    return folder


def test_a_full_run_writes_every_stage_and_the_report(reference: Path) -> None:
    for name in stages.ORDER:
        marker = json.loads((reference / name / "done").read_text())
        assert marker["stage"] == name and marker["commands"] and marker["wall_s"] >= 0
    assert not list(reference.glob(".*.partial"))
    record = json.loads((reference / "record" / "done").read_text())["commands"][0]
    assert record.startswith("tailctl record --protocol paper --sets 2 --cycles 60 ")
    assert "--sim --plant chain --tail 21" in record
    models = reference / "estimator" / "models"
    assert load_models(models).why_not("ppc-ahead") is None
    for name in ("fk", "estimator"):
        meta = json.loads((models / f"{name}.json").read_text())
        assert np.isfinite(list(meta["test_rmse"].values())).all()
        assert np.isfinite(list(meta["baseline"]["test_rmse"].values())).all()
    report = (reference / "report.md").read_text()
    assert "| fk | y_mm |" in report and "| estimator | z_mm |" in report
    last = report.rstrip().splitlines()[-1]
    assert last.startswith(f"Deploy with `ppc.models_dir: {models}`")
    assert "figures met their threshold" in last
    assert "with the camera ≤ 1 % nRMSE" in report and "without ≤ 1.8 %" in report
    for png in ("steps", "nets_vs_fir", "fk_test_fit"):
        assert (reference / "plots" / f"{png}.png").stat().st_size > 1000
    rows = json.loads((reference / "verify" / "done").read_text())["figures"]
    assert {(r["shape"], r["feedback"]) for r in rows} == {
        (s, f) for s in ("circle", "hexagon", "square", "aperiodic") for f in ("mocap", "estimate")
    }
    for r in rows:
        assert (reference / "verify" / f"{r['shape']}_{r['feedback']}.png").is_file()
        assert r["met"] == (r["nrmse_pct"] <= r["threshold_pct"])
    # Not a TTY: plain progress lines with the stage, its share and an ETA.
    out = (reference / "stdout.txt").read_text()
    assert "\r" not in out
    assert "commission: stage 3/6 train (" in out and "% of the whole)" in out and "ETA" in out


def test_a_rerun_of_a_finished_folder_says_so_and_rewrites_the_report(reference: Path) -> None:
    code, out, err = _run(reference)
    assert code == 0, err
    assert "every stage done; writing the report again" in out


def test_sigkill_while_recording_then_the_rerun_ends_as_an_uninterrupted_run(
    reference: Path, tmp_path: Path
) -> None:
    folder = tmp_path / "killed"
    _seed(reference, folder, ["precheck"])
    work = folder / ".record.partial"
    _kill_when(folder, lambda: (work / "set-00").is_dir(), "--until", "record")
    assert not (folder / "record").exists() and (work / "set-00").is_dir()
    code, out, err = _run(folder, "--until", "record")
    assert code == 0, err
    assert "precheck done; continuing from record (its interrupted work kept)" in out
    assert "record: 1 of 2 sets already in" in (folder / "record" / "log.txt").read_text()

    def recorded(f: Path) -> str:
        sets = sorted((f / "record").glob("set-*"))
        assert len(sets) == 2
        return dataset.from_recordings(sets, 1, "auto").fingerprint()

    assert recorded(folder) == recorded(reference)


def test_sigterm_while_recording_stops_cleanly_and_says_how_to_go_on(
    reference: Path, tmp_path: Path
) -> None:
    folder = tmp_path / "stopped"
    _seed(reference, folder, ["precheck"])
    work = folder / ".record.partial"
    code, err = _kill_when(
        folder, lambda: (work / "set-00").is_dir(), "--until", "record", sig=signal.SIGTERM
    )
    assert code == 130
    assert err.strip().splitlines()[-1] == (
        f"tailctl commission: interrupted in record; valves off, {folder.resolve()} consistent: "
        "run the same command again to continue"
    )
    assert not (folder / "record").exists() and (work / "set-00").is_dir()
    assert not (work / "set-01").exists()


def test_sigkill_while_training_then_the_rerun_ends_as_an_uninterrupted_run(
    reference: Path, tmp_path: Path
) -> None:
    folder = tmp_path / "killed"
    _seed(reference, folder, ["precheck", "record"])
    run_dir = folder / ".train.partial" / "run"
    _kill_when(folder, lambda: any(run_dir.glob("*.pt")), "--until", "train")
    assert not (folder / "train").exists()
    code, out, err = _run(folder, "--until", "train")
    assert code == 0, err
    assert "precheck, record done; continuing from train" in out
    assert _onnx(folder / "train" / "models") == _onnx(reference / "train" / "models")
    assert len(_onnx(reference / "train" / "models")) == 2 * stages.TRAIN_ALL_NETS


@pytest.mark.parametrize(
    ("frame", "said"), [("mirror-y", "mirrored Y"), ("rot90", "rotated by ~90°")]
)
def test_a_mirrored_or_turned_camera_is_refused_on_the_first_steps(
    tmp_path: Path, frame: str, said: str
) -> None:
    code, _, err = _run(tmp_path / "c", "--sim-camera", frame)
    assert code == 1
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "camera frame against the tail's axes" in lines[0], lines
    assert said in lines[0]
    assert not (tmp_path / "c" / "precheck").exists() and not (tmp_path / "c" / "record").exists()


def test_no_camera_on_the_twin_is_refused_before_anything_moves(tmp_path: Path) -> None:
    code, _, err = _run(tmp_path / "c", "--sim-camera", "off")
    assert code == 1
    assert err.strip().splitlines() == [
        "tailctl commission: no camera frames arriving (the twin's camera, 2 s): start the "
        "mocap host's MOCAP datagrams to the daemon's net.bind/net.port before commissioning"
    ]
    assert not (tmp_path / "c" / ".precheck.partial" / "probe.npz").exists()


def test_no_mocap_datagrams_on_hardware_is_refused_before_anything_moves(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    config = tmp_path / "cfg.yaml"
    config.write_text("net:\n  port: 0\n")
    code = cli.main(["commission", str(tmp_path / "c"), "-c", str(config), "--mock"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 1 and len(err) == 1
    assert err[0].startswith("tailctl commission: no camera frames arriving (127.0.0.1:")
    assert not list((tmp_path / "c" / ".precheck.partial").glob("bus-*.json"))


def test_a_folder_of_another_tail_is_refused_by_fingerprint(
    reference: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    folder = tmp_path / "other"
    _seed(reference, folder, ["precheck"])
    argv = ["commission", str(folder), *FAST]
    argv[argv.index("--tail") + 1] = "22"
    assert cli.main(argv) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "commissions another tail or settings" in err[0]
    assert "tail 21 (now 22)" in err[0] and err[0].endswith("use another DIR")
    assert sorted(p.name for p in folder.iterdir()) == ["commission.json", "precheck"]


def test_a_full_disk_is_refused_before_anything_moves(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    full = types.SimpleNamespace(total=10**12, used=10**12 - 10**7, free=10**7)
    monkeypatch.setattr(run.shutil, "disk_usage", lambda _path: full)
    assert cli.main(["commission", str(tmp_path / "c"), *FAST]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "10 MB free, commissioning 2 sets needs about 220 MB" in err[0]
    assert not (tmp_path / "c").exists()


def test_a_core_install_runs_what_it_can_and_names_the_train_extra(
    reference: Path, tmp_path: Path
) -> None:
    folder = tmp_path / "core"
    _seed(reference, folder, ["precheck", "record"])
    env = {**os.environ, "PYTHONPATH": str(ROOT)}  # this checkout, the core venv's packages
    got = subprocess.run(
        [str(CORE_PYTHON), "-m", "tailctl", "commission", str(folder), *FAST],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
    )
    assert got.returncode == 2, got.stderr
    assert "Traceback" not in got.stderr + got.stdout
    assert (
        "tailctl commission: stages train, paths, estimator, verify need the 'train' extra: "
        "pip install 'tailctl[train]' (missing torch)" in got.stdout
    )


def test_the_camera_check_names_each_frame() -> None:
    expected = camera.expected_directions()
    turn = np.radians(10.0)  # the tail's own offset, as the chain twin shows
    offset = np.array([[np.cos(turn), np.sin(turn)], [-np.sin(turn), np.cos(turn)]])
    said = {}
    for name, m in camera.SIM_CAMERAS.items():
        if m is not None:
            said[name] = camera.check(30.0 * expected @ offset @ m.T)[0]
    assert said["normal"] is None
    assert said["mirror-y"].startswith("mirrored Y")
    assert said["mirror-z"].startswith("mirrored Z")
    assert said["rot90"].startswith("rotated by ~90°")
    assert said["rot180"].startswith("rotated by ~180°")
    assert said["rot270"].startswith("rotated by ~270°")
    assert "at most 0.0 mm" in str(camera.check(np.zeros((10, 2)))[0])


class _Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_progress_rewrites_one_line_in_a_terminal() -> None:
    out = _Tty()
    bar = progress.Progress([("a", 10.0), ("b", 30.0)], out)
    bar.start("a", lambda: 0.5)
    bar.end(1.0)
    text = out.getvalue()
    assert text.startswith("\r\033[Kcommission: stage 1/2 a (25 % of the whole)  50 %")
    assert text.endswith("commission: a done in 0:01\n") and text.count("\n") == 1
