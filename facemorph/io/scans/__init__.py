"""Skin scans: triangle meshes (PLY, OBJ, STL, OFF) and point clouds (XYZ, PCD, PTS) as a :class:`Scan` in mm.

:mod:`.scan` the record and suffixes, :mod:`.units` units declared or inferred, :mod:`.read` ``read_scan``
(format notes) over :mod:`.read_mesh` and :mod:`.read_cloud`, :mod:`.write` ``write_scan``. Every name of
the former single ``facemorph.io.scans`` module is re-exported here.
"""

from __future__ import annotations

from .read import _finish, read_scan
from .read_cloud import _PCD_TYPES, _read_pcd, _read_pcd_open3d, _read_pts, _read_xyz, _split_normals_colors
from .read_mesh import _not_stl, _read_obj, _read_off, _read_ply, _read_stl
from .scan import CLOUD_SUFFIXES, MESH_SUFFIXES, SCAN_SUFFIXES, Scan
from .text import _data_lines, _float_rows, _text
from .units import METRE_BELOW, MICROMETRE_ABOVE, UNIT_SCALES, UnitsWarning, infer_units, log, resolve_units
from .write import (
    _fmt_rows,
    _u8,
    _write_obj,
    _write_off,
    _write_pcd,
    _write_ply,
    _write_pts,
    _write_stl,
    _write_xyz,
    write_scan,
)

__all__ = [
    "Scan",
    "UnitsWarning",
    "read_scan",
    "write_scan",
    "infer_units",
    "UNIT_SCALES",
    "MESH_SUFFIXES",
    "CLOUD_SUFFIXES",
    "SCAN_SUFFIXES",
    "METRE_BELOW",
    "MICROMETRE_ABOVE",
]
