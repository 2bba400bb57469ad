"""Zinc EX files: read EX Version 3 (``.exf``), EX Version 2 and legacy ``.exnode`` + ``.exelem``; write EX 3.

A file is tokenized (:mod:`.cursor`) and parsed completely into plain structures (:mod:`.records`, by
:mod:`.headers` and :mod:`.parse`) before a :class:`~facemorph.mesh.HermiteMesh` is built (:mod:`.build`),
so a malformed file raises :class:`~facemorph.errors.FileFormatError` (file, line, reason) and nothing
half-read is returned; :mod:`.write` writes. The grammar read is in ``docs/design.md`` (Zinc EX files).
This package imports numpy and torch only.
"""

# DATA_FIELDS is public, though not in __all__ (as before the split).
from .read import DATA_FIELDS as DATA_FIELDS
from .read import DataPoints, read_datapoints, read_ex
from .write import write_datapoints, write_ex

__all__ = ["DataPoints", "read_datapoints", "read_ex", "write_datapoints", "write_ex"]
