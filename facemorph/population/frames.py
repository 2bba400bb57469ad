"""The face frame of a subject's landmarks and the deformations written in it (docs/population.md)."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np

from ..errors import FacemorphError

#: Deformations whose Jacobian determinant is 1 everywhere.
VOLUME_PRESERVING = ("sag", "bulge", "stretch", "rigid")


def face_frame(landmarks: Mapping[str, object]) -> dict:
    """The face frame of named landmarks (canonical names, aliases or iBUG-68 ``lmNN``; see docs/population.md):
    ``{"origin": (3,), "axes": (3, 3)}`` with rows u (subject's left), v (up), w (forward), right-handed.

    Raises:
        FacemorphError: a landmark among pronasale, nasion, menton, exocanthion_left/right is missing.
    """
    from ..template import canonical_landmarks

    c = canonical_landmarks(landmarks)
    need = ("pronasale", "nasion", "menton", "exocanthion_left", "exocanthion_right")
    missing = [n for n in need if n not in c]
    if missing:
        raise FacemorphError(f"a face frame needs the landmarks {', '.join(missing)}")
    left = c["exocanthion_left"] - c["exocanthion_right"]
    left /= np.linalg.norm(left)
    up = c["nasion"] - c["menton"]
    up = up - (up @ left) * left
    up /= np.linalg.norm(up)
    fwd = np.cross(left, up)
    return {"origin": np.asarray(c["pronasale"], dtype=np.float64), "axes": np.stack([left, up, fwd])}


def _rotation(deg: Sequence[float]) -> np.ndarray:
    a, b, c = np.radians(np.asarray(deg, dtype=np.float64))
    rx = np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])
    ry = np.array([[math.cos(b), 0, math.sin(b)], [0, 1, 0], [-math.sin(b), 0, math.cos(b)]])
    rz = np.array([[math.cos(c), -math.sin(c), 0], [math.sin(c), math.cos(c), 0], [0, 0, 1]])
    return rz @ ry @ rx


def _apply_local(q: np.ndarray, d: Mapping) -> np.ndarray:
    """One deformation on frame coordinates ``q`` ``(N, 3)`` (u, v, w)."""
    kind = d["kind"]
    u, v, w = q[:, 0], q[:, 1], q[:, 2]
    if kind == "sag":
        f = -d["amplitude"] * np.exp(-(u**2) / (2 * d["width"] ** 2)) * 0.5 * (1 + np.tanh((w - d["w0"]) / d["t"]))
        return np.stack([u, v + f, w], 1)
    if kind == "bulge":
        f = d["amplitude"] * np.exp(-((u - d["u_c"]) ** 2 + (v - d["v_c"]) ** 2) / (2 * d["sigma"] ** 2))
        return np.stack([u, v, w + f], 1)
    if kind in ("stretch", "scale"):
        return q * np.asarray(d["factors"], dtype=np.float64)
    if kind == "rigid":
        return q @ _rotation(d["rotation_deg"]).T + np.asarray(d["translation"], dtype=np.float64)
    if kind == "identity":
        return q.copy()
    raise FacemorphError(f"unknown deformation {kind!r}; expected one of sag, bulge, stretch, scale, rigid")


def deform(points, frame: Mapping, deformations: Sequence[Mapping]) -> np.ndarray:
    """Apply ``deformations`` (dicts with ``kind`` and parameters, as in ``subjects.json``) in order to
    ``points`` ``(N, 3)`` (mm), each written in the face ``frame`` (:func:`face_frame`)."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if not deformations:  # exactly the points, not a round trip through the frame
        return p.copy()
    o = np.asarray(frame["origin"], dtype=np.float64)
    A = np.asarray(frame["axes"], dtype=np.float64)
    q = (p - o) @ A.T
    for d in deformations:
        q = _apply_local(q, d)
    return o + q @ A


def deformation_determinant(d: Mapping) -> float:
    """det ∇φ of one deformation (constant for every kind: 1 for the shears, stretches and rigid motions)."""
    if d["kind"] == "scale":
        return float(np.prod(d["factors"]))
    if d["kind"] == "stretch":
        return float(np.prod(d["factors"]))  # 1 to rounding by construction
    return 1.0

