"""A run config's layers: YAML files with their includes, path resolution, ``key=value`` overrides, and
where each key came from (file and line)."""

from __future__ import annotations

import copy
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from ...config import ConfigError, load_yaml, parse_overrides
from ...errors import FileFormatError
from .schema import LANDMARK_WORDS, PATH_KEYS


def flatten(d: Mapping, prefix: str = "", *, stop: Sequence[str] = (), sections: bool = False) -> dict[str, Any]:
    """A nested mapping as ``{dotted key: value}``: its leaves (an empty mapping, or one whose dotted key is in
    ``stop``, is a leaf); ``sections=True`` keeps every mapping's own key too, before its leaves."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, Mapping) and v and key not in stop:
            if sections:
                out[key] = v
            out.update(flatten(v, key + ".", stop=stop, sections=sections))
        else:
            out[key] = v
    return out


def _key_lines(d: Mapping, prefix: str = "") -> dict[str, int]:
    """Dotted key → line of a layer read by :func:`facemorph.config.load_yaml` (mappings that know their lines)."""
    out = {}
    lines = getattr(d, "lines", None) or {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if k in lines:
            out[key] = lines[k]
        if isinstance(v, Mapping):
            out.update(_key_lines(v, key + "."))
    return out


def _record(sources: dict[str, str], layer: Mapping, where: str) -> None:
    """Note where each key of ``layer`` came from (``file:line`` where the layer knows its lines): leaves
    always, sections only where not yet known."""
    lines = _key_lines(layer)
    for k, v in flatten(layer, sections=True).items():
        w = f"{where}:{lines[k]}" if k in lines else where
        if isinstance(v, Mapping):
            sources.setdefault(k, w)
        else:
            sources[k] = w


def _merge(base: dict, top: Mapping) -> dict:
    """``top`` over ``base``, recursively for mappings (lists and scalars are replaced)."""
    out = dict(base)
    for k, v in top.items():
        if isinstance(v, Mapping) and isinstance(out.get(k), Mapping):
            out[k] = _merge(dict(out[k]), v)
        else:
            out[k] = v
    return out


def expand_path(p: str, base: Path | None) -> str:
    """``p`` with ``~`` and environment variables expanded, made absolute against ``base`` (default: the
    working directory) and normalised: how every input path of a config file is read."""
    q = Path(os.path.expandvars(os.path.expanduser(p)))
    if not q.is_absolute():
        q = (base or Path.cwd()) / q
    return str(Path(os.path.normpath(q)))


def expand_path_value(v: Any, base: Path | None) -> Any:
    """A path value resolved against ``base``: a string, each string of a list, or each string value of a
    mapping; anything else unchanged (left for the type check)."""
    if isinstance(v, str):
        return expand_path(v, base)
    if isinstance(v, list):
        return [expand_path(x, base) if isinstance(x, str) else x for x in v]
    if isinstance(v, Mapping):
        return {k: expand_path(x, base) if isinstance(x, str) else x for k, x in v.items()}
    return v


def _resolve_paths(d: dict, base: Path | None) -> dict:
    """Resolve the input path keys of one layer (a file's content or the overrides) against ``base``;
    ``output.dir`` against the working directory. Values of the wrong type are left for the type check."""
    out = copy.deepcopy(d)
    for key in PATH_KEYS:
        sec, _, leaf = key.partition(".")
        node = out.get(sec)
        if not isinstance(node, dict):
            continue
        if leaf.endswith(".*"):
            inner = node.get(leaf[:-2])
            if isinstance(inner, dict):
                node[leaf[:-2]] = expand_path_value(inner, base)
            continue
        v = node.get(leaf)
        if key == "registration.model_landmarks" and v in LANDMARK_WORDS:
            continue
        if isinstance(v, (str, list)):
            node[leaf] = expand_path_value(v, base)
    output = out.get("output")
    if isinstance(output, dict) and isinstance(output.get("dir"), str):
        output["dir"] = expand_path(output["dir"], None)
    return out


def _read_yaml(path: Path) -> dict:
    data = load_yaml(path, "config")
    if data is None:
        return {}
    if not isinstance(data, dict):  # load_yaml's mappings are dicts (_Lined)
        raise FileFormatError(path, None, f"a config must be a mapping of keys at the top level, got {type(data).__name__}")
    return data


def _load_layers(path: Path, stack: tuple[Path, ...], sources: dict[str, str]) -> dict:
    path = Path(os.path.normpath(path.absolute()))
    if path in stack:
        chain = " -> ".join(str(p) for p in stack + (path,))
        raise ConfigError(f"{stack[-1]}: include cycle: {chain}")
    return merge_includes(_read_yaml(path), path.parent, str(path), sources, stack=stack + (path,))


def merge_includes(data: dict, base: Path | None, source: str, sources: dict[str, str], *,
                   where: str | None = None, key: str = "include", stack: tuple[Path, ...] = ()) -> dict:
    """One layer of a run config (a file's content, or an inline mapping such as a batch's ``run:``) merged
    over the files its ``include`` names (each read with its own includes; this layer's keys win), its input
    paths resolved against ``base``; ``sources`` learns where each key came from (``source``, with lines where
    ``data`` knows them). Errors name ``where`` (default ``source``) and ``key`` (the include key's name there).

    Raises:
        ConfigError: a bad or missing include, an include cycle (through ``stack``); FileFormatError.
    """
    where = source if where is None else where
    data = copy.copy(data)  # a shallow copy keeps a YAML mapping's lines
    inc = data.pop("include", None)
    includes = [] if inc is None else ([inc] if isinstance(inc, str) else inc)
    if not isinstance(includes, list) or not all(isinstance(i, str) for i in includes):
        raise ConfigError(f"{where}: {key} must be a file name or a list of file names, got {inc!r}")
    merged: dict = {}
    for i in includes:
        ipath = Path(expand_path(i, base))
        if not ipath.exists():
            raise ConfigError(f"{where}: {key}: no such file {ipath}")
        merged = _merge(merged, _load_layers(ipath, stack, sources))
    data = _resolve_paths(data, base)
    _record(sources, data, source)
    return _merge(merged, data)


def _set_dotted(d: dict, key: str, value: Any) -> dict:
    parts = key.split(".")
    if not all(parts):
        raise ConfigError(f"command line: bad key {key!r}")
    if parts[0] == "include":
        raise ConfigError("command line: include cannot be overridden; name the file in the config")
    out = dict(d)
    node = out
    for i, p in enumerate(parts[:-1]):
        nxt = node.get(p)
        if nxt is None:
            nxt = {}
        elif not isinstance(nxt, Mapping):
            raise ConfigError(f"command line: cannot set {key!r}: {'.'.join(parts[: i + 1])} is {nxt!r}, not a section")
        node[p] = dict(nxt)
        node = node[p]
    node[parts[-1]] = value
    return out


def _apply_overrides(data: dict, overrides: Mapping[str, Any] | Sequence[str], sources: dict[str, str]) -> dict:
    ov = parse_overrides(list(overrides)) if not isinstance(overrides, Mapping) else dict(overrides)
    layer: dict = {}
    for key, value in ov.items():
        layer = _set_dotted(layer, key, value)
    layer = _resolve_paths(layer, None)
    _record(sources, layer, "command line")
    out = data
    for key in ov:
        parts = key.split(".")
        node = layer
        for p in parts:
            node = node[p]
        out = _set_dotted(out, key, node)
    return out
