"""facemorph: volume-preserving customization of cubic Hermite face models to skin scans.

The math core (``hermite``, ``mesh``, ``projection``, ``objective``, ``fit``, ``hostmesh``) imports torch and
numpy only; file formats, Open3D, trimesh and pyvista live in ``facemorph.io`` and the edge modules and are
imported only when used.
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
