"""Terms of the fitting objective F = F_D + F_S + F_V + F_A (``docs/design.md#the-objective``), each a
differentiable function of the nodal parameters ``u`` ``(..., P, 3)``.

Quadratic terms share one mechanism, :class:`ElementQuadratic` (``quadratic``); the Sobolev priors and the
length scale are in ``smoothing``, the volume terms in ``volume``. Their formulas and units:
``docs/design.md``, "The fitting objective". This package imports torch and numpy only.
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
