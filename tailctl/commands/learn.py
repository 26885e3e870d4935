"""`tailctl record`, `tailctl dataset build`, `tailctl train …`, `tailctl export`.

The learning pipeline's verbs (paper §III.C–D). torch is imported inside the handlers of
``train`` and ``export`` only, so the daemon's CLI never loads it (the Pi has onnxruntime
only); ``record`` and ``dataset`` need numpy and the twin.
"""

from __future__ import annotations

import argparse
import functools
import shlex
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from tailctl.cli import (
    EXIT_FAULT,
    EXIT_OK,
    UsageError,
    add_plant_option,
    config_from_args,
    needs_extra,
)

if TYPE_CHECKING:  # imported inside the handlers at run time (torch, onnxruntime)
    from tailctl.config import Config
    from tailctl.learn.nets import NetSpec
    from tailctl.learn.train import TrainConfig
    from tailctl.ppc.pipeline import Models

NET_CHOICES = ("fk", "estimator", "ik", "ikp", "pcomp", "gru", "all")


def _say(msg: str) -> None:
    print(msg, flush=True)


Handler = Callable[[argparse.Namespace], int]


def _one_line_errors(handler: Handler) -> Handler:
    """Bad data, a missing checkpoint or an inconsistent model: one line, not a traceback."""

    @functools.wraps(handler)
    def run(args: argparse.Namespace) -> int:
        from tailctl.learn.dataset import DatasetError
        from tailctl.ppc.metadata import MetadataError

        try:
            return handler(args)
        except (DatasetError, MetadataError, FileNotFoundError) as exc:
            print(f"tailctl: {args.verb}: {exc}", file=sys.stderr)
            return EXIT_FAULT

    return run


def _command_line(
    words: Sequence[str], args: argparse.Namespace, options: Sequence[tuple[str, str]]
) -> str:
    """The exact command that reproduces this run, every option spelt out."""
    parts = ["tailctl", *words]
    for flag, attr in options:
        value = getattr(args, attr)
        if isinstance(value, bool):
            if value:
                parts.append(flag)
        elif isinstance(value, list):
            parts += [flag, *map(str, value)]
        elif value is not None:
            parts += [flag, str(value)]
    return shlex.join(parts)


# ---------------------------------------------------------------------------------- record


def _twin_overrides(
    items: Sequence[str], plant: str = "chain"
) -> dict[str, float | tuple[float, ...]]:
    """``KEY=VALUE`` (``KEY=A,B,C`` for a tuple field) words → overrides of the plant's
    parameters (TwinParams, or ContinuumParams for the continuum); a bad one is a usage
    error."""
    import dataclasses

    from tailctl.sim.plant import nominal

    kind = type(nominal(plant))
    fields = {f.name for f in dataclasses.fields(kind)}
    out: dict[str, float | tuple[float, ...]] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or key not in fields:
            raise UsageError(f"--twin {item!r}: give KEY=VALUE with KEY a {kind.__name__} field")
        try:
            numbers = tuple(float(v) for v in value.split(","))
        except ValueError:
            raise UsageError(f"--twin {item!r}: {value!r} is not a number list") from None
        out[key] = numbers if "," in value else numbers[0]
    return out


def _paths_models(cfg: Config) -> Models:
    """The models whose open loop turns the ``paths`` protocol's targets into set-points."""
    from tailctl.ppc.models import models_dir
    from tailctl.ppc.pipeline import load_models

    models = load_models(models_dir(cfg.ppc.models_dir))
    reason = models.why_not("ppc-ahead")
    if reason is not None:
        raise UsageError(f"record --protocol paths: {models.directory}: {reason}")
    return models


def _record(args: argparse.Namespace) -> int:
    from tailctl.learn import acquire, paths, protocol

    cfg = config_from_args(args)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    done = set(acquire.completed_sets(out, args.sets))
    if done:
        _say(f"record: {len(done)} of {args.sets} sets already in {out}, resuming")
    models = _paths_models(cfg) if args.protocol == "paths" else None
    t0 = time.monotonic()
    for index in range(args.sets):
        if index in done:
            continue
        if models is not None:
            schedule = paths.paths_schedule(index, args.seed, args.cycles, models, cfg)
        else:
            schedule = protocol.make_schedule(args.protocol, index, args.seed, args.cycles)
        started = time.monotonic()

        def progress(i: int, n: int, index: int = index) -> None:
            bar = "#" * (20 * i // n)
            print(f"\rset {index + 1:2d}/{args.sets} [{bar:<20}] {i}/{n} ticks", end="", flush=True)

        if args.sim:
            try:
                overrides = _twin_overrides(args.twin, args.plant)
                params = acquire.twin_params(
                    args.randomise, args.seed, index, args.tail, overrides, args.plant
                )
            except ValueError as exc:  # the parameters refuse an inconsistent tail
                raise UsageError(f"record: {exc}") from None
            path = acquire.record_set_sim(cfg, schedule, out, params, args.seed + index, progress)
        else:
            latency = None if args.mocap_latency is None else args.mocap_latency / 1e3
            try:
                path = acquire.record_set_live(cfg, schedule, out, latency, progress)
            except OSError as exc:
                print(f"\ntailctl: record: set {index} not recorded: {exc}", file=sys.stderr)
                return EXIT_FAULT
        print(f"  -> {path} ({time.monotonic() - started:.1f} s)", flush=True)
    _say(
        f"record: {args.sets} sets of protocol {args.protocol!r} in {out} "
        f"({time.monotonic() - t0:.1f} s)"
    )
    return EXIT_OK


# ---------------------------------------------------------------------------------- dataset


@_one_line_errors
def _dataset_build(args: argparse.Namespace) -> int:
    from tailctl.learn import dataset as dsmod

    sources = [Path(p) for p in args.sources]
    if args.csv:
        if not (args.time_col and args.pressure_cols and args.tip_cols):
            raise UsageError("dataset build --csv needs --time-col, --pressure-cols, --tip-cols")
        ds = dsmod.from_csv(
            sources,
            args.time_col,
            args.pressure_cols.split(","),
            args.tip_cols.split(","),
            args.test_sets,
            args.time_scale,
        )
    else:
        from tailctl.telemetry.recorder import is_recording

        dirs: list[Path] = []
        for p in sources:
            if is_recording(p):
                dirs.append(p)
            else:
                dirs += sorted(
                    d for d in p.glob("set-*") if is_recording(d) and ".partial" not in d.name
                )
        if not dirs:
            raise UsageError(f"dataset build: no recordings in {[str(s) for s in sources]}")
        latency: str | float = args.mocap_latency
        if latency not in dsmod.LATENCY_MODES:
            try:
                latency = float(latency) / 1e3
            except ValueError:
                raise UsageError(
                    f"--mocap-latency {latency!r}: give ms or one of {dsmod.LATENCY_MODES}"
                ) from None
        ds = dsmod.from_recordings(dirs, args.test_sets, latency, source=args.source)
    path = ds.save(args.out)
    info = dsmod.summary(ds)
    _say(
        f"dataset: {info['sets']} sets, {info['ticks']} ticks at 50 Hz; train {info['train']}"
        f", test {info['test']}"
    )
    _say(
        f"dataset: camera latency removed (ms) {info['latency_ms']}; pressure->motion lag by "
        f"cross-correlation (ms, kept: the tail's own response) {info['xcorr_lag_ms']}"
    )
    _say(f"dataset: {path} ({info['fingerprint']})")
    return EXIT_OK


# ---------------------------------------------------------------------------------- train


def _train_config(args: argparse.Namespace) -> TrainConfig:
    from tailctl.learn.train import TrainConfig

    return TrainConfig(
        max_epochs=args.max_epochs,
        patience=args.patience,
        max_seconds=args.max_seconds,
        seed=args.seed,
        ticks=args.ticks,
    )


def _spec(args: argparse.Namespace, name: str) -> NetSpec:
    import dataclasses

    from tailctl.learn.nets import CONFIGS

    spec = CONFIGS[args.recipe][name]
    if args.hidden:
        spec = dataclasses.replace(spec, hidden=args.hidden)
    if args.fc1:
        spec = dataclasses.replace(spec, fc1=args.fc1)
    return spec


TRAIN_OPTIONS = (
    ("--data", "data"),
    ("--run", "run"),
    ("--models", "models"),
    ("--recipe", "recipe"),
    ("--seed", "seed"),
    ("--max-epochs", "max_epochs"),
    ("--patience", "patience"),
    ("--max-seconds", "max_seconds"),
    ("--ticks", "ticks"),
    ("--hidden", "hidden"),
    ("--fc1", "fc1"),
    ("--trajectories", "trajectories"),
    ("--traj-ticks", "traj_ticks"),
    ("--threads", "threads"),
    ("--from", "start_from"),
    ("--fk", "fk"),
)


@_one_line_errors
def _train(args: argparse.Namespace) -> int:
    import torch

    from tailctl.learn import dataset as dsmod
    from tailctl.learn import pipeline, report, warmstart

    torch.set_num_threads(args.threads)
    ds = dsmod.Dataset.load(args.data)
    run = Path(args.run)
    run.mkdir(parents=True, exist_ok=True)
    command = _command_line(["train", args.net], args, TRAIN_OPTIONS)
    cfg = _train_config(args)
    pcfg = pipeline.PcompConfig(trajectories=args.trajectories, ticks=args.traj_ticks)
    names = (
        pipeline.ALL_NETS if args.net == "all" else ("ik_gru" if args.net == "gru" else args.net,)
    )
    if args.fk and args.net == "all":
        raise UsageError("train all: --fk is for one net (train all trains its own FK)")
    fk = warmstart.start_net(args.fk, "fk") if args.fk else None
    if fk is not None and fk.n_in != len(ds.pressure_names):
        raise UsageError(
            f"--fk {args.fk}: its FK takes {fk.n_in} pressures, {args.data} has "
            f"{len(ds.pressure_names)}"
        )
    infos, seconds = {}, {}
    t_all = time.monotonic()
    for name in names:
        t0 = time.monotonic()
        _say(f"train {name}: {len(ds.train)} training sets, {len(ds.test)} test sets")
        start = warmstart.start_net(args.start_from, name) if args.start_from else None
        if start is not None:
            _say(f"{name}: fine-tuning {args.start_from}'s net ({start.spec})")
        spec = _spec(args, name)
        if name == "pcomp":
            infos[name] = pipeline.train_pcomp(ds, run, cfg, pcfg, command, spec, _say, start, fk)
        else:
            infos[name] = pipeline.train_recorded(
                name, ds, run, cfg, command, spec, _say, start, fk
            )
        seconds[name] = time.monotonic() - t0
    _say(f"train: {', '.join(names)} in {time.monotonic() - t_all:.1f} s; checkpoints in {run}")
    if args.net == "all":
        out = Path(args.models) if args.models else run / "models"
        pipeline.export_run(run, out, names, _say)
        rep = report.build(infos, seconds, command)
        md_path, json_path = report.write(rep, run)
        _say(report.markdown(rep))
        _say(f"report: {md_path}, {json_path}")
    return EXIT_OK


@_one_line_errors
def _export(args: argparse.Namespace) -> int:
    import torch

    from tailctl.learn import pipeline

    torch.set_num_threads(1)
    names = [("ik_gru" if n == "gru" else n) for n in (args.names or [])]
    run = Path(args.run)
    if not names:
        names = [n for n in pipeline.ALL_NETS if (run / f"{n}.pt").is_file()]
    if not names:
        raise UsageError(f"export: no checkpoints in {run}")
    pipeline.export_run(run, Path(args.out), names, _say)
    return EXIT_OK


# ---------------------------------------------------------------------------------- parser


def register(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    rec = sub.add_parser(
        "record",
        parents=[common],
        help="run an acquisition protocol through the daemon and record it",
    )
    rec.add_argument(
        "--protocol",
        choices=("paper", "chirp", "steps", "paths"),
        default="paper",
        help="paper: the paper's 441 states (default); chirp, steps: other excitations; "
        "paths: random task-space paths through the open-loop PPC of the configured models",
    )
    rec.add_argument("--sets", type=int, default=18, help="number of sets (default 18)")
    rec.add_argument("--cycles", type=int, default=60, help="1 s cycles per set (default 60)")
    rec.add_argument("--seed", type=int, default=0)
    rec.add_argument("--out", default="recordings", help="folder for set-NN recordings")
    rec.add_argument(
        "--sim",
        action="store_true",
        help="record the twin in lock-step (default: the configured hardware, "
        "in real time, mocap as MOCAP datagrams to the daemon's port)",
    )
    rec.add_argument(
        "--mocap-latency",
        type=float,
        metavar="MS",
        help="camera latency to declare in each recording's header",
    )
    rec.add_argument(
        "--tail",
        type=int,
        metavar="SEED",
        help="--sim: one randomised tail drawn with SEED for every set (a held-out tail)",
    )
    add_plant_option(rec)
    rec.add_argument(
        "--twin",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="--sim: set a twin parameter (tailctl.sim.params.TwinParams; with --plant "
        "continuum tailctl.sim.continuum_params.ContinuumParams), repeatable",
    )
    rec.add_argument(
        "--no-randomise",
        dest="randomise",
        action="store_false",
        help="twin with default parameters in every set (default: randomised)",
    )
    rec.set_defaults(func=_record)

    ds = sub.add_parser("dataset", help="training data sets")
    ds_sub = ds.add_subparsers(dest="dataset_verb", metavar="VERB")
    ds_sub.required = True
    build = ds_sub.add_parser(
        "build", parents=[common], help="recordings (or CSV files) -> synchronised 50 Hz data set"
    )
    build.add_argument(
        "sources",
        nargs="+",
        help="recordings (folders or .mcap files), folders of set-NN recordings, or CSV files",
    )
    build.add_argument("--out", required=True, help="data set file (.npz)")
    build.add_argument("--test-sets", type=int, default=3, help="last N sets are test sets")
    build.add_argument(
        "--mocap-latency",
        default="auto",
        help="camera latency to remove: ms (declared or measured in a calibration), "
        "'header' (declared by the mocap source), 'auto' (header if declared, else none; "
        "default). The pressure->motion lag is printed, never removed (it is mostly the "
        "tail's own response)",
    )
    build.add_argument("--source", default="", help="free text stored in the data set")
    build.add_argument("--csv", action="store_true", help="sources are CSV files")
    build.add_argument("--time-col", help="CSV: time column")
    build.add_argument(
        "--time-scale", type=float, default=1.0, help="CSV: seconds per time unit (0.001 for ms)"
    )
    build.add_argument("--pressure-cols", help="CSV: comma-separated pressure columns, in order")
    build.add_argument("--tip-cols", help="CSV: the Y and Z columns, comma-separated")
    build.set_defaults(func=_dataset_build)

    tr = sub.add_parser("train", parents=[common], help="train FK, IK, IKP, P-comp, IK-GRU")
    tr.add_argument("net", choices=NET_CHOICES)
    tr.add_argument("--data", required=True, help="data set from `tailctl dataset build`")
    tr.add_argument("--run", default="runs/latest", help="folder for checkpoints and report")
    tr.add_argument("--models", help="train all: export here (default RUN/models)")
    tr.add_argument(
        "--recipe",
        choices=("default", "table1"),
        default="default",
        help="net configuration: 'default' (the measured best: the estimator's play front "
        "end and linear path, the IK family's loss weighted to what the tip shows) or "
        "'table1' (the paper's Table I, for comparison)",
    )
    tr.add_argument("--seed", type=int, default=0)
    tr.add_argument("--max-epochs", type=int, default=200)
    tr.add_argument("--patience", type=int, default=30, help="early-stopping patience")
    tr.add_argument(
        "--max-seconds",
        type=float,
        help="time cap per net (default: 120 s for a net on the paper's schedule, none for "
        "one on the auto schedule, which plans its epochs from the data)",
    )
    tr.add_argument(
        "--ticks",
        type=float,
        help="auto schedule: training ticks each net sees over its run (default: the "
        "recipe's, 2e6, the estimator 4e6; epochs = ticks / the training sets' ticks, at "
        "least 12)",
    )
    tr.add_argument("--hidden", type=int, help="override Table I hidden units (all nets)")
    tr.add_argument("--fc1", type=int, help="override Table I FC1 size (all nets)")
    tr.add_argument("--trajectories", type=int, default=200, help="P-comp trajectories")
    tr.add_argument("--traj-ticks", type=int, default=960, help="P-comp trajectory length")
    tr.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    tr.add_argument(
        "--from",
        dest="start_from",
        metavar="DIR",
        help="fine-tune the nets of DIR (a run folder's checkpoints, or a models folder such "
        "as the shipped models/) on this data instead of training new ones",
    )
    tr.add_argument(
        "--fk",
        metavar="DIR",
        help="the FK that P-comp is trained through and the IK family is scored through: "
        "DIR's (a run folder or a models folder such as models/; default this run's fk.pt)",
    )
    tr.set_defaults(func=_train)
    needs_extra(tr, "train")

    ex = sub.add_parser(
        "export",
        parents=[common],
        help="checkpoints -> ONNX (streaming + sequence) + metadata JSON",
    )
    ex.add_argument("names", nargs="*", help="nets to export (default: every checkpoint)")
    ex.add_argument("--run", default="runs/latest")
    ex.add_argument("--out", default="models")
    ex.set_defaults(func=_export)
    needs_extra(ex, "train")
