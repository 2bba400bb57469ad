"""Readers of point-cloud scan files: XYZ (``.xyz``/``.xyzn``/``.xyzrgb``), PTS, PCD.

Each returns ``(points, normals, colors, None)`` in the file's units; :func:`~.read.read_scan` checks and
scales them.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from ...errors import FileFormatError, require
from .text import _data_lines, _float_rows, _text


def _split_normals_colors(p: Path, rows: np.ndarray, suffix: str, first_line: int):
    n = rows.shape[1]
    pts = rows[:, :3]
    normals = colors = None
    if n == 3:
        pass
    elif n == 6:
        extra = rows[:, 3:6]
        unit = np.abs(np.linalg.norm(extra, axis=1) - 1.0) < 1e-3
        if suffix == ".xyzn" or (suffix != ".xyzrgb" and unit.all()):
            normals = extra
        else:
            colors = extra
    elif n == 9:
        normals, colors = rows[:, 3:6], rows[:, 6:9]
    else:
        raise FileFormatError(p, first_line, f"rows have {n} numbers; expected 3 (xyz), 6 (xyz + normals or rgb) or 9")
    return pts, normals, colors


def _read_xyz(p: Path):
    lines = _data_lines(_text(p))
    rows = _float_rows(p, lines, "point")
    if not lines:
        return rows, None, None, None
    pts, normals, colors = _split_normals_colors(p, rows, p.suffix.lower(), lines[0][0])
    return pts, normals, colors, None


def _read_pts(p: Path):
    text = _text(p)
    if re.search(r"^\s*(version|n_points)\s*:", text, flags=re.M) or "{" in text:
        raise FileFormatError(
            p, 1, "this is an iBUG/menpo landmark .pts file (version / n_points / { }), not a point cloud; "
            "read landmarks with facemorph.io.landmarks.read_landmarks"
        )
    lines = _data_lines(text, "//")
    if lines and len(lines[0][1].split()) == 1:
        no, cnt = lines[0]
        try:
            count = int(cnt)
        except ValueError:
            raise FileFormatError(p, no, f"expected the point count, got {cnt!r}") from None
        lines = lines[1:]
        if count != len(lines):
            raise FileFormatError(p, no, f"the file says {count} points but has {len(lines)} rows")
    rows = _float_rows(p, lines, "point")
    if not lines:
        return rows, None, None, None
    n = rows.shape[1]
    colors = None
    if n == 3 or n == 4:
        pass
    elif n == 6:
        colors = rows[:, 3:6]
    elif n == 7:
        colors = rows[:, 4:7]
    else:
        raise FileFormatError(p, lines[0][0], f"rows have {n} numbers; expected x y z [intensity] [r g b]")
    return rows[:, :3], None, colors, None


_PCD_TYPES = {("F", 4): "<f4", ("F", 8): "<f8", ("I", 1): "i1", ("I", 2): "<i2", ("I", 4): "<i4", ("I", 8): "<i8",
              ("U", 1): "u1", ("U", 2): "<u2", ("U", 4): "<u4", ("U", 8): "<u8"}


def _read_pcd(p: Path):
    raw = p.read_bytes()
    header: dict[str, list[str]] = {}
    pos, no = 0, 0
    while True:
        end = raw.find(b"\n", pos)
        if end < 0:
            raise FileFormatError(p, no + 1, "the PCD header has no DATA line")
        no += 1
        line = raw[pos:end].decode("ascii", errors="replace").strip()
        pos = end + 1
        if not line or line.startswith("#"):
            continue
        key, *vals = line.split()
        header[key.upper()] = vals
        if key.upper() == "DATA":
            break
    try:
        fields = header["FIELDS"]
        sizes = [int(s) for s in header.get("SIZE", ["4"] * len(fields))]
        types = header.get("TYPE", ["F"] * len(fields))
        counts = [int(c) for c in header.get("COUNT", ["1"] * len(fields))]
        npts = int(header["POINTS"][0]) if "POINTS" in header else int(header["WIDTH"][0]) * int(header.get("HEIGHT", ["1"])[0])
        kind = header["DATA"][0].lower()
    except (KeyError, ValueError, IndexError) as exc:
        raise FileFormatError(p, no, f"bad PCD header: {exc}") from None
    if not (len(fields) == len(sizes) == len(types) == len(counts)):
        raise FileFormatError(p, no, "PCD FIELDS, SIZE, TYPE and COUNT have different lengths")
    if kind == "binary_compressed":
        return _read_pcd_open3d(p)
    cols: list[tuple[str, str]] = []
    for f, s, t, c in zip(fields, sizes, types, counts):
        dt = _PCD_TYPES.get((t.upper(), s))
        if dt is None:
            raise FileFormatError(p, no, f"unsupported PCD field {f!r} type {t}{s}")
        for k in range(c):
            cols.append((f if c == 1 else f"{f}_{k}", dt))
    if kind == "ascii":
        lines = [(no + i + 1, ln) for i, ln in enumerate(raw[pos:].decode("ascii", errors="replace").splitlines()) if ln.strip()]
        rows = _float_rows(p, lines, "point") if lines else np.zeros((0, len(cols)))
        if rows.shape[0] != npts:
            raise FileFormatError(p, None, f"the header says {npts} points but the data have {rows.shape[0]} rows")
        if rows.shape[0] and rows.shape[1] != len(cols):
            raise FileFormatError(p, lines[0][0], f"rows have {rows.shape[1]} numbers; the header has {len(cols)} fields")
        data = {name: rows[:, i].astype(dt) for i, (name, dt) in enumerate(cols)}
    elif kind == "binary":
        dtype = np.dtype(cols)
        need = npts * dtype.itemsize
        if len(raw) - pos < need:
            raise FileFormatError(p, None, f"binary PCD data too short: {len(raw) - pos} bytes for {npts} points")
        arr = np.frombuffer(raw, dtype=dtype, count=npts, offset=pos)
        data = {name: arr[name] for name, _ in cols}
    else:
        raise FileFormatError(p, no, f"unsupported PCD DATA {kind!r}")
    for axis in ("x", "y", "z"):
        if axis not in data:
            raise FileFormatError(p, None, f"PCD has no field {axis!r}")
    pts = np.stack([data["x"], data["y"], data["z"]], axis=1).astype(np.float64)
    normals = (
        np.stack([data[k] for k in ("normal_x", "normal_y", "normal_z")], axis=1).astype(np.float64)
        if {"normal_x", "normal_y", "normal_z"} <= set(data)
        else None
    )
    colors = None
    packed = data.get("rgb", data.get("rgba"))
    if packed is not None:
        # PCL packs 8-bit r, g, b into the bits of a float32 (or a uint32): 0x00RRGGBB.
        a = np.asarray(packed)
        bits = a.astype(np.float32).view(np.uint32) if a.dtype.kind == "f" else a.astype(np.uint32)
        colors = np.stack([(bits >> 16) & 255, (bits >> 8) & 255, bits & 255], axis=1).astype(np.float64) / 255.0
    elif {"r", "g", "b"} <= set(data):
        colors = np.stack([data["r"], data["g"], data["b"]], axis=1).astype(np.float64)
    return pts, normals, colors, None


def _read_pcd_open3d(p: Path):
    o3d = require("open3d", "scan", "reading binary_compressed PCD files")
    pc = o3d.io.read_point_cloud(str(p), format="pcd")
    pts = np.asarray(pc.points)
    if len(pts) == 0:
        raise FileFormatError(p, None, "Open3D read no points from this PCD file")
    return (
        pts,
        np.asarray(pc.normals) if pc.has_normals() else None,
        np.asarray(pc.colors) if pc.has_colors() else None,
        None,
    )
