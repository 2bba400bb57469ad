"""The mesh core: cubic Hermite (and multilinear) meshes as batched tensors, torch and numpy only.

:mod:`.hermite` the 1-D bases, tensor products and Gauss rules; :class:`HermiteMesh` (:mod:`.hermite_mesh`, with
parts, measure, faces, matrices, state): parameters ``(..., P, 3)`` over a shared topology (docs/design.md,
"Mesh core"); :mod:`.builders` boxes, shells, structured maps; :mod:`.synthetic` exactly volume-preserving
test deformations. ``_mesh_from_state`` is here because ``torch.save`` pickles meshes by that name.
"""

from .hermite_mesh import HermiteMesh
from .hermite_mesh import _mesh_from_state as _mesh_from_state
from .measure import det3, gauss_dx_dxi
from .parts import FACE_NAMES, InvertedReport, Marker, MeshGroup, face_xi
from .parts import Tessellation as Tessellation

__all__ = ["FACE_NAMES", "HermiteMesh", "InvertedReport", "Marker", "MeshGroup", "det3", "face_xi", "gauss_dx_dxi"]
