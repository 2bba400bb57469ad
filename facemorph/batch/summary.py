"""The end of a batch: ``summary.csv`` / ``summary.json`` (one row a subject), the population outputs, and the
table printed at the end (:func:`format_summary`)."""

from __future__ import annotations

import csv
import importlib
import io
import json
import logging
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from ..io.atomic import atomic_write_text, json_safe
from .plan import Plan, digest
from .records import error_record, now, one_line

log = logging.getLogger(__package__)  # facemorph.batch: the one logger of the batch (batch.log)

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


def _summary_rows(plan: Plan, state: dict) -> list[dict[str, Any]]:
    """One row a subject: id, status, the error in one line, time, ``meta.*``, and a done one's metrics."""
    rows = []
    for it in plan.items:
        sid = it.subject.id
        rec = state["subjects"][sid]
        err = rec.get("error") or {}
        row: dict[str, Any] = {"id": sid, "status": rec.get("status"),
                               "error": one_line(f"{err['type']}: {err['message']}") if err else "",
                               "time_s": rec.get("time_s")}
        row.update({f"meta.{k}": v for k, v in (it.subject.meta or {}).items()})
        if rec.get("status") == "done":
            try:
                row.update(flatten_metrics(json.loads((it.run_dir / "metrics.json").read_text(encoding="utf-8"))))
            except (OSError, ValueError) as exc:
                log.warning("subject %s: cannot read metrics.json (%s)", sid, exc)
        rows.append(row)
    return rows


def _statistics(rows: list[dict[str, Any]], columns: list[str]) -> dict[str, dict]:
    """Mean, std, min and max of each numeric column that every done subject has (but ``time_s``)."""
    stats = {}
    done = [r for r in rows if r["status"] == "done"]
    for col in columns:
        vals = [r[col] for r in done if isinstance(r.get(col), (int, float)) and not isinstance(r.get(col), bool)
                and r[col] == r[col]]
        if vals and col not in ("time_s",) and len(vals) == len(done):
            mean = sum(vals) / len(vals)
            var = sum((v - mean) ** 2 for v in vals) / (len(vals) - 1) if len(vals) > 1 else 0.0
            stats[col] = {"n": len(vals), "mean": mean, "std": var ** 0.5, "min": min(vals), "max": max(vals)}
    return stats


def write_summary(plan: Plan, state: dict) -> None:
    """``OUTPUT/summary.csv`` and ``summary.json`` (the rows, and statistics over the done subjects)."""
    out = plan.output
    rows = _summary_rows(plan, state)
    columns: list[str] = []
    for r in rows:
        columns += [k for k in r if k not in columns]
    stats = _statistics(rows, columns)
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=columns, lineterminator="\n", extrasaction="ignore")
    w.writeheader()
    for r in rows:
        w.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in columns})
    atomic_write_text(out / "summary.csv", buf.getvalue())
    summary = {"batch": str(out), "generated": now(), "status": state["status"], "counts": state.get("counts"),
               "columns": columns, "subjects": rows, "statistics": stats}
    atomic_write_text(out / "summary.json", json.dumps(json_safe(summary), indent=1, allow_nan=False) + "\n")


def population(plan: Plan, state: dict) -> dict:
    """``facemorph.population.summarize`` on the done subjects (if that function exists), into OUTPUT/population."""
    subs = state["subjects"]
    done = {it.subject.id: it.run_dir for it in plan.items if subs[it.subject.id].get("status") == "done"}
    failed = {sid: dict(rec.get("error") or {}, status=rec.get("status")) for sid, rec in subs.items()
              if rec.get("status") != "done"}
    key = digest({"subjects": {sid: (subs[sid].get("outputs") or {}).get("sha256") for sid in sorted(done)},
                  "options": plan.config.population})
    pop_dir = plan.output / "population"
    prev = (plan.previous or {}).get("population") or {}
    if not done:
        return {"ran": False, "reason": "no subject is done"}
    if prev.get("ran") and prev.get("key") == key and pop_dir.is_dir() and not any(it.action != "skip" for it in plan.items):
        log.info("population outputs are up to date")
        return prev
    try:
        mod = importlib.import_module("..population", __package__)
        summarize = mod.summarize
    except (ImportError, AttributeError) as exc:
        log.info("population summary skipped: facemorph.population.summarize is not available (%s)", exc)
        return {"ran": False, "reason": f"facemorph.population.summarize is not available ({type(exc).__name__}: {exc})"}
    t0 = time.perf_counter()
    try:
        opts = dict(plan.config.population) if isinstance(plan.config.population, Mapping) else {}
        res = summarize(done, pop_dir, failed=failed, **opts)
    except Exception as exc:  # noqa: BLE001 - the subjects' results stand; the population step is recorded
        log.error("population summary failed: %s: %s", type(exc).__name__, one_line(str(exc)))
        return {"ran": False, "error": error_record(exc), "key": key}
    files = sorted(p.relative_to(plan.output).as_posix() for p in pop_dir.rglob("*") if p.is_file()) if pop_dir.is_dir() else []
    log.info("population summary of %d subjects in %s (%.1f s)", len(done), pop_dir, time.perf_counter() - t0)
    return {"ran": True, "dir": "population", "key": key, "subjects": sorted(done), "files": files,
            "time_s": time.perf_counter() - t0, "finished": now(),
            "returned": sorted(map(str, res)) if isinstance(res, Mapping) else None}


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
