"""Readers of triangle-mesh scan files: PLY, STL (via trimesh's parsers), OBJ, OFF.

Each returns ``(points, normals, colors, faces)`` in the file's units; :func:`~.read.read_scan` checks and
scales them.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from ...errors import FileFormatError, require
from .text import _data_lines, _float_rows, _text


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
        arrays = list(data.values()) if isinstance(data, dict) else [data]
        got = min((len(a) for a in arrays if a is not None and hasattr(a, "__len__")), default=None)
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
            rgb = np.stack([cols[k] for k in cn], axis=1).astype(np.float64)
            if np.issubdtype(cols[cn[0]].dtype, np.integer):
                rgb = rgb / 255.0
            colors = rgb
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
