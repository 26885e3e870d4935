"""`tailctl commission DIR`: bring up a new tail in one command (`tailctl.commission`)."""

from __future__ import annotations

import argparse
import sys

from tailctl.cli import EXIT_FAULT, UsageError, add_plant_option


def _commission(args: argparse.Namespace) -> int:
    from tailctl.commission import camera, run, stages
    from tailctl.commission.workdir import CommissionError

    if args.until not in stages.ORDER:
        raise UsageError(f"--until {args.until!r}: one of {', '.join(stages.ORDER)}")
    if args.sets < 2:
        raise UsageError(f"--sets {args.sets}: give at least 2 (one to train on, one to test)")
    if not args.sim and (args.tail is not None or args.plant != "chain"):
        raise UsageError("--tail and --plant pick the twin's tail: add --sim")
    if args.sim_camera != "normal" and not args.sim:
        raise UsageError("--sim-camera transforms the twin's camera: add --sim")
    if args.sim_camera not in camera.SIM_CAMERAS:
        raise UsageError(
            f"--sim-camera {args.sim_camera!r}: one of {', '.join(camera.SIM_CAMERAS)}"
        )
    try:
        return run.main(args, sys.stdout)
    except (CommissionError, OSError) as exc:
        print(f"tailctl commission: {exc}", file=sys.stderr)
        return EXIT_FAULT


def register(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    p = sub.add_parser(
        "commission",
        parents=[common],
        help="bring up a new tail: pre-check, record, train, record paths, estimator, verify",
        description="Runs the whole bring-up into DIR, a stage per sub-folder with a `done` "
        "marker; a rerun continues from the first stage not done (docs/commissioning.md).",
    )
    p.add_argument("dir", metavar="DIR", help="the commissioning folder (new, or one to resume)")
    p.add_argument(
        "--sim",
        action="store_true",
        help="commission the twin (default: the configured hardware, the mocap host sending "
        "MOCAP datagrams to the daemon's port)",
    )
    add_plant_option(p)
    p.add_argument(
        "--tail",
        type=int,
        metavar="SEED",
        help="--sim: the randomised tail drawn with SEED (default: the default twin tail)",
    )
    p.add_argument(
        "--sets",
        type=int,
        default=18,
        help="paper-protocol sets, and as many paths sets (default 18; docs/commissioning.md "
        "has the trade-off)",
    )
    p.add_argument("--cycles", type=int, default=60, help="1 s cycles per set (default 60)")
    p.add_argument("--seed", type=int, default=0, help="protocol and training seed")
    p.add_argument(
        "--from",
        dest="start_from",
        metavar="DIR",
        help="fine-tune these models ('shipped': the package's) instead of training new nets",
    )
    p.add_argument("--mocap-latency", type=float, metavar="MS", help="the camera's latency")
    p.add_argument(
        "--leak-seconds", type=float, default=30.0, help="pre-check leak decay time per channel"
    )
    p.add_argument("--speed", type=float, default=60.0, help="verification speed, mm/s")
    p.add_argument("--loops", type=int, default=3, help="verification loops (first: warm-up)")
    p.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    p.add_argument("--max-epochs", type=int, help="training: as `train --max-epochs`")
    p.add_argument("--patience", type=int, help="training: as `train --patience`")
    p.add_argument("--max-seconds", type=float, help="training: as `train --max-seconds`")
    p.add_argument("--ticks", type=float, help="training: as `train --ticks`")
    p.add_argument("--trajectories", type=int, help="training: as `train --trajectories`")
    p.add_argument("--traj-ticks", type=int, help="training: as `train --traj-ticks`")
    p.add_argument(
        "--until",
        default="verify",
        metavar="STAGE",
        help="stop after this stage: precheck, record, train, paths, estimator or verify "
        "(default; e.g. record on the Pi, then rerun on a PC to train)",
    )
    p.add_argument(
        "--sim-camera",
        default="normal",
        metavar="FRAME",
        help="--sim test knob: the twin's camera frame against the tail's (normal, mirror-y, "
        "mirror-z, rot90, rot180, rot270; off sends no frames); the pre-check refuses all "
        "but normal",
    )
    p.set_defaults(func=_commission)
