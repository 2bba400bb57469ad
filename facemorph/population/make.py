"""``make_subjects``: a population of subject scans, landmarks, provenance and manifest (docs/population.md)."""

from __future__ import annotations

import csv
import io
import json
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import FacemorphError
from .frames import VOLUME_PRESERVING, deform, deformation_determinant, face_frame
from .sources import FACE_MODEL_NAMES, SOURCES, source_geometry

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
PARAMETER_RANGES: dict[str, dict[str, Any]] = {  # (lo, hi) ranges drawn from, or fixed values
    "sag": {"amplitude": (3.0, 6.0), "width": (50.0, 70.0), "w0": -40.0, "t": 15.0},
    "bulge": {"amplitude": (5.0, 10.0), "u_c": (35.0, 45.0), "v_c": (-35.0, -20.0), "sigma": (18.0, 25.0)},
    "stretch": {"a": (1.04, 1.10), "b": (0.93, 0.98)},
    "scale": {"a": (0.92, 1.08), "b": (0.92, 1.08), "c": (0.92, 1.08)},
    "rigid": {"rotation_deg": (-12.0, 12.0), "translation": (-20.0, 20.0)},
}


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
    from ..io.atomic import atomic_write

    raw = path.read_bytes()
    end = raw.find(b"end_header\n")
    body = end + len(b"end_header\n") if end >= 0 else 0
    keep = body + (len(raw) - body) // 2

    def write(tmp: str) -> None:
        with open(tmp, "wb") as fh:
            fh.write(raw[:keep])

    atomic_write(path, write)
    return {"kind": "truncated binary PLY", "bytes_kept": int(keep), "bytes_full": len(raw)}


def _progress(items: Sequence, desc: str, on: bool, report: Callable[[str], None] | None):
    """``items``, with a bar on stderr when it is a terminal and, when it is not (nohup, SLURM, a notebook's
    ``!facemorph``), a line an item given to ``report`` (the CLI prints it); silent unless ``on``."""
    import sys

    if not on:
        yield from items
        return
    if sys.stderr.isatty():
        from tqdm import tqdm

        yield from tqdm(items, desc=desc, unit="subject", file=sys.stderr, leave=False, dynamic_ncols=True)
        return
    for k, it in enumerate(items):
        if report is not None:
            report(f"{desc}: {k + 1}/{len(items)} {it['id'] if isinstance(it, Mapping) and 'id' in it else ''}".rstrip())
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
    report: Callable[[str], None] | None = None,
) -> Path:
    """Write ``n`` subjects (scans + landmarks) made from real geometry under known deformations (see
    docs/population.md) into ``out_dir`` and return the manifest ``out_dir/subjects.csv``.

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
        progress: a bar on a terminal; without one, a line a subject given to ``report`` (none if ``None``).

    Raises:
        FacemorphError: n < 1, an unknown id in ``corrupt``, an unknown source; the downloads' errors.
    """
    n = int(n)
    plan = _checked_plan(n, seed, max_points, corrupt, sources)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    records, frames, descriptions = [], {}, {}
    for p in _progress(plan, "population", progress, report):
        src = source_geometry(p["source"])
        frame = face_frame(src.landmarks)
        frames[p["source"]] = {"origin": frame["origin"].tolist(), "axes": frame["axes"].tolist()}
        descriptions[p["source"]] = src.description
        records.append(_write_subject(out, p, src, frame, max_points, corrupt))
    return _write_provenance(out, n, seed, max_points, descriptions, frames, records)


def _checked_plan(n: int, seed: int, max_points: int | None, corrupt: Sequence[str],
                  sources: Sequence[str] | None) -> list[dict]:
    """:func:`make_subjects`'s arguments checked, and its subjects: id, source, drawn deformations."""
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
    return plan


def _write_subject(out: Path, p: Mapping, src, frame: Mapping, max_points: int | None,
                   corrupt: Sequence[str]) -> dict:
    """Subject ``p``'s scan ``sNN.ply`` and landmarks ``sNN.csv`` (damaged when its id is in ``corrupt``);
    its record in ``subjects.json``."""
    from ..io.landmarks import write_landmarks
    from ..io.scans import Scan, write_scan
    from ..scan.preprocess import vertex_normals

    V = deform(src.vertices, frame, p["deformations"])
    names = list(src.landmarks)
    L = deform(np.stack([src.landmarks[k] for k in names]), frame, p["deformations"])
    normals = vertex_normals(V, src.faces)
    if max_points is not None and len(V) > int(max_points):
        rng = np.random.default_rng(p["subsample_seed"])
        keep = np.sort(rng.choice(len(V), int(max_points), replace=False))
        scan = Scan(V[keep], normals=normals[keep], colors=None if src.colors is None else src.colors[keep])
        kind = "points"
    else:
        scan = Scan(V, faces=src.faces, normals=normals, colors=None if src.colors is None else np.array(src.colors))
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
        "faces": len(scan.faces) if scan.faces is not None else 0,  # 0 unless is_mesh
        "subsample_seed": p["subsample_seed"] if kind == "points" else None,
        "landmark_count": len(names),
        "shared_landmarks": [k for k in names if k in FACE_MODEL_NAMES],
        "corrupt": None,
    }
    if p["id"] in corrupt:
        rec["corrupt"] = _truncate(scan_path)
    return rec


def _write_provenance(out: Path, n: int, seed: int, max_points: int | None, descriptions: dict, frames: dict,
                      records: list[dict]) -> Path:
    """``subjects.json`` (provenance), then the manifest ``subjects.csv``, which it returns."""
    from ..io.atomic import atomic_write_text, json_safe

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
