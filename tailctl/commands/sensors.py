"""`tailctl sensors read|calibrate`."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from tailctl.cli import EXIT_FAULT, EXIT_OK, UsageError, config_from_args
from tailctl.hal.pressure import CalibrationError, ssc_kpa, write_offsets, zero_offsets
from tailctl.hal.rig import open_hardware
from tailctl.net.pacing import paced


def _read(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    if args.rate <= 0:
        raise UsageError("--rate must be positive")
    count = None if args.count == 0 else args.count
    faulted = False
    with open_hardware(cfg) as hw:
        for t in paced(args.rate, count):
            r = hw.read()
            faulted |= bool(r.faults)
            if args.json:
                row = {
                    "t": round(t, 6),
                    "kpa": [round(float(p), 3) for p in r.kpa],
                    "volts": [round(float(v), 5) for v in r.volts],
                    "faults": list(r.faults),
                }
                print(json.dumps(row), flush=True)
            else:
                kpa = " ".join(f"{p:7.2f}" for p in r.kpa)
                print(f"{t:12.3f}  kPa {kpa}", flush=True)
                for fault in r.faults:
                    print(f"  fault: {fault}", flush=True)
    return EXIT_FAULT if faulted else EXIT_OK


def _calibrate(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    target = args.out or (
        str(cfg.resolve(cfg.sensors.calibration_file)) if cfg.sensors.calibration_file else None
    )
    if target is None:
        raise UsageError("no calibration file: set sensors.calibration_file or give --out FILE")
    ambient = cfg.sensors.ambient_kpa if args.ambient is None else args.ambient
    rate = cfg.control.rate_hz
    samples: list[np.ndarray] = []
    with open_hardware(cfg) as hw:
        for _ in paced(rate, max(1, round(args.seconds * rate))):
            r = hw.read()
            if r.faults:
                print(f"tailctl: refusing to calibrate: {r.faults[0]}", file=sys.stderr)
                return EXIT_FAULT
            samples.append(ssc_kpa(r.volts, cfg.sensors.supply_v, cfg.sensors.full_scale_kpa))
    mean = np.mean(samples, axis=0)
    try:
        offsets = zero_offsets(mean, ambient)
    except CalibrationError as exc:
        print(f"tailctl: {exc}", file=sys.stderr)
        return EXIT_FAULT
    write_offsets(Path(target), offsets, ambient)
    print(f"wrote {target}: offsets kPa " + " ".join(f"{o:+.2f}" for o in offsets))
    if not cfg.sensors.calibration_file:
        print(f"point the config at it:  sensors: {{calibration_file: {target}}}")
    return EXIT_OK


def register(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    p = sub.add_parser("sensors", help="read or calibrate the pressure sensors")
    verbs = p.add_subparsers(dest="sensors_verb", metavar="VERB", required=True)
    r = verbs.add_parser("read", parents=[common], help="print pressures (kPa abs)")
    r.add_argument("--count", type=int, default=1, metavar="N", help="samples (0: until Ctrl-C)")
    r.add_argument("--rate", type=float, default=10.0, metavar="HZ")
    r.add_argument("--json", action="store_true", help="one JSON object a line")
    r.set_defaults(func=_read)
    c = verbs.add_parser(
        "calibrate",
        parents=[common],
        help="zero every channel at ambient (chambers vented)",
        description="Averages the sensors at ambient and writes per-channel zero offsets to "
        "the file the config names; refuses if a channel is more than 10 kPa off ambient.",
    )
    c.add_argument("--seconds", type=float, default=2.0)
    c.add_argument(
        "--ambient", type=float, metavar="KPA", help="ambient pressure (default: config)"
    )
    c.add_argument(
        "--out", metavar="FILE", help="where to write (default: sensors.calibration_file)"
    )
    c.set_defaults(func=_calibrate)
