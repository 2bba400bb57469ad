"""The subjects manifest as ``make_subjects`` writes it, read back: ``id,scan,landmarks``.

Not the batch's reader (:func:`facemorph.batch.read_manifest`, which ``facemorph batch`` uses): the two agree on
what ``make_subjects`` writes but not on edge cases or errors (tests/test_population.py pins where), so this one
is not yet an alias of that one; nothing in the package calls it.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

from ..errors import FileFormatError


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
    rows = [(i + 1, r) for i, r in enumerate(csv.reader(p.read_text(encoding="utf-8").splitlines()))
            if r and not r[0].lstrip().startswith("#")]
    if not rows:
        raise FileFormatError(p, None, "the manifest is empty")
    header = [h.strip().lower() for h in rows[0][1]]
    if "id" not in header or "scan" not in header:
        raise FileFormatError(p, rows[0][0],
                              f"the header must name the columns id and scan (and landmarks); got {rows[0][1]}")
    ci, cs = header.index("id"), header.index("scan")
    cl = header.index("landmarks") if "landmarks" in header else None
    out, seen = [], set()
    for line, raw in rows[1:]:
        r = [c.strip() for c in raw] + [""] * (len(header) - len(raw))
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
