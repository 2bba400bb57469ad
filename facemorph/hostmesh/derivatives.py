"""ξ-derivatives of a host to third order at material points, and those of its deformation map φ in X."""

from __future__ import annotations

import itertools
from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor

from ..errors import MeshError, check_shape
from ..mesh import HermiteMesh, hermite

__all__ = ["DERIV_MULTI", "EXP1", "EXP2", "EXP3", "IDX1", "ORDER", "PARTITIONS", "HostDerivatives",
           "PhiDerivatives", "deformation_derivatives", "host_derivatives", "host_params", "inverse_derivatives",
           "phi_from"]


# --------------------------------------------------------------------------------------------- constants
#: The 20 ξ-derivative multi-indices of total order <= 3 in three directions, by order.
DERIV_MULTI: tuple[tuple[int, int, int], ...] = tuple(
    m for order in range(4) for m in sorted(
        ((a, b, c) for a, b, c in itertools.product(range(4), repeat=3) if a + b + c == order), reverse=True
    )
)
_MI = {m: i for i, m in enumerate(DERIV_MULTI)}


def _unit(*dirs: int) -> tuple[int, int, int]:
    m = [0, 0, 0]
    for d in dirs:
        m[d] += 1
    return (m[0], m[1], m[2])


# Index of the multi-index of ∂/∂ξ_a, ∂²/∂ξ_a∂ξ_b, ∂³/∂ξ_a∂ξ_b∂ξ_c in DERIV_MULTI (symmetric tables).
IDX1 = np.array([_MI[_unit(a)] for a in range(3)])
_IDX2 = np.array([[_MI[_unit(a, b)] for b in range(3)] for a in range(3)])
_IDX3 = np.array([[[_MI[_unit(a, b, c)] for c in range(3)] for b in range(3)] for a in range(3)])


def _expansion(idx: np.ndarray) -> np.ndarray:
    """0/1 matrix ``(3**order, 20)`` summing a full symmetric weight tensor onto unique multi-indices."""
    flat = idx.reshape(-1)
    out = np.zeros((len(flat), len(DERIV_MULTI)))
    out[np.arange(len(flat)), flat] = 1.0
    return out


EXP1, EXP2, EXP3 = _expansion(IDX1), _expansion(_IDX2), _expansion(_IDX3)


def _set_partitions(items: list[int]) -> list[list[list[int]]]:
    if not items:
        return [[]]
    first, rest = items[0], items[1:]
    out = []
    for p in _set_partitions(rest):
        out.append([[first]] + p)
        for i in range(len(p)):
            out.append(p[:i] + [[first] + p[i]] + p[i + 1 :])
    return out


def _bits(k: int) -> list[int]:
    return [d for d in range(3) if (k >> d) & 1]


#: For a label k (bitmask of derivative directions), its set partitions as tuples of block labels; the
#: chain rule (Faà di Bruno for distinct variables) has one term per partition.
PARTITIONS = {
    k: [tuple(sum(1 << d for d in block) for block in p) for p in _set_partitions(_bits(k))] for k in range(1, 8)
}
ORDER = {k: len(_bits(k)) for k in range(8)}


# --------------------------------------------------------------------------------------------- host derivatives
class HostDerivatives(NamedTuple):
    """ξ-derivatives of a host at material points, as full symmetric tensors (coordinate index first)."""

    value: Tensor  # (..., N, 3)
    first: Tensor  # (..., N, 3, 3)        [i, a]       ∂x_i/∂ξ_a
    second: Tensor  # (..., N, 3, 3, 3)    [i, a, b]
    third: Tensor  # (..., N, 3, 3, 3, 3)  [i, a, b, c]


class PhiDerivatives(NamedTuple):
    """The deformation map φ = x_def ∘ X_ref⁻¹ and its X-derivatives at material points."""

    value: Tensor  # (..., N, 3)            φ
    first: Tensor  # (..., N, 3, 3)         F[i, I] = ∂φ_i/∂X_I
    second: Tensor  # (..., N, 3, 3, 3)     ∇²φ[i, I, J]
    third: Tensor  # (..., N, 3, 3, 3, 3)   ∇³φ[i, I, J, K]


def _expand(D: Tensor) -> HostDerivatives:
    """``(..., N, 20, 3)`` derivatives in :data:`DERIV_MULTI` order to symmetric tensors."""
    dev = D.device
    x1 = D[..., torch.as_tensor(IDX1, device=dev), :]  # (..., N, 3a, 3i)
    x2 = D[..., torch.as_tensor(_IDX2, device=dev), :]  # (..., N, 3, 3, 3i)
    x3 = D[..., torch.as_tensor(_IDX3, device=dev), :]
    return HostDerivatives(D[..., 0, :], x1.movedim(-1, -2), x2.movedim(-1, -3), x3.movedim(-1, -4))


def host_derivatives(
    mesh: HermiteMesh, elements: Tensor, xi: Tensor, params: Tensor | None = None, chunk: int = 8192
) -> HostDerivatives:
    """Value and ξ-derivatives to third order of a 3-D mesh at material points.

    Args:
        mesh: a volume (3-D) mesh.
        elements: ``(N,)`` element indices; xi: ``(N, 3)``.
        params: optional ``(..., P, 3)`` parameters instead of ``mesh.params``.
        chunk: points per chunk (bounds memory).

    Returns:
        :class:`HostDerivatives` with batch shape of the parameters; equals
        ``mesh.evaluate(elements, xi, DERIV_MULTI)`` rearranged.
    """
    if mesh.dim != 3:
        raise MeshError(f"a host mesh must be a volume (3-D) mesh, got dimension {mesh.dim}")
    elements, xi = mesh.check_points(elements, xi)
    if elements.dim() != 1:
        raise MeshError(f"host material points must be shared by the batch: elements (N,), got {tuple(elements.shape)}")
    X = mesh.element_dofs(params)  # (..., E, L, 3)
    batch = X.shape[:-3]
    # Fold subjects and coordinates together: one batched matmul per chunk of points (as HermiteMesh.evaluate).
    Xf = X.movedim(-3, 0).movedim(-2, 1).reshape(mesh.n_elements, mesh.n_local, -1)  # (E, L, B*3)
    outs = [
        torch.bmm(hermite.tensor_basis(mesh.basis, xi[s : s + chunk], DERIV_MULTI), Xf[elements[s : s + chunk]])
        for s in range(0, len(elements), chunk)
    ]
    out = torch.cat(outs, 0) if outs else Xf.new_zeros(0, len(DERIV_MULTI), Xf.shape[-1])
    out = out.reshape(len(elements), len(DERIV_MULTI), -1, 3).permute(2, 0, 1, 3)
    return _expand(out.reshape(*batch, len(elements), len(DERIV_MULTI), 3))


def inverse_derivatives(ref: HostDerivatives) -> tuple[Tensor, Tensor, Tensor]:
    """G = X_ξ⁻¹ ``[a, I]``, ξ_XX ``[a, I, J]`` and ξ_XXX ``[a, I, J, K]`` of the reference inverse map.

    From X(ξ(X)) = X differentiated twice and three times:
    X_ξ ξ_IJ + X_ξξ[ξ_I, ξ_J] = 0 and X_ξ ξ_IJK + X_ξξ[ξ_IJ, ξ_K] (3 terms) + X_ξξξ[ξ_I, ξ_J, ξ_K] = 0.
    """
    G = torch.linalg.inv(ref.first)
    X2, X3 = ref.second, ref.third
    r2 = torch.einsum("...cbd,...bI,...dJ->...cIJ", X2, G, G)
    xi2 = -torch.einsum("...ac,...cIJ->...aIJ", G, r2)
    r3 = (
        torch.einsum("...cbd,...bIJ,...dK->...cIJK", X2, xi2, G)
        + torch.einsum("...cbd,...bIK,...dJ->...cIJK", X2, xi2, G)
        + torch.einsum("...cbd,...bJK,...dI->...cIJK", X2, xi2, G)
        + torch.einsum("...cbdf,...bI,...dJ,...fK->...cIJK", X3, G, G, G)
    )
    xi3 = -torch.einsum("...ac,...cIJK->...aIJK", G, r3)
    return G, xi2, xi3


def phi_from(dfm: HostDerivatives, G: Tensor, xi2: Tensor, xi3: Tensor) -> PhiDerivatives:
    x1, x2, x3 = dfm.first, dfm.second, dfm.third
    F = torch.einsum("...ia,...aI->...iI", x1, G)
    H = torch.einsum("...ia,...aIJ->...iIJ", x1, xi2) + torch.einsum("...iab,...aI,...bJ->...iIJ", x2, G, G)
    K = (
        torch.einsum("...ia,...aIJK->...iIJK", x1, xi3)
        + torch.einsum("...iab,...aIJ,...bK->...iIJK", x2, xi2, G)
        + torch.einsum("...iab,...aIK,...bJ->...iIJK", x2, xi2, G)
        + torch.einsum("...iab,...aJK,...bI->...iIJK", x2, xi2, G)
        + torch.einsum("...iabc,...aI,...bJ,...cK->...iIJK", x3, G, G, G)
    )
    return PhiDerivatives(dfm.value, F, H, K)


def deformation_derivatives(
    host_ref: HermiteMesh, host_def: HermiteMesh | Tensor, elements: Tensor, xi: Tensor
) -> PhiDerivatives:
    """φ, F = ∇φ, ∇²φ and ∇³φ of the host deformation at material points (e, ξ).

    φ_X = x_ξ G, φ_XX = x_ξ ξ_XX + x_ξξ[G, G], φ_XXX = x_ξ ξ_XXX + x_ξξ[ξ_XX, G] (3 terms) + x_ξξξ[G, G, G],
    with G = X_ξ⁻¹ and ξ_XX, ξ_XXX the reference inverse map's derivatives.

    Args:
        host_ref: reference host (unbatched); host_def: deformed host of the same topology, or its
            parameters ``(..., P, 3)``.
        elements: ``(N,)``; xi: ``(N, 3)``.

    Returns:
        :class:`PhiDerivatives` ``(..., N, 3)``, ``(..., N, 3, 3)``, ``(..., N, 3, 3, 3)``,
        ``(..., N, 3, 3, 3, 3)``.
    """
    u = host_params(host_ref, host_def)
    with torch.no_grad():
        inv = inverse_derivatives(host_derivatives(host_ref, elements, xi))
    return phi_from(host_derivatives(host_ref, elements, xi, params=u), *inv)


def host_params(host_ref: HermiteMesh, host_def: HermiteMesh | Tensor) -> Tensor:
    if isinstance(host_def, HermiteMesh):
        host_ref.check_same_topology(host_def, "reference and deformed hosts")
        u = host_def.params
    elif isinstance(host_def, Tensor):
        u = host_def
    else:
        raise MeshError(f"a deformed host must be a HermiteMesh or a (..., P, 3) tensor, got {type(host_def).__name__}")
    check_shape("deformed host parameters", u, (..., host_ref.n_params, 3))
    if u.dtype != host_ref.dtype or u.device != host_ref.device:
        raise MeshError(
            f"deformed host is {u.dtype} on {u.device}, the embedding was built for {host_ref.dtype} on "
            f"{host_ref.device}: embed on the device and dtype you transfer with"
        )
    return u
