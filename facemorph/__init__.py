"""facemorph: volume-preserving customization of cubic Hermite face models to skin scans.

The subpackages, in pipeline order (docs/design.md, "Package map"): mesh → io → scan → fit → hostmesh →
template → run → batch, population → cli. The math core (``mesh``, ``fit`` with its ``projection`` and
``objective``, ``hostmesh``) imports torch and numpy only; file formats, Open3D, trimesh and pyvista live in
``facemorph.io`` and the edge stages and are imported only when used.
"""

from __future__ import annotations

__version__ = "0.1.0"

from .errors import (
    FacemorphError,
    FileFormatError,
    InvertedElementError,
    MeshError,
    MissingDependencyError,
    OutsideHostError,
)
from .fit import FitError, FitOptions, FitResult, fit_surface
from .fit.projection import Embedding, Projection, embed_points, project_to_faces
from .hostmesh import Embedded, embed, embed_many
from .mesh import HermiteMesh, Marker, MeshGroup

__all__ = [
    "__version__",
    "HermiteMesh",
    "MeshGroup",
    "Marker",
    "project_to_faces",
    "embed_points",
    "Projection",
    "Embedding",
    "fit_surface",
    "FitOptions",
    "FitResult",
    "FitError",
    "embed",
    "embed_many",
    "Embedded",
    "FacemorphError",
    "FileFormatError",
    "InvertedElementError",
    "MeshError",
    "MissingDependencyError",
    "OutsideHostError",
]
