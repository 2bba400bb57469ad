"""Closest points on face groups, and the inverse map (point -> element, ξ) inside a volume mesh.

Fixed-point computations run under ``torch.no_grad`` on each element's cubic Hermite coefficient tensor
(docs/design.md, "Closest points and the inverse map"). Imports torch and numpy only (scipy's ``cKDTree``
inside the seeding function, when available). ``SLOW_STEP`` is re-exported; the tracker reads it from
``.closest``, where a patch must go.
"""

from .basis import hermite_coefficients
from .closest import SLOW_STEP as SLOW_STEP
from .closest import Projection, SurfaceTracker, project_to_faces, reproject
from .embed import Embedding, embed_points

__all__ = ["Embedding", "Projection", "SurfaceTracker", "embed_points", "hermite_coefficients", "project_to_faces",
           "reproject"]
