"""The files a command names: reading and writing meshes by suffix, and checking an output path before any work."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from ..errors import FacemorphError, FileFormatError

#: The EX suffixes a mesh output may have (any other output suffix is an export format).
EX_OUT = (".exf", ".ex")


def read(path: str, field: str):
    """The mesh in ``path`` (any format :func:`facemorph.io.read_mesh` reads), its coordinate ``field``."""
    from ..io import read_mesh

    return read_mesh(path, field=field)


def write(mesh, out: str, field: str, group: str | None = None, resolution: int | None = None) -> Path:
    """Write ``mesh`` to ``out`` by suffix: EX (``.exf``, ``.ex``) or an export format (``.vtu``, ...)."""
    from ..io.meshes import EXPORT_FORMATS, export

    p = Path(out)
    suffix = p.suffix.lower()
    if suffix in EX_OUT:
        if group is not None or resolution is not None:
            raise FileFormatError(p, None, "--group and --resolution apply to .vtu/.vtp/.ply/.obj/.stl output, not EX")
        from ..io.exformat import write_ex

        write_ex(mesh, p, field=field)  # atomic itself (temp file + os.replace)
        return p
    if suffix in EXPORT_FORMATS:
        return export(mesh, p, group=group, resolution=resolution)
    raise FileFormatError(
        p, None, f"unsupported output format {suffix!r}; use one of {', '.join(EX_OUT + EXPORT_FORMATS)}"
    )


def check_output(path: str, suffixes: Sequence[str] | None = None, what: str = "-o") -> None:
    """An output path facemorph can write (checked before any work): a known suffix, not a directory, no file
    where a folder above it should be."""
    from ..io.atomic import check_writable
    from ..io.meshes import EXPORT_FORMATS

    p = Path(path)
    if p.is_dir():
        raise FacemorphError(f"{what} {p}: is a directory; give a file name for the output")
    known = tuple(suffixes) if suffixes is not None else EX_OUT + tuple(EXPORT_FORMATS)
    if p.suffix.lower() not in known:
        raise FacemorphError(f"{what} {p}: unsupported output format {p.suffix or '(none)'!r}; use one of "
                             f"{', '.join(known)}")
    check_parents(p, f"{what} {p}")
    check_writable(p)


def check_parents(p: Path, what: str) -> None:
    """No file where a folder above ``p`` should be."""
    for parent in p.parents:
        if parent.exists():
            if not parent.is_dir():
                raise FacemorphError(f"{what}: {parent} is a file, not a folder")
            break
