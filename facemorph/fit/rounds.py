"""The ICP rounds: each projects the data, factors the Gauss–Newton Hessian, runs the preconditioned L-BFGS
solve (redone strictly where it folded an element), checks for failure and applies the stopping rule."""

from __future__ import annotations

import logging
import math
import time

import torch
from torch import Tensor

from ..errors import MeshError
from ..objective import ElementQuadratic, volume_terms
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
from .landmarks import _landmark_form, _landmark_tensors, landmark_report
from .options import FitError, FitResult
from .problem import _prepare, _Problem

log = logging.getLogger("facemorph.fit")  # the name the fit's log lines have always carried


def _objective_fn(prob: _Problem, data):
    """``fun(x) -> (F, ∇F[, min J/J₀])`` over the free unknowns ``x`` ``(B, n)``, for :func:`~facemorph.lbfgs.lbfgs`."""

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
    lm = getattr(data, "landmarks", None) if prob.opts.data == "surface" else None
    if prob.lm is not None:
        if lm is None:
            lm = _landmark_form(prob, state)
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


#: The line search's feasibility margin (:func:`facemorph.lbfgs.lbfgs`): from a state whose smallest J/J₀
#: is above it no trial step may fold an element; at or below it one may cross (so the search does not stall
#: against the boundary). A round that ends folded is redone with 0 (strict).
FEASIBILITY_MARGIN = 0.05


def _fit_surfaces(mesh, points, opts, weights, normals, attachments, landmarks, truth, callback, initial, device,
                  dtype, on_round=None, initial_projection=None):
    """:func:`fit_surfaces` under its thread setting."""
    t_start = time.perf_counter()
    prob, u_start = _prepare(mesh, points, opts, weights, normals, attachments, initial, device, dtype)
    B = prob.B
    truth = [None] * B if truth is None else list(truth)
    u0 = prob.u0

    def who(b: int) -> str:
        return f"subject {b}: " if B > 1 else ""

    # The points in use are decided on the reference (so a fit resumed round by round decides as an
    # uninterrupted one); the reference's projection gives rms_initial too.
    from ..projection import project_to_faces

    started = any(i is not None for i in (initial or [])) and not bool((u_start == u0).all())
    with torch.no_grad():
        p_ref = project_to_faces(prob.ref, prob.pts, faces=prob.faces, resolution=opts.resolution)
    prob.selected, kept, excl = _select(p_ref, opts, prob.base_w, prob.normals)
    prob.edge_counts = (kept, excl)
    landmarks = None if landmarks is None else list(landmarks)
    prob.lm = _landmark_tensors(prob, landmarks, p_ref)
    first = _Round(u0.expand(B, *u0.shape), p_ref, _weights(p_ref, opts, prob.selected), [])
    first.metrics = [projection_metrics(p_ref.distance[b], first.w[b]) for b in range(B)]
    state = _measure(prob, u_start, first) if started else first
    if started and initial_projection is not None:
        state = _restore_projection(prob, state, initial_projection)
    m0 = first.metrics
    for b in range(B):
        if state.metrics[b]["points_used"] == 0:
            raise MeshError(f"{who(b)}no data point is usable (all beyond the group's boundary, the cut-off or the "
                            "normal test)")
        log.info("%sinitial data RMS %.4g mm over %d points", who(b), m0[b]["rms"], m0[b]["points_used"])
    m_start = list(state.metrics)
    history: list[list[dict]] = [[] for _ in range(B)]
    results: list[FitResult | FitError | None] = [None] * B
    active = torch.ones(B, dtype=torch.bool, device=prob.ref.device)
    stop = ["max_outer"] * B
    data = _data_term(prob, state)
    with torch.no_grad():
        f_initial = [max(float(sum(v[b] for v in _terms(prob, state, data).values())), 1e-300) for b in range(B)]
    kinds = set()
    truth0 = [None if t is None else float(t(prob.ref)) for t in truth]  # the reference's material error
    start_eval = None  # fun at the round's start, when the previous round's end test evaluated it
    from ..lbfgs import lbfgs
    from ..precondition import cost

    refactor_ok = prob.ref.device.type != "cpu" or cost(prob.pattern) <= REFACTOR_FLOPS

    pre = None
    for outer in range(opts.max_outer):
        t_it = time.perf_counter()
        counts0 = [0] * B if pre is None else list(pre.count)
        if pre is None:
            pre = _Preconditioners(prob, state.u, _data_blocks(prob, state.proj, state.w, data), active)
        else:
            # Refactored at every round's start, from the round's state alone, so a round resumed from its
            # checkpoint (parameters and projection: initial_projection) starts exactly as the uninterrupted one
            # did. (Reusing the previous round's factor where the mesh barely moved saved a factorization at
            # times, but a resumed fit does not have it: their rounds ended 3e-3 mm apart.)
            pre.update(prob, state.u, _data_blocks(prob, state.proj, state.w, data), active)
        kinds.add(pre.kind)
        fun = _objective_fn(prob, data)
        if start_eval is None:
            start_eval = fun(prob.unknowns(state.u))
        f_first = start_eval[0]

        def solve(act: Tensor, margin: float):
            """The round's solve for the subjects ``act``: the Gauss–Newton step, then L-BFGS; ``margin`` is
            the line search's feasibility margin (:func:`~facemorph.lbfgs.lbfgs`)."""
            x, info = lbfgs(fun, prob.unknowns(state.u), max_iter=1, history=opts.history_size, tol=opts.inner_tol,
                            active=act, margin=margin, first_step=1.0, precondition=pre.apply, start=start_eval,
                            max_step=prob.max_step)
            # Where the Gauss–Newton step took the objective below half its start, the state moved far (the
            # volume term's Hessian and the normals move with it): the factor is rebuilt where the step ended
            # and L-BFGS goes on from there. Elsewhere, and where a factorization costs more than a second
            # (large meshes: one factorization a round), the round's factor serves the whole round.
            more = act & ~info.converged & (info.iterations > 0)
            f_round = start_eval[0] if start_eval is not None else f_first
            far = (info.f < 0.5 * f_round) & bool(refactor_ok)

            def go_on(x, info, mask):  # the rest of the round's L-BFGS iterations for the subjects ``mask``
                x2, info2 = lbfgs(fun, x, max_iter=opts.max_inner - 1, history=opts.history_size, tol=opts.inner_tol,
                                  active=mask, margin=margin, first_step=1.0, precondition=pre.apply,
                                  start=info.at_end(), max_step=prob.max_step)
                return _merge_solve(x, info, x2, info2, mask, add=True)

            if opts.max_inner > 1 and bool((more & ~far).any()):
                x, info = go_on(x, info, more & ~far)
            more = more & far
            if opts.max_inner > 1 and bool(more.any()):
                u1 = prob.params(x).detach()
                p1 = _expand(prob, data, data.proj) if isinstance(data, _SurfaceData) else state.proj
                pre.update(prob, u1, _data_blocks(prob, p1, state.w, data), more)
                x, info = go_on(x, info, more)
            return x, info

        def inversions(x, mask) -> dict:  # subject -> its inverted-element report, for the subjects ``mask``
            with torch.no_grad():
                u = prob.params(x).detach()
                return {b: prob.ref.with_params(u[b]).inverted_elements(opts.check_samples)
                        for b in range(B) if bool(mask[b])}

        x, info = solve(active, FEASIBILITY_MARGIN)
        reports = inversions(x, active)
        folded = torch.tensor([b in reports and len(reports[b].elements) > 0 for b in range(B)], device=active.device)
        if bool(folded.any()):
            # A round that folded an element (the line search may cross the fold boundary from within
            # FEASIBILITY_MARGIN of it, so as not to stall there) is redone from its start with a strict
            # boundary: slower near a fold, but no element turns inside out. Only if that folds too does
            # the fit fail (below).
            log.info("%d subject(s) folded an element in round %d: the round is redone with a strict "
                     "feasibility boundary", int(folded.sum()), outer + 1)
            pre.update(prob, state.u, _data_blocks(prob, state.proj, state.w, data), folded)
            x_r, info_r = solve(folded, 0.0)
            x, info = _merge_solve(x, info, x_r, info_r, folded, add=False)
            reports.update(inversions(x, folded))
        with torch.no_grad():
            u_new = torch.where(active[:, None, None], prob.params(x), state.u).detach()
        prev, state = state, _measure(prob, u_new, state)
        # The next round's data term, and the predicted remaining decrease ½ gᵀ P g at the round's end with its
        # projections and weights and this round's factor: what another round would still gain.
        data = _data_term(prob, state)
        start_eval = _objective_fn(prob, data)(x)
        dec = 0.5 * (start_eval[1] * pre.apply(start_eval[1])).sum(-1)
        with torch.no_grad():
            tv_all = _terms(prob, state, data)
            V = prob.ref.volume(params=u_new).reshape(B)
        for b in range(B):
            if not bool(active[b]):
                continue
            tv = {k: float(v[b]) for k, v in tv_all.items()}
            total = sum(tv.values())
            err = None
            cur = prob.ref.with_params(u_new[b])
            rep = None
            if not all(math.isfinite(v) for v in tv.values()) or not bool(torch.isfinite(u_new[b]).all()):
                err = FitError(f"{who(b)}fit diverged at outer iteration {outer + 1}: non-finite objective or "
                               "parameters", history[b])
            elif total > opts.divergence_factor * f_initial[b]:
                err = FitError(f"{who(b)}fit diverged at outer iteration {outer + 1}: objective {total:.4g} > "
                               f"{opts.divergence_factor:g} × initial {f_initial[b]:.4g}", history[b])
            else:
                rep = reports[b]  # of the parameters the round ended at (checked above, after any redo)
                if len(rep.elements):
                    err = FitError(
                        f"{who(b)}fit inverted {len(rep.elements)} element(s) at outer iteration {outer + 1}: "
                        f"identifiers {rep.element_ids[:20].tolist()}; raise the volume weight or the smoothing",
                        history[b], rep.element_ids.tolist(), cur,
                    )
            if err is None and state.metrics[b]["points_used"] == 0:
                err = FitError(f"{who(b)}no data point is usable after outer iteration {outer + 1}", history[b])
            if err is not None:
                results[b] = err
                active[b] = False
                log.error("%s", err, extra={"facemorph_raised": True})  # run.log keeps it; the CLI prints the error
                continue
            mb = state.metrics[b]
            rms_prev = prev.metrics[b]["rms"]
            rel_change = abs(rms_prev - mb["rms"]) / max(rms_prev, 1e-300)
            predicted = float(dec[b]) / max(abs(float(start_eval[0][b])), 1e-300)
            reason = None
            if predicted <= opts.decrease_tol:
                reason = "decrease"
            elif opts.noise is not None and mb["rms"] <= opts.noise:
                reason = "noise"
            elif rel_change <= opts.tol:
                reason = "rms_change"
            rec = {
                "iteration": outer + 1,
                **tv,
                "objective": total,
                "rms": mb["rms"],
                "max": mb["max"],
                "points_used": mb["points_used"],
                "points_edge_kept": int(prob.edge_counts[0][b]),
                "points_edge_excluded": int(prob.edge_counts[1][b]),
                "volume_change_percent": 100 * (float(V[b]) - float(prob.V0)) / float(prob.V0),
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
                "preconditioner": pre.kind,
                "factorizations": pre.count[b] - counts0[b],
                "time_s": time.perf_counter() - t_it,
            }
            if truth[b] is not None:
                rec["material_rms"] = float(truth[b](cur))
                rec["material_rms_initial"] = truth0[b]
            history[b].append(rec)
            log.info(
                "%sround %d: data RMS %.4g mm, max %.4g, volume %+.4f %%, %d evaluations%s",
                who(b), rec["iteration"], rec["rms"], rec["max"], rec["volume_change_percent"], rec["evaluations"],
                f", converged ({reason})" if reason else "",
            )
            if callback is not None:
                callback(b, rec)
            if on_round is not None and on_round(b, rec, u_new[b].detach(), _subject_projection(prob, state, b)) \
                    and reason is None:
                reason = "stopped"
            if reason is not None:
                stop[b] = reason
                active[b] = False
        if not bool(active.any()):
            break

    t_total = time.perf_counter() - t_start
    for b in range(B):
        if results[b] is not None:
            continue
        h = history[b]
        mb = state.metrics[b]
        metrics = {
            "rms_initial": m0[b]["rms"],
            "max_initial": m0[b]["max"],
            "rms_start": m_start[b]["rms"],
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
            "converged": stop[b] not in ("max_outer", "stopped"),
            "stop_reason": stop[b],
            "evaluations": sum(r["evaluations"] for r in h),
            "length_scale_mm": prob.length,
            "preconditioner": ",".join(sorted(kinds)),
            "time_s": t_total,
        }
        if B > 1:
            metrics["batch_size"] = B
        if truth[b] is not None:
            metrics["material_rms_initial"] = truth0[b]
            metrics["material_rms_final"] = h[-1]["material_rms"]
        if landmarks is not None and landmarks[b] is not None and len(landmarks[b]):
            k = len(landmarks[b])
            lw = None if state.lm_weights is None else state.lm_weights[b, :k]
            start = prob.ref.with_params(u_start[b])
            metrics["landmarks"] = landmark_report(landmarks[b], start, prob.ref.with_params(state.u[b]), lw)
        results[b] = FitResult(prob.ref.with_params(state.u[b].clone()), metrics, h, opts)
    return results  # type: ignore[return-value]
