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
    "data_term",
    "attachment_term",
    "smoothing_term",
    "volume_smoothing_term",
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

    ``u0``, when set, shifts the form to act on ``u − u0`` (the smoothing term acts on displacements).
    """

    H: Tensor
    b: Tensor
    c: Tensor
    scale: float = 1.0
    u0: Tensor | None = None

    def __call__(self, mesh: HermiteMesh, u: Tensor) -> Tensor:
        X = mesh.element_dofs(u if self.u0 is None else u - self.u0)
        # One batched matmul: tr(Xᵀ H X) − 2 tr(Xᵀ b) = Σ X ⊙ (H X − 2 b).
        return self.scale * ((X * (self.H @ X - 2 * self.b)).sum((-1, -2, -3)) + self.c)

    def unshifted(self, mesh: HermiteMesh) -> "ElementQuadratic":
        """The same form acting on ``u`` directly: (u − u₀)ᵀH(u − u₀) = uᵀHu − 2uᵀ(H u₀) + u₀ᵀH u₀."""
        if self.u0 is None:
            return self
        X0 = mesh.element_dofs(self.u0)
        HX0 = self.H @ X0
        return ElementQuadratic(self.H, self.b + HX0, self.c + (X0 * (HX0 + 2 * self.b)).sum((-1, -2, -3)), self.scale)

    def __add__(self, other: "ElementQuadratic") -> "ElementQuadratic":
        """Sum of two forms (shifts, if any, are folded in first; needs no mesh when neither is shifted)."""
        if self.u0 is not None or other.u0 is not None:
            raise ValueError("add shifted forms via .unshifted(mesh) first")
        return ElementQuadratic(
            self.scale * self.H + other.scale * other.H,
            self.scale * self.b + other.scale * other.b,
            self.scale * self.c + other.scale * other.c,
            1.0,
        )


def quadratic_from_points(
    mesh: HermiteMesh,
    elements: Tensor,
    xi: Tensor,
    targets: Tensor,
    weights: Tensor | None = None,
    derivs: Sequence[Sequence[int]] | None = None,
    chunk: int = 4096,
) -> ElementQuadratic:
    """Accumulate ``Σ_n w_n ‖∂^a x(e_n, ξ_n) − t_n‖²`` into element blocks.

    Args:
        elements: ``(N,)`` or batched ``(..., N)`` element indices; xi ``(..., N, dim)``.
        targets: ``(..., N, 3)`` target values (or ``(..., N, M, 3)`` with ``derivs`` of length M).
        weights: ``(..., N)`` (or ``(..., N, M)``) non-negative weights; default 1.
        derivs: which ξ-derivatives the rows constrain (default: positions).

    Returns:
        an :class:`ElementQuadratic` with ``scale = 1``: the plain weighted *sum*.
    """
    derivs = [(0,) * mesh.dim] if derivs is None else [tuple(a) for a in derivs]
    M = len(derivs)
    elements = torch.as_tensor(elements, device=mesh.device).long()
    xi = torch.as_tensor(xi, dtype=mesh.dtype, device=mesh.device)
    t = torch.as_tensor(targets, dtype=mesh.dtype, device=mesh.device)
    if t.shape[-2:] != (M, 3):
        t = t.reshape(*t.shape[:-1], 1, 3) if M == 1 else t
    batch = elements.shape[:-1]
    N = elements.shape[-1]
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
    E, L = mesh.n_elements, mesh.n_local
    nb = int(np.prod(batch)) if len(batch) else 1
    eb = elements.reshape(nb, N)
    xb, tb, wb = xi.reshape(nb, N, -1), t.reshape(nb, N, M, 3), w.reshape(nb, N, M)
    H = torch.zeros(nb * E, L, L, dtype=mesh.dtype, device=mesh.device)
    b = torch.zeros(nb * E, L, 3, dtype=mesh.dtype, device=mesh.device)
    c = torch.zeros(nb, dtype=mesh.dtype, device=mesh.device)
    offs = (torch.arange(nb, device=mesh.device) * E)[:, None]
    key_all = (eb + offs).reshape(-1)
    counts = torch.bincount(key_all, minlength=nb * E)
    n_max = int(counts.max()) if N else 0
    if N and nb * E * n_max * M <= 4 * nb * N * M + (1 << 16):
        # Rows grouped by element and padded to the fullest element: H_e = B_eᵀ W B_e as one batched matmul
        # instead of scattering N outer products of size L × L.
        order = torch.argsort(key_all, stable=True)
        ks = key_all[order]
        start = torch.cumsum(counts, 0) - counts
        slot = torch.arange(len(ks), device=mesh.device) - start[ks]
        B = hermite.tensor_basis(mesh.basis, xb.reshape(-1, xb.shape[-1])[order], derivs)  # (nb·N, M, L)
        ww = wb.reshape(-1, M)[order]
        tt = tb.reshape(-1, M, 3)[order]
        Bp = torch.zeros(nb * E, n_max, M, L, dtype=mesh.dtype, device=mesh.device)
        Bp[ks, slot] = B
        Wp = torch.zeros(nb * E, n_max, M, dtype=mesh.dtype, device=mesh.device)
        Wp[ks, slot] = ww
        Tp = torch.zeros(nb * E, n_max, M, 3, dtype=mesh.dtype, device=mesh.device)
        Tp[ks, slot] = tt
        Bf = Bp.reshape(nb * E, n_max * M, L)
        BWf = (Bp * Wp[..., None]).reshape(nb * E, n_max * M, L)
        H = BWf.transpose(1, 2) @ Bf
        b = BWf.transpose(1, 2) @ Tp.reshape(nb * E, n_max * M, 3)
        c = (wb * (tb**2).sum(-1)).sum((1, 2))
        return ElementQuadratic(H.reshape(*batch, E, L, L), b.reshape(*batch, E, L, 3), c.reshape(batch))
    for s in range(0, N, chunk):
        B = hermite.tensor_basis(mesh.basis, xb[:, s : s + chunk], derivs)  # (nb, n, M, L)
        ww = wb[:, s : s + chunk]
        tt = tb[:, s : s + chunk]
        key = (eb[:, s : s + chunk] + offs).reshape(-1)
        Bw = B * ww[..., None]
        H.index_add_(0, key, torch.einsum("bnml,bnmk->bnlk", Bw, B).reshape(-1, L, L))
        b.index_add_(0, key, torch.einsum("bnml,bnmc->bnlc", Bw, tt).reshape(-1, L, 3))
        c += (ww * (tt**2).sum(-1)).sum((1, 2))
    return ElementQuadratic(H.reshape(*batch, E, L, L), b.reshape(*batch, E, L, 3), c.reshape(batch))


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
) -> ElementQuadratic:
    """F_S (paper eq. 2): Sobolev norm of the displacement Δx = x(u) − x(u₀) over fitting faces.

    ``(1/F) Σ_faces ∫ α₁‖Δx,u‖² + α₂‖Δx,v‖² + β₁₁‖Δx,uu‖² + β₁₂‖Δx,uv‖² (×2, both mixed orders) + β₂₂‖Δx,vv‖² dξ``
    in the face's two ξ directions (u, v), by an ``order``-point Gauss rule per direction (exact for the
    quadratic integrand of a cubic face at order 4). ``faces`` are ``(F, 2)`` rows ``(element, face)``; for a
    volume version pass every element's faces or use ξ₃ too (not implemented here). Returns a form shifted
    by ``reference`` (default: the mesh's current parameters).
    """
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 2)
    if len(faces) == 0:
        raise MeshError("smoothing needs at least one face")
    pts, w = hermite.gauss_rule(2, order, mesh.dtype, mesh.device)
    a1, a2 = alpha
    b11, b12, b22 = beta
    el, xi = mesh.face_points(faces, pts)
    q = None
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
        wts = torch.tensor([a1, a2, b11, 2 * b12, b22], dtype=mesh.dtype, device=mesh.device)
        G = len(pts)
        idx = torch.as_tensor((sel[:, None] * G + np.arange(G)[None]).reshape(-1), device=mesh.device)
        e_f, xi_f = el[idx], xi[idx]
        ww = (w.repeat(len(sel))[:, None] * wts[None]) / len(faces)
        t = torch.zeros(len(idx), len(derivs), 3, dtype=mesh.dtype, device=mesh.device)
        part = quadratic_from_points(mesh, e_f, xi_f, t, ww, derivs)
        q = part if q is None else q + part
    q.u0 = (mesh.params if reference is None else reference).detach()
    return q


def volume_smoothing_term(
    mesh: HermiteMesh,
    alpha: float = 1.0,
    beta: float = 1.0,
    order: int = 4,
    reference: Tensor | None = None,
) -> ElementQuadratic:
    """F_S over the volume: ``(1/E) Σ_e ∫ α Σ_i ‖Δx,i‖² + β Σ_ij ‖Δx,ij‖² dξ`` (all ξ directions, mixed second
    derivatives counted twice as in the full Hessian norm). Regularises parts of the mesh that no data
    reaches (the interior, a deep surface with few attachments)."""
    pts, w = hermite.gauss_rule(mesh.dim, order, mesh.dtype, mesh.device)
    d = mesh.dim
    derivs, wts = [], []
    for i in range(d):
        a = [0] * d
        a[i] = 1
        derivs.append(tuple(a))
        wts.append(alpha)
    for i in range(d):
        for j in range(i, d):
            a = [0] * d
            a[i] += 1
            a[j] += 1
            derivs.append(tuple(a))
            wts.append(beta * (1 if i == j else 2))
    E, G = mesh.n_elements, len(pts)
    el = torch.arange(E, device=mesh.device).repeat_interleave(G)
    xi = pts.repeat(E, 1)
    ww = w.repeat(E)[:, None] * torch.tensor(wts, dtype=mesh.dtype, device=mesh.device)[None] / E
    t = torch.zeros(E * G, len(derivs), 3, dtype=mesh.dtype, device=mesh.device)
    q = quadratic_from_points(mesh, el, xi, t, ww, derivs)
    q.u0 = (mesh.params if reference is None else reference).detach()
    return q


def _gauss_jacobians(mesh: HermiteMesh, u: Tensor, order: int) -> tuple[Tensor, Tensor]:
    dB, w = mesh._gauss_first(order)  # (G, 3, L), (G,)
    return det3(gauss_dx_dxi(dB, mesh.element_dofs(u))), w  # (..., E, G)


def volume_terms(
    mesh: HermiteMesh, u: Tensor, J0: Tensor, w: Tensor, V0: Tensor, order: int = 5, with_min: bool = False
) -> tuple[Tensor, ...]:
    """Both volume penalties at once: global ((V − V₀)/V₀)² and local ∫(J/J₀ − 1)² dV₀ / V₀ (dimensionless);
    with ``with_min`` also the smallest J/J₀ at the Gauss points ``(...)`` (detached; ≤ 0: folded)."""
    J, _ = _gauss_jacobians(mesh, u, order)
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
