"""Rigid and similarity registration of a scan to a model: landmarks first, then ICP on the surface.

A robust weighted Umeyama fit x′ = s R x + t on landmarks (wrong ones rejected by least median of squares),
refined by Open3D's point-to-plane ICP; the result is a :class:`Transform` (scan → model) with its residuals.
One module a part: :mod:`.similarity`, :mod:`.transform`, :mod:`.icp`, :mod:`.pipeline`. Its place in the
pipeline (``docs/design.md#the-pipeline``) and the method: ``docs/scans.md#registration-facemorphscanregistration``.
"""

from __future__ import annotations

from ...io.landmarks import LandmarkError
from ...template.landmark_names import IBUG68_RIGID
from ..preprocess import region_mask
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
