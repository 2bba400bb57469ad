"""``write_scan``: a :class:`~.scan.Scan` written atomically in any scan format, keeping what the format
can hold."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ...errors import FileFormatError, require
from ..atomic import atomic_write
from .scan import SCAN_SUFFIXES, Scan


def write_scan(scan: Scan, path: str | os.PathLike, binary: bool = True) -> Path:
    """Write ``scan`` (in mm) atomically, by suffix (:data:`SCAN_SUFFIXES`); what the format can hold is kept:
    PLY all (binary or ASCII); OBJ points, colours, normals, faces; OFF points, colours, normals, faces; STL
    faces only; XYZ points, normals, colours (9 columns when both); PTS points and colours; PCD (binary or
    ASCII) points, normals, colours.

    Raises:
        FileFormatError: an unsupported suffix, or STL for a point cloud.
    """
    p = Path(path)
    suffix = p.suffix.lower()
    if suffix not in SCAN_SUFFIXES:
        raise FileFormatError(p, None, f"unsupported scan format {suffix!r}; use one of {', '.join(SCAN_SUFFIXES)}")
    if suffix == ".stl" and not scan.is_mesh:
        raise FileFormatError(p, None, "STL holds triangles; this scan is a point cloud")
    writer = {
        ".ply": lambda tmp: _write_ply(scan, tmp, binary),
        ".obj": lambda tmp: _write_obj(scan, tmp),
        ".stl": lambda tmp: _write_stl(scan, tmp),
        ".off": lambda tmp: _write_off(scan, tmp),
        ".xyz": lambda tmp: _write_xyz(scan, tmp, normals=True, colors=True),
        ".xyzn": lambda tmp: _write_xyz(scan, tmp, normals=True, colors=False),
        ".xyzrgb": lambda tmp: _write_xyz(scan, tmp, normals=False, colors=True),
        ".pts": lambda tmp: _write_pts(scan, tmp),
        ".pcd": lambda tmp: _write_pcd(scan, tmp, binary),
    }[suffix]
    return atomic_write(p, writer)


def _fmt_rows(a: np.ndarray, fmt: str = "%.10g") -> str:
    if not len(a):
        return ""
    buf = []
    import io

    s = io.StringIO()
    np.savetxt(s, a, fmt=fmt)
    buf.append(s.getvalue())
    return "".join(buf)


def _u8(colors: np.ndarray) -> np.ndarray:
    return np.round(np.clip(colors, 0, 1) * 255).astype(np.uint8)


def _write_ply(scan: Scan, tmp: str, binary: bool) -> None:
    fields = [("x", "<f8"), ("y", "<f8"), ("z", "<f8")]
    if scan.normals is not None:
        fields += [("nx", "<f8"), ("ny", "<f8"), ("nz", "<f8")]
    if scan.colors is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    v = np.zeros(scan.n_points, dtype=fields)
    v["x"], v["y"], v["z"] = scan.points.T
    if scan.normals is not None:
        v["nx"], v["ny"], v["nz"] = scan.normals.T
    if scan.colors is not None:
        c = _u8(scan.colors)
        v["red"], v["green"], v["blue"] = c.T
    ply_t = {"<f8": "double", "u1": "uchar"}
    head = ["ply", f"format {'binary_little_endian' if binary else 'ascii'} 1.0", "comment facemorph scan (mm)",
            f"element vertex {scan.n_points}"]
    head += [f"property {ply_t[t]} {n}" for n, t in fields]
    nf = len(scan.faces) if scan.faces is not None else 0  # 0 unless is_mesh
    if nf:
        head += [f"element face {nf}", "property list uchar int vertex_indices"]
    head.append("end_header")
    with open(tmp, "wb") as fh:
        fh.write(("\n".join(head) + "\n").encode("ascii"))
        if binary:
            fh.write(v.tobytes())
            if nf:
                f = np.zeros(nf, dtype=[("n", "u1"), ("v", "<i4", (3,))])
                f["n"], f["v"] = 3, scan.faces
                fh.write(f.tobytes())
        else:
            cols = [v[n].astype(np.float64) for n, _ in fields]
            fmt = " ".join("%.17g" if t == "<f8" else "%d" for _, t in fields)
            fh.write(_fmt_rows(np.stack(cols, 1), fmt).encode("ascii"))
            if nf:
                fh.write(_fmt_rows(np.c_[np.full(nf, 3), scan.faces], "%d").encode("ascii"))


def _write_obj(scan: Scan, tmp: str) -> None:
    with open(tmp, "w", encoding="utf-8", newline="\n") as fh:
        fh.write("# facemorph scan (mm)\n")
        vs = scan.points if scan.colors is None else np.c_[scan.points, scan.colors]
        fh.write("".join("v " + ln + "\n" for ln in _fmt_rows(vs, "%.17g").splitlines()))
        if scan.normals is not None:
            fh.write("".join("vn " + ln + "\n" for ln in _fmt_rows(scan.normals, "%.17g").splitlines()))
        if scan.is_mesh:
            assert scan.faces is not None  # is_mesh: it has triangles
            f = scan.faces + 1
            if scan.normals is not None:
                fh.write("".join(f"f {a}//{a} {b}//{b} {c}//{c}\n" for a, b, c in f.tolist()))
            else:
                fh.write(_fmt_rows(f, "f %d %d %d"))


def _write_stl(scan: Scan, tmp: str) -> None:
    trimesh = require("trimesh", "vis", "writing STL scans")
    tm = trimesh.Trimesh(scan.points, scan.faces, process=False)
    tm.export(tmp, file_type="stl")


def _write_off(scan: Scan, tmp: str) -> None:
    head = ("C" if scan.colors is not None else "") + ("N" if scan.normals is not None else "") + "OFF"
    cols = [scan.points]
    if scan.normals is not None:
        cols.append(scan.normals)
    if scan.colors is not None:
        cols.append(scan.colors)
    nf = len(scan.faces) if scan.faces is not None else 0  # 0 unless is_mesh
    with open(tmp, "w", encoding="utf-8", newline="\n") as fh:
        fh.write(f"{head}\n{scan.n_points} {nf} 0\n")
        fh.write(_fmt_rows(np.concatenate(cols, 1), "%.17g"))
        if nf:
            fh.write(_fmt_rows(np.c_[np.full(nf, 3), scan.faces], "%d"))


def _write_xyz(scan: Scan, tmp: str, normals: bool, colors: bool) -> None:
    cols = [scan.points]
    if normals and scan.normals is not None:
        cols.append(scan.normals)
    if colors and scan.colors is not None:
        cols.append(scan.colors)
    with open(tmp, "w", encoding="utf-8", newline="\n") as fh:
        fh.write(_fmt_rows(np.concatenate(cols, 1), "%.17g"))


def _write_pts(scan: Scan, tmp: str) -> None:
    cols = [scan.points] + ([_u8(scan.colors).astype(np.float64)] if scan.colors is not None else [])
    fmt = " ".join(["%.17g"] * 3 + (["%d"] * 3 if scan.colors is not None else []))
    with open(tmp, "w", encoding="utf-8", newline="\n") as fh:
        fh.write(f"{scan.n_points}\n")
        fh.write(_fmt_rows(np.concatenate(cols, 1), fmt))


def _write_pcd(scan: Scan, tmp: str, binary: bool) -> None:
    fields = [("x", "<f8"), ("y", "<f8"), ("z", "<f8")]
    if scan.normals is not None:
        fields += [("normal_x", "<f8"), ("normal_y", "<f8"), ("normal_z", "<f8")]
    if scan.colors is not None:
        fields += [("rgb", "<u4")]
    v = np.zeros(scan.n_points, dtype=fields)
    v["x"], v["y"], v["z"] = scan.points.T
    if scan.normals is not None:
        v["normal_x"], v["normal_y"], v["normal_z"] = scan.normals.T
    if scan.colors is not None:
        c = _u8(scan.colors).astype(np.uint32)
        v["rgb"] = (c[:, 0] << 16) | (c[:, 1] << 8) | c[:, 2]
    head = [
        "# .PCD v0.7 - Point Cloud Data file format (facemorph, mm)",
        "VERSION 0.7",
        "FIELDS " + " ".join(n for n, _ in fields),
        "SIZE " + " ".join(str(np.dtype(t).itemsize) for _, t in fields),
        "TYPE " + " ".join("F" if t == "<f8" else "U" for _, t in fields),
        "COUNT " + " ".join("1" for _ in fields),
        f"WIDTH {scan.n_points}",
        "HEIGHT 1",
        "VIEWPOINT 0 0 0 1 0 0 0",
        f"POINTS {scan.n_points}",
        f"DATA {'binary' if binary else 'ascii'}",
    ]
    with open(tmp, "wb") as fh:
        fh.write(("\n".join(head) + "\n").encode("ascii"))
        if binary:
            fh.write(v.tobytes())
        else:
            fmt = " ".join("%.17g" if t == "<f8" else "%d" for _, t in fields)
            fh.write(_fmt_rows(np.stack([v[n].astype(np.float64) for n, _ in fields], 1), fmt).encode("ascii"))
