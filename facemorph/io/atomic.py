"""Atomic file writes: a temporary file beside the target, then ``os.replace``, so a reader (or a resumed run)
never sees a half-written file. A write that fails (disk full, ``ulimit -f``, a folder in the way, no
permission) leaves no temporary file and raises :class:`~facemorph.errors.WriteError` naming the target."""

from __future__ import annotations

import math
import os
import secrets
from collections.abc import Callable
from pathlib import Path

from ..errors import FacemorphError, WriteError

__all__ = ["atomic_write", "atomic_write_text", "append_line", "json_safe", "check_writable"]


def _reason(exc: BaseException) -> str:
    if isinstance(exc, OSError):
        return exc.strerror or type(exc).__name__
    return " ".join(str(exc).split()) or type(exc).__name__


def _is_write_failure(exc: BaseException) -> bool:
    """An error of the file system rather than of the data: OSError, or a writer's own report of one (torch's
    ``PytorchStreamWriter failed writing file``, numpy's and VTK's short writes)."""
    if isinstance(exc, FacemorphError):
        return False
    if isinstance(exc, OSError):
        return True
    text = str(exc).lower()
    return isinstance(exc, RuntimeError) and ("write" in text or "writing" in text)


def check_writable(path: str | os.PathLike) -> Path:
    """Raise :class:`WriteError` when ``path`` cannot be a file: it is a folder, or a folder above it is a file."""
    path = Path(path)
    if path.is_dir():
        raise WriteError(path, "it is a directory")
    for parent in path.parents:
        if parent.exists():
            if not parent.is_dir():
                raise WriteError(path, f"{parent} is a file, not a folder")
            break
    return path


def atomic_write(path: str | os.PathLike, write: Callable[[str], object]) -> Path:
    """Call ``write(tmp)`` on a temporary path beside ``path`` (same suffix, for writers that dispatch on it),
    then move it into place. On any error the temporary file is removed and the target left untouched; a
    failure of the file system is a :class:`WriteError` naming ``path``."""
    path = check_writable(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        # os.open with mode 0o666 (not mkstemp's 0o600) so the file gets the umask's usual permissions.
        tmp = str(path.parent / f".{path.stem}.{os.getpid()}.{secrets.token_hex(4)}.tmp{path.suffix}")
        os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
    except OSError as exc:
        raise WriteError(path, _reason(exc)) from None
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException as exc:
        if os.path.exists(tmp):
            os.unlink(tmp)
        if _is_write_failure(exc):
            raise WriteError(path, _reason(exc)) from exc
        raise
    return path


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """Write ``text`` (UTF-8, ``\\n`` line ends) atomically."""

    def write(tmp: str) -> None:
        with open(tmp, "w", encoding="utf-8", newline="\n") as fh:
            fh.write(text)

    return atomic_write(path, write)


def append_line(path: str | os.PathLike, line: str, sync: bool = False) -> None:
    """Append one line to a log-like file; on failure the file is cut back to its old length (no partial line)
    and :class:`WriteError` names it."""
    path = Path(path)
    data = (line if line.endswith("\n") else line + "\n").encode("utf-8")
    try:
        fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o666)
    except OSError as exc:
        raise WriteError(path, _reason(exc)) from None
    try:
        start = os.fstat(fd).st_size
        try:
            view = memoryview(data)
            while view:
                view = view[os.write(fd, view):]
            if sync:
                os.fsync(fd)
        except OSError as exc:
            try:
                os.ftruncate(fd, start)
            except OSError:
                pass
            raise WriteError(path, _reason(exc)) from None
    finally:
        os.close(fd)


def json_safe(x):
    """A copy of ``x`` that strict JSON can hold: NaN/±inf become null, numpy scalars Python numbers."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [json_safe(v) for v in x]
    item = getattr(x, "item", None)  # numpy / torch scalars
    if callable(item) and getattr(x, "ndim", None) == 0:
        return json_safe(item())
    return x
