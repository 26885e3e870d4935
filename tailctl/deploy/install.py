"""What `tailctl install-service` does, as a plan: files to write and commands to run.

Planning is separate from doing so that ``--dry-run`` prints exactly what a real run would
change, and a second run changes nothing (the config is never overwritten, the unit only if
its text differs, the user only if missing).
"""

from __future__ import annotations

import grp
import pwd
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

from tailctl.config import Config, dump

TEMPLATE_BIN = "/opt/tailctl/venv/bin/tailctl"
TEMPLATE_CONFIG = "/etc/tailctl/tailctl.yaml"
TEMPLATE_USER = "tailctl"
DEVICE_GROUPS = ("i2c", "spi", "gpio")


@dataclass(frozen=True)
class WriteFile:
    path: Path
    content: str
    mode: int = 0o644

    def describe(self) -> str:
        body = "".join(f"    {line}\n" for line in self.content.splitlines())
        return f"write {self.path} (mode {self.mode:o}, {len(self.content)} bytes):\n{body}"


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
    if config_path.exists():
        notes.append(f"kept the existing {config_path}")
    else:
        header = (
            "# tailctl configuration: every key with its default. `tailctl config check` this\n"
            "# file after editing; `tailctl config show --defaults` prints the defaults.\n"
        )
        actions.append(WriteFile(config_path, header + dump(Config()), 0o640))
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
