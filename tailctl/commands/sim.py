"""`tailctl sim step|workspace|hysteresis|bench`: characterise the digital twin (either
plant family, ``--plant chain|continuum``)."""

from __future__ import annotations

import argparse
import json
from typing import TYPE_CHECKING, Any

import numpy as np

from tailctl.cli import EXIT_OK, UsageError, add_plant_option, config_from_args, needs_extra

if TYPE_CHECKING:
    from tailctl.sim.plant import PlantParams


def _params(args: argparse.Namespace) -> PlantParams:
    """The ``--plant`` family's nominal tail, or with ``--randomise`` one drawn from the seed."""
    from tailctl.sim.plant import nominal, per_set

    if args.randomise:
        return per_set(args.plant, np.random.default_rng(args.seed))
    return nominal(args.plant)


def _emit(args: argparse.Namespace, figures: dict[str, Any], lines: list[str]) -> None:
    if args.json:
        print(json.dumps(figures))
    else:
        print("\n".join(lines))


def _positive(name: str, value: float) -> None:
    if not value > 0:
        raise UsageError(f"{name} must be positive, got {value:g}")


def _step(args: argparse.Namespace) -> int:
    from tailctl.sim.experiments import step_response

    cfg = config_from_args(args)
    if not 0 <= args.channel <= 9:
        raise UsageError(f"channel {args.channel} out of range 0..9")
    _positive("--seconds", args.seconds)
    r = step_response(cfg, args.channel, args.seconds, _params(args), args.seed)
    if args.plot:
        from tailctl.sim.plots import plot_step

        plot_step(r, args.plot)
    figures = {
        "channel": r.channel,
        "t90_s": round(r.t90_s, 3),
        "initial_kpa": round(r.initial_kpa, 2),
        "final_kpa": round(r.final_kpa, 2),
        "tip_shift_mm": [round(v, 2) for v in r.tip_shift_mm],
    }
    _emit(
        args,
        figures,
        [
            f"channel {r.channel} inflate step: {r.initial_kpa:.1f} → {r.final_kpa:.1f} kPa, "
            f"t90 {r.t90_s:.2f} s (90 % of the rise)",
            f"tip moved by y {r.tip_shift_mm[0]:+.1f} mm, z {r.tip_shift_mm[1]:+.1f} mm",
        ],
    )
    return EXIT_OK


def _workspace(args: argparse.Namespace) -> int:
    from tailctl.sim.experiments import workspace

    cfg = config_from_args(args)
    if args.cycles < 1:
        raise UsageError("--cycles must be at least 1")
    r = workspace(cfg, args.cycles, params=_params(args), seed=args.seed)
    if args.plot:
        from tailctl.sim.plots import plot_workspace

        plot_workspace(r, args.plot)
    figures = {
        "diameter_mm": round(r.diameter_mm, 1),
        "centre_mm": [round(v, 1) for v in r.centre_mm],
        "sag_mm": round(r.sag_mm, 2),
        "peak_speed_mm_s": round(r.peak_speed_mm_s, 1),
        "cycles": args.cycles,
        "mocap_frames": len(r.mocap),
    }
    _emit(
        args,
        figures,
        [
            f"workspace over {args.cycles} random-pressure cycles: circumscribed circle "
            f"Ø {r.diameter_mm:.1f} mm, centre ({r.centre_mm[0]:.1f}, {r.centre_mm[1]:.1f}) mm",
            f"gravity sag of the unpressurised tip: {r.sag_mm:.2f} mm",
            f"peak tip speed: {r.peak_speed_mm_s:.1f} mm/s",
        ],
    )
    return EXIT_OK


def _hysteresis(args: argparse.Namespace) -> int:
    from tailctl.sim.experiments import hysteresis

    cfg = config_from_args(args)
    _positive("--amplitude", args.amplitude)
    _positive("--period", args.period)
    if args.cycles < 2:
        raise UsageError("--cycles must be at least 2 (the first is discarded)")
    r = hysteresis(cfg, args.amplitude, args.period, args.cycles, _params(args), args.seed)
    if args.plot:
        from tailctl.sim.plots import plot_hysteresis

        plot_hysteresis(r, args.plot)
    figures = {
        "hysteresis_pct": round(r.hysteresis_pct, 2),
        "horizontal_pct": round(r.horizontal_pct, 2),
        "vertical_pct": round(r.vertical_pct, 2),
        "range_mm": [round(v, 1) for v in r.range_mm],
        "definition": "max gap between rising and falling branches of displacement vs "
        "measured drive pressure / displacement range (paper §IV.E)",
    }
    _emit(
        args,
        figures,
        [
            f"hysteresis rate: horizontal {r.horizontal_pct:.1f} %, vertical "
            f"{r.vertical_pct:.1f} %, mean {r.hysteresis_pct:.1f} %",
            f"displacement range: horizontal {r.range_mm[0]:.1f} mm, "
            f"vertical {r.range_mm[1]:.1f} mm",
        ],
    )
    return EXIT_OK


def _bench(args: argparse.Namespace) -> int:
    from tailctl.sim.base import MovingBase, Sway
    from tailctl.sim.experiments import bench

    cfg = config_from_args(args)
    _positive("--seconds", args.seconds)
    # The coordinated evaluation's fastest torso: ±13° in yaw and pitch at 20.8 °/s.
    base = MovingBase(cfg.mount, Sway("both", 13.0, 20.8, 1_000)) if args.moving_base else None
    r = bench(cfg, args.seconds, _params(args), args.seed, base)
    figures = {
        "moving_base": args.moving_base,
        "realtime_factor": round(r.realtime_factor, 1),
        "loop_realtime_factor": round(r.loop_realtime_factor, 1),
        "cpu_realtime_factor": round(r.cpu_realtime_factor, 1),
        "steps_per_s": round(r.steps_per_s),
        "sim_s": round(r.sim_s, 3),
        "twin_wall_s": round(r.twin_wall_s, 4),
    }
    _emit(
        args,
        figures,
        [
            f"lock-step: {r.sim_s:.1f} s simulated in {r.twin_wall_s:.3f} s of twin time: "
            f"{r.realtime_factor:.1f}× real time ({r.steps_per_s:.0f} steps/s)",
            f"with the drivers' 50 Hz read/write tick: {r.loop_realtime_factor:.1f}× real time",
            f"in this process's CPU time: {r.cpu_realtime_factor:.1f}× real time",
        ],
    )
    return EXIT_OK


def register(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    twin = argparse.ArgumentParser(add_help=False, parents=[common])
    twin.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    twin.add_argument(
        "--randomise", action="store_true", help="draw domain-randomised twin parameters"
    )
    twin.add_argument("--json", action="store_true", help="print the figures as one JSON object")
    add_plant_option(twin)
    p = sub.add_parser("sim", help="characterise the digital twin (needs the sim extra)")
    needs_extra(p, "sim")
    verbs = p.add_subparsers(dest="sim_verb", metavar="VERB", required=True)

    s = verbs.add_parser("step", parents=[twin], help="one channel's inflate step response")
    s.add_argument("channel", type=int, metavar="CH", help="channel 0..9")
    s.add_argument("--seconds", type=float, default=4.0, help="how long the valve stays open")
    s.add_argument("--plot", metavar="PNG", help="write a plot of pressure and tip")
    s.set_defaults(func=_step)

    w = verbs.add_parser(
        "workspace",
        parents=[twin],
        help="random valve states and pressures (paper Fig. 5(d)): tip cloud, circle, speed",
    )
    w.add_argument("--cycles", type=int, default=60, help="1 s random-pressure cycles")
    w.add_argument("--plot", metavar="PNG", help="write the tip cloud and its circle")
    w.set_defaults(func=_workspace)

    h = verbs.add_parser(
        "hysteresis", parents=[twin], help="reciprocating pressure sweeps: hysteresis rate"
    )
    h.add_argument("--amplitude", type=float, default=6.0, help="kPa around ambient")
    h.add_argument("--period", type=float, default=8.0, help="seconds per sweep cycle")
    h.add_argument("--cycles", type=int, default=4)
    h.add_argument("--plot", metavar="PNG", help="write both loops")
    h.set_defaults(func=_hysteresis)

    b = verbs.add_parser("bench", parents=[twin], help="lock-step real-time factor")
    b.add_argument("--seconds", type=float, default=20.0, help="simulated seconds")
    b.add_argument(
        "--moving-base", action="store_true", help="on a torso twisting ±13° at 20.8 °/s"
    )
    b.set_defaults(func=_bench)
