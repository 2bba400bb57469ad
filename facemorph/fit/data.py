"""The data term: which points a fit uses and their weights, a round's exact projection (:class:`_Round`),
and the round's data term (point-to-surface, re-projected at every evaluation, or the point form) with its
Gauss–Newton blocks."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch
from torch import Tensor

from ..errors import MeshError
from .landmarks import _landmark_form, _landmark_value, _LandmarkTerm
from .objective import ElementQuadratic, quadratic_from_points, robust_weights
from .options import FitOptions
from .problem import _per_subject_mean, _Problem, _take

if TYPE_CHECKING:
    from .projection import Projection


def projection_metrics(proj, weights: Tensor | None = None) -> dict:
    """RMS / max / mean of projection distances over the points used (weight > 0); ``proj`` is a
    :class:`~facemorph.fit.projection.Projection` or its ``distance`` tensor."""
    d = proj if isinstance(proj, Tensor) else proj.distance
    use = torch.ones_like(d, dtype=torch.bool) if weights is None else weights > 0
    du = d[use]
    if du.numel() == 0:
        return {"rms": float("nan"), "max": float("nan"), "mean": float("nan"), "points_used": 0}
    return {
        "rms": float(du.pow(2).mean().sqrt()),
        "max": float(du.max()),
        "mean": float(du.mean()),
        "points_used": int(du.numel()),
    }


# ---------------------------------------------------------------------------------------------- data weights
def _select(proj, opts: FitOptions, base: Tensor, normals: Tensor | None) -> tuple[Tensor, Tensor, Tensor]:
    """Which points a fit uses, decided once on the projection onto the reference: weights ``(B, N)``
    (``base`` where used, else 0) and per subject how many points beyond the group's free edge were kept
    and excluded ``(B,)``.

    The boundary rule: ``exclude_boundary=True`` excludes every point whose closest point is on the group's
    free edge, ``False`` keeps them, ``"auto"`` decides per edge of a face: where the points beyond it lie
    within ``edge_width`` widths σ of the surface (the scan covers exactly the model's skin there, and the
    edge may still have to move) they are kept; where more than a quarter of them lie farther (the scan
    extends past the model there: neck, ears, hair) all of them are excluded. σ is the interior points'
    robust scale (1.4826 × their median distance: on the reference it includes the misfit; at least
    ``noise`` when given).
    The normal test drops points whose normal is more than ``normal_angle`` from the surface's (a zero
    normal, as a batch pads a subject given without normals, is no normal: its point is kept). The
    selection is not revisited by later rounds: a fit that could drop the points it fits worst would slide
    its surface away from them.
    """
    w = base.to(proj.distance).clone()
    onb = proj.on_boundary & (w > 0)
    if opts.exclude_boundary is True:
        keep_edge = torch.zeros_like(onb)
    elif opts.exclude_boundary is False:
        keep_edge = onb
    else:
        inner = (w > 0) & ~proj.on_boundary
        d = torch.where(inner, proj.distance, torch.full_like(proj.distance, float("nan")))
        sigma = 1.4826 * torch.nanmedian(d, dim=-1).values
        if opts.noise is not None:
            sigma = torch.clamp(sigma, min=opts.noise)
        thr = torch.nan_to_num(opts.edge_width * sigma, nan=float("inf"))
        near = proj.distance <= thr[:, None]
        # The face edge each point lies beyond (u = 0, u = 1, v = 0, v = 1: the first one its uv touches).
        uv = proj.uv
        eps = 1e-9
        side = torch.stack([uv[..., 0] <= eps, uv[..., 0] >= 1 - eps, uv[..., 1] <= eps, uv[..., 1] >= 1 - eps], -1)
        side = side.to(torch.int64).argmax(-1)
        B = w.shape[0]
        key = ((torch.arange(B, device=w.device)[:, None] * (8 * prob_elements(proj)) + proj.elements * 8 + proj.faces)
               * 4 + side)
        k_on, k_far = key[onb], (onb & ~near)[onb].to(w)
        if len(k_on):
            uniq, inv = torch.unique(k_on, return_inverse=True)
            frac = torch.zeros(len(uniq), dtype=w.dtype, device=w.device).index_add_(0, inv, k_far)
            frac = frac / torch.bincount(inv, minlength=len(uniq)).to(w)
            ok_edge = torch.zeros_like(onb)
            ok_edge[onb] = (frac <= 0.25)[inv]
            keep_edge = onb & near & ok_edge
        else:
            keep_edge = onb
    w = w * (~proj.on_boundary | keep_edge).to(w)
    if normals is not None and opts.normal_angle is not None:
        nn = normals.norm(dim=-1)
        cos = (normals * proj.normal).sum(-1) / nn.clamp(min=1e-300)
        # A zero normal is none (a batch pads the subjects given without normals with zeros): no test.
        w = w * ((cos >= math.cos(math.radians(opts.normal_angle))) | (nn == 0)).to(w)
    return w, (keep_edge & (w > 0)).sum(-1), (onb & ~keep_edge).sum(-1)


def prob_elements(proj) -> int:
    """An upper bound of the element indices of a projection (for keys that combine subject and element)."""
    return int(proj.elements.max()) + 1 if proj.elements.numel() else 1


def _weights(proj, opts: FitOptions, selected: Tensor) -> Tensor:
    """A round's weights ``(B, N)``: the selected points' (:func:`_select`), less those beyond the cut-off,
    times the robust loss's IRLS weights."""
    w = selected.to(proj.distance)
    if opts.cutoff is not None:
        w = w * (proj.distance <= opts.cutoff).to(w)
    if opts.robust != "none":
        w = w * robust_weights(proj.distance, opts.robust, opts.robust_scale)
    return w


def _metric(proj, sliding: float) -> Tensor:
    """Per-point residual metrics ``G`` ``(..., N, 3, 3)``, ``rᵀ G r`` with ``r = x(e, ξ) − p``.

    Inside the group ``G = n nᵀ + s² (I − n nᵀ)``: the residual's part along the surface normal ``n`` counts
    fully and its tangential part with weight ``s²``. Points beyond a free edge (closest point on it) keep
    their full residual across the edge and slide only along it, ``G = I − (1 − s²) t tᵀ``; at a corner
    ``G = I``. With ``s = 0`` this is the Gauss–Newton Hessian of the squared distance to the surface (the
    normal projector, or the projector across the edge): the point-to-surface term's.
    """
    n, t = proj.normal, proj.edge_tangent
    eye = torch.eye(3, dtype=n.dtype, device=n.device)
    s2 = sliding * sliding
    inside = s2 * eye + (1 - s2) * n[..., :, None] * n[..., None, :]
    edge = eye - (1 - s2) * t[..., :, None] * t[..., None, :]
    return torch.where(proj.on_boundary[..., None, None], edge, inside)


# ---------------------------------------------------------------------------------------------- one round
class _SurfaceData:
    """The point-to-surface data term of one round: the points' weights are the round's; their closest
    points are renewed at every evaluation (:class:`~facemorph.fit.projection.SurfaceTracker`, from the last
    ones)."""

    def __init__(self, prob: _Problem, proj, w: Tensor) -> None:
        from .projection import SurfaceTracker

        self.prob, self.w = prob, w
        self.wsum = w.sum(-1).clamp_min(1e-300)
        self.idx = None
        self.full = proj
        if prob.B == 1:  # only the points in use are re-projected
            self.idx = torch.nonzero(w[0] > 0).reshape(-1)
            proj = _take(proj, self.idx)
            self.pts, self.wu = prob.pts[:, self.idx], w[:, self.idx]
        else:
            self.pts, self.wu = prob.pts, w
        self.tracker = SurfaceTracker(prob.ref.with_params(prob.u0.expand(prob.B, *prob.u0.shape)), self.pts, proj,
                                      prob.faces)

    @property
    def proj(self):
        return self.tracker.projection()

    landmarks: _LandmarkTerm | None = None  # the round's landmark term (_landmark_form, data="surface")

    def __call__(self, u: Tensor) -> Tensor:
        self.tracker.update(u)
        f = self.tracker.data_term(u, self.wu) / self.wsum
        return f if self.landmarks is None else f + _landmark_value(self.prob, self.landmarks, u)


def _expand(prob: _Problem, data: _SurfaceData, proj):
    """A surface data term's current projection for all points (it may hold the used points only)."""
    if data.idx is None:
        return proj
    full = data.full
    return type(full)(*[f.index_copy(1, data.idx, p) for f, p in zip(full, proj)])


def _projector_vectors(proj) -> Tensor:
    """``(B, N, 3, 3)`` vectors whose outer products sum to the point-to-surface Gauss–Newton metric of
    :func:`_metric` with ``s = 0``: the normal inside the group; the normal and the in-plane normal of the
    free edge beyond it; the three axes at a corner (zero vectors elsewhere)."""
    n, t, onb = proj.normal, proj.edge_tangent, proj.on_boundary
    edge = onb & (t.norm(dim=-1) > 0.5)
    corner = onb & ~edge
    m = torch.linalg.cross(n, t, dim=-1)
    eye = torch.eye(3, dtype=n.dtype, device=n.device).expand(*n.shape[:-1], 3, 3)
    V = torch.zeros(*n.shape[:-1], 3, 3, dtype=n.dtype, device=n.device)
    V[..., 0, :] = torch.where(corner[..., None], eye[..., 0, :], n)
    V[..., 1, :] = torch.where(corner[..., None], eye[..., 1, :], torch.where(edge[..., None], m, torch.zeros_like(m)))
    V[..., 2, :] = torch.where(corner[..., None], eye[..., 2, :], torch.zeros_like(m))
    return V


def _data_blocks(prob: _Problem, proj, w: Tensor, data=None) -> Tensor:
    """The round's data Hessian as coupled element blocks ``(B, E, 3L, 3L)``: exact for ``data="point"``
    (from the round's form ``data`` when given), the Gauss–Newton Hessian of the point-to-surface term for
    ``data="surface"``."""
    if prob.opts.data == "point":
        return 2 * (data if isinstance(data, ElementQuadratic) else _data_form(prob, proj, w)).coupled_hessian()
    from .objective import gauss_newton_blocks

    H = gauss_newton_blocks(prob.ref, proj.elements, proj.xi, _projector_vectors(proj), w, prob.live)
    H.mul_((2 / w.sum(-1).clamp_min(1e-300))[:, None, None, None])  # in place: (B, E, 3L, 3L) is large
    lm = getattr(data, "landmarks", None)
    return H if lm is None else lm.add_hessian(prob, H)


def _data_form(prob: _Problem, proj, w: Tensor) -> ElementQuadratic:
    """The round's data form: the point-to-point (or sliding) term of ``data="point"``, or the Gauss–Newton
    model of the point-to-surface term (the normal projector, or the projector across a free edge)."""
    opts = prob.opts
    sliding = 0.0 if opts.data == "surface" else opts.sliding
    metric = _metric(proj, sliding) if sliding < 1 else None
    q = quadratic_from_points(prob.ref, proj.elements, proj.xi, prob.pts, w, metric=metric, dofs=prob.live)
    return _per_subject_mean(q, w.sum(-1))


def _data_term(prob: _Problem, state: _Round):
    """The round's data term: the point-to-surface one (re-projected) or the point form; with the landmark
    term added where there are landmarks."""
    lm = _landmark_form(prob, state)
    if prob.opts.data == "surface":
        assert lm is None or isinstance(lm, _LandmarkTerm)  # _landmark_form's term for data="surface"
        d = _SurfaceData(prob, state.proj, state.w)
        d.landmarks = lm
        return d
    assert lm is None or isinstance(lm, ElementQuadratic)  # _landmark_form's form for data="point"
    form = _data_form(prob, state.proj, state.w)
    return form if lm is None else form + lm


@dataclass
class _Round:
    """The state between rounds: parameters, the exact projection and weights there, and the data RMS."""

    u: Tensor  # (B, P, 3)
    proj: Projection
    w: Tensor
    metrics: list[dict]
    lm_weights: Tensor | None = None  # (B, K) the landmarks' weights in the round that starts here


def _measure(prob: _Problem, u: Tensor, previous: _Round | None = None) -> _Round:
    """Project the data onto the fitting faces exactly, weigh them, summarise (``previous``: the round
    before, whose projection seeds the Newton solves: the same minima, found in fewer steps)."""
    from .projection import project_to_faces

    assert prob.selected is not None, "the points in use are chosen (FitRounds) before any round is measured"
    with torch.no_grad():
        mesh = prob.ref.with_params(u)
        start = None if previous is None else previous.proj
        if prob.B == 1 and previous is not None:
            # One subject: only the points in use are projected; the others keep their earlier projection.
            idx = torch.nonzero(prob.selected[0] > 0).reshape(-1)
            sub = project_to_faces(mesh, prob.pts[:, idx], faces=prob.faces, resolution=prob.opts.resolution,
                                   start=_take(previous.proj, idx))
            p = type(previous.proj)(*[f.index_copy(1, idx, q) for f, q in zip(previous.proj, sub)])
        else:
            p = project_to_faces(mesh, prob.pts, faces=prob.faces, resolution=prob.opts.resolution, start=start)
    w = _weights(p, prob.opts, prob.selected)
    return _Round(u, p, w, [projection_metrics(p.distance[b], w[b]) for b in range(prob.B)])


def _subject_projection(prob: _Problem, state: _Round, b: int) -> dict[str, Tensor]:
    """Subject ``b``'s exact projection in ``state`` (its ``N`` rows), as ``on_round`` hands it out."""
    n = prob.n_pts[b]
    return {k: t[b, :n].detach() for k, t in zip(state.proj._fields, state.proj)}


def _restore_projection(prob: _Problem, state: _Round, stored) -> _Round:
    """``state`` with each subject's stored projection (``initial_projection``) in place of the one just
    measured, and its weights and metrics from it."""
    if len(stored) != prob.B:
        raise MeshError(f"initial_projection: {len(stored)} entries for {prob.B} subjects")
    fields = [t.clone() for t in state.proj]
    for b, s in enumerate(stored):
        if s is None:
            continue
        n = prob.n_pts[b]
        for k, name in enumerate(state.proj._fields):
            t = torch.as_tensor(s[name]).to(fields[k].device, fields[k].dtype)
            if t.shape != fields[k][b, :n].shape:
                raise MeshError(f"initial_projection: subject {b}'s {name} has shape {tuple(t.shape)}, the fit's "
                                f"{tuple(fields[k][b, :n].shape)}")
            fields[k][b, :n] = t
    proj = type(state.proj)(*fields)
    assert prob.selected is not None, "the points in use are chosen (FitRounds) before a projection is restored"
    w = _weights(proj, prob.opts, prob.selected)
    return _Round(state.u, proj, w, [projection_metrics(proj.distance[b], w[b]) for b in range(prob.B)])
