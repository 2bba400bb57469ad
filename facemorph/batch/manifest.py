"""The manifest: the batch's subjects from a CSV or YAML file, every problem found before anything runs."""

from __future__ import annotations

import csv
import difflib
import io
import os
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from ..config import ConfigError, load_yaml
from ..errors import FileFormatError, ManifestError
from ..runs.config import (
    LANDMARK_WORDS,
    expand_path,
    expand_path_value,
    flatten,
    is_path_key,
)
from .config import FREE_MAPPINGS, reserved_by, unknown_key

_ID = re.compile(r"[A-Za-z0-9_.-]+")
_COLUMNS = ("id", "scan", "landmarks")  # a CSV manifest's own columns (the others are run keys and meta.*)


@dataclass(frozen=True)
class Subject:
    """One row of the manifest: paths absolute, ``overrides`` dotted run keys, ``where`` ``"file:line"``."""

    id: str
    scan: str
    landmarks: str | None = None
    overrides: dict = field(default_factory=dict)
    meta: dict = field(default_factory=dict)
    where: str = ""


class RunKeys:
    """The dotted keys of a run config (to check manifest columns and override keys)."""

    def __init__(self, run_cfg) -> None:
        from ..runs.config import config_to_dict

        self.tree = config_to_dict(run_cfg)
        self.flat = list(flatten(self.tree))

    def check(self, key: str) -> str | None:
        """None when ``key`` is a run-config key a manifest may set, else the reason."""
        r = reserved_by(key)
        if r:
            return (f"{key!r} is set by the batch for every subject (use the id/scan/landmarks columns)"
                    if r != "include" else "include cannot be set per subject")
        node: Any = self.tree
        parts = key.split(".")
        if not all(parts):
            return f"bad key {key!r}"
        for i, part in enumerate(parts):
            prefix = ".".join(parts[:i])
            if prefix in FREE_MAPPINGS and i == len(parts) - 1:
                return None
            if not isinstance(node, Mapping) or part not in node:
                close = difflib.get_close_matches(key, self.flat, n=3, cutoff=0.6)
                return f"unknown run-config key {key!r}" + (f"; did you mean {' or '.join(close)}?" if close else "")
            node = node[part]
        return None


def _resolve_override_paths(ov: Mapping[str, Any], base: Path) -> dict[str, Any]:
    """A subject's overrides with their input paths (:data:`facemorph.runs.config.PATH_KEYS`) made absolute
    against the manifest's folder."""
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
    """The subjects of a CSV or YAML manifest (see docs/batch.md), checked; ``run_cfg`` (a RunConfig)
    checks the override keys.

    Raises:
        ManifestError: every problem found (each as ``file:line: reason``; a ConfigError and a FileFormatError).
        ConfigError: not a .csv or .yaml file. FileNotFoundError.
    """
    p = Path(path).absolute()
    if not p.is_file():
        raise FileNotFoundError(2, "no such manifest", str(p))
    keys = RunKeys(run_cfg) if run_cfg is not None else None
    errors: list[str] = []
    suffix = p.suffix.lower()
    if suffix == ".csv":
        subjects = _read_csv_manifest(p, keys, errors)
    elif suffix in (".yaml", ".yml"):
        subjects = _read_yaml_manifest(p, keys, errors)
    else:
        raise ConfigError(f"{p}: a manifest must be .csv or .yaml/.yml, got {suffix or 'no suffix'!r}")
    seen: dict[str, Subject] = {}
    for s in subjects:
        k = s.id.lower()  # ids name directories, and some file systems ignore case
        if k in seen:
            first = seen[k]
            case = f" as {first.id!r}; ids must differ in more than case" if first.id != s.id else ""
            errors.append(f"{s.where}: subject id {s.id!r} appears twice (duplicate id {s.id!r}, first at "
                          f"{first.where}{case})")
        else:
            seen[k] = s
    if not subjects and not errors:
        errors.append(f"{p}: no subjects")
    if errors:
        raise ManifestError(p, errors)
    return subjects


# ------------------------------------------------------------------------------------------------ CSV
def _csv_header(header: list[str], at: str, keys: RunKeys | None, errors: list[str]) -> bool:
    """Check a CSV manifest's header (``at``: its ``file:line``); False (with the problems in ``errors``) when
    it is unusable."""
    bad = False
    missing = [need for need in ("id", "scan") if need not in header]
    if missing:
        errors.append(f"{at}: the header must name the columns id and scan (id,scan[,landmarks][,run keys...]); "
                      f"no {' or '.join(map(repr, missing))} column in {','.join(header)}")
        bad = True
    for i, h in enumerate(header):
        if not h:
            errors.append(f"{at}: column {i + 1} has no name")
            bad = True
        elif header.index(h) != i:
            errors.append(f"{at}: column {h!r} appears twice")
            bad = True
        elif h not in _COLUMNS and not h.startswith("meta.") and keys is not None:
            why = keys.check(h)
            if why:
                errors.append(f"{at}: column {h!r}: {why}")
                bad = True
    return not bad


def _csv_subject(rec: dict[str, str], where: str, base: Path, errors: list[str]) -> Subject | None:
    """One CSV row (``{column: cell}``) as a subject, or None with its problems in ``errors``."""
    why = _check_id(rec["id"])
    if why:
        errors.append(f"{where}: {why}")
        return None
    if not rec["scan"]:
        errors.append(f"{where}: subject {rec['id']!r}: the scan cell is empty")
        return None
    ov, meta = {}, {}
    for h, c in rec.items():
        if h in _COLUMNS or c == "":
            continue
        try:
            v = yaml.safe_load(c)
        except Exception as exc:  # noqa: BLE001 - yaml's errors
            errors.append(f"{where}: column {h!r}: {c!r} is not a valid value ({getattr(exc, 'problem', exc)})")
            continue
        if h.startswith("meta."):
            meta[h[5:]] = v
        else:
            ov[h] = v
    return Subject(rec["id"], expand_path(rec["scan"], base),
                   expand_path(rec["landmarks"], base) if rec.get("landmarks") else None,
                   _resolve_override_paths(ov, base), meta, where)


def _read_csv_manifest(p: Path, keys: RunKeys | None, errors: list[str]) -> list[Subject]:
    try:
        text = p.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError as exc:
        raise FileFormatError(p, None, f"not UTF-8 text: {exc}") from None
    reader = csv.reader(io.StringIO(text, newline=""), skipinitialspace=True)
    header: list[str] | None = None
    subjects: list[Subject] = []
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
                if not _csv_header(header, f"{p}:{line}", keys, errors):
                    return []
                continue
            if len(cells) != len(header):
                errors.append(f"{p}:{line}: expected {len(header)} cells ({','.join(header)}), got {len(cells)}")
                continue
            s = _csv_subject(dict(zip(header, cells)), f"{p}:{line}", p.parent, errors)
            if s is not None:
                subjects.append(s)
    except csv.Error as exc:
        errors.append(f"{p}:{reader.line_num}: malformed CSV: {exc}")
    if header is None and not errors:
        errors.append(f"{p}:1: no header (id,scan[,landmarks][,run keys...])")
    return subjects


# ------------------------------------------------------------------------------------------------ YAML
def _yaml_subject(p: Path, i: int, item: Any, keys: RunKeys | None, errors: list[str]) -> Subject | None:
    """Subject ``i`` (0-based) of a YAML manifest, or None with its problems in ``errors``."""
    line = getattr(item, "line", None) or "?"
    where = f"{p}:{line}"
    if not isinstance(item, Mapping):
        errors.append(f"{where}: subject {i + 1} must be a mapping {{id, scan, landmarks, overrides}}, got {item!r}")
        return None
    lines = getattr(item, "lines", {})
    known = ("id", "scan", "landmarks", "overrides", "meta")
    n = len(errors)
    for k in item:
        if k not in known:
            errors.append(str(unknown_key(str(k), known, f"{p}:{lines.get(k, line)}", "subject key")))
    why = _check_id(item.get("id"))
    if why:
        errors.append(f"{where}: {why}")
    scan = item.get("scan")
    if not isinstance(scan, str) or not scan:
        errors.append(f"{p}:{lines.get('scan', line)}: subject {item.get('id')!r}: scan must be a file name, got {scan!r}")
    lm = item.get("landmarks")
    if lm is not None and not isinstance(lm, str):
        errors.append(f"{p}:{lines.get('landmarks', line)}: landmarks must be a file name or null, got {lm!r}")
    ov = item.get("overrides") or {}
    meta = item.get("meta") or {}
    if not isinstance(ov, Mapping):
        errors.append(f"{p}:{lines.get('overrides', line)}: overrides must be a mapping of dotted run keys, got {ov!r}")
        ov = {}
    if not isinstance(meta, Mapping):
        errors.append(f"{p}:{lines.get('meta', line)}: meta must be a mapping, got {meta!r}")
        meta = {}
    flat_ov = flatten(ov, stop=FREE_MAPPINGS)
    olines = getattr(ov, "lines", {})
    if keys is not None:
        for k in flat_ov:
            why = keys.check(k)
            if why:
                errors.append(f"{p}:{olines.get(k.split('.')[0], lines.get('overrides', line))}: {why}")
    if len(errors) > n:
        return None
    assert isinstance(scan, str)  # checked above: an error was recorded otherwise
    return Subject(item["id"], expand_path(scan, p.parent), expand_path(lm, p.parent) if lm else None,
                   _resolve_override_paths(flat_ov, p.parent), dict(meta), where)


def _read_yaml_manifest(p: Path, keys: RunKeys | None, errors: list[str]) -> list[Subject]:
    data = load_yaml(p, "manifest")
    if isinstance(data, Mapping) and set(data) == {"subjects"}:
        data = data["subjects"]
    if not isinstance(data, list):
        raise ConfigError(f"{p}:1: a YAML manifest must be a list of subjects ({{id, scan, landmarks, overrides}}), "
                          f"got {type(data).__name__}")
    subjects = []
    for i, item in enumerate(data):
        s = _yaml_subject(p, i, item, keys, errors)
        if s is not None:
            subjects.append(s)
    return subjects
