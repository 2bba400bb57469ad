"""The Sobolev priors (over the fitted faces and over the volume), the through-thickness and displacement
priors, and the model's length scale ℓ that makes their weights dimensionless."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import cast

import numpy as np
import torch
from torch import Tensor

from ...errors import MeshError
from ...mesh import HermiteMesh, det3, hermite
from .quadratic import ElementQuadratic, _basis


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
                a[{"u": du, "v": dv}[k]] += v  # noqa: B023 (mi is called in this iteration only)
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
    # np.ndim, not isinstance: a NumPy scalar or 0-d tensor is one weight, an array or a tensor one per direction
    if np.ndim(alpha) == 0:
        alphas = [float(cast(float, alpha))] * d
    else:
        alphas = [float(a) for a in cast(Sequence[float], alpha)]
    if len(alphas) != d:
        raise MeshError(f"alpha must be one weight or {d} (one per ξ direction), got {len(alphas)}")
    derivs, wts = [], []
    dirs: list[tuple[int, ...]] = []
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
