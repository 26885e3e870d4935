"""Frozen dataclasses built from plain data (parsed YAML), with errors that name the key path.

Generic on purpose: `tailctl.config` declares the sections, this walks them. Field metadata
carries the bounds (``span``) and allowed values (``choice``); unknown keys, wrong types and
out-of-range values raise `ConfigError` with the path (``valves.map[3].inflate``).
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from dataclasses import field
from typing import Any, TypeVar

T = TypeVar("T")


class ConfigError(ValueError):
    """A configuration value that cannot be used; the message starts with its key path."""

    def __init__(self, path: str, message: str) -> None:
        super().__init__(f"{path}: {message}" if path else message)
        self.path = path


def span(lo: float, hi: float, unit: str = "", **kw: Any) -> Any:
    """A field bounded to [lo, hi]; ``unit`` words the error (``pin 17 out of range 0..15``)."""
    return field(metadata={"span": (lo, hi), "unit": unit}, **kw)


def choice(*values: Any, default: Any) -> Any:
    return field(default=default, metadata={"choices": values})


def describe(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", str(tp))


def _convert(tp: Any, value: Any, path: str) -> Any:
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if value is None:
            return None
        return _convert(args[0], value, path)
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise ConfigError(path, f"expected a list, got {describe(value)}")
        (item_tp, _ellipsis) = typing.get_args(tp)
        return tuple(_convert(item_tp, v, f"{path}[{i}]") for i, v in enumerate(value))
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(path, f"expected a mapping, got {describe(value)}")
        return build(tp, value, path)
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(path, f"expected true or false, got {describe(value)}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(path, f"expected an integer, got {describe(value)}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(path, f"expected a number, got {describe(value)}")
        if not math.isfinite(value):
            raise ConfigError(path, f"expected a finite number, got {describe(value)}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(path, f"expected a string, got {describe(value)}")
        return value
    raise ConfigError(path, f"unsupported type {_type_name(tp)}")  # pragma: no cover


def _check_field(f: dataclasses.Field[Any], value: Any, path: str) -> None:
    if "span" in f.metadata and value is not None:
        lo, hi = f.metadata["span"]
        if not lo <= value <= hi:
            unit = f.metadata.get("unit") or "value"
            shown = f"{value:#04x}" if unit == "address" else f"{value:g}"
            bounds = f"{lo:#04x}..{hi:#04x}" if unit == "address" else f"{lo:g}..{hi:g}"
            raise ConfigError(path, f"{unit} {shown} out of range {bounds}")
    if "choices" in f.metadata and value not in f.metadata["choices"]:
        allowed = ", ".join(str(c) for c in f.metadata["choices"])
        raise ConfigError(path, f"{describe(value)} is not one of: {allowed}")


def build(cls: type[T], data: dict[str, Any], path: str) -> T:
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if not f.metadata.get("internal")}  # type: ignore[arg-type]
    for key in data:
        if key not in fields:
            where = f"{path}.{key}" if path else str(key)
            valid = ", ".join(fields)
            raise ConfigError(where, f"unknown key (valid keys here: {valid})")
    kwargs: dict[str, Any] = {}
    for name, f in fields.items():
        if name not in data:
            continue
        where = f"{path}.{name}" if path else name
        value = _convert(hints[name], data[name], where)
        _check_field(f, value, where)
        kwargs[name] = value
    return cls(**kwargs)
