"""`tailctl install-service`: the systemd unit, the service user and /etc/tailctl, idempotently."""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

from tailctl.cli import EXIT_FAULT, EXIT_OK, UsageError
from tailctl.deploy.install import RunCommand, WriteFile, plan


def _write(action: WriteFile, group: str) -> None:
    """Whole or not at all: a temp file renamed (a secret: linked, so never over a file)."""
    action.path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{action.path.name}.", dir=action.path.parent)
    try:
        with os.fdopen(fd, "w") as fh:
            fh.write(action.content)
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, action.mode)
        if action.owner is not None:
            shutil.chown(tmp, user=action.owner, group=action.owner)
        elif action.mode & 0o040:
            # Readable by the service's group only (the config names the key file).
            shutil.chown(tmp, group=group)
        if action.secret:
            os.link(tmp, action.path)  # FileExistsError rather than replace a key
        else:
            os.replace(tmp, action.path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def _install(args: argparse.Namespace) -> int:
    tailctl_bin = Path(args.bin) if args.bin else Path(sys.executable).with_name("tailctl")
    actions, notes = plan(
        tailctl_bin, Path(args.unit_dir), Path(args.config_dir), args.user, args.enable
    )
    if not args.dry_run and os.geteuid() != 0 and any(isinstance(a, RunCommand) for a in actions):
        raise UsageError("install-service creates a user and reloads systemd: run it as root")
    verb = "would " if args.dry_run else ""
    for action in actions:
        print(f"{verb}{action.describe()}", end="" if isinstance(action, WriteFile) else "\n")
        if args.dry_run:
            continue
        if isinstance(action, WriteFile):
            try:
                _write(action, args.user)
            except OSError as exc:
                print(f"tailctl: cannot write {action.path}: {exc.strerror}", file=sys.stderr)
                return EXIT_FAULT
        else:
            proc = subprocess.run(action.argv, capture_output=True, text=True, check=False)
            if proc.returncode != 0:
                print(
                    f"tailctl: {' '.join(action.argv)} failed: {proc.stderr.strip()}",
                    file=sys.stderr,
                )
                return EXIT_FAULT
    for note in notes:
        print(f"note: {note}")
    if not actions:
        print("nothing to do: the service is installed")
    return EXIT_OK


def register(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    p = sub.add_parser(
        "install-service",
        help="install the systemd unit, the service user, a key and a signed config",
        description="Writes the tailctl.service unit (with this installation's tailctl), a "
        "system user in the groups i2c/spi/gpio, a key file /etc/tailctl/tailctl.key (mode "
        "600, owned by the user) and /etc/tailctl/tailctl.yaml with signing on (neither is "
        "ever overwritten). Running it again changes nothing that is already right.",
    )
    p.add_argument("--dry-run", action="store_true", help="print what would be done, do nothing")
    p.add_argument("--enable", action="store_true", help="also `systemctl enable` the service")
    p.add_argument("--user", default="tailctl", help="service user (default: tailctl)")
    p.add_argument("--unit-dir", default="/etc/systemd/system", metavar="DIR")
    p.add_argument("--config-dir", default="/etc/tailctl", metavar="DIR")
    p.add_argument("--bin", metavar="PATH", help="tailctl executable (default: this one)")
    p.set_defaults(func=_install)
