"""The subjects manifest read back as ``ManifestEntry`` rows: the batch's reader, seen as ``id, scan, landmarks``.

One reader serves both (:func:`facemorph.batch.read_manifest`): the same checks, the same paths (``~`` and
``$VAR`` expanded, relative to the manifest's folder, normalised), the same :class:`~facemorph.errors.ManifestError`.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from ..batch.manifest import read_manifest as _read_subjects


@dataclass(frozen=True)
class ManifestEntry:
    """One row of a subjects manifest: ``id``, ``scan`` and ``landmarks`` (absolute; landmarks may be None)."""

    id: str
    scan: Path
    landmarks: Path | None


def read_manifest(path: str | os.PathLike) -> list[ManifestEntry]:
    """The subjects of a manifest (CSV ``id,scan[,landmarks]`` as ``make_subjects`` writes it, or any manifest
    ``facemorph batch`` reads), as ``ManifestEntry`` rows; the batch-only columns (run keys, ``meta.*``) are
    dropped.

    Raises:
        ManifestError (a FileFormatError) naming the file and line of every problem; FileNotFoundError.
    """
    return [ManifestEntry(s.id, Path(s.scan), Path(s.landmarks) if s.landmarks else None)
            for s in _read_subjects(path)]
