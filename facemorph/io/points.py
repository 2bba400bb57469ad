"""Point data for fitting and embedding: ``.npy``, ``.csv`` (x,y,z[,nx,ny,nz], header optional) and the scan
formats of :mod:`facemorph.io.scans` (``.ply``, ``.xyz``, ``.obj``, ...)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..errors import FileFormatError
from .atomic import atomic_write

__all__ = ["read_points", "write_points"]


def read_points(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray | None]:
    """Points ``(N, 3)`` (float64, mm) and normals ``(N, 3)`` or None. Raises FileFormatError on bad files."""
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(2, "No such file or directory", str(p))
    suffix = p.suffix.lower()
    if suffix == ".npy":
        try:
            a = np.load(p, allow_pickle=False)
        except (ValueError, EOFError) as exc:  # EOFError: an empty or cut file
            size = p.stat().st_size
            what = "an empty file (0 bytes)" if size == 0 else f"not a numeric .npy array ({exc})"
            raise FileFormatError(p, None, f"{what}") from None
        if not isinstance(a, np.ndarray) or a.dtype.kind not in "biuf":
            raise FileFormatError(p, None, f"not a numeric .npy array (dtype {getattr(a, 'dtype', type(a).__name__)}); "
                                           "expected (N, 3) floats")
        if a.ndim != 2 or a.shape[1] not in (3, 6):
            raise FileFormatError(p, None, f"expected an (N, 3) or (N, 6) array, got shape {a.shape}")
        pts, nrm = a[:, :3].astype(np.float64), (a[:, 3:].astype(np.float64) if a.shape[1] == 6 else None)
    elif suffix == ".csv":
        rows: list[list[float]] = []
        normals: list[list[float]] = []
        ncol = None
        for i, line in enumerate(p.read_text(encoding="utf-8", errors="replace").splitlines(), 1):
            s = line.strip()
            if not s or s.startswith("#"):
                continue
            parts = [c.strip() for c in s.split(",")]
            try:
                vals = [float(c) for c in parts]
            except ValueError:
                if not rows and ncol is None:  # a header line
                    continue
                raise FileFormatError(p, i, f"expected numbers, got {s!r}") from None
            if len(vals) not in (3, 6) or (ncol is not None and len(vals) != ncol):
                raise FileFormatError(p, i, f"expected 3 (x,y,z) or 6 (x,y,z,nx,ny,nz) values, got {len(vals)}")
            ncol = len(vals)
            rows.append(vals[:3])
            normals.append(vals[3:])
        pts = np.asarray(rows, dtype=np.float64).reshape(-1, 3)
        nrm = np.asarray(normals, dtype=np.float64) if ncol == 6 else None
    else:
        from .scans import read_scan

        scan = read_scan(p, units="mm")
        pts, nrm = np.asarray(scan.points, dtype=np.float64), (None if scan.normals is None else np.asarray(scan.normals))
    if len(pts) == 0:
        raise FileFormatError(p, None, "no points")
    bad = ~np.isfinite(pts).all(1)
    if bad.any():
        raise FileFormatError(p, None, f"{int(bad.sum())} point(s) are not finite (NaN/inf), first rows {np.nonzero(bad)[0][:10].tolist()}")
    return pts, nrm


def write_points(points: np.ndarray, path: str | os.PathLike) -> Path:
    """Write ``(N, 3)`` points as ``.npy`` or ``.csv`` (x,y,z header), atomically."""
    p = Path(path)
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if p.suffix.lower() == ".npy":
        return atomic_write(p, lambda tmp: np.save(tmp, pts))
    if p.suffix.lower() == ".csv":
        return atomic_write(p, lambda tmp: np.savetxt(tmp, pts, delimiter=",", header="x,y,z", comments="", fmt="%.17g"))
    raise FileFormatError(p, None, "point output must be .npy or .csv")
