"""Host-mesh transfer: carry a host mesh's deformation into embedded (slave) meshes, points and surfaces.

The slave's points (nodes of a slave :class:`~facemorph.mesh.HermiteMesh`, points of a point set, vertices
of a triangle mesh) get material coordinates (e, ξ) in the *reference* host once (``DESIGN.md`` §7). With
the host's deformation map φ(X) = x_def(e, ξ(X)) every slave nodal parameter is a derivative of the slave's
nodal chart s ↦ X(s) pushed through φ (chain rule to third order):

    x′ = φ(X),  ∂x′/∂s_i = F t_i,  ∂²x′/∂s_i∂s_j = F c_ij + ∇²φ[t_i, t_j],
    ∂³x′/∂s₁∂s₂∂s₃ = F d + ∇²φ[c₁₂, t₃] + ∇²φ[c₁₃, t₂] + ∇²φ[c₂₃, t₁] + ∇³φ[t₁, t₂, t₃],

with F = ∇φ and t, c, d the slave's reference first, second (cross) and third nodal derivatives.

**Why it is one fixed matrix.** Compose through ξ instead of X: the slave's chart seen in host element
coordinates, s ↦ ξ(X(s)), depends on the reference only, and its derivatives η_i = ∂ξ/∂s_i,
η_ij, η_123 follow from the reference host's ξ-derivatives by the same chain rule solved for the unknowns
(``η_i = G t_i``, ``η_ij = G (c_ij − X_ξξ[η_i, η_j])``, ..., G = X_ξ⁻¹). Then

    ∂²x′/∂s_i∂s_j = x_ξ η_ij + x_ξξ[η_i, η_j]

and so on: every transferred parameter is a *fixed* combination of the deformed host's ξ-derivatives (to
third order) at a fixed ξ, which are themselves fixed basis rows times the host parameters. So the whole
transfer is one sparse matrix, ``slave_params = T @ host_params`` (per coordinate), built once by
:func:`embed` and applied per deformed host (any batch of subjects, differentiable for free).
:meth:`Embedded.transfer` with ``method="direct"`` evaluates the X-space formulas above instead (∇φ, ∇²φ,
∇³φ from :func:`deformation_derivatives`): an independent path to test the matrix against.

**Slave parameter rows** are (node, label k, version). Label 0 is the position; labels 1, 2, 4 are first
derivatives; 3, 5, 6 second cross derivatives; 7 the third. A derivative row of version v uses the node's
lower-order rows of the labels it is made of (d2/ds1ds2 uses d/ds1 and d/ds2) *of the same version v where
the node has one, else of version 1*; likewise the position of version v, else version 1. The slave's DOF
map (versions, scale factors, general maps), groups, ids and markers are untouched: only its parameters
change. This treats nodal derivatives as derivatives of one nodal chart per version, which is exact when the
elements use them consistently (scale factor of a cross derivative = product of its directions' scale
factors, as Zinc and scaffoldmaker write them). A cross-derivative label that a slave maps to ``zero`` has
no parameter and stays zero, so such a slave is carried to first order there.

**At a host element boundary** the host is only C¹: F is continuous but ∇²φ, ∇³φ are one-sided, taken in
the element the embedding picked. Points embedded with a residual (``outside="nearest"``) are carried as
φ(X̂) + F (X − X̂) with X̂ their nearest host point.

This module imports torch and numpy only.

Example:
    >>> from facemorph.builders import box_mesh
    >>> host = box_mesh((1, 1, 1), size=(10.0, 10.0, 10.0))
    >>> pts = torch.tensor([[2.0, 3.0, 4.0]], dtype=torch.float64)
    >>> emb = embed(host, pts, elements=torch.tensor([0]), xi=pts / 10)
    >>> moved = host.with_params(host.params * 2)  # x -> 2x
    >>> emb.transfer(moved).round(decimals=10)
    tensor([[4., 6., 8.]], dtype=torch.float64)
"""

from __future__ import annotations

import contextlib
import itertools
import warnings
from typing import Mapping, NamedTuple, Union

import numpy as np
import torch
from torch import Tensor

from . import errors, hermite
from .errors import MeshError
from .mesh import HermiteMesh

__all__ = [
    "embed",
    "embed_many",
    "Embedded",
    "EmbeddedSet",
    "TriangleSurface",
    "HostDerivatives",
    "PhiDerivatives",
    "host_derivatives",
    "deformation_derivatives",
    "DERIV_MULTI",
]

# --------------------------------------------------------------------------------------------- constants
#: The 20 ξ-derivative multi-indices of total order <= 3 in three directions, by order.
DERIV_MULTI: tuple[tuple[int, int, int], ...] = tuple(
    m for order in range(4) for m in sorted(
        (m for m in itertools.product(range(4), repeat=3) if sum(m) == order), reverse=True
    )
)
_MI = {m: i for i, m in enumerate(DERIV_MULTI)}


def _unit(*dirs: int) -> tuple[int, int, int]:
    m = [0, 0, 0]
    for d in dirs:
        m[d] += 1
    return tuple(m)


# Index of the multi-index of ∂/∂ξ_a, ∂²/∂ξ_a∂ξ_b, ∂³/∂ξ_a∂ξ_b∂ξ_c in DERIV_MULTI (symmetric tables).
_IDX1 = np.array([_MI[_unit(a)] for a in range(3)])
_IDX2 = np.array([[_MI[_unit(a, b)] for b in range(3)] for a in range(3)])
_IDX3 = np.array([[[_MI[_unit(a, b, c)] for c in range(3)] for b in range(3)] for a in range(3)])


def _expansion(idx: np.ndarray) -> np.ndarray:
    """0/1 matrix ``(3**order, 20)`` summing a full symmetric weight tensor onto unique multi-indices."""
    flat = idx.reshape(-1)
    out = np.zeros((len(flat), len(DERIV_MULTI)))
    out[np.arange(len(flat)), flat] = 1.0
    return out


_EXP1, _EXP2, _EXP3 = _expansion(_IDX1), _expansion(_IDX2), _expansion(_IDX3)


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
_PARTITIONS = {
    k: [tuple(sum(1 << d for d in block) for block in p) for p in _set_partitions(_bits(k))] for k in range(1, 8)
}
_ORDER = {k: len(_bits(k)) for k in range(8)}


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
    x1 = D[..., torch.as_tensor(_IDX1, device=dev), :]  # (..., N, 3a, 3i)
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


def _inverse_derivatives(ref: HostDerivatives) -> tuple[Tensor, Tensor, Tensor]:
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


def _phi_from(dfm: HostDerivatives, G: Tensor, xi2: Tensor, xi3: Tensor) -> PhiDerivatives:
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
    u = _host_params(host_ref, host_def)
    with torch.no_grad():
        inv = _inverse_derivatives(host_derivatives(host_ref, elements, xi))
    return _phi_from(host_derivatives(host_ref, elements, xi, params=u), *inv)


# --------------------------------------------------------------------------------------------- helpers
def _host_params(host_ref: HermiteMesh, host_def: HermiteMesh | Tensor) -> Tensor:
    if isinstance(host_def, HermiteMesh):
        host_ref.check_same_topology(host_def, "reference and deformed hosts")
        u = host_def.params
    elif isinstance(host_def, Tensor):
        u = host_def
    else:
        raise MeshError(f"a deformed host must be a HermiteMesh or a (..., P, 3) tensor, got {type(host_def).__name__}")
    if u.dim() < 2 or u.shape[-2:] != (host_ref.n_params, 3):
        raise MeshError(f"deformed host parameters must have shape (..., {host_ref.n_params}, 3), got {tuple(u.shape)}")
    if u.dtype != host_ref.dtype or u.device != host_ref.device:
        raise MeshError(
            f"deformed host is {u.dtype} on {u.device}, the embedding was built for {host_ref.dtype} on "
            f"{host_ref.device}: embed on the device and dtype you transfer with"
        )
    return u


class _SparseApply(torch.autograd.Function):
    """``T @ U`` for a fixed sparse CSR ``T`` with its transpose kept, so that backward is ``Tᵀ @ G``.

    (torch's own CSR backward builds the transpose every call, ~50x slower than the forward.)
    """

    @staticmethod
    def forward(ctx, U: Tensor, T: Tensor, Tt: Tensor) -> Tensor:
        ctx.mats = (T, Tt)
        return T @ U

    @staticmethod
    def backward(ctx, g: Tensor):
        T, Tt = ctx.mats
        return _SparseApply.apply(g, Tt, T), None, None


def _apply_matrix(T: Tensor, Tt: Tensor, u: Tensor) -> Tensor:
    """``(..., P, 3)`` -> ``(..., R, 3)``: one sparse product for all subjects and coordinates."""
    batch = u.shape[:-2]
    U = u.movedim(-2, 0).reshape(u.shape[-2], -1)  # (P, B*3)
    out = _SparseApply.apply(U, T, Tt) if torch.is_grad_enabled() and u.requires_grad else T @ U
    return out.reshape(T.shape[0], *batch, 3).movedim(0, -2)


def _OutsideHostError(message: str, indices) -> MeshError:
    """``facemorph.errors.OutsideHostError`` (a MeshError) for slave points outside the host."""
    cls = getattr(errors, "OutsideHostError", None)
    return cls(message, indices=indices) if cls is not None else MeshError(message)


def _default_residual_tol(host: HermiteMesh) -> float:
    """``max(1e-10, 1000 eps)`` × the extent of the host's nodes (``embed_points``' default, near enough)."""
    pos = host.params[torch.as_tensor(host.param_label == 0, device=host.device)]
    extent = float((pos.amax(0) - pos.amin(0)).norm()) if len(pos) else 1.0
    return max(1e-10, 1000 * torch.finfo(host.dtype).eps) * max(extent, 1.0)


def _csr_transpose(T: Tensor) -> Tensor:
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Sparse CSR tensor support is in beta")
        return T.t().to_sparse_csr()


def _csr_from_rows(cols: Tensor, vals: Tensor, n_cols: int) -> Tensor:
    """CSR ``(R, n_cols)`` from ``K`` (column, value) pairs per row ``(R, K)``: duplicates summed, zeros dropped.

    Sorting within rows (small, K = 64 for a tricubic host) instead of coalescing one global COO is
    several times faster for millions of entries.
    """
    R, K = cols.shape
    dev = cols.device
    cols, perm = cols.sort(dim=1)
    vals = vals.gather(1, perm)
    new = torch.ones_like(cols, dtype=torch.bool)
    new[:, 1:] = cols[:, 1:] != cols[:, :-1]
    new = new.reshape(-1)
    gid = new.cumsum(0) - 1
    v = vals.new_zeros(int(new.sum())).index_add_(0, gid, vals.reshape(-1))
    c = cols.reshape(-1)[new]
    r = torch.arange(R, device=dev).repeat_interleave(K)[new]
    keep = v != 0
    v, c, r = v[keep], c[keep], r[keep]
    crow = torch.zeros(R + 1, dtype=torch.long, device=dev)
    crow[1:] = torch.bincount(r, minlength=R).cumsum(0)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Sparse CSR tensor support is in beta")
        return torch.sparse_csr_tensor(crow, c, v, (R, n_cols), check_invariants=False)


class TriangleSurface(NamedTuple):
    """A triangle mesh carried by the host: vertices ``(..., V, 3)``, faces ``(T, 3)``, unit normals or None."""

    vertices: Tensor
    faces: object
    normals: Tensor | None = None


Slave = Union[HermiteMesh, Tensor, TriangleSurface, tuple]


class _Rows(NamedTuple):
    """Structure of a slave's parameter rows: their embedded point, label, and lower-order rows."""

    point: np.ndarray  # (R,) index of the embedded point (position row) each row belongs to
    label: np.ndarray  # (R,) label bitmask k
    sub: np.ndarray  # (R, 8) row of label b ⊂ k (same node; version v, else 1) for b = 1..7; -1 if none
    pos_rows: np.ndarray  # (N,) row of each embedded point's position


def _mesh_rows(slave: HermiteMesh) -> _Rows:
    """Resolve every slave parameter row's point and lower-order rows (versions: same, else version 1)."""
    node, label, version = slave.param_node, slave.param_label, slave.param_version
    if np.any(label < 0) or np.any(label > 7):
        raise MeshError("slave parameter labels must be 0..7")
    V = int(version.max()) + 1 if len(version) else 1
    keys = (node * 8 + label) * V + version
    order = np.argsort(keys, kind="stable")
    skeys = keys[order]
    if len(skeys) > 1 and np.any(skeys[1:] == skeys[:-1]):
        raise MeshError("slave has duplicate (node, label, version) parameter rows")

    def lookup(n: np.ndarray, k: np.ndarray | int, v: np.ndarray) -> np.ndarray:
        res = np.full(len(n), -1, dtype=np.int64)
        for vv in (v, np.ones_like(v)):
            q = (n * 8 + k) * V + vv
            pos = np.searchsorted(skeys, q).clip(0, max(len(skeys) - 1, 0))
            hit = (res < 0) & (skeys[pos] == q) if len(skeys) else np.zeros(len(n), bool)
            res[hit] = order[pos[hit]]
        return res

    pos_rows = np.nonzero(label == 0)[0]
    point_of_row = np.full(slave.n_params, -1, dtype=np.int64)
    point_of_row[pos_rows] = np.arange(len(pos_rows))
    prow = lookup(node, 0, version)
    if np.any(prow < 0):
        bad = np.unique(slave.node_ids[node[prow < 0]])
        raise MeshError(f"slave node(s) {bad[:10].tolist()} have derivative rows but no position (value) row")
    sub = np.full((slave.n_params, 8), -1, dtype=np.int64)
    for b in range(1, 8):
        need = (label & b) == b
        need &= label != b
        if not need.any():
            continue
        r = np.nonzero(need)[0]
        sub[r, b] = lookup(node[r], b, version[r])
        missing = r[sub[r, b] < 0]
        if len(missing):
            i = missing[0]
            raise MeshError(
                f"slave node {int(slave.node_ids[node[i]])}: {hermite.LABEL_NAMES[label[i]]} (version "
                f"{int(version[i])}) needs {hermite.LABEL_NAMES[b]}, which the node lacks"
            )
    sub[np.arange(slave.n_params), label] = np.arange(slave.n_params)
    return _Rows(point_of_row[prow], label.copy(), sub, pos_rows)


def _point_rows(n: int) -> _Rows:
    return _Rows(np.arange(n), np.zeros(n, np.int64), np.full((n, 8), -1, np.int64), np.arange(n))


# --------------------------------------------------------------------------------------------- Embedded
class Embedded:
    """A slave embedded in a reference host, with its transfer matrix built once.

    Made by :func:`embed`; not constructed directly.

    Attributes:
        kind: ``"mesh"`` (a :class:`HermiteMesh`), ``"points"`` (an ``(N, 3)`` tensor) or ``"surface"``
            (a :class:`TriangleSurface`).
        slave: the slave as given (reference geometry).
        host_ref: the reference host.
        elements, xi: ``(N,)`` host element indices and ``(N, 3)`` ξ of the slave's points (mesh: its
            position rows in row order; points / surface: the points / vertices).
        residual: ``(N, 3)`` slave point minus host point at (e, ξ) in the reference (≈ 0 when inside).
        inside: ``(N,)`` bool, whether the point lies in the host.
        matrix: sparse CSR ``(R, P_host)``: ``slave_params = matrix @ host_params`` (R = slave parameter
            rows, or points).
    """

    def __init__(self, kind, slave, host_ref, elements, xi, residual, inside, rows, matrix, ref_rows, extra):
        self.kind = kind
        self.slave = slave
        self.host_ref = host_ref
        self.elements = elements
        self.xi = xi
        self.residual = residual
        self.inside = inside
        self._rows = rows
        self.matrix = matrix
        self._matrix_t = None
        self._ref_rows = ref_rows  # (R, 3) reference slave rows
        self._extra = extra  # surface: jacobian matrix and X_ξᵀ n
        self._inv = None  # direct path: G, ξ_XX, ξ_XXX at the points, built on first use

    def __repr__(self) -> str:
        return f"Embedded({self.kind}, {len(self.elements)} points, {self.matrix.shape[0]} rows, nnz {self.matrix._nnz()})"

    @property
    def n_rows(self) -> int:
        return int(self.matrix.shape[0])

    def _mt(self) -> Tensor:
        if self._matrix_t is None:  # the transpose, for backward; built on first use and kept
            self._matrix_t = _csr_transpose(self.matrix)
        return self._matrix_t

    # ---------------------------------------------------------------- rows
    def transfer_params(self, host_def: HermiteMesh | Tensor, method: str = "matrix") -> Tensor:
        """Transferred slave rows ``(..., R, 3)`` for a deformed host (a mesh or ``(..., P_host, 3)``).

        ``method="matrix"`` applies the precomputed matrix; ``"direct"`` evaluates the host's derivatives
        and φ's X-derivatives (:func:`deformation_derivatives`) and the chain rule in X.

        Raises:
            MeshError: the deformed host has another topology, shape, dtype or device.
        """
        u = _host_params(self.host_ref, host_def)
        if method == "matrix":
            return _apply_matrix(self.matrix, self._mt(), u)
        if method == "direct":
            return self._direct(u)
        raise ValueError(f"method must be 'matrix' or 'direct', got {method!r}")

    def _direct(self, u: Tensor) -> Tensor:
        """The X-space chain rule with ∇φ, ∇²φ, ∇³φ (independent of the ξ-space weights of the matrix)."""
        if self._inv is None:  # the reference inverse map's derivatives at the points: fixed, kept
            with torch.no_grad():
                self._inv = _inverse_derivatives(host_derivatives(self.host_ref, self.elements, self.xi))
        phi = _phi_from(host_derivatives(self.host_ref, self.elements, self.xi, params=u), *self._inv)
        rows, c = self._rows, self._ref_rows
        batch = u.shape[:-2]
        out = u.new_zeros(*batch, len(rows.label), 3)
        p_all = torch.as_tensor(rows.point, device=u.device)
        for k in range(8):
            r = np.nonzero(rows.label == k)[0]
            if not len(r):
                continue
            rt = torch.as_tensor(r, device=u.device)
            p = p_all[rt]
            if k == 0:
                val = phi.value[..., p, :] + torch.einsum("...riI,rI->...ri", phi.first[..., p, :, :], self.residual[p])
            else:
                val = 0
                for blocks in _PARTITIONS[k]:
                    cs = [c[torch.as_tensor(rows.sub[r, b], device=u.device)] for b in blocks]
                    if len(blocks) == 1:
                        val = val + torch.einsum("...riI,rI->...ri", phi.first[..., p, :, :], cs[0])
                    elif len(blocks) == 2:
                        val = val + torch.einsum("...riIJ,rI,rJ->...ri", phi.second[..., p, :, :, :], *cs)
                    else:
                        val = val + torch.einsum("...riIJK,rI,rJ,rK->...ri", phi.third[..., p, :, :, :, :], *cs)
            out = out.index_copy(-2, rt, val.expand(*batch, len(r), 3))
        return out

    # ---------------------------------------------------------------- results
    def _wrap(self, rows_out: Tensor, u: Tensor, method: str):
        if self.kind == "mesh":
            return self.slave.with_params(rows_out)
        if self.kind == "points":
            return rows_out
        normals = None
        if self._extra is not None:
            Jm, Jmt, m = self._extra
            if method == "matrix":
                dx = _apply_matrix(Jm, Jmt, u).reshape(*u.shape[:-2], -1, 3, 3)  # (..., V, a, i)
            else:
                dx = host_derivatives(self.host_ref, self.elements, self.xi, params=u).first.transpose(-1, -2)
            # F⁻ᵀ n = x_ξ⁻ᵀ X_ξᵀ n: solve with x_ξᵀ (rows a) against the fixed m = X_ξᵀ n.
            n = torch.linalg.solve(dx, m.expand(*dx.shape[:-2], 3).unsqueeze(-1)).squeeze(-1)
            normals = n / n.norm(dim=-1, keepdim=True)
        return TriangleSurface(rows_out, self.slave.faces, normals)

    def transfer(self, host_def: HermiteMesh | Tensor, method: str = "matrix"):
        """Carry the slave into a deformed host (all derivatives, exactly through third order).

        Args:
            host_def: the deformed host (same topology as the reference), or its parameters ``(..., P, 3)``.
            method: ``"matrix"`` (precomputed sparse matrix, the fast path) or ``"direct"``.

        Returns:
            the same kind as the slave: a :class:`HermiteMesh` with parameters ``(..., P_slave, 3)`` (DOF
            map, versions, scale factors, groups, ids kept), an ``(..., N, 3)`` tensor, or a
            :class:`TriangleSurface` (normals by F⁻ᵀ n, renormalised).
        """
        u = _host_params(self.host_ref, host_def)
        return self._wrap(self.transfer_params(u, method), u, method)

    def transfer_first_order(self, host_def: HermiteMesh | Tensor):
        """The paper's eq. 5–6 only: positions by φ, first derivatives by F, cross derivatives left as they
        were in the reference. For comparison with :meth:`transfer`; identical for points and surfaces."""
        u = _host_params(self.host_ref, host_def)
        out = self.transfer_params(u, "matrix")
        high = torch.as_tensor(np.array([_ORDER[k] >= 2 for k in self._rows.label]), device=u.device)
        out = torch.where(high[:, None], self._ref_rows.to(out.dtype), out)
        return self._wrap(out, u, "matrix")


class EmbeddedSet(Mapping):
    """Several named slaves embedded in one host (one embedding search); a read-only mapping to
    :class:`Embedded`. ``transfer`` returns a dict of transferred slaves by name."""

    def __init__(self, items: dict[str, Embedded]):
        self._items = dict(items)

    def __getitem__(self, name: str) -> Embedded:
        return self._items[name]

    def __iter__(self):
        return iter(self._items)

    def __len__(self) -> int:
        return len(self._items)

    def transfer(self, host_def: HermiteMesh | Tensor, method: str = "matrix") -> dict:
        return {k: e.transfer(host_def, method) for k, e in self._items.items()}

    def transfer_first_order(self, host_def: HermiteMesh | Tensor) -> dict:
        return {k: e.transfer_first_order(host_def) for k, e in self._items.items()}


# --------------------------------------------------------------------------------------------- building
def _as_slave(slave: Slave, host_ref: HermiteMesh):
    """Normalise a slave to (kind, object, points (N, 3), rows structure, reference rows (R, 3))."""
    dt, dev = host_ref.dtype, host_ref.device
    if isinstance(slave, HermiteMesh):
        if slave.params.dim() != 2:
            raise MeshError(f"a slave mesh must be unbatched (P, 3), got params {tuple(slave.params.shape)}")
        if slave.dtype != dt or slave.device != dev:
            raise MeshError(f"slave is {slave.dtype} on {slave.device}, host is {dt} on {dev}")
        rows = _mesh_rows(slave)
        ref = slave.params.detach()
        return "mesh", slave, ref[torch.as_tensor(rows.pos_rows, device=dev)], rows, ref
    if isinstance(slave, Tensor):
        if slave.dim() != 2 or slave.shape[-1] != 3:
            raise MeshError(f"slave points must have shape (N, 3), got {tuple(slave.shape)}")
        pts = slave.detach().to(dtype=dt, device=dev)
        return "points", slave, pts, _point_rows(len(pts)), pts
    if isinstance(slave, tuple) and len(slave) in (2, 3):
        v = slave[0]
        surf = TriangleSurface(v, slave[1], slave[2] if len(slave) == 3 else None)
        if not isinstance(v, Tensor) or v.dim() != 2 or v.shape[-1] != 3:
            raise MeshError("a slave surface is (vertices (V, 3) tensor, faces (T, 3), normals (V, 3) or None)")
        if surf.normals is not None and tuple(surf.normals.shape) != tuple(v.shape):
            raise MeshError(f"normals {tuple(surf.normals.shape)} must match vertices {tuple(v.shape)}")
        pts = v.detach().to(dtype=dt, device=dev)
        return "surface", surf, pts, _point_rows(len(pts)), pts
    raise MeshError(
        f"a slave must be a HermiteMesh, an (N, 3) tensor or (vertices, faces[, normals]); got {type(slave).__name__}"
    )


def _locate(host_ref: HermiteMesh, points: Tensor, outside: str, tol: float, residual_tol, elements, xi):
    """(e, ξ) of points: given, or found by :func:`facemorph.projection.embed_points`."""
    if outside not in ("error", "nearest", "extrapolate"):
        raise ValueError(f"outside must be 'error', 'nearest' or 'extrapolate', got {outside!r}")
    N = points.shape[0]
    if elements is None and xi is None:
        try:
            from .projection import embed_points
        except ImportError as exc:  # pragma: no cover - depends on the development state
            raise MeshError(
                "finding slave material coordinates needs facemorph.projection.embed_points; pass elements= and xi="
            ) from exc
        emb = embed_points(host_ref, points, tol=tol, outside=outside, residual_tol=residual_tol)
        return (
            torch.as_tensor(emb.elements, device=points.device).long(),
            torch.as_tensor(emb.xi, dtype=points.dtype, device=points.device),
            torch.as_tensor(emb.inside, device=points.device).bool(),
        )
    if elements is None or xi is None:
        raise ValueError("give both elements= and xi=, or neither")
    el = torch.as_tensor(elements, device=points.device).long()
    x = torch.as_tensor(xi, dtype=points.dtype, device=points.device)
    if el.shape != (N,) or x.shape != (N, 3):
        raise MeshError(f"elements must be ({N},) and xi ({N}, 3); got {tuple(el.shape)}, {tuple(x.shape)}")
    if N and (int(el.min()) < 0 or int(el.max()) >= host_ref.n_elements):
        raise MeshError(f"host element indices out of range [0, {host_ref.n_elements})")
    inside = ((x >= -tol) & (x <= 1 + tol)).all(-1)
    if outside == "error" and not bool(inside.all()):
        bad = torch.nonzero(~inside).reshape(-1).cpu().numpy()
        raise _OutsideHostError(
            f"{len(bad)} given material point(s) have ξ outside [0, 1] (tolerance {tol:g}): indices "
            f"{bad[:20].tolist()}; pass outside='extrapolate' to accept them",
            indices=bad,
        )
    return el, x, inside


def _names(kind: str, slave, rows: _Rows, idx: np.ndarray, what: str) -> str:
    """Say which slave points: EX node identifiers of a mesh, indices of points / vertices."""
    if kind == "mesh":
        ids = slave.node_ids[slave.param_node[rows.pos_rows[idx]]]
        return f"{what} node(s) {ids.tolist()}"
    return f"{what} point(s) {idx.tolist()}"


@contextlib.contextmanager
def _naming_outside(parts):
    """Re-raise an outside-host error naming the slaves' nodes / points (``parts``: (name, kind, slave,
    rows, n_points) in the order the points were concatenated)."""
    try:
        yield
    except MeshError as exc:
        idx = getattr(exc, "indices", None)
        if idx is None or np.ndim(idx) != 1 or not len(idx):
            raise
        idx = np.asarray(idx, dtype=np.int64)
        said, start = [], 0
        for name, kind, slave, rows, n in parts:
            mine = idx[(idx >= start) & (idx < start + n)] - start
            if len(mine):
                said.append(_names(kind, slave, rows, mine[:20], name))
            start += n
        raise _OutsideHostError(f"{'; '.join(said)} outside the host ({exc})", indices=idx) from exc


def _build(kind, slave, host_ref, points, rows, ref_rows, el, xi, inside, residual_tol, what, chunk=8192):
    dev, dt = host_ref.device, host_ref.dtype
    with torch.no_grad():
        ref = host_derivatives(host_ref, el, xi)
        X_xi = ref.first
        # Degenerate host element at a slave point: |det X_ξ| tiny relative to its columns' lengths.
        det = torch.linalg.det(X_xi)
        scale = X_xi.norm(dim=-2).prod(-1)
        bad = det.abs() <= 1e-10 * scale
        if bool(bad.any()):
            i = torch.nonzero(bad).reshape(-1)[:10].cpu().numpy()
            raise MeshError(
                f"the host is degenerate (det ∂X/∂ξ ≈ 0) at {int(bad.sum())} slave point(s), e.g. "
                f"{_names(kind, slave, rows, i, what)} in host element(s) "
                f"{np.unique(host_ref.element_ids[el[i].cpu().numpy()]).tolist()}; det ∂X/∂ξ = "
                f"{[float(f'{v:.3g}') for v in det[i].cpu().numpy()]}"
            )
        residual = points - ref.value
        if len(el):
            lim = residual_tol if residual_tol is not None else _default_residual_tol(host_ref)
            rn = residual.norm(dim=-1)
            off = inside & (rn > lim)
            if bool(off.any()):
                i = int(torch.nonzero(off)[0])
                raise MeshError(
                    f"{int(off.sum())} slave point(s) are not at their material points (tolerance {lim:.3g} mm): e.g. "
                    f"{_names(kind, slave, rows, np.array([i]), what)} is {float(rn[i]):.3g} mm from the host "
                    f"point at element {int(host_ref.element_ids[int(el[i])])}, ξ {xi[i].tolist()}"
                )
        G = torch.linalg.inv(X_xi)
        W = _xi_weights(rows, ref_rows, G, ref.second, ref.third, residual)  # (R, 20)
        T = _matrix(host_ref, el, xi, torch.as_tensor(rows.point, device=dev), W, chunk)
        extra = None
        if kind == "surface" and slave.normals is not None:
            W1 = torch.zeros(3 * len(el), len(DERIV_MULTI), dtype=dt, device=dev)
            W1[torch.arange(3 * len(el), device=dev), torch.as_tensor(np.tile(_IDX1, len(el)), device=dev)] = 1
            Jm = _matrix(host_ref, el, xi, torch.arange(len(el), device=dev).repeat_interleave(3), W1, chunk)
            n = slave.normals.detach().to(dtype=dt, device=dev)
            extra = (Jm, _csr_transpose(Jm), torch.einsum("nia,ni->na", X_xi, n))
    return Embedded(kind, slave, host_ref, el, xi, residual, inside, rows, T, ref_rows, extra)


def _xi_weights(rows: _Rows, c: Tensor, G: Tensor, X2: Tensor, X3: Tensor, residual: Tensor) -> Tensor:
    """Weights ``(R, 20)`` of every slave row on the deformed host's ξ-derivatives (DERIV_MULTI order).

    η_k = ∂^k ξ/∂s^k of the slave chart in host ξ (fixed) solves c_k = Σ_π X^{(|π|)}[η_B, B ∈ π] for its
    one-block term X_ξ η_k; the deformed row is then Σ_π x^{(|π|)}[η_B, B ∈ π].
    """
    R = len(rows.label)
    dev, dt = c.device, c.dtype
    eta = c.new_zeros(R, 3)
    W1, W2, W3 = c.new_zeros(R, 3), c.new_zeros(R, 3, 3), c.new_zeros(R, 3, 3, 3)
    W0 = c.new_zeros(R)
    p_all = torch.as_tensor(rows.point, device=dev)
    pos = np.nonzero(rows.label == 0)[0]
    if len(pos):
        pt = torch.as_tensor(pos, device=dev)
        W0[pt] = 1
        # Residual X − X̂ carried by F: x̂ + x_ξ G (X − X̂).
        W1[pt] = torch.einsum("raI,rI->ra", G[p_all[pt]], residual[p_all[pt]])
    for k in sorted(range(1, 8), key=lambda k: _ORDER[k]):
        r = np.nonzero(rows.label == k)[0]
        if not len(r):
            continue
        rt = torch.as_tensor(r, device=dev)
        p = p_all[rt]
        acc = c[rt].clone()
        for blocks in _PARTITIONS[k]:
            if len(blocks) == 1:
                continue
            e = [eta[torch.as_tensor(rows.sub[r, b], device=dev)] for b in blocks]
            if len(blocks) == 2:
                t = torch.einsum("ra,rb->rab", *e)
                acc -= torch.einsum("rcab,rab->rc", X2[p], t)
                W2[rt] += t
            else:
                t = torch.einsum("ra,rb,rd->rabd", *e)
                acc -= torch.einsum("rcabd,rabd->rc", X3[p], t)
                W3[rt] += t
        eta_k = torch.einsum("rac,rc->ra", G[p], acc)
        eta[rt] = eta_k
        W1[rt] = eta_k
    E = [torch.as_tensor(a, dtype=dt, device=dev) for a in (_EXP1, _EXP2, _EXP3)]
    W = W1 @ E[0] + W2.reshape(R, 9) @ E[1] + W3.reshape(R, 27) @ E[2]
    W[:, 0] += W0
    return W


def _matrix(host: HermiteMesh, el: Tensor, xi: Tensor, point: Tensor, W: Tensor, chunk: int) -> Tensor:
    """Sparse CSR ``(R, P_host)``: row r = Σ_m W[r, m] (basis row of multi-index m at point[r]) × DOF map.

    Basis rows are built once per *point* (not per row): the rows of a point (its labels and versions) are
    padded to ``(N, C, M)`` weights and contracted with the point's ``(M, L)`` basis by one batched matmul.
    """
    R, N = W.shape[0], len(el)
    dev = W.device
    L, J = host.n_local, host.dof_index.shape[-1]
    if R == 0:
        return _csr_from_rows(torch.zeros(0, L * J, dtype=torch.long, device=dev), W.new_zeros(0, L * J), host.n_params)
    # Only multi-indices with a weight somewhere need basis rows.
    used = torch.nonzero(W.abs().amax(0) > 0).reshape(-1).tolist()
    multis = [DERIV_MULTI[i] for i in used]
    order = torch.argsort(point, stable=True)
    sp = point[order]
    start = torch.searchsorted(sp, torch.arange(N, device=dev))
    slot = torch.arange(R, device=dev) - start[sp]
    C = int(slot.max()) + 1
    Wp = W.new_zeros(N, C, len(used))
    Wp[sp, slot] = W[order][:, used]
    rv = W.new_zeros(R, L)
    for a in range(0, N, chunk):
        b = min(a + chunk, N)
        B = hermite.tensor_basis(host.basis, xi[a:b], multis)  # (n, M, L)
        out = torch.bmm(Wp[a:b], B)  # (n, C, L)
        sel = (sp >= a) & (sp < b)
        rv[order[sel]] = out[sp[sel] - a, slot[sel]]
    e = el[point]
    vals = (rv[..., None] * host.dof_coef[e]).reshape(R, L * J)
    cols = host.dof_index[e].reshape(R, L * J)
    return _csr_from_rows(cols, vals, host.n_params)


def embed(
    host_ref: HermiteMesh,
    slave: Slave,
    *,
    outside: str = "error",
    tol: float = 1e-10,
    residual_tol: float | None = None,
    elements: Tensor | None = None,
    xi: Tensor | None = None,
) -> Embedded:
    """Embed a slave in a reference host once and build its transfer matrix.

    Args:
        host_ref: the reference (undeformed) volume host, unbatched.
        slave: a :class:`HermiteMesh` (tricubic, bicubic, multilinear; versions and scale factors kept), an
            ``(N, 3)`` point tensor, or ``(vertices (V, 3), faces (T, 3), normals (V, 3) or None)``.
        outside: what to do with slave points outside the host (passed to
            :func:`facemorph.projection.embed_points`): ``"error"``, ``"nearest"`` or ``"extrapolate"``.
        tol: how far outside [0, 1] a ξ may be and still count as inside (as ``embed_points``).
        residual_tol: largest accepted ‖X(e, ξ) − X_slave‖ (mm) for points inside; default as
            ``embed_points``, ``max(1e-10, 1000 eps)`` × the host's extent.
        elements, xi: known material coordinates ``(N,)``, ``(N, 3)`` of the slave's points (mesh: its
            position rows in row order), instead of searching; checked against ``tol`` and ``residual_tol``.

    Returns:
        :class:`Embedded`.

    Raises:
        OutsideHostError: slave points outside the host (from ``embed_points``, or given ξ outside [0, 1])
            with ``outside="error"``.
        MeshError: degenerate host element (det ∂X/∂ξ ≈ 0)
            at a slave point, a slave point away from its given material point, a derivative row whose
            lower-order rows the node lacks.
    """
    if not isinstance(host_ref, HermiteMesh) or host_ref.dim != 3:
        raise MeshError("the host must be a volume (3-D) HermiteMesh")
    if host_ref.params.dim() != 2:
        raise MeshError(f"the reference host must be unbatched (P, 3), got {tuple(host_ref.params.shape)}")
    host_ref = host_ref.with_params(host_ref.params.detach())
    kind, obj, points, rows, ref_rows = _as_slave(slave, host_ref)
    with _naming_outside([("slave", kind, obj, rows, len(points))]):
        el, x, inside = _locate(host_ref, points, outside, tol, residual_tol, elements, xi)
    return _build(kind, obj, host_ref, points, rows, ref_rows, el, x, inside, residual_tol, "slave")


def embed_many(
    host_ref: HermiteMesh,
    slaves: Mapping[str, Slave],
    *,
    outside: str = "error",
    tol: float = 1e-10,
    residual_tol: float | None = None,
) -> EmbeddedSet:
    """Embed several named slaves (e.g. ``{"zygomaticus": mesh, "skin_points": pts}``) with one search.

    Arguments as :func:`embed`; an outside error's indices refer to the slaves' points concatenated in
    the mapping's order.

    Returns:
        :class:`EmbeddedSet`, a mapping name → :class:`Embedded` whose ``transfer`` returns a dict.
    """
    if not isinstance(host_ref, HermiteMesh) or host_ref.dim != 3:
        raise MeshError("the host must be a volume (3-D) HermiteMesh")
    host_ref = host_ref.with_params(host_ref.params.detach())
    parts = {name: _as_slave(s, host_ref) for name, s in slaves.items()}
    if not parts:
        return EmbeddedSet({})
    allpts = torch.cat([p[2] for p in parts.values()])
    with _naming_outside([(repr(name), p[0], p[1], p[3], len(p[2])) for name, p in parts.items()]):
        el, x, inside = _locate(host_ref, allpts, outside, tol, residual_tol, None, None)
    out, s = {}, 0
    for name, (kind, obj, pts, rows, ref_rows) in parts.items():
        n = len(pts)
        sl = slice(s, s + n)
        out[name] = _build(kind, obj, host_ref, pts, rows, ref_rows, el[sl], x[sl], inside[sl], residual_tol, f"{name!r}")
        s += n
    return EmbeddedSet(out)
