"""Fixed sparse CSR matrices: building them from per-row entries, and applying them with a fast backward."""

from __future__ import annotations

import warnings

import torch
from torch import Tensor

__all__ = ["apply_matrix", "csr_from_rows", "csr_transpose"]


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


def apply_matrix(T: Tensor, Tt: Tensor, u: Tensor) -> Tensor:
    """``(..., P, 3)`` -> ``(..., R, 3)``: one sparse product for all subjects and coordinates."""
    batch = u.shape[:-2]
    U = u.movedim(-2, 0).reshape(u.shape[-2], -1)  # (P, B*3)
    out = _SparseApply.apply(U, T, Tt) if torch.is_grad_enabled() and u.requires_grad else T @ U
    return out.reshape(T.shape[0], *batch, 3).movedim(0, -2)


def csr_transpose(T: Tensor) -> Tensor:
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Sparse CSR tensor support is in beta")
        return T.t().to_sparse_csr()


def csr_from_rows(cols: Tensor, vals: Tensor, n_cols: int) -> Tensor:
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
