"""The ICP rounds: each projects the data, factors the Gauss–Newton Hessian, runs the preconditioned L-BFGS
solve (redone strictly where it folded an element), checks for failure and applies the stopping rule."""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from typing import Any, NamedTuple

import torch
from torch import Tensor

from ..errors import MeshError
from .data import (
    _data_blocks,
    _data_form,
    _data_term,
    _expand,
    _measure,
    _restore_projection,
    _Round,
    _select,
    _subject_projection,
    _SurfaceData,
    _weights,
    projection_metrics,
)
from .hessian import REFACTOR_FLOPS, _Preconditioners
from .landmarks import _landmark_form, _landmark_tensors, _LandmarkTerm, landmark_report
from .lbfgs import LBFGSInfo, lbfgs
from .objective import ElementQuadratic, volume_terms
from .options import CONVERGED_REASONS, FitError, FitOptions, FitResult, predicted_rms_change, stop_reason
from .precondition import cost
from .problem import _prepare, _Problem

log = logging.getLogger("facemorph.fit")  # the name the fit's log lines have always carried


def _objective_fn(prob: _Problem, data):
    """``fun(x) -> (F, ∇F[, min J/J₀])`` over the free unknowns ``x`` ``(B, n)``, for :func:`~facemorph.fit.lbfgs.lbfgs`."""

    def fun(x: Tensor):
        with torch.enable_grad():
            xx = x.detach().requires_grad_(True)
            u = prob.params(xx)
            fd = data(prob.ref, u) if isinstance(data, ElementQuadratic) else data(u)
            f = prob.quad(prob.ref, u).expand(x.shape[0]) + fd
            vol, feas = prob.volume(u, with_min=True)
            if vol is not None:
                f = f + vol
            (g,) = torch.autograd.grad(f.sum(), xx)
        return (f.detach(), g) if feas is None else (f.detach(), g, feas)

    return fun


def _terms(prob: _Problem, state: _Round, data=None) -> dict[str, Tensor]:
    """The objective's terms ``(B,)`` at a round's end, with its projections and weights (for the history;
    ``data``: the point form of those projections, when at hand)."""
    u = state.u
    B = u.shape[0]
    if prob.opts.data == "surface":
        fd = (state.w * state.proj.distance**2).sum(-1) / state.w.sum(-1).clamp_min(1e-300)
    else:
        fd = (data if isinstance(data, ElementQuadratic) else _data_form(prob, state.proj, state.w))(prob.ref, u)
    out = {"data": fd, "smoothing": prob.smooth(prob.ref, u).expand(B)}
    if prob.k_local or prob.k_global:
        g, l = volume_terms(prob.ref, u, prob.J0, prob.gw, prob.V0, dofs=prob.live)
        out["volume_global"] = prob.k_global * g
        out["volume_local"] = prob.k_local * l
    if prob.attach is not None:
        out["attachment"] = prob.attach(prob.ref, u)
    lm: ElementQuadratic | _LandmarkTerm | None = getattr(data, "landmarks", None) if prob.opts.data == "surface" else None
    if prob.lm is not None:
        if lm is None:
            lm = _landmark_form(prob, state)
        assert lm is not None  # _landmark_form gives a term wherever prob.lm is set
        out["landmarks"] = lm(prob.ref, u)
        if prob.opts.data == "point":
            out["data"] = out["data"] - out["landmarks"]  # the point form holds both
    return {k: v.expand(B) for k, v in out.items()}


def _merge_solve(x, info, x2, info2, mask: Tensor, add: bool):
    """``x2``/``info2`` (an L-BFGS run for the subjects ``mask``) taken into ``x``/``info``: their iterations
    added to the earlier run's (``add``, a continuation) or instead of them (a redo); evaluations add up."""
    x = torch.where(mask[:, None], x2, x)
    info.evaluations += info2.evaluations
    info.iterations = info.iterations + info2.iterations if add else torch.where(mask, info2.iterations, info.iterations)
    info.converged = torch.where(mask, info2.converged, info.converged)
    return x, info


#: The line search's feasibility margin (:func:`facemorph.fit.lbfgs.lbfgs`): from a state whose smallest J/J₀
#: is above it no trial step may fold an element; at or below it one may cross (so the search does not stall
#: against the boundary). A round that ends folded is redone with 0 (strict).
FEASIBILITY_MARGIN = 0.05


class _RoundEnd(NamedTuple):
    """What a round's solve left for its per-subject checks and records."""

    outer: int  # the round's index (0-based)
    t_it: float  # when the round started (perf_counter)
    counts0: list[int]  # the subjects' factorizations before the round
    info: LBFGSInfo  # the L-BFGS run's
    reports: dict  # subject -> its inverted-element report at the round's end
    prev: _Round  # the state the round started from
    u: Tensor  # (B, P, 3) the parameters it ended at
    dec: Tensor  # (B,) the predicted remaining decrease ½ gᵀ P g there
    terms: dict[str, Tensor]  # the objective's terms (B,) there
    volume: Tensor  # (B,) the mesh's volume there


class FitRounds:
    """A fit's ICP rounds, one :meth:`step` at a time: what :func:`~facemorph.fit.fit_surfaces` runs (under its
    thread setting, for at most ``options.max_outer`` rounds).

    Takes :func:`~facemorph.fit.fit_surfaces`' arguments (checked and set up here: :func:`_prepare`);
    :meth:`step` runs one round for the subjects still going and says whether every subject has stopped
    (converged, stopped by ``on_round``, or failed); :meth:`results` gives one :class:`FitResult` or
    :class:`FitError` per subject (``stop_reason`` ``"max_outer"`` for one still going).
    """

    def __init__(self, mesh, points, options: FitOptions | None = None, *, weights=None, normals=None,
                 attachments=None, landmarks=None, truth=None, callback=None, initial=None, device=None, dtype=None,
                 on_round=None, initial_projection=None) -> None:
        self.t_start = time.perf_counter()
        opts = self.opts = options or FitOptions()
        prob, self.u_start = _prepare(mesh, points, opts, weights, normals, attachments, initial, device, dtype)
        self.prob, B = prob, prob.B
        self.B = B
        self.truth: list[Callable[[Any], float] | None] = [None] * B if truth is None else list(truth)
        self.callback, self.on_round = callback, on_round
        started = any(i is not None for i in (initial or [])) and not bool((self.u_start == prob.u0).all())
        self.landmarks = None if landmarks is None else list(landmarks)
        first = self._reference_round()
        if started and initial_projection is not None and all(p is not None for p in initial_projection):
            # every subject's projection at its start is known (checkpointed): none is projected again
            state = _restore_projection(prob, _Round(self.u_start, first.proj, first.w, []), initial_projection)
        else:
            state = _measure(prob, self.u_start, first) if started else first
            if started and initial_projection is not None:
                state = _restore_projection(prob, state, initial_projection)
        self.state, self.m0 = state, first.metrics
        for b in range(B):
            if state.metrics[b]["points_used"] == 0:
                raise MeshError(f"{self._who(b)}no data point is usable (all beyond the group's boundary, the cut-off "
                                "or the normal test)")
            log.info("%sinitial data RMS %.4g mm over %d points", self._who(b), self.m0[b]["rms"],
                     self.m0[b]["points_used"])
        self.m_start = list(state.metrics)
        self.history: list[list[dict]] = [[] for _ in range(B)]
        self._results: list[FitResult | FitError | None] = [None] * B
        self.active = torch.ones(B, dtype=torch.bool, device=prob.ref.device)
        self.stop = ["max_outer"] * B
        self.data = _data_term(prob, state)
        with torch.no_grad():
            self.f_initial = [max(float(sum(v[b] for v in _terms(prob, state, self.data).values())), 1e-300)
                              for b in range(B)]
        self.kinds: set[str] = set()
        self.truth0 = [None if t is None else float(t(prob.ref)) for t in self.truth]  # the reference's error
        # fun at the round's start, when the previous round's end test evaluated it
        self.start_eval: tuple[Tensor, ...] | None = None
        self.refactor_ok = prob.ref.device.type != "cpu" or cost(prob.pattern) <= REFACTOR_FLOPS
        self.pre: _Preconditioners | None = None
        self.fun: Callable[[Tensor], tuple[Tensor, ...]] | None = None  # the round's objective (_objective_fn)
        self.rounds = 0

    def _who(self, b: int) -> str:
        return f"subject {b}: " if self.B > 1 else ""

    def _reference_round(self) -> _Round:
        """The points in use, decided on the reference (so a fit resumed round by round decides as an
        uninterrupted one), the landmarks' data counts, and the reference's round (its rms_initial)."""
        from .projection import project_to_faces

        prob, opts, B = self.prob, self.opts, self.B
        with torch.no_grad():
            p_ref = project_to_faces(prob.ref, prob.pts, faces=prob.faces, resolution=opts.resolution)
        prob.selected, kept, excl = _select(p_ref, opts, prob.base_w, prob.normals)
        prob.edge_counts = (kept, excl)
        prob.lm = _landmark_tensors(prob, self.landmarks, p_ref)
        first = _Round(prob.u0.expand(B, *prob.u0.shape), p_ref, _weights(p_ref, opts, prob.selected), [])
        first.metrics = [projection_metrics(p_ref.distance[b], first.w[b]) for b in range(B)]
        return first

    # ------------------------------------------------------------------------------------------ one round
    def step(self) -> bool:
        """One ICP round for the subjects still going; True once none is (each converged, was stopped by
        ``on_round``, or failed). The caller bounds the rounds (:func:`~facemorph.fit.fit_surfaces`: ``max_outer``)."""
        outer, t_it = self.rounds, time.perf_counter()
        self.rounds += 1
        counts0 = self._factor()
        x, info, reports = self._solve_round(outer)
        end = _RoundEnd(outer, t_it, counts0, info, reports, *self._end_round(x))
        for b in range(self.B):
            if bool(self.active[b]):
                self._close(b, end)
        return not bool(self.active.any())

    def _factor(self) -> list[int]:
        """Factor the round's Gauss–Newton Hessian for the subjects still going and set up its objective;
        returns the factorization counts before."""
        prob, state = self.prob, self.state
        counts0 = [0] * self.B if self.pre is None else list(self.pre.count)
        blocks = _data_blocks(prob, state.proj, state.w, self.data)
        if self.pre is None:
            self.pre = _Preconditioners(prob, state.u, blocks, self.active)
        else:
            # Refactored at every round's start, from the round's state alone, so a round resumed from its
            # checkpoint (parameters and projection: initial_projection) starts exactly as the uninterrupted one
            # did. (Reusing the previous round's factor where the mesh barely moved saved a factorization at
            # times, but a resumed fit does not have it: their rounds ended 3e-3 mm apart.)
            self.pre.update(prob, state.u, blocks, self.active)
        self.kinds.add(self.pre.kind)
        self.fun = _objective_fn(prob, self.data)
        if self.start_eval is None:
            self.start_eval = self.fun(prob.unknowns(state.u))
        return counts0

    def _lbfgs(self, x, act: Tensor, margin: float, max_iter: int, start):
        opts = self.opts
        assert self.fun is not None and self.pre is not None, "the round is factored (_factor) before its solve"
        return lbfgs(self.fun, x, max_iter=max_iter, history=opts.history_size, tol=opts.inner_tol, active=act,
                     margin=margin, first_step=1.0, precondition=self.pre.apply, start=start,
                     max_step=self.prob.max_step)

    def _solve(self, act: Tensor, margin: float):
        """The round's solve for the subjects ``act``: the Gauss–Newton step, then L-BFGS; ``margin`` is the
        line search's feasibility margin (:func:`~facemorph.fit.lbfgs.lbfgs`)."""
        prob, state, data, opts = self.prob, self.state, self.data, self.opts
        x, info = self._lbfgs(prob.unknowns(state.u), act, margin, 1, self.start_eval)
        # Where the Gauss–Newton step took the objective below half its start, the state moved far (the
        # volume term's Hessian and the normals move with it): the factor is rebuilt where the step ended
        # and L-BFGS goes on from there. Elsewhere, and where a factorization costs more than a second
        # (large meshes: one factorization a round), the round's factor serves the whole round.
        assert self.start_eval is not None and self.pre is not None  # set by _factor, which the round starts with
        more = act & ~info.converged & (info.iterations > 0)
        far = (info.f < 0.5 * self.start_eval[0]) & bool(self.refactor_ok)

        def go_on(x, info, mask):  # the rest of the round's L-BFGS iterations for the subjects ``mask``
            x2, info2 = self._lbfgs(x, mask, margin, opts.max_inner - 1, info.at_end())
            return _merge_solve(x, info, x2, info2, mask, add=True)

        if opts.max_inner > 1 and bool((more & ~far).any()):
            x, info = go_on(x, info, more & ~far)
        more = more & far
        if opts.max_inner > 1 and bool(more.any()):
            u1 = prob.params(x).detach()
            p1 = _expand(prob, data, data.proj) if isinstance(data, _SurfaceData) else state.proj
            self.pre.update(prob, u1, _data_blocks(prob, p1, state.w, data), more)
            x, info = go_on(x, info, more)
        return x, info

    def _inversions(self, x, mask) -> dict:
        """Subject -> its inverted-element report at ``x``, for the subjects ``mask``."""
        with torch.no_grad():
            u = self.prob.params(x).detach()
            return {b: self.prob.ref.with_params(u[b]).inverted_elements(self.opts.check_samples)
                    for b in range(self.B) if bool(mask[b])}

    def _solve_round(self, outer: int):
        """The round's solve and its inverted-element reports, redone strictly for the subjects it folded."""
        prob, state, active = self.prob, self.state, self.active
        x, info = self._solve(active, FEASIBILITY_MARGIN)
        reports = self._inversions(x, active)
        folded = torch.tensor([b in reports and len(reports[b].elements) > 0 for b in range(self.B)],
                              device=active.device)
        if bool(folded.any()):
            # A round that folded an element (the line search may cross the fold boundary from within
            # FEASIBILITY_MARGIN of it, so as not to stall there) is redone from its start with a strict
            # boundary: slower near a fold, but no element turns inside out. Only if that folds too does
            # the fit fail (_failure).
            log.info("%d subject(s) folded an element in round %d: the round is redone with a strict "
                     "feasibility boundary", int(folded.sum()), outer + 1)
            assert self.pre is not None  # factored by _factor, which the round starts with
            self.pre.update(prob, state.u, _data_blocks(prob, state.proj, state.w, self.data), folded)
            x_r, info_r = self._solve(folded, 0.0)
            x, info = _merge_solve(x, info, x_r, info_r, folded, add=False)
            reports.update(self._inversions(x, folded))
        return x, info, reports

    def _end_round(self, x):
        """Take the round's end ``x`` as the new state: measured, its next data term, and the predicted
        remaining decrease ½ gᵀ P g there with its projections and weights and this round's factor (what
        another round would still gain); returns the fields of :class:`_RoundEnd` from ``prev`` on."""
        prob = self.prob
        with torch.no_grad():
            u_new = torch.where(self.active[:, None, None], prob.params(x), self.state.u).detach()
        prev, self.state = self.state, _measure(prob, u_new, self.state)
        self.data = _data_term(prob, self.state)
        self.start_eval = _objective_fn(prob, self.data)(x)
        assert self.pre is not None  # factored by _factor, which the round starts with
        dec = 0.5 * (self.start_eval[1] * self.pre.apply(self.start_eval[1])).sum(-1)
        with torch.no_grad():
            tv_all = _terms(prob, self.state, self.data)
            V = prob.ref.volume(params=u_new).reshape(self.B)
        return prev, u_new, dec, tv_all, V

    # ------------------------------------------------------------------------------------------ a subject's round
    def _close(self, b: int, end: _RoundEnd) -> None:
        """Subject ``b``'s round: its failure, or its record, reports and the stopping rule."""
        tv = {k: float(v[b]) for k, v in end.terms.items()}
        cur = self.prob.ref.with_params(end.u[b])
        err, rep = self._failure(b, end, tv, cur)
        if err is not None:
            self._results[b] = err
            self.active[b] = False
            log.error("%s", err, extra={"facemorph_raised": True})  # run.log keeps it; the CLI prints the error
            return
        rec = self._record(b, end, tv, rep, cur)
        reason = rec["stop_reason"]
        self.history[b].append(rec)
        log.info(
            "%sround %d: data RMS %.4g mm, max %.4g, volume %+.4f %%, %d evaluations%s",
            self._who(b), rec["iteration"], rec["rms"], rec["max"], rec["volume_change_percent"], rec["evaluations"],
            f", converged ({reason})" if reason else "",
        )
        if self.callback is not None:
            self.callback(b, rec)
        # on_round sees every round (where a run checkpoints it); its True stops a subject still going
        if self.on_round is not None and self.on_round(b, rec, end.u[b].detach(),
                                                       _subject_projection(self.prob, self.state, b)) \
                and reason is None:
            reason = "stopped"
        if reason is not None:
            self.stop[b] = reason
            self.active[b] = False

    def _failure(self, b: int, end: _RoundEnd, tv: dict[str, float], cur):
        """Subject ``b``'s :class:`FitError` for the round (divergence, inverted elements, no usable point
        left) or None, and its inverted-element report (None where it diverged)."""
        opts, history, who, it = self.opts, self.history[b], self._who(b), end.outer + 1
        total = sum(tv.values())
        if not all(math.isfinite(v) for v in tv.values()) or not bool(torch.isfinite(end.u[b]).all()):
            return FitError(f"{who}fit diverged at outer iteration {it}: non-finite objective or parameters",
                            history), None
        if total > opts.divergence_factor * self.f_initial[b]:
            return FitError(f"{who}fit diverged at outer iteration {it}: objective {total:.4g} > "
                            f"{opts.divergence_factor:g} × initial {self.f_initial[b]:.4g}", history), None
        rep = end.reports[b]  # of the parameters the round ended at (checked in _solve_round, after any redo)
        if len(rep.elements):
            return FitError(
                f"{who}fit inverted {len(rep.elements)} element(s) at outer iteration {it}: "
                f"identifiers {rep.element_ids[:20].tolist()}; raise the volume weight or the smoothing",
                history, rep.element_ids.tolist(), cur,
            ), rep
        if self.state.metrics[b]["points_used"] == 0:
            return FitError(f"{who}no data point is usable after outer iteration {it}", history), rep
        return None, rep

    def _record(self, b: int, end: _RoundEnd, tv: dict[str, float], rep, cur) -> dict:
        """Subject ``b``'s history record of the round, with the stopping rule's verdict (``stop_reason``)."""
        prob, info, mb = self.prob, end.info, self.state.metrics[b]
        assert self.pre is not None and self.start_eval is not None and prob.edge_counts is not None  # set by now
        rms_prev = end.prev.metrics[b]["rms"]
        rel_change = abs(rms_prev - mb["rms"]) / max(rms_prev, 1e-300)
        predicted = float(end.dec[b]) / max(abs(float(self.start_eval[0][b])), 1e-300)
        rms_predicted = predicted_rms_change(predicted, sum(tv.values()), tv["data"])
        reason = stop_reason(predicted, mb["rms"], rel_change, self.opts, rms_predicted)
        rec = {
            "iteration": end.outer + 1,
            **tv,
            "objective": sum(tv.values()),
            "rms": mb["rms"],
            "max": mb["max"],
            "points_used": mb["points_used"],
            "points_edge_kept": int(prob.edge_counts[0][b]),
            "points_edge_excluded": int(prob.edge_counts[1][b]),
            "volume_change_percent": 100 * (float(end.volume[b]) - float(prob.V0)) / float(prob.V0),
            "min_jacobian": float(rep.min_jacobian.min()),
            "evaluations": info.evaluations + 1,
            "inner_iterations": int(info.iterations[b]),
            "inner_converged": bool(info.converged[b]),
            "predicted_decrease": predicted,
            "rms_change": rel_change,
            "rms_round_start": rms_prev,
            "length_scale_mm": prob.length,
            "converged": reason is not None,
            "stop_reason": reason,
            "preconditioner": self.pre.kind,
            "factorizations": self.pre.count[b] - end.counts0[b],
            "time_s": time.perf_counter() - end.t_it,
        }
        truth = self.truth[b]
        if truth is not None:
            rec["material_rms"] = float(truth(cur))
            rec["material_rms_initial"] = self.truth0[b]
        return rec

    # ------------------------------------------------------------------------------------------ the results
    def results(self) -> list[FitResult | FitError]:
        """One :class:`FitResult` (the subject's state now) or :class:`FitError` per subject, in order."""
        t_total = time.perf_counter() - self.t_start
        for b in range(self.B):
            if self._results[b] is None:
                self._results[b] = FitResult(self.prob.ref.with_params(self.state.u[b].clone()),
                                             self._metrics(b, t_total), self.history[b], self.opts)
        return list(self._results)  # type: ignore[arg-type]

    def _metrics(self, b: int, t_total: float) -> dict:
        """Subject ``b``'s metrics of the whole fit (``t_total``: its time so far)."""
        prob, h, mb, m0, stop = self.prob, self.history[b], self.state.metrics[b], self.m0[b], self.stop[b]
        metrics = {
            "rms_initial": m0["rms"],
            "max_initial": m0["max"],
            "rms_start": self.m_start[b]["rms"],
            "rms_final": mb["rms"],
            "max_final": mb["max"],
            "points_used": mb["points_used"],
            "points": prob.n_pts[b],
            "points_edge_kept": h[-1]["points_edge_kept"],
            "points_edge_excluded": h[-1]["points_edge_excluded"],
            "volume_initial": float(prob.V0),
            "volume_final": h[-1]["volume_change_percent"] / 100 * float(prob.V0) + float(prob.V0),
            "volume_change_percent": h[-1]["volume_change_percent"],
            "abs_volume_change_percent": abs(h[-1]["volume_change_percent"]),
            "min_jacobian": h[-1]["min_jacobian"],
            "iterations": len(h),
            "rounds": len(h),
            "converged": stop in CONVERGED_REASONS,
            "stop_reason": stop,
            "evaluations": sum(r["evaluations"] for r in h),
            "length_scale_mm": prob.length,
            "preconditioner": ",".join(sorted(self.kinds)),
            "time_s": t_total,
        }
        if self.B > 1:
            metrics["batch_size"] = self.B
        if self.truth[b] is not None:
            metrics["material_rms_initial"] = self.truth0[b]
            metrics["material_rms_final"] = h[-1]["material_rms"]
        lm = None if self.landmarks is None else self.landmarks[b]
        if lm is not None and len(lm):
            lw = None if self.state.lm_weights is None else self.state.lm_weights[b, :len(lm)]
            start = prob.ref.with_params(self.u_start[b])
            metrics["landmarks"] = landmark_report(lm, start, prob.ref.with_params(self.state.u[b]), lw)
        return metrics
