"""Population batches: ``facemorph batch CONFIG [key=value ...] [--dry-run] [-q | -v]``.

One template, many subjects: the single-subject run (:func:`facemorph.run.run`) once per subject of a
manifest, on a local process pool or a Dask cluster, with a state file that makes the batch restartable.

**The batch config** (YAML; every key but ``subjects`` and ``run`` optional)::

    subjects: subjects.csv        # the manifest (CSV or YAML), relative to this file
    run: morph_subject.yaml       # the run config every subject gets: a run-config file (relative to this
                                  # file), or an inline mapping of run-config sections (``include:`` works)
    executor: local               # local (a process pool, 'spawn') | dask
    workers: 2                    # worker processes (local; a LocalCluster's workers); subjects in flight (dask)
    threads: 1                    # torch threads (and OMP/MKL/OpenBLAS threads) per worker
    scheduler: null               # dask: a scheduler address (tcp://HOST:PORT); null starts a LocalCluster
    output: null                  # the batch directory (default runs/<config stem>), relative to the working dir
    batched: 0                    # B > 1: fit B subjects at a time as one batched problem (facemorph.run.run_many)
    population: true              # then facemorph.population.summarize on the subjects that are done (false:
                                  # not; a mapping: summarize's options, e.g. {modes: 3, figure: false})

Command-line overrides are ``key=value`` with the keys above (``executor=dask workers=1
scheduler=tcp://HOST:PORT``; paths relative to the working directory) and ``run.<dotted run key>=value``,
applied to the run config of every subject (``run.fit.max_outer=2``). An unknown key is an error naming its
file and line (or "command line") and the closest known key.

**The manifest.** CSV: a header ``id,scan[,landmarks][,<dotted run key>...][,meta.<name>...]``, then one row a
subject; ``#`` lines and blank lines are skipped. Each extra column is a run-config key (``fit.volume_local``,
``scan.units``) whose cells are per-subject overrides (YAML values; an empty cell is no override);
``meta.*`` columns are carried into the summary untouched. YAML: a list of mappings ``{id, scan,
landmarks, overrides: {dotted.key: value}, meta: {...}}``. Paths (scans, landmarks, path-valued overrides)
are relative to the manifest. Ids are letters, digits, ``_``, ``.``, ``-``, unique ignoring case. Everything
is checked before anything runs (exit code 2, each problem with its file and line); a missing scan file is
not a batch error but that subject's failure.

**Subjects.** Subject ``ID`` runs ``run(run_config, {scan.dataset: null, scan.synthetic: null, scan.path,
scan.landmarks, <its overrides>, name: ID, output.dir, output.overwrite: true}, run_dir=OUTPUT/subjects/ID)``:
manifest overrides win over ``run.*`` command-line overrides, which win over the run config. A subject
interrupted mid-fit whose inputs are unchanged resumes from its checkpoint (``run(..., resume=True)``, which
checks the config and data itself and ends bit-identical to an uninterrupted run); any other subject that is
(re)run starts from an empty directory.

**The batch directory**::

    batch.json           the state (atomic, rewritten after every subject): per subject status (done /
                         failed / interrupted / pending; running while a batch runs it), what the last
                         invocation did and why, times, sha256 of its inputs (scan, landmarks, every input
                         file of its config, the resolved config's fingerprint and its overrides) and of every
                         file of its run directory (with sizes), the error with its traceback
    batch.log            the batch's log (appended by every invocation): which subjects ran, skipped, why
    subjects/<id>/       each subject's run directory (facemorph.run); ERROR.json when it failed
    summary.csv .json    one row per subject: id, status, error (one line), the flattened Table 1 metrics
    population/          facemorph.population.summarize's outputs (mean model, spread, PCA, figure)

**Reruns.** A subject is skipped when its record says done, ``DONE`` is there, its input checksums are
unchanged and every recorded output file still has its size and sha256; every other subject is (re)run:
failed, interrupted, pending, new, changed inputs, tampered or missing outputs. ``--dry-run`` lists what would
run, resume or skip and why, and writes nothing.

**Faults.** An exception in a subject's run (a corrupt scan's FileFormatError, a FitError, a missing file, a
worker process that died) fails that subject only: its type, message and traceback go to ``batch.json`` and
``subjects/<id>/ERROR.json``, and the batch goes on. Ctrl-C or SIGTERM stops submitting, terminates the
workers (a LocalCluster is closed; on an external scheduler the subjects' futures are cancelled and their
runs stop after their current round), marks the running subjects ``interrupted`` and writes ``batch.json``;
a later rerun completes them. ``OUTPUT/.batch.lock`` (pid, host, a token) keeps a second batch out of the
directory while one runs; every run checks it after each round and stops once its batch no longer holds it
(released at the end, taken over from a dead batch), so no stray run writes into a later batch's subjects.

**Exit codes** (:data:`EXIT_CODES`): 0 every subject done; 4 partial (some done, some failed); 5 none done;
2 a bad batch config or manifest (nothing is run); 130 interrupted.

The executors need a shared file system (workers write the subjects' run directories, the batch reads them).
The Dask executor needs ``distributed`` (``pip install 'facemorph[cluster]'``).
"""

from __future__ import annotations

import csv
import dataclasses
import difflib
import hashlib
import importlib
import io
import json
import logging
import os
import re
import secrets
import signal
import socket
import sys
import threading
import time
import traceback
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence

import yaml

from .config import ConfigError, _Lined, apply_overrides, load_yaml, parse_overrides
from .errors import FileFormatError, MissingDependencyError
from .io.atomic import atomic_write_text, json_safe
from .rundir import RUN_LOCK, DirLock, foreign_files, is_temp, mark, prepare_dir
from .runconfig import LANDMARK_WORDS, PATH_KEYS, expand_path, expand_path_value, flatten, is_path_key

__all__ = [
    "BatchConfig",
    "Subject",
    "Plan",
    "BatchResult",
    "load_batch_config",
    "load_run_config",
    "read_manifest",
    "plan_batch",
    "run_batch",
    "format_plan",
    "cli_batch",
    "EXIT_CODES",
    "STATE_VERSION",
]

log = logging.getLogger(__name__)

STATE_VERSION = 1
EXIT_DONE, EXIT_CONFIG, EXIT_PARTIAL, EXIT_NONE_DONE, EXIT_INTERRUPTED = 0, 2, 4, 5, 130
#: The batch's exit codes and their meaning.
EXIT_CODES = {
    EXIT_DONE: "every subject done",
    EXIT_CONFIG: "a bad batch config or manifest (nothing was run)",
    EXIT_PARTIAL: "partial: some subjects done, some failed",
    EXIT_NONE_DONE: "no subject done",
    EXIT_INTERRUPTED: "interrupted (Ctrl-C / SIGTERM): rerun to complete",
}

_ID = re.compile(r"[A-Za-z0-9_.-]+")
#: Run-config keys a manifest may not set (the batch sets them per subject).
_RESERVED = ("scan.path", "scan.landmarks", "scan.dataset", "scan.synthetic", "output.dir", "output.overwrite",
             "name", "include")
#: What the batch's run config gets in place of a scan (each subject sets its own).
_PLACEHOLDER_SCAN = {"scan.dataset": None, "scan.synthetic": None, "scan.path": "<each subject's scan>",
                     "scan.landmarks": None}
_FREE_MAPPINGS = ("scan.muscle_data",)  # run-config keys whose value is a mapping of any names
_KEYS = ("subjects", "run", "executor", "workers", "threads", "scheduler", "output", "batched", "population")
_EXECUTORS = ("local", "dask")
_STATUSES = ("done", "failed", "interrupted", "pending", "running")


# ------------------------------------------------------------------------------------------------ config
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
            raise ValueError(f"executor must be one of {', '.join(_EXECUTORS)}, got {self.executor!r}"
                             + (f"; did you mean {close[0]!r}?" if close else ""))
        if self.workers < 1:
            raise ValueError(f"workers must be >= 1, got {self.workers}")
        if self.threads < 1:
            raise ValueError(f"threads must be >= 1, got {self.threads}")
        if self.batched < 0:
            raise ValueError(f"batched must be >= 0, got {self.batched}")

    def at(self, key: str) -> str:
        """Where ``key`` was set: ``"file:line"``, ``"command line"``, or the config file."""
        return self.where.get(key) or self.source or "batch config"


def _read_yaml(path: Path, what: str) -> Any:
    """A YAML file as plain data whose mappings know their lines (:func:`facemorph.config.load_yaml`)."""
    return load_yaml(path, what)


def _unknown_key(key: str, known: Sequence[str], where: str, what: str = "key") -> ConfigError:
    close = difflib.get_close_matches(key, known, n=3, cutoff=0.6)
    hint = f"; did you mean {' or '.join(close)}?" if close else f"; known keys: {', '.join(known)}"
    return ConfigError(f"{where}: unknown {what} {key!r}{hint}")


def load_batch_config(path: str | os.PathLike, overrides: Sequence[str] | Mapping[str, Any] = ()) -> BatchConfig:
    """Read a batch config (YAML) and apply ``key=value`` overrides (batch keys and ``run.<dotted key>``).

    Raises:
        FileNotFoundError: no such config file.
        FileFormatError: malformed YAML (file and line).
        ConfigError: unknown keys, wrong types or values (each naming file and line, or "command line").
    """
    p = Path(path).absolute()
    data = _read_yaml(p, "batch config")
    if data is None:
        data = _Lined()
    if not isinstance(data, Mapping):
        raise FileFormatError(p, getattr(data, "line", None) or 1,
                              f"a batch config must be a mapping of keys, got {type(data).__name__}")
    lines = getattr(data, "lines", {})
    cfg = BatchConfig(source=str(p))
    where: dict[str, str] = {}

    def setkey(c: BatchConfig, key: str, value: Any, at: str, base: Path | None) -> BatchConfig:
        if key not in _KEYS:
            raise _unknown_key(key, _KEYS, at)
        if key in ("subjects", "output") and value is not None and not isinstance(value, str):
            raise ConfigError(f"{at}: {key} must be a path, got {value!r}")
        if key == "run":
            if isinstance(value, str):
                value = expand_path(value, base)
            elif isinstance(value, Mapping):
                value = _Lined(value) if not isinstance(value, _Lined) else value
            else:
                raise ConfigError(f"{at}: run must be a run-config file or a mapping of run-config sections, got "
                                  f"{value!r}")
        elif key == "subjects" and value is not None:
            value = expand_path(value, base)
        elif key == "output" and value is not None:
            value = expand_path(value, None)
        elif key == "population" and not isinstance(value, (bool, Mapping)):
            raise ConfigError(f"{at}: population must be true, false or a mapping of facemorph.population.summarize "
                              f"options (modes, figure, ...), got {value!r}")
        elif key == "scheduler" and value is not None and not isinstance(value, str):
            raise ConfigError(f"{at}: scheduler must be an address such as tcp://HOST:PORT, got {value!r}")
        try:
            out = apply_overrides(c, {key: value}, what="batch key") if key != "run" else dataclasses.replace(c, run=value)
        except (ConfigError, TypeError, ValueError) as exc:
            raise ConfigError(f"{at}: {exc}") from None
        where[key] = at
        return out

    for key, value in data.items():
        cfg = setkey(cfg, str(key), value, f"{p}:{lines.get(key, '?')}", p.parent)
    ov = parse_overrides(list(overrides)) if not isinstance(overrides, Mapping) else dict(overrides)
    run_ov: dict[str, Any] = {}
    for key, value in ov.items():
        if key.startswith("run."):
            if not key[4:] or not all(key[4:].split(".")):
                raise ConfigError(f"command line: bad run key {key!r}")
            run_ov[key[4:]] = value
        else:
            cfg = setkey(cfg, key, value, "command line", None)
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
    from . import runconfig as rc

    at = bc.at("run")
    stem = Path(bc.source).stem if bc.source else "batch"
    for key in bc.run_overrides:
        for r in _RESERVED:
            if key == r or key.startswith(r + "."):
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


# ------------------------------------------------------------------------------------------------ manifest
@dataclass(frozen=True)
class Subject:
    """One row of the manifest: paths absolute, ``overrides`` dotted run keys, ``where`` ``"file:line"``."""

    id: str
    scan: str
    landmarks: str | None = None
    overrides: dict = field(default_factory=dict)
    meta: dict = field(default_factory=dict)
    where: str = ""


class _RunKeys:
    """The dotted keys of a run config (to check manifest columns and override keys)."""

    def __init__(self, run_cfg) -> None:
        from .runconfig import config_to_dict

        self.tree = config_to_dict(run_cfg)
        self.flat = list(flatten(self.tree))

    def check(self, key: str) -> str | None:
        """None when ``key`` is a run-config key a manifest may set, else the reason."""
        for r in _RESERVED:
            if key == r or key.startswith(r + "."):
                return (f"{key!r} is set by the batch for every subject (use the id/scan/landmarks columns)"
                        if r != "include" else "include cannot be set per subject")
        node: Any = self.tree
        parts = key.split(".")
        if not all(parts):
            return f"bad key {key!r}"
        for i, part in enumerate(parts):
            prefix = ".".join(parts[:i])
            if prefix in _FREE_MAPPINGS and i == len(parts) - 1:
                return None
            if not isinstance(node, Mapping) or part not in node:
                close = difflib.get_close_matches(key, self.flat, n=3, cutoff=0.6)
                return f"unknown run-config key {key!r}" + (f"; did you mean {' or '.join(close)}?" if close else "")
            node = node[part]
        return None


def _resolve_override_paths(ov: Mapping[str, Any], base: Path) -> dict[str, Any]:
    out = dict(ov)
    for key, v in ov.items():
        if not is_path_key(key):
            continue
        if key == "registration.model_landmarks" and v in LANDMARK_WORDS:
            continue
        out[key] = expand_path_value(v, base)
    return out


def _check_id(sid: Any) -> str | None:
    if not isinstance(sid, str) or not sid:
        return f"id must be a non-empty name, got {sid!r}"
    if not _ID.fullmatch(sid) or sid in (".", ".."):
        return f"id {sid!r} must be letters, digits, '_', '.' or '-' (it names the subject's directory)"
    return None


def read_manifest(path: str | os.PathLike, run_cfg=None) -> list[Subject]:
    """The subjects of a CSV or YAML manifest (see the module notes), checked; ``run_cfg`` (a RunConfig)
    checks the override keys.

    Raises:
        ConfigError: every problem found (each as ``file:line: reason``), FileNotFoundError.
    """
    p = Path(path).absolute()
    if not p.is_file():
        raise FileNotFoundError(2, "no such manifest", str(p))
    keys = _RunKeys(run_cfg) if run_cfg is not None else None
    errors: list[str] = []
    suffix = p.suffix.lower()
    if suffix == ".csv":
        subjects = _read_csv_manifest(p, keys, errors)
    elif suffix in (".yaml", ".yml"):
        subjects = _read_yaml_manifest(p, keys, errors)
    else:
        raise ConfigError(f"{p}: a manifest must be .csv or .yaml/.yml, got {suffix or 'no suffix'!r}")
    seen: dict[str, str] = {}
    for s in subjects:
        k = s.id.lower()
        if k in seen:
            errors.append(f"{s.where}: duplicate id {s.id!r} (first at {seen[k]})")
        else:
            seen[k] = s.where
    if not subjects and not errors:
        errors.append(f"{p}: no subjects")
    if errors:
        shown = "; ".join(errors[:12]) + (f"; ... ({len(errors) - 12} more)" if len(errors) > 12 else "")
        raise ConfigError(f"manifest {p}: {len(errors)} problem{'s' if len(errors) > 1 else ''}: {shown}")
    return subjects


def _parse_cell(text: str) -> Any:
    return yaml.safe_load(text)


def _read_csv_manifest(p: Path, keys: _RunKeys | None, errors: list[str]) -> list[Subject]:
    try:
        text = p.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError as exc:
        raise FileFormatError(p, None, f"not UTF-8 text: {exc}") from None
    reader = csv.reader(io.StringIO(text, newline=""), skipinitialspace=True)
    header: list[str] | None = None
    subjects: list[Subject] = []
    base = p.parent
    first = 1
    try:
        for row in reader:
            line = first
            first = reader.line_num + 1
            cells = [c.strip() for c in row]
            if not any(cells) or cells[0].startswith("#"):
                continue
            if header is None:
                header = cells
                bad = False
                for need in ("id", "scan"):
                    if need not in header:
                        errors.append(f"{p}:{line}: the header needs an {need!r} column (id,scan[,landmarks][,run keys...]); "
                                      f"got {','.join(header)}")
                        bad = True
                for i, h in enumerate(header):
                    if not h:
                        errors.append(f"{p}:{line}: column {i + 1} has no name")
                        bad = True
                    elif header.index(h) != i:
                        errors.append(f"{p}:{line}: column {h!r} appears twice")
                        bad = True
                    elif h not in ("id", "scan", "landmarks") and not h.startswith("meta.") and keys is not None:
                        why = keys.check(h)
                        if why:
                            errors.append(f"{p}:{line}: column {h!r}: {why}")
                            bad = True
                if bad:
                    return []
                continue
            if len(cells) != len(header):
                errors.append(f"{p}:{line}: expected {len(header)} cells ({','.join(header)}), got {len(cells)}")
                continue
            rec = dict(zip(header, cells))
            where = f"{p}:{line}"
            why = _check_id(rec["id"])
            if why:
                errors.append(f"{where}: {why}")
                continue
            if not rec["scan"]:
                errors.append(f"{where}: subject {rec['id']!r}: the scan cell is empty")
                continue
            ov, meta = {}, {}
            for h, c in rec.items():
                if h in ("id", "scan", "landmarks") or c == "":
                    continue
                try:
                    v = _parse_cell(c)
                except Exception as exc:  # noqa: BLE001 - yaml's errors
                    errors.append(f"{where}: column {h!r}: {c!r} is not a valid value ({getattr(exc, 'problem', exc)})")
                    continue
                if h.startswith("meta."):
                    meta[h[5:]] = v
                else:
                    ov[h] = v
            subjects.append(Subject(rec["id"], expand_path(rec["scan"], base),
                                    expand_path(rec["landmarks"], base) if rec.get("landmarks") else None,
                                    _resolve_override_paths(ov, base), meta, where))
    except csv.Error as exc:
        errors.append(f"{p}:{reader.line_num}: malformed CSV: {exc}")
    if header is None and not errors:
        errors.append(f"{p}:1: no header (id,scan[,landmarks][,run keys...])")
    return subjects


def _read_yaml_manifest(p: Path, keys: _RunKeys | None, errors: list[str]) -> list[Subject]:
    data = _read_yaml(p, "manifest")
    if isinstance(data, Mapping) and set(data) == {"subjects"}:
        data = data["subjects"]
    if not isinstance(data, list):
        raise ConfigError(f"{p}:1: a YAML manifest must be a list of subjects ({{id, scan, landmarks, overrides}}), "
                          f"got {type(data).__name__}")
    subjects = []
    base = p.parent
    known = ("id", "scan", "landmarks", "overrides", "meta")
    for i, item in enumerate(data):
        line = getattr(item, "line", None) or "?"
        where = f"{p}:{line}"
        if not isinstance(item, Mapping):
            errors.append(f"{where}: subject {i + 1} must be a mapping {{id, scan, landmarks, overrides}}, got {item!r}")
            continue
        lines = getattr(item, "lines", {})
        bad = False
        for k in item:
            if k not in known:
                errors.append(str(_unknown_key(str(k), known, f"{p}:{lines.get(k, line)}", "subject key")))
                bad = True
        why = _check_id(item.get("id"))
        if why:
            errors.append(f"{where}: {why}")
            bad = True
        scan = item.get("scan")
        if not isinstance(scan, str) or not scan:
            errors.append(f"{p}:{lines.get('scan', line)}: subject {item.get('id')!r}: scan must be a file name, got {scan!r}")
            bad = True
        lm = item.get("landmarks")
        if lm is not None and not isinstance(lm, str):
            errors.append(f"{p}:{lines.get('landmarks', line)}: landmarks must be a file name or null, got {lm!r}")
            bad = True
        ov = item.get("overrides") or {}
        meta = item.get("meta") or {}
        if not isinstance(ov, Mapping):
            errors.append(f"{p}:{lines.get('overrides', line)}: overrides must be a mapping of dotted run keys, got {ov!r}")
            bad = True
            ov = {}
        if not isinstance(meta, Mapping):
            errors.append(f"{p}:{lines.get('meta', line)}: meta must be a mapping, got {meta!r}")
            bad = True
            meta = {}
        flat_ov = flatten(ov, stop=_FREE_MAPPINGS)
        olines = getattr(ov, "lines", {})
        if keys is not None:
            for k in flat_ov:
                why = keys.check(k)
                if why:
                    errors.append(f"{p}:{olines.get(k.split('.')[0], lines.get('overrides', line))}: {why}")
                    bad = True
        if bad:
            continue
        subjects.append(Subject(item["id"], expand_path(scan, base), expand_path(lm, base) if lm else None,
                                _resolve_override_paths(flat_ov, base), dict(meta), where))
    return subjects


# ------------------------------------------------------------------------------------------------ checksums
def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _file_digest(path: str | os.PathLike | None) -> dict | None:
    """``{path, sha256, size}`` of a file (a folder: of its files, sorted), or ``{path, missing: true}``."""
    if path is None:
        return None
    p = Path(path)
    if p.is_file():
        return {"path": str(p), "sha256": _sha256(p), "size": p.stat().st_size}
    if p.is_dir():
        h = hashlib.sha256()
        size = 0
        for f in sorted(q for q in p.rglob("*") if q.is_file()):
            h.update(f"{f.relative_to(p).as_posix()}\0{_sha256(f)}\n".encode())
            size += f.stat().st_size
        return {"path": str(p), "sha256": h.hexdigest(), "size": size, "folder": True}
    return {"path": str(p), "sha256": None, "missing": True}


def _output_digests(run_dir: Path) -> dict:
    """sha256 and size of every file of a finished run directory (but ERROR.json, the run lock and temporary
    files)."""
    files = {}
    for f in sorted(q for q in run_dir.rglob("*") if q.is_file()):
        rel = f.relative_to(run_dir).as_posix()
        if rel in ("ERROR.json", RUN_LOCK) or is_temp(f.name):
            continue
        files[rel] = {"sha256": _sha256(f), "size": f.stat().st_size}
    total = hashlib.sha256("".join(f"{k}\0{v['sha256']}\n" for k, v in files.items()).encode()).hexdigest()
    return {"files": files, "sha256": total, "count": len(files), "bytes": sum(v["size"] for v in files.values())}


def _verify_outputs(run_dir: Path, outputs: Mapping | None) -> list[str]:
    """What is wrong with a done subject's outputs (empty when every recorded file is intact)."""
    if not outputs or not outputs.get("files"):
        return ["no output checksums recorded"]
    bad = []
    if not (run_dir / "DONE").is_file():
        bad.append("DONE missing")
    for rel, rec in outputs["files"].items():
        f = run_dir / rel
        if not f.is_file():
            bad.append(f"{rel} missing")
        elif f.stat().st_size != rec.get("size") or _sha256(f) != rec.get("sha256"):
            bad.append(f"{rel} modified")
    return bad


# ------------------------------------------------------------------------------------------------ planning
@dataclass
class _Item:
    """A subject with its resolved config, inputs and what this invocation does with it."""

    subject: Subject
    config: Any  # the subject's RunConfig (overrides applied)
    overrides: dict  # what run() gets on top of the batch's run config
    inputs: dict
    run_dir: Path
    action: str = "run"  # run | resume | skip
    reason: str = "new"


@dataclass
class Plan:
    """What a batch invocation would do (:func:`plan_batch`)."""

    config: BatchConfig
    run_config: Any
    output: Path
    items: list[_Item]
    previous: dict | None
    run_config_fingerprint: dict
    notes: list[str] = field(default_factory=list)

    def counts(self) -> dict[str, int]:
        out = {"run": 0, "resume": 0, "skip": 0}
        for it in self.items:
            out[it.action] += 1
        return out


def _fingerprint(cfg) -> dict:
    """The flattened resolved run config that decides a subject's results: all but ``output.dir``,
    ``output.overwrite`` and input paths (their content is hashed instead)."""
    from .runconfig import config_to_dict

    # model.landmarks stays in (its path as well as its content counts): this fingerprint's sha256 is recorded
    # in every batch.json, and leaving out one more key would make every earlier batch's subjects look changed.
    drop = {"output.dir", "output.overwrite", *(k.removesuffix(".*") for k in PATH_KEYS if k != "model.landmarks")}
    flat = flatten(config_to_dict(cfg), stop=_FREE_MAPPINGS)
    out = {k: v for k, v in flat.items() if k not in drop and not any(k.startswith(d + ".") for d in drop)}
    rl = getattr(cfg.registration, "model_landmarks", None)
    if rl in LANDMARK_WORDS:
        out["registration.model_landmarks"] = rl
    return json_safe(out)


def _digest(obj: Any) -> str:
    return hashlib.sha256(json.dumps(json_safe(obj), sort_keys=True, default=str).encode()).hexdigest()


def _inputs(cfg, subject: Subject, cache: dict) -> dict:
    from .runconfig import input_paths

    def dig(p):
        if p not in cache:
            cache[p] = _file_digest(p)
        return cache[p]

    files = {}
    for key, p in input_paths(cfg):
        if key in ("scan.path", "scan.landmarks"):
            continue
        files[key if key not in files else f"{key}[{len(files)}]"] = dig(p)
    fp = _fingerprint(cfg)
    return {
        "scan": dig(subject.scan),
        "landmarks": dig(subject.landmarks),
        "files": files,
        "config_sha256": _digest(fp),
        "overrides": json_safe(dict(subject.overrides)),
    }


def _changed_inputs(old: Mapping | None, new: Mapping, old_run: Mapping | None, new_run: Mapping) -> list[str]:
    if not old:
        return ["no input checksums recorded"]
    out = []
    for k in ("scan", "landmarks"):
        a, b = old.get(k), new.get(k)
        if (a or {}).get("path") != (b or {}).get("path") and (a is None or b is None):
            out.append(f"{k} {'added' if a is None else 'removed'}")
        elif (a or {}).get("sha256") != (b or {}).get("sha256") or (a is None) != (b is None):
            out.append(f"{k} changed" if b and b.get("sha256") else f"{k} missing")
    of, nf = old.get("files") or {}, new.get("files") or {}
    for k in sorted(set(of) | set(nf)):
        if (of.get(k) or {}).get("sha256") != (nf.get(k) or {}).get("sha256"):
            out.append(f"{k} changed")
    if old.get("config_sha256") != new.get("config_sha256"):
        keys = set()
        if old_run is not None:
            keys |= {k for k in set(old_run) | set(new_run) if old_run.get(k) != new_run.get(k)}
        oo, no = old.get("overrides") or {}, new.get("overrides") or {}
        keys |= {k for k in set(oo) | set(no) if oo.get(k) != no.get(k)}
        keys -= {"output.dir", "output.overwrite"}
        out.append("config changed" + (f" ({', '.join(sorted(keys)[:6])}{', ...' if len(keys) > 6 else ''})" if keys else ""))
    return out


#: Run-config keys whose change alone lets a subject resume from its checkpoint (run.RESUMABLE_KEYS).
_STOPPING_KEYS = ("fit.max_outer", "fit.tol", "fit.decrease_tol")


def _stopping_only(old: Mapping | None, new: Mapping, old_run: Mapping | None, new_run: Mapping) -> list[str] | None:
    """The changed run-config keys when every change between two records is one of :data:`_STOPPING_KEYS`
    (in the batch's run config or the subject's overrides) and the inputs are the same; else None."""
    if not old or old_run is None:
        return None
    if any(c != "config changed" and not c.startswith("config changed (") for c in
           _changed_inputs(old, new, old_run, new_run)):
        return None
    keys = {k for k in set(old_run) | set(new_run) if old_run.get(k) != new_run.get(k)}
    oo, no = old.get("overrides") or {}, new.get("overrides") or {}
    keys |= {k for k in set(oo) | set(no) if oo.get(k) != no.get(k)}
    keys -= {"output.dir", "output.overwrite"}
    return sorted(keys) if keys and keys <= set(_STOPPING_KEYS) else None


def _checkpoint_round(run_dir: Path) -> int | None:
    ck = run_dir / "checkpoint.pt"
    if not ck.is_file():
        return None
    try:
        import torch

        return int(torch.load(ck, map_location="cpu", weights_only=True)["round"])
    except Exception:  # noqa: BLE001 - an unreadable checkpoint is simply not resumable
        return None


def _one_line(text: str, limit: int = 300) -> str:
    s = " ".join(str(text).split())
    return s if len(s) <= limit else s[: limit - 3] + "..."


def _decide(item: _Item, prev: Mapping | None, prev_run: Mapping | None, run_fp: Mapping, no_resume: bool) -> None:
    d = item.run_dir
    if prev is None:
        if (d / "DONE").exists():
            item.action, item.reason = "run", "outputs of unknown provenance (not in batch.json)"
            return
        r = _checkpoint_round(d)
        if r is not None and not (d / "FAILED").exists() and not no_resume:
            item.action, item.reason = "resume", f"not in batch.json; resuming its checkpoint (round {r})"
        else:
            item.action, item.reason = "run", "new"
        return
    status = prev.get("status")
    changed = _changed_inputs(prev.get("inputs"), item.inputs, prev_run, run_fp)
    keys = _stopping_only(prev.get("inputs"), item.inputs, prev_run, run_fp) if changed else None
    if keys and status in ("done", "running", "interrupted", "pending") and not no_resume:
        # Only the round budget or the stopping tolerances changed: the run goes on from its checkpoint (a
        # finished one too: it continues if it has not converged under the new settings).
        r = _checkpoint_round(d)
        if r is not None and not (d / "FAILED").exists():
            shown = ", ".join(f"{k} {prev_run.get(k)!r} -> {run_fp.get(k)!r}" if prev_run and k in run_fp else k
                              for k in keys)
            item.action, item.reason = "resume", f"{status}; only {shown} changed; resuming its checkpoint (round {r})"
            return
    if status == "done":
        if changed:
            item.action, item.reason = "run", "inputs changed: " + ", ".join(changed)
            return
        bad = _verify_outputs(d, prev.get("outputs"))
        if bad:
            item.action, item.reason = "run", "outputs changed: " + ", ".join(bad[:5]) + (", ..." if len(bad) > 5 else "")
            return
        item.action, item.reason = "skip", "up to date"
        return
    if status == "failed":
        err = prev.get("error") or {}
        why = _one_line(f"{err.get('type', 'error')}: {err.get('message', '')}", 160)
        item.action, item.reason = "run", f"failed before ({why})" + (f"; inputs changed: {', '.join(changed)}" if changed else "")
        return
    what = {"running": "interrupted (its batch stopped)", "interrupted": "interrupted", "pending": "pending"}.get(
        status, f"status {status!r}")
    r = _checkpoint_round(d)
    if (r is not None and not changed and not no_resume and not (d / "DONE").exists()
            and not (d / "FAILED").exists()):
        item.action, item.reason = "resume", f"{what}; resuming its checkpoint (round {r})"
    else:
        item.action, item.reason = "run", what + (f"; inputs changed: {', '.join(changed)}" if changed else "")


def _subject_overrides(subject: Subject, run_dir: Path) -> dict[str, Any]:
    ov: dict[str, Any] = {
        "scan.dataset": None,
        "scan.synthetic": None,
        "scan.path": subject.scan,
        "scan.landmarks": subject.landmarks,
    }
    ov.update(subject.overrides)
    ov.update({"name": subject.id, "output.dir": str(run_dir), "output.overwrite": True})
    return ov


def _read_state(path: Path) -> tuple[dict | None, str | None]:
    if not path.exists():
        return None, None
    try:
        state = json.loads(path.read_text(encoding="utf-8"))
        if not isinstance(state, dict) or not isinstance(state.get("subjects"), dict):
            raise ValueError("not a batch state")
        return state, None
    except (OSError, ValueError) as exc:
        return None, f"{path} is unreadable ({exc}); every subject will be run again"


def plan_batch(config: BatchConfig | str | os.PathLike, overrides: Sequence[str] | Mapping[str, Any] = ()) -> Plan:
    """Read and check the batch config, its run config and the manifest; decide per subject whether to run,
    resume or skip it and why (nothing is written).

    Raises:
        ConfigError, FileFormatError, FileNotFoundError: a bad batch config or manifest (exit code 2).
    """
    from .runconfig import with_overrides

    bc = config if isinstance(config, BatchConfig) else load_batch_config(config, overrides)
    no_resume = False
    run_cfg = load_run_config(bc)
    try:
        subjects = read_manifest(bc.subjects, run_cfg)
    except FileNotFoundError as exc:
        raise ConfigError(f"{bc.at('subjects')}: subjects: no such manifest {exc.filename}") from None
    out = Path(bc.output)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"{bc.at('output')}: output {out} exists and is not a directory")
    state, note = _read_state(out / "batch.json")
    notes = [note] if note else []
    prev_subjects = (state or {}).get("subjects", {})
    prev_run = (state or {}).get("run_config")
    run_fp = _fingerprint(run_cfg)
    errors = []
    items = []
    cache: dict = {}
    for s in subjects:
        d = out / "subjects" / s.id
        ov = _subject_overrides(s, d)
        try:
            cfg = with_overrides(run_cfg, ov)
        except ConfigError as exc:
            msg = str(exc)
            msg = msg[len("command line: "):] if msg.startswith("command line: ") else msg
            errors.append(f"{s.where}: subject {s.id!r}: {msg}")
            continue
        item = _Item(s, cfg, ov, _inputs(cfg, s, cache), d)
        _decide(item, prev_subjects.get(s.id), prev_run, run_fp, no_resume)
        items.append(item)
    if errors:
        raise ConfigError(f"manifest {bc.subjects}: {len(errors)} problem{'s' if len(errors) > 1 else ''}: "
                          + "; ".join(errors[:12]))
    gone = sorted(set(prev_subjects) - {s.id for s in subjects})
    if gone:
        notes.append(f"no longer in the manifest (their directories are kept): {', '.join(gone[:20])}"
                     + (" ..." if len(gone) > 20 else ""))
    return Plan(bc, run_cfg, out, items, state, run_fp, notes)


def format_plan(plan: Plan) -> str:
    """The ``--dry-run`` listing: one line per subject (action, id, reason) and the totals."""
    bc = plan.config
    lines = [f"batch {bc.source} -> {plan.output} ({len(plan.items)} subjects; executor {bc.executor}, "
             f"{bc.workers} worker{'s' if bc.workers > 1 else ''} x {bc.threads} thread{'s' if bc.threads > 1 else ''}"
             + (f", scheduler {bc.scheduler}" if bc.scheduler else "") + (f", batched {bc.batched}" if bc.batched > 1 else "")
             + ")"]
    lines += [f"note: {n}" for n in plan.notes]
    w = max(len(it.subject.id) for it in plan.items)
    for it in plan.items:
        lines.append(f"  {it.action:<6}  {it.subject.id:<{w}}  {it.reason}")
    c = plan.counts()
    lines.append(f"would run {c['run']}, resume {c['resume']}, skip {c['skip']}")
    return "\n".join(lines) + "\n"


# ------------------------------------------------------------------------------------------------ workers
#: How often a pool worker checks that its batch process is alive (seconds).
WATCHDOG_PERIOD = 0.5


def _init_worker(threads: int, parent: int | None = None) -> None:
    """Process-pool initializer: torch threads, Ctrl-C left to the batch (it terminates the workers), and a
    watchdog that ends the worker when the batch process dies (``kill -9`` of the batch leaves no worker)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if parent is not None:
        _watch_parent(parent)
    import torch

    torch.set_num_threads(threads)


def _watch_parent(parent: int) -> None:
    """End this process once ``parent`` is no longer its parent (it died and this one was re-parented).

    Linux's ``PR_SET_PDEATHSIG`` asks the kernel to send SIGKILL at once; a daemon thread polling
    ``os.getppid()`` every :data:`WATCHDOG_PERIOD` s covers other systems and the case where the pool's
    spawning thread, not the process, is what PDEATHSIG follows. Every output is written atomically, so a
    worker ended mid-round loses only that round (its subject resumes from its checkpoint)."""
    import threading

    if sys.platform.startswith("linux"):
        try:
            import ctypes

            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(1, signal.SIGKILL, 0, 0, 0)  # PR_SET_PDEATHSIG = 1
        except (OSError, AttributeError):
            pass
    if os.getppid() != parent:  # the batch died before the prctl
        os._exit(1)

    def watch() -> None:
        while True:
            time.sleep(WATCHDOG_PERIOD)
            if os.getppid() != parent:
                os._exit(1)

    threading.Thread(target=watch, name="facemorph-batch-watchdog", daemon=True).start()


def _now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%S%z")


def _error_record(exc: BaseException, tb: str | None = None) -> dict:
    t = type(exc)
    return {
        "type": t.__name__,
        "class": f"{t.__module__}.{t.__qualname__}",
        "message": str(exc) or t.__name__,
        "traceback": tb if tb is not None else "".join(traceback.format_exception(t, exc, exc.__traceback__)),
    }


def _stopper(lock_file: str | None, token: str) -> Callable[[dict], None]:
    """A run callback (called after every round) that stops the run (KeyboardInterrupt) once the batch that
    started it is over: its lock file is gone or holds another batch's token (a stopped batch releases it, a
    later one replaces it). A local worker whose batch process died ends at once (:func:`_watch_parent`)."""

    def check(_rec: dict) -> None:
        if not lock_file:
            return
        try:
            holder = json.loads(Path(lock_file).read_text(encoding="utf-8")).get("token")
        except FileNotFoundError:
            holder = None
        except (OSError, ValueError, AttributeError):
            return  # unreadable for a moment: go on
        if holder != token:
            raise KeyboardInterrupt("the batch was stopped")

    return check


def _with_lines(callback: Callable[[dict], None], sid: str | None) -> Callable[[dict], None]:
    """``callback``, printing each round's line (:func:`facemorph.run.round_line`) on stderr first when a
    subject id is given."""
    if sid is None:
        return callback

    def show(rec: dict) -> None:
        from .run import round_line

        print(f"subject {sid}: {round_line(rec)}", file=sys.stderr, flush=True)
        callback(rec)

    return show


def _finished(sid: str, t0: float, started: str, result=None, exc: BaseException | None = None,
              interrupted: bool = False) -> dict:
    rec: dict[str, Any] = {"id": sid, "started": started, "finished": _now(), "time_s": time.perf_counter() - t0,
                           "host": socket.gethostname(), "pid": os.getpid()}
    if interrupted:
        rec["status"] = "interrupted"
    elif exc is not None:
        rec.update(status="failed", error=_error_record(exc))
    else:
        rec.update(status="done", outputs=_output_digests(Path(result.run_dir)),
                   rounds=len(result.history), resumed_from_round=result.resumed_from)
    return rec


def _run_group(task: dict) -> list[dict]:
    """Worker side: run one subject (``run``) or a group (``run_many``); never raises, returns records."""
    import torch

    torch.set_num_threads(int(task["threads"]))
    from . import run as run_mod

    out = []
    subjects = task["subjects"]
    if len(subjects) == 1 and not task.get("batched"):
        s = subjects[0]
        t0, started = time.perf_counter(), _now()
        stop = _with_lines(_stopper(task.get("lock_file"), task["token"]),
                           s["id"] if task.get("lines") else None)
        try:
            try:
                result = run_mod.run(task["config"], s["overrides"], run_dir=s["run_dir"], resume=s["resume"],
                                     callback=stop)
            except ConfigError as exc:
                if not (s["resume"] and str(exc).startswith("--resume")):
                    raise
                logging.getLogger(__name__).warning("subject %s: cannot resume (%s); running it again", s["id"], exc)
                result = run_mod.run(task["config"], s["overrides"], run_dir=s["run_dir"], callback=stop)
            out.append(_finished(s["id"], t0, started, result))
        except KeyboardInterrupt:
            out.append(_finished(s["id"], t0, started, interrupted=True))
        except BaseException as exc:  # noqa: BLE001 - any failure is the subject's, recorded with its traceback
            out.append(_finished(s["id"], t0, started, exc=exc))
        return out
    from .runconfig import with_overrides

    t0, started = time.perf_counter(), _now()
    stop = _stopper(task.get("lock_file"), task["token"])
    try:
        configs = [with_overrides(task["config"], s["overrides"]) for s in subjects]
        dirs = [Path(s["run_dir"]) for s in subjects]
        shown = [_with_lines(stop, s["id"] if task.get("lines") else None) for s in subjects]
        results = list(run_mod.run_many(configs, dirs, resume=[bool(s["resume"]) for s in subjects],
                                        callback=lambda i, rec: shown[i](rec)))
        if len(results) != len(subjects):
            raise RuntimeError(f"run_many returned {len(results)} results for {len(subjects)} subjects")
        for i, (s, r) in enumerate(zip(subjects, results)):
            if s["resume"] and isinstance(r, ConfigError) and str(r).startswith("--resume"):
                logging.getLogger(__name__).warning("subject %s: cannot resume (%s); running it again", s["id"], r)
                try:
                    results[i] = run_mod.run(task["config"], s["overrides"], run_dir=s["run_dir"], callback=stop)
                except KeyboardInterrupt:
                    raise
                except BaseException as exc:  # noqa: BLE001
                    results[i] = exc
    except KeyboardInterrupt:
        return [_finished(s["id"], t0, started, interrupted=True) for s in subjects]
    except BaseException as exc:  # noqa: BLE001
        return [_finished(s["id"], t0, started, exc=exc) for s in subjects]
    for s, r in zip(subjects, results):
        if isinstance(r, BaseException):
            out.append(_finished(s["id"], t0, started, exc=r))
        else:
            try:
                out.append(_finished(s["id"], t0, started, r))
            except BaseException as exc:  # noqa: BLE001 - e.g. its run directory vanished
                out.append(_finished(s["id"], t0, started, exc=exc))
    return out


_THREAD_ENV = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")


class _Executor:
    """What the batch needs of an executor besides submit/stop/close: futures' state and results."""

    @staticmethod
    def done(fut) -> bool:
        return fut.done()

    @staticmethod
    def result(fut):
        return fut.result()


class _LocalExecutor(_Executor):
    """A 'spawn' process pool with ``workers`` processes, each with ``threads`` threads (torch, OpenMP, BLAS)."""

    def __init__(self, workers: int, threads: int) -> None:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        self.workers, self.threads = workers, threads
        self._make = lambda: ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"),
                                                 initializer=_init_worker, initargs=(threads, os.getpid()))
        self.pool = self._make()
        self.slots = workers
        self.describe = f"local process pool ({workers} x {threads} threads)"

    def submit(self, task: dict):
        from concurrent.futures.process import BrokenProcessPool

        saved = {k: os.environ.get(k) for k in _THREAD_ENV}
        os.environ.update({k: str(self.threads) for k in _THREAD_ENV})  # what the spawned workers inherit
        try:
            try:
                return self.pool.submit(_run_group, task)
            except BrokenProcessPool:  # a worker died earlier: start a fresh pool for the rest
                self.pool.shutdown(wait=False, cancel_futures=True)
                self.pool = self._make()
                return self.pool.submit(_run_group, task)
        finally:
            for k, v in saved.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v

    def stop(self, futures: Iterable) -> None:
        for f in futures:
            f.cancel()
        procs = list(getattr(self.pool, "_processes", {}).values())
        for p in procs:  # terminate the running fits (their checkpoints are atomic)
            if p.is_alive():
                p.terminate()
        for p in procs:
            p.join(5)
        self.pool.shutdown(wait=False, cancel_futures=True)

    def close(self) -> None:
        self.pool.shutdown(wait=True, cancel_futures=True)


class _DaskExecutor(_Executor):
    """``distributed.Client(scheduler)``, or a LocalCluster of ``workers`` processes started for the batch."""

    def __init__(self, workers: int, threads: int, scheduler: str | None, where: str) -> None:
        try:
            import distributed
        except ImportError:
            raise MissingDependencyError("executor: dask needs the optional dependency 'distributed': "
                                         "pip install 'facemorph[cluster]'") from None
        self.distributed = distributed
        self.cluster = None
        env = {k: str(threads) for k in _THREAD_ENV}
        try:
            if scheduler is None:
                self.cluster = distributed.LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                                                        dashboard_address=None, silence_logs=logging.ERROR, env=env)
                self.client = distributed.Client(self.cluster)
                self.describe = f"dask LocalCluster ({workers} x {threads} threads)"
            else:
                self.client = distributed.Client(scheduler, timeout=30)
                self.describe = f"dask scheduler {scheduler}"
        except (OSError, TimeoutError) as exc:
            if self.cluster is not None:
                self.cluster.close()
            raise ConfigError(f"{where}: cannot reach the dask scheduler {scheduler or '(LocalCluster)'}: {exc}") from None
        self.slots = workers

    def submit(self, task: dict):
        ids = "-".join(s["id"] for s in task["subjects"])[:80]
        return self.client.submit(_run_group, task, key=f"facemorph-batch-{ids}-{secrets.token_hex(4)}", pure=False)

    def stop(self, futures: Iterable) -> None:
        futures = list(futures)
        try:
            if futures:
                self.client.cancel(futures, force=True)
        except Exception:  # noqa: BLE001 - best effort while stopping
            pass
        self.close()

    def close(self) -> None:
        for obj in (self.client, self.cluster):
            if obj is not None:
                try:
                    obj.close()
                except Exception:  # noqa: BLE001 - best effort
                    pass
        self.client = self.cluster = None


# ------------------------------------------------------------------------------------------------ running
@dataclass
class BatchResult:
    """A finished (or stopped) batch invocation."""

    output: Path
    exit_code: int
    counts: dict
    state: dict
    plan: Plan
    ran: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)

    @property
    def failed(self) -> dict[str, dict]:
        return {k: v.get("error") or {} for k, v in self.state["subjects"].items() if v.get("status") == "failed"}


class _BatchLog:
    """``batch.log`` (INFO, appended) for facemorph.batch's records; other handlers see what they saw before."""

    def __init__(self, path: Path) -> None:
        from .run import _Forward

        self.logger = logging.getLogger(__name__)
        self.saved = (self.logger.level, self.logger.propagate)
        eff = self.logger.getEffectiveLevel()
        self.forward = _Forward(eff)
        path.parent.mkdir(parents=True, exist_ok=True)
        self.file = logging.FileHandler(path, mode="a", encoding="utf-8")
        self.file.setLevel(logging.INFO)
        self.file.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
        self.logger.setLevel(min(eff, logging.INFO))
        self.logger.propagate = False
        self.logger.addHandler(self.forward)
        self.logger.addHandler(self.file)

    def close(self) -> None:
        for h in (self.forward, self.file):
            self.logger.removeHandler(h)
            h.close()
        self.logger.setLevel(self.saved[0])
        self.logger.propagate = self.saved[1]


class _Signals:
    """While the batch runs (in the main thread), Ctrl-C and SIGTERM set ``requested``; the batch loop checks
    it at safe points (never in the middle of its bookkeeping), stops and raises KeyboardInterrupt."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self) -> None:
        self.active = threading.current_thread() is threading.main_thread()
        self.saved: dict = {}
        self.requested: str | None = None

    def __enter__(self):
        if self.active:
            for sig in self.SIGNALS:
                self.saved[sig] = signal.signal(sig, self._note)
        return self

    def _note(self, signum, frame):  # noqa: ARG002
        self.requested = signal.Signals(signum).name

    def check(self) -> None:
        if self.requested:
            raise KeyboardInterrupt(self.requested)

    def __exit__(self, *exc) -> None:
        if self.active:
            for sig, h in self.saved.items():
                signal.signal(sig, h if h is not None else signal.SIG_DFL)


def _write_state(out: Path, state: dict) -> None:
    atomic_write_text(out / "batch.json", json.dumps(json_safe(state), indent=1, allow_nan=False) + "\n")


def _clean_run_dir(d: Path) -> str | None:
    """Make a subject directory ready for a fresh run (:func:`facemorph.rundir.prepare_dir`: marked, facemorph's
    earlier outputs removed, nothing else touched); None, or why it cannot (not a facemorph run directory)."""
    try:
        prepare_dir(d, replace=True, what="subject directory")
    except ConfigError as exc:
        return str(exc)
    return None


def _state_counts(subjects: Mapping[str, Mapping]) -> dict[str, int]:
    c = {s: 0 for s in _STATUSES}
    for rec in subjects.values():
        c[rec.get("status", "pending")] = c.get(rec.get("status", "pending"), 0) + 1
    return c


def _exit_code(counts: Mapping[str, int], total: int) -> int:
    if counts.get("done", 0) == total:
        return EXIT_DONE
    return EXIT_PARTIAL if counts.get("done", 0) else EXIT_NONE_DONE


def run_batch(
    config: BatchConfig | str | os.PathLike,
    overrides: Sequence[str] | Mapping[str, Any] = (),
    *,
    progress: bool = True,
) -> BatchResult:
    """Run a batch (see the module notes): plan it, run every subject that needs it, write ``batch.json``
    after each, then the summary and the population outputs.

    Returns:
        :class:`BatchResult` with ``exit_code`` 0 (all done), 4 (partial) or 5 (none done).

    Raises:
        ConfigError, FileFormatError, FileNotFoundError: a bad batch config or manifest (nothing is run).
        KeyboardInterrupt: Ctrl-C or SIGTERM, after the running subjects were stopped and marked
            ``interrupted`` in ``batch.json``.
    """
    plan = plan_batch(config, overrides)
    out = plan.output
    out.mkdir(parents=True, exist_ok=True)
    lock = DirLock(out / ".batch.lock", "batch")
    blog = _BatchLog(out / "batch.log")
    try:
        return _execute(plan, progress, lock)
    finally:
        blog.close()
        lock.release()  # runs of this batch still going anywhere stop after their current round


def _execute(plan: Plan, progress: bool, lock: DirLock) -> BatchResult:
    from tqdm import tqdm

    bc, out = plan.config, plan.output
    prev = (plan.previous or {}).get("subjects", {})
    c = plan.counts()
    log.info("batch %s: %d subjects -> %s; run %d, resume %d, skip %d", bc.source, len(plan.items), out, c["run"],
             c["resume"], c["skip"])
    for n in plan.notes:
        log.warning("%s", n)
    subjects: dict[str, dict] = {}
    for it in plan.items:
        sid = it.subject.id
        if it.action == "skip":
            rec = dict(prev[sid])
            rec.update(action="skipped", reason=it.reason, checked=_now(), where=it.subject.where)
            log.info("skip %s: %s", sid, it.reason)
        else:
            rec = {"status": "pending", "action": "pending", "reason": it.reason, "run_dir": f"subjects/{sid}",
                   "where": it.subject.where, "inputs": it.inputs, "meta": it.subject.meta}
            if sid in prev:
                rec["previous"] = {k: prev[sid].get(k) for k in ("status", "finished") if k in prev[sid]}
            log.info("%s %s: %s", "resume" if it.action == "resume" else "run", sid, it.reason)
        rec["meta"] = it.subject.meta
        subjects[sid] = rec
    state = {
        "version": STATE_VERSION,
        "config": bc.source,
        "manifest": bc.subjects,
        "output": str(out),
        "executor": bc.executor,
        "scheduler": bc.scheduler,
        "workers": bc.workers,
        "threads": bc.threads,
        "batched": bc.batched,
        "run_config": plan.run_config_fingerprint,
        "run_overrides": json_safe(bc.run_overrides),
        "started": _now(),
        "finished": None,
        "status": "running",
        "subjects": subjects,
        "population": (plan.previous or {}).get("population"),
    }
    todo = [it for it in plan.items if it.action != "skip"]
    bar = tqdm(total=len(plan.items), initial=len(plan.items) - len(todo), desc="batch", unit="subject",
               file=sys.stderr, disable=None if progress else True, dynamic_ncols=True, leave=False)
    # Without a terminal (nohup, SLURM, a notebook's !facemorph) a line a round per subject (printed by the
    # workers, whose stderr is the batch's) and a line a finished subject, instead of the bar.
    lines = bool(progress) and not sys.stderr.isatty()
    ran: list[str] = []
    interrupted = False
    executor = None
    inflight: dict[Any, list[_Item]] = {}
    by_id = {it.subject.id: it for it in plan.items}

    def finish(rec: dict) -> None:
        sid = rec["id"]
        it = by_id[sid]
        r = subjects[sid]
        r.update({k: v for k, v in rec.items() if k != "id"})
        r["action"] = "resumed" if it.action == "resume" else "ran"
        if r["status"] != "failed":
            r.pop("error", None)
            (it.run_dir / "ERROR.json").unlink(missing_ok=True)
        if r["status"] != "done":
            r.pop("outputs", None)
        if r["status"] == "failed":
            err = r["error"]
            if not (it.run_dir.exists() and foreign_files(it.run_dir)):  # never write into a user's folder
                mark(it.run_dir)
                atomic_write_text(it.run_dir / "ERROR.json", json.dumps(json_safe(
                    {"id": sid, "status": "failed", "time": r.get("finished"), "host": r.get("host"), **err}),
                    indent=1) + "\n")
            log.error("subject %s failed: %s: %s", sid, err["type"], _one_line(err["message"]))
        elif r["status"] == "done":
            log.info("subject %s done in %.1f s%s", sid, r.get("time_s", 0.0),
                     f" (resumed after round {r['resumed_from_round']})" if r.get("resumed_from_round") else "")
        else:
            log.warning("subject %s interrupted", sid)
        ran.append(sid)
        bar.update(1)
        cts = _state_counts(subjects)
        if lines:
            print(f"batch: subject {sid} {r['status']} ({cts['done'] + cts['failed']}/{len(plan.items)})",
                  file=sys.stderr, flush=True)
        bar.set_postfix(done=cts["done"], failed=cts["failed"], refresh=False)

    signals = _Signals()
    failure: BaseException | None = None
    written = False
    with signals:
        try:
            if todo:  # before anything is written: an unreachable scheduler or a missing package stops here
                executor = (_LocalExecutor(bc.workers, bc.threads) if bc.executor == "local"
                            else _DaskExecutor(bc.workers, bc.threads, bc.scheduler, bc.at("scheduler")))
                log.info("executor: %s", executor.describe)
            _write_state(out, state)
            written = True
            if todo:
                B = bc.batched if bc.batched > 1 else 1
                groups = deque([todo[i:i + B] for i in range(0, len(todo), B)])
                while groups or inflight:
                    signals.check()
                    while groups and len(inflight) < executor.slots:
                        group = groups.popleft()
                        ready = []
                        for it in group:
                            why = None if it.action == "resume" else _clean_run_dir(it.run_dir)
                            if it.action == "resume":
                                (it.run_dir / "ERROR.json").unlink(missing_ok=True)
                            if why:
                                finish(_finished(it.subject.id, time.perf_counter(), _now(), exc=ConfigError(why)))
                            else:
                                ready.append(it)
                        if not ready:
                            continue
                        task = {
                            "config": plan.run_config, "threads": bc.threads, "token": lock.token,
                            "lock_file": str(lock.path), "batched": B > 1,
                            "lines": lines,
                            "subjects": [{"id": it.subject.id, "overrides": it.overrides, "run_dir": str(it.run_dir),
                                          "resume": it.action == "resume"} for it in ready],
                        }
                        fut = executor.submit(task)
                        inflight[fut] = ready
                        for it in ready:
                            subjects[it.subject.id].update(status="running", started=_now(), action="running")
                        _write_state(out, state)
                    signals.check()
                    done = [f for f in inflight if executor.done(f)]
                    if not done:
                        time.sleep(0.05)
                        continue
                    for f in done:
                        group = inflight.pop(f)
                        _collect(executor, f, group, finish)
                    _write_state(out, state)
        except KeyboardInterrupt as exc:
            interrupted = True
            log.warning("interrupted (%s): stopping %d running subject(s)", exc or "Ctrl-C",
                        sum(len(g) for g in inflight.values()))
            finished_now = {f: g for f, g in inflight.items() if executor is not None and executor.done(f)}
            if executor is not None:
                executor.stop([f for f in inflight if f not in finished_now])
            for f, group in inflight.items():
                if f in finished_now:
                    _collect(executor, f, group, finish)
                else:
                    for it in group:
                        finish({"id": it.subject.id, "status": "interrupted", "finished": _now()})
            inflight.clear()
            executor = None
        except BaseException as exc:  # the batch's own failure (not a subject's): stop, record, re-raise
            failure = exc
            if executor is not None:
                try:
                    executor.stop(list(inflight))
                except Exception:  # noqa: BLE001 - best effort
                    pass
                executor = None
            for group in inflight.values():
                for it in group:
                    finish({"id": it.subject.id, "status": "interrupted", "finished": _now()})
            inflight.clear()
        finally:
            if executor is not None:
                executor.close()
            bar.close()
        cts = _state_counts(subjects)
        state["finished"] = _now()
        state["counts"] = cts
        if failure is not None:
            if written:  # else the previous batch.json stays as it was
                state["status"] = "error"
                state["error"] = _error_record(failure)
                _write_state(out, state)
            raise failure
        if interrupted:
            state["status"] = "interrupted"
        else:
            state["status"] = {EXIT_DONE: "complete", EXIT_PARTIAL: "partial", EXIT_NONE_DONE: "failed"}[
                _exit_code(cts, len(plan.items))]
        _write_state(out, state)
        _write_summary(plan, state)
        if not interrupted and bc.population is not False:
            state["population"] = _population(plan, state)
            _write_state(out, state)
        log.info("batch %s: %s", state["status"], ", ".join(f"{v} {k}" for k, v in cts.items() if v))
        if interrupted:
            log.warning("interrupted: %d done, %d interrupted, %d pending; run the batch again to complete it",
                        cts["done"], cts["interrupted"], cts["pending"])
            raise KeyboardInterrupt("batch interrupted")
    return BatchResult(out, _exit_code(cts, len(plan.items)), cts, state, plan, ran,
                       [it.subject.id for it in plan.items if it.action == "skip"])


def _collect(executor, fut, group: list[_Item], finish: Callable[[dict], None]) -> None:
    """Record a finished future's subjects (a future that raised fails every subject of its group)."""
    try:
        recs = executor.result(fut)
    except KeyboardInterrupt:
        raise
    except BaseException as exc:  # noqa: BLE001 - a worker that died, a cancelled future, a scheduler error
        msg = (f"the worker process running it died ({type(exc).__name__}: {exc})"
               if type(exc).__name__ in ("BrokenProcessPool", "KilledWorker") else None)
        err = RuntimeError(msg) if msg else exc
        for it in group:
            finish(_finished(it.subject.id, time.perf_counter(), _now(), exc=err))
        return
    got = {r["id"]: r for r in recs}
    for it in group:
        finish(got.get(it.subject.id) or _finished(it.subject.id, time.perf_counter(), _now(),
                                                     exc=RuntimeError("the worker returned no record")))


# ------------------------------------------------------------------------------------------------ summary
_FIT_KEYS = ("rounds", "converged", "rms_initial", "rms_final", "max_final", "volume_change_percent", "min_jacobian",
             "evaluations", "fit_time_s")


def _scalar(v: Any) -> bool:
    return v is None or isinstance(v, (bool, int, float, str))


def flatten_metrics(m: Mapping) -> dict[str, Any]:
    """A run's ``metrics.json`` as one flat row: the fit's numbers, every structure's Table 1 entries
    (``host.initial_rms_mm``, ``zygomaticus.abs_volume_change_percent``, ...), registration, run time."""
    row: dict[str, Any] = {}
    fit = m.get("fit") or {}
    for k in _FIT_KEYS:
        if k in fit:
            row[k] = fit[k]
    for k, v in fit.items():
        if k not in row and _scalar(v):
            row[k] = v
    row["run_time_s"] = m.get("time_s")
    row["resumed_from_round"] = m.get("resumed_from_round")
    for name, s in (m.get("structures") or {}).items():
        for k, v in s.items():
            if k != "kind" and _scalar(v) and not isinstance(v, str):
                row[f"{name}.{k}"] = v
    reg = m.get("registration")
    if isinstance(reg, Mapping):
        for k, v in reg.items():
            if _scalar(v) and not isinstance(v, str):
                row[f"registration.{k}"] = v
    lm = m.get("landmarks")
    if isinstance(lm, Mapping):
        row["landmarks.rms_before_fit"] = lm.get("rms_before")
        row["landmarks.rms_after_fit"] = lm.get("rms_after")
        row["landmarks.used"] = len(lm.get("used") or [])
        row["landmarks.rejected"] = ";".join(lm.get("rejected") or [])
        row["landmarks.down_weighted"] = ";".join(lm.get("down_weighted") or [])
    return row


def _write_summary(plan: Plan, state: dict) -> None:
    out = plan.output
    rows = []
    for it in plan.items:
        sid = it.subject.id
        rec = state["subjects"][sid]
        err = rec.get("error") or {}
        row: dict[str, Any] = {"id": sid, "status": rec.get("status"),
                               "error": _one_line(f"{err['type']}: {err['message']}") if err else "",
                               "time_s": rec.get("time_s")}
        row.update({f"meta.{k}": v for k, v in (it.subject.meta or {}).items()})
        if rec.get("status") == "done":
            try:
                row.update(flatten_metrics(json.loads((it.run_dir / "metrics.json").read_text(encoding="utf-8"))))
            except (OSError, ValueError) as exc:
                log.warning("subject %s: cannot read metrics.json (%s)", sid, exc)
        rows.append(row)
    columns: list[str] = []
    for r in rows:
        columns += [k for k in r if k not in columns]
    stats = {}
    done = [r for r in rows if r["status"] == "done"]
    for col in columns:
        vals = [r[col] for r in done if isinstance(r.get(col), (int, float)) and not isinstance(r.get(col), bool)
                and r[col] == r[col]]
        if vals and col not in ("time_s",) and len(vals) == len(done):
            mean = sum(vals) / len(vals)
            var = sum((v - mean) ** 2 for v in vals) / (len(vals) - 1) if len(vals) > 1 else 0.0
            stats[col] = {"n": len(vals), "mean": mean, "std": var ** 0.5, "min": min(vals), "max": max(vals)}
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=columns, lineterminator="\n", extrasaction="ignore")
    w.writeheader()
    for r in rows:
        w.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in columns})
    atomic_write_text(out / "summary.csv", buf.getvalue())
    summary = {"batch": str(out), "generated": _now(), "status": state["status"], "counts": state.get("counts"),
               "columns": columns, "subjects": rows, "statistics": stats}
    atomic_write_text(out / "summary.json", json.dumps(json_safe(summary), indent=1, allow_nan=False) + "\n")


def _population(plan: Plan, state: dict) -> dict:
    """``facemorph.population.summarize`` on the done subjects (if that function exists), into OUTPUT/population."""
    subs = state["subjects"]
    done = {it.subject.id: it.run_dir for it in plan.items if subs[it.subject.id].get("status") == "done"}
    failed = {sid: dict(rec.get("error") or {}, status=rec.get("status")) for sid, rec in subs.items()
              if rec.get("status") != "done"}
    key = _digest({"subjects": {sid: (subs[sid].get("outputs") or {}).get("sha256") for sid in sorted(done)},
                   "options": plan.config.population})
    pop_dir = plan.output / "population"
    prev = (plan.previous or {}).get("population") or {}
    if not done:
        return {"ran": False, "reason": "no subject is done"}
    if prev.get("ran") and prev.get("key") == key and pop_dir.is_dir() and not any(it.action != "skip" for it in plan.items):
        log.info("population outputs are up to date")
        return prev
    try:
        mod = importlib.import_module(f"{__package__}.population")
        summarize = mod.summarize
    except (ImportError, AttributeError) as exc:
        log.info("population summary skipped: facemorph.population.summarize is not available (%s)", exc)
        return {"ran": False, "reason": f"facemorph.population.summarize is not available ({type(exc).__name__}: {exc})"}
    t0 = time.perf_counter()
    try:
        opts = dict(plan.config.population) if isinstance(plan.config.population, Mapping) else {}
        res = summarize(done, pop_dir, failed=failed, **opts)
    except Exception as exc:  # noqa: BLE001 - the subjects' results stand; the population step is recorded
        log.error("population summary failed: %s: %s", type(exc).__name__, _one_line(str(exc)))
        return {"ran": False, "error": _error_record(exc), "key": key}
    files = sorted(p.relative_to(plan.output).as_posix() for p in pop_dir.rglob("*") if p.is_file()) if pop_dir.is_dir() else []
    log.info("population summary of %d subjects in %s (%.1f s)", len(done), pop_dir, time.perf_counter() - t0)
    return {"ran": True, "dir": "population", "key": key, "subjects": sorted(done), "files": files,
            "time_s": time.perf_counter() - t0, "finished": _now(),
            "returned": sorted(map(str, res)) if isinstance(res, Mapping) else None}


# ------------------------------------------------------------------------------------------------ CLI
def format_summary(out: Path, limit: int = 50) -> str:
    """The batch's end table (from ``summary.json``): per subject its status, what this invocation did,
    rounds, data RMS before and after, landmark RMS after the fit, volume change and run time; the first
    ``limit`` subjects, then a count of the rest (all are in ``summary.csv``)."""
    try:
        summary = json.loads((Path(out) / "summary.json").read_text())
    except (OSError, ValueError):
        return ""

    def f(v, nd=3):
        return "—" if v is None or v == "" else (f"{v:.{nd}g}" if isinstance(v, (int, float)) else str(v))

    head = ["subject", "status", "rounds", "data RMS (mm)", "landmark RMS (mm)", "volume (%)", "time (s)"]
    rows = []
    for r in summary.get("subjects", [])[:limit]:
        rounds = r.get("rounds")
        conv = "" if rounds in (None, "") else ("" if r.get("converged") else " (not converged)")
        rms = "—" if r.get("rms_final") in (None, "") else f"{f(r.get('rms_initial'))} → {f(r.get('rms_final'))}"
        status = str(r.get("status", ""))
        if r.get("resumed_from_round"):
            status += f" (resumed after {r['resumed_from_round']})"
        rows.append([str(r.get("id")), status, f(rounds) + conv, rms, f(r.get("landmarks.rms_after_fit")),
                     f(r.get("volume_change_percent"), 2), f(r.get("run_time_s") or r.get("time_s"), 3)])
    w = [max(len(h), *(len(x[i]) for x in rows)) if rows else len(h) for i, h in enumerate(head)]
    lines = ["  ".join(h.ljust(w[i]) for i, h in enumerate(head)).rstrip()]
    lines += ["  ".join(c.ljust(w[i]) for i, c in enumerate(x)).rstrip() for x in rows]
    more = len(summary.get("subjects", [])) - limit
    if more > 0:
        lines.append(f"... and {more} more (summary.csv)")
    return "\n".join(lines) + "\n"


def cli_batch(args) -> int:
    """``facemorph batch CONFIG [key=value ...] [--dry-run] [-q | -v]`` (see :mod:`facemorph.cli`)."""
    quiet = bool(getattr(args, "quiet", False))
    overrides = list(getattr(args, "overrides", None) or ())
    if getattr(args, "threads", None) is not None:
        overrides.append(f"threads={args.threads}")
    if getattr(args, "dry_run", False):
        print(format_plan(plan_batch(args.config, overrides)), end="")
        return 0
    res = run_batch(args.config, overrides, progress=not quiet)
    if quiet:
        print(res.output)
        return res.exit_code
    c = res.counts
    print(f"{res.output}: {c['done']} done ({len(res.skipped)} skipped as up to date), {c['failed']} failed"
          + (f", {c['interrupted']} interrupted" if c.get("interrupted") else "")
          + f"; summary {res.output / 'summary.csv'}")
    print(format_summary(res.output), end="")
    for sid, err in res.failed.items():
        print(f"  failed {sid}: {_one_line(str(err.get('type', 'error')) + ': ' + str(err.get('message', '')), 200)}")
    pop = res.state.get("population") or {}
    if pop.get("ran"):
        print(f"  population: {res.output / 'population'}")
    return res.exit_code
