"""`tailctl viz layout`, `tailctl recording convert` and `tailctl recording repair`: the live
view's layout, old (format-1 NPZ) recordings turned into MCAP for Foxglove and the other
MCAP tools, and MCAP recordings a crash cut short given back their summary."""

from __future__ import annotations

import argparse
import json
import os
import shutil
from pathlib import Path
from typing import Any

from tailctl.cli import EXIT_OK, UsageError
from tailctl.telemetry.layout import layout
from tailctl.telemetry.mcap import McapError
from tailctl.telemetry.mcap_repair import Repaired, repair
from tailctl.telemetry.recorder import RecordingError, read_recording, write_atomic
from tailctl.telemetry.recording_mcap import convert, mcap_file


def _layout(_args: argparse.Namespace) -> int:
    print(json.dumps(layout(), indent=2))
    return EXIT_OK


def _convert(args: argparse.Namespace) -> int:
    out = Path(args.out)
    if out.exists():
        raise UsageError(f"recording convert: {out} exists (not overwritten)")
    try:
        recording = read_recording(args.source)
    except RecordingError as exc:
        raise UsageError(f"recording convert: {exc}") from exc
    convert(recording, out, chunk_s=float(recording.header.get("chunk_s", 1.0)))
    print(f"{args.source} -> {out}: {len(recording)} ticks, {len(recording.mocap['t'])} mocap")
    return EXIT_OK


def _repair(args: argparse.Namespace) -> int:
    """Repaired in place (the original kept beside it as ``.orig``) unless ``--out``: the
    recording's folder then holds the file every tool looks for, now indexed."""
    src = mcap_file(args.file)
    if src is None:
        raise UsageError(f"recording repair: {args.file}: no .mcap file or recording folder")
    dest = Path(args.out) if args.out else src
    backup = src.with_name(src.name + ".orig") if not (args.out or args.no_backup) else None
    for taken in (dest if args.out else None, backup):
        if taken is not None and taken.exists():
            raise UsageError(f"recording repair: {taken} exists (not overwritten)")
    done: list[Repaired] = []
    inode = src.stat().st_ino
    try:
        if backup is not None:
            _keep(src, backup)
        write_atomic(dest, lambda f: done.append(repair(src, f)))
    except (OSError, McapError) as exc:
        if backup is not None and src.stat().st_ino == inode:  # the original is still there
            backup.unlink(missing_ok=True)
        raise UsageError(f"recording repair: {exc}") from exc
    (r,) = done
    how = f"cut short: {r.stopped}" if r.stopped else "was complete"
    kept = f"; the original is {backup}" if backup else ""
    chunks = f"{r.chunks} chunk{'' if r.chunks == 1 else 's'}"
    print(f"{src} -> {dest}: {r.messages} messages in {chunks}, indexed; {how}{kept}")
    return EXIT_OK


def _keep(src: Path, backup: Path) -> None:
    """The original under a second name: a hard link where the file system has them."""
    try:
        os.link(src, backup)
    except OSError:
        shutil.copy2(src, backup)


def register(sub: Any, common: argparse.ArgumentParser) -> None:
    viz = sub.add_parser("viz", help="the live view (Foxglove)")
    viz_sub = viz.add_subparsers(dest="viz_verb", metavar="VERB")
    viz_sub.required = True
    p = viz_sub.add_parser("layout", help="print the Foxglove layout (JSON) to import")
    p.set_defaults(func=_layout)

    rec = sub.add_parser("recording", help="recordings")
    rec_sub = rec.add_subparsers(dest="recording_verb", metavar="VERB")
    rec_sub.required = True
    p = rec_sub.add_parser("convert", help="a recording (format-1 NPZ folder) -> one MCAP file")
    p.add_argument("source", metavar="DIR", help="recording folder")
    p.add_argument("out", metavar="OUT.mcap", help="MCAP file to write (new)")
    p.set_defaults(func=_convert)
    p = rec_sub.add_parser(
        "repair",
        help="an MCAP recording a crash cut short -> a complete, indexed file (Foxglove opens it)",
        description="Rewrites every complete chunk with its indexes and the summary. In place "
        "by default, the original kept as FILE.orig; --out writes elsewhere and leaves FILE.",
    )
    p.add_argument("file", metavar="FILE", help="recording.mcap, or the recording folder")
    p.add_argument("-o", "--out", metavar="OUT.mcap", help="write here instead (a new file)")
    p.add_argument("--no-backup", action="store_true", help="in place, without keeping FILE.orig")
    p.set_defaults(func=_repair)
