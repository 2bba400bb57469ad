"""One-dimensional bases, their tensor products and Gauss rules.

Conventions (``docs/design.md#mesh-conventions``): cubic Hermite on ξ ∈ [0, 1] with

    ψ⁰₁ = 1 − 3ξ² + 2ξ³,  ψ¹₁ = ξ(ξ − 1)²,  ψ⁰₂ = ξ²(3 − 2ξ),  ψ¹₂ = ξ²(ξ − 1),

local nodes numbered n = i₁ + 2 i₂ + 4 i₃ (ξ₁ fastest) and nodal value labels k = k₁ + 2 k₂ + 4 k₃ (value,
d/ds1, d/ds2, d2/ds1ds2, d/ds3, d2/ds1ds3, d2/ds2ds3, d3/ds1ds2ds3). Element-local DOFs are node-major:
local DOF ``n * n_labels + k``. Linear Lagrange directions carry only k = 0.

This module imports torch and numpy only. Its checks raise plain ValueError on purpose: they are programming
asserts of the math kernel (callers such as :class:`~facemorph.mesh.HermiteMesh` validate what a user gives,
with :class:`~facemorph.errors.MeshError`, before it gets here).
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor

__all__ = [
    "BASIS_KINDS",
    "LABEL_NAMES",
    "hermite_1d",
    "lagrange_1d",
    "basis_1d",
    "label_multi_indices",
    "tensor_basis",
    "gauss_legendre",
    "gauss_rule",
]

#: 1-D basis kinds understood by facemorph, with their EX names.
BASIS_KINDS = {"hermite": "c.Hermite", "linear": "l.Lagrange"}

#: Zinc's nodal value labels, indexed by k = k₁ + 2k₂ + 4k₃.
LABEL_NAMES = (
    "value",
    "d/ds1",
    "d/ds2",
    "d2/ds1ds2",
    "d/ds3",
    "d2/ds1ds3",
    "d2/ds2ds3",
    "d3/ds1ds2ds3",
)


def hermite_1d(xi: Tensor, order: int = 0) -> Tensor:
    """Cubic Hermite functions and their ``order``-th derivative in ξ.

    Args:
        xi: ``(...)`` local coordinates (any values; no clamping).
        order: derivative order, ``0 <= order``; orders above 3 are zero.

    Returns:
        ``(..., 2, 2)`` tensor indexed ``[node i, label k]``: ``[0, 0] = ψ⁰₁``, ``[0, 1] = ψ¹₁``,
        ``[1, 0] = ψ⁰₂``, ``[1, 1] = ψ¹₂``.

    Example:
        >>> hermite_1d(torch.tensor([0.0, 1.0]))[..., 0, 0]
        tensor([1., 0.])
    """
    if order < 0:
        raise ValueError(f"derivative order must be >= 0, got {order}")
    x = xi
    one = torch.ones_like(x)
    zero = torch.zeros_like(x)
    if order == 0:
        f = (1 - 3 * x**2 + 2 * x**3, x * (x - 1) ** 2, x**2 * (3 - 2 * x), x**2 * (x - 1))
    elif order == 1:
        f = (6 * x**2 - 6 * x, 3 * x**2 - 4 * x + 1, 6 * x - 6 * x**2, 3 * x**2 - 2 * x)
    elif order == 2:
        f = (12 * x - 6, 6 * x - 4, 6 - 12 * x, 6 * x - 2)
    elif order == 3:
        f = (12 * one, 6 * one, -12 * one, 6 * one)
    else:
        f = (zero, zero, zero, zero)
    return torch.stack(f, dim=-1).reshape(*x.shape, 2, 2)


def lagrange_1d(xi: Tensor, order: int = 0) -> Tensor:
    """Linear Lagrange functions ``(1 − ξ, ξ)`` and their derivatives; ``(..., 2, 1)``."""
    if order < 0:
        raise ValueError(f"derivative order must be >= 0, got {order}")
    x = xi
    if order == 0:
        f = (1 - x, x)
    elif order == 1:
        f = (-torch.ones_like(x), torch.ones_like(x))
    else:
        f = (torch.zeros_like(x), torch.zeros_like(x))
    return torch.stack(f, dim=-1).reshape(*x.shape, 2, 1)


def basis_1d(kind: str, xi: Tensor, order: int = 0) -> Tensor:
    """Dispatch on ``kind`` (``"hermite"`` or ``"linear"``); returns ``(..., 2, n_labels_1d)``."""
    if kind == "hermite":
        return hermite_1d(xi, order)
    if kind == "linear":
        return lagrange_1d(xi, order)
    raise ValueError(f"unknown basis kind {kind!r}; expected one of {sorted(BASIS_KINDS)}")


def _labels_per_dir(kind: str) -> int:
    if kind not in BASIS_KINDS:
        raise ValueError(f"unknown basis kind {kind!r}; expected one of {sorted(BASIS_KINDS)}")
    return 2 if kind == "hermite" else 1


_LABELS: dict[tuple[str, ...], tuple[tuple[int, ...], ...]] = {}


def label_multi_indices(basis: tuple[str, ...]) -> tuple[tuple[int, ...], ...]:
    """Derivative multi-indices (k₁, k₂, k₃) of a node's labels, in element-local order.

    For a tricubic Hermite basis these are the 8 labels of ``LABEL_NAMES``; for trilinear only ``(0, 0, 0)``;
    for a mixed basis (``hermite, hermite, linear``) the Hermite directions' labels with ξ₁ fastest.
    (Cached in a plain dict: torch.compile traces through it, not through ``functools.lru_cache``.)
    """
    basis = tuple(basis)
    if basis not in _LABELS:
        per = [range(_labels_per_dir(k)) for k in basis]
        # itertools.product varies the last factor fastest; reverse so that direction 1 is fastest.
        _LABELS[basis] = tuple(tuple(reversed(t)) for t in itertools.product(*reversed(per)))
    return _LABELS[basis]


def label_index(multi: Sequence[int]) -> int:
    """Zinc label index k = k₁ + 2k₂ + 4k₃ of a derivative multi-index (padded with zeros to 3)."""
    return int(sum(int(k) << d for d, k in enumerate(multi)))


def tensor_basis(
    basis: Sequence[str], xi: Tensor, derivs: Sequence[Sequence[int]] | None = None
) -> Tensor:
    """Tensor-product basis functions (and ξ-derivatives) at local coordinates.

    Args:
        basis: one kind per ξ direction, e.g. ``("hermite",) * 3``.
        xi: ``(..., d)`` local coordinates, ``d = len(basis)``.
        derivs: derivative multi-indices ``(a₁, ..., a_d)``, each ``a_i >= 0``; default value only.

    Returns:
        ``(..., M, L)`` with ``M = len(derivs)`` and ``L = 2**d * n_labels`` element-local DOFs in
        node-major order (local DOF ``n * n_labels + k``).

    Example:
        >>> b = tensor_basis(("hermite",) * 3, torch.rand(5, 3, dtype=torch.float64), [(0, 0, 0), (1, 0, 0)])
        >>> b.shape
        torch.Size([5, 2, 64])
    """
    basis = tuple(basis)
    d = len(basis)
    if xi.shape[-1] != d:
        raise ValueError(f"xi has last dimension {xi.shape[-1]}, expected {d} for basis {basis}")
    if derivs is None:
        derivs = [(0,) * d]
    out = []
    for a in derivs:
        if len(a) != d:
            raise ValueError(f"derivative multi-index {tuple(a)} has length {len(a)}, expected {d}")
        f = [basis_1d(kind, xi[..., i], int(a[i])) for i, kind in enumerate(basis)]
        out.append(_outer(f))
    return torch.stack(out, dim=-2)


def _outer(f: list[Tensor]) -> Tensor:
    """Tensor product of per-direction ``(..., 2, K_i)`` factors to ``(..., L)`` in node-major order."""
    batch = f[0].shape[:-2]
    if len(f) == 1:
        return f[0].reshape(*batch, -1)
    if len(f) == 2:
        # [..., i2, i1, k2, k1]: reshaping puts i1 and k1 fastest.
        t = torch.einsum("...ak,...bl->...balk", f[0], f[1])
    elif len(f) == 3:
        t = torch.einsum("...ak,...bl,...cm->...cbamlk", f[0], f[1], f[2])
    else:
        raise ValueError(f"only 1, 2 or 3 dimensions are supported, got {len(f)}")
    n_nodes = 2 ** len(f)
    return t.reshape(*batch, n_nodes, -1).reshape(*batch, -1)


def gauss_legendre(n: int, dtype: torch.dtype = torch.float64, device=None) -> tuple[Tensor, Tensor]:
    """``n``-point Gauss–Legendre rule on [0, 1]: points ``(n,)`` and weights ``(n,)`` summing to 1."""
    if n < 1:
        raise ValueError(f"Gauss rule needs n >= 1 points, got {n}")
    x, w = np.polynomial.legendre.leggauss(n)
    return (
        torch.as_tensor((x + 1) / 2, dtype=dtype, device=device),
        torch.as_tensor(w / 2, dtype=dtype, device=device),
    )


def gauss_rule(dim: int, n: int = 5, dtype: torch.dtype = torch.float64, device=None) -> tuple[Tensor, Tensor]:
    """Tensor Gauss rule on [0, 1]^dim: points ``(n**dim, dim)`` (ξ₁ fastest) and weights ``(n**dim,)``.

    The 5-point rule integrates polynomials of degree 9 per direction exactly; det(∂x/∂ξ) of a tricubic
    Hermite element has degree 8 per direction, so element volumes are exact to rounding.
    """
    x, w = gauss_legendre(n, dtype, device)
    grids = torch.meshgrid(*([x] * dim), indexing="ij")  # grids[i] varies along axis i
    pts = torch.stack([g.permute(*reversed(range(dim))).reshape(-1) for g in grids], dim=-1)
    wg = torch.meshgrid(*([w] * dim), indexing="ij")
    wts = torch.ones_like(pts[:, 0])
    for g in wg:
        wts = wts * g.permute(*reversed(range(dim))).reshape(-1)
    return pts, wts
