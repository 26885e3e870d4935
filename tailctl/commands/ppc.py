"""`tailctl eval` (the paper's Table III, in FK-simulation and closed loop on the twin) and
`tailctl bench ppc` (streaming vs window latency of the full PPC)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import TextIO

from tailctl.cli import (
    EXIT_FAULT,
    EXIT_OK,
    UsageError,
    add_plant_option,
    bench_group,
    config_from_args,
    needs_extra,
)
from tailctl.config import Config, with_backend
from tailctl.ppc.models import ModelError, models_dir
from tailctl.ppc.pipeline import MODES, Models, PipelineError, load_models


def _models_path(args: argparse.Namespace) -> Path:
    if args.models:
        return Path(args.models)
    cfg = config_from_args(args)
    return models_dir(cfg.resolve(cfg.ppc.models_dir) if cfg.ppc.models_dir else None)


def _speeds(text: str, flag: str = "--speeds", unit: str = "mm/s") -> tuple[float, ...]:
    try:
        speeds = tuple(float(s) for s in text.split(","))
    except ValueError as exc:
        raise UsageError(f"{flag} wants numbers like 60,75,85, got {text!r}") from exc
    if not speeds or min(speeds) <= 0:
        raise UsageError(f"{flag} must be positive {unit}")
    return speeds


def _eval(args: argparse.Namespace) -> int:
    from tailctl.evaluation import evaluate, report

    if args.coordinated and not args.sim:
        raise UsageError("--coordinated runs on the twin: add --sim")
    if args.noise_draws < 1:
        raise UsageError(f"--noise-draws must be at least 1, got {args.noise_draws}")
    if args.noise_draws > 1 and not args.sim:
        raise UsageError("--noise-draws draws the twin's noise: add --sim")
    if args.oracle is not None and not args.sim:
        raise UsageError("--oracle re-runs cases on the twin: add --sim")
    if args.plant != "chain" and (not args.sim or args.coordinated):
        raise UsageError("--plant picks the closed loop's twin: add --sim (not --coordinated)")
    if args.oracle is not None and args.oracle < 1:
        raise UsageError(f"--oracle wants at least 1 run, got {args.oracle}")

    directory = _models_path(args)
    models = load_models(directory)
    if "fk" not in models.nets:
        print(f"tailctl: eval needs the FK net: {models.errors['fk']}", file=sys.stderr)
        return EXIT_FAULT
    for name, reason in models.errors.items():
        if name == "estimator":
            print(f"tailctl eval: the tip estimate runs through fk: {reason}", file=sys.stderr)
        else:
            print(f"tailctl eval: skipping what needs {name}: {reason}", file=sys.stderr)
    cfg = with_backend(config_from_args(args), "mock") if args.sim else None
    if args.coordinated:
        from tailctl.evaluation.coordinated import main

        assert cfg is not None
        rates = _speeds(args.rates, "--rates", "°/s")
        return main(cfg, models, rates, args.cycles, Path(args.out), args.json)
    if args.oracle is not None:
        assert cfg is not None
        return _oracle(cfg, models, args)

    def progress(run: evaluate.Run) -> None:
        row = run.row()
        text = (
            f"{row['where']:<11} {row['shape']:<10} {row['speed_mm_s']:>5g} mm/s "
            f"{report._label(row):<16} Y {row['rmse_y_mm']:6.2f}  Z {row['rmse_z_mm']:6.2f}"
            f"  nRMSE {row['nrmse_pct']:5.2f} %"
        )
        _print_row(row, args.json, text, sys.stderr)

    try:
        held_out = "held-out" if args.tail is None else f"tail-{args.tail}"
        runs = evaluate.run_suite(
            models,
            cfg,
            _speeds(args.speeds),
            args.loops,
            progress,
            held_out,
            args.noise_draws,
            args.plant,
        )
    except (ModelError, PipelineError) as exc:
        print(f"tailctl: eval: {exc}", file=sys.stderr)
        return EXIT_FAULT
    written = report.write(runs, Path(args.out))
    if not args.json:
        print(report.markdown(runs))
    print(
        f"tailctl eval: wrote {', '.join(str(p) for p in written[:2])} and "
        f"{len(written) - 2} plots in {args.out}",
        file=sys.stderr,
    )
    return EXIT_OK


def _oracle(cfg: Config, models: Models, args: argparse.Namespace) -> int:
    """`eval --sim --oracle N`: what learned aims reach on each shape and speed, beside the
    feedback (`tailctl.evaluation.oracle`)."""
    from tailctl.evaluation import evaluate, oracle

    reason = models.why_not(cfg.ppc.mode)
    if reason is not None:
        print(f"tailctl: eval: {reason}", file=sys.stderr)
        return EXIT_FAULT
    tail = "default" if args.tail is None else f"tail-{args.tail}"
    tuning = oracle.OracleTuning(runs=args.oracle)

    def progress(k: int, run: evaluate.Run) -> None:
        print(
            f"oracle {run.case.shape} {run.case.speed_mm_s:g} mm/s run {k + 1}/{tuning.runs}: "
            f"{run.row()['nrmse_pct']:.2f} %",
            file=sys.stderr,
            flush=True,
        )

    for shape in evaluate.NON_STATIC:
        for speed in _speeds(args.speeds):
            case = evaluate.Case(shape, speed, args.loops)
            row = oracle.iterate(
                cfg, models, case, tuning, tail=tail, progress=progress, plant=args.plant
            ).row()
            text = (
                f"oracle {shape:<8} {speed:>5g} mm/s [{tail}]  feedback "
                f"{row['feedback_nrmse_pct']:5.2f} %  learned aims best "
                f"{row['oracle_best_nrmse_pct']:5.2f} %, "
                f"last {row['oracle_last_nrmse_pct']:5.2f} % ({args.oracle} runs)"
            )
            _print_row(row, args.json, text, sys.stdout)
    return EXIT_OK


def _print_row(row: dict[str, object], as_json: bool, text: str, file: TextIO) -> None:
    """A result as one JSON line on stdout (``--json``), else as ``text`` on ``file``."""
    if as_json:
        print(json.dumps(row), flush=True)
    else:
        print(text, file=file, flush=True)


def _demo(args: argparse.Namespace) -> int:
    from tailctl.evaluation import demo, report

    directory = _models_path(args)
    cfg = config_from_args(args)
    mode = args.mode or cfg.ppc.mode
    source = "mocap datagrams from the twin" if args.mocap else "no camera: the tip estimate"
    print(
        f"tailctl demo: daemon on the twin, PPC mode {mode}, feedback {cfg.ppc.feedback} "
        f"({source}), "
        f"models {directory}; "
        f"streaming {', '.join(demo.SHAPES)} at {args.speed:g} mm/s over UDP…",
        flush=True,
    )
    try:
        result = demo.run(
            cfg,
            directory,
            mode,
            args.speed,
            args.loops,
            args.port,
            mocap=args.mocap,
            plant=args.plant,
        )
    except (ModelError, PipelineError) as exc:
        print(f"tailctl: demo: {exc}", file=sys.stderr)
        return EXIT_FAULT
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for r in result.shapes:
        report.plot(
            [r.run],
            out / f"demo_{r.run.case.shape}.png",
            f"tailctl demo over UDP: {r.run.case.shape} at {args.speed:g} mm/s",
        )
    print(demo.table(result.shapes))
    print(result.loop.line())
    print(f"plots: {', '.join(str(out / f'demo_{s}.png') for s in demo.SHAPES)}")
    return EXIT_OK


def _bench(args: argparse.Namespace) -> int:
    from tailctl.bench.ppc import bench

    cfg = config_from_args(args)
    try:
        figures = bench(
            _models_path(args),
            ticks=args.ticks,
            min_kpa=cfg.limits.min_kpa,
            max_kpa=cfg.limits.max_kpa,
        )
    except ModelError as exc:
        print(f"tailctl: bench ppc: {exc}", file=sys.stderr)
        return EXIT_FAULT
    if args.json:
        print(json.dumps(figures))
    else:
        print(
            f"streaming PPC  median {figures['stream_median_us']:8.1f} µs   "
            f"p99 {figures['stream_p99_us']:8.1f} µs   (one fused run() per tick)"
        )
        print(
            f"  + feedback   median {figures['stream_feedback_median_us']:8.1f} µs   "
            f"p99 {figures['stream_feedback_p99_us']:8.1f} µs   (aim and observe: the tick)"
        )
        print(
            f"  estimate     median {figures['estimate_median_us']:8.1f} µs   "
            f"p99 {figures['estimate_p99_us']:8.1f} µs   ({figures['estimator']}, after "
            "the valve write)"
        )
        print(
            f"  separate     median {figures['separate_median_us']:8.1f} µs   "
            f"p99 {figures['separate_p99_us']:8.1f} µs   (three sessions)"
        )
        print(
            f"  cold cache   median {figures['stream_cold_median_us']:8.1f} µs   "
            f"p99 {figures['stream_cold_p99_us']:8.1f} µs   (after sleeping a tick period)"
        )
        print(
            f"window method  median {figures['window_median_us']:8.1f} µs   "
            f"p99 {figures['window_p99_us']:8.1f} µs   ({figures['window']} samples)"
        )
        print(f"ratio {figures['ratio']:.1f}×   models {figures['models']} ({figures['sizes']})")
    return EXIT_OK


def _baseline(args: argparse.Namespace) -> int:
    from tailctl.learn.dataset import Dataset, DatasetError
    from tailctl.learn.ridge import fit_dataset

    try:
        ds = Dataset.load(args.data)
    except DatasetError as exc:
        print(f"tailctl: baseline: {exc}", file=sys.stderr)
        return EXIT_FAULT
    command = " ".join(
        [
            "tailctl",
            "baseline",
            "--data",
            args.data,
            "--out",
            args.out,
            "--alpha",
            f"{args.alpha:g}",
        ]
    )
    m = fit_dataset(ds, args.alpha, command=command)
    path = m.write(Path(args.out))
    print(
        f"wrote {path}: {m.n_samples} samples of {len(ds.train)} training sets, "
        f"train RMSE {m.train_rmse['kpa']:.2f} kPa"
    )
    return EXIT_OK


def register(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    ev = sub.add_parser(
        "eval",
        parents=[common],
        help="evaluate IK-only / PPC / PPC-IKP / linear baselines (FK-sim; --sim: closed loop)",
        description="Table III of the paper for the shipped (or --models) nets: RMSE Y/Z and "
        "nRMSE (of the 200 mm workspace) on circle, hexagon and square at 60-85 mm/s and "
        "quasi-static polygons, in FK-simulation and, with --sim, closed loop through the "
        "daemon on the digital twin. Writes a Markdown + JSON report and PNG plots.",
    )
    ev.add_argument(
        "--sim",
        action="store_true",
        help="also run closed loop on the twin (daemon, real drivers, mock buses)",
    )
    ev.add_argument("--json", action="store_true", help="print one JSON object per result line")
    ev.add_argument("--models", metavar="DIR", help="models folder (default: config, shipped)")
    ev.add_argument("--out", metavar="DIR", default="eval-report", help="report folder")
    ev.add_argument("--speeds", default="60,75,85", help="non-static speeds, mm/s")
    ev.add_argument(
        "--loops", type=int, default=3, help="loops per shape; the first is a warm-up (default 3)"
    )
    ev.add_argument(
        "--coordinated",
        action="store_true",
        help="paper §V instead: the tail on the quadruped's twisting torso (needs --sim)",
    )
    ev.add_argument("--rates", default="2.6,10.4,20.8", help="--coordinated torso rates, °/s")
    ev.add_argument("--cycles", type=int, default=3, help="--coordinated torso cycles")
    ev.add_argument(
        "--tail",
        type=int,
        metavar="SEED",
        help="--sim: the closed-loop rows off the default twin run on the tail that "
        "`record --sim --tail SEED` records (e.g. the one fine-tuned on), not the held-out one",
    )
    add_plant_option(ev)
    ev.add_argument(
        "--noise-draws",
        type=int,
        default=1,
        metavar="N",
        help="--sim: run the feedback rows on N draws of the twin's sensor and camera noise; "
        "the summary gives the worst over all and the mean of each draw's worst (default 1)",
    )
    ev.add_argument(
        "--oracle",
        type=int,
        nargs="?",
        const=14,
        metavar="RUNS",
        help="--sim, instead of the suite: each shape and speed re-run RUNS times (default 14) "
        "with mocap, the aims learned from run to run (iterative learning control): what aims "
        "within the feedback's bound can reach on this tail, beside the feedback's own figure; "
        "--tail SEED runs it on that tail",
    )
    ev.set_defaults(func=_eval)
    needs_extra(ev, "sim")  # the report's plots, and the twin for --sim

    dm = sub.add_parser(
        "demo",
        parents=[common],
        help="the daemon on the twin with the shipped models, shapes streamed over UDP",
        description="Starts the daemon on the digital twin (mock buses, real drivers) with "
        "the shipped models, streams a circle, a hexagon and a square (radius 60 mm) over UDP "
        "from the client, prints the tracking table and writes target-vs-achieved plots.",
    )
    dm.add_argument("--mode", choices=MODES, help="PPC mode (default: ppc.mode of the config)")
    dm.add_argument("--speed", type=float, default=75.0, help="end-point speed, mm/s")
    dm.add_argument("--loops", type=int, default=2, help="loops per shape (first: warm-up)")
    dm.add_argument("--models", metavar="DIR", help="models folder (default: config, shipped)")
    dm.add_argument("--port", type=int, help="UDP port (default: a free one)")
    dm.add_argument(
        "--mocap",
        action="store_true",
        help="the twin's camera sends MOCAP datagrams (feedback from mocap, not the estimate)",
    )
    dm.add_argument("--out", default="demo-report", metavar="DIR", help="where plots go")
    add_plant_option(dm)
    dm.set_defaults(func=_demo)
    needs_extra(dm, "sim")

    bl = sub.add_parser(
        "baseline",
        parents=[common],
        help="fit the linear baseline (ridge target → pressures) into a models folder",
        description="Fits the static linear inverse map of the evaluation's linear and "
        "linear-ahead modes on the training sets of a data set (`tailctl dataset build`) and "
        "writes <out>/linear.json beside the nets.",
    )
    bl.add_argument("--data", required=True, metavar="NPZ", help="data set file")
    bl.add_argument("--out", default="models", metavar="DIR", help="models folder")
    bl.add_argument("--alpha", type=float, default=1.0, help="ridge penalty on the slopes")
    bl.set_defaults(func=_baseline)

    b = bench_group(sub).add_parser(
        "ppc",
        parents=[common],
        help="per-tick PPC latency: streaming vs 100-sample window",
    )
    b.add_argument("--json", action="store_true", help="one JSON object")
    b.add_argument("--models", metavar="DIR", help="models folder (default: config, shipped)")
    b.add_argument("--ticks", type=int, default=3000, help="ticks timed per method")
    b.set_defaults(func=_bench)
