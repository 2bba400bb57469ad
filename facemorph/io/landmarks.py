"""Named landmarks: reading, writing, renaming and matching.

Landmarks are an insertion-ordered ``dict`` from name to a ``(3,)`` float64 array (mm), read from CSV, JSON,
MeshLab ``.pp`` or menpo ``.ljson`` files, or taken as material points of a Hermite mesh; name maps pair a
scan's names with a model's. The formats and their rules: ``docs/landmarks.md#landmark-files``.
"""

from __future__ import annotations

import csv
import io
import json
import logging
import math
import os
import re
import xml.etree.ElementTree as ET
from collections.abc import Iterable, Mapping
from pathlib import Path

import numpy as np

from ..errors import FacemorphError, FileFormatError, LandmarkError  # LandmarkError re-exported: it lived here
from .atomic import atomic_write_text

__all__ = [
    "LandmarkError",
    "LANDMARK_SUFFIXES",
    "read_landmarks",
    "write_landmarks",
    "read_name_map",
    "rename",
    "match_landmarks",
    "read_material_points",
    "marker_points",
    "evaluate_material_points",
    "read_model_landmarks",
    "landmark_array",
]

log = logging.getLogger(__name__)

LANDMARK_SUFFIXES = (".csv", ".json", ".pp", ".ljson")

Landmarks = dict  # name -> (3,) float64


def _add(out: dict, name: str, xyz, p: Path, line: int | None) -> None:
    name = str(name).strip()
    if not name:
        raise FileFormatError(p, line, "a landmark without a name")
    if name in out:
        raise FileFormatError(p, line, f"landmark {name!r} appears twice")
    arr = np.asarray([np.nan if v is None else v for v in xyz], dtype=np.float64)
    if arr.shape != (3,):
        raise FileFormatError(p, line, f"landmark {name!r} has {arr.size} coordinates; expected 3")
    out[name] = arr


# ---------------------------------------------------------------------------------------------- reading
def read_landmarks(
    path: str | os.PathLike, scale: float = 1.0, naming: str = "index", group: str | None = None
) -> dict[str, np.ndarray]:
    """Read landmarks by suffix (:data:`LANDMARK_SUFFIXES`).

    Args:
        path: the file.
        scale: factor applied to the coordinates (e.g. a scan's ``Scan.scale`` when the landmarks are in the
            scan file's units).
        naming: for ``.ljson``: ``"index"`` (``lm00``...) or ``"label"`` (``<label>_<k>``).
        group: for ``.ljson`` version 3: the landmark group (default: the first).

    Returns:
        ``{name: (3,) float64}`` in file order.

    Raises:
        FileNotFoundError; FileFormatError naming the file, line (where known) and reason.
    """
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(2, "no such file", str(p))
    suffix = p.suffix.lower()
    text = p.read_text(encoding="utf-8", errors="replace")
    if suffix == ".csv":
        out = _parse_csv(p, text)
    elif suffix == ".json":
        out = _parse_json(p, text)
    elif suffix == ".pp":
        out = _parse_pp(p, text)
    elif suffix == ".ljson":
        out = _parse_ljson(p, text, naming, group)
    else:
        raise FileFormatError(p, None, f"unsupported landmark format {suffix!r}; expected one of {', '.join(LANDMARK_SUFFIXES)}")
    if not out:
        raise FileFormatError(p, None, "no landmarks in the file")
    if scale != 1.0:
        out = {k: v * scale for k, v in out.items()}
    return out


def _rows(text: str) -> list[tuple[int, list[str]]]:
    rows = []
    for no, ln in enumerate(text.splitlines(), 1):
        s = ln.split("#", 1)[0].strip()
        if s:
            rows.append((no, [c.strip() for c in next(csv.reader([s], skipinitialspace=True))]))
    return rows


def _is_float(s: str) -> bool:
    try:
        float(s)
        return True
    except ValueError:
        return False


def _parse_csv(p: Path, text: str) -> dict:
    rows = _rows(text)
    out: dict = {}
    if rows and not all(_is_float(c) for c in rows[0][1][1:4]):
        header = [c.lower() for c in rows[0][1]]
        rows = rows[1:]
        try:
            cols = [header.index(k) for k in ("name", "x", "y", "z")]
        except ValueError:
            cols = [0, 1, 2, 3]
    else:
        cols = [0, 1, 2, 3]
    for no, r in rows:
        if len(r) <= max(cols):
            raise FileFormatError(p, no, f"expected name,x,y,z; got {len(r)} fields")
        try:
            xyz = [float(r[c]) if r[c] != "" else math.nan for c in cols[1:]]
        except ValueError:
            raise FileFormatError(p, no, f"not a number in {','.join(r)!r}") from None
        _add(out, r[cols[0]], xyz, p, no)
    return out


def _parse_json(p: Path, text: str) -> dict:
    try:
        d = json.loads(text)
    except json.JSONDecodeError as exc:
        raise FileFormatError(p, exc.lineno, f"invalid JSON: {exc.msg}") from None
    if isinstance(d, dict) and "landmarks" in d and not _looks_xyz(d["landmarks"]):
        d = d["landmarks"]
    out: dict = {}
    try:
        if isinstance(d, dict):
            for k, v in d.items():
                if isinstance(v, dict):
                    v = v.get("point", v.get("position", [v.get("x"), v.get("y"), v.get("z")]))
                _add(out, k, v, p, None)
        elif isinstance(d, list):
            for i, item in enumerate(d):
                if not isinstance(item, dict) or "name" not in item:
                    raise FileFormatError(p, None, f"item {i} is not an object with a 'name'")
                v = item.get("point", item.get("position"))
                if v is None:
                    v = [item.get("x"), item.get("y"), item.get("z")]
                _add(out, item["name"], v, p, None)
        else:
            raise FileFormatError(p, None, "expected an object {name: [x, y, z]} or a list of {name, x, y, z}")
    except (TypeError, ValueError) as exc:
        if isinstance(exc, FileFormatError):
            raise
        raise FileFormatError(p, None, f"bad landmark coordinates: {exc}") from None
    return out


def _looks_xyz(v) -> bool:
    return isinstance(v, list) and len(v) == 3 and all(isinstance(c, (int, float)) for c in v)


def _parse_pp(p: Path, text: str) -> dict:
    try:
        root = ET.fromstring(text)
    except ET.ParseError as exc:
        raise FileFormatError(p, exc.position[0], f"invalid XML: {exc}") from None
    out: dict = {}
    for i, el in enumerate(root.iter("point")):
        if el.get("active", "1").strip() in ("0", "false", "False"):
            log.info("%s: landmark %r is inactive; skipped", p, el.get("name"))
            continue
        try:
            xyz = [float(el.get(k, "")) for k in ("x", "y", "z")]  # a missing one: ValueError
        except (TypeError, ValueError):
            raise FileFormatError(p, None, f"point {i} ({el.get('name')!r}) lacks a numeric x, y or z") from None
        _add(out, el.get("name", f"lm{i:02d}"), xyz, p, None)
    return out


def _ljson_names(n: int, labels: list, naming: str, p: Path) -> list[str]:
    width = max(2, len(str(n - 1)))
    names = [f"lm{i:0{width}d}" for i in range(n)]
    if naming == "index":
        return names
    if naming != "label":
        raise FacemorphError(f"{p}: naming must be 'index' or 'label', got {naming!r}")
    seen: set[int] = set()
    for lab in labels:
        mask = lab.get("mask", [])
        w = max(2, len(str(len(mask) - 1)))
        for k, i in enumerate(mask):
            if 0 <= i < n and i not in seen:
                names[i] = f"{lab.get('label', 'label')}_{k:0{w}d}"
                seen.add(i)
    return names


def _parse_ljson(p: Path, text: str, naming: str, group: str | None) -> dict:
    try:
        d = json.loads(text)
    except json.JSONDecodeError as exc:
        raise FileFormatError(p, exc.lineno, f"invalid JSON: {exc.msg}") from None
    version = d.get("version", 2) if isinstance(d, dict) else None
    try:
        if version == 1:  # groups: [{label, landmarks: [{point: [..]}]}]: labels are the groups
            pts: list = []
            labels: list = []
            for g in d["groups"]:
                start = len(pts)
                pts += [lm["point"] for lm in g["landmarks"]]
                labels.append({"label": g["label"], "mask": list(range(start, len(pts)))})
        elif version == 2:
            pts = d["landmarks"]["points"]
            labels = d.get("labels", [])
        elif version == 3:
            groups = d["groups"]
            if not groups:
                raise FileFormatError(p, None, "no landmark groups")
            if group is None:
                group = next(iter(groups))
            elif group not in groups:
                raise FileFormatError(p, None, f"no landmark group {group!r}; groups are {sorted(groups)}")
            pts = groups[group]["landmarks"]["points"]
            labels = groups[group].get("labels", [])
        else:
            raise FileFormatError(p, None, f"unsupported LJSON version {version!r}")
    except (KeyError, TypeError) as exc:
        raise FileFormatError(p, None, f"not a menpo LJSON landmark file (missing {exc})") from None
    pts = [[math.nan] * 3 if q is None else q for q in pts]
    if any(len(q) != 3 for q in pts):
        raise FileFormatError(p, None, "LJSON points are not 3-D")
    names = _ljson_names(len(pts), labels, naming, p)
    out: dict = {}
    for name, q in zip(names, pts):
        _add(out, name, q, p, None)
    return out


# ---------------------------------------------------------------------------------------------- writing
def write_landmarks(landmarks: Mapping[str, object], path: str | os.PathLike) -> Path:
    """Write landmarks atomically as CSV (``name,x,y,z`` with a header) or JSON (``{name: [x, y, z]}``).

    Raises:
        FileFormatError: another suffix.
    """
    p = Path(path)
    suffix = p.suffix.lower()
    items = [(str(k), np.asarray(v, dtype=np.float64).reshape(3)) for k, v in landmarks.items()]
    if suffix == ".csv":
        s = io.StringIO()
        w = csv.writer(s, lineterminator="\n")
        w.writerow(["name", "x", "y", "z"])
        for k, v in items:
            w.writerow([k] + [repr(float(c)) for c in v])
        return atomic_write_text(p, s.getvalue())
    if suffix == ".json":
        d = {k: [None if not math.isfinite(c) else float(c) for c in v] for k, v in items}
        return atomic_write_text(p, json.dumps(d, indent=1) + "\n")
    raise FileFormatError(p, None, f"landmarks are written as .csv or .json, not {suffix!r}")


# ---------------------------------------------------------------------------------------------- names
def read_name_map(source: str | os.PathLike | Mapping[str, str]) -> dict[str, str]:
    """A name map ``{scan_name: model_name}`` from a dict or a CSV file of pairs (see the module notes)."""
    if isinstance(source, Mapping):
        return {str(k): str(v) for k, v in source.items()}
    p = Path(source)
    if not p.exists():
        raise FileNotFoundError(2, "no such file", str(p))
    rows = _rows(p.read_text(encoding="utf-8", errors="replace"))
    order = (0, 1)
    if rows and {c.lower() for c in rows[0][1][:2]} == {"scan", "model"}:
        order = (0, 1) if rows[0][1][0].lower() == "scan" else (1, 0)
        rows = rows[1:]
    out: dict[str, str] = {}
    for no, r in rows:
        if len(r) < 2 or not r[0] or not r[1]:
            raise FileFormatError(p, no, "expected a pair scan_name,model_name")
        a, b = r[order[0]], r[order[1]]
        if a in out:
            raise FileFormatError(p, no, f"scan landmark {a!r} is mapped twice")
        out[a] = b
    if not out:
        raise FileFormatError(p, None, "the name map is empty")
    return out


def rename(landmarks: Mapping[str, np.ndarray], mapping: Mapping[str, str]) -> dict[str, np.ndarray]:
    """Rename landmarks by ``mapping`` (names it does not list keep theirs)."""
    out: dict[str, np.ndarray] = {}
    for k, v in landmarks.items():
        n = mapping.get(k, k)
        if n in out:
            raise LandmarkError(f"two landmarks are renamed to {n!r}", [n])
        out[n] = v
    return out


def match_landmarks(
    scan: Mapping[str, np.ndarray],
    model: Mapping[str, np.ndarray],
    mapping: Mapping[str, str] | None = None,
    strict: bool = True,
) -> tuple[list[str], np.ndarray, np.ndarray]:
    """Pair scan and model landmarks by (mapped) name.

    Args:
        scan, model: landmark dicts.
        mapping: optional ``{scan_name: model_name}``.
        strict: a scan landmark with no model counterpart raises (listing them); otherwise it is left out
            with a log line. Model landmarks that the scan lacks are always fine.

    Returns:
        ``(names, src, dst)``: the model names in scan order, scan points ``(K, 3)`` and model points
        ``(K, 3)``.

    Raises:
        LandmarkError: unmatched names (strict), fewer than three pairs.
    """
    sc = rename(scan, mapping) if mapping else dict(scan)
    names = [k for k in sc if k in model]
    missing = [k for k in sc if k not in model]
    if missing and strict:
        inv = {v: k for k, v in (mapping or {}).items()}
        shown = [f"{inv[m]}->{m}" if m in inv else m for m in missing]
        model_names = list(model)
        raise LandmarkError(
            f"{len(missing)} scan landmark(s) have no model landmark of the same name: {', '.join(shown[:20])}"
            f"{' ...' if len(shown) > 20 else ''} (model landmarks: {', '.join(model_names[:20])}"
            f"{' ...' if len(model_names) > 20 else ''}); pass a name map (--map) or strict=False",
            missing,
        )
    if missing:
        log.info("landmarks without a model counterpart, left out: %s", ", ".join(missing))
    if len(names) < 3:
        raise LandmarkError(
            f"registration needs at least 3 landmarks that the scan and the model share; found {len(names)}"
            f" ({', '.join(names) or 'none'})",
            names,
        )
    src = np.stack([np.asarray(sc[k], dtype=np.float64) for k in names])
    dst = np.stack([np.asarray(model[k], dtype=np.float64) for k in names])
    return names, src, dst


def landmark_array(landmarks: Mapping[str, np.ndarray], names: Iterable[str] | None = None) -> np.ndarray:
    """``(K, 3)`` points of ``names`` (default: all, in order)."""
    names = list(landmarks) if names is None else list(names)
    return np.stack([np.asarray(landmarks[k], dtype=np.float64).reshape(3) for k in names]) if names else np.zeros((0, 3))


# ---------------------------------------------------------------------------------------------- material points
def read_material_points(path: str | os.PathLike) -> dict[str, tuple[int, np.ndarray]]:
    """``{name: (element identifier, ξ)}`` from a CSV ``name,element_id,xi1,xi2[,xi3]`` (header optional)."""
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(2, "no such file", str(p))
    rows = _rows(p.read_text(encoding="utf-8", errors="replace"))
    if rows and not _is_float(rows[0][1][1] if len(rows[0][1]) > 1 else ""):
        rows = rows[1:]
    out: dict[str, tuple[int, np.ndarray]] = {}
    for no, r in rows:
        if len(r) not in (4, 5):
            raise FileFormatError(p, no, f"expected name,element_id,xi1,xi2[,xi3]; got {len(r)} fields")
        try:
            eid = int(r[1])
            xi = np.array([float(c) for c in r[2:]], dtype=np.float64)
        except ValueError:
            raise FileFormatError(p, no, f"bad element identifier or xi in {','.join(r)!r}") from None
        if ((xi < -1e-9) | (xi > 1 + 1e-9)).any():
            raise FileFormatError(p, no, f"xi {xi.tolist()} is outside [0, 1]")
        if r[0] in out:
            raise FileFormatError(p, no, f"landmark {r[0]!r} appears twice")
        out[r[0]] = (eid, xi)
    if not out:
        raise FileFormatError(p, None, "no material points in the file")
    return out


def marker_points(mesh) -> dict[str, tuple[int, np.ndarray]]:
    """The mesh's markers as ``{name: (element identifier, ξ)}``."""
    return {m.name: (int(mesh.element_ids[m.element]), np.asarray(m.xi, dtype=np.float64)) for m in mesh.markers}


def evaluate_material_points(mesh, points: Mapping[str, tuple[int, np.ndarray]]) -> dict[str, np.ndarray]:
    """Positions ``{name: (3,)}`` of material points ``{name: (element identifier, ξ)}`` on an unbatched mesh."""
    import torch

    if not points:
        return {}
    if len(mesh.batch_shape):
        raise FacemorphError("material landmarks need one mesh, not a batch")
    names = list(points)
    eids = np.array([points[k][0] for k in names], dtype=np.int64)
    xi = np.stack([np.asarray(points[k][1], dtype=np.float64) for k in names])
    if xi.shape[1] != mesh.dim:
        raise FacemorphError(f"material landmarks have {xi.shape[1]} xi coordinates; the mesh is {mesh.dim}-D")
    el = torch.as_tensor(mesh.element_index(eids), device=mesh.device)
    with torch.no_grad():
        x = mesh.evaluate(el, torch.as_tensor(xi, dtype=mesh.dtype, device=mesh.device))
    x = x.detach().cpu().double().numpy()
    return {k: x[i] for i, k in enumerate(names)}


def read_model_landmarks(source: str | os.PathLike, mesh=None) -> dict[str, np.ndarray]:
    """Model landmarks from a file or from the mesh's markers.

    ``source`` is ``"markers"`` (the mesh's EX markers), a material-point CSV (a header naming
    ``element_id``/``element``, or five fields a row) evaluated on ``mesh``, or any landmark file.
    """
    if str(source) == "markers":
        if mesh is None or not getattr(mesh, "markers", None):
            raise LandmarkError("--model-landmarks markers needs a Hermite mesh with markers; this model has none")
        return evaluate_material_points(mesh, marker_points(mesh))
    p = Path(source)
    if p.suffix.lower() == ".csv" and p.exists():
        rows = _rows(p.read_text(encoding="utf-8", errors="replace"))
        if rows:
            head = [c.lower() for c in rows[0][1]]
            # A header naming the element column, or rows of five fields with an integer second field.
            material = any(re.fullmatch(r"element(_id)?", c) for c in head) or (
                len(rows[0][1]) == 5 and re.fullmatch(r"[+-]?\d+", rows[0][1][1]) is not None
            )
            if material:
                if mesh is None:
                    raise FileFormatError(p, None, "material-point landmarks (element_id, xi) need a Hermite mesh model")
                return evaluate_material_points(mesh, read_material_points(p))
    return read_landmarks(p)
