"""Embedded slaves and their transfer into a deformed host."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import torch
from torch import Tensor

from ..errors import ConfigError
from ..mesh import HermiteMesh
from .derivatives import (
    ORDER,
    PARTITIONS,
    host_derivatives,
    host_params,
    inverse_derivatives,
    phi_from,
)
from .slaves import TriangleSurface
from .sparse import apply_matrix, csr_transpose

__all__ = ["Embedded", "EmbeddedSet"]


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
            self._matrix_t = csr_transpose(self.matrix)
        return self._matrix_t

    # ---------------------------------------------------------------- rows
    def transfer_params(self, host_def: HermiteMesh | Tensor, method: str = "matrix") -> Tensor:
        """Transferred slave rows ``(..., R, 3)`` for a deformed host (a mesh or ``(..., P_host, 3)``).

        ``method="matrix"`` applies the precomputed matrix; ``"direct"`` evaluates the host's derivatives
        and φ's X-derivatives (:func:`deformation_derivatives`) and the chain rule in X.

        Raises:
            MeshError: the deformed host has another topology, shape, dtype or device.
        """
        u = host_params(self.host_ref, host_def)
        if method == "matrix":
            return apply_matrix(self.matrix, self._mt(), u)
        if method == "direct":
            return self._direct(u)
        raise ConfigError(f"method must be 'matrix' or 'direct', got {method!r}")

    def _direct(self, u: Tensor) -> Tensor:
        """The X-space chain rule with ∇φ, ∇²φ, ∇³φ (independent of the ξ-space weights of the matrix)."""
        if self._inv is None:  # the reference inverse map's derivatives at the points: fixed, kept
            with torch.no_grad():
                self._inv = inverse_derivatives(host_derivatives(self.host_ref, self.elements, self.xi))
        phi = phi_from(host_derivatives(self.host_ref, self.elements, self.xi, params=u), *self._inv)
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
            val: Tensor | int
            if k == 0:
                val = phi.value[..., p, :] + torch.einsum("...riI,rI->...ri", phi.first[..., p, :, :], self.residual[p])
            else:
                val = 0
                for blocks in PARTITIONS[k]:
                    cs = [c[torch.as_tensor(rows.sub[r, b], device=u.device)] for b in blocks]
                    if len(blocks) == 1:
                        val = val + torch.einsum("...riI,rI->...ri", phi.first[..., p, :, :], cs[0])
                    elif len(blocks) == 2:
                        val = val + torch.einsum("...riIJ,rI,rJ->...ri", phi.second[..., p, :, :, :], *cs)
                    else:
                        val = val + torch.einsum("...riIJK,rI,rJ,rK->...ri", phi.third[..., p, :, :, :, :], *cs)
            assert isinstance(val, Tensor)  # PARTITIONS[k] is never empty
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
                dx = apply_matrix(Jm, Jmt, u).reshape(*u.shape[:-2], -1, 3, 3)  # (..., V, a, i)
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
        u = host_params(self.host_ref, host_def)
        return self._wrap(self.transfer_params(u, method), u, method)

    def transfer_first_order(self, host_def: HermiteMesh | Tensor):
        """The paper's eq. 5–6 only: positions by φ, first derivatives by F, cross derivatives left as they
        were in the reference. For comparison with :meth:`transfer`; identical for points and surfaces."""
        u = host_params(self.host_ref, host_def)
        out = self.transfer_params(u, "matrix")
        high = torch.as_tensor(np.array([ORDER[k] >= 2 for k in self._rows.label]), device=u.device)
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
