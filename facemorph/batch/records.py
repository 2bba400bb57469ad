"""What the batch's modules write into their records and messages: timestamps, one-line texts, errors."""

from __future__ import annotations

import time
import traceback


def now() -> str:
    """The local time as the batch records it (ISO 8601 with the UTC offset)."""
    return time.strftime("%Y-%m-%dT%H:%M:%S%z")


def one_line(text: str, limit: int = 300) -> str:
    """``text`` on one line (white space folded), cut to ``limit`` characters with ``...``."""
    s = " ".join(str(text).split())
    return s if len(s) <= limit else s[: limit - 3] + "..."


def error_record(exc: BaseException, tb: str | None = None) -> dict:
    """An exception as ``batch.json`` and ``ERROR.json`` hold it: type, class, message, traceback."""
    t = type(exc)
    return {
        "type": t.__name__,
        "class": f"{t.__module__}.{t.__qualname__}",
        "message": str(exc) or t.__name__,
        "traceback": tb if tb is not None else "".join(traceback.format_exception(t, exc, exc.__traceback__)),
    }
