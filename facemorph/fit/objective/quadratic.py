"""The one mechanism of every term quadratic in ``u`` once material points are fixed (:class:`ElementQuadratic`,
built from points or Gauss–Newton blocks), and the data and attachment terms with their robust weights."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from ...errors import ConfigError, MeshError
from ...mesh import HermiteMesh, hermite


@dataclass
class ElementQuadratic:
    """``s · (Σ_e tr(X_eᵀ H_e X_e) − 2 tr(X_eᵀ b_e) + c)``; ``H`` ``(..., E, L, L)``, ``b`` ``(..., E, L, 3)``.

    *Coupled* forms, whose coordinates interact (a data term that weighs a residual's normal and tangential
    parts differently), have ``H`` ``(..., E, 3L, 3L)`` acting on ``vec(X_e)`` with rows ``(l, c)``
    (row-major over ``(L, 3)``): ``s · (Σ_e vec(X_e)ᵀ H_e vec(X_e) − 2 vec(X_e)ᵀ vec(b_e) + c)``. The two kinds
    add (the separable one is expanded as ``H ⊗ I₃``).

    ``u0``, when set, shifts the form to act on ``u − u0`` (the smoothing term acts on displacements).
    ``dofs``, when set, restricts ``X_e`` to those local DOFs (``L = len(dofs)``): a mesh's identically zero
    local DOFs need no rows.
    """

    H: Tensor
    b: Tensor
    c: Tensor
    scale: float = 1.0
    u0: Tensor | None = None
    dofs: Tensor | None = None  # the local DOFs the blocks act on (all when None): see HermiteMesh.live_dofs
    direct: tuple | None = None  # optional data to evaluate the same form from its points (the fit's landmarks)

    @property
    def coupled(self) -> bool:
        """Whether ``H`` couples the coordinates (``(..., E, 3L, 3L)``)."""
        return self.H.shape[-1] == 3 * self.b.shape[-2]

    def _apply(self, X: Tensor) -> Tensor:
        """``H X`` as ``(..., E, L, 3)`` for either kind."""
        if self.coupled:
            return (self.H @ X.flatten(-2)[..., None])[..., 0].reshape(X.shape)
        return self.H @ X

    def __call__(self, mesh: HermiteMesh, u: Tensor) -> Tensor:
        X = mesh.element_dofs(u if self.u0 is None else u - self.u0, self.dofs)
        # One batched matmul: tr(Xᵀ H X) − 2 tr(Xᵀ b) = Σ X ⊙ (H X − 2 b).
        return self.scale * ((X * (self._apply(X) - 2 * self.b)).sum((-1, -2, -3)) + self.c)

    def unshifted(self, mesh: HermiteMesh) -> ElementQuadratic:
        """The same form acting on ``u`` directly: (u − u₀)ᵀH(u − u₀) = uᵀHu − 2uᵀ(H u₀) + u₀ᵀH u₀."""
        if self.u0 is None:
            return self
        X0 = mesh.element_dofs(self.u0, self.dofs)
        HX0 = self._apply(X0)
        return ElementQuadratic(
            self.H, self.b + HX0, self.c + (X0 * (HX0 + 2 * self.b)).sum((-1, -2, -3)), self.scale, None, self.dofs
        )

    def coupled_hessian(self) -> Tensor:
        """``H`` as coupled blocks ``(..., E, 3L, 3L)`` (``H ⊗ I₃`` for a separable form); scale not applied."""
        if self.coupled:
            return self.H
        L = self.H.shape[-1]
        eye = torch.eye(3, dtype=self.H.dtype, device=self.H.device)
        return (self.H[..., :, None, :, None] * eye[:, None, :]).reshape(*self.H.shape[:-2], 3 * L, 3 * L)

    def coordinate_mean(self) -> Tensor:
        """``(..., E, L, L)``: the coordinate blocks' mean, ``(1/3) Σ_c H[(l, c), (m, c)]`` (``H`` if separable)."""
        if not self.coupled:
            return self.H
        L = self.b.shape[-2]
        Hc = self.H.reshape(*self.H.shape[:-2], L, 3, L, 3)
        return torch.diagonal(Hc, dim1=-3, dim2=-1).mean(-1)

    def __add__(self, other: ElementQuadratic) -> ElementQuadratic:
        """Sum of two forms (shifts, if any, are folded in first; needs no mesh when neither is shifted)."""
        # ValueError, not a FacemorphError: the fit builds and adds these forms itself, so either is a bug in
        # the calling code (a programming assert), never something a user's input or options can cause.
        if self.u0 is not None or other.u0 is not None:
            raise ValueError("add shifted forms via .unshifted(mesh) first")
        if not _same_dofs(self.dofs, other.dofs):
            raise ValueError("forms over different local DOFs do not add")
        if self.coupled or other.coupled:
            H = self.scale * self.coupled_hessian() + other.scale * other.coupled_hessian()
        else:
            H = self.scale * self.H + other.scale * other.H
        return ElementQuadratic(
            H, self.scale * self.b + other.scale * other.b, self.scale * self.c + other.scale * other.c, 1.0, None,
            self.dofs,
        )


def _same_dofs(a: Tensor | None, b: Tensor | None) -> bool:
    if a is None or b is None:
        return a is None and b is None
    return a.shape == b.shape and bool((a == b).all())


#: The 6 coordinate pairs c ≤ d of a symmetric 3 × 3 metric, and the pair of each (c, d).
_PAIR_C = torch.tensor([0, 0, 0, 1, 1, 2])
_PAIR_D = torch.tensor([0, 1, 2, 1, 2, 2])
_PAIR_OF = torch.tensor([[0, 1, 2], [1, 3, 4], [2, 4, 5]])


def quadratic_from_points(
    mesh: HermiteMesh,
    elements: Tensor,
    xi: Tensor,
    targets: Tensor,
    weights: Tensor | None = None,
    derivs: Sequence[Sequence[int]] | None = None,
    chunk: int = 4096,
    metric: Tensor | None = None,
    dofs: Tensor | None = None,
) -> ElementQuadratic:
    """Accumulate ``Σ_n w_n ‖∂^a x(e_n, ξ_n) − t_n‖²`` into element blocks.

    Args:
        elements: ``(N,)`` or batched ``(..., N)`` element indices; xi ``(..., N, dim)``.
        targets: ``(..., N, 3)`` target values (or ``(..., N, M, 3)`` with ``derivs`` of length M).
        weights: ``(..., N)`` (or ``(..., N, M)``) non-negative weights; default 1.
        derivs: which ξ-derivatives the rows constrain (default: positions).
        metric: optional ``(..., N, 3, 3)`` symmetric positive semi-definite matrices ``G_n``: the residual
            ``r_n = x − t_n`` is measured as ``r_nᵀ G_n r_n`` instead of ``‖r_n‖²`` (positions only). The
            result is then a coupled form (see :class:`ElementQuadratic`).
        dofs: optional local DOFs to build the blocks over (see :meth:`HermiteMesh.live_dofs`).

    Returns:
        an :class:`ElementQuadratic` with ``scale = 1``: the plain weighted *sum*.
    """
    derivs = [(0,) * mesh.dim] if derivs is None else [tuple(a) for a in derivs]
    elements, xi, t, w, G = _point_rows(mesh, elements, xi, targets, weights, len(derivs), metric)
    M = len(derivs)
    batch = elements.shape[:-1]
    N = elements.shape[-1]
    E, L = mesh.n_elements, (mesh.n_local if dofs is None else len(dofs))
    nb = int(np.prod(batch)) if len(batch) else 1
    eb = elements.reshape(nb, N)
    xb, tb, wb = xi.reshape(nb, N, -1), t.reshape(nb, N, M, 3), w.reshape(nb, N, M)
    Gb = None if G is None else G.reshape(nb, N, 3, 3)
    # With a metric the right-hand side and constant see G t: b = Σ w B ⊗ (G t), c = Σ w tᵀ G t.
    rhs = tb if Gb is None else (Gb @ tb[:, :, 0, :, None])[:, :, None, :, 0]
    c = (wb * (tb * rhs).sum(-1)).sum((1, 2))
    W = 3 * L if Gb is not None else L
    offs = (torch.arange(nb, device=mesh.device) * E)[:, None]
    key_all = (eb + offs).reshape(-1)
    counts = torch.bincount(key_all, minlength=nb * E)
    n_max = int(counts.max()) if N else 0
    if N and nb * E * n_max * M <= 4 * nb * N * M + (1 << 16):
        H, b = _blocks_padded(mesh, derivs, dofs, key_all, counts, n_max, xb, wb, rhs, Gb)
    else:
        H, b = _blocks_chunked(mesh, derivs, dofs, eb, offs, xb, wb, rhs, Gb, chunk)
    return ElementQuadratic(H.reshape(*batch, E, W, W), b.reshape(*batch, E, L, 3), c.reshape(batch), dofs=dofs)


def _point_rows(
    mesh: HermiteMesh, elements, xi, targets, weights, M: int, metric
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor | None]:
    """``quadratic_from_points``' inputs as tensors on the mesh's device: elements, xi, targets
    ``(..., N, M, 3)``, weights ``(..., N, M)`` and the metric (or ``None``), their shapes and values checked."""
    elements = torch.as_tensor(elements, device=mesh.device).long()
    xi = torch.as_tensor(xi, dtype=mesh.dtype, device=mesh.device)
    t = torch.as_tensor(targets, dtype=mesh.dtype, device=mesh.device)
    batch = elements.shape[:-1]
    N = elements.shape[-1]
    if M == 1 and t.shape == (*batch, N, 3):  # by the full shape: with N == 1, (..., N, 3) ends like (..., M, 3)
        t = t[..., None, :]
    if weights is None:
        w = torch.ones(*batch, N, M, dtype=mesh.dtype, device=mesh.device)
    else:
        w = torch.as_tensor(weights, dtype=mesh.dtype, device=mesh.device)
        if w.shape == (*batch, N):
            w = w[..., None].expand(*batch, N, M)
    if xi.shape != (*batch, N, mesh.dim) or t.shape != (*batch, N, M, 3) or w.shape != (*batch, N, M):
        raise MeshError(
            f"shapes disagree: elements {tuple(elements.shape)}, xi {tuple(xi.shape)}, targets {tuple(t.shape)}, "
            f"weights {tuple(w.shape)}"
        )
    if not bool(torch.isfinite(t).all()) or not bool(torch.isfinite(w).all()):
        raise MeshError("targets and weights must be finite (NaN or inf found)")
    G = None
    if metric is not None:
        G = torch.as_tensor(metric, dtype=mesh.dtype, device=mesh.device)
        if M != 1 or G.shape != (*batch, N, 3, 3):
            raise MeshError(f"metric must be (..., N, 3, 3) for position rows, got {tuple(G.shape)} with {M} row kinds")
        if not bool(torch.isfinite(G).all()):
            raise MeshError("metric must be finite (NaN or inf found)")
    return elements, xi, t, w, G


def _outer(Bw: Tensor, B: Tensor, g: Tensor | None, L: int) -> Tensor:
    """``Σ_rows Bwᵀ B`` per leading index (..., R, L) → (..., W, W); with g (..., R, 3, 3) coupled:
    block (c, d) is Σ_rows g_cd Bwᵀ B, computed for the 6 pairs c ≤ d (g is symmetric)."""
    if g is None:
        return Bw.transpose(-1, -2) @ B
    g6 = g[..., _PAIR_C.to(g.device), _PAIR_D.to(g.device)]  # (..., R, 6)
    A = (Bw[..., :, None] * g6[..., None, :]).flatten(-2)  # (..., R, L·6): [l, pair]
    Hr = (A.transpose(-1, -2) @ B).reshape(*A.shape[:-2], L, 6, L)  # [l, pair, m]
    Hr = Hr[..., _PAIR_OF.reshape(-1).to(g.device), :].reshape(*A.shape[:-2], L, 3, 3, L)  # [l, c, d, m]
    return Hr.transpose(-1, -2).reshape(*A.shape[:-2], 3 * L, 3 * L)  # [l, c, m, d]


def _blocks_padded(mesh, derivs, dofs, key_all, counts, n_max, xb, wb, rhs, Gb) -> tuple[Tensor, Tensor]:
    """``(H, b)`` ``(nb·E, W, W)``, ``(nb·E, L, 3)`` with the rows grouped by element and padded to the fullest
    element: H_e = B_eᵀ W B_e as one batched matmul instead of scattering N outer products of size L × L."""
    dev, dt = mesh.device, mesh.dtype
    nbE, M = len(counts), len(derivs)
    order = torch.argsort(key_all, stable=True)
    ks = key_all[order]
    start = torch.cumsum(counts, 0) - counts
    slot = torch.arange(len(ks), device=dev) - start[ks]
    L = mesh.n_local if dofs is None else len(dofs)
    B = _basis(mesh, xb.reshape(-1, xb.shape[-1])[order], derivs, dofs)  # (nb·N, M, L)
    Bp = torch.zeros(nbE, n_max, M, L, dtype=dt, device=dev)
    Bp[ks, slot] = B
    Wp = torch.zeros(nbE, n_max, M, dtype=dt, device=dev)
    Wp[ks, slot] = wb.reshape(-1, M)[order]
    Tp = torch.zeros(nbE, n_max, M, 3, dtype=dt, device=dev)
    Tp[ks, slot] = rhs.reshape(-1, M, 3)[order]
    Gp = None
    if Gb is not None:
        Gp = torch.zeros(nbE, n_max, 3, 3, dtype=dt, device=dev)
        Gp[ks, slot] = Gb.reshape(-1, 3, 3)[order]
    Bf = Bp.reshape(nbE, n_max * M, L)
    BWf = (Bp * Wp[..., None]).reshape(nbE, n_max * M, L)
    H = _outer(BWf, Bf, Gp, L)
    b = BWf.transpose(1, 2) @ Tp.reshape(nbE, n_max * M, 3)
    return H, b


def _blocks_chunked(mesh, derivs, dofs, eb, offs, xb, wb, rhs, Gb, chunk) -> tuple[Tensor, Tensor]:
    """``(H, b)`` as in :func:`_blocks_padded`, scattering the rows' outer products ``chunk`` points at a time
    (a ninth as many with a metric): for rows spread so unevenly that padding would cost too much."""
    dev, dt = mesh.device, mesh.dtype
    E, L, M = mesh.n_elements, (mesh.n_local if dofs is None else len(dofs)), len(derivs)
    nb, N = eb.shape
    W = 3 * L if Gb is not None else L
    H = torch.zeros(nb * E, W, W, dtype=dt, device=dev)
    b = torch.zeros(nb * E, L, 3, dtype=dt, device=dev)
    step = chunk if Gb is None else max(1, chunk // 9)
    for s in range(0, N, step):
        B = _basis(mesh, xb[:, s : s + step], derivs, dofs)  # (nb, n, M, L)
        Bw = B * wb[:, s : s + step, :, None]
        key = (eb[:, s : s + step] + offs).reshape(-1)
        g = None if Gb is None else Gb[:, s : s + step, None]  # (nb, n, 1, 3, 3)
        Ho = _outer(Bw.reshape(-1, M, L), B.reshape(-1, M, L), None if g is None else g.reshape(-1, 1, 3, 3), L)
        H.index_add_(0, key, Ho)
        b.index_add_(0, key, torch.einsum("bnml,bnmc->bnlc", Bw, rhs[:, s : s + step]).reshape(-1, L, 3))
    return H, b


def gauss_newton_blocks(
    mesh: HermiteMesh,
    elements: Tensor,
    xi: Tensor,
    vectors: Tensor,
    weights: Tensor,
    dofs: Tensor | None = None,
) -> Tensor:
    """Coupled element blocks ``(..., E, 3L, 3L)`` of ``Σ_n w_n Σ_k (vₙₖ · x(e_n, ξ_n))²``: the Gauss–Newton
    Hessian (halved) of residuals whose metric is ``G_n = Σ_k vₙₖ vₙₖᵀ`` (rows ``(l, c)`` as in
    :class:`ElementQuadratic`).

    ``vectors`` ``(..., N, K, 3)`` (zero vectors are skipped: a point with the normal projector has one, a
    point beyond a free edge two, a corner three), ``weights`` ``(..., N)``. Only the rows that exist are
    formed: per element one batched product of its rows, ``B ⊗ v``.
    """
    elements = torch.as_tensor(elements, device=mesh.device).long()
    batch = elements.shape[:-1]
    N = elements.shape[-1]
    nb = int(np.prod(batch)) if len(batch) else 1
    E, L = mesh.n_elements, (mesh.n_local if dofs is None else len(dofs))
    dev, dt = mesh.device, mesh.dtype
    V = vectors.reshape(nb, N, -1, 3).to(dt)
    w = weights.reshape(nb, N).to(dt)
    use = (V.abs().sum(-1) > 0) & (w > 0)[:, :, None]  # (nb, N, K)
    bi, ni, ki = torch.nonzero(use, as_tuple=True)
    H = torch.zeros(nb * E, 3 * L, 3 * L, dtype=dt, device=dev)
    if len(bi) == 0:
        return H.reshape(*batch, E, 3 * L, 3 * L)
    eb = elements.reshape(nb, N)
    xb = xi.reshape(nb, N, -1).to(dt)
    # Each point's basis once; its rows are (B ⊗ v) √w.
    pts = torch.nonzero(use.any(-1), as_tuple=True)
    Bp = _basis(mesh, xb[pts], [(0,) * mesh.dim], dofs)[:, 0]  # (P, L)
    slot = torch.full((nb, N), -1, dtype=torch.long, device=dev)
    slot[pts] = torch.arange(len(pts[0]), device=dev)
    Z = (Bp[slot[bi, ni]][:, :, None] * (V[bi, ni, ki] * w[bi, ni, None].sqrt())[:, None, :]).reshape(-1, 3 * L)
    key = bi * E + eb[bi, ni]
    order = torch.argsort(key, stable=True)
    ks = key[order]
    counts = torch.bincount(ks, minlength=nb * E)
    used = torch.nonzero(counts).reshape(-1)
    n_max = int(counts.max())
    start = torch.cumsum(counts, 0) - counts
    pos = torch.arange(len(ks), device=dev) - start[ks]
    grp = torch.full((nb * E,), -1, dtype=torch.long, device=dev)
    grp[used] = torch.arange(len(used), device=dev)
    Zp = torch.zeros(len(used), n_max, 3 * L, dtype=dt, device=dev)
    Zp[grp[ks], pos] = Z[order]
    H[used] = Zp.transpose(1, 2) @ Zp
    return H.reshape(*batch, E, 3 * L, 3 * L)


def _basis(mesh: HermiteMesh, xi: Tensor, derivs, dofs: Tensor | None) -> Tensor:
    B = hermite.tensor_basis(mesh.basis, xi, derivs)
    return B if dofs is None else B.index_select(-1, dofs)


#: Robust losses for iteratively reweighted least squares: weight w(r) = ρ'(r²) for residual r / scale.
ROBUST_LOSSES = ("none", "huber", "cauchy", "tukey")


def robust_weights(distance: Tensor, loss: str = "none", scale: float = 1.0) -> Tensor:
    """IRLS weights for a robust loss of the point distances (mm); ``scale`` is the loss's knee in mm.

    Huber: 1 inside, ``scale/r`` outside; Cauchy: ``1/(1 + (r/scale)²)``; Tukey: ``(1 − (r/scale)²)²`` inside,
    0 outside. Used by the fit's outer loop, so each inner solve stays quadratic in the data.
    """
    if loss not in ROBUST_LOSSES:
        raise ConfigError(f"unknown robust loss {loss!r}; expected one of {ROBUST_LOSSES}")
    r = distance / scale
    if loss == "none":
        return torch.ones_like(r)
    if loss == "huber":
        return torch.where(r <= 1, torch.ones_like(r), 1 / r.clamp(min=1))
    if loss == "cauchy":
        return 1 / (1 + r**2)
    return torch.where(r < 1, (1 - r**2) ** 2, torch.zeros_like(r))


def data_term(
    mesh: HermiteMesh, elements: Tensor, xi: Tensor, points: Tensor, weights: Tensor | None = None
) -> ElementQuadratic:
    """F_D = Σ w_d ‖x(e_d, ξ_d) − x_d‖² / Σ w_d (mm²), projections ``(e_d, ξ_d)`` fixed."""
    q = quadratic_from_points(mesh, elements, xi, points, weights)
    wsum = float(torch.as_tensor(weights).sum()) if weights is not None else float(elements.shape[-1])
    q.scale = 1.0 / max(wsum, 1e-300)
    return q


def attachment_term(
    mesh: HermiteMesh, elements: Tensor, xi: Tensor, targets: Tensor, weights: Tensor | None = None
) -> ElementQuadratic:
    """F_A: material points ``(e, ξ)`` pulled to ``targets`` (the paper's artificial data at muscle attachments)."""
    return data_term(mesh, elements, xi, targets, weights)
