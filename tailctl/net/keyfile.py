"""The shared HMAC key: one file, read the same way by the daemon, `tailctl send --key`,
`tailctl status`, the Python client (`TailClient(key_file=…)`) and a C/C++ sender.

The key is the file's bytes with surrounding whitespace stripped, so ``openssl rand -hex 32 >
tailctl.key`` works as is; the C/C++ side must use the same bytes (the hex text itself, not its
decoded value). `write_key` makes such a file (`tailctl keygen`, `tailctl install-service`):
64 hex digits and a newline, mode 0600, never over an existing file.
"""

from __future__ import annotations

import os
import secrets
from pathlib import Path

from tailctl.config import Config, ConfigError

MIN_KEY_BYTES = 16
NEW_KEY_BYTES = 32  # 256 bits of randomness: 64 hex digits, the HMAC-SHA256 block's half


class KeyFileError(ValueError):
    """A key file that cannot be used; the message names the file."""


def new_key_text() -> str:
    """The text of a fresh key file."""
    return secrets.token_hex(NEW_KEY_BYTES) + "\n"


def read_key(path: str | Path) -> bytes:
    """The key in ``path``; KeyFileError if it cannot be read or is too short."""
    p = Path(path)
    try:
        key = p.read_bytes().strip()
    except OSError as exc:
        raise KeyFileError(f"cannot read {p}: {exc.strerror}") from exc
    if len(key) < MIN_KEY_BYTES:
        raise KeyFileError(f"{p} holds {len(key)} bytes, need at least {MIN_KEY_BYTES}")
    return key


def write_key(path: str | Path) -> Path:
    """A new key file at ``path`` (mode 0600, created exclusively: an existing file is an
    error, since overwriting it would lock out every sender that holds the old key)."""
    p = Path(path)
    try:
        fd = os.open(p, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC, 0o600)
    except FileExistsError:
        raise KeyFileError(f"{p} exists: remove it first to make a new key") from None
    except OSError as exc:
        raise KeyFileError(f"cannot create {p}: {exc.strerror}") from exc
    with os.fdopen(fd, "w") as fh:
        fh.write(new_key_text())
        fh.flush()
        os.fsync(fh.fileno())
    return p


def load_key(cfg: Config) -> bytes | None:
    """The configured key, None without ``net.key_file``; ConfigError if unusable."""
    if cfg.net.key_file is None:
        return None
    try:
        return read_key(cfg.resolve(cfg.net.key_file))
    except KeyFileError as exc:
        raise ConfigError("net.key_file", str(exc)) from None


def key_for(cfg: Config, key_file: str | None) -> bytes | None:
    """A client's key: ``--key FILE`` when given, else the config's ``net.key_file``
    (ConfigError naming the one that is unusable)."""
    if key_file is None:
        return load_key(cfg)
    try:
        return read_key(key_file)
    except KeyFileError as exc:
        raise ConfigError("--key", str(exc)) from None
