"""facemorph: volume-preserving customization of cubic Hermite face models to skin scans.

The subpackages, in pipeline order (docs/design.md, "Package map"): mesh → io → scan → fit → hostmesh →
template → runs → batch, population → cli. The math core (``mesh``, ``fit`` with its ``projection`` and
``objective``, ``hostmesh``) imports torch and numpy only; file formats, Open3D, trimesh and pyvista live in
``facemorph.io`` and the edge stages and are imported only when used.

The README's main job in four names: ``load_config`` (a YAML run), ``run`` (it, into a run directory),
``read_mesh`` / ``write_ex`` (the meshes in and out). They load their stage on first use.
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
    "load_config",
    "run",
    "read_mesh",
    "write_ex",
]

# name -> (module, attribute): the edge stages (YAML, file formats, the run driver), imported on first use so
# that ``import facemorph`` loads the torch + numpy core only.
_LAZY = {
    "load_config": ("facemorph.runs.config", "load_config"),
    "run": ("facemorph.runs", "run"),
    "read_mesh": ("facemorph.io", "read_mesh"),
    "write_ex": ("facemorph.io.exformat", "write_ex"),
}


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        module, attr = _LAZY[name]
        value = getattr(importlib.import_module(module), attr)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'facemorph' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))
