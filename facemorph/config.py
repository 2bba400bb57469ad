"""Typed, frozen options from ``key=value`` overrides (and mappings): unknown keys are errors with a
suggestion, values are parsed as YAML scalars/lists and checked against the dataclass field's type."""

from __future__ import annotations

import dataclasses
import difflib
import typing
from typing import Any, Mapping, Sequence, TypeVar

from .errors import FacemorphError

__all__ = ["ConfigError", "parse_overrides", "apply_overrides"]

T = TypeVar("T")


class ConfigError(FacemorphError, ValueError):
    """A bad option: unknown key, wrong type or malformed ``key=value``."""


def parse_overrides(items: Sequence[str]) -> dict[str, Any]:
    """``["a=1", "b.c=[1, 2]"]`` → ``{"a": 1, "b.c": [1, 2]}`` (values parsed as YAML)."""
    import yaml

    out: dict[str, Any] = {}
    for item in items:
        key, sep, val = item.partition("=")
        if not sep or not key.strip():
            raise ConfigError(f"override {item!r} is not of the form key=value")
        try:
            out[key.strip()] = yaml.safe_load(val) if val.strip() else None
        except yaml.YAMLError as exc:
            raise ConfigError(f"override {item!r}: value is not valid YAML ({exc.problem})") from None
    return out


def _check(name: str, tp: Any, value: Any) -> Any:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if tp is Any:
        return value
    if origin is typing.Union or (origin is not None and str(origin) == "<class 'types.UnionType'>"):
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _check(name, a, value)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(errors[0] if errors else f"{name}: bad value {value!r}")
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            value = [value] if args and len(args) == 2 and args[1] is Ellipsis else value
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{name} must be a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_check(name, args[0], v) for v in value)
        if len(value) != len(args):
            raise ConfigError(f"{name} must have {len(args)} entries, got {len(value)}")
        return tuple(_check(name, a, v) for a, v in zip(args, value))
    if tp is float:
        if isinstance(value, str):
            # YAML 1.1 (PyYAML) reads "1e-5" (no dot) as a string: accept what Python reads as a number.
            try:
                value = float(value)
            except ValueError:
                pass
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{name} must be a number, got {value!r}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{name} must be an integer, got {value!r}")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{name} must be true or false, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{name} must be a string, got {value!r}")
        return value
    return value


def apply_overrides(options: T, overrides: Mapping[str, Any], what: str = "option") -> T:
    """A copy of the frozen dataclass ``options`` with ``overrides`` applied, each checked against its type.

    Raises:
        ConfigError: an unknown key (with the closest known ones suggested) or a value of the wrong type.
    """
    hints = typing.get_type_hints(type(options))
    names = [f.name for f in dataclasses.fields(options)]
    changes = {}
    for key, value in overrides.items():
        if key not in names:
            close = difflib.get_close_matches(key, names, n=3)
            hint = f"; did you mean {' or '.join(close)}?" if close else f"; known: {', '.join(names)}"
            raise ConfigError(f"unknown {what} {key!r}{hint}")
        changes[key] = _check(key, hints[key], value)
    try:
        return dataclasses.replace(options, **changes)
    except (TypeError, ValueError) as exc:
        raise ConfigError(str(exc)) from None
