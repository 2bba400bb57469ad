"""Rigid and similarity registration of a scan to a model: landmarks first, then ICP on the surface.

The pipeline (``docs/design.md#the-pipeline``) takes a scan and its landmarks to the model's frame:

1. **Landmarks.** A weighted Umeyama (1991) fit x′ = s R x + t (:func:`umeyama`, torch, float64, any
   leading batch shape). Wrong landmarks are found by least median of squares over minimal 3-point subsets
   (all of them when there are few, else a seeded random sample; :func:`robust_umeyama`): the best subset
   gives a robust scale σ of the residuals, landmarks beyond ``2.5 σ`` (or a given threshold) are rejected
   and the fit is repeated on the rest until the set is stable.
2. **ICP.** Open3D's point-to-plane ICP with a robust kernel (Tukey or Huber) refines the rotation and
   translation against the model's surface (a Hermite mesh's ``skin`` face group, a triangle mesh, or
   points with normals), optionally restricted to rigid regions: model points within a radius of chosen
   model landmarks (forehead, nose bridge), or an explicit mask. ICP keeps the landmark scale.

The result is a :class:`Transform` (4 × 4 matrix, scan → model) that applies to points, scans, triangle
meshes and Hermite meshes, with per-landmark residuals, the rejected landmarks and the ICP statistics,
and that round-trips through JSON.

torch, numpy and kornia (axis-angle conversions) are the math; Open3D is imported only inside the ICP
functions, so ``import facemorph.registration`` does not load it.

One module a part: :mod:`.similarity` (Umeyama, robust Umeyama), :mod:`.transform` (:class:`Transform`),
:mod:`.icp` (model surfaces, ICP) and :mod:`.pipeline` (:class:`RegistrationOptions`, :func:`register`).
"""

from __future__ import annotations

from ..io.landmarks import LandmarkError
from ..landmark_names import IBUG68_RIGID
from ..scan import region_mask
from .icp import IcpResult, icp, model_surface
from .pipeline import RegistrationOptions, register
from .similarity import (
    RobustFit,
    axis_angle,
    robust_umeyama,
    rotation_angle,
    similarity_matrix,
    umeyama,
)
from .transform import Transform

__all__ = [
    "IBUG68_RIGID",
    "IcpResult",
    "LandmarkError",
    "RegistrationOptions",
    "RobustFit",
    "Transform",
    "axis_angle",
    "icp",
    "model_surface",
    "region_mask",
    "register",
    "robust_umeyama",
    "rotation_angle",
    "similarity_matrix",
    "umeyama",
]
