"""facemorph: volume-preserving customization of cubic Hermite face models to skin scans."""

from __future__ import annotations

__version__ = "0.1.0"

from .errors import FacemorphError, FileFormatError, InvertedElementError, MeshError, MissingDependencyError
from .mesh import HermiteMesh, Marker, MeshGroup

__all__ = [
    "__version__",
    "HermiteMesh",
    "MeshGroup",
    "Marker",
    "FacemorphError",
    "FileFormatError",
    "InvertedElementError",
    "MeshError",
    "MissingDependencyError",
]
