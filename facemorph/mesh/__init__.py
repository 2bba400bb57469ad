"""Cubic Hermite (and multilinear) meshes as batched tensors: :class:`HermiteMesh`, parameters ``(..., P, 3)``
plus a topology shared by the batch, centred on the element DOF map (docs/design.md, "Mesh core").
Imports torch and numpy only. ``_mesh_from_state`` is here because ``torch.save`` pickles meshes by that name.
"""

from .hermite_mesh import HermiteMesh
from .hermite_mesh import _mesh_from_state as _mesh_from_state
from .measure import det3, gauss_dx_dxi
from .parts import FACE_NAMES, InvertedReport, Marker, MeshGroup, face_xi
from .parts import Tessellation as Tessellation

__all__ = ["FACE_NAMES", "HermiteMesh", "InvertedReport", "Marker", "MeshGroup", "det3", "face_xi", "gauss_dx_dxi"]
