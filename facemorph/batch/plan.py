"""What a batch invocation does per subject and why: digests of inputs and outputs, the config fingerprint,
the state file (``batch.json``), and the run / resume / skip decisions (:func:`plan_batch`)."""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..config import ConfigError
from ..io.atomic import atomic_write_text, json_safe
from ..runs import checkpoint_round
from ..runs.config import LANDMARK_WORDS, PATH_KEYS, flatten
from ..runs.rundir import RUN_LOCK, is_temp
from .config import FREE_MAPPINGS, BatchConfig, load_batch_config, load_run_config
from .manifest import Subject, read_manifest
from .records import one_line

STATE_VERSION = 1

#: Run-config keys left out of a subject's config fingerprint: where it writes, and its input paths (their
#: content is hashed instead). ``model.landmarks`` stays in (its path as well as its content counts): the
#: fingerprint's sha256 is recorded in every ``batch.json``, and leaving out one more key would make every
#: recorded subject of every earlier batch look changed (and run again).
_UNHASHED_KEYS = ("output.dir", "output.overwrite",
                  *(k.removesuffix(".*") for k in PATH_KEYS if k != "model.landmarks"))

#: Run-config keys whose change alone lets a subject resume from its checkpoint (run.RESUMABLE_KEYS).
_STOPPING_KEYS = ("fit.max_outer", "fit.tol", "fit.decrease_tol")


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


def output_digests(run_dir: Path) -> dict:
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


def digest(obj: Any) -> str:
    """sha256 of ``obj`` as sorted JSON."""
    return hashlib.sha256(json.dumps(json_safe(obj), sort_keys=True, default=str).encode()).hexdigest()


# ------------------------------------------------------------------------------------------------ state
def read_state(path: Path) -> tuple[dict | None, str | None]:
    """``batch.json`` (None when there is none), and a note when it is unreadable (then None too)."""
    if not path.exists():
        return None, None
    why = "not a batch state"
    try:
        state = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        state, why = None, str(exc)
    if not isinstance(state, dict) or not isinstance(state.get("subjects"), dict):
        return None, f"{path} is unreadable ({why}); every subject will be run again"
    return state, None


def write_state(out: Path, state: dict) -> None:
    """``OUTPUT/batch.json``, atomically."""
    atomic_write_text(out / "batch.json", json.dumps(json_safe(state), indent=1, allow_nan=False) + "\n")


# ------------------------------------------------------------------------------------------------ planning
@dataclass
class Item:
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
    items: list[Item]
    previous: dict | None
    run_config_fingerprint: dict
    notes: list[str] = field(default_factory=list)

    def counts(self) -> dict[str, int]:
        out = {"run": 0, "resume": 0, "skip": 0}
        for it in self.items:
            out[it.action] += 1
        return out


def _fingerprint(cfg) -> dict:
    """The flattened resolved run config that decides a subject's results: all but :data:`_UNHASHED_KEYS`."""
    from ..runs.config import config_to_dict

    flat = flatten(config_to_dict(cfg), stop=FREE_MAPPINGS)
    out = {k: v for k, v in flat.items()
           if k not in _UNHASHED_KEYS and not any(k.startswith(d + ".") for d in _UNHASHED_KEYS)}
    rl = getattr(cfg.registration, "model_landmarks", None)
    if rl in LANDMARK_WORDS:
        out["registration.model_landmarks"] = rl
    return json_safe(out)


def _inputs(cfg, subject: Subject, cache: dict) -> dict:
    from ..runs.config import input_paths

    def dig(p):
        if p not in cache:
            cache[p] = _file_digest(p)
        return cache[p]

    files: dict[str, str] = {}
    for key, p in input_paths(cfg):
        if key in ("scan.path", "scan.landmarks"):
            continue
        files[key if key not in files else f"{key}[{len(files)}]"] = dig(p)
    fp = _fingerprint(cfg)
    return {
        "scan": dig(subject.scan),
        "landmarks": dig(subject.landmarks),
        "files": files,
        "config_sha256": digest(fp),
        "overrides": json_safe(dict(subject.overrides)),
    }


def _changed_keys(old: Mapping, new: Mapping, old_run: Mapping | None, new_run: Mapping) -> set[str]:
    """The run-config keys that differ between two records (the batch's run config and the subject's
    overrides), but where the subject writes."""
    keys = set()
    if old_run is not None:
        keys |= {k for k in set(old_run) | set(new_run) if old_run.get(k) != new_run.get(k)}
    oo, no = old.get("overrides") or {}, new.get("overrides") or {}
    keys |= {k for k in set(oo) | set(no) if oo.get(k) != no.get(k)}
    return keys - {"output.dir", "output.overwrite"}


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
        keys = _changed_keys(old, new, old_run, new_run)
        out.append("config changed" + (f" ({', '.join(sorted(keys)[:6])}{', ...' if len(keys) > 6 else ''})" if keys else ""))
    return out


def _stopping_only(old: Mapping | None, new: Mapping, old_run: Mapping | None, new_run: Mapping) -> list[str] | None:
    """The changed run-config keys when every change between two records is one of :data:`_STOPPING_KEYS`
    (in the batch's run config or the subject's overrides) and the inputs are the same; else None."""
    if not old or old_run is None:
        return None
    if any(c != "config changed" and not c.startswith("config changed (") for c in
           _changed_inputs(old, new, old_run, new_run)):
        return None
    keys = _changed_keys(old, new, old_run, new_run)
    return sorted(keys) if keys and keys <= set(_STOPPING_KEYS) else None


def _decide_unrecorded(item: Item, no_resume: bool) -> None:
    """A subject that ``batch.json`` does not know: run it, or resume its checkpoint."""
    d = item.run_dir
    if (d / "DONE").exists():
        item.action, item.reason = "run", "outputs of unknown provenance (not in batch.json)"
        return
    r = checkpoint_round(d)
    if r is not None and not (d / "FAILED").exists() and not no_resume:
        item.action, item.reason = "resume", f"not in batch.json; resuming its checkpoint (round {r})"
    else:
        item.action, item.reason = "run", "new"


def _decide(item: Item, prev: Mapping | None, prev_run: Mapping | None, run_fp: Mapping, no_resume: bool) -> None:
    d = item.run_dir
    if prev is None:
        _decide_unrecorded(item, no_resume)
        return
    status = prev.get("status")
    changed = _changed_inputs(prev.get("inputs"), item.inputs, prev_run, run_fp)
    keys = _stopping_only(prev.get("inputs"), item.inputs, prev_run, run_fp) if changed else None
    if keys and status in ("done", "running", "interrupted", "pending") and not no_resume:
        # Only the round budget or the stopping tolerances changed: the run goes on from its checkpoint (a
        # finished one too: it continues if it has not converged under the new settings).
        r = checkpoint_round(d)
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
        why = one_line(f"{err.get('type', 'error')}: {err.get('message', '')}", 160)
        item.action, item.reason = "run", f"failed before ({why})" + (f"; inputs changed: {', '.join(changed)}" if changed else "")
        return
    labels: dict[Any, str] = {"running": "interrupted (its batch stopped)", "interrupted": "interrupted",
                              "pending": "pending"}
    what = labels.get(status, f"status {status!r}")
    r = checkpoint_round(d)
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


def plan_batch(config: BatchConfig | str | os.PathLike, overrides: Sequence[str] | Mapping[str, Any] = ()) -> Plan:
    """Read and check the batch config, its run config and the manifest; decide per subject whether to run,
    resume or skip it and why (nothing is written).

    Raises:
        ConfigError, FileFormatError, FileNotFoundError: a bad batch config or manifest (exit code 2).
    """
    from ..runs.config import with_overrides

    bc = config if isinstance(config, BatchConfig) else load_batch_config(config, overrides)
    if bc.subjects is None or bc.output is None:  # load_batch_config requires the one and fills in the other
        raise ConfigError(f"{bc.source or 'batch config'}: subjects and output must be set")
    no_resume = False
    run_cfg = load_run_config(bc)
    try:
        subjects = read_manifest(bc.subjects, run_cfg)
    except FileNotFoundError as exc:
        raise ConfigError(f"{bc.at('subjects')}: subjects: no such manifest {exc.filename}") from None
    out = Path(bc.output)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"{bc.at('output')}: output {out} exists and is not a directory")
    state, note = read_state(out / "batch.json")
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
            errors.append(f"{s.where}: subject {s.id!r}: {str(exc).removeprefix('command line: ')}")
            continue
        item = Item(s, cfg, ov, _inputs(cfg, s, cache), d)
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
