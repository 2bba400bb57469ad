"""The drivers: :func:`run` (one configured run, start to finish) and :func:`run_many` (several runs of
one template fitted as one batched problem), and the steps they share."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import os
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import torch

from ..config import ConfigError
from ..fit import FitError
from ..io.atomic import json_safe
from .config import RunConfig, dump_config, load_config, with_overrides
from .directory import (
    checkpoint_round,
    choose_run_dir,
    config_fingerprint,
    load_checkpoint,
)
from .inputs import Inputs, prepare
from .log import RunLog
from .metrics import (
    RunResult,
    json_text,
    landmark_markdown,
    package_versions,
    run_metrics,
    table_markdown,
)
from .outputs import (
    write_figures,
    write_outputs,
    write_registered_scan,
    write_subject_frame,
)
from .rounds import ActiveRun, converged_under, fit_rounds

log = logging.getLogger(__package__)


def run(
    config: RunConfig | str | os.PathLike,
    overrides: Sequence[str] | Mapping[str, Any] = (),
    *,
    run_dir: str | os.PathLike | None = None,
    resume: bool = False,
    callback: Callable[[dict], None] | None = None,
) -> RunResult:
    """Run a configured fit end to end and record it in a run directory (see docs/run.md).

    Args:
        config: a :class:`RunConfig` or a YAML config file.
        overrides: ``key=value`` strings (or a mapping) with dotted keys, applied on top.
        run_dir: the run directory (default ``output.dir``, else ``runs/<name>-<YYYYmmdd-HHMMSS>``; with
            ``resume``, the latest ``runs/<name>-*``).
        resume: continue the run in ``run_dir`` from its last checkpoint.
        callback: called with each round's record after its checkpoint is written (a progress bar; a test
            may raise from it to simulate a kill).

    Returns:
        :class:`RunResult`.

    Raises:
        ConfigError, FileFormatError, MeshError, FileNotFoundError: bad config or input (before the run
            directory is made), or a checkpoint that does not match the config on resume.
        FitError: the fit diverged or inverted an element (the run directory then holds ``FAILED``).
    """
    t0 = time.perf_counter()
    cfg = load_config(config, overrides) if not isinstance(config, RunConfig) else with_overrides(config, overrides)
    runlog = RunLog()
    r: ActiveRun | None = None
    try:
        r = _begin(cfg, run_dir, resume, runlog, t0)
        errors = fit_rounds([r], None if callback is None else (lambda i, rec: callback(rec)))
        if errors:
            _failed(r, errors[0])
            raise errors[0]
        return _finish(r)
    except KeyboardInterrupt:
        if r is not None:
            log.warning("interrupted after round %d; continue with --resume", checkpoint_round(r.d) or 0)
        raise
    finally:
        runlog.close()
        if r is not None:
            r.lock.release()


def _begin(cfg: RunConfig, run_dir, resume: bool, runlog: RunLog, t0: float) -> ActiveRun:
    """Everything before the rounds: inputs checked, the run directory chosen and started (or resumed)."""
    from .rundir import RUN_LOCK, DirLock

    inp = prepare(cfg)
    d = choose_run_dir(cfg, run_dir, resume)
    d.mkdir(parents=True, exist_ok=True)
    lock = DirLock(d / RUN_LOCK, "run")  # a second run of this directory stops here (exit code 2)
    try:
        return _start(cfg, inp, d, lock, resume, runlog, t0)
    except BaseException:
        lock.release()
        raise


def _start(cfg: RunConfig, inp: Inputs, d: Path, lock, resume: bool, runlog: RunLog, t0: float) -> ActiveRun:
    from .rundir import mark, prepare_dir

    fingerprint = json.dumps(json_safe(config_fingerprint(cfg)), sort_keys=True)
    params, history, converged, resumed_from = inp.host.params.detach().to("cpu", torch.float64).clone(), [], False, None
    projection = None
    if resume and (d / "checkpoint.pt").exists():
        ck = load_checkpoint(d / "checkpoint.pt")
        old, now = json.loads(ck["fingerprint"]), json.loads(fingerprint)
        diff = sorted(k for k in set(old) | set(now) if old.get(k) != now.get(k))
        if diff:
            shown = "; ".join(f"{k}: {old.get(k)!r} in the run, {now.get(k)!r} now" for k in diff[:6])
            raise ConfigError(f"--resume {d}: the config differs from the checkpointed run ({shown}); only "
                              "fit.max_outer, fit.tol, fit.decrease_tol, name and output.* may change")
        if ck["points_sha256"] != inp.digest:
            raise ConfigError(f"--resume {d}: the data points differ from the checkpointed run's (scan file changed?)")
        if ck["round"] > cfg.fit.max_outer:
            raise ConfigError(f"--resume {d}: the checkpoint is at round {ck['round']}, beyond fit.max_outer="
                              f"{cfg.fit.max_outer}")
        params = ck["params"].to(torch.float64)
        if params.shape != inp.host.params.shape:
            raise ConfigError(f"--resume {d}: checkpoint parameters {tuple(params.shape)} do not fit the host "
                              f"{tuple(inp.host.params.shape)}")
        history, converged, resumed_from = list(ck["history"]), bool(ck["converged"]), int(ck["round"])
        projection = ck.get("projection")  # the round's projection: the resumed fit goes on from it exactly
        if history:  # the stopping tolerances may have changed: converged as the last round says under them
            converged = converged_under(history[-1], cfg.fit, converged)
    if resume:
        mark(d)  # a run from before markers becomes marked
        kept = []
    else:  # only facemorph's outputs of an earlier run go (output.overwrite); anything else stays
        kept = prepare_dir(d, replace=cfg.output.overwrite, what="run directory")
    for stale in ("DONE", "FAILED", "metrics.json", "metrics.md"):
        (d / stale).unlink(missing_ok=True)
    runlog.open(d / "run.log")
    from ..io.atomic import atomic_write_text

    log.info("%s run %s in %s (config %s)", "resuming" if resume else "starting", cfg.name, d, cfg.source)
    if kept:
        log.info("kept %d file(s) facemorph did not write: %s", len(kept), ", ".join(kept[:10]))
    if resumed_from is not None:
        log.info("resuming after round %d%s", resumed_from, " (converged)" if converged else "")
    atomic_write_text(d / "config.resolved.yaml", dump_config(cfg))
    atomic_write_text(d / "versions.json", json_text(package_versions()))
    atomic_write_text(d / "metrics.jsonl", "".join(json.dumps(json_safe(h), allow_nan=False) + "\n" for h in history))
    from ..io.points import write_points

    write_points(inp.points.numpy(), d / "scan_points.npy")  # atomic: a full disk leaves no partial file
    write_registered_scan(cfg, inp, d)
    if inp.transform is not None:
        inp.transform.to_json(d / "transform.json")
    log.info("model %s: %r; %d muscles %s", inp.model_source, inp.host, len(inp.muscles), list(inp.muscles))
    log.info("data: %s, %d points", inp.scan_source, len(inp.points))
    return ActiveRun(cfg, inp, d, fingerprint, params, history, converged, resumed_from, t0, lock, projection)


def _failed(r: ActiveRun, exc: FitError) -> None:
    from ..io.atomic import atomic_write_text

    atomic_write_text(r.d / "FAILED", f"{exc}\n")
    log.error("fit failed: %s", exc, extra={"facemorph_raised": True})  # for run.log; the CLI prints it once


def _finish(r: ActiveRun) -> RunResult:
    """Everything after the rounds: transfer, outputs, figures, metrics and DONE (written last)."""
    from ..io.atomic import atomic_write_text

    cfg, inp, d, params, history, converged = r.cfg, r.inp, r.d, r.params, r.history, r.converged
    fitted = inp.host.with_params(params)
    if inp.embedded is None:
        moved = {}
    elif cfg.transfer.method == "first_order":
        moved = inp.embedded.transfer_first_order(fitted)
    else:
        moved = inp.embedded.transfer(fitted)
    moved = {k: v.with_params(v.params.detach()) for k, v in moved.items()}
    files = write_outputs(cfg, inp, fitted, moved, d)
    files += write_subject_frame(cfg, inp, fitted, moved, d)
    if cfg.output.figures:
        files += write_figures(cfg, inp, fitted, moved, history, d)
    metrics = run_metrics(cfg, inp, fitted, moved, history, converged, r.resumed_from, time.perf_counter() - r.t0)
    atomic_write_text(d / "metrics.md", table_markdown(metrics) + ("\n" + landmark_markdown(metrics)
                                                                     if metrics.get("landmarks") else ""))
    atomic_write_text(d / "metrics.json", json_text(metrics))
    atomic_write_text(d / "DONE", time.strftime("%Y-%m-%dT%H:%M:%S%z") + "\n")
    log.info("done: %d rounds%s, data RMS %.4g -> %.4g mm, volume %+.5f %%, %.1f s", len(history),
             " (converged)" if converged else "", metrics["fit"]["rms_initial"], metrics["fit"]["rms_final"],
             metrics["fit"]["volume_change_percent"], metrics["time_s"])
    files += [d / n for n in ("config.resolved.yaml", "versions.json", "run.log", "metrics.jsonl", "checkpoint.pt",
                              "metrics.json", "metrics.md", "DONE")]
    return RunResult(d, cfg, inp.host, fitted, inp.muscles, moved, metrics, history, converged, r.resumed_from, files)


def _batch_key(r: ActiveRun) -> tuple:
    """Runs that can share one batched fit: the same template, fit settings, device and precision."""
    h = r.inp.host
    digest = hashlib.sha256(h.params.detach().cpu().double().contiguous().numpy().tobytes()
                            + h.dof_index.cpu().numpy().tobytes()).hexdigest()
    return (digest, json.dumps(json_safe(dataclasses.asdict(r.cfg.fit)), sort_keys=True), str(r.inp.device),
            str(r.inp.dtype))


def run_many(
    configs: Sequence[RunConfig | str | os.PathLike],
    run_dirs: Sequence[str | os.PathLike],
    *,
    resume: bool | Sequence[bool] = False,
    callback: Callable[[int, dict], None] | None = None,
) -> list[RunResult | BaseException]:
    """Several runs of one template, fitted as one batched problem (:func:`facemorph.fit.fit_surfaces`).

    Each run is prepared, recorded and finished exactly as :func:`run` does it (its own run directory,
    checkpoints after every round, metrics, DONE), but the ICP rounds of runs that share the template and
    the ``fit`` section are computed together. A run whose inputs are bad, or whose fit fails, gets its
    exception in its place (a failed fit also writes FAILED) and the others go on.

    Args:
        configs: one config per run (typically one template config with per-subject overrides).
        run_dirs: the run directory of each.
        resume: continue each run from its checkpoint (one flag for all, or one per run).
        callback: ``callback(i, record)`` after run ``i``'s round is checkpointed.

    Returns:
        one :class:`RunResult` or exception per run, in order.
    """
    n = len(configs)
    if len(run_dirs) != n:
        raise ConfigError(f"{len(run_dirs)} run directories for {n} configs")
    flags = [resume] * n if isinstance(resume, bool) else list(resume)
    results: list[RunResult | BaseException | None] = [None] * n
    runs: dict[int, ActiveRun] = {}
    try:
        for i, (c, d) in enumerate(zip(configs, run_dirs)):
            t0 = time.perf_counter()
            runlog = RunLog()
            try:
                cfg = c if isinstance(c, RunConfig) else load_config(c)
                runs[i] = _begin(cfg, d, flags[i], runlog, t0)
            except Exception as exc:  # noqa: BLE001 - one subject's failure is its result, not the batch's
                results[i] = exc
            finally:
                runlog.close()
        groups: dict[tuple, list[int]] = {}
        for i, r in runs.items():
            groups.setdefault(_batch_key(r), []).append(i)
        for members in groups.values():
            cb = None if callback is None else (lambda j, rec, members=members: callback(members[j], rec))
            errors = fit_rounds([runs[i] for i in members], cb)
            for j, err in errors.items():
                i = members[j]
                runlog = RunLog()
                try:
                    runlog.open(runs[i].d / "run.log")
                    _failed(runs[i], err)
                finally:
                    runlog.close()
                results[i] = err
        for i, r in runs.items():
            if results[i] is not None:
                continue
            runlog = RunLog()
            try:
                runlog.open(r.d / "run.log")
                results[i] = _finish(r)
            except Exception as exc:  # noqa: BLE001 - as above
                results[i] = exc
            finally:
                runlog.close()
    finally:
        for r in runs.values():
            r.lock.release()
    return results  # type: ignore[return-value]
