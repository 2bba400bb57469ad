"""Populations of subjects and of customized models (issue #7).

Two halves, one per end of ``facemorph batch``:

**A population of subject scans** (:func:`make_subjects`, ``facemorph population make``): real face geometry
that no one here wrote (``DESIGN.md`` §9) under controlled, documented deformations, so that subjects differ in
a known way. The sources are

- ``james``: menpo3d's textured face scan ``james.obj`` (6,393 vertices, mm) with its 68 landmarks;
- ``mean_face``: menpo3d's dense mean face ``template.ply`` (53,349 vertices, micrometres → mm) with its 68
  landmarks;
- ``fsaverage``: MNE's fsaverage scalp (the head the builtin face model is built on), cropped to the face
  (in front of the ears, from below the chin to above the forehead) and subdivided twice (each triangle
  into four, flat: the same surface, 16× the points); its landmarks are the face model's own
  (:func:`facemorph.template.fsaverage_face_model`, material points of the host, which interpolates this
  head to about 0.1 mm).

Each source has a *face frame* from its landmarks (:func:`face_frame`): origin at the pronasale (nose tip),
axes u = subject's left (exocanthion right → left), v = up (menton → nasion, made orthogonal to u),
w = u × v = forward. Deformations are maps of space written in that frame (mm), applied to the scan's
vertices and to its landmarks alike (:func:`deform`), so the landmarks stay on the skin they marked:

- ``sag`` (volume-preserving, det ∇φ = 1 exactly): v′ = v − A·exp(−u²/2s²)·½(1 + tanh((w − w₀)/t)), a
  gravity-like droop of the soft tissue in front of w₀ (a shear v′ = v + f(u, w));
- ``bulge`` (volume-preserving, det 1 exactly): w′ = w + A·exp(−((u − u_c)² + (v − v_c)²)/2σ²), a local
  forward cheek bulge (the paper's puffing cheek; a shear w′ = w + f(u, v));
- ``stretch`` (volume-preserving, det 1): an anisotropic scaling diag(a, b, 1/(ab)) about the origin;
- ``scale`` (det ≠ 1): an anisotropic scaling diag(a, b, c): another head size and shape;
- ``rigid``: a rotation (degrees, about u, v, w in turn) about the origin and a translation (mm): undone by
  registration.

Subject k (``s01``, ``s02``, ...) follows :data:`RECIPES` ``[(k − 1) % 12]`` with parameters drawn from
``numpy.random.default_rng([seed, k − 1])`` within the ranges of :data:`PARAMETER_RANGES`; recipes that repeat
(k > 12) gain a ``rigid`` motion so no two subjects coincide. Normals are the deformed mesh's own (area-weighted,
outward). A scan with more vertices than ``max_points`` is written as a point cloud of a random subset of its
vertices with their normals; otherwise as the triangle mesh. Files (each atomic)::

    <out>/sNN.ply        binary PLY, mm: vertices + faces (+ normals, colours), or points + normals
    <out>/sNN.csv        landmarks, name,x,y,z (mm): the face model's names (nasion, pronasale, menton,
                         cheilion_left, ...) where they exist, iBUG ``lmNN`` names for the rest
    <out>/subjects.json  provenance: each subject's source, deformations with their parameters and
                         Jacobian determinant, point counts, the source frames (to reproduce the maps)
    <out>/subjects.csv   the manifest, id,scan,landmarks (paths relative to it), written last

**Population outputs** (:func:`summarize`, ``facemorph population summarize``): from the run directories of a
batch (each with ``host.exf`` and ``muscles/*.exf``), the mean model, the per-node spread, the principal modes
of shape variation and an overview figure (see :func:`summarize`). The maths is in plain functions
(:func:`parameter_matrix`, :func:`population_mean`, :func:`node_spread`, :func:`pca_modes`,
:func:`mode_displacements`) that take arrays; files are at the edge.
"""

from __future__ import annotations

import csv
import functools
import io
import json
import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from .errors import FacemorphError, FileFormatError, MeshError
from .landmark_names import MODEL_LANDMARKS

__all__ = [
    "RECIPES",
    "PARAMETER_RANGES",
    "SOURCES",
    "VOLUME_PRESERVING",
    "make_subjects",
    "read_manifest",
    "ManifestEntry",
    "face_frame",
    "deform",
    "deformation_determinant",
    "source_geometry",
    # population outputs
    "PopulationError",
    "parameter_matrix",
    "population_mean",
    "node_positions",
    "node_spread",
    "pca_modes",
    "mode_displacements",
    "PCAResult",
    "read_run_models",
    "check_correspondence",
    "summarize",
    "summarize_batch",
    "done_run_dirs",
    "overview_figure",
]

log = logging.getLogger(__name__)

#: The sources of :func:`make_subjects`.
SOURCES = ("james", "mean_face", "fsaverage")

#: Deformations whose Jacobian determinant is 1 everywhere.
VOLUME_PRESERVING = ("sag", "bulge", "stretch", "rigid")

#: Subject k follows ``RECIPES[(k - 1) % len(RECIPES)]``: (source, deformations in the order applied).
RECIPES: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("james", ()),
    ("mean_face", ("sag",)),
    ("james", ("stretch", "rigid")),
    ("mean_face", ("bulge", "rigid")),
    ("fsaverage", ("stretch",)),
    ("james", ("scale",)),
    ("mean_face", ("stretch", "rigid")),
    ("fsaverage", ("bulge",)),
    ("mean_face", ()),
    ("james", ("sag", "bulge")),
    ("fsaverage", ("sag", "rigid")),
    ("mean_face", ("scale", "rigid")),
)

#: The ranges parameters are drawn from (uniformly; ``side`` is ±1).
PARAMETER_RANGES = {
    "sag": {"amplitude": (3.0, 6.0), "width": (50.0, 70.0), "w0": -40.0, "t": 15.0},
    "bulge": {"amplitude": (5.0, 10.0), "u_c": (35.0, 45.0), "v_c": (-35.0, -20.0), "sigma": (18.0, 25.0)},
    "stretch": {"a": (1.04, 1.10), "b": (0.93, 0.98)},
    "scale": {"a": (0.92, 1.08), "b": (0.92, 1.08), "c": (0.92, 1.08)},
    "rigid": {"rotation_deg": (-12.0, 12.0), "translation": (-20.0, 20.0)},
}

_FACE_MODEL_NAMES = MODEL_LANDMARKS  # the face model's own landmarks


# ================================================================================================ frames and maps
def face_frame(landmarks: Mapping[str, object]) -> dict:
    """The face frame of named landmarks (canonical names, aliases or iBUG-68 ``lmNN``; see the module notes):
    ``{"origin": (3,), "axes": (3, 3)}`` with rows u (subject's left), v (up), w (forward), right-handed.

    Raises:
        FacemorphError: a landmark among pronasale, nasion, menton, exocanthion_left/right is missing.
    """
    from .template import canonical_landmarks

    c = canonical_landmarks(landmarks)
    need = ("pronasale", "nasion", "menton", "exocanthion_left", "exocanthion_right")
    missing = [n for n in need if n not in c]
    if missing:
        raise FacemorphError(f"a face frame needs the landmarks {', '.join(missing)}")
    left = c["exocanthion_left"] - c["exocanthion_right"]
    left /= np.linalg.norm(left)
    up = c["nasion"] - c["menton"]
    up = up - (up @ left) * left
    up /= np.linalg.norm(up)
    fwd = np.cross(left, up)
    return {"origin": np.asarray(c["pronasale"], dtype=np.float64), "axes": np.stack([left, up, fwd])}


def _rotation(deg: Sequence[float]) -> np.ndarray:
    a, b, c = np.radians(np.asarray(deg, dtype=np.float64))
    rx = np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])
    ry = np.array([[math.cos(b), 0, math.sin(b)], [0, 1, 0], [-math.sin(b), 0, math.cos(b)]])
    rz = np.array([[math.cos(c), -math.sin(c), 0], [math.sin(c), math.cos(c), 0], [0, 0, 1]])
    return rz @ ry @ rx


def _apply_local(q: np.ndarray, d: Mapping) -> np.ndarray:
    """One deformation on frame coordinates ``q`` ``(N, 3)`` (u, v, w)."""
    kind = d["kind"]
    u, v, w = q[:, 0], q[:, 1], q[:, 2]
    if kind == "sag":
        f = -d["amplitude"] * np.exp(-(u**2) / (2 * d["width"] ** 2)) * 0.5 * (1 + np.tanh((w - d["w0"]) / d["t"]))
        return np.stack([u, v + f, w], 1)
    if kind == "bulge":
        f = d["amplitude"] * np.exp(-((u - d["u_c"]) ** 2 + (v - d["v_c"]) ** 2) / (2 * d["sigma"] ** 2))
        return np.stack([u, v, w + f], 1)
    if kind in ("stretch", "scale"):
        return q * np.asarray(d["factors"], dtype=np.float64)
    if kind == "rigid":
        return q @ _rotation(d["rotation_deg"]).T + np.asarray(d["translation"], dtype=np.float64)
    if kind == "identity":
        return q.copy()
    raise FacemorphError(f"unknown deformation {kind!r}; expected one of sag, bulge, stretch, scale, rigid")


def deform(points, frame: Mapping, deformations: Sequence[Mapping]) -> np.ndarray:
    """Apply ``deformations`` (dicts with ``kind`` and parameters, as in ``subjects.json``) in order to
    ``points`` ``(N, 3)`` (mm), each written in the face ``frame`` (:func:`face_frame`)."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if not deformations:  # exactly the points, not a round trip through the frame
        return p.copy()
    o = np.asarray(frame["origin"], dtype=np.float64)
    A = np.asarray(frame["axes"], dtype=np.float64)
    q = (p - o) @ A.T
    for d in deformations:
        q = _apply_local(q, d)
    return o + q @ A


def deformation_determinant(d: Mapping) -> float:
    """det ∇φ of one deformation (constant for every kind: 1 for the shears, stretches and rigid motions)."""
    if d["kind"] == "scale":
        return float(np.prod(d["factors"]))
    if d["kind"] == "stretch":
        return float(np.prod(d["factors"]))  # 1 to rounding by construction
    return 1.0


def _draw(kind: str, rng: np.random.Generator) -> dict:
    r = PARAMETER_RANGES[kind]

    def U(key):
        lo, hi = r[key]
        return float(rng.uniform(lo, hi))

    if kind == "sag":
        return {"kind": "sag", "amplitude": U("amplitude"), "width": U("width"), "w0": r["w0"], "t": r["t"]}
    if kind == "bulge":
        side = 1.0 if rng.uniform() < 0.5 else -1.0
        return {"kind": "bulge", "amplitude": U("amplitude"), "u_c": side * U("u_c"), "v_c": U("v_c"),
                "sigma": U("sigma"), "side": "left" if side > 0 else "right"}
    if kind == "stretch":
        a, b = U("a"), U("b")
        return {"kind": "stretch", "factors": [a, b, 1.0 / (a * b)]}
    if kind == "scale":
        return {"kind": "scale", "factors": [U("a"), U("b"), U("c")]}
    if kind == "rigid":
        lo, hi = r["rotation_deg"]
        tlo, thi = r["translation"]
        return {"kind": "rigid", "rotation_deg": [float(x) for x in rng.uniform(lo, hi, 3)],
                "translation": [float(x) for x in rng.uniform(tlo, thi, 3)]}
    raise FacemorphError(f"unknown deformation {kind!r}")  # pragma: no cover


_DESCRIPTIONS = {
    "sag": "volume-preserving shear v' = v + f(u, w): a gravity-like droop of the tissue in front of w0",
    "bulge": "volume-preserving shear w' = w + f(u, v): a local forward cheek bulge",
    "stretch": "volume-preserving anisotropic scaling diag(a, b, 1/(ab)) about the nose tip",
    "scale": "anisotropic scaling diag(a, b, c) about the nose tip (changes the volume by abc)",
    "rigid": "rigid motion: rotation about the frame axes at the nose tip, then a translation",
}


# ================================================================================================ sources
@dataclass(frozen=True)
class _Source:
    vertices: np.ndarray
    faces: np.ndarray
    colors: np.ndarray | None
    landmarks: dict
    description: str


def _readonly(a):
    if a is None:
        return None
    a = np.ascontiguousarray(a)
    a.setflags(write=False)
    return a


def _landmark_names(lms: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """iBUG names renamed to the face model's where they have one (and ``stomion``, which iBUG-68 lacks, as
    the midpoint of the inner-lip centres lm62 and lm66); NaN points dropped."""
    from .template import canonical_landmarks

    out = canonical_landmarks(lms)
    if "stomion" not in out and "lm62" in out and "lm66" in out:  # the mouth's centre: inner-lip midpoints
        out["stomion"] = 0.5 * (out["lm62"] + out["lm66"])
    return out


@functools.lru_cache(maxsize=None)
def source_geometry(name: str) -> _Source:
    """The (cached, read-only) triangle mesh ``vertices (V, 3)`` mm, ``faces (F, 3)``, ``colors`` or None,
    ``landmarks`` (face-model names where shared) and a description of a source (:data:`SOURCES`).

    Raises:
        FacemorphError: an unknown source; MissingDependencyError: ``fsaverage`` without ``mne``.
    """
    from . import data

    if name == "james":
        scan, lms = data.james()
        src = _Source(scan.points, scan.faces, scan.colors, _landmark_names(lms),
                      f"menpo3d {data.MENPO3D_VERSION} james.obj (textured face scan, mm) + james.ljson (68 iBUG)")
    elif name == "mean_face":
        scan, lms = data.mean_face(units="um")
        src = _Source(scan.points, scan.faces, scan.colors, _landmark_names(lms),
                      f"menpo3d {data.MENPO3D_VERSION} template.ply (dense mean face, um -> mm) + template.ljson "
                      "(68 iBUG)")
    elif name == "fsaverage":
        src = _fsaverage_face()
    else:
        raise FacemorphError(f"unknown source {name!r}; expected one of {', '.join(SOURCES)}")
    return _Source(_readonly(src.vertices), _readonly(src.faces), _readonly(src.colors),
                   {k: _readonly(np.asarray(v, dtype=np.float64)) for k, v in src.landmarks.items()}, src.description)


def _fsaverage_face() -> _Source:
    import trimesh

    from . import data
    from .template import fsaverage_face_model

    head = data.fsaverage_head()
    model = fsaverage_face_model()
    lms = {k: v for k, v in model.landmark_positions().items() if k in _FACE_MODEL_NAMES}
    fr = face_frame(lms)
    q = (head.vertices - fr["origin"]) @ fr["axes"].T
    keep_v = (q[:, 2] > -100.0) & (q[:, 1] > -100.0) & (q[:, 1] < 120.0)
    tris = head.triangles[keep_v[head.triangles].all(axis=1)]
    used = np.unique(tris)
    remap = np.full(len(head.vertices), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    V, F = head.vertices[used], remap[tris]
    for _ in range(2):
        V, F = trimesh.remesh.subdivide(V, F)
    return _Source(np.asarray(V, dtype=np.float64), np.asarray(F, dtype=np.int64), None, lms,
                   f"mne {data.MNE_VERSION} fsaverage-head.fif (MRI average scalp, m -> mm), cropped to the face "
                   "(w > -100 mm, -100 < v < 120 mm in the face frame) and subdivided twice; landmarks: the "
                   "fsaverage face model's (facemorph.template)")


# ================================================================================================ make_subjects
def _recipe(k: int) -> tuple[str, tuple[str, ...]]:
    src, kinds = RECIPES[k % len(RECIPES)]
    if k >= len(RECIPES) and "rigid" not in kinds:
        kinds = kinds + ("rigid",)
    return src, kinds


def _subject_plan(n: int, seed: int) -> list[dict]:
    plan = []
    for k in range(n):
        src, kinds = _recipe(k)
        rng = np.random.default_rng([int(seed), k])
        defs = [_draw(kind, rng) for kind in kinds]
        plan.append({"id": f"s{k + 1:02d}", "source": src, "deformations": defs,
                     "subsample_seed": [int(seed), k, 1]})
    return plan


def _truncate(path: Path) -> dict:
    """Damage a binary PLY in place (atomically): keep the header and half of the data."""
    from .io.atomic import atomic_write

    raw = path.read_bytes()
    end = raw.find(b"end_header\n")
    body = end + len(b"end_header\n") if end >= 0 else 0
    keep = body + (len(raw) - body) // 2

    def write(tmp: str) -> None:
        with open(tmp, "wb") as fh:
            fh.write(raw[:keep])

    atomic_write(path, write)
    return {"kind": "truncated binary PLY", "bytes_kept": int(keep), "bytes_full": int(len(raw))}


def _progress(items: Sequence, desc: str, on: bool):
    """``items``, with a bar on stderr when it is a terminal and a line an item when it is not (nohup,
    SLURM, a notebook's ``!facemorph``); silent unless ``on``."""
    import sys

    if not on:
        yield from items
        return
    if sys.stderr.isatty():
        from tqdm import tqdm

        yield from tqdm(items, desc=desc, unit="subject", file=sys.stderr, leave=False, dynamic_ncols=True)
        return
    for k, it in enumerate(items):
        print(f"{desc}: {k + 1}/{len(items)} {it['id'] if isinstance(it, Mapping) and 'id' in it else ''}".rstrip(),
              file=sys.stderr, flush=True)
        yield it


def make_subjects(
    out_dir,
    n: int = 6,
    seed: int = 0,
    *,
    max_points: int | None = 20000,
    corrupt: Sequence[str] = (),
    sources: Sequence[str] | None = None,
    progress: bool = False,
) -> Path:
    """Write ``n`` subjects (scans + landmarks) made from real geometry under known deformations (see the module
    notes) into ``out_dir`` and return the manifest ``out_dir/subjects.csv``.

    Args:
        out_dir: the folder (created).
        n: number of subjects (``s01`` .. ``sNN``), ≥ 1.
        seed: parameters and subsampling follow it exactly (same seed, same bytes).
        max_points: scans with more vertices are written as point clouds of this many vertices (with normals);
            ``None`` keeps every vertex and the triangles.
        corrupt: subject ids whose scans are written damaged (a truncated binary PLY), for fault-tolerance
            tests; ``subjects.json`` says so.
        sources: only recipes from these sources (default all of :data:`SOURCES`); subjects are still numbered
            1..n, following the remaining recipes in order.

    Raises:
        FacemorphError: n < 1, an unknown id in ``corrupt``, an unknown source; the downloads' errors.
    """
    from .io.atomic import atomic_write_text, json_safe
    from .io.landmarks import write_landmarks
    from .io.scans import Scan, write_scan
    from .scan import vertex_normals

    n = int(n)
    if n < 1:
        raise FacemorphError(f"make_subjects: n must be >= 1, got {n}")
    if max_points is not None and int(max_points) < 100:
        raise FacemorphError(f"make_subjects: max_points must be >= 100 (or None), got {max_points}")
    allowed = tuple(SOURCES if sources is None else sources)
    for s in allowed:
        if s not in SOURCES:
            raise FacemorphError(f"unknown source {s!r}; expected one of {', '.join(SOURCES)}")
    if sources is None:
        plan = _subject_plan(n, seed)
    else:  # renumber the remaining recipes
        full = _subject_plan(n * len(RECIPES), seed)
        plan = [p for p in full if p["source"] in allowed][:n]
        for k, p in enumerate(plan):
            p["id"] = f"s{k + 1:02d}"
    ids = [p["id"] for p in plan]
    bad = [c for c in corrupt if c not in ids]
    if bad:
        raise FacemorphError(f"make_subjects: corrupt names unknown subjects {', '.join(map(str, bad))}; ids are "
                             f"{ids[0]}..{ids[-1]}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    records, frames, descriptions = [], {}, {}
    for p in _progress(plan, "population", progress):
        src = source_geometry(p["source"])
        frame = face_frame(src.landmarks)
        frames[p["source"]] = {"origin": frame["origin"].tolist(), "axes": frame["axes"].tolist()}
        descriptions[p["source"]] = src.description
        V = deform(src.vertices, frame, p["deformations"])
        names = list(src.landmarks)
        L = deform(np.stack([src.landmarks[k] for k in names]), frame, p["deformations"])
        normals = vertex_normals(V, src.faces)
        scan_kw = {"normals": normals, "colors": None if src.colors is None else np.array(src.colors)}
        if max_points is not None and len(V) > int(max_points):
            rng = np.random.default_rng(p["subsample_seed"])
            keep = np.sort(rng.choice(len(V), int(max_points), replace=False))
            scan = Scan(V[keep], normals=normals[keep], colors=None if src.colors is None else src.colors[keep])
            kind = "points"
        else:
            scan = Scan(V, faces=src.faces, **scan_kw)
            kind = "mesh"
        scan_path, lm_path = out / f"{p['id']}.ply", out / f"{p['id']}.csv"
        write_scan(scan, scan_path, binary=True)
        write_landmarks({k: L[i] for i, k in enumerate(names)}, lm_path)
        det = float(np.prod([deformation_determinant(d) for d in p["deformations"]]))
        rec = {
            "id": p["id"],
            "scan": scan_path.name,
            "landmarks": lm_path.name,
            "source": p["source"],
            "deformations": [{**d, "description": _DESCRIPTIONS[d["kind"]], "det": deformation_determinant(d)}
                             for d in p["deformations"]],
            "volume_preserving": all(d["kind"] in VOLUME_PRESERVING for d in p["deformations"]),
            "volume_ratio": det,
            "scan_kind": kind,
            "points": int(scan.n_points),
            "faces": int(len(scan.faces)) if scan.is_mesh else 0,
            "subsample_seed": p["subsample_seed"] if kind == "points" else None,
            "landmark_count": len(names),
            "shared_landmarks": [k for k in names if k in _FACE_MODEL_NAMES],
            "corrupt": None,
        }
        if p["id"] in corrupt:
            rec["corrupt"] = _truncate(scan_path)
        records.append(rec)
    meta = {
        "format": "facemorph-population-subjects",
        "version": 1,
        "n": n,
        "seed": int(seed),
        "max_points": None if max_points is None else int(max_points),
        "frame": "origin at the pronasale; axes u = subject's left, v = up, w = forward (mm); "
                 "facemorph.population.deform(points, frames[source], deformations) reproduces a subject",
        "sources": descriptions,
        "frames": frames,
        "recipes": [[s, list(k)] for s, k in RECIPES],
        "parameter_ranges": PARAMETER_RANGES,
        "subjects": records,
    }
    atomic_write_text(out / "subjects.json", json.dumps(json_safe(meta), indent=1) + "\n")
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["id", "scan", "landmarks"])
    for r in records:
        w.writerow([r["id"], r["scan"], r["landmarks"]])
    manifest = out / "subjects.csv"
    atomic_write_text(manifest, buf.getvalue())
    return manifest


@dataclass(frozen=True)
class ManifestEntry:
    """One row of a subjects manifest: ``id``, ``scan`` and ``landmarks`` (absolute; landmarks may be None)."""

    id: str
    scan: Path
    landmarks: Path | None


def read_manifest(path) -> list[ManifestEntry]:
    """Read a manifest CSV (header ``id,scan,landmarks``; ``landmarks`` optional; paths relative to the file).

    Raises:
        FileNotFoundError; FileFormatError naming the file and line: no ``id``/``scan`` column, an empty or
        duplicate id, an empty scan path.
    """
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(2, "no such file", str(p))
    rows = list(csv.reader(p.read_text(encoding="utf-8").splitlines()))
    rows = [(i + 1, r) for i, r in enumerate(rows) if r and not r[0].lstrip().startswith("#")]
    if not rows:
        raise FileFormatError(p, None, "the manifest is empty")
    header = [h.strip().lower() for h in rows[0][1]]
    if "id" not in header or "scan" not in header:
        raise FileFormatError(p, rows[0][0],
                              f"the header must name the columns id and scan (and landmarks); got {rows[0][1]}")
    ci, cs = header.index("id"), header.index("scan")
    cl = header.index("landmarks") if "landmarks" in header else None
    out, seen = [], set()
    for line, r in rows[1:]:
        r = [c.strip() for c in r] + [""] * (len(header) - len(r))
        sid, scan = r[ci], r[cs]
        if not sid:
            raise FileFormatError(p, line, "a row without an id")
        if sid in seen:
            raise FileFormatError(p, line, f"subject id {sid!r} appears twice")
        if not scan:
            raise FileFormatError(p, line, f"subject {sid!r} has no scan")
        seen.add(sid)
        lm = r[cl] if cl is not None else ""
        out.append(ManifestEntry(sid, (p.parent / scan).resolve(), (p.parent / lm).resolve() if lm else None))
    return out


# ================================================================================================ population maths
class PopulationError(MeshError):
    """Customized models that cannot be pooled (no subjects, different topology); ``subject`` names the culprit."""

    def __init__(self, message: str, subject: str | None = None):
        super().__init__(message)
        self.subject = subject


def parameter_matrix(params: Sequence) -> np.ndarray:
    """Stack nodal parameters of N meshes of one topology — each ``(P, 3)`` (tensor, array or HermiteMesh) —
    into the ``(N, 3P)`` matrix of flattened parameter vectors (row-major: node parameter p, coordinate c at
    ``3p + c``)."""
    rows = []
    for x in params:
        x = getattr(x, "params", x)
        if hasattr(x, "detach"):
            x = x.detach().cpu().double().numpy()
        rows.append(np.asarray(x, dtype=np.float64).reshape(-1))
    if not rows:
        return np.zeros((0, 0))
    return np.stack(rows)


def population_mean(X: np.ndarray) -> np.ndarray:
    """The mean parameter vector ``(D,)`` of ``X`` ``(N, D)``. Hermite nodal parameters (positions and
    derivatives) enter a mesh linearly, so the mean vector is the mesh whose every point (and derivative) is the
    mean of the subjects' points at that material point: a valid mesh of the same topology."""
    X = np.asarray(X, dtype=np.float64)
    if X.ndim != 2 or len(X) == 0:
        raise PopulationError(f"population_mean needs an (N >= 1, D) matrix, got shape {X.shape}")
    return X.mean(axis=0)


def node_positions(mesh, params=None) -> np.ndarray:
    """Node positions ``(..., Nn, 3)``: each node's value row (label 0, version 1) of ``params`` (default
    ``mesh.params``, any batch shape)."""
    u = mesh.params if params is None else params
    if hasattr(u, "detach"):
        u = u.detach().cpu().double().numpy()
    u = np.asarray(u, dtype=np.float64)
    rows = np.full(mesh.n_nodes, -1, dtype=np.int64)
    sel = np.nonzero((mesh.param_label == 0) & (mesh.param_version == 1))[0]
    rows[mesh.param_node[sel]] = sel
    if (rows < 0).any():
        raise MeshError(f"{int((rows < 0).sum())} node(s) have no value parameter")
    return u[..., rows, :]


def node_spread(positions: np.ndarray) -> np.ndarray:
    """RMS distance of each node from the population mean: ``positions (N, Nn, 3)`` → ``(Nn,)`` mm,
    sqrt((1/N) Σᵢ ‖xᵢ − x̄‖²) (the population, not the sample, RMS: 0 for one subject)."""
    x = np.asarray(positions, dtype=np.float64)
    if x.ndim != 3 or x.shape[-1] != 3 or len(x) == 0:
        raise PopulationError(f"node_spread needs positions of shape (N >= 1, Nn, 3), got {x.shape}")
    d = x - x.mean(axis=0, keepdims=True)
    return np.sqrt((d**2).sum(-1).mean(0))


@dataclass
class PCAResult:
    """Principal modes of ``X`` ``(N, D)`` by SVD of the centred rows, Xc = U S Vᵀ.

    Attributes:
        mean: ``(D,)``.
        components: ``(K, D)`` unit mode directions (rows of Vᵀ; sign fixed so each one's largest entry is
            positive).
        singular_values: ``(K,)``.
        variance: ``(K,)`` S²/(N − 1) (the sample variance along each mode).
        std: ``(K,)`` sqrt(variance) (σ, in the units of X).
        explained_variance_ratio: ``(K,)`` S²/ΣS² (over all non-zero modes, not only the K kept).
        scores: ``(N, K)`` each subject's coordinates along the modes, Xc Vᵀ = U S.
        total_variance: ΣS²/(N − 1).
    """

    mean: np.ndarray
    components: np.ndarray
    singular_values: np.ndarray
    variance: np.ndarray
    std: np.ndarray
    explained_variance_ratio: np.ndarray
    scores: np.ndarray
    total_variance: float

    @property
    def n_modes(self) -> int:
        return int(len(self.singular_values))

    def shape(self, k: int, c: float) -> np.ndarray:
        """The parameter vector ``mean + c σ_k v_k`` (k from 0)."""
        return self.mean + c * self.std[k] * self.components[k]


def pca_modes(X: np.ndarray, k: int | None = None, rtol: float = 1e-10) -> PCAResult:
    """PCA of the rows of ``X`` ``(N, D)``: at most ``min(N − 1, D)`` modes, those with a singular value
    above ``rtol`` × ‖X‖ (none for one subject, or identical subjects); ``k`` keeps the first k."""
    X = np.asarray(X, dtype=np.float64)
    if X.ndim != 2 or len(X) == 0:
        raise PopulationError(f"pca_modes needs an (N >= 1, D) matrix, got shape {X.shape}")
    N, D = X.shape
    mean = X.mean(axis=0)
    Xc = X - mean
    if N < 2:
        U, S, Vt = np.zeros((N, 0)), np.zeros(0), np.zeros((0, D))
    else:
        U, S, Vt = np.linalg.svd(Xc, full_matrices=False)
        # rounding of the centring leaves ~1e-16 |X| in identical or rank-deficient populations
        keep = S > rtol * max(float(np.linalg.norm(X)), np.finfo(float).tiny)
        keep[min(N - 1, D):] = False
        U, S, Vt = U[:, keep], S[keep], Vt[keep]
    total = float((S**2).sum())
    ratio = S**2 / total if total > 0 else np.zeros_like(S)
    if k is not None:
        U, S, Vt, ratio = U[:, :k], S[:k], Vt[:k], ratio[:k]
    # Deterministic signs: the entry of largest magnitude of each direction is positive.
    if len(S):
        sign = np.sign(Vt[np.arange(len(S)), np.abs(Vt).argmax(axis=1)])
        sign[sign == 0] = 1.0
        U, Vt = U * sign, Vt * sign[:, None]
    var = S**2 / (N - 1) if N > 1 else np.zeros_like(S)
    return PCAResult(mean, Vt, S, var, np.sqrt(var), ratio, U * S, total / (N - 1) if N > 1 else 0.0)


def mode_displacements(B: np.ndarray, pca: PCAResult) -> np.ndarray:
    """How another block of variables ``B`` ``(N, Db)`` of the same subjects (e.g. a muscle's parameters)
    moves along each mode: ``(K, Db)``, the regression of the centred B on the standardised scores,
    Bcᵀ U / sqrt(N − 1). For the block the PCA was made of, row k is σ_k v_k exactly, so the shape at
    ``mean_B + c · row k`` is the same mode at c σ."""
    B = np.asarray(B, dtype=np.float64)
    N = len(B)
    if N != len(pca.scores):
        raise PopulationError(f"mode_displacements: {N} rows, the PCA has {len(pca.scores)} subjects")
    if pca.n_modes == 0:
        return np.zeros((0, B.shape[1]))
    U = pca.scores / pca.singular_values  # (N, K), orthonormal columns
    return (B - B.mean(axis=0)).T.dot(U).T / math.sqrt(N - 1)


# ================================================================================================ run directories
def read_run_models(run_dir) -> tuple:
    """A run directory's customized host (``host.exf``) and muscles (``muscles/*.exf``, by file stem).

    Raises:
        FileNotFoundError: no ``host.exf``. FileFormatError: a malformed file.
    """
    from .io.exformat import read_ex

    d = Path(run_dir)
    host_path = d / "host.exf"
    if not host_path.exists():
        raise FileNotFoundError(2, "no customized host in the run directory", str(host_path))
    host = read_ex(host_path)
    muscles = {p.stem: read_ex(p) for p in sorted((d / "muscles").glob("*.exf"))}
    return host, muscles


def _same_layout(a, b) -> str | None:
    """Why meshes ``a`` and ``b`` are not in correspondence (None when they are)."""
    if a.basis != b.basis:
        return f"basis {b.basis_name()} vs {a.basis_name()}"
    if a.n_elements != b.n_elements or not np.array_equal(a.element_ids, b.element_ids):
        return f"{b.n_elements} elements vs {a.n_elements} (or other element identifiers)"
    if a.n_nodes != b.n_nodes or not np.array_equal(a.node_ids, b.node_ids):
        return f"{b.n_nodes} nodes vs {a.n_nodes} (or other node identifiers)"
    if a.n_params != b.n_params or not (np.array_equal(a.param_node, b.param_node)
                                        and np.array_equal(a.param_label, b.param_label)
                                        and np.array_equal(a.param_version, b.param_version)):
        return f"another DOF layout ({b.n_params} nodal parameters vs {a.n_params}, or other labels/versions)"
    if not a.same_topology(b):
        return "another element DOF map (node sharing, scale factors or value labels)"
    return None


def check_correspondence(models: Mapping[str, tuple]) -> None:
    """Check that every subject's ``(host, {muscle: mesh})`` matches the first one's: the same element and node
    identifiers, DOF layout and element DOF map, and the same muscles with the same layouts.

    Raises:
        PopulationError: naming the subject (and the structure) that differs and how.
    """
    items = list(models.items())
    if not items:
        raise PopulationError("no subjects")
    ref_id, (ref_host, ref_muscles) = items[0]
    for sid, (host, muscles) in items[1:]:
        why = _same_layout(ref_host, host)
        if why:
            raise PopulationError(f"subject {sid}: its host is not in correspondence with subject {ref_id}'s: {why}",
                                  sid)
        if set(muscles) != set(ref_muscles):
            extra, missing = sorted(set(muscles) - set(ref_muscles)), sorted(set(ref_muscles) - set(muscles))
            raise PopulationError(f"subject {sid}: other muscles than subject {ref_id}"
                                  + (f"; extra {', '.join(extra)}" if extra else "")
                                  + (f"; missing {', '.join(missing)}" if missing else ""), sid)
        for name in ref_muscles:
            why = _same_layout(ref_muscles[name], muscles[name])
            if why:
                raise PopulationError(f"subject {sid}: muscle {name} is not in correspondence with subject "
                                      f"{ref_id}'s: {why}", sid)


def done_run_dirs(batch_dir) -> tuple[dict[str, Path], dict[str, dict]]:
    """The subjects of a batch output folder: ``(done, failed)``, ``done`` mapping id → run directory for each
    ``<batch_dir>/subjects/<id>/`` with a ``DONE`` file, ``failed`` id → ``{"reason": ...}`` for the others
    (``facemorph batch``'s ``ERROR.json`` record when there is one, else the run's ``FAILED`` text, else
    "incomplete run").

    Raises:
        FileNotFoundError: no ``subjects`` folder.
    """
    root = Path(batch_dir) / "subjects"
    if not root.is_dir():
        raise FileNotFoundError(2, "not a batch output folder (no subjects/ folder)", str(root))
    done, failed = {}, {}
    for d in sorted(p for p in root.iterdir() if p.is_dir()):
        if (d / "DONE").exists():
            done[d.name] = d
        elif (d / "ERROR.json").exists():  # facemorph batch's record of a failed subject
            try:
                err = json.loads((d / "ERROR.json").read_text(encoding="utf-8"))
            except ValueError:
                err = {}
            err = dict(err) if isinstance(err, dict) else {}
            err.setdefault("reason", f"{err.get('type', 'error')}: {err.get('message', 'see ERROR.json')}")
            failed[d.name] = err
        elif (d / "FAILED").exists():
            failed[d.name] = {"reason": (d / "FAILED").read_text(encoding="utf-8", errors="replace").strip()}
        else:
            failed[d.name] = {"reason": "incomplete run (no DONE file)"}
    return done, failed


def _run_metrics(run_dir: Path) -> dict:
    p = run_dir / "metrics.json"
    if not p.exists():
        return {}
    try:
        m = json.loads(p.read_text(encoding="utf-8"))
    except ValueError:
        log.warning("%s: not JSON; its metrics are left out", p)
        return {}
    fit = m.get("fit") or {}
    reg = m.get("registration") or {}
    return {k: v for k, v in {
        "rms_initial_mm": fit.get("rms_initial"),
        "rms_final_mm": fit.get("rms_final"),
        "volume_change_percent": fit.get("volume_change_percent"),
        "rounds": fit.get("rounds"),
        "registration_landmark_rms_mm": reg.get("landmark_rms"),
        "registration_scale": reg.get("scale"),
    }.items() if v is not None}


# ================================================================================================ summarize
def summarize(
    run_dirs: Mapping[str, Path],
    out_dir,
    failed: Mapping[str, dict] | None = None,
    *,
    modes: int = 3,
    figure: bool = True,
    group: str | None = "skin",
    resolution: int = 4,
    space: str = "nodes",
) -> dict:
    """Population outputs from the successful subjects' run directories (``{id: run_dir}``, each with
    ``host.exf`` and ``muscles/*.exf``) into ``out_dir``::

        mean/host.exf, mean/muscles/<name>.exf   the mean model: the mean of the nodal parameters (positions
                                                 and derivatives), same topology, markers and groups
        spread.npy                               (Nn,) RMS distance of each host node from the mean (mm)
        spread.csv                               structure,node_id,x,y,z,spread_mm: host and muscle nodes
                                                 (x, y, z: the mean position)
        spread.vtp                               the mean skin (``group``) with point data ``spread``: the RMS
                                                 distance from the mean at each surface point (at nodes the
                                                 nodal spread), plus element_id, face, xi
        modes.json                               PCA of the host's parameter vectors: per mode σ (mm), variance,
                                                 explained variance ratio, each subject's score
        modes/mode<k>_plus.exf, _minus.exf       the host at mean ± 2σ_k along mode k (k ≤ ``modes``), and
        modes/mode<k>_plus_muscles/<name>.exf    the muscles moved along with it (:func:`mode_displacements`)
        overview.png                             mean skin coloured by spread, explained variance, per-subject
                                                 fit RMS and volume change (``figure``)
        population.json                          the returned summary (written last)

    With one subject there are no modes (modes.json says so) and the spread is 0; with N subjects at most
    N − 1 modes exist.

    Args:
        failed: ``{id: {"reason": ...}}`` of subjects that did not finish (recorded and drawn, not pooled).
        modes: how many modes to write as meshes (all are in modes.json).
        space: what the PCA is of: ``"nodes"`` (node positions only, in mm: the default, because the
            derivatives, which a fit leaves freer, would otherwise steer the modes) or ``"parameters"``
            (every nodal parameter of the host, positions and derivatives). Either way the mode meshes carry every parameter, by regression
            on the modes' scores (:func:`mode_displacements`), so they are valid meshes of the same topology.

    Returns:
        ``{"n", "subjects", "failed", "mean_spread_mm", "max_spread_mm", "n_modes", "explained_variance_ratio",
        "mode_std_mm", "files", ...}``.

    Raises:
        PopulationError: no subjects, or a subject not in correspondence (named).
        FileNotFoundError, FileFormatError: a run directory without host.exf, a malformed EX file.
    """
    import torch

    from .io.atomic import atomic_write_text, json_safe
    from .io.exformat import write_ex

    out = Path(out_dir)
    failed = {str(k): dict(v) for k, v in (failed or {}).items()}
    ids = [str(k) for k in run_dirs]
    if not ids:
        raise PopulationError("summarize: no successful subjects to pool"
                              + (f" ({len(failed)} failed: {', '.join(sorted(failed))})" if failed else ""))
    models = {}
    for sid in ids:
        try:
            models[sid] = read_run_models(run_dirs[sid])
        except FileFormatError as exc:
            raise FileFormatError(exc.path, exc.line, f"subject {sid}: {exc.reason}") from exc
    check_correspondence(models)
    N = len(ids)
    ref_host, ref_muscles = models[ids[0]]
    files: list[Path] = []

    # ---- mean model
    Xh = parameter_matrix([models[s][0] for s in ids])
    P = ref_host.n_params
    mean_host = ref_host.with_params(torch.as_tensor(population_mean(Xh).reshape(P, 3)))
    write_ex(mean_host, out / "mean" / "host.exf")
    files.append(out / "mean" / "host.exf")
    Xm, mean_muscles = {}, {}
    for name, m in ref_muscles.items():
        Xm[name] = parameter_matrix([models[s][1][name] for s in ids])
        mean_muscles[name] = m.with_params(torch.as_tensor(population_mean(Xm[name]).reshape(m.n_params, 3)))
        write_ex(mean_muscles[name], out / "mean" / "muscles" / f"{name}.exf")
        files.append(out / "mean" / "muscles" / f"{name}.exf")

    # ---- spread
    pos = node_positions(ref_host, Xh.reshape(N, P, 3))
    spread = node_spread(pos)
    mean_pos = pos.mean(0)

    def save_npy(tmp: str) -> None:
        with open(tmp, "wb") as fh:
            np.save(fh, spread)

    from .io.atomic import atomic_write

    files.append(atomic_write(out / "spread.npy", save_npy))
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["structure", "node_id", "x", "y", "z", "spread_mm"])
    for i, nid in enumerate(ref_host.node_ids):
        w.writerow(["host", int(nid), *(repr(float(c)) for c in mean_pos[i]), repr(float(spread[i]))])
    muscle_spread = {}
    for name, m in ref_muscles.items():
        mp = node_positions(m, Xm[name].reshape(N, m.n_params, 3))
        sp = node_spread(mp)
        muscle_spread[name] = sp
        for i, nid in enumerate(m.node_ids):
            w.writerow([name, int(nid), *(repr(float(c)) for c in mp.mean(0)[i]), repr(float(sp[i]))])
    files.append(atomic_write_text(out / "spread.csv", buf.getvalue()))
    batch = ref_host.with_params(torch.as_tensor(Xh.reshape(N, P, 3)))
    surf_group = group if group in ref_host.groups else None

    def spread_field(el, xi):
        with torch.no_grad():
            x = batch.evaluate(el, xi)  # (N, V, 3)
            return (x - x.mean(0, keepdim=True)).pow(2).sum(-1).mean(0).sqrt()

    spread_vtp = None
    try:
        from .vis import save_surface

        spread_vtp = save_surface(mean_host, out / "spread.vtp", group=surf_group, resolution=resolution,
                                  point_data={"spread": spread_field})
        files.append(spread_vtp)
    except ImportError as exc:  # pyvista missing: the rest stands
        log.warning("spread.vtp not written: %s", exc)

    # ---- modes
    if space not in ("parameters", "nodes"):
        raise PopulationError(f"summarize: space must be 'parameters' or 'nodes', got {space!r}")
    pca = pca_modes(Xh if space == "parameters" else pos.reshape(N, -1))
    K = min(int(modes), pca.n_modes)
    disp = {name: mode_displacements(Xm[name], pca) for name in ref_muscles}
    host_disp = mode_displacements(Xh, pca)
    mode_rows = []
    for k in range(pca.n_modes):
        node_d = node_positions(ref_host, host_disp[k].reshape(P, 3))  # the 1-sigma change of each node
        node_len = np.linalg.norm(node_d, axis=1)
        row = {"mode": k + 1, "std_mm": float(pca.std[k]), "variance_mm2": float(pca.variance[k]),
               "node_rms_mm_at_1sigma": float(np.sqrt((node_len**2).mean())),
               "node_max_mm_at_1sigma": float(node_len.max()),
               "explained_variance_ratio": float(pca.explained_variance_ratio[k]),
               "cumulative_ratio": float(pca.explained_variance_ratio[: k + 1].sum()),
               "scores": {sid: float(pca.scores[i, k] / pca.std[k]) if pca.std[k] > 0 else 0.0
                          for i, sid in enumerate(ids)}}
        if k < K:
            row["meshes"] = {}
            for c, tag in ((2.0, "plus"), (-2.0, "minus")):
                hp = Xh.mean(axis=0) + c * host_disp[k]
                hm = ref_host.with_params(torch.as_tensor(hp.reshape(P, 3)))
                path = out / "modes" / f"mode{k + 1}_{tag}.exf"
                write_ex(hm, path)
                files.append(path)
                with torch.no_grad():
                    row[f"min_jacobian_{tag}"] = float(hm.min_jacobians(n=4).min())
                row["meshes"][tag] = str(path.relative_to(out))
                for name, m in ref_muscles.items():
                    mp = Xm[name].mean(0) + c * disp[name][k]
                    mpath = out / "modes" / f"mode{k + 1}_{tag}_muscles" / f"{name}.exf"
                    write_ex(m.with_params(torch.as_tensor(mp.reshape(m.n_params, 3))), mpath)
                    files.append(mpath)
        mode_rows.append(row)
    node_rms = [r["node_rms_mm_at_1sigma"] for r in mode_rows]
    modes_doc = {
        "subjects": ids,
        "n": N,
        "space": space,
        "parameters": ("all nodal parameters of the host (positions and derivatives)" if space == "parameters"
                       else "the host's node positions") + ", mm; PCA by SVD of the "
                      "centred vectors; std_mm: sigma of a mode in that space (the norm of the 1-sigma "
                      "change of the whole vector); node_rms_mm_at_1sigma: the RMS over nodes of the "
                      "nodes' displacement at 1 sigma; scores in units of each mode's sigma",
        "n_modes": pca.n_modes,
        "total_variance_mm2": float(pca.total_variance),
        "explained_variance_ratio": [float(x) for x in pca.explained_variance_ratio],
        "std_mm": [float(x) for x in pca.std],
        "node_rms_mm_at_1sigma": node_rms,
        "modes": mode_rows,
        "note": None if pca.n_modes else ("one subject: no variation to analyse" if N == 1
                                          else "the subjects' hosts are identical: no variation"),
    }
    files.append(atomic_write_text(out / "modes.json",
                                   json.dumps(json_safe(modes_doc), indent=1, allow_nan=False) + "\n"))

    # ---- per subject
    subjects = {}
    for sid in ids:
        host = models[sid][0]
        with torch.no_grad():
            vol = float(host.volume())
        subjects[sid] = {"run_dir": str(run_dirs[sid]), "volume_mm3": vol, **_run_metrics(Path(run_dirs[sid]))}
    with torch.no_grad():
        mean_volume = float(mean_host.volume())
        mean_min_j = float(mean_host.min_jacobians(n=4).min())

    summary = {
        "format": "facemorph-population",
        "version": 1,
        "n": N,
        "subjects": subjects,
        "failed": failed,
        "mean": {"host": "mean/host.exf", "muscles": {n: f"mean/muscles/{n}.exf" for n in ref_muscles},
                 # volume is cubic in the parameters: the mean model's volume is not the subjects' mean volume
                 "volume_mm3": mean_volume,
                 "subjects_mean_volume_mm3": float(np.mean([subjects[s]["volume_mm3"] for s in ids])),
                 "min_jacobian": mean_min_j},
        "mean_spread_mm": float(spread.mean()),
        "rms_spread_mm": float(np.sqrt((spread**2).mean())),
        "max_spread_mm": float(spread.max()),
        "max_spread_node": int(ref_host.node_ids[int(spread.argmax())]),
        "muscle_mean_spread_mm": {n: float(s.mean()) for n, s in muscle_spread.items()},
        "n_modes": pca.n_modes,
        "pca_space": space,
        "explained_variance_ratio": [float(x) for x in pca.explained_variance_ratio],
        "mode_std_mm": [float(x) for x in pca.std],
        "mode_node_rms_mm": node_rms,
    }
    if figure:
        try:
            files.append(overview_figure(mean_host, spread_field, surf_group, pca, subjects, failed,
                                         out / "overview.png", resolution=resolution, node_rms=node_rms,
                                         pca_space=space))
        except ImportError as exc:
            log.warning("overview.png not written: %s", exc)
    _remove_stale(out, files)
    summary["files"] = [str(Path(f).relative_to(out)) for f in files] + ["population.json"]
    atomic_write_text(out / "population.json", json.dumps(json_safe(summary), indent=1, allow_nan=False) + "\n")
    summary["out_dir"] = str(out)
    return summary


def _remove_stale(out: Path, written: Sequence[Path]) -> None:
    """Remove the mean and mode meshes of an earlier summary that this one did not write (fewer modes or other
    muscles), so the folder holds one population's outputs only. Nothing outside mean/ and modes/ is touched."""
    keep = {Path(f).resolve() for f in written}
    for sub in ("mean", "modes"):
        d = out / sub
        if not d.is_dir():
            continue
        for f in sorted(d.rglob("*.exf")):
            if f.resolve() not in keep:
                f.unlink()
        for dd in sorted((x for x in d.rglob("*") if x.is_dir()), key=lambda x: -len(x.parts)):
            if not any(dd.iterdir()):
                dd.rmdir()


def summarize_batch(batch_dir, out_dir=None, **kw) -> dict:
    """:func:`summarize` of a batch output folder's finished subjects (:func:`done_run_dirs`) into ``out_dir``
    (default ``<batch_dir>/population``)."""
    done, failed = done_run_dirs(batch_dir)
    return summarize(done, Path(out_dir) if out_dir is not None else Path(batch_dir) / "population", failed, **kw)


# ================================================================================================ figure
def _skin_image(mesh, field, group, resolution: int, size=(900, 900)):
    """The mean skin coloured by spread, rendered off-screen (pyvista) to an RGB array; None without pyvista."""
    try:
        from . import vis

        vis.require("pyvista", "vis", "the population overview")
    except ImportError:  # MissingDependencyError too  # pragma: no cover - depends on the environment
        return None
    poly = vis.surface_polydata(mesh, group, resolution, {"spread": field})
    direction = vis.view_direction(mesh, group)

    @vis._quiet_vtk
    def render():
        _, pl = vis._plotter(size)
        try:
            pl.add_mesh(poly, scalars="spread", cmap="magma", smooth_shading=True,
                        scalar_bar_args=vis._bar("spread: RMS distance from the mean (mm)"))
            vis._camera(pl, poly, direction)
            return pl.screenshot(return_img=True)
        finally:
            pl.close()

    return render()


def overview_figure(mean_host, spread_field, group, pca: PCAResult, subjects: Mapping[str, dict],
                    failed: Mapping[str, dict], path, resolution: int = 4, size=(16.0, 5.6),
                    node_rms: Sequence[float] | None = None, pca_space: str = "parameters") -> Path:
    """``overview.png``: (a) the mean skin coloured by the spread, (b) the explained variance of each mode
    (bars) and its cumulative sum, (c) per subject the fit's final RMS (bars; initial RMS as markers) and the
    host's volume change (right axis); failed subjects are listed. matplotlib (Agg, no pyplot state)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from .io.atomic import atomic_write

    fig = Figure(figsize=tuple(size), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.subplots(1, 3, gridspec_kw={"width_ratios": [1.1, 1.0, 1.3]})
    a = ax[0]
    img = _skin_image(mean_host, spread_field, group, resolution)
    if img is not None:
        a.imshow(img)
        a.set_axis_off()
    else:  # pragma: no cover - pyvista missing: a flat projection
        import torch

        from .io.meshes import surface_arrays

        s = surface_arrays(mean_host, group, resolution)
        val = np.asarray(spread_field(torch.as_tensor(s.elements), torch.as_tensor(s.xi)))
        V = s.vertices - s.vertices.mean(0)
        _, _, vt = np.linalg.svd(V, full_matrices=False)
        xy = V @ vt[:2].T
        tp = a.tripcolor(xy[:, 0], xy[:, 1], s.triangles, val, cmap="magma", shading="gouraud")
        fig.colorbar(tp, ax=a, label="spread (mm)")
        a.set_aspect("equal")
    a.set_title(f"mean model ({len(subjects)} subjects): skin by spread")
    a = ax[1]
    if pca.n_modes:
        k = np.arange(1, pca.n_modes + 1)
        a.bar(k, 100 * pca.explained_variance_ratio, color="tab:blue", alpha=0.8, label="mode")
        a.plot(k, 100 * np.cumsum(pca.explained_variance_ratio), "o-", color="black", label="cumulative")
        if node_rms is not None:  # how far the nodes move at 1 sigma (RMS over nodes)
            for i in range(pca.n_modes):
                a.annotate(f"{node_rms[i]:.2g} mm", (k[i], 100 * pca.explained_variance_ratio[i]), ha="center",
                           va="bottom", fontsize=8)
        a.set_xticks(k)
        a.set_ylim(0, 105)
        a.legend(fontsize=8, loc="center right")
    else:
        a.text(0.5, 0.5, "no modes\n(fewer than two distinct subjects)", ha="center", va="center",
               transform=a.transAxes)
    a.set_xlabel("mode")
    a.set_ylabel("explained variance (%)")
    title = ("principal modes of the host's parameters" if pca_space == "parameters" else
             "principal modes of the host's node positions")
    if node_rms is not None and pca.n_modes:
        title += "\n(labels: node RMS at 1σ)"
    a.set_title(title, fontsize=11)
    a.grid(alpha=0.3, axis="y")
    a = ax[2]
    names = list(subjects)
    x = np.arange(len(names))
    rms = np.array([subjects[n].get("rms_final_mm", np.nan) for n in names], dtype=np.float64)
    rms0 = np.array([subjects[n].get("rms_initial_mm", np.nan) for n in names], dtype=np.float64)
    dv = np.array([subjects[n].get("volume_change_percent", np.nan) for n in names], dtype=np.float64)
    a.bar(x - 0.2, np.nan_to_num(rms), width=0.4, color="tab:green", label="final RMS (mm)")
    if np.isfinite(rms0).any():
        a.plot(x - 0.2, rms0, "v", color="tab:green", markerfacecolor="none", label="initial RMS (mm)")
    a.set_ylabel("data RMS (mm)")
    a.set_xticks(x)
    a.set_xticklabels(names, rotation=45 if len(names) > 8 else 0, fontsize=8)
    b = a.twinx()
    b.bar(x + 0.2, np.nan_to_num(dv), width=0.4, color="tab:red", alpha=0.7, label="volume change (%)")
    b.axhline(0.0, color="grey", lw=0.8)
    b.set_ylabel("host volume change (%)")
    h1, l1 = a.get_legend_handles_labels()
    h2, l2 = b.get_legend_handles_labels()
    a.legend(h1 + h2, l1 + l2, fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.1), ncol=3, frameon=False)
    title = "per subject"
    if failed:
        shown = ", ".join(sorted(failed)[:6]) + (" ..." if len(failed) > 6 else "")
        title += f" (failed: {shown})"
    a.set_title(title)
    a.grid(alpha=0.3, axis="y")
    fig.tight_layout()
    return atomic_write(path, lambda tmp: fig.savefig(tmp, format="png"))
