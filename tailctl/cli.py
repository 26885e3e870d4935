"""`tailctl <verb>`: the argparse front end.

Each verb group lives in `tailctl.commands.<name>` and exposes ``register(subparsers,
common)``; a handler returns the exit code: 0 ok, 1 fault, 2 usage. Known failures (a bad
config, an unreachable device) print one line naming the cause instead of a traceback.

The parser is built with the core dependencies only (the Pi's install): a command module
imports offline code (the twin, training, evaluation) inside its handlers, and a handler that
reaches a package of a missing extra ends in one line naming the extra, exit 2.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import os
import sys
from collections.abc import Sequence
from typing import Any

from tailctl import __version__
from tailctl.config import Config, ConfigError, load, with_backend
from tailctl.hal.bus import HardwareError

EXIT_OK, EXIT_FAULT, EXIT_USAGE = 0, 1, 2

COMMAND_MODULES = (
    "tailctl.commands.config",
    "tailctl.commands.valves",
    "tailctl.commands.sensors",
    "tailctl.commands.check",
    "tailctl.commands.deploy",
    "tailctl.commands.learn",
    "tailctl.commands.daemon",
    "tailctl.commands.ppc",
    "tailctl.commands.sim",
    "tailctl.commands.net",
    "tailctl.commands.viz",
    "tailctl.commands.commission",
)


#: Third-party packages of each optional extra (pyproject.toml), by import name.
EXTRAS: dict[str, tuple[str, ...]] = {
    "sim": ("mujoco", "numba", "matplotlib"),
    "train": ("torch",),
    "gpiod": ("gpiod",),
}

_BENCH_GROUPS: dict[int, Any] = {}


class UsageError(Exception):
    """A request that cannot be carried out as given (exit 2)."""


def missing_extra(exc: ModuleNotFoundError) -> str | None:
    """The extra whose package an import failed to find, or None (a real bug: re-raise)."""
    top = (exc.name or "").split(".")[0]
    return next((extra for extra, names in EXTRAS.items() if top in names), None)


def needs_extra(parser: argparse.ArgumentParser, *extras: str) -> None:
    """Mark a verb that cannot start without these extras; `main` checks before it runs."""
    parser.set_defaults(extras=extras)


def _extra_line(verb: str, extra: str, module: str) -> str:
    install = f"pip install 'tailctl[{extra}]'"
    return f"tailctl {verb}: needs the '{extra}' extra: {install} (missing {module})"


def bench_group(sub: Any) -> Any:
    """The ``bench`` verb's sub-commands group, created by whichever module registers first."""
    parser = sub.choices.get("bench")
    if parser is None:
        parser = sub.add_parser("bench", help="benchmarks that print figures")
        group = parser.add_subparsers(dest="bench_what", metavar="WHAT")
        group.required = True
        _BENCH_GROUPS[id(parser)] = group
    return _BENCH_GROUPS[id(parser)]


def common_options() -> argparse.ArgumentParser:
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("-c", "--config", metavar="FILE", help="YAML config (default: embedded)")
    common.add_argument(
        "--mock", action="store_true", help="use emulated chips instead of the real buses"
    )
    return common


def add_plant_option(parser: argparse.ArgumentParser) -> None:
    """``--plant``: which twin family ``--sim`` runs (`tailctl.sim.plant`, docs/plants.md)."""
    parser.add_argument(
        "--plant",
        choices=("chain", "continuum"),
        default="chain",
        help="--sim: the twin's family: chain (the MuJoCo jointed chain, default) or "
        "continuum (constant-curvature segments, underdamped, Bouc-Wen hysteresis)",
    )


def config_from_args(args: argparse.Namespace) -> Config:
    cfg = load(getattr(args, "config", None))
    if getattr(args, "mock", False):
        cfg = with_backend(cfg, "mock")
    return cfg


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="tailctl", description="Control daemon and bench tools for a pneumatic soft tail."
    )
    parser.add_argument("--version", action="version", version=f"tailctl {__version__}")
    sub = parser.add_subparsers(dest="verb", metavar="VERB")
    sub.required = True
    common = common_options()
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub, common)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    for extra in getattr(args, "extras", ()):
        missing = [m for m in EXTRAS[extra] if importlib.util.find_spec(m) is None]
        if missing:
            print(_extra_line(args.verb, extra, ", ".join(missing)), file=sys.stderr)
            return EXIT_USAGE
    try:
        return int(args.func(args))
    except ConfigError as exc:
        print(f"tailctl: config error: {exc}", file=sys.stderr)
        return EXIT_FAULT
    except HardwareError as exc:
        print(f"tailctl: hardware error: {exc}", file=sys.stderr)
        return EXIT_FAULT
    except UsageError as exc:
        print(f"tailctl: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except ModuleNotFoundError as exc:
        extra = missing_extra(exc)
        if extra is None:
            raise
        print(_extra_line(args.verb, extra, str(exc.name)), file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("tailctl: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # The reader went away (`| head`): nothing left to say, and nothing to say it to.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return EXIT_OK
