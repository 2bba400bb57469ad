"""Terms of the fitting objective F = F_D + F_S + F_V + F_A (``docs/design.md#the-objective``), each a differentiable function
of the nodal parameters ``u`` ``(..., P, 3)``.

One mechanism carries every term that is quadratic in ``u`` once material points are fixed (data,
Sobolev smoothing, attachments): an :class:`ElementQuadratic`, element blocks

    F(u) = s · ( Σ_e tr(X_eᵀ H_e X_e) − 2 tr(X_eᵀ b_e) + c ),   X_e = element DOFs of u,

accumulated once from the fixed points' basis rows. Evaluating it costs O(E·L²), independent of the number
of scan points, and its gradient comes from autograd through the element DOF map. The volume terms need the
Jacobians at the Gauss points every evaluation.

Normalisation (so that default weights work in mm for any mesh and point count):

- data and attachments are weighted *means* of squared distances: mm²;
- smoothing is a mean over the fitting faces of the ξ-space integral of squared displacement derivatives: mm²
  (per unit ξ, as in the paper's eq. 2);
- volume terms are dimensionless relative changes; their weights ``k`` are in mm², so ``k = 100`` makes a 1 %
  volume change cost as much as a 0.1 mm RMS data misfit.

This package imports torch and numpy only. The mechanism and the data terms: ``quadratic``; the Sobolev
priors and the length scale: ``smoothing``; the volume terms: ``volume``.
"""

from .quadratic import (
    ROBUST_LOSSES,
    ElementQuadratic,
    _basis,  # noqa: F401  (facemorph.fit.landmarks builds its rows with it)
    attachment_term,
    data_term,
    gauss_newton_blocks,
    quadratic_from_points,
    robust_weights,
)
from .smoothing import (
    displacement_term,
    length_scale,
    smoothing_term,
    through_thickness_term,
    volume_smoothing_term,
)
from .volume import (
    global_volume_penalty,
    local_volume_penalty,
    reference_jacobians,
    volume_terms,
)

__all__ = [
    "ROBUST_LOSSES",
    "ElementQuadratic",
    "attachment_term",
    "data_term",
    "displacement_term",
    "gauss_newton_blocks",
    "global_volume_penalty",
    "length_scale",
    "local_volume_penalty",
    "quadratic_from_points",
    "reference_jacobians",
    "robust_weights",
    "smoothing_term",
    "through_thickness_term",
    "volume_smoothing_term",
    "volume_terms",
]
