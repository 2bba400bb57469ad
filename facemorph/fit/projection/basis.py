"""Cubic Hermite coefficient tensors of elements and faces, their evaluation, and the point batching
shared by the projection and the embedding (see docs/design.md, "Closest points and the inverse map")."""

from __future__ import annotations

from typing import Literal, overload

import numpy as np
import torch
from torch import Tensor

from ...errors import MeshError, check_shape
from ...mesh import HermiteMesh

__all__ = ["default_tol", "eval_cell", "eval_face", "face_blocks", "face_coefficients", "flatten_batch", "h4_orders",
           "hermite_coefficients", "mesh_subjects"]


#: Monomial coefficients of the 4 cubic Hermite functions (a = 2 i + k) and their 1st/2nd/3rd derivatives:
#: ``[1, t, t², t³] @ _HC[:, 4 j : 4 j + 4]`` is the j-th derivative (the same functions as :func:`hermite.hermite_1d`).
_HC = torch.tensor([
    # value                    d/dt                      d²/dt²                    d³/dt³
    [1, 0, 0, 0,               0, 1, 0, 0,               -6, -4, 6, -2,            12, 6, -12, 6],
    [0, 1, 0, 0,               -6, -4, 6, -2,            12, 6, -12, 6,            0, 0, 0, 0],
    [-3, -2, 3, -1,            6, 3, -6, 3,              0, 0, 0, 0,               0, 0, 0, 0],
    [2, 1, -2, 1,              0, 0, 0, 0,               0, 0, 0, 0,               0, 0, 0, 0],
], dtype=torch.float64)


def h4_orders(t: Tensor, K: int) -> Tensor:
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


def face_coefficients(C: Tensor, faces: np.ndarray, dim: int) -> Tensor:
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


def eval_face(Q: Tensor, uv: Tensor, order: int) -> Tensor:
    """Derivatives of bicubic blocks at ``uv`` ``(m, 2)``: ``(m, order+1, order+1, 3)``.

    ``Q`` is ``(m, 12, 4)``: the face block ``c[a_u, a_v, x]`` stored as ``[(a_u, x), a_v]`` (see
    :func:`face_blocks`). Entry ``[:, j, k]`` of the result is ∂^{j+k} x / ∂u^j ∂v^k.
    """
    m = Q.shape[0]
    K = order + 1
    bu = h4_orders(uv[:, 0], K)  # (m, K, 4)
    bv = h4_orders(uv[:, 1], K).transpose(1, 2)  # (m, 4, K)
    T = torch.bmm(Q, bv)  # (m, 4*3, K): Σ_b c[a, b, x] ψ_b
    R = torch.bmm(bu, T.reshape(m, 4, 3 * K))  # (m, K, 3*K)
    return R.reshape(m, K, 3, K).permute(0, 1, 3, 2)


def face_blocks(Q: Tensor) -> Tensor:
    """Face blocks ``(m, 4, 4, 3)`` in the layout :func:`eval_face` contracts: ``(m, 12, 4)``."""
    return Q.permute(0, 1, 3, 2).reshape(Q.shape[0], 12, 4).contiguous()


@overload
def eval_cell(C: Tensor, xi: Tensor, jac: Literal[True] = True) -> tuple[Tensor, Tensor]: ...
@overload
def eval_cell(C: Tensor, xi: Tensor, jac: Literal[False]) -> tuple[Tensor, None]: ...
@overload
def eval_cell(C: Tensor, xi: Tensor, jac: bool) -> tuple[Tensor, Tensor | None]: ...
def eval_cell(C: Tensor, xi: Tensor, jac: bool = True) -> tuple[Tensor, Tensor | None]:
    """Position ``(m, 3)`` and ∂x/∂ξ ``(m, 3, 3)`` of tricubic blocks ``C`` ``(m, 4, 4, 4, 3)`` at ``xi``."""
    K = 2 if jac else 1
    B = [h4_orders(xi[:, d], K) for d in range(3)]  # (m, K, 4)
    T = torch.einsum("mabcx,mkc->mabkx", C, B[2])
    T = torch.einsum("mabkx,mjb->majkx", T, B[1])
    R = torch.einsum("majkx,mia->mijkx", T, B[0])
    x = R[:, 0, 0, 0]
    if not jac:
        return x, None
    return x, torch.stack([R[:, 1, 0, 0], R[:, 0, 1, 0], R[:, 0, 0, 1]], -1)


def default_tol(dtype: torch.dtype) -> float:
    return max(1e-13, 50 * torch.finfo(dtype).eps)


# ---------------------------------------------------------------------------------------------- batching
def flatten_batch(mesh: HermiteMesh, points: Tensor) -> tuple[tuple, Tensor, Tensor, int]:
    """Broadcast the mesh batch against the points' batch.

    Returns the batch shape, points ``(B*N, 3)``, the mesh subject of every point ``(B*N,)`` and ``N``.
    """
    points = torch.as_tensor(points, dtype=mesh.dtype, device=mesh.device)
    check_shape("points", points, (..., "N", 3))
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


def mesh_subjects(mesh: HermiteMesh) -> Tensor:
    """Parameters as ``(S, P, 3)`` (S = number of mesh subjects, 1 when unbatched)."""
    return mesh.params.reshape(-1, mesh.n_params, 3)
