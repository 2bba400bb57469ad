"""The inverse map inside a volume mesh: host coordinates (element, ξ) of points, :func:`embed_points`."""

from __future__ import annotations

import logging
from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor

from ...errors import ConfigError, MeshError, OutsideHostError
from ...mesh import HermiteMesh
from .basis import (
    default_tol,
    eval_cell,
    flatten_batch,
    hermite_coefficients,
    mesh_subjects,
)
from .faces import finish_projection, prepare_faces, project_flat

__all__ = ["Embedding", "embed_points"]

log = logging.getLogger("facemorph.fit.projection")  # the package's logger, not the module's


class Embedding(NamedTuple):
    """Host coordinates of points (:func:`embed_points`). ``...`` is the batch shape."""

    elements: Tensor  # (..., N) long
    xi: Tensor  # (..., N, 3)
    residual: Tensor  # (..., N) mm: ‖x(e, ξ) − X‖ (the distance to the host for outside="nearest")
    inside: Tensor  # (..., N) bool


# ---------------------------------------------------------------------------------------------- embedding
def _cell_newton(C: Tensor, p: Tensor, xi: Tensor, max_iter: int, tol: float, lo: float, hi: float
                 ) -> tuple[Tensor, Tensor]:
    """Solve x(ξ) = p per row by damped Newton, ξ kept in [lo, hi]³.

    C ``(m, 4, 4, 4, 3)`` element blocks, p ``(m, 3)``, xi ``(m, 3)`` start. Returns ξ ``(m, 3)`` and the
    residual ‖x(ξ) − p‖ ``(m,)``. Rows whose iterates sit on the guard box twice in a row stop early (the
    root is not in that element).
    """
    M = len(xi)
    xi_out, res_out = xi.clone(), xi.new_empty(M)
    idx = torch.arange(M, device=xi.device)
    c, pp, w = C, p, xi
    x, J = eval_cell(c, w)
    for it in range(max_iter):
        if idx.numel() == 0:
            break
        r = x - pp
        r0 = r.norm(dim=-1)
        step, info = torch.linalg.solve_ex(J, -r[..., None])
        step = step[..., 0]
        bad = (info != 0) | ~torch.isfinite(step).all(-1)
        if bool(bad.any()):
            # Singular Jacobian (collapsed element): a damped least-squares step instead.
            Jb, rb = J[bad], r[bad]
            JtJ = Jb.transpose(-1, -2) @ Jb
            lam = 1e-10 * JtJ.diagonal(dim1=-2, dim2=-1).sum(-1) + torch.finfo(J.dtype).tiny
            A = JtJ + lam[:, None, None] * torch.eye(3, dtype=J.dtype, device=J.device)
            sb, _ = torch.linalg.solve_ex(A, -(Jb.transpose(-1, -2) @ rb[..., None]))
            step[bad] = torch.nan_to_num(sb[..., 0])
        new = (w + step).clamp(lo, hi)
        xn, Jn = eval_cell(c, new)
        rn = (xn - pp).norm(dim=-1)
        ok = (rn <= (1 - 1e-4) * r0) | ((new - w).abs().amax(-1) <= 1e-9)
        bad = torch.nonzero(~ok).reshape(-1)
        alpha = torch.ones_like(r0)
        for _ls in range(12):
            if bad.numel() == 0:
                break
            alpha[bad] *= 0.5
            nb = (w[bad] + alpha[bad, None] * step[bad]).clamp(lo, hi)
            xb, Jb = eval_cell(c[bad], nb)
            rb = (xb - pp[bad]).norm(dim=-1)
            gd = (rb <= (1 - 1e-4 * alpha[bad]) * r0[bad]) | ((nb - w[bad]).abs().amax(-1) <= 1e-9)
            new[bad], xn[bad], Jn[bad], rn[bad], ok[bad] = nb, xb, Jb, rb, gd
            bad = bad[~gd]
        new = torch.where(ok[:, None], new, w)
        x = torch.where(ok[:, None], xn, x)
        J = torch.where(ok[:, None, None], Jn, J)
        rcur = torch.where(ok, rn, r0)
        # Two iterates in a row on the guard box: the root is not in this element (or far outside it).
        clamped = ((new <= lo) | (new >= hi)).any(-1) & ((w <= lo) | (w >= hi)).any(-1)
        done = ((new - w).abs().amax(-1) <= tol) | ~ok | clamped
        if it == max_iter - 1:
            done = torch.ones_like(done)
        di = idx[done]
        xi_out[di], res_out[di] = new[done], rcur[done]
        keep = ~done
        idx, c, pp, w, x, J = idx[keep], c[keep], pp[keep], new[keep], x[keep], J[keep]
    if idx.numel():  # max_iter == 0
        xi_out[idx], res_out[idx] = w, (x - pp).norm(dim=-1)
    return xi_out, res_out


def _report(mask: Tensor, batch: tuple, N: int):
    m = mask.reshape(*batch, N).cpu().numpy()
    return np.nonzero(m)[0] if not batch else np.argwhere(m)


@torch.no_grad()
def embed_points(
    mesh: HermiteMesh,
    points: Tensor,
    tol: float = 1e-10,
    outside: str = "error",
    max_candidates: int = 8,
    samples: int = 5,
    margin: float = 0.1,
    max_iter: int = 50,
    residual_tol: float | None = None,
) -> Embedding:
    """Host coordinates (element, ξ ∈ [0, 1]³) of points inside a volume mesh: solve x(e, ξ) = X.

    Candidate elements are those whose bounding box (of ``samples``³ sampled points, padded by ``margin``
    times its largest side) contains the point, nearest box centres first, at most ``max_candidates``.
    Each is solved by vectorised damped Newton from its nearest sample; a candidate holds the point when
    ξ ∈ [−tol, 1 + tol]³ and the residual is below ``residual_tol``. Among those the lowest element index
    wins, so points on shared faces, edges and nodes are resolved consistently; ξ is then clamped to [0, 1].

    Args:
        mesh: 3-D mesh with parameters ``(..., P, 3)``.
        points: ``(N, 3)`` or ``(..., N, 3)`` mm; the batch shapes of mesh and points broadcast.
        tol: how far outside [0, 1] a ξ may be and still count as inside.
        outside: what to do with points no element holds: ``"error"`` raises :class:`OutsideHostError`;
            ``"nearest"`` maps them to the nearest point of the external faces (ξ on the boundary,
            ``residual`` = distance to the host); ``"extrapolate"`` solves x(e, ξ) = X with ξ free to leave
            [0, 1] in the element of that nearest boundary point (ξ is kept within [−10, 11]; a point the
            cubic cannot reach keeps a large ``residual`` and a warning is logged). Either way ``inside`` is
            False for them and a warning gives their count.
        max_candidates: candidate elements tried per point.
        samples, margin: the bounding boxes (samples per direction, padding as a fraction of the box).
        residual_tol: accepted ‖x(e, ξ) − X‖ in mm (default ``max(1e-10, 1000 eps)`` × the mesh's extent).

    Returns:
        :class:`Embedding` with batch shape ``broadcast(mesh batch, points batch)``.

    Raises:
        MeshError: not a volume mesh, or bad point shapes.
        OutsideHostError: ``outside="error"`` and some points lie outside; ``.indices`` lists them (the
            message shows the first 20 and the count).
        ValueError: an unknown ``outside`` policy.

    Example:
        >>> from facemorph.mesh.builders import box_mesh
        >>> m = box_mesh((2, 1, 1), size=(2.0, 1.0, 1.0))
        >>> emb = embed_points(m, torch.tensor([[1.5, 0.25, 0.5]], dtype=torch.float64))
        >>> emb.elements, emb.xi
        (tensor([1]), tensor([[0.5000, 0.2500, 0.5000]], dtype=torch.float64))
    """
    if outside not in ("error", "nearest", "extrapolate"):
        raise ConfigError(f"outside must be 'error', 'nearest' or 'extrapolate', got {outside!r}")
    if mesh.dim != 3:
        raise MeshError(f"embedding needs a volume (3-D) mesh, got dimension {mesh.dim}")
    batch, p, sub, N = flatten_batch(mesh, points)
    dt = mesh.dtype
    C = hermite_coefficients(mesh, mesh_subjects(mesh))  # (S, E, 4, 4, 4, 3)
    S, E = C.shape[0], mesh.n_elements
    Cf = C.reshape(S * E, 4, 4, 4, 3)
    boxes = _ElementBoxes(*_element_boxes(Cf, S, E, samples, margin, dt, mesh.device))
    if residual_tol is None:
        residual_tol = max(1e-10, 1000 * torch.finfo(dt).eps) * max(boxes.extent, 1.0)
    xtol = default_tol(dt)
    cand = _candidates(p, sub, boxes, min(int(max_candidates), E))
    elements, xi = _solve_candidates(Cf, boxes, p, sub, cand, E, tol, residual_tol, max_iter, xtol)
    inside = elements < E
    xi = xi.clamp(0, 1)
    elements = torch.where(inside, elements, torch.zeros_like(elements))
    residual = _residuals(Cf, p, sub, elements, xi, inside, E)
    out = ~inside
    if bool(out.any()):
        idx = _report(out, batch, N)
        if outside == "error":
            raise _outside_error(idx, tol, residual_tol)
        log.warning("%d point(s) outside the host mesh, mapped by outside=%r", len(idx), outside)
        oi = torch.nonzero(out).reshape(-1)
        el_o, xi_o, d_o = _map_outside(mesh, Cf, p[oi], sub[oi], outside, max_iter, xtol, residual_tol)
        elements[oi], xi[oi], residual[oi] = el_o, xi_o, d_o
    sh = (*batch, N)
    return Embedding(elements.reshape(sh), xi.reshape(*sh, 3), residual.reshape(sh), inside.reshape(sh))


class _ElementBoxes(NamedTuple):
    sxi: Tensor  # (G, 3) the sample ξ, ξ1 fastest
    spts: Tensor  # (S·E, G, 3) the samples' positions
    cen: Tensor  # (S, E, 3) padded bounding box centres
    half: Tensor  # (S, E, 3) and half sides
    extent: float  # mm: diagonal of all the samples' bounding box


def _element_boxes(Cf: Tensor, S: int, E: int, samples: int, margin: float, dt: torch.dtype, dev):
    """Every element's ``samples``³ sample points and their bounding box, padded by ``margin`` times its
    largest side (the fields of :class:`_ElementBoxes`)."""
    ns = max(2, int(samples))
    t = torch.linspace(0, 1, ns, dtype=dt, device=dev)
    g3, g2, g1 = torch.meshgrid(t, t, t, indexing="ij")
    sxi = torch.stack([g1.reshape(-1), g2.reshape(-1), g3.reshape(-1)], -1)  # (G, 3), ξ1 fastest
    G = len(sxi)
    spts = eval_cell(Cf.repeat_interleave(G, 0), sxi.repeat(S * E, 1), jac=False)[0].reshape(S, E, G, 3)
    lo, hi = spts.amin(2), spts.amax(2)  # (S, E, 3)
    extent = float((hi.amax((0, 1)) - lo.amin((0, 1))).norm()) if E else 1.0
    pad = margin * (hi - lo).amax(-1, keepdim=True) + 1e-9 * max(extent, 1.0)
    lo, hi = lo - pad, hi + pad
    return sxi, spts.reshape(S * E, G, 3), (lo + hi) / 2, (hi - lo) / 2, extent


def _candidates(p: Tensor, sub: Tensor, boxes: _ElementBoxes, K: int) -> Tensor:
    """Up to ``K`` elements whose box holds each point, nearest box centres first ``(M, K)`` (−1: none)."""
    M, E = len(p), boxes.cen.shape[1]
    cand = torch.full((M, K), -1, dtype=torch.long, device=p.device)
    step = max(1, (1 << 20) // max(3 * E, 1))
    for a in range(0, M, step):
        sl = slice(a, a + step)
        ps, ss = p[sl], sub[sl]
        score = ((ps[:, None] - boxes.cen[ss]).abs() / boxes.half[ss]).amax(-1)  # (n, E): ≤ 1 inside the box
        score = torch.where(score <= 1, score, torch.full_like(score, float("inf")))
        val, ce = score.topk(K, dim=1, largest=False)
        cand[sl] = torch.where(torch.isfinite(val), ce, torch.full_like(ce, -1))
    return cand


def _solve_candidates(Cf: Tensor, boxes: _ElementBoxes, p: Tensor, sub: Tensor, cand: Tensor, E: int, tol: float,
                      residual_tol: float, max_iter: int, xtol: float) -> tuple[Tensor, Tensor]:
    """Element ``(M,)`` (``E`` where none holds the point) and ξ ``(M, 3)`` of every point, from its candidates."""
    M, K = cand.shape
    dt, dev = p.dtype, p.device
    sxi, Sf = boxes.sxi, boxes.spts
    G = len(sxi)
    # Candidates in rank order. A point found strictly inside an element (farther than `interior` from its
    # boundary in ξ) can be in no other; points on or near element boundaries try all their candidates and
    # keep the lowest element index that holds them.
    interior = 1e-6
    elements = torch.full((M,), E, dtype=torch.long, device=dev)
    xi = torch.zeros(M, 3, dtype=dt, device=dev)
    pending = torch.ones(M, dtype=torch.bool, device=dev)
    for j in range(K):
        pi = torch.nonzero(pending & (cand[:, j] >= 0)).reshape(-1)
        if pi.numel() == 0:
            continue
        ce = cand[pi, j]
        qi = sub[pi] * E + ce
        # Start from the element's sample nearest to the point.
        seed = torch.empty(len(pi), 3, dtype=dt, device=dev)
        cs = max(1, (1 << 20) // (3 * G))
        for a in range(0, len(pi), cs):
            sl = slice(a, a + cs)
            seed[sl] = sxi[((Sf[qi[sl]] - p[pi[sl], None]) ** 2).sum(-1).argmin(-1)]
        xis, res = _cell_newton(Cf[qi], p[pi], seed, max_iter, xtol, -0.5, 1.5)
        hold = ((xis >= -tol) & (xis <= 1 + tol)).all(-1) & (res <= residual_tol)
        take = hold & (ce < elements[pi])
        elements[pi[take]], xi[pi[take]] = ce[take], xis[take]
        deep = hold & (torch.minimum(xis, 1 - xis).amin(-1) > interior)
        pending[pi[deep]] = False
    return elements, xi


def _map_outside(mesh: HermiteMesh, Cf: Tensor, p: Tensor, sub: Tensor, outside: str, max_iter: int, xtol: float,
                 residual_tol: float) -> tuple[Tensor, Tensor, Tensor]:
    """Element, ξ and residual of points outside the host by the ``"nearest"`` or ``"extrapolate"`` policy."""
    E = mesh.n_elements
    fs = prepare_faces(mesh, None, None, 8)
    row, uv, _ = project_flat(fs, p, sub, 16, "auto", max_iter, xtol)
    el_o, _, xi_o, _, d_o, _, _, _ = finish_projection(fs, p, sub, row, uv, xtol, 3)
    if outside == "extrapolate":
        co = Cf[sub * E + el_o]
        xi_o, d_o = _cell_newton(co, p, xi_o, max_iter, xtol, -10.0, 11.0)
        failed = d_o > residual_tol
        if bool(failed.any()):
            log.warning(
                "%d point(s) could not be extrapolated from their nearest element (residual up to %.3g mm)",
                int(failed.sum()), float(d_o.max()),
            )
    return el_o, xi_o, d_o


def _residuals(Cf: Tensor, p: Tensor, sub: Tensor, elements: Tensor, xi: Tensor, inside: Tensor, E: int) -> Tensor:
    """‖x(e, ξ) − X‖ ``(M,)`` of the points inside (NaN elsewhere)."""
    residual = torch.full((len(p),), float("nan"), dtype=p.dtype, device=p.device)
    if bool(inside.any()):
        ii = torch.nonzero(inside).reshape(-1)
        residual[ii] = (eval_cell(Cf[sub[ii] * E + elements[ii]], xi[ii], jac=False)[0] - p[ii]).norm(dim=-1)
    return residual


def _outside_error(idx: np.ndarray, tol: float, residual_tol: float) -> OutsideHostError:
    """The error for points outside the host (``outside="error"``): the first 20 indices and the count."""
    n_out = len(idx)
    shown = [tuple(int(v) for v in r) if np.ndim(r) else int(r) for r in idx[:20]]
    return OutsideHostError(
        f"{n_out} point(s) lie outside the host mesh (ξ tolerance {tol:g}, residual tolerance "
        f"{residual_tol:g} mm): indices {shown}{f' and {n_out - 20} more' if n_out > 20 else ''}",
        indices=idx,
    )
