"""`tailctl valves off|set|test`: bench checks of the valves, always ending with all off."""

from __future__ import annotations

import argparse
import sys
import time

from tailctl.cli import EXIT_FAULT, EXIT_OK, UsageError, config_from_args
from tailctl.config import N_CHANNELS
from tailctl.hal.rig import open_hardware
from tailctl.hal.valves import ValveState, guard_states
from tailctl.net.pacing import hold_for

GUARD_RATE_HZ = 50.0
CLICK_S = 0.5


def _off(args: argparse.Namespace) -> int:
    with open_hardware(config_from_args(args)):
        pass
    print("all valves off")
    return EXIT_OK


def _set(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    if not 0 <= args.channel < N_CHANNELS:
        raise UsageError(f"channel {args.channel} out of range 0..{N_CHANNELS - 1}")
    if args.seconds is not None and args.seconds < 0:
        raise UsageError("--for needs a duration of 0 s or more")
    state = ValveState[args.state.upper()]
    with open_hardware(cfg) as hw:
        hw.valves.set_channel(args.channel, state)
        until = f"for {args.seconds:g} s" if args.seconds is not None else "until Ctrl-C"
        print(f"channel {args.channel}: {state.name.lower()} {until}", flush=True)
        if state is not ValveState.HOLD:
            for _ in hold_for(args.seconds, GUARD_RATE_HZ):
                if args.no_guard:
                    continue
                reading = hw.read()
                if reading.faults:
                    hw.valves.all_off()
                    print(f"stopped: {reading.faults[0]}", file=sys.stderr)
                    return EXIT_FAULT
                guarded = guard_states(hw.valves.states, reading.kpa, cfg.limits)
                if guarded != hw.valves.states:
                    hw.valves.write(guarded)
                    print(
                        f"channel {args.channel}: pressure limit reached "
                        f"({reading.kpa[args.channel]:.1f} kPa), holding"
                    )
                    break
            hw.valves.set_channel(args.channel, ValveState.HOLD)
            print(f"channel {args.channel}: hold")
    return EXIT_OK


def _confirm(args: argparse.Namespace) -> None:
    if args.yes:
        return
    if not sys.stdin.isatty():
        raise UsageError("valves test opens every valve in turn: confirm with --yes")
    answer = input(
        f"This opens each of the {2 * N_CHANNELS} valves in turn for {CLICK_S:g} s; "
        "the tail will move. Continue? [y/N] "
    )
    if answer.strip().lower() not in ("y", "yes"):
        raise UsageError("cancelled")


def _test(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    _confirm(args)
    with open_hardware(cfg) as hw:
        for k in range(N_CHANNELS):
            for state in (ValveState.INFLATE, ValveState.DEFLATE):
                expander, pin = (
                    (cfg.valves.inflate_address, cfg.valves.map[k].inflate)
                    if state is ValveState.INFLATE
                    else (cfg.valves.deflate_address, cfg.valves.map[k].deflate)
                )
                print(f"channel {k} {state.name.lower():7s} (expander {expander:#04x} pin {pin})")
                hw.valves.set_channel(k, state)
                time.sleep(CLICK_S)
                hw.valves.set_channel(k, ValveState.HOLD)
    print("done: all valves off")
    return EXIT_OK


def register(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    p = sub.add_parser("valves", help="switch valves by hand (all off on every exit)")
    verbs = p.add_subparsers(dest="valves_verb", metavar="VERB", required=True)
    verbs.add_parser("off", parents=[common], help="shut every valve").set_defaults(func=_off)
    s = verbs.add_parser(
        "set",
        parents=[common],
        help="open one channel's inflate or deflate valve (or hold it)",
        description="Opens one valve of channel CH; after --for SECONDS (or Ctrl-C) the "
        "channel returns to hold and every valve is shut. Pressures are watched at 50 Hz and "
        "the valve shuts at the configured limits.",
    )
    s.add_argument("channel", metavar="CH", type=int, help=f"channel 0..{N_CHANNELS - 1}")
    s.add_argument("state", choices=("inflate", "deflate", "hold"))
    s.add_argument("--for", dest="seconds", type=float, metavar="SECONDS")
    s.add_argument(
        "--no-guard", action="store_true", help="don't watch the pressure limits (no sensors)"
    )
    s.set_defaults(func=_set)
    t = verbs.add_parser(
        "test", parents=[common], help=f"click each valve in turn, {CLICK_S:g} s each"
    )
    t.add_argument("--yes", action="store_true", help="don't ask for confirmation")
    t.set_defaults(func=_test)
