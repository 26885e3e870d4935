"""`tailctl check <name>`: the HIL checks (also run by the numbered scripts in hil/)."""

from __future__ import annotations

import argparse
from collections.abc import Callable
from pathlib import Path

from tailctl.checks.bench import SIM_FAULTS, Bench, CheckAbort, real_bench
from tailctl.checks.report import CheckResult, save
from tailctl.cli import EXIT_FAULT, EXIT_OK, config_from_args
from tailctl.config import fingerprint

CHECKS: dict[str, str] = {
    "bus": "expanders answer, both AD7606 read, sensors at ambient, supply plausible",
    "valves": "click each of the 20 valves; the right sensor must move",
    "leak": "inflate to 140 kPa, shut the valves, kPa/min decay per channel",
    "step": "inflate/deflate steps per channel: t90, overshoot, switches, deadband",
    "timing": "the daemon's loop bench on these buses: lateness, transfer times, CPU, I²C clock",
    "latency": "end to end: UDP set-point in → valve write, p50/p99",
    "hysteresis": "reciprocating sweeps with the tip IMU: hysteresis rate (paper §IV.E)",
}


def _confirm(args: argparse.Namespace) -> Callable[[str], bool] | None:
    if args.yes or args.sim:
        return None

    def ask(question: str) -> bool:
        return input(f"{question} [Y/n] ").strip().lower() in ("", "y", "yes")

    return ask


def _run(name: str, bench: Bench, args: argparse.Namespace) -> CheckResult:
    if name == "bus":
        from tailctl.checks import bus

        return bus.run(bench)
    if name == "valves":
        from tailctl.checks import clicks

        return clicks.run(bench, _confirm(args))
    if name == "leak":
        from tailctl.checks import leak

        return leak.run(bench, seconds=args.seconds, threshold_kpa_min=args.threshold)
    if name == "step":
        from tailctl.checks import step

        return step.run(bench, args.channel)
    if name in ("timing", "latency"):
        from tailctl.checks import timing

        run = timing.run_timing if name == "timing" else timing.run_latency
        return run(bench, args.seconds)
    from tailctl.checks import hysteresis

    return hysteresis.run(bench)


def _check(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    if args.sim:
        from tailctl.checks.twin_bench import sim_bench

        bench = sim_bench(cfg, args.sim_fault, args.seed)
    else:
        bench = real_bench(cfg)
    try:
        result = _run(args.check, bench, args)
    except CheckAbort as exc:
        result = CheckResult(args.check, passed=False, summary=f"aborted: {exc}")
    finally:
        bench.close()
    result.config_hash, result.sim = fingerprint(cfg), bench.sim
    for line in result.lines():
        print(line)
    json_path, md_path = save(result, Path(args.out))
    print(f"results: {json_path} {md_path}")
    return EXIT_OK if result.passed else EXIT_FAULT


def register(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    p = sub.add_parser("check", help="hardware-in-the-loop checks (PASS/FAIL with figures)")
    verbs = p.add_subparsers(dest="check", metavar="CHECK", required=True)
    faults = "; ".join(f"{k}: {v}" for k, v in SIM_FAULTS.items())
    for name, text in CHECKS.items():
        c = verbs.add_parser(name, parents=[common], help=text, description=text)
        c.add_argument("--sim", action="store_true", help="run on the digital twin")
        c.add_argument(
            "--sim-fault",
            action="append",
            default=[],
            metavar="FAULT",
            help=f"seed a fault in the twin (repeatable): {faults}",
        )
        c.add_argument("--seed", type=int, default=0, help="twin seed")
        c.add_argument("--yes", action="store_true", help="unattended: don't ask the person")
        c.add_argument("--out", default="hil-results", metavar="DIR", help="results folder")
        if name == "leak":
            c.add_argument("--seconds", type=float, default=30.0, help="decay measurement time")
            c.add_argument("--threshold", type=float, default=10.0, metavar="KPA_PER_MIN")
        if name in ("timing", "latency"):
            c.add_argument("--seconds", type=float, default=20.0, help="loop bench duration")
        if name == "step":
            c.add_argument(
                "--channel",
                type=int,
                action="append",
                metavar="CH",
                help="only these channels (repeatable; default all)",
            )
        c.set_defaults(func=_check)
