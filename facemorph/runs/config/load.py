"""Loading, copying and writing run configs: :func:`load_config`, :func:`config_from_dict`, the resolved dict
and YAML, and the config's input files."""

from __future__ import annotations

import dataclasses
import os
import typing
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from ...config import ConfigError, check_value
from .build import _build, _choice, _unknown, _validate
from .layers import _apply_overrides, _load_layers, _record, _resolve_paths
from .schema import (
    _INTERNAL,
    _SECTIONS,
    LANDMARK_WORDS,
    RegistrationConfig,
    RunConfig,
    _where,
)


def config_from_dict(
    data: Mapping[str, Any],
    overrides: Mapping[str, Any] | Sequence[str] = (),
    *,
    base: str | os.PathLike | None = None,
    name: str | None = None,
    source: str | None = None,
    sources: Mapping[str, str] | None = None,
) -> RunConfig:
    """A :class:`RunConfig` from a mapping (as a YAML file would hold, without ``include``).

    Args:
        data: the config; relative input paths resolve against ``base`` (default: the working directory).
        overrides: ``["fit.volume_local=10", ...]`` or ``{"fit.volume_local": 10}``.
        name: the default run name when ``data`` has none.

    Raises:
        ConfigError: unknown keys, wrong types, conflicting keys.
    """
    srcs = dict(sources or {})
    data = dict(data)
    if "include" in data:
        raise ConfigError(f"{source or 'config'}: include works in files only (use load_config)")
    if sources is None:
        data = _resolve_paths(data, Path(base) if base else None)
        _record(srcs, data, source or "config")
    data = _apply_overrides(data, overrides, srcs)
    known = [f.name for f in dataclasses.fields(RunConfig) if f.init and f.name not in _INTERNAL]
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        key = str(key)
        if key in _SECTIONS:
            kwargs[key] = _build(_SECTIONS[key], value, key, srcs)
        elif key in known:
            tp = typing.get_type_hints(RunConfig)[key]
            try:
                kwargs[key] = check_value(key, tp, value)
            except ConfigError as exc:
                raise ConfigError(f"{_where(srcs, key)}: {exc}") from None
            _choice(key, kwargs[key], _where(srcs, key))
        else:
            raise _unknown(key, known, _where(srcs, key))
    if kwargs.get("name") is None:
        kwargs["name"] = name or "run"
    cfg = RunConfig(**kwargs, source=source, sources=srcs)
    _validate(cfg)
    return cfg


def load_config(path: str | os.PathLike, overrides: Mapping[str, Any] | Sequence[str] = ()) -> RunConfig:
    """Read a YAML run config (with its includes), apply ``key=value`` overrides, check it.

    Raises:
        FileNotFoundError: no such config file.
        FileFormatError: malformed YAML (file and line).
        ConfigError: unknown keys, wrong types, conflicts, include problems (each naming key and file).
    """
    p = Path(path)
    sources: dict[str, str] = {}
    data = _load_layers(p, (), sources)
    return config_from_dict(data, overrides, name=p.stem, source=str(p.absolute()), sources=sources)


def with_overrides(cfg: RunConfig, overrides: Mapping[str, Any] | Sequence[str]) -> RunConfig:
    """A copy of ``cfg`` with ``key=value`` overrides applied (and checked)."""
    if not overrides:
        return cfg
    return config_from_dict(config_to_dict(cfg), overrides, source=cfg.source, sources=dict(cfg.sources))


def _plain(v: Any) -> Any:
    if dataclasses.is_dataclass(v):
        return {f.name: _plain(getattr(v, f.name)) for f in dataclasses.fields(v)}
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    if isinstance(v, Mapping):
        return {str(k): _plain(x) for k, x in v.items()}
    return v


def config_to_dict(cfg: RunConfig) -> dict:
    """The resolved config as plain YAML-ready data (every key, defaults included; registration flattened)."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(cfg):
        if f.name in _INTERNAL:
            continue
        v = getattr(cfg, f.name)
        if isinstance(v, RegistrationConfig):
            d = _plain(v)
            opts = d.pop("options")
            d.update(opts)
            out[f.name] = d
        else:
            out[f.name] = _plain(v)
    return out


def dump_config(cfg: RunConfig) -> str:
    """The resolved config as YAML text (loads back to an equal :class:`RunConfig`)."""
    import yaml

    head = f"# facemorph resolved run config (from {cfg.source or 'a mapping'}); every default is explicit\n"
    return head + yaml.safe_dump(config_to_dict(cfg), sort_keys=False, default_flow_style=None, width=100)


def input_paths(cfg: RunConfig) -> list[tuple[str, str]]:
    """``[(dotted key, path)]`` of every input file the config names."""
    out = []
    m, s, r = cfg.model, cfg.scan, cfg.registration
    for key, v in (("model.host", m.host), ("model.folder", m.folder), ("model.landmarks", m.landmarks),
                   ("scan.path", s.path), ("scan.landmarks", s.landmarks),
                   ("registration.transform", r.transform), ("registration.map", r.map)):
        if v:
            out.append((key, v))
    out += [("model.muscles", p) for p in m.muscles]
    out += [(f"scan.muscle_data.{k}", v) for k, v in s.muscle_data.items()]
    if r.model_landmarks not in LANDMARK_WORDS:
        out.append(("registration.model_landmarks", r.model_landmarks))
    return out


def check_inputs(cfg: RunConfig) -> None:
    """Raise one :class:`ConfigError` listing every missing input file (with its key and config file)."""
    missing = []
    for key, p in input_paths(cfg):
        path = Path(p)
        if key in ("model.folder",) and not path.is_dir():
            missing.append(f"{key}: no such folder {p} (set in {cfg.where(key)})")
        elif not path.exists():
            missing.append(f"{key}: no such file {p} (set in {cfg.where(key)})")
        elif key == "model.muscles" and path.is_dir() and not any(path.glob("*.exf")):
            missing.append(f"{key}: folder {p} holds no .exf files (set in {cfg.where(key)})")
    if missing:
        raise ConfigError("missing input: " + "; ".join(missing))
