"""The plain parts of a mesh: face numbers, groups, markers, and the small result records."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor

from ..errors import MeshError

__all__ = ["FACE_NAMES", "FIRST", "InvertedReport", "Marker", "MeshGroup", "Tessellation", "face_xi"]


#: Hex faces in the order of an element's ``Faces:`` list in EX files (1-based).
FACE_NAMES = {1: "xi1=0", 2: "xi1=1", 3: "xi2=0", 4: "xi2=1", 5: "xi3=0", 6: "xi3=1"}

#: First-derivative multi-indices per element dimension.
FIRST: dict[int, list[tuple[int, ...]]] = {1: [(1,)], 2: [(1, 0), (0, 1)], 3: [(1, 0, 0), (0, 1, 0), (0, 0, 1)]}


@dataclass
class MeshGroup:
    """A named group: element indices, faces as ``(element index, face number 1..6)`` rows, node indices.

    Indices are positions in the mesh's arrays (not EX identifiers). For a 2-D (surface) mesh a face row is
    ``(element index, 0)``: the element itself.
    """

    elements: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    faces: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), dtype=np.int64))
    nodes: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))

    def __post_init__(self) -> None:
        self.elements = np.unique(np.asarray(self.elements, dtype=np.int64).reshape(-1))
        faces = np.asarray(self.faces, dtype=np.int64).reshape(-1, 2)
        self.faces = np.unique(faces, axis=0) if len(faces) else faces
        self.nodes = np.unique(np.asarray(self.nodes, dtype=np.int64).reshape(-1))

    def sizes(self) -> dict[str, int]:
        return {"elements": len(self.elements), "faces": len(self.faces), "nodes": len(self.nodes)}


@dataclass
class Marker:
    """A named material point: element index and ξ (``(dim,)``)."""

    name: str
    element: int
    xi: np.ndarray


class InvertedReport(NamedTuple):
    """Result of :meth:`HermiteMesh.inverted_elements`."""

    elements: np.ndarray  # indices of elements with det J <= 0 at a sample point
    element_ids: np.ndarray  # their EX identifiers
    min_jacobian: np.ndarray  # (E,) minimum sampled det J per element


def face_xi(face: int, uv: Tensor) -> Tensor:
    """Map face coordinates ``uv`` ``(..., 2)`` of hex face ``face`` (1..6) to element ξ ``(..., 3)``.

    The two free directions keep their order (e.g. face 3, ξ₂ = 0, has ``(u, v) = (ξ₁, ξ₃)``).
    """
    if face not in FACE_NAMES:
        raise MeshError(f"face number must be 1..6, got {face}")
    d, v = divmod(face - 1, 2)
    cols = [uv[..., 0], uv[..., 1]]
    cols.insert(d, torch.full_like(uv[..., 0], float(v)))
    return torch.stack(cols, dim=-1)


class Tessellation(NamedTuple):
    """Triangulated faces: per-vertex material coordinates kept for data transfer and projection seeds."""

    vertices: Tensor  # (..., V, 3)
    triangles: np.ndarray  # (T, 3)
    elements: Tensor  # (V,)
    faces: Tensor  # (V,)
    xi: Tensor  # (V, dim)
