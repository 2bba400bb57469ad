"""The transfer matrix: every slave row's weights on the deformed host's ξ-derivatives, times the host's
basis rows and DOF map."""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from ..mesh import HermiteMesh, hermite
from .derivatives import DERIV_MULTI, EXP1, EXP2, EXP3, ORDER, PARTITIONS
from .slaves import Rows
from .sparse import csr_from_rows

__all__ = ["transfer_matrix", "xi_weights"]


def xi_weights(rows: Rows, c: Tensor, G: Tensor, X2: Tensor, X3: Tensor, residual: Tensor) -> Tensor:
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
    for k in sorted(range(1, 8), key=lambda k: ORDER[k]):
        r = np.nonzero(rows.label == k)[0]
        if not len(r):
            continue
        rt = torch.as_tensor(r, device=dev)
        p = p_all[rt]
        acc = c[rt].clone()
        for blocks in PARTITIONS[k]:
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
    E = [torch.as_tensor(a, dtype=dt, device=dev) for a in (EXP1, EXP2, EXP3)]
    W = W1 @ E[0] + W2.reshape(R, 9) @ E[1] + W3.reshape(R, 27) @ E[2]
    W[:, 0] += W0
    return W


def transfer_matrix(host: HermiteMesh, el: Tensor, xi: Tensor, point: Tensor, W: Tensor, chunk: int) -> Tensor:
    """Sparse CSR ``(R, P_host)``: row r = Σ_m W[r, m] (basis row of multi-index m at point[r]) × DOF map.

    Basis rows are built once per *point* (not per row): the rows of a point (its labels and versions) are
    padded to ``(N, C, M)`` weights and contracted with the point's ``(M, L)`` basis by one batched matmul.
    """
    R, N = W.shape[0], len(el)
    dev = W.device
    L, J = host.n_local, host.dof_index.shape[-1]
    if R == 0:
        return csr_from_rows(torch.zeros(0, L * J, dtype=torch.long, device=dev), W.new_zeros(0, L * J), host.n_params)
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
    return csr_from_rows(cols, vals, host.n_params)
