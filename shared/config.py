"""Configuration: settings dataclasses filled from a TOML file, then from the command line.

A TOML file has one table per command (``[encoder]``, ``[decoder]``, ``[studio]``, ``[demo]``)
whose keys are the fields of that command's settings dataclass; every key can also be given on
the command line, which wins.
"""

from __future__ import annotations

import dataclasses
import tomllib
import types
import typing
from pathlib import Path
from typing import Any, TypeVar

from shared.errors import ConfigError

T = TypeVar("T")


def load_toml(path: str | Path | None) -> dict[str, Any]:
    if path is None:
        return {}
    path = Path(path)
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{path}: config file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: cannot read config file ({exc})") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML ({exc})") from None


def _coerce(name: str, hint, value, source: str):
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if origin in (types.UnionType, typing.Union):
        if value is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        return _coerce(name, inner[0], value, source)
    if origin is list:
        if not isinstance(value, list):
            value = [value]
        return [_coerce(name, args[0] if args else str, v, source) for v in value]
    if hint is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "false", "1", "0", "yes", "no"):
            return value.lower() in ("true", "1", "yes")
        raise ConfigError(f"{source}: {name} must be true or false, got {value!r}")
    if hint in (int, float):
        if isinstance(value, bool):
            raise ConfigError(f"{source}: {name} must be a number, got {value!r}")
        try:
            out = hint(value)
        except (TypeError, ValueError):
            raise ConfigError(f"{source}: {name} must be {'an integer' if hint is int else 'a number'}"
                              f", got {value!r}") from None
        if hint is int and isinstance(value, float) and not value.is_integer():
            raise ConfigError(f"{source}: {name} must be an integer, got {value!r}")
        return out
    if hint is str:
        if not isinstance(value, (str, int, float)):
            raise ConfigError(f"{source}: {name} must be a string, got {value!r}")
        return str(value)
    return value


def build(cls: type[T], table: dict[str, Any], overrides: dict[str, Any], *,
          source: str = "config") -> T:
    """An instance of the settings dataclass ``cls``: defaults, then ``table`` (from TOML),
    then the non-None ``overrides`` (command line). Unknown keys are errors."""
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(table) - names)
    if unknown:
        raise ConfigError(f"{source}: unknown option(s) {unknown} (known: {sorted(names)})")
    values: dict[str, Any] = {}
    for k, v in table.items():
        values[k] = _coerce(k, hints[k], v, source)
    for k, v in overrides.items():
        if v is not None and k in names:
            values[k] = _coerce(k, hints[k], v, "command line")
    try:
        return cls(**values)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
