"""Terms of the fitting objective F = F_D + F_S + F_V + F_A (``DESIGN.md`` §6), each a differentiable function
of the nodal parameters ``u`` ``(..., P, 3)``.

One mechanism carries every term that is quadratic in ``u`` once material points are fixed (data,
Sobolev smoothing, attachments): an :class:`ElementQuadratic`, element blocks

    F(u) = s · ( Σ_e tr(X_eᵀ H_e X_e) − 2 tr(X_eᵀ b_e) + c ),   X_e = element DOFs of u,

accumulated once from the fixed points' basis rows. Evaluating it costs O(E·L²), independent of the number
of scan points, and its gradient comes from autograd through the element DOF map. The volume terms need the
Jacobians at the Gauss points every evaluation.

Normalisation (so that default weights work in mm for any mesh and point count):

- data and attachments are weighted *means* of squared distances: mm²;
- smoothing is a mean over the fitting faces of the ξ-space integral of squared displacement derivatives: mm²
  (per unit ξ, as in the paper's eq. 2);
- volume terms are dimensionless relative changes; their weights ``k`` are in mm², so ``k = 100`` makes a 1 %
  volume change cost as much as a 0.1 mm RMS data misfit.

This module imports torch and numpy only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch
from torch import Tensor

from . import hermite
from .errors import MeshError
from .mesh import HermiteMesh, det3, gauss_dx_dxi

__all__ = [
    "ElementQuadratic",
    "quadratic_from_points",
    "gauss_newton_blocks",
    "data_term",
    "attachment_term",
    "smoothing_term",
    "volume_smoothing_term",
    "through_thickness_term",
    "displacement_term",
    "length_scale",
    "volume_terms",
    "global_volume_penalty",
    "local_volume_penalty",
    "robust_weights",
    "ROBUST_LOSSES",
    "reference_jacobians",
]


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

    def unshifted(self, mesh: HermiteMesh) -> "ElementQuadratic":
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

    def __add__(self, other: "ElementQuadratic") -> "ElementQuadratic":
        """Sum of two forms (shifts, if any, are folded in first; needs no mesh when neither is shifted)."""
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
    M = len(derivs)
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
    E, L = mesh.n_elements, (mesh.n_local if dofs is None else len(dofs))
    nb = int(np.prod(batch)) if len(batch) else 1
    eb = elements.reshape(nb, N)
    xb, tb, wb = xi.reshape(nb, N, -1), t.reshape(nb, N, M, 3), w.reshape(nb, N, M)
    Gb = None if G is None else G.reshape(nb, N, 3, 3)
    # With a metric the right-hand side and constant see G t: b = Σ w B ⊗ (G t), c = Σ w tᵀ G t.
    rhs = tb if Gb is None else (Gb @ tb[:, :, 0, :, None])[:, :, None, :, 0]
    c = (wb * (tb * rhs).sum(-1)).sum((1, 2))
    W = 3 * L if Gb is not None else L
    dev, dt = mesh.device, mesh.dtype
    offs = (torch.arange(nb, device=dev) * E)[:, None]
    key_all = (eb + offs).reshape(-1)
    counts = torch.bincount(key_all, minlength=nb * E)
    n_max = int(counts.max()) if N else 0

    def outer(Bw: Tensor, B: Tensor, g: Tensor | None) -> Tensor:
        """``Σ_rows Bwᵀ B`` per leading index (..., R, L) → (..., W, W); with g (..., R, 3, 3) coupled:
        block (c, d) is Σ_rows g_cd Bwᵀ B, computed for the 6 pairs c ≤ d (g is symmetric)."""
        if g is None:
            return Bw.transpose(-1, -2) @ B
        g6 = g[..., _PAIR_C.to(g.device), _PAIR_D.to(g.device)]  # (..., R, 6)
        A = (Bw[..., :, None] * g6[..., None, :]).flatten(-2)  # (..., R, L·6): [l, pair]
        Hr = (A.transpose(-1, -2) @ B).reshape(*A.shape[:-2], L, 6, L)  # [l, pair, m]
        Hr = Hr[..., _PAIR_OF.reshape(-1).to(g.device), :].reshape(*A.shape[:-2], L, 3, 3, L)  # [l, c, d, m]
        return Hr.transpose(-1, -2).reshape(*A.shape[:-2], 3 * L, 3 * L)  # [l, c, m, d]

    if N and nb * E * n_max * M <= 4 * nb * N * M + (1 << 16):
        # Rows grouped by element and padded to the fullest element: H_e = B_eᵀ W B_e as one batched matmul
        # instead of scattering N outer products of size L × L.
        order = torch.argsort(key_all, stable=True)
        ks = key_all[order]
        start = torch.cumsum(counts, 0) - counts
        slot = torch.arange(len(ks), device=dev) - start[ks]
        B = _basis(mesh, xb.reshape(-1, xb.shape[-1])[order], derivs, dofs)  # (nb·N, M, L)
        Bp = torch.zeros(nb * E, n_max, M, L, dtype=dt, device=dev)
        Bp[ks, slot] = B
        Wp = torch.zeros(nb * E, n_max, M, dtype=dt, device=dev)
        Wp[ks, slot] = wb.reshape(-1, M)[order]
        Tp = torch.zeros(nb * E, n_max, M, 3, dtype=dt, device=dev)
        Tp[ks, slot] = rhs.reshape(-1, M, 3)[order]
        Gp = None
        if Gb is not None:
            Gp = torch.zeros(nb * E, n_max, 3, 3, dtype=dt, device=dev)
            Gp[ks, slot] = Gb.reshape(-1, 3, 3)[order]
        Bf = Bp.reshape(nb * E, n_max * M, L)
        BWf = (Bp * Wp[..., None]).reshape(nb * E, n_max * M, L)
        H = outer(BWf, Bf, Gp)
        b = BWf.transpose(1, 2) @ Tp.reshape(nb * E, n_max * M, 3)
        return ElementQuadratic(H.reshape(*batch, E, W, W), b.reshape(*batch, E, L, 3), c.reshape(batch), dofs=dofs)
    H = torch.zeros(nb * E, W, W, dtype=dt, device=dev)
    b = torch.zeros(nb * E, L, 3, dtype=dt, device=dev)
    step = chunk if Gb is None else max(1, chunk // 9)
    for s in range(0, N, step):
        B = _basis(mesh, xb[:, s : s + step], derivs, dofs)  # (nb, n, M, L)
        Bw = B * wb[:, s : s + step, :, None]
        key = (eb[:, s : s + step] + offs).reshape(-1)
        g = None if Gb is None else Gb[:, s : s + step, None]  # (nb, n, 1, 3, 3)
        Ho = outer(Bw.reshape(-1, M, L), B.reshape(-1, M, L), None if g is None else g.reshape(-1, 1, 3, 3))
        H.index_add_(0, key, Ho)
        b.index_add_(0, key, torch.einsum("bnml,bnmc->bnlc", Bw, rhs[:, s : s + step]).reshape(-1, L, 3))
    return ElementQuadratic(H.reshape(*batch, E, W, W), b.reshape(*batch, E, L, 3), c.reshape(batch), dofs=dofs)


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
    K = V.shape[2]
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
        raise ValueError(f"unknown robust loss {loss!r}; expected one of {ROBUST_LOSSES}")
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


def smoothing_term(
    mesh: HermiteMesh,
    faces: np.ndarray,
    alpha: Sequence[float] = (1.0, 1.0),
    beta: Sequence[float] = (1.0, 1.0, 1.0),
    order: int = 4,
    reference: Tensor | None = None,
    dofs: Tensor | None = None,
    length: float | None = None,
) -> ElementQuadratic:
    """F_S (paper eq. 2): Sobolev norm of the displacement Δx = x(u) − x(u₀) over fitting faces.

    ``(1/F) Σ_faces ∫ α₁‖Δx,u‖² + α₂‖Δx,v‖² + β₁₁‖Δx,uu‖² + β₁₂‖Δx,uv‖² (×2, both mixed orders) + β₂₂‖Δx,vv‖² dξ``
    in the face's two ξ directions (u, v), by an ``order``-point Gauss rule per direction (exact for the
    quadratic integrand of a cubic face at order 4). ``faces`` are ``(F, 2)`` rows ``(element, face)``.
    Returns a form shifted by ``reference`` (default: the mesh's current parameters), over the local DOFs
    ``dofs`` (default all). The weights are then in mm² (per unit ξ: the paper's and CMISS's convention, whose
    strength grows with the element size).

    With ``length`` (mm) the weights are dimensionless: the physical Sobolev norm of the displacement over
    the surface, ``(1/A) ∫ α ℓ² ‖∇_s Δx‖² + β ℓ⁴ ‖∇²_s Δx‖² dA`` with ``ℓ = length``, approximated per face
    by its reference metric (ξ-derivatives divided by the face's mean lengths ``h_u = ⟨‖X,u‖⟩``, ``h_v``;
    each face weighted by its area). The same value then holds for any element size and any unit.
    """
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 2)
    if len(faces) == 0:
        raise MeshError("smoothing needs at least one face")
    pts, w = hermite.gauss_rule(2, order, mesh.dtype, mesh.device)
    a1, a2 = alpha
    b11, b12, b22 = beta
    wts = torch.tensor([a1, a2, b11, 2 * b12, b22], dtype=mesh.dtype, device=mesh.device)
    E, L = mesh.n_elements, (mesh.n_local if dofs is None else len(dofs))
    H = torch.zeros(E, L, L, dtype=mesh.dtype, device=mesh.device)
    if length is not None:
        # Per face: the ξ-space Gram blocks of each derivative kind, weighted by the face's metric and area.
        hu, hv, area = _face_metric(mesh, faces, pts, w)
        ell = float(length)
        scale = torch.stack([ell**2 / hu**2, ell**2 / hv**2, ell**4 / hu**4, ell**4 / (hu * hv) ** 2, ell**4 / hv**4], 1)
        cw = scale * wts[None] * (area / area.sum())[:, None]  # (F, 5)
    for fnum in np.unique(faces[:, 1]):
        sel = np.nonzero(faces[:, 1] == fnum)[0]
        if mesh.dim == 2:
            du, dv = 0, 1
        else:
            d = (int(fnum) - 1) // 2
            du, dv = [i for i in range(3) if i != d]

        def mi(**kw):
            a = [0] * mesh.dim
            for k, v in kw.items():
                a[{"u": du, "v": dv}[k]] += v
            return tuple(a)

        derivs = [mi(u=1), mi(v=1), mi(u=2), mi(u=1, v=1), mi(v=2)]
        # The integral is over ξ, so every face with this number has the same block: one face's rule.
        _, xi_f = mesh.face_points(faces[sel[:1]], pts)
        el = torch.as_tensor(faces[sel, 0], device=mesh.device)
        if length is None:
            Hf = _gram(mesh, xi_f, derivs, w[:, None] * wts[None] / len(faces), dofs)
            H.index_add_(0, el, Hf.expand(len(sel), L, L))
        else:
            Gk = torch.stack([_gram(mesh, xi_f, [dk], w[:, None], dofs) for dk in derivs])  # (5, L, L)
            H.index_add_(0, el, torch.einsum("fk,klm->flm", cw[torch.as_tensor(sel, device=mesh.device)], Gk))
    zero = torch.zeros(E, L, 3, dtype=mesh.dtype, device=mesh.device)
    return ElementQuadratic(H, zero, torch.zeros((), dtype=mesh.dtype, device=mesh.device), 1.0,
                            (mesh.params if reference is None else reference).detach(), dofs)


def _face_metric(mesh: HermiteMesh, faces: np.ndarray, pts: Tensor, w: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Per face ``(F,)``: the mean lengths ``⟨‖X,u‖⟩``, ``⟨‖X,v‖⟩`` of its ξ-derivatives and its area (reference)."""
    el, xi = mesh.face_points(faces, pts)
    with torch.no_grad():
        D = mesh.dx_dxi(el, xi).reshape(len(faces), len(pts), 3, mesh.dim)
    if mesh.dim == 2:
        du, dv = D[..., 0], D[..., 1]
    else:
        fixed = torch.as_tensor((faces[:, 1] - 1) // 2, device=mesh.device)
        cols = torch.stack([torch.tensor([i for i in range(3) if i != d]) for d in range(3)]).to(mesh.device)[fixed]
        du = D.gather(3, cols[:, None, None, :1].expand(-1, D.shape[1], 3, 1))[..., 0]
        dv = D.gather(3, cols[:, None, None, 1:].expand(-1, D.shape[1], 3, 1))[..., 0]
    hu = (du.norm(dim=-1) * w).sum(-1) / w.sum()
    hv = (dv.norm(dim=-1) * w).sum(-1) / w.sum()
    area = (torch.linalg.cross(du, dv, dim=-1).norm(dim=-1) * w).sum(-1)
    tiny = torch.finfo(mesh.dtype).tiny
    return hu.clamp_min(tiny), hv.clamp_min(tiny), area


def _element_metric(mesh: HermiteMesh, order: int = 4) -> tuple[Tensor, Tensor]:
    """Per element: the mean lengths ``⟨‖X,ξᵢ‖⟩`` ``(E, d)`` of its ξ-derivatives and its volume ``(E,)``."""
    pts, w = hermite.gauss_rule(mesh.dim, order, mesh.dtype, mesh.device)
    G = len(pts)
    el = torch.arange(mesh.n_elements, device=mesh.device).repeat_interleave(G)
    with torch.no_grad():
        D = mesh.dx_dxi(el, pts.repeat(mesh.n_elements, 1)).reshape(mesh.n_elements, G, 3, mesh.dim)
    h = (D.norm(dim=-2) * w[None, :, None]).sum(1) / w.sum()
    vol = (det3(D).abs() * w).sum(-1) if mesh.dim == 3 else (torch.linalg.cross(D[..., 0], D[..., 1], dim=-1).norm(dim=-1) * w).sum(-1)
    return h.clamp_min(torch.finfo(mesh.dtype).tiny), vol


def length_scale(mesh: HermiteMesh, faces: np.ndarray) -> float:
    """The fit's length scale (mm): the reference volume over the area of the fitted faces, i.e. the mean
    thickness of the tissue under them (a volume mesh), or the square root of their area (a surface mesh).
    Relative weights (smoothing, volume) are multiplied by its square, so one value serves any unit and size."""
    pts, w = hermite.gauss_rule(2, 4, mesh.dtype, mesh.device)
    _, _, area = _face_metric(mesh, np.asarray(faces, dtype=np.int64).reshape(-1, 2), pts, w)
    A = float(area.sum())
    if mesh.dim != 3:
        return math.sqrt(A)
    with torch.no_grad():
        V = float(mesh.volume())
    return V / A


def _gram(mesh: HermiteMesh, xi: Tensor, derivs: Sequence[Sequence[int]], w: Tensor, dofs: Tensor | None) -> Tensor:
    """``Σ_g Σ_m w[g, m] ∂^{a_m}B(ξ_g) ∂^{a_m}B(ξ_g)ᵀ`` ``(L, L)``: one element's block of a ξ-space integral."""
    B = _basis(mesh, xi, derivs, dofs)  # (G, M, L)
    Bw = (B * w[..., None]).reshape(-1, B.shape[-1])
    return Bw.transpose(0, 1) @ B.reshape(-1, B.shape[-1])


def volume_smoothing_term(
    mesh: HermiteMesh,
    alpha: float | Sequence[float] = 1.0,
    beta: float = 1.0,
    order: int = 4,
    reference: Tensor | None = None,
    dofs: Tensor | None = None,
    length: float | None = None,
) -> ElementQuadratic:
    """F_S over the volume: ``(1/E) Σ_e ∫ α Σ_i ‖Δx,i‖² + β Σ_ij ‖Δx,ij‖² dξ`` (all ξ directions, mixed second
    derivatives counted twice as in the full Hessian norm). Regularises parts of the mesh that no data
    reaches (the interior, a deep surface with few attachments). ``alpha`` may be one weight per ξ
    direction (e.g. only the through-thickness one: :func:`through_thickness_term`).

    With ``length`` (mm) the weights are dimensionless, as in :func:`smoothing_term`: the physical norm
    ``(1/V) ∫ Σ_i α_i ℓ² ‖∂Δx/∂s_i‖² + β ℓ⁴ Σ_ij ‖∂²Δx/∂s_i∂s_j‖² dV`` with ``s_i`` arc length along ξ_i
    (each element's ξ-derivatives divided by its mean lengths ``⟨‖X,ξᵢ‖⟩``, elements weighted by volume)."""
    pts, w = hermite.gauss_rule(mesh.dim, order, mesh.dtype, mesh.device)
    d = mesh.dim
    alphas = [float(alpha)] * d if np.ndim(alpha) == 0 else [float(a) for a in alpha]
    if len(alphas) != d:
        raise MeshError(f"alpha must be one weight or {d} (one per ξ direction), got {len(alphas)}")
    derivs, wts, dirs = [], [], []
    for i in range(d):
        if alphas[i]:
            a = [0] * d
            a[i] = 1
            derivs.append(tuple(a))
            wts.append(alphas[i])
            dirs.append((i,))
    for i in range(d):
        for j in range(i, d):
            if beta:
                a = [0] * d
                a[i] += 1
                a[j] += 1
                derivs.append(tuple(a))
                wts.append(beta * (1 if i == j else 2))
                dirs.append((i, j))
    E, L = mesh.n_elements, (mesh.n_local if dofs is None else len(dofs))
    if not derivs:
        H = torch.zeros(E, L, L, dtype=mesh.dtype, device=mesh.device)
    elif length is None:
        # A ξ-space integral: every element has the same block (its DOF map carries the element's geometry).
        ww = w[:, None] * torch.tensor(wts, dtype=mesh.dtype, device=mesh.device)[None] / E
        H = _gram(mesh, pts, derivs, ww, dofs).expand(E, L, L).contiguous()
    else:
        h, vol = _element_metric(mesh, order)  # (E, d), (E,)
        ell = float(length)
        cw = torch.stack([wk * ell ** (2 * len(dk)) / torch.prod(h[:, list(dk)], -1) ** 2 for wk, dk in zip(wts, dirs)], 1)
        cw = cw * (vol / vol.sum())[:, None]  # (E, M)
        Gk = torch.stack([_gram(mesh, pts, [dk], w[:, None], dofs) for dk in derivs])  # (M, L, L)
        H = torch.einsum("ek,klm->elm", cw, Gk)
    zero = torch.zeros(E, L, 3, dtype=mesh.dtype, device=mesh.device)
    return ElementQuadratic(H, zero, torch.zeros((), dtype=mesh.dtype, device=mesh.device), 1.0,
                            (mesh.params if reference is None else reference).detach(), dofs)


def through_thickness_term(
    mesh: HermiteMesh,
    weight: float,
    direction: int,
    length: float | None = None,
    order: int = 4,
    reference: Tensor | None = None,
    dofs: Tensor | None = None,
) -> ElementQuadratic:
    """The through-thickness prior: ``weight · (1/V) ∫ ‖ℓ ∂Δx/∂s‖² dV`` along the ξ direction ``direction``
    (0-based; the one across the wall, normal to the fitted faces), over the volume. It says that the
    tissue under a point of the skin moves with it; skin data fix the skin's normal motion, and this and the
    volume term carry it through the wall. ``length`` as in :func:`volume_smoothing_term` (``None``: ξ-space,
    weight in mm² per unit ξ)."""
    alphas = [0.0] * mesh.dim
    alphas[int(direction)] = float(weight)
    return volume_smoothing_term(mesh, alphas, 0.0, order, reference, dofs, length)


def displacement_term(
    mesh: HermiteMesh,
    weight: float,
    order: int = 4,
    reference: Tensor | None = None,
    dofs: Tensor | None = None,
) -> ElementQuadratic:
    """The zeroth-order prior ``weight · (1/V) ∫ ‖Δx‖² dV`` (mm², like the data term: no length scale).

    Every other prior is blind to rigid motions, and skin data see a sliding of the skin along itself only
    at its edges and features: without an attachment, landmark or this term, a free deep surface lets the
    tissue slide at almost no cost. A small weight makes that motion cost what it should, little."""
    pts, w = hermite.gauss_rule(mesh.dim, order, mesh.dtype, mesh.device)
    E, L = mesh.n_elements, (mesh.n_local if dofs is None else len(dofs))
    _, vol = _element_metric(mesh, order)
    G0 = _gram(mesh, pts, [(0,) * mesh.dim], w[:, None], dofs)  # (L, L)
    H = (weight * vol / vol.sum())[:, None, None] * G0
    zero = torch.zeros(E, L, 3, dtype=mesh.dtype, device=mesh.device)
    return ElementQuadratic(H, zero, torch.zeros((), dtype=mesh.dtype, device=mesh.device), 1.0,
                            (mesh.params if reference is None else reference).detach(), dofs)


def _gauss_jacobians(mesh: HermiteMesh, u: Tensor, order: int, dofs: Tensor | None = None) -> tuple[Tensor, Tensor]:
    dB, w = mesh.gauss_first(order, dofs)  # (G, 3, L), (G,)
    return det3(gauss_dx_dxi(dB, mesh.element_dofs(u, dofs))), w  # (..., E, G)


def volume_terms(
    mesh: HermiteMesh, u: Tensor, J0: Tensor, w: Tensor, V0: Tensor, order: int = 5, with_min: bool = False,
    dofs: Tensor | None = None,
) -> tuple[Tensor, ...]:
    """Both volume penalties at once: global ((V − V₀)/V₀)² and local ∫(J/J₀ − 1)² dV₀ / V₀ (dimensionless);
    with ``with_min`` also the smallest J/J₀ at the Gauss points ``(...)`` (detached; ≤ 0: folded). ``dofs``:
    the mesh's live local DOFs (:meth:`HermiteMesh.live_dofs`), the same values at less cost."""
    J, _ = _gauss_jacobians(mesh, u, order, dofs)
    V = (J * w).sum((-1, -2))
    r = J / J0
    glob = ((V - V0) / V0) ** 2
    loc = (((r - 1) ** 2) * J0 * w).sum((-1, -2)) / V0
    if with_min:
        return glob, loc, r.detach().flatten(-2).amin(-1)
    return glob, loc


def global_volume_penalty(mesh: HermiteMesh, u: Tensor, V0: Tensor, order: int = 5) -> Tensor:
    """((V − V₀)/V₀)²: lets local expansion cancel local contraction."""
    return ((mesh.volume(order, params=u) - V0) / V0) ** 2


def local_volume_penalty(mesh: HermiteMesh, u: Tensor, J0: Tensor, order: int = 5) -> Tensor:
    """∫(J/J₀ − 1)² dV₀ / V₀: pointwise incompressibility, at the Gauss points."""
    J, w = _gauss_jacobians(mesh, u, order)
    V0 = (J0 * w).sum((-1, -2))
    return (((J / J0 - 1) ** 2) * J0 * w).sum((-1, -2)) / V0


def reference_jacobians(mesh: HermiteMesh, order: int = 5) -> tuple[Tensor, Tensor, Tensor]:
    """J₀ ``(..., E, G)`` at the Gauss points, the weights ``(G,)`` and V₀ ``(...)`` of the reference."""
    with torch.no_grad():
        J0, w = _gauss_jacobians(mesh, mesh.params, order)
    if bool((J0 <= 0).any()):
        raise MeshError("reference mesh has det J <= 0 at Gauss points: cannot measure volume change against it")
    return J0, w, (J0 * w).sum((-1, -2))
