"""A face model's landmarks by canonical name (the vocabulary itself is :mod:`facemorph.template.landmark_names`)."""

from __future__ import annotations

import logging
from collections.abc import Mapping

import numpy as np

from .errors import TemplateError
from .landmark_names import canonical_name

__all__ = ["canonical_landmarks"]

log = logging.getLogger(__package__)  # one logger for the package, named as the module was


def canonical_landmarks(landmarks: Mapping[str, object] | None) -> dict[str, np.ndarray]:
    """Landmarks renamed to canonical names (aliases and iBUG-68 index names mapped; others kept as given).

    Non-finite points (menpo's missing landmarks) are dropped with a log line.

    Raises:
        TemplateError: a point that is not three numbers, or two names mapping to the same canonical name.
    """
    out: dict[str, np.ndarray] = {}
    for name, p in (landmarks or {}).items():
        try:
            q = np.asarray(p, dtype=np.float64).reshape(3)
        except (TypeError, ValueError):
            raise TemplateError(f"landmark {name!r} is not a point (x, y, z): {p!r}") from None
        canon = canonical_name(name)
        if not np.isfinite(q).all():
            log.info("landmark %r is not finite; left out", name)
            continue
        if canon in out:
            raise TemplateError(f"two landmarks name {canon!r} (one of them {name!r})")
        out[canon] = q
    return out
