"""The ICP rounds of one run or of several sharing a template (one batched fit), each checkpointed and
recorded in ``metrics.jsonl`` before it is reported."""

from __future__ import annotations

import dataclasses
import json
import logging
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from ..fit import CONVERGED_REASONS, FitError, FitOptions, fit_surfaces, predicted_rms_change, stop_reason
from ..io.atomic import json_safe
from ..mesh import HermiteMesh
from .config import RunConfig
from .directory import CHECKPOINT_VERSION, write_checkpoint
from .inputs import Inputs, Truth
from .log import log_line

log = logging.getLogger(__package__)


def _append_jsonl(path: Path, rec: dict) -> None:
    from ..io.atomic import append_line

    append_line(path, json.dumps(json_safe(rec), allow_nan=False), sync=True)


@dataclass
class ActiveRun:
    """One subject's run between its start and its finish (facemorph.runs.drivers), in memory."""

    cfg: RunConfig
    inp: Inputs
    d: Path
    fingerprint: str
    params: Tensor
    history: list[dict]
    converged: bool
    resumed_from: int | None
    t0: float
    lock: Any = None  # the run directory's facemorph.runs.rundir.DirLock, held until the run ends
    projection: dict | None = None  # the exact projection at ``params`` (fit_surfaces' on_round), when known

    @property
    def pending(self) -> bool:
        return not self.converged and len(self.history) < self.cfg.fit.max_outer


def _truth_rms(truth: Truth | None, ref: HermiteMesh) -> Callable[[HermiteMesh], float] | None:
    """``mesh -> `` its material-point RMS against the truth (the true positions computed once), or None."""
    if truth is None:
        return None
    me, mxi = truth.material
    target = truth.positions(ref, me, mxi)
    return lambda m: truth.rms(ref, m, me, mxi, target)


def fit_rounds(runs: Sequence[ActiveRun], callback: Callable[[int, dict], None] | None) -> dict[int, FitError]:
    """ICP rounds of every run from ``len(history)`` to ``fit.max_outer``, each checkpointed before it is
    reported. The runs share one template and one ``fit`` section and are fitted as one batched problem
    (:func:`facemorph.fit.fit_surfaces`); a run that converges drops out, one that fails is returned."""
    errors: dict[int, FitError] = {}
    if not runs:
        return errors
    opts: FitOptions = runs[0].cfg.fit
    ref = runs[0].inp.host
    V0 = float(ref.volume())
    truths = [_truth_rms(r.inp.truth, ref) for r in runs]
    act = [i for i, r in enumerate(runs) if r.pending]
    if not act:
        return errors

    def on_round(b: int, rec: dict, u: Tensor, projection: dict) -> bool:
        """Record, checkpoint and report run ``act[b]``'s round; True once it has run all its rounds."""
        i = act[b]
        r = runs[i]
        k = len(r.history) + 1
        r.params = u.detach().to("cpu", torch.float64).clone()
        r.projection = {name: t.detach().cpu().clone() for name, t in projection.items()}
        rec = dict(rec)
        r.converged = bool(rec["converged"])  # the fit's own stopping rule (fit.STOP_REASONS)
        V = float(ref.with_params(r.params).volume())
        rec.update({
            "round": k,
            "iteration": k,
            "rms_initial": rec.pop("rms_round_start"),
            "material_rms_initial": rec.get("material_rms_initial"),
            "volume_change_percent_round": rec.get("volume_change_percent"),
            "volume_change_percent": 100 * (V - V0) / V0,
            "converged": r.converged,
            "stop_reason": rec["stop_reason"] if r.converged else None,
            "length_scale_mm": rec.get("length_scale_mm"),
        })
        if len(act) > 1:
            rec["batch_size"] = len(act)
        r.history = r.history + [rec]
        write_checkpoint(r.d / "checkpoint.pt", {
            "version": CHECKPOINT_VERSION, "round": k, "params": r.params, "history": r.history,
            "converged": r.converged, "fingerprint": r.fingerprint, "points_sha256": r.inp.digest,
            "projection": r.projection,
        })
        _append_jsonl(r.d / "metrics.jsonl", rec)
        msg = (f"round {k}/{opts.max_outer}: data RMS {rec['rms']:.4g} mm (max {rec['max']:.4g}), volume "
               f"{rec['volume_change_percent']:+.5f} %" + (", converged" if r.converged else ""))
        if len(runs) == 1:
            log.info("%s", msg)
        else:  # several runs share this process's log: each round line goes to its own run.log
            log_line(r.d, msg)
        if callback is not None:
            callback(i, rec)
        return not r.pending

    # The runs' remaining rounds in one call from their checkpointed parameters (the original model stays
    # the reference of the volume and smoothing terms); each round is checkpointed in on_round, which stops a
    # run at its own budget. A resumed run starts from its checkpointed parameters and projection, and a fit
    # keeps nothing else between rounds (it refactors at each round's start), so it ends where an
    # uninterrupted one does.
    budget = max(opts.max_outer - len(runs[i].history) for i in act)
    out = fit_surfaces(
        ref, [runs[i].inp.points for i in act], dataclasses.replace(opts, max_outer=budget),
        normals=[runs[i].inp.normals for i in act], attachments=[runs[i].inp.attachments for i in act],
        landmarks=[runs[i].inp.landmarks for i in act], truth=[truths[i] for i in act], on_round=on_round,
        initial=[runs[i].params for i in act], initial_projection=[runs[i].projection for i in act],
        device=runs[act[0]].inp.device, dtype=runs[act[0]].inp.dtype,
        threads=runs[0].cfg.threads,
    )
    for i, res in zip(act, out):
        if isinstance(res, FitError):
            res.history = list(runs[i].history)
            errors[i] = res
    return errors


def converged_under(rec: Mapping, opts: FitOptions, stored: bool) -> bool:
    """Whether a round's record meets the stopping rule of ``opts`` (fit.STOP_REASONS: the predicted
    remaining decrease, the noise level, the RMS change); ``stored`` where the record lacks the values."""
    if rec.get("predicted_decrease") is None or rec.get("rms_change") is None:
        return stored
    if stored and rec.get("stop_reason") not in (None, *CONVERGED_REASONS):
        return stored
    rms_predicted = None
    if rec.get("objective") is not None and rec.get("data") is not None:
        rms_predicted = predicted_rms_change(rec["predicted_decrease"], rec["objective"], rec["data"])
    return stop_reason(rec["predicted_decrease"], rec["rms"], rec["rms_change"], opts, rms_predicted) is not None
