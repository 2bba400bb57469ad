"""A run config's mapping → its typed sections: type and choice checks, unknown-key hints, cross-key rules."""

from __future__ import annotations

import dataclasses
import difflib
import re
import typing
from collections.abc import Mapping, Sequence
from typing import Any

from ...config import ConfigError, check_value, construct
from ...errors import FacemorphError
from .schema import (
    _FLAT,
    _INTERNAL,
    CHOICES,
    RunConfig,
    _all_keys,
    _dataclass_of,
    _fields,
    _where,
)


def _unknown(dotted: str, names: Sequence[str], where: str) -> ConfigError:
    section, _, leaf = dotted.rpartition(".")
    close = difflib.get_close_matches(leaf, names, n=3, cutoff=0.6)
    close = [f"{section}.{c}" if section else c for c in close]
    if not close:  # perhaps a key of another section (fit.outside -> transfer.outside)
        everything = _all_keys()
        leaves: dict[str, list[str]] = {}
        for k in everything:
            leaves.setdefault(k.rpartition(".")[2], []).append(k)
        for c in difflib.get_close_matches(leaf, list(leaves), n=3, cutoff=0.75):
            close += [k for k in leaves[c] if k != dotted]
        close += [c for c in difflib.get_close_matches(dotted, everything, n=2, cutoff=0.75) if c not in close]
    hint = f"; did you mean {' or '.join(close[:3])}?" if close else f"; known keys here: {', '.join(names)}"
    return ConfigError(f"{where}: unknown key {dotted!r}{hint}")


def _choice(dotted: str, value: Any, where: str) -> None:
    if dotted not in CHOICES or value is None:
        return
    values = value if isinstance(value, (list, tuple)) else [value]
    for v in values:
        if v not in CHOICES[dotted]:
            close = difflib.get_close_matches(str(v), CHOICES[dotted], n=1)
            hint = f"; did you mean {close[0]!r}?" if close else ""
            raise ConfigError(f"{where}: {dotted} must be one of {', '.join(CHOICES[dotted])}, got {v!r}{hint}")


_EXP_FLOAT = re.compile(r"[-+]?(\d+\.?\d*|\.\d+)[eE][-+]?\d+")


def _exponent_floats(tp: Any, value: Any) -> Any:
    """PyYAML (YAML 1.1) reads ``1e-5`` (no dot) as a string: take such strings as numbers where a float is due."""
    def wants_float(t) -> bool:
        return t is float or float in typing.get_args(t)

    if isinstance(value, str) and wants_float(tp) and _EXP_FLOAT.fullmatch(value.strip()):
        return float(value)
    if isinstance(value, list) and typing.get_origin(tp) is tuple:
        args = typing.get_args(tp)
        if args and all(a is float or a is Ellipsis for a in args):
            return [float(v) if isinstance(v, str) and _EXP_FLOAT.fullmatch(v.strip()) else v for v in value]
    return value


def _build(cls: type, data: Any, prefix: str, sources: Mapping[str, str]):
    where = _where(sources, prefix)
    if data is None:
        data = {}
    if not isinstance(data, Mapping):
        raise ConfigError(f"{where}: {prefix or 'the config'} must be a mapping of keys, got {data!r}")
    hints = typing.get_type_hints(cls)
    own = [f.name for f in dataclasses.fields(cls) if f.init and f.name not in _INTERNAL]
    flat = _FLAT.get(cls)  # (the attribute holding the flat dataclass, its class), or None
    flat_attr, flat_cls = (None, None) if flat is None else flat
    flat_names = [f.name for f in dataclasses.fields(flat_cls)] if flat_cls else []
    kwargs: dict[str, Any] = {}
    flat_kwargs: dict[str, Any] = {}
    for key, value in data.items():
        key = str(key)
        dotted = f"{prefix}.{key}" if prefix else key
        kw = _where(sources, dotted)
        if key in own and key != flat_attr:
            tp = hints[key]
            target = kwargs
        elif key in flat_names:
            tp = typing.get_type_hints(flat_cls)[key]
            target = flat_kwargs
        else:
            raise _unknown(dotted, _fields(cls), kw)
        sub = _dataclass_of(tp)
        if sub is not None:
            optional = type(None) in typing.get_args(tp)
            target[key] = None if (value is None and optional) else _build(sub, value, dotted, sources)
            continue
        if typing.get_origin(tp) is dict:
            value = {} if value is None else value
            if not isinstance(value, Mapping) or not all(isinstance(v, str) for v in value.values()):
                raise ConfigError(f"{kw}: {dotted} must be a mapping of names to strings, got {value!r}")
            target[key] = {str(k): v for k, v in value.items()}
            continue
        value = _exponent_floats(tp, value)
        if tp is tuple:  # a bare ``tuple`` annotation (RegistrationOptions.icp_region): any list of names
            value = tuple(value) if isinstance(value, (list, tuple)) else (value,)
        try:
            checked = check_value(dotted, tp, value)
        except ConfigError as exc:
            raise ConfigError(f"{kw}: {exc}") from None
        _choice(dotted, checked, kw)
        target[key] = checked
    def at(key: str | None) -> str:  # the message prefix of a key's value (its file and line) or the section's
        if key is None:
            return f"{where}: {prefix or 'config'}: "
        return f"{_where(sources, f'{prefix}.{key}' if prefix else key)}: " + (f"{prefix}." if prefix else "")

    if flat is not None:
        kwargs[flat[0]] = construct(flat[1], flat_kwargs, at)
    return construct(cls, kwargs, at)


def _validate(cfg: RunConfig) -> None:
    """Cross-key rules (exactly-one groups, device syntax)."""

    def one_of(section: str, keys: tuple[str, ...], obj) -> None:
        given = [k for k in keys if getattr(obj, k) not in (None, "", ())]
        if len(given) == 1:
            return
        names = ", ".join(f"{section}.{k}" for k in keys)
        if not given:
            raise ConfigError(f"{cfg.where(section)}: {section} needs one of {names}; got none")
        got = ", ".join(f"{section}.{k} (from {cfg.where(f'{section}.{k}')})" for k in given)
        raise ConfigError(f"{section} needs exactly one of {names}; got {got}: set the others to null")

    one_of("model", ("builtin", "host", "folder"), cfg.model)
    if cfg.model.muscles and not cfg.model.host:
        raise ConfigError(f"{cfg.where('model.muscles')}: model.muscles go with model.host (a builtin or folder model "
                          "brings its own muscles)")
    if cfg.model.landmarks and cfg.model.builtin != "fsaverage":
        raise ConfigError(f"{cfg.where('model.landmarks')}: model.landmarks places the landmarks of the builtin fsaverage "
                          "model; a host or folder model brings its own (or give registration.model_landmarks)")
    one_of("scan", ("path", "dataset", "synthetic"), cfg.scan)
    if not re.fullmatch(r"[A-Za-z0-9_.-]+", cfg.name or "") or cfg.name in (".", ".."):
        raise ConfigError(f"{cfg.where('name')}: name must be letters, digits, '_', '.' or '-' (it names the run "
                          f"directory), got {cfg.name!r}")
    dev = cfg.device
    if dev != "auto":
        import torch

        try:
            torch.device(dev)
        except (RuntimeError, ValueError):
            raise ConfigError(f"{cfg.where('device')}: device must be cpu, cuda, cuda:N or auto, got {dev!r}") from None
    from ...threads import resolve

    try:
        resolve(cfg.threads)
    except FacemorphError as exc:
        raise ConfigError(f"{cfg.where('threads')}: {exc}") from None
