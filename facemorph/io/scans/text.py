"""Text helpers shared by the text-format scan readers: the file's text, its data lines, rows of numbers."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ...errors import FileFormatError


def _text(p: Path) -> str:
    try:
        return p.read_text(encoding="utf-8", errors="replace")
    except UnicodeDecodeError as exc:  # pragma: no cover - errors='replace' never raises
        raise FileFormatError(p, None, f"not a text file: {exc}") from exc


def _float_rows(p: Path, lines: list[tuple[int, str]], what: str) -> np.ndarray:
    """Parse rows of numbers (all with the same count) or fail naming the first bad line."""
    if not lines:
        return np.zeros((0, 3))
    try:
        rows = [ln.split() for _, ln in lines]
        ncol = len(rows[0])
        if any(len(r) != ncol for r in rows):
            raise ValueError
        return np.array(rows, dtype=np.float64)
    except ValueError:
        ncol = len(lines[0][1].split())
        for no, ln in lines:
            toks = ln.split()
            if len(toks) != ncol:
                raise FileFormatError(p, no, f"{what}: expected {ncol} numbers, got {len(toks)}") from None
            try:
                [float(t) for t in toks]
            except ValueError:
                raise FileFormatError(p, no, f"{what}: not a number in {ln.strip()!r}") from None
        raise  # pragma: no cover


def _data_lines(text: str, comment: str = "#") -> list[tuple[int, str]]:
    out = []
    for no, ln in enumerate(text.splitlines(), 1):
        s = ln.split(comment, 1)[0].strip()
        if s:
            out.append((no, s))
    return out
