"""The worker side of a batch: what runs in a pool or Dask worker process (one subject, or a group fitted
as one batched problem), its watchdog, and the records it returns."""

from __future__ import annotations

import json
import logging
import os
import signal
import socket
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from ..config import ConfigError
from .plan import output_digests
from .records import error_record, now

log = logging.getLogger(__package__)  # facemorph.batch: the one logger of the batch (batch.log)

#: How often a pool worker checks that its batch process is alive (seconds).
WATCHDOG_PERIOD = 0.5


def init_worker(threads: int, parent: int | None = None) -> None:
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


def _with_lines(callback: Callable[[dict], None], sid: str | None,
                on_round: Callable[[str, dict], None] | None) -> Callable[[dict], None]:
    """``callback``, calling ``on_round(sid, rec)`` first (the CLI's: it prints the round's line) when both are
    given."""
    if sid is None or on_round is None:
        return callback

    def show(rec: dict) -> None:
        on_round(sid, rec)
        callback(rec)

    return show


def finished(sid: str, t0: float, started: str, result=None, exc: BaseException | None = None,
             interrupted: bool = False) -> dict:
    """The record of a subject's run that ended (done with ``result``, failed with ``exc``, or interrupted)."""
    rec: dict[str, Any] = {"id": sid, "started": started, "finished": now(), "time_s": time.perf_counter() - t0,
                           "host": socket.gethostname(), "pid": os.getpid()}
    if interrupted:
        rec["status"] = "interrupted"
    elif exc is not None:
        rec.update(status="failed", error=error_record(exc))
    else:
        rec.update(status="done", outputs=output_digests(Path(result.run_dir)),
                   rounds=len(result.history), resumed_from_round=result.resumed_from)
    return rec


def run_group(task: dict) -> list[dict]:
    """Worker side: run one subject (``run``) or a group (``run_many``); never raises, returns records."""
    import torch

    torch.set_num_threads(int(task["threads"]))
    subjects = task["subjects"]
    if len(subjects) == 1 and not task.get("batched"):
        return [_run_one(task, subjects[0])]
    return _run_many(task, subjects)


def _run_one(task: dict, s: dict) -> dict:
    from .. import runs as run_mod

    t0, started = time.perf_counter(), now()
    stop = _with_lines(_stopper(task.get("lock_file"), task["token"]), s["id"], task.get("on_round"))
    try:
        try:
            result = run_mod.run(task["config"], s["overrides"], run_dir=s["run_dir"], resume=s["resume"],
                                 callback=stop)
        except ConfigError as exc:
            if not (s["resume"] and str(exc).startswith("--resume")):
                raise
            log.warning("subject %s: cannot resume (%s); running it again", s["id"], exc)
            result = run_mod.run(task["config"], s["overrides"], run_dir=s["run_dir"], callback=stop)
        return finished(s["id"], t0, started, result)
    except KeyboardInterrupt:
        return finished(s["id"], t0, started, interrupted=True)
    except BaseException as exc:  # noqa: BLE001 - any failure is the subject's, recorded with its traceback
        return finished(s["id"], t0, started, exc=exc)


def _run_many(task: dict, subjects: list[dict]) -> list[dict]:
    from .. import runs as run_mod
    from ..runs.config import with_overrides

    t0, started = time.perf_counter(), now()
    stop = _stopper(task.get("lock_file"), task["token"])
    try:
        configs = [with_overrides(task["config"], s["overrides"]) for s in subjects]
        dirs = [Path(s["run_dir"]) for s in subjects]
        shown = [_with_lines(stop, s["id"], task.get("on_round")) for s in subjects]
        results = list(run_mod.run_many(configs, dirs, resume=[bool(s["resume"]) for s in subjects],
                                        callback=lambda i, rec: shown[i](rec)))
        if len(results) != len(subjects):
            raise RuntimeError(f"run_many returned {len(results)} results for {len(subjects)} subjects")
        for i, (s, r) in enumerate(zip(subjects, results)):
            if s["resume"] and isinstance(r, ConfigError) and str(r).startswith("--resume"):
                log.warning("subject %s: cannot resume (%s); running it again", s["id"], r)
                try:
                    results[i] = run_mod.run(task["config"], s["overrides"], run_dir=s["run_dir"], callback=stop)
                except KeyboardInterrupt:
                    raise
                except BaseException as exc:  # noqa: BLE001 - that subject's failure
                    results[i] = exc
    except KeyboardInterrupt:
        return [finished(s["id"], t0, started, interrupted=True) for s in subjects]
    except BaseException as exc:  # noqa: BLE001 - the group's failure is each of its subjects'
        return [finished(s["id"], t0, started, exc=exc) for s in subjects]
    out = []
    for s, r in zip(subjects, results):
        if isinstance(r, BaseException):
            out.append(finished(s["id"], t0, started, exc=r))
        else:
            try:
                out.append(finished(s["id"], t0, started, r))
            except BaseException as exc:  # noqa: BLE001 - e.g. its run directory vanished
                out.append(finished(s["id"], t0, started, exc=exc))
    return out
