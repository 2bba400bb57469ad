"""The mesh's fixed linear maps as sparse matrices: the element DOF map, and parameters to values at
material points (the bodies of :class:`~facemorph.mesh.HermiteMesh`'s ``dof_matrix`` and ``basis_matrix``)."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from ..errors import MeshError
from . import hermite

__all__ = ["basis_matrix", "dof_matrix"]


def dof_matrix(mesh) -> Tensor:
    """:meth:`HermiteMesh.dof_matrix`."""
    E, L, J = mesh.dof_index.shape
    rows = torch.arange(E * L, device=mesh.device).repeat_interleave(J)
    cols = mesh.dof_index.reshape(-1)
    vals = mesh.dof_coef.reshape(-1)
    keep = vals != 0
    return torch.sparse_coo_tensor(
        torch.stack([rows[keep], cols[keep]]), vals[keep], (E * L, mesh.n_params), check_invariants=False
    ).coalesce()


def basis_matrix(mesh, elements: Tensor, xi: Tensor, derivs: Sequence[Sequence[int]] | None,
                 layout: torch.layout, chunk: int) -> Tensor:
    """:meth:`HermiteMesh.basis_matrix`."""
    elements, xi = mesh.check_points(elements, xi)
    if elements.dim() != 1:
        raise MeshError("basis_matrix takes shared points (N,); build one per subject for batched points")
    derivs = [(0,) * mesh.dim] if derivs is None else [tuple(a) for a in derivs]
    M, L, J = len(derivs), mesh.n_local, mesh.dof_index.shape[-1]
    rows_all, cols_all, vals_all = [], [], []
    for s in range(0, len(elements), chunk):
        e = elements[s : s + chunk]
        n = len(e)
        B = hermite.tensor_basis(mesh.basis, xi[s : s + chunk], derivs)  # (n, M, L)
        vals = B[..., None] * mesh.dof_coef[e][:, None]  # (n, M, L, J)
        cols = mesh.dof_index[e][:, None].expand(n, M, L, J)
        rows = (torch.arange(n * M, device=mesh.device) + s * M).reshape(n, M, 1, 1).expand(n, M, L, J)
        keep = vals != 0
        rows_all.append(rows[keep])
        cols_all.append(cols[keep])
        vals_all.append(vals[keep])
    N = len(elements)
    A = torch.sparse_coo_tensor(
        torch.stack([torch.cat(rows_all), torch.cat(cols_all)]) if rows_all else torch.zeros(2, 0, dtype=torch.long),
        torch.cat(vals_all) if vals_all else torch.zeros(0, dtype=mesh.dtype),
        (N * M, mesh.n_params),
        check_invariants=False,
    ).coalesce()
    return A.to_sparse_csr() if layout == torch.sparse_csr else A
