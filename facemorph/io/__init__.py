"""Files, for every stage: Zinc EX (:mod:`.exformat`), scans (:mod:`.scans`), landmarks (:mod:`.landmarks`),
point files (:mod:`.points`), VTK / triangle-mesh export (:mod:`.meshes`), atomic writes (:mod:`.atomic`) and
the real faces fetched from PyPI at run time (:mod:`.data`). Submodules are imported lazily, so
``import facemorph.io`` needs none of the optional dependencies.
"""

from __future__ import annotations

import errno
import os
from pathlib import Path

__all__ = ["read_mesh", "EX_SUFFIXES"]

#: Suffixes read as Zinc EX files (EX Version 3 ``.exf``/``.ex*``, legacy ``.exnode`` + ``.exelem``).
EX_SUFFIXES = (".exf", ".ex", ".ex2", ".exnode", ".exelem", ".exregion")


def read_mesh(path: str | os.PathLike, field: str = "coordinates"):
    """Read a :class:`~facemorph.mesh.HermiteMesh` from a mesh file, dispatching on its suffix.

    Args:
        path: an EX file (see :data:`EX_SUFFIXES`).
        field: the coordinate field to read.

    Raises:
        FileNotFoundError: no such file.
        FileFormatError: an unsupported suffix or a malformed file (with the file, line and reason).
    """
    from ..errors import FileFormatError

    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(errno.ENOENT, "no such file", str(p))
    if p.suffix.lower() in EX_SUFFIXES:
        from .exformat import read_ex

        return read_ex(p, field=field)
    raise FileFormatError(p, None, f"unsupported mesh format {p.suffix!r}; expected one of {', '.join(EX_SUFFIXES)}")
