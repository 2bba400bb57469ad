"""The batch config: its schema (:class:`BatchConfig`), reading it with overrides, and its run config."""

from __future__ import annotations

import dataclasses
import difflib
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..config import ConfigError, apply_overrides, load_yaml, parse_overrides
from ..errors import FileFormatError
from ..runs.config import expand_path

#: Run-config keys a manifest may not set (the batch sets them per subject).
RESERVED = ("scan.path", "scan.landmarks", "scan.dataset", "scan.synthetic", "output.dir", "output.overwrite",
            "name", "include")
#: What the batch's run config gets in place of a scan (each subject sets its own).
_PLACEHOLDER_SCAN = {"scan.dataset": None, "scan.synthetic": None, "scan.path": "<each subject's scan>",
                     "scan.landmarks": None}
FREE_MAPPINGS = ("scan.muscle_data",)  # run-config keys whose value is a mapping of any names
_KEYS = ("subjects", "run", "executor", "workers", "threads", "scheduler", "output", "batched", "population")
_EXECUTORS = ("local", "dask")


@dataclass(frozen=True)
class BatchConfig:
    """A batch, typed and frozen (:func:`load_batch_config`); paths are absolute.

    ``run`` is a run-config file or an inline mapping of run-config sections; ``run_overrides`` are the
    ``run.*`` command-line overrides (dotted run keys). ``where`` maps each key to ``"file:line"`` or
    ``"command line"``, for messages.
    """

    subjects: str | None = None
    run: str | dict | None = None
    executor: str = "local"
    workers: int = 2
    threads: int = 1
    scheduler: str | None = None
    output: str | None = None
    batched: int = 0
    population: bool | dict = True
    run_overrides: dict = field(default_factory=dict)
    source: str | None = field(default=None, compare=False)
    where: dict = field(default_factory=dict, compare=False, repr=False)

    def __post_init__(self) -> None:
        if self.executor not in _EXECUTORS:
            close = difflib.get_close_matches(str(self.executor), _EXECUTORS, n=1)
            raise ConfigError(f"executor must be one of {', '.join(_EXECUTORS)}, got {self.executor!r}"
                             + (f"; did you mean {close[0]!r}?" if close else ""))
        if self.workers < 1:
            raise ConfigError(f"workers must be >= 1, got {self.workers}")
        if self.threads < 1:
            raise ConfigError(f"threads must be >= 1, got {self.threads}")
        if self.batched < 0:
            raise ConfigError(f"batched must be >= 0, got {self.batched}")

    def at(self, key: str) -> str:
        """Where ``key`` was set: ``"file:line"``, ``"command line"``, or the config file."""
        return self.where.get(key) or self.source or "batch config"


def reserved_by(key: str) -> str | None:
    """The :data:`RESERVED` key that the dotted run key ``key`` is or lies below, else None."""
    for r in RESERVED:
        if key == r or key.startswith(r + "."):
            return r
    return None


def unknown_key(key: str, known: Sequence[str], where: str, what: str = "key") -> ConfigError:
    """The error for an unknown ``key`` at ``where``, with the closest known keys (or all of them)."""
    close = difflib.get_close_matches(key, known, n=3, cutoff=0.6)
    hint = f"; did you mean {' or '.join(close)}?" if close else f"; known keys: {', '.join(known)}"
    return ConfigError(f"{where}: unknown {what} {key!r}{hint}")


def _checked_value(key: str, value: Any, at: str, base: Path | None) -> Any:
    """A batch key's value checked and, for the path keys, made absolute (``base``: the config's folder)."""
    if key not in _KEYS:
        raise unknown_key(key, _KEYS, at)
    if key in ("subjects", "output") and value is not None and not isinstance(value, str):
        raise ConfigError(f"{at}: {key} must be a path, got {value!r}")
    if key == "run":
        if isinstance(value, str):
            return expand_path(value, base)
        if isinstance(value, Mapping):
            return value if isinstance(value, dict) else dict(value)
        raise ConfigError(f"{at}: run must be a run-config file or a mapping of run-config sections, got "
                          f"{value!r}")
    if key == "subjects" and value is not None:
        return expand_path(value, base)
    if key == "output" and value is not None:
        return expand_path(value, None)
    if key == "population" and not isinstance(value, (bool, Mapping)):
        raise ConfigError(f"{at}: population must be true, false or a mapping of facemorph.population.summarize "
                          f"options (modes, figure, ...), got {value!r}")
    if key == "scheduler" and value is not None and not isinstance(value, str):
        raise ConfigError(f"{at}: scheduler must be an address such as tcp://HOST:PORT, got {value!r}")
    return value


def _set_key(c: BatchConfig, key: str, value: Any, at: str, base: Path | None, where: dict[str, str]) -> BatchConfig:
    value = _checked_value(key, value, at, base)
    try:
        out = apply_overrides(c, {key: value}, what="batch key") if key != "run" else dataclasses.replace(c, run=value)
    except (ConfigError, TypeError, ValueError) as exc:
        raise ConfigError(f"{at}: {exc}") from None
    where[key] = at
    return out


def load_batch_config(path: str | os.PathLike, overrides: Sequence[str] | Mapping[str, Any] = ()) -> BatchConfig:
    """Read a batch config (YAML) and apply ``key=value`` overrides (batch keys and ``run.<dotted key>``).

    Raises:
        FileNotFoundError: no such config file.
        FileFormatError: malformed YAML (file and line).
        ConfigError: unknown keys, wrong types or values (each naming file and line, or "command line").
    """
    p = Path(path).absolute()
    data = load_yaml(p, "batch config")
    if data is None:
        data = {}
    if not isinstance(data, Mapping):
        raise FileFormatError(p, getattr(data, "line", None) or 1,
                              f"a batch config must be a mapping of keys, got {type(data).__name__}")
    lines = getattr(data, "lines", {})
    cfg = BatchConfig(source=str(p))
    where: dict[str, str] = {}
    for key, value in data.items():
        cfg = _set_key(cfg, str(key), value, f"{p}:{lines.get(key, '?')}", p.parent, where)
    ov = parse_overrides(list(overrides)) if not isinstance(overrides, Mapping) else dict(overrides)
    run_ov: dict[str, Any] = {}
    for key, value in ov.items():
        if key.startswith("run."):
            if not key[4:] or not all(key[4:].split(".")):
                raise ConfigError(f"command line: bad run key {key!r}")
            run_ov[key[4:]] = value
        else:
            cfg = _set_key(cfg, key, value, "command line", None, where)
    if cfg.subjects is None:
        raise ConfigError(f"{p}: subjects: missing: the manifest of the subjects (a CSV or YAML file)")
    if cfg.run is None:
        raise ConfigError(f"{p}: run: missing: the run config every subject gets (a file or a mapping)")
    if cfg.scheduler is not None and cfg.executor != "dask":
        raise ConfigError(f"{where.get('scheduler')}: scheduler applies to executor: dask (executor is "
                          f"{cfg.executor!r}, from {where.get('executor', 'the default')}); set executor=dask")
    output = cfg.output or expand_path(str(Path("runs") / p.stem), None)
    return dataclasses.replace(cfg, output=output, run_overrides=run_ov, where=where)


def load_run_config(bc: BatchConfig):
    """The run config of the batch (``run:`` with the ``run.*`` command-line overrides), checked.

    Raises:
        ConfigError (naming the batch config's ``run`` key and the run config's file and key), FileFormatError.
    """
    from ..runs import config as rc

    at = bc.at("run")
    stem = Path(bc.source).stem if bc.source else "batch"
    for key in bc.run_overrides:
        r = reserved_by(key)
        if r:
            raise ConfigError(f"command line: run.{key}: {r} is set by the batch for every subject")
    # The run config's own scan (if any) is replaced by each subject's: a placeholder stands in for it here.
    overrides = {**_PLACEHOLDER_SCAN, **bc.run_overrides}
    try:
        if isinstance(bc.run, str):
            if not Path(bc.run).is_file():
                raise ConfigError(f"{at}: run: no such run config {bc.run}")
            return rc.load_config(bc.run, overrides)
        data = dict(bc.run or {})
        base = Path(bc.source).parent if bc.source else None
        if "include" not in data or data["include"] is None:
            data.pop("include", None)
            return rc.config_from_dict(data, overrides, base=base, name=stem, source=bc.source)
        # An inline run config with includes: the included files first, as for a run-config file.
        sources: dict[str, str] = {}
        merged = rc.merge_includes(data, base, bc.source or "batch config", sources, where=at, key="run.include")
        return rc.config_from_dict(merged, overrides, name=stem, source=bc.source, sources=sources)
    except FileNotFoundError as exc:
        raise ConfigError(f"{at}: run: {exc.strerror or 'no such file'}: {exc.filename}") from None
    except (ConfigError, FileFormatError) as exc:
        msg = str(exc)
        raise ConfigError(msg if msg.startswith(at) else f"{at}: run: {msg}") from None
