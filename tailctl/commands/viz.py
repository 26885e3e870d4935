"""`tailctl viz layout` and `tailctl recording convert`: the live view's layout, and old
(format-1 NPZ) recordings turned into MCAP for Foxglove and the other MCAP tools."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from tailctl.cli import EXIT_OK, UsageError
from tailctl.telemetry.layout import layout
from tailctl.telemetry.recorder import RecordingError, read_recording
from tailctl.telemetry.recording_mcap import convert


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
