"""The shared HMAC key: the bytes of ``net.key_file``, surrounding whitespace stripped.

Whitespace is stripped so that ``openssl rand -hex 32 > tailctl.key`` works as is; the C/C++
side must use the same bytes (the hex text itself, not its decoded value).
"""

from __future__ import annotations

from tailctl.config import Config, ConfigError

MIN_KEY_BYTES = 16


def load_key(cfg: Config) -> bytes | None:
    """The configured key, None without ``net.key_file``; ConfigError if unusable."""
    if cfg.net.key_file is None:
        return None
    path = cfg.resolve(cfg.net.key_file)
    try:
        key = path.read_bytes().strip()
    except OSError as exc:
        raise ConfigError("net.key_file", f"cannot read {path}: {exc.strerror}") from exc
    if len(key) < MIN_KEY_BYTES:
        raise ConfigError(
            "net.key_file", f"{path} holds {len(key)} bytes, need at least {MIN_KEY_BYTES}"
        )
    return key
