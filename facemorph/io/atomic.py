"""Atomic file writes: a temporary file beside the target, then ``os.replace``, so a reader (or a resumed run)
never sees a half-written file."""

from __future__ import annotations

import math
import os
import secrets
from pathlib import Path
from typing import Callable

__all__ = ["atomic_write", "atomic_write_text", "json_safe"]


def atomic_write(path: str | os.PathLike, write: Callable[[str], None]) -> Path:
    """Call ``write(tmp)`` on a temporary path beside ``path`` (same suffix, for writers that dispatch on it),
    then move it into place. On any error the temporary file is removed and the target left untouched."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # os.open with mode 0o666 (not mkstemp's 0o600) so the file gets the umask's usual permissions.
    tmp = str(path.parent / f".{path.stem}.{os.getpid()}.{secrets.token_hex(4)}.tmp{path.suffix}")
    os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """Write ``text`` (UTF-8, ``\\n`` line ends) atomically."""

    def write(tmp: str) -> None:
        with open(tmp, "w", encoding="utf-8", newline="\n") as fh:
            fh.write(text)

    return atomic_write(path, write)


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
