"""The public readers: :func:`read_ex` (a mesh) and :func:`read_datapoints` (scaffoldfitter's data files)."""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import NamedTuple

import numpy as np

from ...errors import FileFormatError
from ...mesh import HermiteMesh
from .build import build, real3
from .parse import Parser
from .records import Region

log = logging.getLogger(__package__)


def _legacy_pair(p: Path, elem_path) -> list[Path]:
    suffix = p.suffix.lower()
    if elem_path is not None:
        return [p, Path(elem_path)]
    if suffix in (".exnode", ".exelem"):
        twin = p.with_suffix(".exelem" if suffix == ".exnode" else ".exnode")
        if not twin.exists():
            alt = [q for q in p.parent.glob(p.stem + ".*") if q.suffix.lower() == twin.suffix]
            if not alt:
                raise FileFormatError(p, None, f"legacy EX file without its twin {twin.name} (pass elem_path=)")
            twin = alt[0]
        return [p, twin] if suffix == ".exnode" else [twin, p]
    return [p]


def read_ex(path: str | os.PathLike, field: str = "coordinates", elem_path: str | os.PathLike | None = None) -> HermiteMesh:
    """Read a Zinc EX file (or a legacy ``.exnode`` + ``.exelem`` pair) into a :class:`HermiteMesh`.

    Args:
        path: an EX Version 2/3 file (``.exf``, ``.ex2``, ...) or a legacy ``.exnode`` / ``.exelem`` file; the
            legacy twin with the same stem is found next to it.
        field: the coordinate field (3 components, rectangular cartesian) to build the mesh from; other fields
            are parsed and ignored.
        elem_path: the element file of a legacy pair when it is not the twin of ``path``.

    Returns:
        A mesh of the highest-dimensional elements that define ``field`` (cubic Hermite / linear Lagrange
        products), float64 parameters ``(P, 3)`` with one row per (node, value label, version), the element
        DOF map, groups (elements, faces as ``(parent element index, face number)``: every parent side of an
        interior face; nodes), markers (``marker_location`` + ``marker_name``) and data points.

    Raises:
        FileNotFoundError: a file does not exist.
        FileFormatError: malformed or unsupported content, naming the file, line and reason.

    Example:
        >>> import os, tempfile
        >>> from facemorph.mesh.builders import box_mesh
        >>> from facemorph.io.exformat import write_ex
        >>> path = os.path.join(tempfile.mkdtemp(), "box.exf")
        >>> write_ex(box_mesh((2, 1, 1)), path)
        >>> mesh = read_ex(path)
        >>> mesh.n_elements, mesh.n_nodes
        (2, 12)
    """
    p = Path(path)
    files = _legacy_pair(p, elem_path)
    regions: dict[str, Region] = {}
    no_newline: list[Path] = []
    for f in files:
        try:
            text = f.read_text(encoding="utf-8", errors="replace")
        except FileNotFoundError:
            raise
        except OSError as exc:
            raise FileFormatError(f, None, f"cannot read: {exc}") from exc
        if not text.strip():
            raise FileFormatError(f, 1, "empty file (truncated?)")
        Parser(str(f), text, regions).parse()
        if not text.endswith("\n"):  # Zinc ends every line: the last number may have lost its end
            no_newline.append(f)
    mesh = build(regions, field, str(files[-1] if len(files) > 1 else p))
    for f in no_newline:  # only for a file that reads: a malformed one's error says it all, in one line
        log.warning("%s: the file does not end with a newline: it may be truncated (its last line is read as it is)", f)
    return mesh


class DataPoints(NamedTuple):
    """An EX data-point file (scaffoldfitter's input): the points, their named markers and groups."""

    points: np.ndarray  # (N, 3) the data points that are not markers (mm)
    ids: np.ndarray  # (N,) their identifiers
    markers: dict  # {marker_name: (3,)} the named marker points
    groups: dict  # {group name: indices into points} (the marker group left out)
    field: str  # the coordinate field read


#: Coordinate fields of data points, in the order tried when none is named.
DATA_FIELDS = ("data_coordinates", "marker_data_coordinates", "coordinates")


def read_datapoints(path: str | os.PathLike, field: str | None = None) -> DataPoints:
    """Read the ``datapoints`` of a Zinc EX file: scaffoldfitter's data files (``Fitter(model.exf, data.exf)``),
    whose coordinate field is ``data_coordinates`` (or ``marker_data_coordinates`` for markers), whose named
    markers carry a string field ``marker_name`` (in a ``marker`` group), and whose other groups name data
    subsets. ``field`` names the coordinate field (default: the first of :data:`DATA_FIELDS` present).

    Raises:
        FileFormatError: no data points with 3-component coordinates, two markers of one name, or malformed
            content (file and line named).
    """
    p = Path(path)
    regions: dict[str, Region] = {}
    text = p.read_text(encoding="utf-8", errors="replace")
    if not text.strip():
        raise FileFormatError(p, 1, "empty file (truncated?)")
    Parser(str(p), text, regions).parse()
    nodes = [n for reg in regions.values() for n in reg.nodesets.get("datapoints", {}).values()]
    if not nodes:
        raise FileFormatError(p, None, "no data points (no '!#nodeset datapoints' section with nodes)")
    present = {f for n in nodes for f in n.fields}
    fields = [field] if field else [f for f in DATA_FIELDS if f in present]
    if not fields:
        raise FileFormatError(p, None, f"data points without a coordinate field: expected one of {', '.join(DATA_FIELDS)}, "
                                       f"found {', '.join(sorted(present)) or 'none'}")
    pts, ids, markers = [], [], {}
    where: dict[str, int] = {}
    for n in nodes:
        xyz = next((v for v in (real3(n, f) for f in fields + [f for f in DATA_FIELDS if f in n.fields]) if v is not None), None)
        if xyz is None:
            raise FileFormatError(n.file, n.line, f"data point {n.id} has none of the coordinate fields {', '.join(fields)}")
        if "marker_name" in n.fields:
            name = str(n.fields["marker_name"][1][0]).strip()
            if name in markers:
                raise FileFormatError(n.file, n.line, f"two markers named {name!r} (data points {where[name]} and {n.id})")
            markers[name], where[name] = np.asarray(xyz, dtype=np.float64), n.id
        else:
            pts.append(xyz)
            ids.append(n.id)
    pos = {i: k for k, i in enumerate(ids)}
    groups = {}
    for reg in regions.values():
        for g in reg.groups.values():
            members = [pos[i] for i in g.nodes.get("datapoints", []) if i in pos]
            if members and g.name != "marker":
                groups[g.name] = np.asarray(sorted(set(members)), dtype=np.int64)
    P = np.asarray(pts, dtype=np.float64).reshape(-1, 3)
    if not np.isfinite(P).all() or not all(np.isfinite(v).all() for v in markers.values()):
        raise FileFormatError(p, None, "data point coordinates must be finite (NaN or inf found)")
    return DataPoints(P, np.asarray(ids, dtype=np.int64), markers, groups, fields[0])
