"""Jacobian determinants and measures at many points, and the cached first-derivative Gauss basis."""

from __future__ import annotations

import torch
from torch import Tensor

from . import hermite
from .parts import FIRST

__all__ = ["det3", "gauss_basis", "gauss_dx_dxi", "measure"]


def det3(A: Tensor) -> Tensor:
    """det of ``(..., 3, 3)`` as (col₀ × col₁) · col₂: far faster than LU for many tiny matrices, and its
    backward avoids the full-size zero tensors that element-wise indexing would create."""
    c0, c1, c2 = A.unbind(-1)
    return (torch.linalg.cross(c0, c1, dim=-1) * c2).sum(-1)


def gauss_dx_dxi(dB: Tensor, X: Tensor) -> Tensor:
    """∂x/∂ξ ``(..., E, G, 3, d)`` at fixed points of every element from their first-derivative basis
    ``dB`` ``(G, d, L)`` and element DOFs ``X`` ``(..., E, L, 3)``: one broadcast matmul."""
    G, d, L = dB.shape
    batch, E = X.shape[:-3], X.shape[-3]
    # A single GEMM (G·d × L) @ (L × batch·E·3) rather than a broadcast bmm over elements.
    Xt = X.movedim(-2, 0).reshape(L, -1)
    out = (dB.reshape(G * d, L) @ Xt).reshape(G, d, -1, E, 3)
    return out.permute(2, 3, 0, 4, 1).reshape(*batch, E, G, 3, d)


def measure(J: Tensor) -> Tensor:
    """det of ``(..., 3, 3)``; area element of ``(..., 3, 2)``; length of ``(..., 3, 1)``."""
    d = J.shape[-1]
    if d == 3:
        return det3(J)
    if d == 2:
        return torch.linalg.cross(J[..., 0], J[..., 1], dim=-1).norm(dim=-1)
    return J[..., 0].norm(dim=-1)


_GAUSS_BASIS: dict[tuple, tuple[Tensor, Tensor]] = {}


def gauss_basis(basis: tuple[str, ...], order: int, dtype: torch.dtype, device: str) -> tuple[Tensor, Tensor]:
    """First-derivative basis ``(G, d, L)`` and weights ``(G,)`` at the Gauss points, built once (a plain dict,
    not ``functools.lru_cache``, which torch.compile cannot trace through)."""
    key = (basis, order, dtype, device)
    if key not in _GAUSS_BASIS:
        pts, w = hermite.gauss_rule(len(basis), order, dtype, device)
        _GAUSS_BASIS[key] = (hermite.tensor_basis(basis, pts, FIRST[len(basis)]), w)
    return _GAUSS_BASIS[key]
