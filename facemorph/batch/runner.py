"""Running a batch (:func:`run_batch`): the lock, the log, the signals, the loop that submits the subjects and
records each as it ends, and what a stop or a failure of the batch itself leaves behind."""

from __future__ import annotations

import json
import logging
import os
import signal
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..config import ConfigError
from ..io.atomic import atomic_write_text, json_safe
from ..runs import LoggerTakeover
from ..runs.rundir import DirLock, foreign_files, mark, prepare_dir
from .config import BatchConfig
from .executors import Executor, make_executor
from .plan import STATE_VERSION, Item, Plan, plan_batch, write_state
from .records import error_record, now, one_line
from .summary import population, write_summary
from .worker import finished

log = logging.getLogger(__package__)  # facemorph.batch: the one logger of the batch (batch.log)

EXIT_DONE, EXIT_CONFIG, EXIT_PARTIAL, EXIT_NONE_DONE, EXIT_INTERRUPTED = 0, 2, 4, 5, 130
#: The batch's exit codes and their meaning.
EXIT_CODES = {
    EXIT_DONE: "every subject done",
    EXIT_CONFIG: "a bad batch config or manifest (nothing was run)",
    EXIT_PARTIAL: "partial: some subjects done, some failed",
    EXIT_NONE_DONE: "no subject done",
    EXIT_INTERRUPTED: "interrupted (Ctrl-C / SIGTERM): rerun to complete",
}
_STATUSES = ("done", "failed", "interrupted", "pending", "running")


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
        path.parent.mkdir(parents=True, exist_ok=True)
        self.file = logging.FileHandler(path, mode="a", encoding="utf-8")
        self.file.setLevel(logging.INFO)
        self.file.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
        self.taken = LoggerTakeover(log)
        log.addHandler(self.file)

    def close(self) -> None:
        self.taken.release(self.file)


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

    def _note(self, signum, frame):
        self.requested = signal.Signals(signum).name

    def check(self) -> None:
        if self.requested:
            raise KeyboardInterrupt(self.requested)

    def __exit__(self, *exc) -> None:
        if self.active:
            for sig, h in self.saved.items():
                signal.signal(sig, h if h is not None else signal.SIG_DFL)


def _clean_run_dir(d: Path) -> str | None:
    """Make a subject directory ready for a fresh run (:func:`facemorph.runs.rundir.prepare_dir`: marked, facemorph's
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
    report: Callable[[str], None] | None = None,
    on_round: Callable[[str, dict], None] | None = None,
) -> BatchResult:
    """Run a batch (see docs/batch.md): plan it, run every subject that needs it, write ``batch.json``
    after each, then the summary and the population outputs.

    With ``progress`` a bar shows on a terminal; without one (nohup, SLURM) ``report`` gets a line a finished
    subject and ``on_round(subject id, round record)`` is called in the workers after every round (so it
    must pickle: a module-level function). The CLI passes both; they print.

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
        return _execute(plan, progress, lock, report, on_round)
    finally:
        blog.close()
        lock.release()  # runs of this batch still going anywhere stop after their current round


def _execute(plan: Plan, progress: bool, lock: DirLock, report=None, on_round=None) -> BatchResult:
    b = _Batch(plan, progress, lock, report, on_round)
    with _Signals() as signals:
        failure: BaseException | None = None
        try:
            b.start()
            b.loop(signals)
        except KeyboardInterrupt as exc:
            b.interrupt(exc)
        except BaseException as exc:  # noqa: BLE001 - the batch's own failure (not a subject's): stop, record, re-raise
            failure = exc
            b.abandon()
        finally:
            b.close()
        return b.conclude(failure)


def _initial_records(plan: Plan) -> dict[str, dict]:
    """Each subject's record in the new ``batch.json``: a skipped one's previous record (checked now), else
    pending with its inputs and why it runs."""
    prev = (plan.previous or {}).get("subjects", {})
    subjects: dict[str, dict] = {}
    for it in plan.items:
        sid = it.subject.id
        if it.action == "skip":
            rec = dict(prev[sid])
            rec.update(action="skipped", reason=it.reason, checked=now(), where=it.subject.where)
            log.info("skip %s: %s", sid, it.reason)
        else:
            rec = {"status": "pending", "action": "pending", "reason": it.reason, "run_dir": f"subjects/{sid}",
                   "where": it.subject.where, "inputs": it.inputs, "meta": it.subject.meta}
            if sid in prev:
                rec["previous"] = {k: prev[sid].get(k) for k in ("status", "finished") if k in prev[sid]}
            log.info("%s %s: %s", "resume" if it.action == "resume" else "run", sid, it.reason)
        rec["meta"] = it.subject.meta
        subjects[sid] = rec
    return subjects


def _initial_state(plan: Plan, subjects: dict[str, dict]) -> dict:
    bc = plan.config
    return {
        "version": STATE_VERSION,
        "config": bc.source,
        "manifest": bc.subjects,
        "output": str(plan.output),
        "executor": bc.executor,
        "scheduler": bc.scheduler,
        "workers": bc.workers,
        "threads": bc.threads,
        "batched": bc.batched,
        "run_config": plan.run_config_fingerprint,
        "run_overrides": json_safe(bc.run_overrides),
        "started": now(),
        "finished": None,
        "status": "running",
        "subjects": subjects,
        "population": (plan.previous or {}).get("population"),
    }


class _Batch:
    """One invocation's bookkeeping: the state it writes (``batch.json``), the groups of subjects in flight on
    the executor, the progress shown; :func:`_execute` drives it."""

    def __init__(self, plan: Plan, progress: bool, lock: DirLock, report=None, on_round=None) -> None:
        from tqdm import tqdm

        self.plan, self.lock = plan, lock
        self.bc, self.out = plan.config, plan.output
        c = plan.counts()
        log.info("batch %s: %d subjects -> %s; run %d, resume %d, skip %d", self.bc.source, len(plan.items),
                 self.out, c["run"], c["resume"], c["skip"])
        for n in plan.notes:
            log.warning("%s", n)
        self.subjects = _initial_records(plan)
        self.state = _initial_state(plan, self.subjects)
        self.todo = [it for it in plan.items if it.action != "skip"]
        self.bar = tqdm(total=len(plan.items), initial=len(plan.items) - len(self.todo), desc="batch",
                        unit="subject", file=sys.stderr, disable=None if progress else True, dynamic_ncols=True,
                        leave=False)
        # Without a terminal (nohup, SLURM, a notebook's !facemorph) a line a round per subject (on_round, called
        # in the workers, whose stderr is the batch's) and a line a finished subject (report), instead of the bar.
        self.lines = bool(progress) and not sys.stderr.isatty()
        self.report, self.on_round = report, on_round
        self.ran: list[str] = []
        self.interrupted = False
        self.written = False
        self.executor: Executor | None = None  # started by start() when there is something to run
        self.inflight: dict[Any, list[Item]] = {}
        self.by_id = {it.subject.id: it for it in plan.items}

    def finish(self, rec: dict) -> None:
        """Record a subject's end (a worker's record, or one made here) in the state, its directory and the log."""
        sid = rec["id"]
        it = self.by_id[sid]
        r = self.subjects[sid]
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
            log.error("subject %s failed: %s: %s", sid, err["type"], one_line(err["message"]))
        elif r["status"] == "done":
            log.info("subject %s done in %.1f s%s", sid, r.get("time_s", 0.0),
                     f" (resumed after round {r['resumed_from_round']})" if r.get("resumed_from_round") else "")
        else:
            log.warning("subject %s interrupted", sid)
        self.ran.append(sid)
        self.bar.update(1)
        cts = _state_counts(self.subjects)
        if self.lines and self.report is not None:
            self.report(f"batch: subject {sid} {r['status']} ({cts['done'] + cts['failed']}/{len(self.plan.items)})")
        self.bar.set_postfix(done=cts["done"], failed=cts["failed"], refresh=False)

    def start(self) -> None:
        """Start the executor (before anything is written: an unreachable scheduler or a missing package stops
        here), then write the first ``batch.json``."""
        if self.todo:
            self.executor = make_executor(self.bc)
            log.info("executor: %s", self.executor.describe)
        write_state(self.out, self.state)
        self.written = True

    def loop(self, signals: _Signals) -> None:
        """Submit the groups of subjects as slots free up, record each as it ends; until none is left."""
        if not self.todo:
            return
        assert self.executor is not None, "start() comes first"
        B = max(1, self.bc.batched)
        groups = deque([self.todo[i:i + B] for i in range(0, len(self.todo), B)])
        while groups or self.inflight:
            signals.check()
            while groups and len(self.inflight) < self.executor.slots:
                self._submit(groups.popleft(), B)
            signals.check()
            done = [f for f in self.inflight if self.executor.done(f)]
            if not done:
                time.sleep(0.05)
                continue
            for f in done:
                _collect(self.executor, f, self.inflight.pop(f), self.finish)
            write_state(self.out, self.state)

    def _submit(self, group: list[Item], B: int) -> None:
        ready = []
        for it in group:
            why = None if it.action == "resume" else _clean_run_dir(it.run_dir)
            if it.action == "resume":
                (it.run_dir / "ERROR.json").unlink(missing_ok=True)
            if why:
                self.finish(finished(it.subject.id, time.perf_counter(), now(), exc=ConfigError(why)))
            else:
                ready.append(it)
        if not ready:
            return
        task = {
            "config": self.plan.run_config, "threads": self.bc.threads, "token": self.lock.token,
            "lock_file": str(self.lock.path), "batched": B > 1,
            "on_round": self.on_round if self.lines else None,
            "subjects": [{"id": it.subject.id, "overrides": it.overrides, "run_dir": str(it.run_dir),
                          "resume": it.action == "resume"} for it in ready],
        }
        assert self.executor is not None, "start() comes first"
        fut = self.executor.submit(task)
        self.inflight[fut] = ready
        for it in ready:
            self.subjects[it.subject.id].update(status="running", started=now(), action="running")
        write_state(self.out, self.state)

    def interrupt(self, exc: KeyboardInterrupt) -> None:
        """Ctrl-C or SIGTERM: stop the executor; the subjects that had just ended are recorded as they ended,
        the others as interrupted."""
        self.interrupted = True
        ex, inflight = self.executor, self.inflight
        log.warning("interrupted (%s): stopping %d running subject(s)", exc or "Ctrl-C",
                    sum(len(g) for g in inflight.values()))
        finished_now = {f: g for f, g in inflight.items() if ex is not None and ex.done(f)}
        if ex is not None:
            ex.stop([f for f in inflight if f not in finished_now])
        for f, group in inflight.items():
            if f in finished_now:
                _collect(ex, f, group, self.finish)
            else:
                for it in group:
                    self.finish({"id": it.subject.id, "status": "interrupted", "finished": now()})
        inflight.clear()
        self.executor = None

    def abandon(self) -> None:
        """The batch itself failed: stop the executor, record the subjects in flight as interrupted."""
        if self.executor is not None:
            try:
                self.executor.stop(list(self.inflight))
            except Exception:  # noqa: BLE001, S110 - best effort
                pass
            self.executor = None
        for group in self.inflight.values():
            for it in group:
                self.finish({"id": it.subject.id, "status": "interrupted", "finished": now()})
        self.inflight.clear()

    def close(self) -> None:
        if self.executor is not None:
            self.executor.close()
        self.bar.close()

    def conclude(self, failure: BaseException | None) -> BatchResult:
        """The final ``batch.json``, the summary and the population outputs; re-raises the batch's own failure
        (after recording it), and raises KeyboardInterrupt after a stop."""
        plan, state = self.plan, self.state
        cts = _state_counts(self.subjects)
        state["finished"] = now()
        state["counts"] = cts
        if failure is not None:
            if self.written:  # else the previous batch.json stays as it was
                state["status"] = "error"
                state["error"] = error_record(failure)
                write_state(self.out, state)
            raise failure
        if self.interrupted:
            state["status"] = "interrupted"
        else:
            state["status"] = {EXIT_DONE: "complete", EXIT_PARTIAL: "partial", EXIT_NONE_DONE: "failed"}[
                _exit_code(cts, len(plan.items))]
        write_state(self.out, state)
        write_summary(plan, state)
        if not self.interrupted and self.bc.population is not False:
            state["population"] = population(plan, state)
            write_state(self.out, state)
        log.info("batch %s: %s", state["status"], ", ".join(f"{v} {k}" for k, v in cts.items() if v))
        if self.interrupted:
            log.warning("interrupted: %d done, %d interrupted, %d pending; run the batch again to complete it",
                        cts["done"], cts["interrupted"], cts["pending"])
            raise KeyboardInterrupt("batch interrupted")
        return BatchResult(self.out, _exit_code(cts, len(plan.items)), cts, state, plan, self.ran,
                           [it.subject.id for it in plan.items if it.action == "skip"])


def _collect(executor, fut, group: list[Item], finish: Callable[[dict], None]) -> None:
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
            finish(finished(it.subject.id, time.perf_counter(), now(), exc=err))
        return
    got = {r["id"]: r for r in recs}
    for it in group:
        finish(got.get(it.subject.id) or finished(it.subject.id, time.perf_counter(), now(),
                                                    exc=RuntimeError("the worker returned no record")))
