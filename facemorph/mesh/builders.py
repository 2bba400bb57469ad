"""Meshes for tests and examples: boxes, curved thick shells, structured maps, and trilinear hex meshes.

Structured meshes come from a smooth map φ: [0, 1]³ → R³ of "grid coordinates" s; nodal values and all
Hermite derivatives are φ's exact partial derivatives (forward-mode autodiff), scaled by the element widths
in s, so the meshes have analytic derivatives. This module imports torch and numpy only.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np
import torch
from torch import Tensor

from ..errors import MeshError
from . import hermite
from .hermite_mesh import HermiteMesh
from .parts import MeshGroup

__all__ = [
    "structured_mesh",
    "box_mesh",
    "shell_mesh",
    "shell_volume",
    "shell_map",
    "hermite_from_hexahedra",
    "LABEL_MULTI_3D",
]

LABEL_MULTI_3D = hermite.label_multi_indices(("hermite",) * 3)


def _derivatives(phi: Callable[[Tensor], Tensor], s: Tensor, multis: Sequence[tuple[int, ...]]) -> Tensor:
    """Mixed partial derivatives of φ at points ``s`` ``(N, d)``: ``(N, len(multis), 3)``.

    Computed with nested forward-mode autodiff, one multi-index at a time (orders ≤ 1 per direction).
    """
    out = []
    for m in multis:
        f = phi
        for d, k in enumerate(m):
            for _ in range(k):
                f = _partial(f, d)
        out.append(f(s))
    return torch.stack(out, 1)


def _partial(f: Callable[[Tensor], Tensor], d: int) -> Callable[[Tensor], Tensor]:
    def g(s: Tensor) -> Tensor:
        t = torch.zeros_like(s)
        t[..., d] = 1
        return torch.func.jvp(f, (s,), (t,))[1]

    return g


def structured_mesh(
    phi: Callable[[Tensor], Tensor],
    shape: Sequence[int],
    basis: str = "hermite",
    dtype: torch.dtype = torch.float64,
    device=None,
    groups: bool = True,
) -> HermiteMesh:
    """A structured mesh of ``shape = (n1, n2, n3)`` elements (or ``(n1, n2)`` for a surface) over φ.

    Args:
        phi: maps grid coordinates ``(N, d)`` in [0, 1]^d to positions ``(N, 3)`` (mm); must be smooth and
            written in torch so that its derivatives can be taken.
        shape: elements per direction.
        basis: ``"hermite"`` (nodal derivatives = φ's partials × element widths) or ``"linear"``.

    Groups made (volume meshes): ``xi1_0``, ``xi1_1``, ``xi2_0``, ``xi2_1``, ``xi3_0``, ``xi3_1`` (the six
    sides, with faces and nodes) and ``all``.
    """
    shape = tuple(int(n) for n in shape)
    dim = len(shape)
    if dim not in (2, 3) or min(shape) < 1:
        raise MeshError(f"shape must be 2 or 3 positive element counts, got {shape}")
    bas = (basis,) * dim
    multis = hermite.label_multi_indices(bas)
    nl = len(multis)
    npd = [n + 1 for n in shape]
    # Node grid, direction 1 fastest.
    axes = [torch.linspace(0, 1, n, dtype=dtype, device=device) for n in npd]
    mesh_axes = torch.meshgrid(*reversed(axes), indexing="ij")
    s = torch.stack([g.reshape(-1) for g in reversed(mesh_axes)], -1)  # (Nn, dim)
    vals = _derivatives(phi, s, multis)  # (Nn, nl, 3)
    widths = torch.tensor([1.0 / n for n in shape], dtype=dtype, device=device)
    scale = torch.stack([torch.prod(widths ** torch.tensor(m, dtype=dtype, device=device)) for m in multis])
    params = (vals * scale[None, :, None]).reshape(-1, 3).detach()
    Nn = s.shape[0]
    strides = np.cumprod([1] + npd[:-1])
    # Elements, direction 1 fastest.
    ecoords = np.stack(np.meshgrid(*[np.arange(n) for n in reversed(shape)], indexing="ij"), -1).reshape(-1, dim)[:, ::-1]
    loc = np.array([[(n >> d) & 1 for d in range(dim)] for n in range(2**dim)])  # (2^dim, dim)
    enodes = ((ecoords[:, None, :] + loc[None]) * strides).sum(-1)  # (E, 2^dim)
    dof_index = (enodes[:, :, None] * nl + np.arange(nl)[None, None]).reshape(len(enodes), -1)
    dof_coef = np.ones_like(dof_index, dtype=np.float64)
    gr: dict[str, MeshGroup] = {}
    if groups and dim == 3:
        for d in range(3):
            for v in (0, 1):
                sel = np.nonzero(ecoords[:, d] == (0 if v == 0 else shape[d] - 1))[0]
                f = 2 * d + v + 1
                nodes = np.unique(enodes[sel][:, [n for n in range(8) if (n >> d) & 1 == v]])
                gr[f"xi{d + 1}_{v}"] = MeshGroup(elements=sel, faces=np.stack([sel, np.full_like(sel, f)], 1), nodes=nodes)
        gr["all"] = MeshGroup(elements=np.arange(len(enodes)), nodes=np.arange(Nn))
    return HermiteMesh(
        params,
        bas,
        dof_index,
        torch.as_tensor(dof_coef, dtype=dtype),
        enodes,
        param_node=np.repeat(np.arange(Nn), nl),
        param_label=np.tile([hermite.label_index(m) for m in multis], Nn),
        groups=gr,
    )


def box_mesh(
    shape: Sequence[int] = (2, 2, 2),
    size: Sequence[float] = (1.0, 1.0, 1.0),
    origin: Sequence[float] = (0.0, 0.0, 0.0),
    basis: str = "hermite",
    dtype: torch.dtype = torch.float64,
    device=None,
) -> HermiteMesh:
    """An axis-aligned box of ``shape`` elements, ``size`` mm, corner at ``origin``.

    Example:
        >>> float(box_mesh((2, 1, 1), size=(2.0, 1.0, 1.0)).volume())
        2.0
    """
    o = torch.tensor(origin, dtype=dtype, device=device)
    sz = torch.tensor(size, dtype=dtype, device=device)
    return structured_mesh(lambda s: o + s * sz, shape, basis, dtype, device)


def shell_map(
    radius: float = 100.0,
    thickness: float = 15.0,
    azimuth: tuple[float, float] = (-1.0, 1.0),
    elevation: tuple[float, float] = (-0.6, 0.6),
    center: Sequence[float] = (0.0, 0.0, 0.0),
) -> Callable[[Tensor], Tensor]:
    """The map of a spherical thick-shell patch (a face-like patch looking along +y).

    ``s₁`` runs over azimuth (radians), ``s₂`` over elevation, ``s₃`` from the inner surface
    (``radius − thickness``) to the outer surface (``radius``). Right-handed: det ∂φ/∂s > 0.
    """
    a0, a1 = azimuth
    e0, e1 = elevation
    r_in = radius - thickness

    def phi(s: Tensor) -> Tensor:
        c = torch.as_tensor(center, dtype=s.dtype, device=s.device)
        th = a0 + (a1 - a0) * s[..., 0]
        el = e0 + (e1 - e0) * s[..., 1]
        r = r_in + thickness * s[..., 2]
        # Azimuth increases from +x towards... chosen so that (s1, s2, s3) is right-handed.
        x = -r * torch.cos(el) * torch.sin(th)
        y = r * torch.cos(el) * torch.cos(th)
        z = r * torch.sin(el)
        return torch.stack([x, y, z], -1) + c

    return phi


def shell_volume(
    radius: float = 100.0,
    thickness: float = 15.0,
    azimuth: tuple[float, float] = (-1.0, 1.0),
    elevation: tuple[float, float] = (-0.6, 0.6),
) -> float:
    """Analytic volume of :func:`shell_map`'s patch: (R³ − r³)/3 · Δθ · (sin e₁ − sin e₀)."""
    r_in = radius - thickness
    return (radius**3 - r_in**3) / 3 * (azimuth[1] - azimuth[0]) * (math.sin(elevation[1]) - math.sin(elevation[0]))


def shell_mesh(
    shape: Sequence[int] = (8, 6, 1),
    radius: float = 100.0,
    thickness: float = 15.0,
    azimuth: tuple[float, float] = (-1.0, 1.0),
    elevation: tuple[float, float] = (-0.6, 0.6),
    center: Sequence[float] = (0.0, 0.0, 0.0),
    basis: str = "hermite",
    dtype: torch.dtype = torch.float64,
    device=None,
) -> HermiteMesh:
    """A curved thick shell (face-like patch) with analytic nodal derivatives.

    Groups: the structured sides, plus ``skin`` (outer surface, face 6, ξ₃ = 1) and ``deep`` (inner surface,
    face 5, ξ₃ = 0).
    """
    m = structured_mesh(shell_map(radius, thickness, azimuth, elevation, center), shape, basis, dtype, device)
    m.groups["skin"] = m.groups["xi3_1"]
    m.groups["deep"] = m.groups["xi3_0"]
    return m


def hermite_from_hexahedra(
    points,
    hexahedra,
    dtype: torch.dtype = torch.float64,
    node_ids=None,
    element_ids=None,
    groups: dict[str, MeshGroup] | None = None,
) -> HermiteMesh:
    """A tricubic Hermite mesh from a trilinear hexahedral mesh, with estimated nodal derivatives.

    Args:
        points: ``(Nn, 3)`` node positions.
        hexahedra: ``(E, 8)`` node indices in Zinc local order (n = i₁ + 2i₂ + 4i₃; *not* VTK order).

    Derivatives are averages over the elements at a node of the edge differences in each ξ direction (and
    the mixed differences for cross derivatives), which reproduces a trilinear map exactly on a regular grid.
    Elements must share a consistent ξ orientation at shared nodes; where two elements' edge vectors at a
    node point in opposite directions, :class:`MeshError` is raised.
    """
    X = torch.as_tensor(np.asarray(points), dtype=dtype)
    H = np.asarray(hexahedra, dtype=np.int64)
    if X.dim() != 2 or X.shape[1] != 3 or H.ndim != 2 or H.shape[1] != 8:
        raise MeshError(f"points must be (N, 3) and hexahedra (E, 8); got {tuple(X.shape)}, {H.shape}")
    Nn, E = X.shape[0], H.shape[0]
    if H.min() < 0 or H.max() >= Nn:
        raise MeshError("hexahedra refer to nodes out of range")
    Xn = X[torch.as_tensor(H)]  # (E, 8, 3)
    loc = np.array([[(n >> d) & 1 for d in range(3)] for n in range(8)])
    est = torch.zeros(E, 8, 8, 3, dtype=dtype)
    est[:, :, 0] = Xn
    for k, m in enumerate(LABEL_MULTI_3D):
        if k == 0:
            continue
        dirs = [d for d in range(3) if m[d]]
        for n in range(8):
            # Finite difference over the sub-cube spanned by dirs that contains local node n.
            acc = torch.zeros(E, 3, dtype=dtype)
            base = [loc[n][d] for d in range(3)]
            for corner in range(2 ** len(dirs)):
                c = list(base)
                sign = 1.0
                for j, d in enumerate(dirs):
                    bit = (corner >> j) & 1
                    c[d] = bit
                    sign *= 1.0 if bit else -1.0
                acc = acc + sign * Xn[:, c[0] + 2 * c[1] + 4 * c[2]]
            est[:, n, k] = acc
    # Average per (node, label), checking orientation consistency of first derivatives.
    flat_nodes = torch.as_tensor(H.reshape(-1))
    sums = torch.zeros(Nn, 8, 3, dtype=dtype).index_add_(0, flat_nodes, est.reshape(E * 8, 8, 3))
    counts = torch.zeros(Nn, dtype=dtype).index_add_(0, flat_nodes, torch.ones(E * 8, dtype=dtype))
    avg = sums / counts.clamp(min=1)[:, None, None]
    for k in (1, 2, 4):
        dots = (est.reshape(E * 8, 8, 3)[:, k] * avg[flat_nodes, k]).sum(-1)
        if bool((dots <= 0).any()):
            bad = np.unique(H.reshape(-1)[(dots <= 0).numpy()])
            raise MeshError(
                f"inconsistent xi orientation at {len(bad)} node(s) (indices {bad[:10].tolist()}): elements "
                "disagree on the direction of a first derivative"
            )
    dof_index = (H[:, :, None] * 8 + np.arange(8)[None, None]).reshape(E, 64)
    return HermiteMesh(
        avg.reshape(-1, 3),
        ("hermite",) * 3,
        dof_index,
        torch.ones(E, 64, dtype=dtype),
        H,
        node_ids=node_ids,
        element_ids=element_ids,
        groups=groups,
    )
