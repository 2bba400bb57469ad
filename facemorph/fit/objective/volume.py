"""The volume terms: the local (pointwise J/J₀) and global volume penalties at the Gauss points."""

from __future__ import annotations

import torch
from torch import Tensor

from ...errors import MeshError
from ...mesh import HermiteMesh, det3, gauss_dx_dxi


def _gauss_jacobians(mesh: HermiteMesh, u: Tensor, order: int, dofs: Tensor | None = None) -> tuple[Tensor, Tensor]:
    dB, w = mesh.gauss_first(order, dofs)  # (G, 3, L), (G,)
    return det3(gauss_dx_dxi(dB, mesh.element_dofs(u, dofs))), w  # (..., E, G)


def volume_terms(
    mesh: HermiteMesh, u: Tensor, J0: Tensor, w: Tensor, V0: Tensor, order: int = 5, with_min: bool = False,
    dofs: Tensor | None = None,
) -> tuple[Tensor, ...]:
    """Both volume penalties at once: global ((V − V₀)/V₀)² and local ∫(J/J₀ − 1)² dV₀ / V₀ (dimensionless);
    with ``with_min`` also the smallest J/J₀ at the Gauss points ``(...)`` (detached; ≤ 0: folded). ``dofs``:
    the mesh's live local DOFs (:meth:`HermiteMesh.live_dofs`), the same values at less cost."""
    J, _ = _gauss_jacobians(mesh, u, order, dofs)
    V = (J * w).sum((-1, -2))
    r = J / J0
    glob = ((V - V0) / V0) ** 2
    loc = (((r - 1) ** 2) * J0 * w).sum((-1, -2)) / V0
    if with_min:
        return glob, loc, r.detach().flatten(-2).amin(-1)
    return glob, loc


def global_volume_penalty(mesh: HermiteMesh, u: Tensor, V0: Tensor, order: int = 5) -> Tensor:
    """((V − V₀)/V₀)²: lets local expansion cancel local contraction."""
    return ((mesh.volume(order, params=u) - V0) / V0) ** 2


def local_volume_penalty(mesh: HermiteMesh, u: Tensor, J0: Tensor, order: int = 5) -> Tensor:
    """∫(J/J₀ − 1)² dV₀ / V₀: pointwise incompressibility, at the Gauss points."""
    J, w = _gauss_jacobians(mesh, u, order)
    V0 = (J0 * w).sum((-1, -2))
    return (((J / J0 - 1) ** 2) * J0 * w).sum((-1, -2)) / V0


def reference_jacobians(mesh: HermiteMesh, order: int = 5) -> tuple[Tensor, Tensor, Tensor]:
    """J₀ ``(..., E, G)`` at the Gauss points, the weights ``(G,)`` and V₀ ``(...)`` of the reference."""
    with torch.no_grad():
        J0, w = _gauss_jacobians(mesh, mesh.params, order)
    if bool((J0 <= 0).any()):
        raise MeshError("reference mesh has det J <= 0 at Gauss points: cannot measure volume change against it")
    return J0, w, (J0 * w).sum((-1, -2))
