"""The commissioning folder: one sub-folder per stage, written atomically, and whose it is.

A stage works in a hidden sibling (``.NAME.partial``); when it is complete its ``done``
marker (the exact commands it ran, its wall time) is written there, every file is fsynced
and the sibling is renamed to ``NAME``. So a folder ``NAME`` is always a finished stage, a
power cut leaves at worst a ``.partial`` to redo or resume, and a rerun starts at the first
stage without its folder. ``commission.json`` holds the fingerprint of what is commissioned
(the tail, the plant, the settings): a folder of another is refused, never mixed.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path
from typing import Any

MANIFEST = "commission.json"
DONE = "done"


class CommissionError(Exception):
    """A request that cannot go on, said in one line (the caller prints it and exits 1)."""


def fingerprint(identity: dict[str, Any]) -> str:
    """A short hash of what is commissioned: equal identities give equal fingerprints."""
    text = json.dumps(identity, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:12]


def _fsync_tree(root: Path) -> None:
    for path in [*sorted(root.rglob("*")), root]:
        if path.is_symlink():
            continue
        flags = os.O_RDONLY | (os.O_DIRECTORY if path.is_dir() else 0)
        fd = os.open(path, flags)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def write_json(path: Path, data: dict[str, Any]) -> None:
    """Write ``data`` to ``path`` through a temporary file, fsynced, renamed over it."""
    tmp = path.with_name(f".{path.name}.tmp")
    with tmp.open("w") as fh:
        json.dump(data, fh, indent=2, default=str)
        fh.write("\n")
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


class Workdir:
    """The stages of one commissioning under ``root``."""

    def __init__(self, root: Path) -> None:
        self.root = root

    def claim(self, identity: dict[str, Any]) -> bool:
        """Make ``root`` this commissioning's (True if it already was); CommissionError if
        it holds another's."""
        self.root.mkdir(parents=True, exist_ok=True)
        mine = fingerprint(identity)
        path = self.root / MANIFEST
        if not path.is_file():
            if any(p.name != MANIFEST for p in self.root.iterdir()):
                raise CommissionError(
                    f"{self.root} is not empty and holds no {MANIFEST}: give a new or empty DIR"
                )
            write_json(path, {"fingerprint": mine, "identity": identity})
            return False
        theirs = json.loads(path.read_text())
        if theirs.get("fingerprint") != mine:
            old = theirs.get("identity", {})
            differ = [
                f"{k} {old.get(k)!r} (now {identity.get(k)!r})"
                for k in sorted(set(old) | set(identity))
                if old.get(k) != identity.get(k)
            ]
            raise CommissionError(
                f"{self.root} commissions another tail or settings (fingerprint "
                f"{theirs.get('fingerprint')}, this run {mine}: {'; '.join(differ)}): "
                "use another DIR"
            )
        return True

    def final(self, name: str) -> Path:
        return self.root / name

    def partial(self, name: str) -> Path:
        return self.root / f".{name}.partial"

    def done(self, name: str) -> dict[str, Any] | None:
        """The stage's ``done`` marker, or None if it has not finished."""
        marker = self.final(name) / DONE
        return json.loads(marker.read_text()) if marker.is_file() else None

    def begin(self, name: str, resumable: bool) -> Path:
        """The stage's working folder: kept from an interrupted run if the stage resumes
        by itself (a recording resumes at its first missing set), else started afresh."""
        work = self.partial(name)
        if work.exists() and not resumable:
            shutil.rmtree(work)
        work.mkdir(parents=True, exist_ok=True)
        return work

    def finish(self, name: str, marker: dict[str, Any]) -> Path:
        """Mark the stage done and move it into place atomically."""
        work = self.partial(name)
        write_json(work / DONE, marker)
        _fsync_tree(work)
        final = self.final(name)
        os.rename(work, final)
        fd = os.open(self.root, os.O_RDONLY | os.O_DIRECTORY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        return final
