"""Export of Hermite meshes to triangle surfaces (trimesh, pyvista) and VTK volume grids.

Surfaces come from :meth:`HermiteMesh.tessellate` (a face group, or the external faces), with the
vertices that faces share merged *topologically* (by the nodes of the edge or corner they lie on), so a
closed mesh gives a watertight surface, oriented outward. Every vertex keeps its material coordinates:
element identifier, face number and ξ.

Volumes become a :class:`pyvista.UnstructuredGrid` with every element subdivided into ``resolution**3``
VTK hexahedra (``resolution**2`` quads for a surface mesh). Points are *per element* (not merged across
elements), so point data that jump between elements (det J, ξ) stay exact.

trimesh and pyvista are imported inside the functions that need them.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor

from ..errors import ConfigError, FileFormatError, MeshError, require
from ..mesh import HermiteMesh
from .atomic import atomic_write

__all__ = [
    "SurfaceArrays",
    "surface_arrays",
    "volume_sample_points",
    "to_trimesh",
    "to_pyvista_surface",
    "to_unstructured_grid",
    "export",
    "EXPORT_FORMATS",
    "SURFACE_FORMATS",
    "VOLUME_FORMATS",
    "ZINC_TO_VTK_HEX",
    "ZINC_TO_VTK_QUAD",
]

#: VTK_HEXAHEDRON corner i is Zinc local node ZINC_TO_VTK_HEX[i]. VTK walks the bottom face round
#: ((0,0,0), (1,0,0), (1,1,0), (0,1,0)) then the top; Zinc numbers n = i₁ + 2 i₂ + 4 i₃.
ZINC_TO_VTK_HEX = np.array([0, 1, 3, 2, 4, 5, 7, 6])
#: The same for VTK_QUAD.
ZINC_TO_VTK_QUAD = np.array([0, 1, 3, 2])

SURFACE_FORMATS = (".vtp", ".ply", ".obj", ".stl")
VOLUME_FORMATS = (".vtu",)
EXPORT_FORMATS = VOLUME_FORMATS + SURFACE_FORMATS

PointData = Mapping[str, Callable[[Tensor, Tensor], object] | np.ndarray | Tensor]


class SurfaceArrays(NamedTuple):
    """A merged, outward-oriented triangulation of mesh faces (numpy, float64)."""

    vertices: np.ndarray  # (V, 3) mm
    triangles: np.ndarray  # (T, 3) int64
    elements: np.ndarray  # (V,) element index
    element_ids: np.ndarray  # (V,) EX element identifier
    faces: np.ndarray  # (V,) face number 1..6 (0 for a 2-D element)
    xi: np.ndarray  # (V, dim)


def _single(mesh: HermiteMesh) -> HermiteMesh:
    if len(mesh.batch_shape):
        raise MeshError(
            f"export takes one mesh, not a batch {tuple(mesh.batch_shape)}: pass mesh.with_params(mesh.params[i])"
        )
    return mesh


def _numpy(x) -> np.ndarray:
    if isinstance(x, Tensor):
        return x.detach().cpu().numpy()
    return np.asarray(x)


def surface_arrays(mesh: HermiteMesh, group: str | None = None, resolution: int = 4, faces=None) -> SurfaceArrays:
    """Triangulate a face group (or the given ``faces``, or the external faces) and merge shared vertices.

    Args:
        mesh: a single (unbatched) 2-D or 3-D mesh.
        group: face group name; ``None`` with ``faces=None`` takes the external faces.
        resolution: grid intervals per face side (``2 * resolution**2`` triangles per face).
        faces: optional ``(F, 2)`` rows ``(element index, face number)``.

    Vertices on a shared corner or edge are merged when the faces share the nodes of that corner or edge;
    an edge whose two end nodes are the same node (collapsed) is merged into that node. Triangles made
    degenerate by merging are dropped. Triangles are outward for right-handed elements and flipped on faces
    of left-handed elements (det J < 0 at the face centre), so they are outward either way.

    Raises:
        MeshError: a batched or 1-D mesh, an unknown group, a group without faces.
    """
    mesh = _single(mesh)
    if mesh.dim not in (2, 3):
        raise MeshError(f"surfaces need a 2-D or 3-D mesh, got dimension {mesh.dim}")
    faces = mesh.faces_of(group) if faces is None else np.asarray(faces, np.int64).reshape(-1, 2)
    r = int(resolution)
    with torch.no_grad():
        tess = mesh.tessellate(resolution=r, faces=faces)
        tris = tess.triangles.copy()
        if mesh.dim == 3 and len(faces):
            centre_el, centre_xi = mesh.face_points(faces, torch.full((1, 2), 0.5, dtype=mesh.dtype))
            left = _numpy(mesh.jacobian(centre_el, centre_xi)) < 0
            if left.any():
                tf = tris.reshape(len(faces), -1, 3)
                tf[left] = tf[left][..., [0, 2, 1]]
                tris = tf.reshape(-1, 3)
    verts = _numpy(tess.vertices).astype(np.float64)
    elements = _numpy(tess.elements).astype(np.int64)
    face_no = _numpy(tess.faces).astype(np.int64)
    xi = _numpy(tess.xi).astype(np.float64)

    keys = _vertex_keys(mesh, faces, r)
    _, first, inverse = np.unique(keys.reshape(-1, 4), axis=0, return_index=True, return_inverse=True)
    inverse = inverse.reshape(-1)
    # Keep the tessellation's order: number merged vertices by their first occurrence.
    order = np.argsort(first)
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    keep = first[order]
    tri = rank[inverse][tris]
    good = (tri[:, 0] != tri[:, 1]) & (tri[:, 1] != tri[:, 2]) & (tri[:, 0] != tri[:, 2])
    tri = tri[good]
    used = np.zeros(len(keep), dtype=bool)
    used[tri.reshape(-1)] = True
    if not used.all():
        remap = np.cumsum(used) - 1
        tri = remap[tri]
        keep = keep[used]
    return SurfaceArrays(
        verts[keep],
        tri.astype(np.int64),
        elements[keep],
        mesh.element_ids[elements[keep]],
        face_no[keep],
        xi[keep],
    )


def _vertex_keys(mesh: HermiteMesh, faces: np.ndarray, r: int) -> np.ndarray:
    """``(F, (r + 1)², 4)`` topological keys ``(kind, a, b, c)`` of every per-face grid vertex of ``faces``:
    vertices with equal keys are one vertex of the surface (a shared node, edge point or face interior)."""
    F, n1 = len(faces), r + 1
    if mesh.dim == 3:
        corner_local = np.stack([mesh.face_nodes(f) for f in range(1, 7)])  # (6, 4), u fastest
        G = mesh.element_nodes[faces[:, 0][:, None], corner_local[faces[:, 1] - 1]]  # (F, 4)
    else:
        G = mesh.element_nodes[faces[:, 0]]  # (F, 4)
    iv, iu = np.divmod(np.arange(n1 * n1), n1)  # vertex q = iv * (r + 1) + iu
    iu = np.broadcast_to(iu, (F, n1 * n1))
    iv = np.broadcast_to(iv, (F, n1 * n1))
    fidx = np.broadcast_to(np.arange(F)[:, None], (F, n1 * n1))
    keys = np.stack([np.full((F, n1 * n1), 2), fidx, iu, iv], -1).astype(np.int64)  # interior: unique per face
    bu, bv = (iu == 0) | (iu == r), (iv == 0) | (iv == r)
    # Edges: (end node a, end node b, position t from a) per kind of boundary.
    for sel, ca, cb, t in (
        (bv & ~bu & (iv == 0), 0, 1, iu),
        (bv & ~bu & (iv == r), 2, 3, iu),
        (bu & ~bv & (iu == 0), 0, 2, iv),
        (bu & ~bv & (iu == r), 1, 3, iv),
    ):
        a = np.broadcast_to(G[:, ca : ca + 1], sel.shape)[sel]
        b = np.broadcast_to(G[:, cb : cb + 1], sel.shape)[sel]
        tt = t[sel]
        lo, hi = np.minimum(a, b), np.maximum(a, b)
        tpos = np.where(a < b, tt, r - tt)
        collapsed = a == b
        keys[sel] = np.where(
            collapsed[:, None],
            np.stack([np.zeros_like(a), a, np.zeros_like(a), np.zeros_like(a)], -1),
            np.stack([np.ones_like(a), lo, hi, tpos], -1),
        )
    corner = bu & bv
    cidx = (iu == r).astype(np.int64) + 2 * (iv == r).astype(np.int64)
    cn = np.take_along_axis(G, cidx, axis=1)
    keys[corner] = np.stack([np.zeros_like(cn[corner]), cn[corner], np.zeros_like(cn[corner]), np.zeros_like(cn[corner])], -1)
    return keys


def to_trimesh(mesh: HermiteMesh, group: str | None = None, resolution: int = 4):
    """A :class:`trimesh.Trimesh` of a face group (or the external faces).

    Vertices shared by faces are merged (see :func:`surface_arrays`); ``vertex_attributes`` hold
    ``element_id`` ``(V,)`` (EX identifiers), ``face`` ``(V,)`` and ``xi`` ``(V, dim)``.

    Example:
        >>> from facemorph.mesh.builders import box_mesh
        >>> tm = to_trimesh(box_mesh((1, 1, 1)), resolution=2)
        >>> tm.is_watertight, round(float(tm.volume), 6)
        (True, 1.0)
    """
    trimesh = require("trimesh", "vis", "facemorph.io.meshes.to_trimesh")
    s = surface_arrays(mesh, group, resolution)
    return trimesh.Trimesh(
        vertices=s.vertices,
        faces=s.triangles,
        vertex_attributes={"element_id": s.element_ids, "face": s.faces, "xi": s.xi},
        process=False,
    )


def to_pyvista_surface(mesh: HermiteMesh, group: str | None = None, resolution: int = 4):
    """A triangulated :class:`pyvista.PolyData` of a face group (or the external faces).

    Point data: ``element_id``, ``face``, ``xi`` (as in :func:`to_trimesh`).
    """
    pv = require("pyvista", "vis", "facemorph.io.meshes.to_pyvista_surface")
    s = surface_arrays(mesh, group, resolution)
    poly = pv.PolyData.from_regular_faces(s.vertices, s.triangles)
    poly.point_data["element_id"] = s.element_ids
    poly.point_data["face"] = s.faces
    poly.point_data["xi"] = s.xi
    return poly


def _group_elements(mesh: HermiteMesh, group: str | None) -> np.ndarray:
    if group is None:
        return np.arange(mesh.n_elements)
    if group not in mesh.groups:
        raise MeshError(f"no group {group!r}; groups are {sorted(mesh.groups)}")
    g = mesh.groups[group]
    els = g.elements if len(g.elements) else np.unique(g.faces[:, 0])
    if len(els) == 0:
        raise MeshError(f"group {group!r} has no elements")
    return els


def volume_sample_points(mesh: HermiteMesh, resolution: int = 2, elements=None) -> tuple[Tensor, Tensor]:
    """The points of :func:`to_unstructured_grid`: element indices ``(N,)`` and ξ ``(N, dim)``.

    ``N = len(elements) * (resolution + 1)**dim``, element-major, then a grid over ξ with ξ₁ fastest.
    """
    r = int(resolution)
    if r < 1:
        raise ConfigError("resolution must be >= 1")
    els = np.arange(mesh.n_elements) if elements is None else np.asarray(elements, np.int64).reshape(-1)
    grid = mesh.sample_grid(r + 1, include_boundary=True)  # (n, dim), ξ₁ fastest
    el = torch.as_tensor(els, device=mesh.device).repeat_interleave(len(grid))
    return el, grid.repeat(len(els), 1)


def _cells(n_el: int, r: int, dim: int) -> np.ndarray:
    """Sub-cell connectivity ``(n_el * r**dim, 2**dim)`` in VTK order."""
    n1 = r + 1
    c = np.stack(np.meshgrid(*[np.arange(r)] * dim, indexing="ij"), -1).reshape(-1, dim)[:, ::-1]  # ξ₁ fastest
    loc = np.array([[(n >> d) & 1 for d in range(dim)] for n in range(2**dim)])
    strides = n1 ** np.arange(dim)
    local = ((c[:, None, :] + loc[None]) * strides).sum(-1)  # (r**dim, 2**dim) Zinc order
    local = local[:, ZINC_TO_VTK_HEX if dim == 3 else ZINC_TO_VTK_QUAD]
    off = (np.arange(n_el) * n1**dim)[:, None, None]
    return (local[None] + off).reshape(-1, 2**dim)


def to_unstructured_grid(
    mesh: HermiteMesh,
    resolution: int = 2,
    point_data: PointData | None = None,
    group: str | None = None,
):
    """A :class:`pyvista.UnstructuredGrid` of the mesh's elements (or a group's), subdivided.

    Every element becomes ``resolution**3`` VTK hexahedra (``resolution**2`` quads for a 2-D mesh) on a
    uniform ξ grid; the corners are exact points of the Hermite geometry, the cells between them trilinear.

    Args:
        mesh: a single (unbatched) 2-D or 3-D mesh.
        resolution: subdivisions per ξ direction.
        point_data: extra point arrays by name: a callable ``f(elements (N,), xi (N, dim)) -> (N, ...)``
            (tensor or array), an array ``(N, ...)`` laid out as :func:`volume_sample_points`, or an array
            ``(E', ...)`` with one row per exported element (repeated on its points).
        group: export only this group's elements.

    Point data: ``element_id`` (EX identifier), ``xi`` ``(N, dim)``, ``jacobian`` (det ∂x/∂ξ; the area
    element for a 2-D mesh), plus ``point_data``. Cell data: ``element_id``.

    Raises:
        MeshError: a batched or 1-D mesh, an unknown group, a point-data array of the wrong length.
    """
    pv = require("pyvista", "vis", "facemorph.io.meshes.to_unstructured_grid")
    mesh = _single(mesh)
    if mesh.dim not in (2, 3):
        raise MeshError(f"a volume grid needs a 2-D or 3-D mesh, got dimension {mesh.dim}")
    r = int(resolution)
    els = _group_elements(mesh, group)
    el, xi = volume_sample_points(mesh, r, els)
    with torch.no_grad():
        pts = _numpy(mesh.evaluate(el, xi)).astype(np.float64)
        jac = _numpy(mesh.jacobian(el, xi)).astype(np.float64)
    cells = _cells(len(els), r, mesh.dim)
    ctype = pv.CellType.HEXAHEDRON if mesh.dim == 3 else pv.CellType.QUAD
    grid = pv.UnstructuredGrid({ctype: cells}, pts)
    el_np = _numpy(el)
    grid.point_data["element_id"] = mesh.element_ids[el_np]
    grid.point_data["xi"] = _numpy(xi).astype(np.float64)
    grid.point_data["jacobian"] = jac
    grid.cell_data["element_id"] = np.repeat(mesh.element_ids[els], r**mesh.dim)
    n_pts, n_per = len(pts), (r + 1) ** mesh.dim
    for name, value in (point_data or {}).items():
        if callable(value):
            with torch.no_grad():
                arr = _numpy(value(el, xi))
        else:
            arr = _numpy(value)
        if arr.shape[:1] == (len(els),) and len(els) != n_pts:
            arr = np.repeat(arr, n_per, axis=0)
        if arr.shape[:1] != (n_pts,):
            raise MeshError(
                f"point_data[{name!r}] has leading size {arr.shape[:1]}; expected {n_pts} points or {len(els)} elements"
            )
        grid.point_data[name] = arr
    return grid




def export(
    mesh: HermiteMesh,
    path: str | os.PathLike,
    group: str | None = None,
    resolution: int | None = None,
    point_data: PointData | None = None,
) -> Path:
    """Write a mesh for viewing, by suffix: ``.vtu`` (volume grid), ``.vtp``, ``.ply``, ``.obj``, ``.stl``.

    Surfaces are a face group's (``group``) or the external faces; a ``.vtu`` takes a group's elements.
    ``resolution`` defaults to 2 for volumes and 4 for surfaces. ``.ply`` keeps ``element_id``, ``face`` and
    ``xi1..xi3`` as vertex properties; ``.vtp``/``.vtu`` keep all point data. The file is written to a
    temporary file first and moved into place, so readers never see half a file.

    Raises:
        FileFormatError: an unsupported suffix.
        MeshError: see :func:`surface_arrays` and :func:`to_unstructured_grid`.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in EXPORT_FORMATS:
        raise FileFormatError(path, None, f"unsupported export format {suffix!r}; use one of {', '.join(EXPORT_FORMATS)}")
    if suffix == ".vtu":
        grid = to_unstructured_grid(mesh, resolution or 2, point_data=point_data, group=group)
        return atomic_write(path, lambda tmp: grid.save(tmp, binary=True))
    res = resolution or 4
    if suffix == ".vtp":
        poly = to_pyvista_surface(mesh, group, res)
        return atomic_write(path, lambda tmp: poly.save(tmp, binary=True))
    trimesh = require("trimesh", "vis", f"export to {suffix}")
    s = surface_arrays(mesh, group, res)
    attrs = {}
    if suffix == ".ply":
        # Plain PLY scalar properties (no int64, no lists) so that any PLY reader accepts them.
        attrs = {"element_id": s.element_ids.astype(np.int32), "face": s.faces.astype(np.int32)}
        attrs.update({f"xi{i + 1}": s.xi[:, i] for i in range(s.xi.shape[1])})
    tm = trimesh.Trimesh(vertices=s.vertices, faces=s.triangles, vertex_attributes=attrs, process=False)
    return atomic_write(path, lambda tmp: tm.export(tmp, file_type=suffix[1:]))
