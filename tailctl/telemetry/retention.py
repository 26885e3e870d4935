"""What recordings may take of a disk: checked at start-up and at every chunk boundary.

A daemon on an SD card for days must neither fill the card nor lose the fact that its
recording ended. `DiskGuard` is what the recorder's writer thread asks after each chunk
(never the tick): it deletes finished recordings in ``recorder.dir`` that break the bounds
(more than ``keep_count``, older than ``keep_days``, beyond ``max_mb`` in total), oldest first
and never the one being written; it reads the free space of the disk (one ``statvfs``) and
tells the recorder to stop when it is below ``min_free_mb``, before the disk is full. At
start-up `DiskGuard.check_start` applies the same bounds and refuses a disk already below the
margin. The recorder starts a new recording (a segment) when its current one reaches
`DiskGuard.segment_bytes`, so the cap can always be kept by dropping old segments.

MB here is 2**20 bytes (``df -m``); sizes are the blocks a file takes (``du``), not its length.
"""

from __future__ import annotations

import os
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import structlog

from tailctl.config import ConfigError, RecorderConfig

log = structlog.get_logger("tailctl.recorder")

MB = 1 << 20
SEGMENTS_PER_CAP = 8  # a segment is at most this fraction of max_mb: dropping one loses 1/8
FreeBytes = Callable[[Path], int]


class DiskError(OSError):
    """The recording disk is below the margin: the recorder stops before the disk is full."""


def free_bytes(path: Path) -> int:
    """Bytes an unprivileged process may still write on ``path``'s filesystem."""
    st = os.statvfs(path)
    return st.f_bavail * st.f_frsize


def disk_bytes(path: Path) -> int:
    """What ``path`` (a file or a folder tree) takes on disk."""
    if path.is_file():
        return path.stat().st_blocks * 512
    return sum(
        (Path(root) / name).stat().st_blocks * 512
        for root, _dirs, files in os.walk(path)
        for name in files
    )


def _last_write(path: Path) -> float:
    if path.is_file():
        return path.stat().st_mtime
    times = [(Path(r) / n).stat().st_mtime for r, _d, files in os.walk(path) for n in files]
    return max(times, default=path.stat().st_mtime)


@dataclass(frozen=True)
class Policy:
    """The bounds; 0 turns a bound off (``min_free_bytes`` 0: only a full disk stops it)."""

    max_bytes: int = 0
    keep_count: int = 0
    keep_s: float = 0.0
    min_free_bytes: int = 0

    @classmethod
    def from_config(cls, rec: RecorderConfig) -> Policy:
        return cls(
            max_bytes=int(rec.max_mb * MB),
            keep_count=rec.keep_count,
            keep_s=rec.keep_days * 86_400.0,
            min_free_bytes=int(rec.min_free_mb * MB),
        )


@dataclass
class _Finished:
    path: Path
    bytes: int
    last_write: float


class DiskGuard:
    """Retention over ``root`` (``retain=False``: only free space, e.g. ``run --record DIR``).

    ``is_recording`` recognises a recording (`tailctl.telemetry.recorder.is_recording`);
    ``free`` and ``now`` are injectable so tests can simulate a small partition and a day.
    """

    def __init__(
        self,
        root: Path,
        policy: Policy,
        is_recording: Callable[[Path], bool],
        *,
        retain: bool = True,
        free: FreeBytes = free_bytes,
        now: Callable[[], float] = time.time,
    ) -> None:
        self.root, self.policy, self.retain = Path(root), policy, retain
        self._is_recording, self._free, self._now = is_recording, free, now
        self._known: dict[str, _Finished | None] = {}  # name → finished recording, None: not one
        self._failed: set[str] = set()
        self.free_bytes: int | None = None
        self.used_bytes = 0
        self.deleted = 0

    @property
    def segment_bytes(self) -> int | None:
        """Size at which the recorder starts a new segment (None: no cap, or not retained)."""
        if not (self.retain and self.policy.max_bytes):
            return None
        return self.policy.max_bytes // SEGMENTS_PER_CAP

    def check_start(self) -> None:
        """Apply the bounds, then refuse a disk below the margin: ConfigError, one line."""
        self.root.mkdir(parents=True, exist_ok=True)
        if self.after_chunk(None, 0) is not None:
            raise ConfigError("recorder.min_free_mb", self._shortfall())

    def after_chunk(self, current: Path | None, current_bytes: int) -> str | None:
        """Delete what breaks the bounds; the reason to stop recording, or None."""
        if self.retain:
            finished = self._finished(current)
            for victim in self._victims(finished, current is not None, current_bytes):
                if self._delete(victim):
                    finished.remove(victim)
            self.used_bytes = current_bytes + sum(f.bytes for f in finished)
        else:
            self.used_bytes = current_bytes
        self.free_bytes = self._free(self.root)
        if self.free_bytes < self.policy.min_free_bytes:
            return f"{self._shortfall()} (recorder.min_free_mb)"
        return None

    def _shortfall(self) -> str:
        free, need = self.free_bytes or 0, self.policy.min_free_bytes
        return f"{self.root}: {free / MB:.1f} MB free, need {need / MB:.1f} MB"

    def _finished(self, current: Path | None) -> list[_Finished]:
        """Recordings in root other than ``current``, oldest (last written earliest) first."""
        names = {e.name for e in os.scandir(self.root)}
        for gone in self._known.keys() - names:
            del self._known[gone]
        out = []
        for name in names:
            path = self.root / name
            if current is not None and path == current:
                continue
            if name not in self._known:
                # Sized once: a finished recording does not change (the current one is skipped).
                known = self._is_recording(path)
                self._known[name] = (
                    _Finished(path, disk_bytes(path), _last_write(path)) if known else None
                )
            entry = self._known[name]
            if entry is not None:
                out.append(entry)
        return sorted(out, key=lambda f: (f.last_write, f.path.name))

    def _victims(
        self, finished: list[_Finished], writing: bool, current_bytes: int
    ) -> list[_Finished]:
        p = self.policy
        finished = [f for f in finished if f.path.name not in self._failed]
        victims: list[_Finished] = []
        if p.keep_s:
            cutoff = self._now() - p.keep_s
            victims += [f for f in finished if f.last_write < cutoff]
        kept = [f for f in finished if f not in victims]
        if p.keep_count:
            room = max(0, p.keep_count - int(writing))
            excess = len(kept) - room
            if excess > 0:
                victims += kept[:excess]
                kept = kept[excess:]
        if p.max_bytes:
            total = current_bytes + sum(f.bytes for f in kept)
            for f in list(kept):
                if total <= p.max_bytes:
                    break
                victims.append(f)
                total -= f.bytes
        return victims

    def _delete(self, victim: _Finished) -> bool:
        try:
            if victim.path.is_dir():
                shutil.rmtree(victim.path)
            else:
                victim.path.unlink()
        except OSError as exc:
            self._failed.add(victim.path.name)
            log.warning(
                "recorder.retention_failed",
                path=str(victim.path),
                reason=str(exc),
                message="this recording is skipped by retention from now on",
            )
            return False
        self._known.pop(victim.path.name, None)
        self.deleted += 1
        log.info("recorder.deleted", path=str(victim.path), mb=round(victim.bytes / MB, 1))
        return True
