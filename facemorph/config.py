"""Typed, frozen options from ``key=value`` overrides (and mappings): unknown keys are errors with a
suggestion, values are parsed as YAML scalars/lists and checked against the dataclass field's type."""

from __future__ import annotations

import dataclasses
import difflib
import math
import os
import typing
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

from .errors import ConfigError, FileFormatError  # ConfigError re-exported: it lived here

__all__ = ["ConfigError", "parse_overrides", "apply_overrides", "check_value", "construct", "load_yaml", "MAX_YAML_NODES"]

if TYPE_CHECKING:
    from _typeshed import DataclassInstance

T = TypeVar("T", bound="DataclassInstance")  # apply_overrides' options: a dataclass instance


# ------------------------------------------------------------------------------------------------ YAML files
#: The most values a YAML file may expand to through its aliases (an "alias bomb" past this is refused).
MAX_YAML_NODES = 100_000


class _Lined(dict):
    """A YAML mapping that remembers its line and its keys' lines (1-based)."""

    line: int | None = None
    lines: dict

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.lines = dict(getattr(args[0], "lines", {})) if args else {}
        self.line = getattr(args[0], "line", None) if args else None


def _yaml_loader():
    import yaml

    class LineLoader(yaml.SafeLoader):
        """PyYAML's safe loader: mappings remember their lines (:class:`_Lined`), a key given twice in one
        mapping is an error (not "the last wins")."""

    def construct_map(loader, node):
        data = _Lined()
        data.line = node.start_mark.line + 1
        yield data
        seen: dict = {}
        for key_node, _ in node.value:
            if key_node.tag == "tag:yaml.org,2002:merge":
                continue
            key = loader.construct_object(key_node, deep=True)
            try:
                hash(key)
            except TypeError:
                raise _YamlProblem(key_node.start_mark.line + 1, "a mapping key must be a scalar") from None
            if key in seen:
                raise _YamlProblem(key_node.start_mark.line + 1, f"duplicate key {key!r} (first given on line "
                                                                 f"{seen[key]}): say it once")
            seen[key] = key_node.start_mark.line + 1
        loader.flatten_mapping(node)  # merged (<<) keys first, then the mapping's own, which win
        for key_node, value_node in node.value:
            key = loader.construct_object(key_node, deep=True)
            data[key] = loader.construct_object(value_node, deep=True)
            data.lines[key] = key_node.start_mark.line + 1

    LineLoader.add_constructor("tag:yaml.org,2002:map", construct_map)
    return LineLoader


class _YamlProblem(Exception):
    def __init__(self, line: int | None, reason: str) -> None:
        super().__init__(reason)
        self.line, self.reason = line, reason


def _expanded_size(node, limit: int) -> int:
    """How many values ``node`` stands for with every alias expanded (stops counting past ``limit``)."""
    import yaml

    memo: dict[int, int] = {}
    busy: set[int] = set()

    def size(n) -> int:
        k = id(n)
        if k in memo:
            return memo[k]
        if k in busy:
            raise _YamlProblem(n.start_mark.line + 1, "a recursive alias (a value that contains itself)")
        busy.add(k)
        total = 1
        if isinstance(n, yaml.SequenceNode):
            for c in n.value:
                total += size(c)
                if total > limit:
                    break
        elif isinstance(n, yaml.MappingNode):
            for a, b in n.value:
                total += size(a) + size(b)
                if total > limit:
                    break
        busy.discard(k)
        memo[k] = total
        return total

    return size(node)


def load_yaml(path: str | os.PathLike, what: str = "config") -> Any:
    """Read one YAML file safely: plain data (mappings as :class:`_Lined`, with their keys' lines).

    Raises:
        FileNotFoundError: no such file.
        FileFormatError (file and line): not UTF-8 text (a binary file), malformed YAML, a key given twice in a
            mapping, aliases that expand to more than :data:`MAX_YAML_NODES` values, a recursive alias.
    """
    import yaml

    p = Path(path)
    try:
        raw = p.read_bytes()
    except FileNotFoundError:
        raise FileNotFoundError(2, f"no such {what} file", str(p)) from None
    except IsADirectoryError:
        raise FileFormatError(p, None, f"is a directory, not a {what} file") from None
    if b"\0" in raw:
        raise FileFormatError(p, None, f"a binary file (it holds NUL bytes), not a YAML {what}")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = raw[: exc.start].count(b"\n") + 1
        raise FileFormatError(p, line, f"not UTF-8 text (byte 0x{raw[exc.start]:02x}): a binary file, not a YAML "
                                       f"{what}") from None
    loader = _yaml_loader()(text)
    try:
        node = loader.get_single_node()
        if node is None:
            return None
        if _expanded_size(node, MAX_YAML_NODES) > MAX_YAML_NODES:
            raise _YamlProblem(None, f"its aliases expand to more than {MAX_YAML_NODES} values (an alias bomb?)")
        return loader.construct_document(node)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        raise FileFormatError(p, mark.line + 1 if mark is not None else None,
                              f"not valid YAML: {getattr(exc, 'problem', None) or exc}") from None
    except _YamlProblem as exc:
        raise FileFormatError(p, exc.line, exc.reason) from None
    except RecursionError:
        raise FileFormatError(p, None, "nested too deeply") from None
    finally:
        loader.dispose()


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


def check_value(name: str, tp: Any, value: Any) -> Any:
    """``value`` checked against the type ``tp`` of option ``name`` (unions and Optional, tuples, finite
    floats, ints, bools, strings; other types pass) and converted where that is lossless (an int or a numeric
    string for a float, a list for a tuple); a :class:`ConfigError` naming the option otherwise. The run
    config's schema shares it."""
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
                return check_value(name, a, value)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(errors[0] if errors else f"{name}: bad value {value!r}")
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            value = [value] if args and len(args) == 2 and args[1] is Ellipsis else value
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{name} must be a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(check_value(name, args[0], v) for v in value)
        if len(value) != len(args):
            raise ConfigError(f"{name} must have {len(args)} entries, got {len(value)}")
        return tuple(check_value(name, a, v) for a, v in zip(args, value))
    if tp is float:
        if isinstance(value, str):
            # YAML 1.1 (PyYAML) reads "1e-5" (no dot) as a string: accept what Python reads as a number.
            try:
                value = float(value)
            except ValueError:
                pass
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{name} must be a number, got {value!r}")
        try:
            value = float(value)
        except OverflowError:  # an integer past float's range
            value = math.inf
        if not math.isfinite(value):  # NaN or ±inf (YAML .nan, .inf, 1e400) is never a setting
            raise ConfigError(f"{name} must be a finite number, got {value!r}")
        return value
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


def apply_overrides(options: T, overrides: Mapping[str, Any], what: str = "option", where: str | None = None) -> T:
    """A copy of the frozen dataclass ``options`` with ``overrides`` applied, each checked against its type.

    ``where`` (e.g. ``"command line"``) prefixes every message.

    Raises:
        ConfigError: an unknown key (with the closest known ones suggested) or a value of the wrong type or
            range (naming the key).
    """
    hints = typing.get_type_hints(type(options))
    names = [f.name for f in dataclasses.fields(options)]
    pre = f"{where}: " if where else ""
    changes = {}
    for key, value in overrides.items():
        if key not in names:
            close = difflib.get_close_matches(key, names, n=3)
            hint = f"; did you mean {' or '.join(close)}?" if close else f"; known: {', '.join(names)}"
            raise ConfigError(f"{pre}unknown {what} {key!r}{hint}")
        try:
            changes[key] = check_value(key, hints[key], value)
        except ConfigError as exc:
            raise ConfigError(f"{pre}{exc}") from None
    return construct(lambda **kw: dataclasses.replace(options, **kw), changes, lambda key: pre)


def construct(make, kwargs: Mapping[str, Any], where) -> Any:
    """``make(**kwargs)`` (a dataclass whose ``__post_init__`` checks its values), its ValueError/TypeError a
    :class:`ConfigError` naming where the key at fault was set: ``where(key)`` is the message's prefix (a file
    and line, or ``command line``, and the section), ``where(None)`` the one for a rule over several keys."""
    try:
        return make(**kwargs)
    except (TypeError, ValueError) as exc:
        for k, v in kwargs.items():  # the key that fails on its own, with every other key as it was
            try:
                make(**{k: v})
            except (TypeError, ValueError) as one:
                raise ConfigError(f"{where(k)}{one}") from None
        raise ConfigError(f"{where(None)}{exc}") from None
