"""The round's Gauss–Newton Hessian as a preconditioner: the volume terms' coupled blocks and one
factorization per subject (:mod:`facemorph.fit.precondition`)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch
from torch import Tensor

from ..mesh import HermiteMesh, gauss_dx_dxi
from .objective import reference_jacobians

if TYPE_CHECKING:
    from .problem import _Problem


#: Gauss order of the volume terms' Gauss–Newton blocks: the objective's own 5-point rule (a 3-point rule
#: misjudged the softest modes' curvature by 1.6×, and L-BFGS then crept).
GN_ORDER = 5
#: A round factors its Gauss–Newton Hessian a second time (after its first step) only below this cost
#: (n·b² flops of the banded factorization, about a second on one core); above it, once a round.
REFACTOR_FLOPS = 5e10


# ---------------------------------------------------------------------------------------------- volume GN
def _volume_jacobian_rows(ref: HermiteMesh, u: Tensor, dofs: Tensor | None = None, order: int = 5) -> Tensor:
    """∂J/∂X_e ``(E, G, L, 3)`` at the ``order``-point Gauss points: ∂J/∂X[l, c] = Σ_i cof(∂x/∂ξ)[c, i] ∂B_l/∂ξ_i
    (over the local DOFs ``dofs``, default all); rows ``(l, c)`` as the coupled blocks'."""
    dB, _ = ref.gauss_first(order, dofs)  # (G, 3, L)
    Jm = gauss_dx_dxi(dB, ref.element_dofs(u, dofs))  # (E, G, 3, 3), columns ∂x/∂ξ_i
    # The cofactor matrix by cross products of the columns (det · inverse-transpose, without an inverse).
    c0, c1, c2 = Jm.unbind(-1)
    cof = torch.stack([torch.linalg.cross(c1, c2, dim=-1), torch.linalg.cross(c2, c0, dim=-1),
                       torch.linalg.cross(c0, c1, dim=-1)], -1)  # (E, G, 3 [c], 3 [i])
    return torch.einsum("egci,gil->eglc", cof, dB)


def _volume_gauss_newton(ref: HermiteMesh, u: Tensor, k_local: float, k_global: float, dofs: Tensor | None = None,
                         order: int | None = None, reference: tuple[Tensor, Tensor, Tensor] | None = None,
                         dtype: torch.dtype | None = None) -> Tensor:
    """Element blocks ``(E, L·3, L·3)`` of the volume terms' Gauss–Newton Hessian at ``u``, coordinates
    coupled (the incompressible motions, e.g. stretch in x with contraction in y, live in that coupling),
    by the ``order``-point Gauss rule (default :data:`GN_ORDER`). The global term's coupling between
    elements is dropped (its element-local part is kept): this is a preconditioner, not the Hessian.
    ``reference``: :func:`~facemorph.fit.objective.reference_jacobians` of ``ref`` at that order, if at hand;
    ``dtype``: the blocks' precision (the products are formed in it)."""
    order = GN_ORDER if order is None else order
    J0, gw, V0 = reference_jacobians(ref, order) if reference is None else reference
    dJ = _volume_jacobian_rows(ref, u, dofs, order).flatten(-2)  # (E, G, L·3), rows (l, c)
    dt = dJ.dtype if dtype is None else dtype
    E, n = dJ.shape[0], dJ.shape[-1]
    if k_local:
        A = (dJ * (2 * k_local * gw / (J0 * V0)).sqrt()[..., None]).to(dt)
        H = A.transpose(1, 2) @ A
    else:
        H = torch.zeros(E, n, n, dtype=dt, device=dJ.device)
    if k_global:
        gvec = ((gw[None, :, None] * dJ).sum(1) / V0).to(dt)  # (E, L·3)
        H = H + 2 * k_global * gvec[:, :, None] * gvec[:, None, :]
    return H


class _Preconditioners:
    """One factorization per subject of the round's Gauss–Newton Hessian; ``apply`` acts on ``(B, n)``.

    The blocks are assembled in float32 on the CPU: the factor is a preconditioner (L-BFGS corrects its
    errors), it is factored in float32 (:class:`~facemorph.fit.precondition.BandedCholesky`), and the products
    of the volume term's rows, the largest part of its cost, run twice as fast."""

    def __init__(self, prob: _Problem, u: Tensor, data_blocks: Tensor, active: Tensor) -> None:
        self.parts: list = [None] * prob.B
        self.count = [0] * prob.B  # factorizations per subject
        self.kind = ""
        self.update(prob, u, data_blocks, active)

    def update(self, prob: _Problem, u: Tensor, data_blocks: Tensor, which: Tensor) -> None:
        """Refactor the subjects ``which`` at ``u`` (the others keep theirs)."""
        from .precondition import factor

        dt = torch.float32 if prob.ref.device.type == "cpu" else prob.ref.dtype
        for b in range(prob.B):
            if not bool(which[b]):
                continue
            blocks = data_blocks[b].to(dt) + prob.quad_blocks[min(b, len(prob.quad_blocks) - 1)].to(dt)
            if prob.k_local or prob.k_global:
                blocks += _volume_gauss_newton(prob.ref, u[b], prob.k_local, prob.k_global, prob.live,
                                               reference=prob.gn_reference, dtype=dt)
            values = prob.pattern.values(blocks)
            del blocks
            self.parts[b] = None  # the old factor goes before the new one is built (a large mesh holds one, not two)
            self.parts[b] = factor(prob.opts.preconditioner, prob.pattern, values)
            self.count[b] += 1
        kinds = {type(p).__name__ for p in self.parts if p is not None}
        self.kind = ",".join(sorted(kinds))

    def apply(self, q: Tensor) -> Tensor:
        out = q.clone()
        for b, p in enumerate(self.parts):
            if p is not None:
                out[b] = p.apply(q[b])
        return out
