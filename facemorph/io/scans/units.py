"""Units of a scan file: declared (``"mm"``, ``"m"``, ``"cm"``, ``"um"``) or inferred from its size.

A face scan's bounding-box diagonal is some 100–500 mm, so a diagonal below :data:`METRE_BELOW` is read as
metres and one above :data:`MICROMETRE_ABOVE` as micrometres, scaled to mm with a :class:`UnitsWarning` (and
a log line) that says so.
"""

from __future__ import annotations

import logging
import warnings

import numpy as np

from ...errors import FacemorphError, UnitsWarning  # UnitsWarning re-exported

log = logging.getLogger(__package__)  # one logger for the scans package, "facemorph.io.scans"

#: Scale from a unit to millimetres.
UNIT_SCALES = {"mm": 1.0, "m": 1000.0, "cm": 10.0, "um": 1e-3}
#: A bounding-box diagonal below this (in the file's numbers) is taken as metres when units are inferred.
METRE_BELOW = 5.0
#: A bounding-box diagonal above this is taken as micrometres (a 5 m face scan is not plausible in mm).
MICROMETRE_ABOVE = 5000.0


def infer_units(points: np.ndarray) -> str:
    """``"m"``, ``"um"`` or ``"mm"`` from the bounding-box diagonal of ``points`` (see module notes)."""
    diag = float(np.linalg.norm(np.ptp(points, axis=0))) if len(points) else 0.0
    if 0 < diag < METRE_BELOW:
        return "m"
    if diag > MICROMETRE_ABOVE:
        return "um"
    return "mm"


def resolve_units(points: np.ndarray, units: str | None, what: str) -> tuple[str, float]:
    """The units of ``points`` (declared, or inferred with a :class:`UnitsWarning`) and the scale to mm."""
    if units in (None, "auto"):
        u = infer_units(points)
        if u != "mm":
            diag = float(np.linalg.norm(np.ptp(points, axis=0)))
            msg = (
                f"{what}: no units given and the bounding-box diagonal is {diag:.4g}, which looks like "
                f"{'metres' if u == 'm' else 'micrometres'}; scaled by {UNIT_SCALES[u]:g} to millimetres "
                f"(pass units='mm' to keep the numbers as they are)"
            )
            warnings.warn(msg, UnitsWarning, stacklevel=3)
            log.info("%s", msg)
        return u, UNIT_SCALES[u]
    if units not in UNIT_SCALES:
        raise FacemorphError(f"{what}: unknown units {units!r}; use one of {sorted(UNIT_SCALES)} or 'auto'")
    return units, UNIT_SCALES[units]
