"""``read_scan``: a scan file as a :class:`~.scan.Scan` in mm, dispatching on its suffix to the readers of
:mod:`.read_mesh` and :mod:`.read_cloud`; units as in :mod:`.units`.

Format notes:

- **PLY** (ASCII or binary; via trimesh's parser): ``x y z``, optional ``nx ny nz``, ``red green blue
  [alpha]`` (uchar 0..255 or float 0..1), optional faces. A PLY without faces is a point cloud.
- **OBJ**: ``v x y z [r g b]`` (vertex colours, the MeshLab/Meshroom extension), ``vn``, ``f`` with
  ``v``, ``v/vt``, ``v//vn`` or ``v/vt/vn`` references (negative ones too); polygons are fan-triangulated.
  Vertices keep the file's numbering (texture seams do not split them).
- **STL** (ASCII or binary; via trimesh): triangle soup, vertices merged where they coincide exactly.
- **OFF** / ``COFF`` / ``NOFF`` / ``CNOFF``: vertex colours and normals when the header says so.
- **XYZ**: rows ``x y z``, ``x y z nx ny nz`` (``.xyzn``, or six columns whose last three are unit
  vectors), ``x y z r g b`` (``.xyzrgb``, or six other columns), or nine columns ``x y z nx ny nz r g b``.
- **PTS** (Leica / Open3D): an optional first line with the point count, then ``x y z``, ``x y z i``,
  ``x y z r g b`` or ``x y z i r g b`` (intensity dropped). A 2-D iBUG landmark ``.pts`` is refused with a
  pointer to :mod:`facemorph.io.landmarks`.
- **PCD** (PCL): ``DATA ascii`` and ``binary`` are parsed here (fields ``x y z``, ``normal_x..z``,
  ``rgb``/``rgba`` packed or ``r g b``); ``binary_compressed`` is read with Open3D.

Colours are float64 in [0, 1], ``(N, 3)``.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np

from ...errors import FileFormatError
from .read_cloud import _read_pcd, _read_pts, _read_xyz
from .read_mesh import _read_obj, _read_off, _read_ply, _read_stl
from .scan import SCAN_SUFFIXES, Scan
from .units import resolve_units

log = logging.getLogger(__package__)  # one logger for the scans package, "facemorph.io.scans"


def read_scan(path: str | os.PathLike, units: str | None = "auto") -> Scan:
    """Read a scan file, dispatching on its suffix (:data:`SCAN_SUFFIXES`).

    Args:
        path: the file.
        units: ``"mm"``, ``"m"``, ``"cm"``, ``"um"``, or ``"auto"``/``None`` to infer from the size (with a
            :class:`UnitsWarning` when it rescales).

    Returns:
        a :class:`Scan` in mm; normals are renormalised (zero normals make the whole set ``None``).

    Raises:
        FileNotFoundError: no such file.
        FileFormatError: an unsupported suffix, a malformed file, an empty scan, or NaN/infinite coordinates
            (naming the file and, where known, the line).
    """
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(2, "no such file", str(p))
    suffix = p.suffix.lower()
    readers = {
        ".ply": _read_ply,
        ".obj": _read_obj,
        ".stl": _read_stl,
        ".off": _read_off,
        ".xyz": _read_xyz,
        ".xyzn": _read_xyz,
        ".xyzrgb": _read_xyz,
        ".pts": _read_pts,
        ".pcd": _read_pcd,
    }
    if suffix not in readers:
        raise FileFormatError(p, None, f"unsupported scan format {suffix!r}; expected one of {', '.join(SCAN_SUFFIXES)}")
    pts, normals, colors, faces = readers[suffix](p)
    return _finish(p, pts, normals, colors, faces, units)


def _finish(p: Path, pts, normals, colors, faces, units) -> Scan:
    pts = np.asarray(pts, dtype=np.float64).reshape(-1, 3)
    if len(pts) == 0:
        raise FileFormatError(p, None, "the scan has no points")
    bad = ~np.isfinite(pts).all(axis=1)
    if bad.any():
        idx = np.nonzero(bad)[0]
        raise FileFormatError(
            p, None, f"{len(idx)} point(s) have NaN or infinite coordinates (first at point index {int(idx[0])})"
        )
    if normals is not None:
        normals = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
        norm = np.linalg.norm(normals, axis=1)
        if not np.isfinite(normals).all() or (norm == 0).all():
            log.warning("%s: normals are missing or invalid; dropped", p)
            normals = None
        else:
            normals = normals / np.where(norm > 0, norm, 1.0)[:, None]
    if colors is not None:
        colors = np.asarray(colors, dtype=np.float64).reshape(-1, 3)
        if colors.size and colors.max() > 1.0:
            colors = colors / 255.0
        colors = np.clip(colors, 0.0, 1.0)
    u, scale = resolve_units(pts, units, str(p))
    if faces is not None:
        faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
        if len(faces) and (faces.min() < 0 or faces.max() >= len(pts)):
            raise FileFormatError(p, None, f"faces refer to vertices outside 1..{len(pts)}")
        if len(faces) == 0:
            faces = None
    return Scan(pts * scale, normals, colors, faces, str(p), u, scale)
