"""The :class:`Scan` record (points in mm, optional normals, colours, triangles) and the file suffixes
scans are read from and written to."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from ...errors import FacemorphError, require

MESH_SUFFIXES = (".ply", ".obj", ".stl", ".off")
CLOUD_SUFFIXES = (".xyz", ".xyzn", ".xyzrgb", ".pcd", ".pts")
SCAN_SUFFIXES = MESH_SUFFIXES + CLOUD_SUFFIXES


@dataclass(frozen=True, eq=False)
class Scan:
    """A skin scan in millimetres.

    Attributes:
        points: ``(N, 3)`` float64, mm.
        normals: ``(N, 3)`` float64 unit vectors, or ``None``.
        colors: ``(N, 3)`` float64 in [0, 1], or ``None``.
        faces: ``(F, 3)`` int64 triangles (indices into ``points``), or ``None`` for a point cloud.
        path: the file it was read from (``None`` when built in code).
        units: the units of the file (``"mm"``, ``"m"``, ``"cm"``, ``"um"``).
        scale: the factor applied to the file's coordinates to give mm (``UNIT_SCALES[units]``).

    Example:
        >>> s = Scan(np.zeros((4, 3)) + np.arange(4)[:, None])
        >>> s.n_points, s.is_mesh
        (4, False)
    """

    points: np.ndarray
    normals: np.ndarray | None = None
    colors: np.ndarray | None = None
    faces: np.ndarray | None = None
    path: str | None = None
    units: str = "mm"
    scale: float = 1.0

    def __post_init__(self) -> None:
        pts = np.asarray(self.points, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise FacemorphError(f"{self._where()}: scan points must have shape (N, 3), got {pts.shape}")
        object.__setattr__(self, "points", pts)
        n = len(pts)
        for name in ("normals", "colors"):
            v = getattr(self, name)
            if v is not None:
                v = np.asarray(v, dtype=np.float64)
                if v.shape != (n, 3):
                    raise FacemorphError(f"{self._where()}: scan {name} must have shape ({n}, 3), got {v.shape}")
                object.__setattr__(self, name, v)
        if self.faces is not None:
            f = np.asarray(self.faces, dtype=np.int64).reshape(-1, 3)
            if len(f) and (f.min() < 0 or f.max() >= n):
                raise FacemorphError(f"{self._where()}: scan faces refer to vertices outside 0..{n - 1}")
            object.__setattr__(self, "faces", f)
        if self.path is not None:
            object.__setattr__(self, "path", str(self.path))

    def _where(self) -> str:
        return self.path or "scan"

    @property
    def n_points(self) -> int:
        return int(len(self.points))

    @property
    def is_mesh(self) -> bool:
        """Whether the scan has triangles."""
        return self.faces is not None and len(self.faces) > 0

    def bbox_diagonal(self) -> float:
        """The bounding-box diagonal (mm)."""
        return float(np.linalg.norm(np.ptp(self.points, axis=0))) if self.n_points else 0.0

    def replace(self, **changes) -> Scan:
        """A copy with some fields changed (``dataclasses.replace``)."""
        return dataclasses.replace(self, **changes)

    def select(self, keep: np.ndarray) -> Scan:
        """The points where ``keep`` (``(N,)`` bool, or indices) holds; triangles whose three vertices are all
        kept survive, renumbered."""
        keep = np.asarray(keep)
        mask = np.zeros(self.n_points, dtype=bool)
        if keep.dtype == bool:
            if keep.shape != (self.n_points,):
                raise FacemorphError(f"{self._where()}: mask has shape {keep.shape}, expected ({self.n_points},)")
            mask = keep
        else:
            mask[keep.astype(np.int64)] = True
        faces = None
        if self.faces is not None:
            new = np.cumsum(mask) - 1
            f = self.faces[mask[self.faces].all(axis=1)]
            faces = new[f]
        return self.replace(
            points=self.points[mask],
            normals=None if self.normals is None else self.normals[mask],
            colors=None if self.colors is None else self.colors[mask],
            faces=faces,
        )

    def to_open3d(self):
        """An ``open3d.geometry.PointCloud`` (points, normals, colours)."""
        o3d = require("open3d", "scan", "Scan.to_open3d")
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(self.points))
        if self.normals is not None:
            pc.normals = o3d.utility.Vector3dVector(self.normals)
        if self.colors is not None:
            pc.colors = o3d.utility.Vector3dVector(self.colors)
        return pc

    def to_trimesh(self):
        """A ``trimesh.Trimesh`` (a mesh scan) or ``trimesh.PointCloud``."""
        trimesh = require("trimesh", "vis", "Scan.to_trimesh")
        colors = None if self.colors is None else np.round(self.colors * 255).astype(np.uint8)
        if self.is_mesh:
            tm = trimesh.Trimesh(self.points, self.faces, vertex_colors=colors, process=False)
            if self.normals is not None:
                tm.vertex_normals = self.normals
            return tm
        return trimesh.PointCloud(self.points, colors=colors)

    def __repr__(self) -> str:
        parts = [f"{self.n_points} points"]
        if self.faces is not None and self.is_mesh:
            parts.append(f"{len(self.faces)} triangles")
        if self.normals is not None:
            parts.append("normals")
        if self.colors is not None:
            parts.append("colours")
        src = f", {self.path}" if self.path else ""
        unit = f", from {self.units} x{self.scale:g}" if self.units != "mm" else ""
        return f"Scan({', '.join(parts)}{unit}{src})"
