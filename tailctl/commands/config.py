"""`tailctl config show|check`."""

from __future__ import annotations

import argparse

from tailctl.cli import EXIT_OK, UsageError, config_from_args
from tailctl.config import Config, dump, load


def _show(args: argparse.Namespace) -> int:
    cfg = Config() if args.defaults else config_from_args(args)
    print(dump(cfg), end="")
    return EXIT_OK


def _check(args: argparse.Namespace) -> int:
    path = args.file or args.config
    if path is None:
        raise UsageError("config check needs FILE (or -c FILE)")
    load(path)
    print(f"{path}: ok")
    return EXIT_OK


def register(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    p = sub.add_parser("config", help="show or check a configuration")
    verbs = p.add_subparsers(dest="config_verb", metavar="VERB", required=True)
    show = verbs.add_parser(
        "show", parents=[common], help="print the effective config as YAML that check accepts"
    )
    show.add_argument("--defaults", action="store_true", help="the embedded defaults only")
    show.set_defaults(func=_show)
    check = verbs.add_parser(
        "check", parents=[common], help="validate a config file (exit 1 naming the bad key)"
    )
    check.add_argument("file", metavar="FILE", nargs="?", help="the file (or -c FILE)")
    check.set_defaults(func=_check)
