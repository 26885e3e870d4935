"""What `tailctl install-service` does, as a plan: files to write and commands to run.

Planning is separate from doing so that ``--dry-run`` prints exactly what a real run would
change, and a second run changes nothing (the config and the key are never overwritten, the
unit only if its text differs, the user only if missing).

Secure by default: a new install gets a key file (``tailctl.key`` beside the config, mode 0600,
owned by the service user) and a config that listens on every address with signing on
(``net.key_file``) and the read-only live view on loopback (``viz.bind``). An existing config
is kept; if it would leave the daemon open, a note says what to set (the daemon refuses to
start so).
"""

from __future__ import annotations

import dataclasses
import grp
import pwd
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

from tailctl.config import Config, ConfigError, dump, load
from tailctl.net.keyfile import new_key_text
from tailctl.net.server import exposure_problem

TEMPLATE_BIN = "/opt/tailctl/venv/bin/tailctl"
TEMPLATE_CONFIG = "/etc/tailctl/tailctl.yaml"
TEMPLATE_USER = "tailctl"
DEVICE_GROUPS = ("i2c", "spi", "gpio")
KEY_NAME = "tailctl.key"


@dataclass(frozen=True)
class WriteFile:
    """A file to write; ``owner``: chown to that user and its group; ``secret``: the content
    is never printed, and the file is created only if absent (never replaced)."""

    path: Path
    content: str
    mode: int = 0o644
    owner: str | None = None
    secret: bool = False

    def describe(self) -> str:
        owner = f", owner {self.owner}" if self.owner else ""
        head = f"write {self.path} (mode {self.mode:o}{owner}, {len(self.content)} bytes)"
        if self.secret:
            return f"{head}: a new key, not shown\n"
        body = "".join(f"    {line}\n" for line in self.content.splitlines())
        return f"{head}:\n{body}"


@dataclass(frozen=True)
class RunCommand:
    argv: tuple[str, ...]

    def describe(self) -> str:
        return "run: " + " ".join(self.argv)


Action = WriteFile | RunCommand


def unit_template() -> str:
    return (resources.files("tailctl.deploy") / "tailctl.service").read_text()


def render_unit(tailctl_bin: Path, config_path: Path, user: str) -> str:
    """The shipped unit with this machine's executable, config path and service user."""
    text = unit_template()
    for placeholder in (TEMPLATE_BIN, TEMPLATE_CONFIG, f"User={TEMPLATE_USER}"):
        if placeholder not in text:
            raise RuntimeError(f"the shipped unit no longer contains {placeholder!r}")
    return (
        text.replace(TEMPLATE_BIN, str(tailctl_bin))
        .replace(TEMPLATE_CONFIG, str(config_path))
        .replace(f"User={TEMPLATE_USER}", f"User={user}")
        .replace(f"Group={TEMPLATE_USER}", f"Group={user}")
    )


def service_config(key_path: Path) -> Config:
    """What a new install runs: every address, signed with ``key_path``; live view local."""
    cfg = Config()
    return dataclasses.replace(
        cfg,
        net=dataclasses.replace(cfg.net, bind="0.0.0.0", key_file=str(key_path)),
        viz=dataclasses.replace(cfg.viz, bind="127.0.0.1"),
    )


def _existing_config_notes(config_path: Path, key_path: Path) -> tuple[list[str], Path | None]:
    """Notes on a kept config, and the key file it needs (its own ``net.key_file``, or the
    one beside it when it has none and would be open), None if it cannot be read."""
    try:
        cfg = load(config_path)
    except ConfigError as exc:
        return [f"kept the existing {config_path}, which does not load: {exc}"], None
    notes = [f"kept the existing {config_path}"]
    if cfg.net.key_file is not None:
        return notes, cfg.resolve(cfg.net.key_file)
    if exposure_problem(cfg.net, None) is not None:
        notes.append(
            f"{config_path} leaves the daemon open and it will refuse to start: set "
            f"net.key_file: {key_path} in it (or net.allow, or net.insecure: true)"
        )
    return notes, key_path


def _user_exists(user: str) -> bool:
    try:
        pwd.getpwnam(user)
    except KeyError:
        return False
    return True


def _group_members(group: str) -> list[str] | None:
    try:
        return list(grp.getgrnam(group).gr_mem)
    except KeyError:
        return None


def plan(
    tailctl_bin: Path, unit_dir: Path, config_dir: Path, user: str, enable: bool
) -> tuple[list[Action], list[str]]:
    """The actions still needed on this machine, and notes for the person."""
    actions: list[Action] = []
    notes: list[str] = []
    if not _user_exists(user):
        actions.append(
            RunCommand(
                (
                    "useradd",
                    "--system",
                    "--user-group",
                    "--no-create-home",
                    "--home-dir",
                    "/var/lib/tailctl",
                    "--shell",
                    "/usr/sbin/nologin",
                    user,
                )
            )
        )
    missing = []
    for group in DEVICE_GROUPS:
        members = _group_members(group)
        if members is None:
            missing.append(group)
        elif user not in members:
            actions.append(RunCommand(("usermod", "--append", "--groups", group, user)))
    if missing:
        notes.append(
            f"no group {', '.join(missing)} on this machine: enable I²C and SPI (raspi-config) "
            "so the device nodes get their groups, then run this again"
        )
    config_path = config_dir / "tailctl.yaml"
    key_path: Path | None = config_dir / KEY_NAME
    if config_path.exists():
        kept, key_path = _existing_config_notes(config_path, config_dir / KEY_NAME)
        notes += kept
    if key_path is not None and key_path.exists():
        notes.append(f"kept the existing key {key_path}")
    elif key_path is not None:
        actions.append(WriteFile(key_path, new_key_text(), 0o600, owner=user, secret=True))
    if not config_path.exists():
        key = config_dir / KEY_NAME
        header = (
            "# tailctl configuration: every key with its default, but UDP on every address\n"
            f"# signed with net.key_file {key} (senders use a copy of it) and the\n"
            "# live view on loopback. `tailctl config check` this file after editing;\n"
            "# `tailctl config show --defaults` prints the defaults.\n"
        )
        actions.append(WriteFile(config_path, header + dump(service_config(key)), 0o640))
    unit_path = unit_dir / "tailctl.service"
    unit = render_unit(tailctl_bin, config_path, user)
    if unit_path.exists() and unit_path.read_text() == unit:
        notes.append(f"{unit_path} is up to date")
    else:
        actions.append(WriteFile(unit_path, unit))
        actions.append(RunCommand(("systemctl", "daemon-reload")))
    if enable:
        actions.append(RunCommand(("systemctl", "enable", "tailctl.service")))
    return actions, notes
