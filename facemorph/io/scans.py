"""Skin scans: triangle meshes (PLY, OBJ, STL, OFF) and point clouds (XYZ, PCD, PTS) as a :class:`Scan`.

A :class:`Scan` holds points in millimetres (``DESIGN.md`` §3) with optional per-point normals, colours and
triangles. The units of the file are declared (``units="mm"``, ``"m"``, ``"um"``) or inferred from the
size: a face scan's bounding-box diagonal is some 100–500 mm, so a diagonal below :data:`METRE_BELOW`
is read as metres and one above :data:`MICROMETRE_ABOVE` as micrometres, scaled to mm with a
:class:`UnitsWarning` (and a log line) that says so.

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

import dataclasses
import logging
import os
import re
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np

from ..errors import FacemorphError, FileFormatError, UnitsWarning, require  # UnitsWarning re-exported
from .atomic import atomic_write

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

log = logging.getLogger(__name__)

#: Scale from a unit to millimetres.
UNIT_SCALES = {"mm": 1.0, "m": 1000.0, "cm": 10.0, "um": 1e-3}
#: A bounding-box diagonal below this (in the file's numbers) is taken as metres when units are inferred.
METRE_BELOW = 5.0
#: A bounding-box diagonal above this is taken as micrometres (a 5 m face scan is not plausible in mm).
MICROMETRE_ABOVE = 5000.0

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
    normals: Optional[np.ndarray] = None
    colors: Optional[np.ndarray] = None
    faces: Optional[np.ndarray] = None
    path: Optional[str] = None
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

    def replace(self, **changes) -> "Scan":
        """A copy with some fields changed (``dataclasses.replace``)."""
        return dataclasses.replace(self, **changes)

    def select(self, keep: np.ndarray) -> "Scan":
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
        if self.is_mesh:
            parts.append(f"{len(self.faces)} triangles")
        if self.normals is not None:
            parts.append("normals")
        if self.colors is not None:
            parts.append("colours")
        src = f", {self.path}" if self.path else ""
        unit = f", from {self.units} x{self.scale:g}" if self.units != "mm" else ""
        return f"Scan({', '.join(parts)}{unit}{src})"


# ---------------------------------------------------------------------------------------------- units
def infer_units(points: np.ndarray) -> str:
    """``"m"``, ``"um"`` or ``"mm"`` from the bounding-box diagonal of ``points`` (see module notes)."""
    diag = float(np.linalg.norm(np.ptp(points, axis=0))) if len(points) else 0.0
    if 0 < diag < METRE_BELOW:
        return "m"
    if diag > MICROMETRE_ABOVE:
        return "um"
    return "mm"


def resolve_units(points: np.ndarray, units: str | None, what: str) -> tuple[str, float]:
    """The units of ``points`` (declared, or inferred with a :class:`UnitsWarning`) and the scale to mm."""
    if units in (None, "auto"):
        u = infer_units(points)
        if u != "mm":
            diag = float(np.linalg.norm(np.ptp(points, axis=0)))
            msg = (
                f"{what}: no units given and the bounding-box diagonal is {diag:.4g}, which looks like "
                f"{'metres' if u == 'm' else 'micrometres'}; scaled by {UNIT_SCALES[u]:g} to millimetres "
                f"(pass units='mm' to keep the numbers as they are)"
            )
            warnings.warn(msg, UnitsWarning, stacklevel=3)
            log.info("%s", msg)
        return u, UNIT_SCALES[u]
    if units not in UNIT_SCALES:
        raise FacemorphError(f"{what}: unknown units {units!r}; use one of {sorted(UNIT_SCALES)} or 'auto'")
    return units, UNIT_SCALES[units]


# ---------------------------------------------------------------------------------------------- reading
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


def _text(p: Path) -> str:
    try:
        return p.read_text(encoding="utf-8", errors="replace")
    except UnicodeDecodeError as exc:  # pragma: no cover - errors='replace' never raises
        raise FileFormatError(p, None, f"not a text file: {exc}") from exc


def _float_rows(p: Path, lines: list[tuple[int, str]], what: str) -> np.ndarray:
    """Parse rows of numbers (all with the same count) or fail naming the first bad line."""
    if not lines:
        return np.zeros((0, 3))
    try:
        rows = [ln.split() for _, ln in lines]
        ncol = len(rows[0])
        if any(len(r) != ncol for r in rows):
            raise ValueError
        return np.array(rows, dtype=np.float64)
    except ValueError:
        ncol = len(lines[0][1].split())
        for no, ln in lines:
            toks = ln.split()
            if len(toks) != ncol:
                raise FileFormatError(p, no, f"{what}: expected {ncol} numbers, got {len(toks)}") from None
            try:
                [float(t) for t in toks]
            except ValueError:
                raise FileFormatError(p, no, f"{what}: not a number in {ln.strip()!r}") from None
        raise  # pragma: no cover


def _data_lines(text: str, comment: str = "#") -> list[tuple[int, str]]:
    out = []
    for no, ln in enumerate(text.splitlines(), 1):
        s = ln.split(comment, 1)[0].strip()
        if s:
            out.append((no, s))
    return out


def _read_ply(p: Path):
    trimesh = require("trimesh", "vis", "reading PLY scans")
    try:
        with open(p, "rb") as fh:
            kw = trimesh.exchange.ply.load_ply(fh)
    except Exception as exc:  # trimesh raises ValueError/KeyError/... on malformed files
        raise FileFormatError(p, None, f"malformed PLY: {type(exc).__name__}: {exc}") from exc
    raw = kw.get("metadata", {}).get("_ply_raw", {})
    for name, el in raw.items():  # trimesh's ASCII reader returns what is there when the file ends early
        if not isinstance(el, dict) or not isinstance(el.get("length"), (int, np.integer)):
            continue
        data = el.get("data")
        cols = list(data.values()) if isinstance(data, dict) else [data]
        got = min((len(c) for c in cols if hasattr(c, "__len__")), default=None)
        if got is not None and got < el["length"]:
            raise FileFormatError(p, None, f"truncated PLY: the header declares {el['length']} {name} elements, the "
                                           f"file holds {got}")
    vert = raw.get("vertex", {}).get("data")
    # trimesh gives a structured array for binary PLY and a dict of (N, 1) arrays for ASCII PLY.
    if hasattr(vert, "dtype") and vert.dtype.names is not None:
        cols = {n: np.asarray(vert[n]).reshape(-1) for n in vert.dtype.names}
    elif isinstance(vert, dict):
        cols = {n: np.asarray(v).reshape(len(v), -1)[:, 0] for n, v in vert.items() if np.asarray(v).ndim <= 2}
    else:
        pts = np.asarray(kw.get("vertices", np.zeros((0, 3))))
        return pts, None, None, kw.get("faces")
    names = set(cols)
    for c in ("x", "y", "z"):
        if c not in names:
            raise FileFormatError(p, None, f"PLY vertex element has no {c!r} property")
    pts = np.stack([cols[c] for c in ("x", "y", "z")], axis=1).astype(np.float64)
    normals = np.stack([cols[c] for c in ("nx", "ny", "nz")], axis=1) if {"nx", "ny", "nz"} <= names else None
    colors = None
    for cn in (("red", "green", "blue"), ("r", "g", "b"), ("diffuse_red", "diffuse_green", "diffuse_blue")):
        if set(cn) <= names:
            c = np.stack([cols[k] for k in cn], axis=1).astype(np.float64)
            if np.issubdtype(cols[cn[0]].dtype, np.integer):
                c = c / 255.0
            colors = c
            break
    faces = kw.get("faces")
    if faces is not None and len(faces):
        faces = np.asarray(faces)
        if faces.ndim != 2 or faces.shape[1] != 3:
            raise FileFormatError(p, None, "PLY faces are not triangles")
    else:
        faces = None
    return pts, normals, colors, faces


def _not_stl(p: Path) -> str:
    """Why ``p`` is neither a binary nor an ASCII STL: empty, a binary STL cut short, or not STL at all."""
    size = p.stat().st_size
    if size == 0:
        return "an empty file (0 bytes)"
    if size >= 84:
        with open(p, "rb") as fh:
            head = fh.read(84)
        n = int(np.frombuffer(head[80:84], dtype="<u4")[0])
        if size < 84 + 50 * n <= 100 * size and not head.lstrip().lower().startswith(b"solid"):
            return (f"truncated binary STL: its header says {n} triangles ({84 + 50 * n} bytes), the file has {size} "
                    "bytes")
    return "not an STL file (neither a binary STL whose size matches its triangle count nor an ASCII solid ... endsolid)"


def _read_stl(p: Path):
    trimesh = require("trimesh", "vis", "reading STL scans")
    try:
        with open(p, "rb") as fh:
            kw = trimesh.exchange.stl.load_stl(fh)
    except Exception as exc:
        raise FileFormatError(p, None, f"malformed STL: {type(exc).__name__}: {exc}") from exc
    if "vertices" not in kw:  # trimesh's ASCII reader: {"geometry": {solid name: kwargs}}, empty when none was found
        solids = [g for g in (kw.get("geometry") or {}).values() if isinstance(g, dict) and "vertices" in g]
        if not solids:
            raise FileFormatError(p, None, _not_stl(p))
        offsets = np.cumsum([0] + [len(g["vertices"]) for g in solids])
        kw = {"vertices": np.concatenate([np.asarray(g["vertices"]).reshape(-1, 3) for g in solids]),
              "faces": np.concatenate([np.asarray(g["faces"]).reshape(-1, 3) + o for g, o in zip(solids, offsets)])}
    v = np.asarray(kw["vertices"], dtype=np.float64).reshape(-1, 3)
    f = np.asarray(kw["faces"], dtype=np.int64).reshape(-1, 3)
    if len(v) == 0:
        return v, None, None, None
    if not np.isfinite(v).all():
        return v, None, None, f
    # STL is a triangle soup: merge exactly coincident vertices so the surface has a topology (boundaries).
    uniq, inverse = np.unique(v, axis=0, return_inverse=True)
    return uniq, None, None, inverse.reshape(-1)[f]


def _read_obj(p: Path):
    verts, vcols, normals_list, faces, fnorm = [], [], [], [], []
    has_color = None
    for no, raw in enumerate(_text(p).splitlines(), 1):
        ln = raw.split("#", 1)[0].strip()
        if not ln:
            continue
        key, _, rest = ln.partition(" ")
        toks = rest.split()
        try:
            if key == "v":
                if len(toks) not in (3, 4, 6, 7):
                    raise FileFormatError(p, no, f"vertex line has {len(toks)} numbers; expected 3, 4, 6 or 7")
                vals = [float(t) for t in toks]
                verts.append(vals[:3])
                col = len(toks) in (6, 7)
                if has_color is None:
                    has_color = col
                if col and has_color:
                    vcols.append(vals[3:6] if len(toks) == 6 else vals[4:7])
                elif has_color:
                    has_color = False
            elif key == "vn":
                if len(toks) != 3:
                    raise FileFormatError(p, no, f"normal line has {len(toks)} numbers; expected 3")
                normals_list.append([float(t) for t in toks])
            elif key == "f":
                if len(toks) < 3:
                    raise FileFormatError(p, no, f"face with {len(toks)} vertices")
                vi, ni = [], []
                for t in toks:
                    parts = t.split("/")
                    vi.append(int(parts[0]))
                    ni.append(int(parts[2]) if len(parts) > 2 and parts[2] else 0)
                n_v = len(verts)
                vi = [i - 1 if i > 0 else n_v + i for i in vi]
                if min(vi) < 0 or max(vi) >= n_v:
                    raise FileFormatError(p, no, f"face refers to a vertex outside 1..{n_v} (defined so far)")
                n_n = len(normals_list)
                ni = [i - 1 if i > 0 else (n_n + i if i < 0 else -1) for i in ni]
                for k in range(1, len(vi) - 1):  # fan triangulation
                    faces.append((vi[0], vi[k], vi[k + 1]))
                    fnorm.append((ni[0], ni[k], ni[k + 1]))
        except FileFormatError:
            raise
        except ValueError as exc:
            raise FileFormatError(p, no, f"not a number in {raw.strip()!r}") from exc
    pts = np.array(verts, dtype=np.float64).reshape(-1, 3)
    colors = np.array(vcols, dtype=np.float64).reshape(-1, 3) if has_color and len(vcols) == len(verts) else None
    f = np.array(faces, dtype=np.int64).reshape(-1, 3)
    normals = None
    if normals_list:
        fn = np.array(fnorm, dtype=np.int64).reshape(-1, 3)
        N = np.array(normals_list, dtype=np.float64)
        if len(fn) == 0 and len(N) == len(pts):  # a point cloud as v + vn pairs
            normals = N
        elif len(fn) and (fn >= 0).all():
            if fn.max() >= len(N):
                raise FileFormatError(p, None, f"faces refer to normals outside 1..{len(N)}")
            # Per-vertex normals: average the normals the faces give each vertex.
            acc = np.zeros_like(pts)
            np.add.at(acc, f.reshape(-1), N[fn.reshape(-1)])
            normals = acc
            if (np.linalg.norm(acc, axis=1) == 0).any():
                normals = None
    return pts, normals, colors, (f if len(f) else None)


def _read_off(p: Path):
    lines = _data_lines(_text(p))
    if not lines:
        raise FileFormatError(p, None, "empty file: no OFF header")
    no, head = lines[0]
    m = re.fullmatch(r"(ST)?(C)?(N)?(4)?OFF(.*)", head.split()[0] if head.split() else "")
    if m is None:
        raise FileFormatError(p, no, f"not an OFF file: the header is {head!r}")
    if m.group(4):
        raise FileFormatError(p, no, "4-D OFF files are not supported")
    has_c, has_n, has_st = bool(m.group(2)), bool(m.group(3)), bool(m.group(1))
    rest = head.split()[1:]
    body = lines[1:]
    if len(rest) >= 2:
        counts_toks, counts_no = rest, no
    else:
        if not body:
            raise FileFormatError(p, no, "missing the vertex/face count line")
        counts_no, counts = body[0]
        counts_toks = counts.split()
        body = body[1:]
    try:
        nv, nf = int(counts_toks[0]), int(counts_toks[1])
    except (ValueError, IndexError):
        raise FileFormatError(p, counts_no, f"bad vertex/face count line {' '.join(counts_toks)!r}") from None
    if len(body) < nv + nf:
        raise FileFormatError(p, None, f"the header promises {nv} vertices and {nf} faces; the file has {len(body)} rows")
    vrows = _float_rows(p, body[:nv], "vertex") if nv else np.zeros((0, 3))
    need = 3 + 3 * has_n + (3 if has_c else 0) + 2 * has_st
    if nv and vrows.shape[1] < 3 + 3 * has_n + (3 if has_c else 0):
        raise FileFormatError(p, body[0][0], f"vertex rows have {vrows.shape[1]} numbers; the header needs {need}")
    pts = vrows[:, :3]
    normals = vrows[:, 3:6] if has_n else None
    c0 = 3 + 3 * has_n
    colors = vrows[:, c0 : c0 + 3] if has_c else None
    faces = []
    for fno, ln in body[nv : nv + nf]:
        toks = ln.split()
        try:
            k = int(toks[0])
            idx = [int(t) for t in toks[1 : 1 + k]]
        except (ValueError, IndexError):
            raise FileFormatError(p, fno, f"bad face row {ln!r}") from None
        if len(idx) != k or k < 3:
            raise FileFormatError(p, fno, f"face row {ln!r} does not list {k} >= 3 vertices")
        if min(idx) < 0 or max(idx) >= nv:
            raise FileFormatError(p, fno, f"face refers to a vertex outside 0..{nv - 1}")
        for j in range(1, k - 1):
            faces.append((idx[0], idx[j], idx[j + 1]))
    return pts, normals, colors, (np.array(faces, np.int64) if faces else None)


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
    for c in ("x", "y", "z"):
        if c not in data:
            raise FileFormatError(p, None, f"PCD has no field {c!r}")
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


# ---------------------------------------------------------------------------------------------- writing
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
    nf = len(scan.faces) if scan.is_mesh else 0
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
    nf = len(scan.faces) if scan.is_mesh else 0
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
