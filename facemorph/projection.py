"""Closest points on face groups, and the inverse map (point -> element, ξ) inside a volume mesh.

Both are fixed-point computations (``DESIGN.md`` §5): they run under ``torch.no_grad`` and return plain tensors
(no graph) that a fit holds fixed between re-projections.

Internally every element is rewritten as a tensor of *cubic Hermite coefficients*
``c[a₁, a₂, a₃]`` (``a = 2 i + k``: node ``i``, derivative label ``k`` per direction), so that

    x(ξ) = Σ c[a₁, a₂, a₃] φ_{a₁}(ξ₁) φ_{a₂}(ξ₂) φ_{a₃}(ξ₃),  φ = (ψ⁰₁, ψ¹₁, ψ⁰₂, ψ¹₂).

A linear Lagrange direction is rewritten exactly as Hermite (values at both ends, derivative = their
difference), so one code path serves every basis. A face is then a *slice* of that tensor (on ξ_d = 0 only
``a_d = 0`` survives, on ξ_d = 1 only ``a_d = 2``): a bicubic ``(4, 4, 3)`` coefficient block per face, which
the Newton iterations gather per point and contract with 1-D basis values, cheaper than the 64-function
element basis.

This module imports torch and numpy only (scipy's ``cKDTree`` is imported inside the seeding function when
it is available; a chunked torch brute-force search is the fallback and the choice off the CPU).
"""

from __future__ import annotations

import logging
from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor

from . import hermite
from .errors import MeshError, OutsideHostError
from .mesh import HermiteMesh

__all__ = ["Projection", "Embedding", "project_to_faces", "reproject", "SurfaceTracker", "embed_points",
           "hermite_coefficients"]

log = logging.getLogger(__name__)

# Per face number f (0: a 2-D mesh's element itself; 1..6: hex faces), the value of the fixed ξ direction,
# whether x_u × x_v points into the element (faces 1, 4, 5) so that the outward normal needs a flip, and
# where element ξ takes its components from: xi = [u, v, value][_XI_SRC[f]] (u, v: the free directions in
# increasing order, as in ``mesh.face_xi``).
_FIXED_VAL = torch.tensor([0.0, 0.0, 1.0, 0.0, 1.0, 0.0, 1.0])
_FLIP = torch.tensor([False, True, False, False, True, True, False])
_XI_SRC = torch.tensor([[0, 1, 2], [2, 0, 1], [2, 0, 1], [0, 2, 1], [0, 2, 1], [0, 1, 2], [0, 1, 2]])
# Face-local corners (u fastest: (0,0), (1,0), (0,1), (1,1)) of the edges u=0, u=1, v=0, v=1.
_EDGE_CORNERS = np.array([[0, 2], [1, 3], [0, 1], [2, 3]])


class Projection(NamedTuple):
    """Closest points on a face group (:func:`project_to_faces`). ``...`` is the batch shape."""

    elements: Tensor  # (..., N) long: element index of the closest point
    faces: Tensor  # (..., N) long: face number 1..6 (0 for a 2-D mesh: the element itself)
    xi: Tensor  # (..., N, dim) element ξ of the closest point
    uv: Tensor  # (..., N, 2) face coordinates (free ξ directions in increasing order)
    points_on_surface: Tensor  # (..., N, 3) mm
    distance: Tensor  # (..., N) mm
    normal: Tensor  # (..., N, 3) outward unit normal of the face at the closest point
    on_boundary: Tensor  # (..., N) bool: closest point on a free edge of the group (point lies beyond it)
    edge_tangent: Tensor  # (..., N, 3) unit tangent of that free edge; zero off the boundary and at corners


class Embedding(NamedTuple):
    """Host coordinates of points (:func:`embed_points`). ``...`` is the batch shape."""

    elements: Tensor  # (..., N) long
    xi: Tensor  # (..., N, 3)
    residual: Tensor  # (..., N) mm: ‖x(e, ξ) − X‖ (the distance to the host for outside="nearest")
    inside: Tensor  # (..., N) bool


# ---------------------------------------------------------------------------------------------- basis
def _h4(t: Tensor, order: int) -> Tensor:
    """The 4 cubic Hermite functions (``a = 2 i + k``) or a derivative at ``t`` ``(m,)``: ``(m, 4)``."""
    return hermite.hermite_1d(t, order).reshape(*t.shape, 4)


#: Monomial coefficients of the 4 cubic Hermite functions (a = 2 i + k) and their 1st/2nd/3rd derivatives:
#: ``[1, t, t², t³] @ _HC[:, 4 j : 4 j + 4]`` is the j-th derivative (the same functions as :func:`hermite.hermite_1d`).
_HC = torch.tensor([
    # value                    d/dt                      d²/dt²                    d³/dt³
    [1, 0, 0, 0,               0, 1, 0, 0,               -6, -4, 6, -2,            12, 6, -12, 6],
    [0, 1, 0, 0,               -6, -4, 6, -2,            12, 6, -12, 6,            0, 0, 0, 0],
    [-3, -2, 3, -1,            6, 3, -6, 3,              0, 0, 0, 0,               0, 0, 0, 0],
    [2, 1, -2, 1,              0, 0, 0, 0,               0, 0, 0, 0,               0, 0, 0, 0],
], dtype=torch.float64)


def _h4_orders(t: Tensor, K: int) -> Tensor:
    """The 4 cubic Hermite functions and their derivatives of orders 0..K−1 at ``t`` ``(m,)``: ``(m, K, 4)``,
    as one product of the monomials with :data:`_HC`."""
    P = torch.stack([torch.ones_like(t), t, t * t, t * t * t], -1)  # (m, 4)
    return (P @ _HC[:, : 4 * K].to(t)).reshape(*t.shape, K, 4)


def hermite_coefficients(mesh: HermiteMesh, params: Tensor | None = None) -> Tensor:
    """Per-element cubic Hermite coefficient tensors ``(..., E, 4, 4, 3)`` (2-D) or ``(..., E, 4, 4, 4, 3)``.

    ``x(ξ) = Σ c[a₁, …] Π φ_{a_d}(ξ_d)`` with ``φ`` the four cubic Hermite functions and ``a = 2 i + k``
    (node ``i``, label ``k``). Linear directions are rewritten exactly as Hermite. Differentiable in the
    parameters.

    Raises:
        MeshError: a 1-D mesh.
    """
    if mesh.dim not in (2, 3):
        raise MeshError(f"projection needs a 2-D or 3-D mesh, got dimension {mesh.dim}")
    X = mesh.element_dofs(params)  # (..., E, L, 3), L node-major: (i_d..i_1, k_d..k_1)
    d = mesh.dim
    nk = [2 if k == "hermite" else 1 for k in mesh.basis]
    lead = X.shape[:-2]
    nb = len(lead)
    X = X.reshape(*lead, *([2] * d), *reversed(nk), 3)
    perm = list(range(nb))
    for j in range(d):
        perm += [nb + d - 1 - j, nb + 2 * d - 1 - j]  # (i_j, k_j)
    C = X.permute(*perm, nb + 2 * d).reshape(*lead, *[2 * n for n in nk], 3)
    for j, n in enumerate(nk):
        if n == 1:
            # (1 − ξ) c₀ + ξ c₁ in Hermite form: values c₀, c₁ and slope c₁ − c₀ at both nodes.
            T = torch.tensor([[1.0, 0.0], [-1.0, 1.0], [0.0, 1.0], [-1.0, 1.0]], dtype=C.dtype, device=C.device)
            C = torch.movedim(torch.movedim(C, nb + j, -1) @ T.T, -1, nb + j)
    return C


def _face_coefficients(C: Tensor, faces: np.ndarray, dim: int) -> Tensor:
    """Bicubic coefficient blocks ``(..., F, 4, 4, 3)`` of face rows ``(F, 2)`` from element tensors ``C``."""
    el = torch.as_tensor(faces[:, 0], device=C.device)
    if dim == 2:
        return C[..., el, :, :, :]
    out = C.new_empty(*C.shape[:-5], len(faces), 4, 4, 3)
    for f in range(1, 7):
        sel = np.nonzero(faces[:, 1] == f)[0]
        if len(sel):
            d, v = divmod(f - 1, 2)
            s = torch.as_tensor(sel, device=C.device)
            out[..., s, :, :, :] = C[..., el[s], :, :, :, :].select(-4 + d, 2 * v)
    return out


def _eval_face(Q: Tensor, uv: Tensor, order: int) -> Tensor:
    """Derivatives of bicubic blocks at ``uv`` ``(m, 2)``: ``(m, order+1, order+1, 3)``.

    ``Q`` is ``(m, 12, 4)``: the face block ``c[a_u, a_v, x]`` stored as ``[(a_u, x), a_v]`` (see
    :func:`_face_blocks`). Entry ``[:, j, k]`` of the result is ∂^{j+k} x / ∂u^j ∂v^k.
    """
    m = Q.shape[0]
    K = order + 1
    bu = _h4_orders(uv[:, 0], K)  # (m, K, 4)
    bv = _h4_orders(uv[:, 1], K).transpose(1, 2)  # (m, 4, K)
    T = torch.bmm(Q, bv)  # (m, 4*3, K): Σ_b c[a, b, x] ψ_b
    R = torch.bmm(bu, T.reshape(m, 4, 3 * K))  # (m, K, 3*K)
    return R.reshape(m, K, 3, K).permute(0, 1, 3, 2)


def _face_blocks(Q: Tensor) -> Tensor:
    """Face blocks ``(m, 4, 4, 3)`` in the layout :func:`_eval_face` contracts: ``(m, 12, 4)``."""
    return Q.permute(0, 1, 3, 2).reshape(Q.shape[0], 12, 4).contiguous()


def _eval_cell(C: Tensor, xi: Tensor, jac: bool = True) -> tuple[Tensor, Tensor | None]:
    """Position ``(m, 3)`` and ∂x/∂ξ ``(m, 3, 3)`` of tricubic blocks ``C`` ``(m, 4, 4, 4, 3)`` at ``xi``."""
    K = 2 if jac else 1
    B = [_h4_orders(xi[:, d], K) for d in range(3)]  # (m, K, 4)
    T = torch.einsum("mabcx,mkc->mabkx", C, B[2])
    T = torch.einsum("mabkx,mjb->majkx", T, B[1])
    R = torch.einsum("majkx,mia->mijkx", T, B[0])
    x = R[:, 0, 0, 0]
    if not jac:
        return x, None
    return x, torch.stack([R[:, 1, 0, 0], R[:, 0, 1, 0], R[:, 0, 0, 1]], -1)


def _default_tol(dtype: torch.dtype) -> float:
    return max(1e-13, 50 * torch.finfo(dtype).eps)


# ---------------------------------------------------------------------------------------------- batching
def _flatten_batch(mesh: HermiteMesh, points: Tensor) -> tuple[tuple, Tensor, Tensor, int]:
    """Broadcast the mesh batch against the points' batch.

    Returns the batch shape, points ``(B*N, 3)``, the mesh subject of every point ``(B*N,)`` and ``N``.
    """
    points = torch.as_tensor(points, dtype=mesh.dtype, device=mesh.device)
    if points.dim() < 2 or points.shape[-1] != 3:
        raise MeshError(f"points must have shape (..., N, 3), got {tuple(points.shape)}")
    try:
        batch = tuple(torch.broadcast_shapes(tuple(mesh.batch_shape), tuple(points.shape[:-2])))
    except RuntimeError as exc:
        raise MeshError(
            f"points batch {tuple(points.shape[:-2])} does not broadcast with the mesh batch {tuple(mesh.batch_shape)}"
        ) from exc
    N = points.shape[-2]
    S = int(np.prod(mesh.batch_shape)) if len(mesh.batch_shape) else 1
    msub = torch.arange(S, device=mesh.device).reshape(tuple(mesh.batch_shape)).expand(batch).reshape(-1)
    p = points.expand(*batch, N, 3).reshape(-1, 3)
    return batch, p, msub.repeat_interleave(N), N


def _mesh_subjects(mesh: HermiteMesh) -> Tensor:
    """Parameters as ``(S, P, 3)`` (S = number of mesh subjects, 1 when unbatched)."""
    return mesh.params.reshape(-1, mesh.n_params, 3)


# ---------------------------------------------------------------------------------------------- seeding
def _nearest(verts: Tensor, p: Tensor, sub: Tensor, k: int, seed: str) -> tuple[Tensor, Tensor]:
    """The ``k`` nearest of ``verts[sub[i]]`` ``(S, V, 3)`` to every ``p[i]``: indices and distances ``(M, k)``."""
    S, V, _ = verts.shape
    k = min(k, V)
    out = torch.empty(len(p), k, dtype=torch.long, device=p.device)
    dist = torch.empty(len(p), k, dtype=p.dtype, device=p.device)
    cKDTree = None
    if seed == "kdtree" or (seed == "auto" and p.device.type == "cpu"):
        try:
            from scipy.spatial import cKDTree
        except ImportError:  # pragma: no cover - scipy is a dependency; fall back to brute force
            if seed == "kdtree":
                raise
    for s in range(S):
        sel = torch.nonzero(sub == s).reshape(-1) if S > 1 else torch.arange(len(p), device=p.device)
        if len(sel) == 0:
            continue
        if cKDTree is not None:
            tree = cKDTree(verts[s].detach().cpu().double().numpy())
            dd, ii = tree.query(p[sel].detach().cpu().double().numpy(), k=k)
            out[sel] = torch.as_tensor(np.asarray(ii, dtype=np.int64).reshape(len(sel), k), device=p.device)
            dist[sel] = torch.as_tensor(np.asarray(dd).reshape(len(sel), k), dtype=p.dtype, device=p.device)
        else:
            step = max(1, (1 << 22) // max(V, 1))
            for a in range(0, len(sel), step):
                ss = sel[a : a + step]
                top = torch.cdist(p[ss], verts[s]).topk(k, dim=1, largest=False)
                out[ss], dist[ss] = top.indices, top.values
    return out, dist


# ---------------------------------------------------------------------------------------------- face Newton
def _solve2(a: Tensor, b: Tensor, c: Tensor, g: Tensor, fix: Tensor) -> tuple[Tensor, Tensor]:
    """Solve the symmetric 2×2 systems [[a, b], [b, c]] s = −g with fixed components held at 0.

    Returns the step ``(m, 2)`` and whether the (reduced) matrix was positive definite.
    """
    fu, fv = fix[:, 0], fix[:, 1]
    a = torch.where(fu, torch.ones_like(a), a)
    c = torch.where(fv, torch.ones_like(c), c)
    b = torch.where(fu | fv, torch.zeros_like(b), b)
    g = torch.where(fix, torch.zeros_like(g), g)
    det = a * c - b * b
    pd = (a > 0) & (c > 0) & (det > 1e-14 * a * c)
    det = torch.where(pd, det, torch.ones_like(det))
    s = torch.stack([-(c * g[:, 0] - b * g[:, 1]) / det, -(a * g[:, 1] - b * g[:, 0]) / det], -1)
    return s, pd



def _newton_step(w: Tensor, D: Tensor, r: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """One Newton step of ½‖x(w) − p‖² over a face from ``w`` ``(M, 2)``, with ``D`` the face's derivatives
    there (``_eval_face(.., 2)``) and ``r = x(w) − p``: the full Hessian where it is positive definite (``pd``),
    else Gauss–Newton (lightly damped); coordinates at a bound whose gradient pushes outward stay fixed.
    Returns the step, the gradient at ``w`` and ``pd``; ``(w + step).clamp(0, 1)`` is the new point."""
    xu, xv = D[:, 1, 0], D[:, 0, 1]
    g = torch.stack([(r * xu).sum(-1), (r * xv).sum(-1)], -1)
    ga, gb, gc = (xu * xu).sum(-1), (xu * xv).sum(-1), (xv * xv).sum(-1)
    fix = ((w <= 0) & (g > 0)) | ((w >= 1) & (g < 0))
    step, pd = _solve2(ga + (r * D[:, 2, 0]).sum(-1), gb + (r * D[:, 1, 1]).sum(-1), gc + (r * D[:, 0, 2]).sum(-1),
                       g, fix)
    if not bool(pd.all()):
        lam = 1e-10 * (ga + gc) + torch.finfo(ga.dtype).tiny
        s_gn, _ = _solve2(ga + lam, gb, gc + lam, g, fix)
        step = torch.where(pd[:, None], step, s_gn)
    return step, g, pd

def _face_newton(Q: Tensor, p: Tensor, uv: Tensor, max_iter: int, tol: float) -> tuple[Tensor, Tensor]:
    """Minimise ½‖x(u, v) − p‖² over [0, 1]² per row: projected Newton with a Gauss–Newton fallback.

    Q ``(m, 12, 4)`` face blocks, p ``(m, 3)``, uv ``(m, 2)`` start. Returns uv ``(m, 2)`` and the squared
    distance ``(m,)`` there.

    Active set: a coordinate at a bound whose gradient points out of the box is held fixed and the Newton
    system is solved in the free one(s); the step is projected back onto the box and backtracked (Armijo)
    on the true objective. The full Hessian JᵀJ + Σ r·x,ij gives quadratic convergence; where it is not
    positive definite (far points on concave sides) the damped Gauss–Newton matrix JᵀJ is used instead.
    Second derivatives are evaluated at every trial point, so an accepted trial needs no new evaluation.
    A row stops when its step is below ``tol``, or when a full Newton step (no backtracking, exact Hessian)
    is below ``max(tol, min(1e-7, √tol))``: quadratic convergence leaves an error of the order of its
    square, so the confirming iteration is skipped.
    """
    M = len(uv)
    uv_out = uv.clone()
    d2_out = uv.new_empty(M)
    # A full Newton step this short is in the quadratic regime: the error after it is ~ its square.
    quad_tol = max(tol, min(1e-7, tol**0.5))
    idx = torch.arange(M, device=uv.device)
    q, pp, w = Q, p, uv
    D = _eval_face(q, w, 2)
    for it in range(max_iter):
        if idx.numel() == 0:
            break
        r = D[:, 0, 0] - pp
        f0 = 0.5 * (r * r).sum(-1)
        step, g, pd = _newton_step(w, D, r)
        new = (w + step).clamp(0, 1)
        Dn = _eval_face(q, new, 2)
        rn = Dn[:, 0, 0] - pp
        fn = 0.5 * (rn * rn).sum(-1)
        dlt = new - w
        # Near convergence (tiny steps) f is at rounding level: accept the Newton step as it is.
        ok = (fn <= f0 + 1e-4 * (g * dlt).sum(-1)) | (dlt.abs().amax(-1) <= 1e-9)
        bad = torch.nonzero(~ok).reshape(-1)
        alpha = torch.ones_like(f0)
        for _ls in range(40):
            if bad.numel() == 0:
                break
            alpha[bad] *= 0.5
            nb = (w[bad] + alpha[bad, None] * step[bad]).clamp(0, 1)
            Db = _eval_face(q[bad], nb, 2)
            rb = Db[:, 0, 0] - pp[bad]
            fb = 0.5 * (rb * rb).sum(-1)
            db = nb - w[bad]
            gd = (fb <= f0[bad] + 1e-4 * (g[bad] * db).sum(-1)) | (db.abs().amax(-1) <= 1e-9)
            new[bad], Dn[bad], fn[bad], ok[bad] = nb, Db, fb, gd
            bad = bad[~gd]
        new = torch.where(ok[:, None], new, w)
        D = torch.where(ok[:, None, None, None], Dn, D)
        fcur = torch.where(ok, fn, f0)
        stepn = (new - w).abs().amax(-1)
        done = (stepn <= tol) | ((stepn <= quad_tol) & (alpha == 1) & pd) | ~ok
        if it == max_iter - 1:
            done = torch.ones_like(done)
        di = idx[done]
        uv_out[di], d2_out[di] = new[done], 2 * fcur[done]
        keep = ~done
        idx, q, pp, w, D = idx[keep], q[keep], pp[keep], new[keep], D[keep]
    if idx.numel():  # max_iter == 0
        uv_out[idx], d2_out[idx] = w, ((D[:, 0, 0] - pp) ** 2).sum(-1)
    return uv_out, d2_out


# ---------------------------------------------------------------------------------------------- topology
class _FaceTopology(NamedTuple):
    corners: Tensor  # (F, 4) global node index of each face corner (u fastest)
    node_faces: Tensor  # (n_nodes, V) face rows at each node, −1 padded
    free_edges: Tensor  # (F, 4) bool: edge u=0, u=1, v=0, v=1 is on the group's boundary


def _face_topology(mesh: HermiteMesh, faces: np.ndarray) -> _FaceTopology:
    """Corner nodes, node → face incidence and free (boundary) edges of face rows ``(F, 2)``."""
    if mesh.dim == 2:
        corners = mesh.element_nodes[faces[:, 0]]
    else:
        loc = np.stack([mesh.face_nodes(int(f)) for f in range(1, 7)])  # (6, 4)
        corners = np.take_along_axis(mesh.element_nodes[faces[:, 0]], loc[faces[:, 1] - 1], 1)
    F = len(faces)
    nodes = corners.reshape(-1)
    rows = np.repeat(np.arange(F), 4)
    pairs = np.unique(np.stack([nodes, rows], 1), axis=0)
    n_nodes = max(mesh.n_nodes, int(nodes.max()) + 1 if len(nodes) else 0)
    counts = np.bincount(pairs[:, 0], minlength=n_nodes)
    V = max(int(counts.max()) if len(counts) else 1, 1)
    start = np.concatenate([[0], np.cumsum(counts)[:-1]])
    slot = np.arange(len(pairs)) - start[pairs[:, 0]]
    node_faces = np.full((n_nodes, V), -1, dtype=np.int64)
    node_faces[pairs[:, 0], slot] = pairs[:, 1]
    # An edge is free when no other face of the group has the same (unordered) pair of corner nodes;
    # an edge collapsed to a point (apex) is never a boundary.
    e = corners[:, _EDGE_CORNERS]  # (F, 4, 2)
    key = np.sort(e, -1).reshape(-1, 2)
    _, inv, cnt = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    free = (cnt[inv.reshape(-1)] == 1).reshape(F, 4) & (e[..., 0] != e[..., 1])
    dev = mesh.device
    return _FaceTopology(
        torch.as_tensor(corners, device=dev), torch.as_tensor(node_faces, device=dev), torch.as_tensor(free, device=dev)
    )


_TOPOLOGY_CACHE: dict[tuple, _FaceTopology] = {}


def _cached_topology(mesh: HermiteMesh, faces: np.ndarray) -> _FaceTopology:
    """:func:`_face_topology`, kept for the last few (element nodes, faces, device): a fit re-projects onto
    one face group many times."""
    key = (mesh.element_nodes.shape, mesh.element_nodes.tobytes(), faces.tobytes(), mesh.n_nodes, str(mesh.device))
    topo = _TOPOLOGY_CACHE.get(key)
    if topo is None:
        if len(_TOPOLOGY_CACHE) >= 8:
            _TOPOLOGY_CACHE.pop(next(iter(_TOPOLOGY_CACHE)))
        topo = _TOPOLOGY_CACHE[key] = _face_topology(mesh, faces)
    return topo


def _touch(uv: Tensor, eps: float) -> Tensor:
    """``(m, 4)`` bool: uv on the edge u=0, u=1, v=0, v=1."""
    return torch.stack([uv[:, 0] <= eps, uv[:, 0] >= 1 - eps, uv[:, 1] <= eps, uv[:, 1] >= 1 - eps], 1)


# ---------------------------------------------------------------------------------------------- projection
class _FaceSet(NamedTuple):
    faces: np.ndarray  # (F, 2)
    Q: Tensor  # (S*F, 12, 4) face blocks (see _face_blocks)
    grid: Tensor  # (S, F*R, 3)
    grid_uv: Tensor  # (R, 2)
    reach: Tensor  # (S*F,) every point of a face is within this distance of one of its grid vertices
    topo: _FaceTopology


def _face_grid(Q: Tensor, S: int, F: int, resolution: int) -> tuple[Tensor, Tensor, Tensor]:
    """The seed tessellation of face blocks ``Q`` ``(S·F, 12, 4)``: grid uv ``(R, 2)``, vertices ``(S, F·R, 3)``
    and each face's reach (every point of a face is within it of one of its grid vertices)."""
    r = int(resolution)
    t = torch.linspace(0, 1, r + 1, dtype=Q.dtype, device=Q.device)
    gv, gu = torch.meshgrid(t, t, indexing="ij")
    grid_uv = torch.stack([gu.reshape(-1), gv.reshape(-1)], -1)  # (R, 2), u fastest
    R = len(grid_uv)
    grid = _eval_face(Q.repeat_interleave(R, 0), grid_uv.repeat(S * F, 1), 0)[:, 0, 0].reshape(S, F * R, 3)
    # Half the longest cell diagonal bounds the distance from any point of a flat cell to its nearest
    # corner; 0.6 leaves room for curved and skewed cells.
    g = grid.reshape(S * F, r + 1, r + 1, 3)
    diag = torch.maximum((g[:, 1:, 1:] - g[:, :-1, :-1]).norm(dim=-1), (g[:, 1:, :-1] - g[:, :-1, 1:]).norm(dim=-1))
    return grid_uv, grid, 0.6 * diag.reshape(S * F, -1).amax(-1)


def _prepare_faces(mesh: HermiteMesh, group, faces, resolution: int, grid: bool = True) -> _FaceSet:
    """The face blocks (and, with ``grid``, the seed tessellation) of a face group of every subject."""
    if faces is None:
        faces = mesh.faces_of(group)
    faces = np.unique(np.asarray(faces, dtype=np.int64).reshape(-1, 2), axis=0)
    if len(faces) == 0:
        raise MeshError("no faces to project onto")
    if mesh.dim == 3 and not np.isin(faces[:, 1], np.arange(1, 7)).all():
        raise MeshError("face numbers of a volume mesh must be 1..6")
    if mesh.dim == 2 and not (faces[:, 1] == 0).all():
        raise MeshError("faces of a surface (2-D) mesh are (element, 0) rows")
    if faces[:, 0].min() < 0 or faces[:, 0].max() >= mesh.n_elements:
        raise MeshError(f"face elements out of range [0, {mesh.n_elements})")
    r = int(resolution)
    if r < 1:
        raise ValueError("resolution must be >= 1")
    C = hermite_coefficients(mesh, _mesh_subjects(mesh))  # (S, E, 4, 4[, 4], 3)
    Qs = _face_coefficients(C, faces, mesh.dim)  # (S, F, 4, 4, 3)
    S, F = Qs.shape[:2]
    Q = _face_blocks(Qs.reshape(S * F, 4, 4, 3))
    grid_uv, grid_v, reach = _face_grid(Q, S, F, r) if grid else (None, None, None)
    return _FaceSet(faces, Q, grid_v, grid_uv, reach, _cached_topology(mesh, faces))


def _project_flat(fs: _FaceSet, p: Tensor, sub: Tensor, n_seeds: int, seed: str, max_iter: int, tol: float,
                  max_seeds: int = 256, max_rounds: int = 4,
                  start: tuple[Tensor, Tensor] | None = None) -> tuple[Tensor, Tensor, Tensor]:
    """Closest face row ``(M,)``, uv ``(M, 2)`` and squared distance ``(M,)`` of points ``p`` ``(M, 3)``.

    ``start``: optional first guesses ``(row (M,), uv (M, 2))`` (row −1: none) for the first Newton solve,
    instead of the nearest tessellation vertex; the search for closer faces is the same either way.
    """
    F = len(fs.faces)
    R = len(fs.grid_uv)
    M = len(p)
    dev = p.device
    # 1. Seeds: Newton from the nearest tessellation vertex. Then every other face among the k nearest
    #    vertices that could still hold a closer point (its nearest vertex minus its reach is below the
    #    current distance) is solved from its own nearest vertex. A point is settled when even the k-th
    #    vertex minus the largest reach is farther than its distance (no face outside the list can win);
    #    unsettled points query 4x more vertices, up to max_seeds.
    V = fs.grid.shape[1]
    k = min(max(1, n_seeds), V)
    nn, dv = _nearest(fs.grid, p, sub, k, seed)
    row, uv = nn[:, 0] // R, fs.grid_uv[nn[:, 0] % R]
    if start is not None:
        have = start[0] >= 0
        row = torch.where(have, start[0], row)
        uv = torch.where(have[:, None], start[1].to(uv).clamp(0, 1), uv)
    uv, d2 = _face_newton(fs.Q[sub * F + row], p, uv, max_iter, tol)
    scale = p.abs().max() if M else p.new_tensor(1.0)
    tiny = (100 * torch.finfo(p.dtype).eps * (1 + scale)) ** 2
    reach_max = fs.reach.reshape(-1, F).amax(-1)  # (S,)
    act = torch.arange(M, device=dev)
    while act.numel():
        rk = nn // R
        # First occurrence of each face in a row (its nearest vertex): sort by (face, rank).
        order = (rk * rk.shape[1] + torch.arange(rk.shape[1], device=dev)).argsort(1)
        srt = rk.gather(1, order)
        lead = torch.ones_like(srt, dtype=torch.bool)
        lead[:, 1:] = srt[:, 1:] != srt[:, :-1]
        first = torch.zeros_like(lead).scatter_(1, order, lead)
        d_act = d2[act].sqrt()
        cand = first & (rk != row[act, None]) & (dv - fs.reach[sub[act, None] * F + rk] < d_act[:, None])
        pi, kj = torch.nonzero(cand, as_tuple=True)
        if pi.numel():
            pt, prow = act[pi], rk[pi, kj]
            qi = sub[pt] * F + prow
            uvc, d2c = _face_newton(fs.Q[qi], p[pt], fs.grid_uv[nn[pi, kj] % R], max_iter, tol)
            Dm = torch.full(rk.shape, float("inf"), dtype=p.dtype, device=dev)
            Dm[pi, kj] = d2c
            Um = torch.zeros(*rk.shape, 2, dtype=p.dtype, device=dev)
            Um[pi, kj] = uvc
            bk = Dm.argmin(1)
            dbest = Dm.gather(1, bk[:, None])[:, 0]
            better = dbest < d2[act] * (1 - 1e-12) - tiny
            upd = act[better]
            row[upd], uv[upd], d2[upd] = rk[better, bk[better]], Um[better, bk[better]], dbest[better]
        # With every vertex listed (k = V) every face that could win has been solved.
        unsettled = (dv[:, -1] - reach_max[sub[act]] < d2[act].sqrt()) & (k < V)
        act = act[unsettled]
        if k >= min(V, max_seeds) or act.numel() == 0:
            break
        k = min(4 * k, V, max_seeds)
        nn, dv = _nearest(fs.grid, p[act], sub[act], k, seed)
    # 2. Edges (points still unsettled after max_seeds): a minimum on a face edge may continue on a
    #    neighbouring face.
    _edge_walk(fs, p, sub, row, uv, d2, act, max_iter, tol, max_rounds)
    return row, uv, d2


def _edge_walk(fs: _FaceSet, p: Tensor, sub: Tensor, row: Tensor, uv: Tensor, d2: Tensor, todo: Tensor,
               max_iter: int, tol: float, max_rounds: int = 4) -> None:
    """Continue minima that land on a face edge onto the neighbouring faces (in place on ``row``, ``uv``,
    ``d2``) for the points ``todo``: every group face that shares a corner node of the touched edge(s)
    (across the edge, or diagonally at a corner) is solved from its own nearest tessellation vertex; strict
    improvements are kept and the points that moved are tried again, ``max_rounds`` times at most."""
    F = len(fs.faces)
    R = len(fs.grid_uv)
    dev = p.device
    scale = p.abs().max() if len(p) else p.new_tensor(1.0)
    tiny = (100 * torch.finfo(p.dtype).eps * (1 + scale)) ** 2
    eps_edge = 10 * tol
    for _ in range(max_rounds):
        if todo.numel() == 0:
            break
        t = _touch(uv[todo], eps_edge)
        todo, t = todo[t.any(1)], t[t.any(1)]
        if todo.numel() == 0:
            break
        m = len(todo)
        ct = torch.stack([t[:, 0] | t[:, 2], t[:, 1] | t[:, 2], t[:, 0] | t[:, 3], t[:, 1] | t[:, 3]], 1)
        cand = fs.topo.node_faces[fs.topo.corners[row[todo]]]  # (m, 4, V)
        cand = torch.where(ct[:, :, None], cand, torch.full_like(cand, -1)).reshape(m, -1)
        cand = torch.where(cand == row[todo, None], torch.full_like(cand, -1), cand)
        cand = cand.sort(1, descending=True).values
        dup = torch.zeros_like(cand, dtype=torch.bool)
        dup[:, 1:] = cand[:, 1:] == cand[:, :-1]
        cand = torch.where(dup, torch.full_like(cand, -1), cand).sort(1, descending=True).values
        K = int((cand >= 0).sum(1).max())
        if K == 0:
            break
        cand = cand[:, :K]
        pi, kj = torch.nonzero(cand >= 0, as_tuple=True)
        prow, pt = cand[pi, kj], todo[pi]
        qi = sub[pt] * F + prow
        # Seed on each candidate face: its nearest tessellation vertex (chunked gather of R vertices).
        uvs = torch.empty(len(pt), 2, dtype=p.dtype, device=dev)
        gF = fs.grid.reshape(-1, R, 3)
        step = max(1, (1 << 21) // R)
        for a in range(0, len(pt), step):
            sl = slice(a, a + step)
            dd = ((gF[qi[sl]] - p[pt[sl], None]) ** 2).sum(-1)
            uvs[sl] = fs.grid_uv[dd.argmin(1)]
        uvc, d2c = _face_newton(fs.Q[qi], p[pt], uvs, max_iter, tol)
        Dm = torch.full((m, K), float("inf"), dtype=p.dtype, device=dev)
        Dm[pi, kj] = d2c
        Um = torch.zeros(m, K, 2, dtype=p.dtype, device=dev)
        Um[pi, kj] = uvc
        bk = Dm.argmin(1)
        dbest = Dm.gather(1, bk[:, None])[:, 0]
        better = dbest < d2[todo] * (1 - 1e-12) - tiny
        upd = todo[better]
        row[upd] = cand[better, bk[better]]
        uv[upd] = Um[better, bk[better]]
        d2[upd] = dbest[better]
        todo = upd


def _finish_projection(fs: _FaceSet, p: Tensor, sub: Tensor, row: Tensor, uv: Tensor, tol: float, dim: int):
    """Elements, faces, ξ, points, distances, outward normals, boundary flags and free-edge tangents of flat
    projections."""
    F = len(fs.faces)
    dev = p.device
    Q = fs.Q[sub * F + row]
    D = _eval_face(Q, uv, 1)
    x, xu, xv = D[:, 0, 0], D[:, 1, 0], D[:, 0, 1]
    faces_t = torch.as_tensor(fs.faces, device=dev)
    el, fn = faces_t[row, 0], faces_t[row, 1]
    n = torch.linalg.cross(xu, xv, dim=-1)
    nn = n.norm(dim=-1)
    # A collapsed corner or edge (apex) has no tangent plane: take the normal a hair inside the face.
    bad = nn <= 1e-12 * ((xu * xu).sum(-1) + (xv * xv).sum(-1)) + torch.finfo(p.dtype).tiny
    if bool(bad.any()):
        uvb = 0.5 + (uv[bad] - 0.5) * (1 - 1e-6)
        Db = _eval_face(Q[bad], uvb, 1)
        n[bad] = torch.linalg.cross(Db[:, 1, 0], Db[:, 0, 1], dim=-1)
        nn = n.norm(dim=-1)
    flip = _FLIP.to(dev)[fn]
    n = torch.where(flip[:, None], -n, n) / nn.clamp_min(torch.finfo(p.dtype).tiny)[:, None]
    if dim == 2:
        xi = uv.clone()
    else:
        const = _FIXED_VAL.to(dtype=p.dtype, device=dev)[fn]
        full = torch.cat([uv, const[:, None]], -1)
        xi = full.gather(1, _XI_SRC.to(dev)[fn])
    te = _touch(uv, 10 * tol) & fs.topo.free_edges[row]  # (M, 4): on the free edge u=0, u=1, v=0, v=1
    on_b = te.any(1)
    # Along a free edge u = const the tangent is x_v, along v = const x_u; at a corner of two free edges none.
    on_u, on_v = te[:, :2].any(1), te[:, 2:].any(1)
    tan = torch.where(on_u[:, None], xv, xu) * (on_u ^ on_v)[:, None].to(xu)
    tan = tan / tan.norm(dim=-1, keepdim=True).clamp_min(torch.finfo(p.dtype).tiny)
    return el, fn, xi, x, (x - p).norm(dim=-1), n, on_b, tan


@torch.no_grad()
def project_to_faces(
    mesh: HermiteMesh,
    points: Tensor,
    group: str | None = None,
    faces: np.ndarray | None = None,
    resolution: int = 8,
    max_iter: int = 50,
    tol: float | None = None,
    n_seeds: int = 16,
    max_seeds: int = 256,
    seed: str = "auto",
    start: Projection | None = None,
) -> Projection:
    """Closest points of a face group (or of the external faces) to ``points``.

    Seeds come from a tessellation of the faces (``resolution`` cells per face side) through a KD-tree; each
    seed is refined by a projected (box-bounded) Newton iteration in the face's two free ξ. Other faces
    near the point are solved too unless a distance bound rules them out (see ``n_seeds``), and a minimum
    that lands on a face edge is continued on every group face sharing a node of that edge (neighbours
    across the edge and, at a corner, diagonally), keeping strict improvements. Vectorised over points.

    Args:
        mesh: 2-D or 3-D mesh with parameters ``(..., P, 3)``.
        points: ``(N, 3)`` or ``(..., N, 3)`` mm; the batch shapes of mesh and points broadcast.
        group: name of a face group; ``None`` (and no ``faces``): the mesh's external faces. For a 2-D mesh a
            group's elements are its faces.
        faces: explicit ``(F, 2)`` rows ``(element index, face number)``, overriding ``group``.
        resolution: tessellation cells per face side for the seeds.
        max_iter: Newton iterations per solve.
        tol: convergence tolerance on the ξ step (default ``max(1e-13, 50 eps)``).
        n_seeds, max_seeds: tessellation vertices first examined per point, and the most examined. Besides
            the nearest vertex's face, every face among them that could still hold a closer point is
            solved; a point whose k-th vertex is still too near to rule out the rest asks for 4x more,
            up to ``max_seeds`` (beyond that, far from a crumpled surface, a local minimum may be kept).
        seed: ``"auto"`` (KD-tree on the CPU, torch brute force elsewhere), ``"kdtree"`` or ``"brute"``.
        start: an earlier projection of the same points (e.g. before the mesh moved a little, as between ICP
            rounds): its face and uv start each point's first Newton solve in place of the nearest
            tessellation vertex. The search for closer faces is unchanged, so the result is as exact as
            without it; it only converges in fewer iterations. Rows whose face is not in the group are
            seeded as usual.

    Returns:
        :class:`Projection` with batch shape ``broadcast(mesh batch, points batch)``; ``xi`` is
        ``(..., N, mesh.dim)``; ``faces`` is 1..6 (0 for a 2-D mesh). ``on_boundary`` marks closest
        points on an edge of the group that no other group face shares (the point lies beyond the group).
        ``normal`` is the outward unit normal of the face (for faces 1, 4, 5 the sign of x_u × x_v is
        flipped so that it points out of the element).

    Raises:
        MeshError: a 1-D mesh, an unknown or empty group, bad face rows, points not ``(..., N, 3)`` or a
            batch that does not broadcast.

    Example:
        >>> from facemorph.builders import box_mesh
        >>> m = box_mesh((1, 1, 1))
        >>> pr = project_to_faces(m, torch.tensor([[0.5, 0.5, 2.0]], dtype=torch.float64))
        >>> pr.distance, pr.faces, pr.normal
        (tensor([1.], dtype=torch.float64), tensor([6]), tensor([[0., 0., 1.]], dtype=torch.float64))
    """
    if seed not in ("auto", "kdtree", "brute"):
        raise ValueError(f"seed must be 'auto', 'kdtree' or 'brute', got {seed!r}")
    fs = _prepare_faces(mesh, group, faces, resolution)
    batch, p, sub, N = _flatten_batch(mesh, points)
    tol = _default_tol(mesh.dtype) if tol is None else float(tol)
    first = None if start is None else (_rows_of(fs, start, len(p), p.device), start.uv.reshape(-1, 2))
    row, uv, _ = _project_flat(fs, p, sub, max(1, int(n_seeds)), seed, max_iter, tol, max(1, int(max_seeds)),
                               start=first)
    el, fn, xi, x, dist, nrm, onb, tan = _finish_projection(fs, p, sub, row, uv, tol, mesh.dim)
    sh = (*batch, N)
    return Projection(
        el.reshape(sh), fn.reshape(sh), xi.reshape(*sh, mesh.dim), uv.reshape(*sh, 2), x.reshape(*sh, 3),
        dist.reshape(sh), nrm.reshape(*sh, 3), onb.reshape(sh), tan.reshape(*sh, 3),
    )


def _rows_of(fs: _FaceSet, proj: Projection, M: int, device, what: str = "start") -> Tensor:
    """Face-table rows ``(M,)`` of an earlier projection's (element, face); −1 where not in this face set."""
    se, sf_ = proj.elements.reshape(-1).to(device), proj.faces.reshape(-1).to(device)
    if len(se) != M:
        raise MeshError(f"{what} has {len(se)} points, expected {M}")
    keys = torch.as_tensor(fs.faces[:, 0] * 8 + fs.faces[:, 1], device=device)
    want = se * 8 + sf_
    pos = torch.searchsorted(keys, want).clamp(max=len(keys) - 1)
    return torch.where(keys[pos] == want, pos, torch.full_like(pos, -1))


@torch.no_grad()
def reproject(
    mesh: HermiteMesh,
    points: Tensor,
    previous: Projection,
    group: str | None = None,
    faces: np.ndarray | None = None,
    max_iter: int = 50,
    tol: float = 1e-13,
    resolution: int = 4,
) -> Projection:
    """Closest points near an earlier projection of the same points, for a surface that moved a little (the
    fit's inner solve re-projects at every evaluation with it).

    Each point's Newton solve starts on its previous face at its previous ξ; a minimum that lands on an
    edge shared with other faces of the group is continued onto them (as in :func:`project_to_faces`). There
    is no global search: it is exact as long as no point's closest face moves farther than a neighbour of
    its previous one, which :func:`project_to_faces` (with ``start=``) re-establishes between rounds.
    Arguments and result are as for :func:`project_to_faces` (``resolution``: the tessellation that seeds
    the neighbouring faces' solves). The defaults suit a surface that moved by a fraction of an element
    since ``previous``: Newton converges quadratically from there, so ``max_iter = 4`` iterations leave a
    ξ error far below the ``tol`` whose square the distance sees.

    Raises:
        MeshError: bad shapes, or ``previous`` of other points or of faces outside the group.
    """
    fs = _prepare_faces(mesh, group, faces, resolution)
    batch, p, sub, N = _flatten_batch(mesh, points)
    tol = max(float(tol), _default_tol(mesh.dtype))
    row = _rows_of(fs, previous, len(p), p.device, "previous")
    if bool((row < 0).any()):
        raise MeshError("reproject: the earlier projection lies on faces outside this face group")
    F = len(fs.faces)
    uv, d2 = _face_newton(fs.Q[sub * F + row], p, previous.uv.reshape(-1, 2).to(p).clamp(0, 1), max_iter, tol)
    _edge_walk(fs, p, sub, row, uv, d2, torch.arange(len(p), device=p.device), max_iter, tol)
    el, fn, xi, x, dist, nrm, onb, tan = _finish_projection(fs, p, sub, row, uv, tol, mesh.dim)
    sh = (*batch, N)
    return Projection(
        el.reshape(sh), fn.reshape(sh), xi.reshape(*sh, mesh.dim), uv.reshape(*sh, 2), x.reshape(*sh, 3),
        dist.reshape(sh), nrm.reshape(*sh, 3), onb.reshape(sh), tan.reshape(*sh, 3),
    )


def _newton_lean(Q: Tensor, p: Tensor, uv: Tensor, iters: int, done_step: float = 0.0
                 ) -> tuple[Tensor, Tensor, Tensor]:
    """Up to ``iters`` safeguarded Newton steps of ½‖x(u, v) − p‖² over [0, 1]² from ``uv`` (no line search):
    for a start close to the minimum (a surface that moved a little) one or two are converged to rounding.
    A step that does not lower the distance is not taken; a row stops once its step is at most
    ``done_step``. Returns uv, the squared distance and the size of the last step (max-norm in uv; ``inf``
    where a step longer than ``done_step`` was refused: that row has not converged)."""
    M = len(uv)
    last = torch.zeros_like(uv[:, 0])
    uv = uv.clone()
    D = _eval_face(Q, uv, 2)
    r = D[:, 0, 0] - p
    f0 = (r * r).sum(-1)
    idx = torch.arange(M, device=uv.device)
    q, pp, w, Da, ra, fa = Q, p, uv, D, r, f0
    for it in range(iters):
        step, _, _ = _newton_step(w, Da, ra)
        new = (w + step).clamp(0, 1)
        Dn = _eval_face(q, new, 2)
        rn = Dn[:, 0, 0] - pp
        fn = (rn * rn).sum(-1)
        size = (new - w).abs().amax(-1)
        ok = fn <= fa
        # A refused step this short is rounding at the minimum, not a failure.
        lst = torch.where(ok | (size <= done_step), size, torch.full_like(size, float("inf")))
        w = torch.where(ok[:, None], new, w)
        Da = torch.where(ok[:, None, None, None], Dn, Da)
        ra = torch.where(ok[:, None], rn, ra)
        fa = torch.where(ok, fn, fa)
        uv[idx], f0[idx], last[idx] = w, fa, lst
        keep = lst > done_step
        if it == iters - 1 or not bool(keep.any()):
            break
        idx, q, pp, w, Da, ra, fa = idx[keep], q[keep], pp[keep], w[keep], Da[keep], ra[keep], fa[keep]
    return uv, f0, last


SLOW_STEP = 2e-3  # SurfaceTracker: a lean Newton step longer than this (in ξ) is followed by a full solve


class SurfaceTracker:
    """Closest points of fixed data points on a face group whose surface moves a little at a time: a fit's
    inner solve, which re-projects at every evaluation of its point-to-surface data term.

    Starts from an exact projection (``previous``, :func:`project_to_faces`); :meth:`update` takes each
    point's closest point from its last one by up to ``newton`` safeguarded Newton steps on its face (solved
    to convergence where the last was not tiny: the surface moved far since) and continues the
    minima that land on an edge shared with other faces onto them (as :func:`project_to_faces` does). No
    global search: exact while no point's closest face moves farther than a neighbour of its last one.
    :meth:`data_term` is the points' weighted squared distance as a differentiable function of the
    parameters, evaluated through each face's bicubic coefficients (16 basis functions a point, summed
    into one 16 × 16 block per face: its cost does not grow with the points).
    """

    def __init__(self, mesh: HermiteMesh, points: Tensor, previous: Projection, faces: np.ndarray,
                 resolution: int = 4, newton: int = 3) -> None:
        self.mesh = mesh
        self.faces = np.unique(np.asarray(faces, dtype=np.int64).reshape(-1, 2), axis=0)
        self.batch, self.p, self.sub, self.N = _flatten_batch(mesh, points)
        fs = _prepare_faces(mesh, None, self.faces, resolution)
        self.row = _rows_of(fs, previous, len(self.p), self.p.device, "previous")
        if bool((self.row < 0).any()):
            raise MeshError("the earlier projection lies on faces outside this face group")
        self.uv = previous.uv.reshape(-1, 2).to(self.p).clamp(0, 1)
        self.fs = fs
        self.resolution, self.newton = resolution, newton
        self.tol = _default_tol(mesh.dtype)

    def update(self, params: Tensor) -> None:
        """New closest points for the parameters ``params`` ``(..., P, 3)`` (no graph)."""
        with torch.no_grad():
            mesh = self.mesh.with_params(params.detach())
            fs = _prepare_faces(mesh, None, self.faces, self.resolution, grid=False)
            F = len(fs.faces)
            Q = fs.Q[self.sub * F + self.row]
            uv, d2, last = _newton_lean(Q, self.p, self.uv, self.newton, SLOW_STEP)
            # Newton converges quadratically: after a step of size s the ξ error is ~κ s² (κ ~ 1), so rows whose
            # step was below SLOW_STEP = 2e-3 are within ~4e-6 of their minimum in ξ: the squared distance is
            # stationary there (its error is ~(|x_ξ| e / d)², 1e-8 relative for a 10 mm face and 0.5 mm
            # residual) and the gradient's relative error ~|x_ξ| e / d ~ 1e-4. Rows with a larger step (the
            # surface moved far since their last closest point, e.g. a rejected line-search trial) are solved
            # to convergence.
            slow = torch.nonzero(last > SLOW_STEP).reshape(-1)
            if slow.numel():
                uv[slow], d2[slow] = _face_newton(Q[slow], self.p[slow], uv[slow], 50, self.tol)
            touch = torch.nonzero(_touch(uv, 10 * self.tol).any(1)).reshape(-1)
            if touch.numel():  # minima on an edge continue on the faces beyond it (seeded by a tessellation)
                S = int(fs.Q.shape[0] // F)
                fs = fs._replace(**dict(zip(("grid_uv", "grid", "reach"), _face_grid(fs.Q, S, F, self.resolution))))
                _edge_walk(fs, self.p, self.sub, self.row, uv, d2, touch, 50, self.tol)
            self.fs, self.uv = fs, uv

    def projection(self) -> Projection:
        """The current closest points as a :class:`Projection`."""
        with torch.no_grad():
            el, fn, xi, x, dist, nrm, onb, tan = _finish_projection(self.fs, self.p, self.sub, self.row, self.uv,
                                                                    self.tol, self.mesh.dim)
        sh = (*self.batch, self.N)
        return Projection(
            el.reshape(sh), fn.reshape(sh), xi.reshape(*sh, self.mesh.dim), self.uv.reshape(*sh, 2), x.reshape(*sh, 3),
            dist.reshape(sh), nrm.reshape(*sh, 3), onb.reshape(sh), tan.reshape(*sh, 3),
        )

    def data_term(self, params: Tensor, weights: Tensor) -> Tensor:
        """``Σ_n w_n ‖x(e_n, ξ_n; u) − p_n‖²`` ``(B,)`` at the current closest points, differentiable in
        ``params`` ``(B, P, 3)`` (``weights`` ``(B, N)``). At closest points its gradient at fixed ξ is the
        gradient of the squared distances themselves. The residuals are formed point by point (16 bicubic
        functions each) rather than through expanded normal equations, whose constant ``Σ w ‖p‖²`` would
        cancel against the rest to the digits the line search needs."""
        B = params.shape[0]
        F = len(self.faces)
        C = hermite_coefficients(self.mesh, params)  # (B, E, 4, 4, 4, 3)
        Q = _face_coefficients(C, self.faces, self.mesh.dim).reshape(B * F, 16, 3)  # [a_u * 4 + a_v]
        with torch.no_grad():
            pu = _h4_orders(self.uv[:, 0], 1)[:, 0]  # (M, 4)
            pv = _h4_orders(self.uv[:, 1], 1)[:, 0]
            phi = (pu[:, :, None] * pv[:, None, :]).reshape(-1, 16)
        x = (Q.index_select(0, self.sub * F + self.row) * phi[:, :, None]).sum(1)  # (M, 3)
        r = x - self.p
        return (weights.reshape(-1).to(r) * (r * r).sum(-1)).reshape(B, -1).sum(-1)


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
    x, J = _eval_cell(c, w)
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
        xn, Jn = _eval_cell(c, new)
        rn = (xn - pp).norm(dim=-1)
        ok = (rn <= (1 - 1e-4) * r0) | ((new - w).abs().amax(-1) <= 1e-9)
        bad = torch.nonzero(~ok).reshape(-1)
        alpha = torch.ones_like(r0)
        for _ls in range(12):
            if bad.numel() == 0:
                break
            alpha[bad] *= 0.5
            nb = (w[bad] + alpha[bad, None] * step[bad]).clamp(lo, hi)
            xb, Jb = _eval_cell(c[bad], nb)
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
        >>> from facemorph.builders import box_mesh
        >>> m = box_mesh((2, 1, 1), size=(2.0, 1.0, 1.0))
        >>> emb = embed_points(m, torch.tensor([[1.5, 0.25, 0.5]], dtype=torch.float64))
        >>> emb.elements, emb.xi
        (tensor([1]), tensor([[0.5000, 0.2500, 0.5000]], dtype=torch.float64))
    """
    if outside not in ("error", "nearest", "extrapolate"):
        raise ValueError(f"outside must be 'error', 'nearest' or 'extrapolate', got {outside!r}")
    if mesh.dim != 3:
        raise MeshError(f"embedding needs a volume (3-D) mesh, got dimension {mesh.dim}")
    batch, p, sub, N = _flatten_batch(mesh, points)
    dev, dt = mesh.device, mesh.dtype
    M = len(p)
    E = mesh.n_elements
    C = hermite_coefficients(mesh, _mesh_subjects(mesh))  # (S, E, 4, 4, 4, 3)
    S = C.shape[0]
    Cf = C.reshape(S * E, 4, 4, 4, 3)
    ns = max(2, int(samples))
    t = torch.linspace(0, 1, ns, dtype=dt, device=dev)
    g3, g2, g1 = torch.meshgrid(t, t, t, indexing="ij")
    sxi = torch.stack([g1.reshape(-1), g2.reshape(-1), g3.reshape(-1)], -1)  # (G, 3), ξ1 fastest
    G = len(sxi)
    spts = _eval_cell(Cf.repeat_interleave(G, 0), sxi.repeat(S * E, 1), jac=False)[0].reshape(S, E, G, 3)
    lo, hi = spts.amin(2), spts.amax(2)  # (S, E, 3)
    extent = float((hi.amax((0, 1)) - lo.amin((0, 1))).norm()) if E else 1.0
    pad = margin * (hi - lo).amax(-1, keepdim=True) + 1e-9 * max(extent, 1.0)
    lo, hi = lo - pad, hi + pad
    cen, half = (lo + hi) / 2, (hi - lo) / 2
    if residual_tol is None:
        residual_tol = max(1e-10, 1000 * torch.finfo(dt).eps) * max(extent, 1.0)
    xtol = _default_tol(dt)

    K = min(int(max_candidates), E)
    cand = torch.full((M, K), -1, dtype=torch.long, device=dev)
    step = max(1, (1 << 20) // max(3 * E, 1))
    for a in range(0, M, step):
        sl = slice(a, a + step)
        ps, ss = p[sl], sub[sl]
        score = ((ps[:, None] - cen[ss]).abs() / half[ss]).amax(-1)  # (n, E): ≤ 1 inside the box
        score = torch.where(score <= 1, score, torch.full_like(score, float("inf")))
        val, ce = score.topk(K, dim=1, largest=False)
        cand[sl] = torch.where(torch.isfinite(val), ce, torch.full_like(ce, -1))
    # Candidates in rank order. A point found strictly inside an element (farther than `interior` from its
    # boundary in ξ) can be in no other; points on or near element boundaries try all their candidates and
    # keep the lowest element index that holds them.
    interior = 1e-6
    elements = torch.full((M,), E, dtype=torch.long, device=dev)
    xi = torch.zeros(M, 3, dtype=dt, device=dev)
    pending = torch.ones(M, dtype=torch.bool, device=dev)
    Sf = spts.reshape(S * E, G, 3)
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
    inside = elements < E
    xi = xi.clamp(0, 1)
    elements = torch.where(inside, elements, torch.zeros_like(elements))
    residual = torch.full((M,), float("nan"), dtype=dt, device=dev)
    if bool(inside.any()):
        ii = torch.nonzero(inside).reshape(-1)
        residual[ii] = (_eval_cell(Cf[sub[ii] * E + elements[ii]], xi[ii], jac=False)[0] - p[ii]).norm(dim=-1)

    out = ~inside
    if bool(out.any()):
        idx = _report(out, batch, N)
        if outside == "error":
            n_out = len(idx)
            shown = [tuple(int(v) for v in r) if np.ndim(r) else int(r) for r in idx[:20]]
            raise OutsideHostError(
                f"{n_out} point(s) lie outside the host mesh (ξ tolerance {tol:g}, residual tolerance "
                f"{residual_tol:g} mm): indices {shown}{f' and {n_out - 20} more' if n_out > 20 else ''}",
                indices=idx,
            )
        log.warning("%d point(s) outside the host mesh, mapped by outside=%r", len(idx), outside)
        oi = torch.nonzero(out).reshape(-1)
        fs = _prepare_faces(mesh, None, None, 8)
        row, uv, _ = _project_flat(fs, p[oi], sub[oi], 16, "auto", max_iter, xtol)
        el_o, _, xi_o, x_o, d_o, _, _, _ = _finish_projection(fs, p[oi], sub[oi], row, uv, xtol, 3)
        if outside == "extrapolate":
            co = Cf[sub[oi] * E + el_o]
            xi_o, d_o = _cell_newton(co, p[oi], xi_o, max_iter, xtol, -10.0, 11.0)
            failed = d_o > residual_tol
            if bool(failed.any()):
                log.warning(
                    "%d point(s) could not be extrapolated from their nearest element (residual up to %.3g mm)",
                    int(failed.sum()), float(d_o.max()),
                )
        elements[oi], xi[oi], residual[oi] = el_o, xi_o, d_o
    sh = (*batch, N)
    return Embedding(elements.reshape(sh), xi.reshape(*sh, 3), residual.reshape(sh), inside.reshape(sh))
