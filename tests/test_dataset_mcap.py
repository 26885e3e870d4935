"""`tailctl dataset build` reads MCAP and format-1 NPZ recordings alike: the same sets give
the same data set fingerprint whichever format they are in."""

from __future__ import annotations

from pathlib import Path

import pytest

from tailctl.cli import main
from tailctl.learn.dataset import Dataset


def _build(sources: list[Path], out: Path, capsys: pytest.CaptureFixture[str]) -> str:
    argv = ["dataset", "build", *map(str, sources), "--out", str(out), "--test-sets", "1"]
    assert main(argv) == 0
    return capsys.readouterr().out.strip().splitlines()[-1]  # "dataset: PATH (sha256:…)"


def test_npz_recordings_and_their_mcap_conversions_give_one_fingerprint(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cfg = tmp_path / "npz.yaml"
    cfg.write_text("recorder: {format: npz}\n")
    old, new = tmp_path / "old", tmp_path / "new"
    record = ["record", "--sim", "-c", str(cfg), "--sets", "2", "--cycles", "3", "--out", str(old)]
    assert main(record) == 0
    assert (old / "set-00" / "header.json").is_file()  # format 1, as labs have them
    assert not (old / "set-00" / "recording.mcap").exists()
    new.mkdir()
    for name in ("set-00", "set-01"):
        assert main(["recording", "convert", str(old / name), str(new / f"{name}.mcap")]) == 0
    from_npz = _build([old], tmp_path / "a.npz", capsys)
    from_mcap = _build([new], tmp_path / "b.npz", capsys)
    a, b = Dataset.load(tmp_path / "a.npz"), Dataset.load(tmp_path / "b.npz")
    assert [s.name for s in a.sets] == [s.name for s in b.sets] == ["set-00", "set-01"]
    assert all(len(s) > 100 for s in a.sets)
    assert a.fingerprint() == b.fingerprint()
    assert from_npz.split("(")[1] == from_mcap.split("(")[1]  # the printed fingerprint too


def test_default_recordings_are_mcap_and_build(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rec = tmp_path / "rec"
    assert main(["record", "--sim", "--sets", "2", "--cycles", "2", "--out", str(rec)]) == 0
    assert (rec / "set-01" / "recording.mcap").is_file()
    assert not (rec / "set-01" / "header.json").exists()
    _build([rec / "set-00", rec / "set-01"], tmp_path / "d.npz", capsys)
    assert len(Dataset.load(tmp_path / "d.npz").sets) == 2
