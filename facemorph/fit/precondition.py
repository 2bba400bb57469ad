"""Preconditioners of the fit's inner solve: factorizations of a Gauss–Newton Hessian assembled from element
blocks over the free unknowns (3 per free parameter row, row-major like ``u[free]``).

:class:`HessianPattern` fixes once per fit where every block entry lands; each round scatters and factors:
:class:`BandedCholesky` (CPU default), :class:`SparseLU`, :class:`DenseCholesky` (other devices), :class:`NodeBlocks`
(fallback), each with ``apply(g) ≈ H⁻¹ g``. Why and when each: ``docs/design.md``, "The solver". This module
imports torch and numpy only (scipy inside the functions that use it).
"""

from __future__ import annotations

import logging

import numpy as np
import torch
from torch import Tensor

from ..errors import FacemorphError
from ..mesh import HermiteMesh

__all__ = ["HessianPattern", "BandedCholesky", "SparseLU", "DenseCholesky", "NodeBlocks", "factor", "cost", "KINDS"]

log = logging.getLogger(__name__)

#: Preconditioner kinds accepted by :func:`factor` (``auto``: banded, or sparse for very wide bands, on the
#: CPU; dense elsewhere).
KINDS = ("auto", "banded", "sparse", "dense", "node")

# Banded factorizations cost n·b² flops: measured on the 1,000-element shell (39,312 unknowns, b = 3,119,
# n·b² = 3.8e11) 5.5 s in float32 against SuperLU's 20 s. Above this (~30 s on one core) SuperLU is used.
_BAND_FLOPS = 2e12


class HessianPattern:
    """The sparsity pattern of ``Σ_e M_eᵀ H_e M_e`` over the free unknowns, for element blocks ``H_e``
    ``(E, 3L, 3L)`` (rows ``(l, c)``) over the local DOFs ``dofs`` (default all) of ``mesh``.

    Built once per fit. ``values(blocks)`` scatters blocks into the ``(K, 3, 3)`` blocks of the ``K`` coupled
    pairs of free parameter rows ``(rows[k], cols[k])``; :meth:`matrix` and the preconditioners read them.
    """

    def __init__(self, mesh: HermiteMesh, free: Tensor, dofs: Tensor | None = None) -> None:
        idx, coef = mesh.dof_map(dofs)
        E, L, J = idx.shape
        dev = mesh.device
        nf = len(free)
        self.n_rows, self.n, self.L, self.device = nf, 3 * nf, L, dev
        pos = torch.full((mesh.n_params,), -1, dtype=torch.long, device=dev)
        pos[free] = torch.arange(nf, device=dev)
        prow = pos[idx]  # (E, L, J)
        flat = torch.arange(E * L * L, device=dev).reshape(E, L, L)
        src, key, val = [], [], []
        for j in range(J):
            for k in range(J):
                c = coef[:, :, j, None] * coef[:, None, :, k]
                pr, pc = prow[:, :, j, None], prow[:, None, :, k]
                keep = (c != 0) & (pr >= 0) & (pc >= 0)
                src.append(flat[keep])
                key.append((pr * nf + pc).expand_as(keep)[keep])
                val.append(c[keep])
        src_t, key_t = torch.cat(src), torch.cat(key)
        coef_t = torch.cat(val)
        uniq, self.pair = torch.unique(key_t, return_inverse=True)
        self.rows, self.cols = uniq // max(nf, 1), uniq % max(nf, 1)
        self.K = len(uniq)
        self.E = E
        # Each kept local pair (e, l, m) is one 3 × 3 block of the element blocks seen as (E·L·L, 9) rows:
        # ``src`` picks those rows (None where every local pair is kept once, in order: no pick needed) and
        # ``pair`` says which coupled pair each adds into. One index per 3 × 3 block, not one per entry.
        self.src: Tensor | None = src_t
        if len(src_t) == E * L * L and bool((src_t == torch.arange(E * L * L, device=dev)).all()):
            self.src = None
        self.scaled = bool((coef_t != 1).any())
        # the local pairs' coefficients; None where all are 1 (values() then multiplies by nothing)
        self.coef: Tensor | None = coef_t if self.scaled else None
        # The node graph (for the band ordering): free rows' nodes.
        self.row_node = torch.as_tensor(mesh.param_node, device=dev)[free].cpu().numpy()
        self.row_label = torch.as_tensor(mesh.param_label, device=dev)[free].cpu().numpy()
        self._band: tuple | None = None
        self._entries: tuple | None = None
        self._diag: np.ndarray | None = None

    def values(self, blocks: Tensor) -> Tensor:
        """``(K, 3, 3)`` pair blocks of element blocks ``(E, 3L, 3L)`` (a batch ``(B, E, 3L, 3L)`` gives
        ``(B, K, 3, 3)``)."""
        lead = blocks.shape[:-3]
        L, d = self.L, len(lead)
        rows = blocks.reshape(*lead, self.E, L, 3, L, 3).transpose(-3, -2).reshape(*lead, self.E * L * L, 9)
        if self.src is not None:
            rows = rows.index_select(d, self.src)
        if self.coef is not None:
            rows = rows * self.coef.to(blocks)[:, None]
        out = blocks.new_zeros(*lead, self.K, 9)
        out.index_add_(d, self.pair, rows)
        return out.reshape(*lead, self.K, 3, 3)

    def entries(self) -> tuple[np.ndarray, np.ndarray]:
        """Unknown indices ``(K·9,)`` (row, column) of the values' entries (pair-major, then (c, d))."""
        if self._entries is None:
            it = _index_dtype(self.n)  # int32 where it fits: these arrays live as long as the fit
            r = self.rows.cpu().numpy().astype(it)
            c = self.cols.cpu().numpy().astype(it)
            i = (3 * r[:, None] + np.repeat(np.arange(3, dtype=it), 3)[None]).reshape(-1)
            j = (3 * c[:, None] + np.tile(np.arange(3, dtype=it), 3)[None]).reshape(-1)
            self._entries = (i, j)
        return self._entries

    def diagonal_entries(self) -> np.ndarray:
        """Positions ``(n,)`` of the diagonal in the values' entries (every free unknown has one)."""
        if self._diag is None:
            i, j = self.entries()
            on = np.nonzero(i == j)[0]
            d = np.full(self.n, -1, dtype=np.int64)
            d[i[on]] = on
            self._diag = d
        return self._diag

    def matrix(self, values: Tensor):
        """The assembled matrix as ``scipy.sparse.csr_matrix`` ``(n, n)``."""
        import scipy.sparse as sp

        i, j = self.entries()
        return sp.csr_matrix((values.detach().reshape(-1).cpu().double().numpy(), (i, j)), shape=(self.n, self.n))

    def dense(self, values: Tensor) -> Tensor:
        """The assembled matrix as a dense tensor ``(n, n)`` (on the values' device)."""
        nf = self.n_rows
        D = values.new_zeros(nf * nf, 9)
        D.index_add_(0, self.rows * nf + self.cols, values.reshape(-1, 9))
        return D.reshape(nf, nf, 3, 3).permute(0, 2, 1, 3).reshape(self.n, self.n)

    def band(self) -> tuple[np.ndarray, int, np.ndarray, np.ndarray]:
        """The band ordering (computed once): ``order`` (new position of every unknown), bandwidth ``b``, and
        for the upper entries (``i ≤ j`` in the new order) their positions in the values and in LAPACK's
        upper banded storage ``(b + 1, n)``."""
        if self._band is not None:
            return self._band
        import scipy.sparse as sp
        from scipy.sparse.csgraph import reverse_cuthill_mckee

        nodes, inv = np.unique(self.row_node, return_inverse=True)
        rn = inv[self.rows.cpu().numpy()]
        cn = inv[self.cols.cpu().numpy()]
        g = sp.csr_matrix((np.ones(len(rn)), (rn, cn)), shape=(len(nodes), len(nodes)))
        node_rank = np.empty(len(nodes), dtype=np.int64)
        node_rank[reverse_cuthill_mckee(g, symmetric_mode=True)] = np.arange(len(nodes))
        # Rows ordered by node rank, then label; unknowns 3·row + c in that order.
        row_order = np.lexsort((np.arange(self.n_rows), self.row_label, node_rank[inv]))
        row_pos = np.empty(self.n_rows, dtype=np.int64)
        row_pos[row_order] = np.arange(self.n_rows)
        order = (3 * row_pos[:, None] + np.arange(3)[None]).reshape(-1)
        i, j = self.entries()
        oi, oj = order[i], order[j]
        up = np.nonzero(oi <= oj)[0].astype(_index_dtype(len(i)))
        oi, oj = oi[up], oj[up]
        b = int((oj - oi).max()) if len(up) else 0
        flat = ((b + oi - oj) * self.n + oj).astype(_index_dtype((b + 1) * self.n))
        del oi, oj
        self._band = (order, b, up, flat)
        self._band_ij = (i[up], j[up])
        return self._band

    def band_rows_cols(self) -> tuple[np.ndarray, np.ndarray]:
        """Unknown indices (original order) of the band's upper entries."""
        self.band()
        return self._band_ij


def _index_dtype(size: int):
    """The narrowest of int32/int64 that indexes ``size`` entries."""
    return np.int32 if size < 2**31 - 1 else np.int64


def _diagonal_scale(pattern: HessianPattern, values: np.ndarray) -> np.ndarray:
    """√diag of the assembled matrix (rows without curvature get the mean diagonal: the change of scale
    stays defined)."""
    pos = pattern.diagonal_entries()
    dg = np.where(pos >= 0, values[np.maximum(pos, 0)], 0.0)
    good = dg > 0
    mean = dg[good].mean() if good.any() else 1.0
    dg = np.where(dg > 1e-12 * mean, dg, mean)
    return np.sqrt(dg)


class BandedCholesky:
    """LAPACK banded Cholesky of the diagonally scaled matrix (``D⁻¹ H D⁻¹ = Uᵀ U``), float32 first."""

    def __init__(self, pattern: HessianPattern, values: Tensor, dtype=np.float32) -> None:
        from scipy.linalg import LinAlgError, cholesky_banded

        order, b, up, flat = pattern.band()
        n = pattern.n
        v = values.detach().reshape(-1).cpu().double().numpy()
        d = _diagonal_scale(pattern, v)
        iu, ju = pattern.band_rows_cols()
        scaled = v[up] / (d[iu] * d[ju])
        self.order, self.d, self.b, self.n = order, d, b, n
        self.factor = None
        for dt in (dtype, np.float64) if dtype != np.float64 else (np.float64,):
            for shift in (0.0, 1e-10, 1e-7, 1e-4, 1e-2):
                ab = np.zeros((b + 1, n), dtype=dt)
                ab.reshape(-1)[flat] = scaled
                diag = ab[b]  # the main diagonal (the last row of LAPACK's upper storage)
                diag[diag < 1e-12] = 1.0  # rows without curvature: a unit scaled diagonal
                diag += shift
                try:  # in place: a failed try's ab is rebuilt for the next shift
                    self.factor = cholesky_banded(ab, overwrite_ab=True, lower=False, check_finite=False)
                    self.dtype, self.shift = dt, shift
                    break
                except LinAlgError:
                    continue
            if self.factor is not None:
                break
        if self.factor is None:
            raise FacemorphError("the Gauss–Newton Hessian is not positive definite even with a diagonal shift")

    def apply(self, g: Tensor) -> Tensor:
        """``≈ H⁻¹ g`` for ``g`` ``(n,)`` or ``(n, k)`` (any device; solved on the CPU)."""
        from scipy.linalg import cho_solve_banded

        gn = g.detach().cpu().double().numpy()
        rhs = np.empty_like(gn)
        rhs[self.order] = gn / (self.d if gn.ndim == 1 else self.d[:, None])
        y = cho_solve_banded((self.factor, False), rhs.astype(self.dtype), check_finite=False).astype(np.float64)
        x = y[self.order] / (self.d if gn.ndim == 1 else self.d[:, None])
        return torch.as_tensor(x, dtype=g.dtype, device=g.device)


class SparseLU:
    """SuperLU of the diagonally scaled matrix with the symmetric minimum-degree ordering and no pivoting
    (the matrix is symmetric positive definite)."""

    def __init__(self, pattern: HessianPattern, values: Tensor) -> None:
        import scipy.sparse as sp
        from scipy.sparse.linalg import splu

        i, j = pattern.entries()
        v = values.detach().reshape(-1).cpu().double().numpy()
        d = _diagonal_scale(pattern, v)
        A = sp.csc_matrix((v / (d[i] * d[j]), (i, j)), shape=(pattern.n, pattern.n))
        A.sum_duplicates()
        dg = A.diagonal()
        A = A + sp.diags(np.where(dg > 0, 0.0, 1.0))
        self.d = d
        lu = None
        for shift in (0.0, 1e-10, 1e-7, 1e-4):
            try:
                M = A + shift * sp.identity(pattern.n, format="csc") if shift else A
                lu = splu(M.tocsc(), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                          options={"SymmetricMode": True})
                break
            except RuntimeError:
                continue
        if lu is None:
            raise FacemorphError("the Gauss–Newton Hessian is singular even with a diagonal shift")
        self.lu = lu

    def apply(self, g: Tensor) -> Tensor:
        gn = g.detach().cpu().double().numpy()
        dd = self.d if gn.ndim == 1 else self.d[:, None]
        return torch.as_tensor(self.lu.solve(gn / dd) / dd, dtype=g.dtype, device=g.device)


class DenseCholesky:
    """``torch.linalg.cholesky`` of the dense matrix, on its device (the choice off the CPU)."""

    def __init__(self, pattern: HessianPattern, values: Tensor) -> None:
        H = pattern.dense(values.detach())
        d = torch.diagonal(H)
        pos = d > 0
        mean = d[pos].mean() if bool(pos.any()) else torch.ones((), dtype=H.dtype, device=H.device)
        d.add_(torch.where(d > 1e-12 * mean, torch.zeros_like(d), mean))
        s = d.sqrt()
        Hs = H / s[:, None] / s[None, :]
        self.s = s
        L = None
        eye = torch.eye(len(s), dtype=H.dtype, device=H.device)
        for shift in (0.0, 1e-10, 1e-7, 1e-4, 1e-2):
            Lc, info = torch.linalg.cholesky_ex(Hs + shift * eye if shift else Hs)
            if int(info) == 0:
                L = Lc
                break
        if L is None:
            raise FacemorphError("the Gauss–Newton Hessian is not positive definite even with a diagonal shift")
        self.L: Tensor = L

    def apply(self, g: Tensor) -> Tensor:
        vec = g.dim() == 1
        gg = (g[:, None] if vec else g).to(self.L) / self.s[:, None]
        x = torch.cholesky_solve(gg, self.L) / self.s[:, None]
        return (x[:, 0] if vec else x).to(g)


class NodeBlocks:
    """Per-node blocks of the Hessian (every label and version of a node, the 3 coordinates averaged):
    entries coupling two nodes, or two coordinates, are dropped. Cheap to build and apply."""

    def __init__(self, pattern: HessianPattern, values: Tensor) -> None:
        v = values.detach()
        same = pattern.row_node[pattern.rows.cpu().numpy()] == pattern.row_node[pattern.cols.cpu().numpy()]
        sel = torch.as_tensor(np.nonzero(same)[0], device=v.device)
        vm = torch.diagonal(v.index_select(0, sel), dim1=-2, dim2=-1).mean(-1)  # coordinates averaged
        nodes, inv = np.unique(pattern.row_node, return_inverse=True)
        rank = np.zeros(pattern.n_rows, dtype=np.int64)
        order = np.argsort(inv, kind="stable")
        starts = np.searchsorted(inv[order], inv[order])
        rank[order] = np.arange(pattern.n_rows) - starts
        K = int(rank.max()) + 1 if len(rank) else 1
        r, c = pattern.rows.cpu().numpy()[same], pattern.cols.cpu().numpy()[same]
        dev, dt = v.device, v.dtype
        Bk = torch.zeros(len(nodes), K, K, dtype=dt, device=dev)
        Bk.index_put_((torch.as_tensor(inv[r], device=dev), torch.as_tensor(rank[r], device=dev),
                       torch.as_tensor(rank[c], device=dev)), vm, accumulate=True)
        diag = torch.diagonal(Bk, dim1=-2, dim2=-1)
        used = torch.zeros(len(nodes), K, dtype=torch.bool, device=dev)
        used[torch.as_tensor(inv, device=dev), torch.as_tensor(rank, device=dev)] = True
        pos = used & (diag > 0)
        mean = diag[pos].mean() if bool(pos.any()) else torch.ones((), dtype=dt, device=dev)
        fill = torch.where(used & (diag > 1e-12 * mean), torch.zeros_like(diag), mean * torch.ones_like(diag))
        Bk = Bk + torch.diag_embed(fill + 1e-10 * mean)
        Lc, info = torch.linalg.cholesky_ex(Bk)
        if bool((info != 0).any()):
            Lc = torch.diag_embed(torch.diagonal(Bk, dim1=-2, dim2=-1).clamp(min=float(mean) * 1e-6).sqrt())
        self.L = Lc
        self.slot = torch.as_tensor(inv * K + rank, device=dev)
        self.n_slots, self.K, self.n_rows = len(nodes) * K, K, pattern.n_rows

    def apply(self, g: Tensor) -> Tensor:
        vec = g.dim() == 1
        G = (g[:, None] if vec else g).reshape(self.n_rows, 3, -1)
        k = G.shape[-1]
        packed = G.new_zeros(self.n_slots, 3 * k).index_copy(0, self.slot, G.reshape(self.n_rows, -1))
        P = packed.reshape(-1, self.K, 3 * k)
        X = torch.cholesky_solve(P.to(self.L), self.L).to(G)
        out = X.reshape(self.n_slots, 3 * k).index_select(0, self.slot).reshape(self.n_rows * 3, k)
        return out[:, 0] if vec else out


def cost(pattern: HessianPattern) -> float:
    """The flops of one factorization of ``pattern`` by the CPU's default (banded) kind, ``n · b²``: what the
    fit weighs against an evaluation when it decides whether to factor again within a round."""
    _, b, _, _ = pattern.band()
    return pattern.n * float(b) ** 2


def factor(kind: str, pattern: HessianPattern, values: Tensor):
    """A preconditioner of ``kind`` (:data:`KINDS`) for the matrix with pair blocks ``values`` ``(K, 3, 3)``.

    ``auto``: on the CPU a banded Cholesky where its cost ``n·b²`` is moderate, else SuperLU; on other
    devices the dense Cholesky up to 30,000 unknowns, else node blocks. A factorization that fails (not
    positive definite even with a shift) falls back to node blocks with a warning.
    """
    if kind not in KINDS:
        raise FacemorphError(f"preconditioner must be one of {', '.join(KINDS)}, got {kind!r}")
    if kind == "auto":
        if pattern.device.type != "cpu":
            kind = "dense" if pattern.n <= 30000 else "node"
        else:
            _, b, _, _ = pattern.band()
            kind = "banded" if pattern.n * float(b) ** 2 <= _BAND_FLOPS else "sparse"
    try:
        if kind == "banded":
            return BandedCholesky(pattern, values)
        if kind == "sparse":
            return SparseLU(pattern, values)
        if kind == "dense":
            return DenseCholesky(pattern, values)
    except FacemorphError as exc:
        log.warning("%s preconditioner failed (%s): using node blocks", kind, exc)
    return NodeBlocks(pattern, values)
