"""The chart's centre and face frame (forward, left, up), from landmarks, given directions or the surface."""

from __future__ import annotations

import math

import numpy as np

from .errors import TemplateError
from .surface import DEG, Surface

__all__ = ["choose_frame", "nose_azimuth", "point_angles"]


def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64).reshape(3)
    n = np.linalg.norm(v)
    if not np.isfinite(n) or n < 1e-12:
        raise TemplateError(f"a direction must be a non-zero finite vector, got {v.tolist()}")
    return v / n


def _frame_from(f: np.ndarray, l_or_u: np.ndarray, given: str) -> np.ndarray:
    """Rows (forward, left, up), right-handed, from forward and a left (given="left") or up vector."""
    f = _unit(f)
    if given == "left":
        l = l_or_u - f * (l_or_u @ f)
        l = _unit(l)
        u = np.cross(f, l)
    else:
        u = l_or_u - f * (l_or_u @ f)
        u = _unit(u)
        l = np.cross(u, f)
    return np.stack([f, l, u])


_PAIRS = (  # (left, right, ear pair?, breadth factor: head breadth / distance of the pair)
    ("lpa", "rpa", True, 1.0),
    ("jaw_left", "jaw_right", False, 1.15),
    ("exocanthion_left", "exocanthion_right", False, 1.75),
    ("endocanthion_left", "endocanthion_right", False, 5.0),
    ("cheilion_left", "cheilion_right", False, 3.2),
)


def choose_frame(surf: Surface, lms: dict[str, np.ndarray], forward, up) -> tuple[np.ndarray, np.ndarray, str]:
    """Chart centre and frame rows (f, l, u), and where they came from."""
    V = surf.V
    front_lm = next((lms[k] for k in ("nasion", "pronasale", "subnasale", "stomion") if k in lms), None)
    pair = next(((lms[a], lms[b], ear, fac) for a, b, ear, fac in _PAIRS if a in lms and b in lms), None)
    if pair is not None and front_lm is not None:
        L, R, ear, fac = pair
        mid = (L + R) / 2
        f = front_lm - mid
        lv = L - R
        if np.linalg.norm(lv) < 1e-6:
            raise TemplateError("the left and right landmarks coincide")
        f = f - lv * (f @ lv) / (lv @ lv)
        if np.linalg.norm(f) < 10.0 and forward is None:
            f = _surface_forward(surf)
            f = f - lv * (f @ lv) / (lv @ lv)
        elif forward is not None:
            f = _unit(forward)
        frame = _frame_from(f, lv, "left")
        _check_handedness(lms, frame)
        if ear:
            return mid, frame, "landmarks"
        breadth = np.linalg.norm(lv) * fac
        front = V[np.argmax(V @ frame[0])]
        return front - 0.8 * breadth * frame[0], frame, "landmarks"
    if forward is not None:
        f = _unit(forward)
        if up is not None:
            frame = _frame_from(f, _unit(up), "up")
        else:
            frame = _frame_from(f, _geometric_up(V, f), "up")
        how = "given"
    else:
        f = _surface_forward(surf)
        frame = _frame_from(f, _unit(up) if up is not None else _geometric_up(V, f), "up")
        how = "geometry"
    if surf.closed:
        return surf.centroid, frame, how
    breadth = float(np.ptp(V @ frame[1]))
    front = V[np.argmax(V @ frame[0])]
    return front - 0.8 * breadth * frame[0], frame, how


def _check_handedness(lms: dict[str, np.ndarray], frame: np.ndarray) -> None:
    """Mouth and nose tip must lie below the nasion: otherwise left and right were swapped (a mirror)."""
    if "nasion" not in lms:
        return
    for k in ("stomion", "menton", "subnasale"):
        if k in lms and (lms[k] - lms["nasion"]) @ frame[2] > 0:
            raise TemplateError(
                f"landmark {k!r} lies above the nasion in the frame the left/right landmarks give: left and "
                "right look swapped (the subject's left is e.g. 'lpa', 'cheilion_left', iBUG lm16/lm54)"
            )


def _surface_forward(surf: Surface) -> np.ndarray:
    """The direction a face surface looks: away from its centre of curvature (open surfaces), towards its
    most protruding point, the nose, relative to the neighbourhood within 35 mm (closed surfaces)."""
    if not surf.closed:
        c, r = surf.sphere_centre, surf.sphere_radius
        if math.isfinite(r) and r < 1e4:
            return _unit(surf.centroid - c)
        return _unit((surf.normals * surf.area[:, None]).sum(0))
    from scipy.spatial import cKDTree

    V = surf.V
    c = surf.centroid
    rad = np.linalg.norm(V - c, axis=1)
    tree = cKDTree(V)
    nb = tree.query_ball_point(V, r=35.0)
    mean = np.array([rad[i].mean() for i in nb])
    prot = rad - mean
    return _unit(V[int(np.argmax(prot))] - c)


def _geometric_up(V: np.ndarray, f: np.ndarray) -> np.ndarray:
    """The principal axis of largest extent across ``f``, signed along its largest world component."""
    P = V - V.mean(0)
    P = P - np.outer(P @ f, f)
    _, vec = np.linalg.eigh(P.T @ P)
    u = vec[:, -1]
    return u * (1.0 if u[np.argmax(np.abs(u))] > 0 else -1.0)


def point_angles(centre, frame, p):
    P = (np.asarray(p, dtype=np.float64).reshape(-1, 3) - centre) @ frame.T
    return np.arctan2(P[:, 1], P[:, 0]), np.arctan2(P[:, 2], np.hypot(P[:, 0], P[:, 1])), np.linalg.norm(P, axis=1)


def nose_azimuth(th: np.ndarray, e: np.ndarray, r: np.ndarray, valid: np.ndarray) -> float:
    """Azimuth of the strongest local protrusion of the ray-cast radius (the nose), 0 when there is none."""
    from scipy.ndimage import gaussian_filter

    m = valid.astype(float)
    rr = np.where(valid, r, 0.0)
    sig = 8.0  # grid steps (degrees)
    sm = gaussian_filter(rr, sig) / np.maximum(gaussian_filter(m, sig), 1e-9)
    prot = np.where(valid & (gaussian_filter(m, sig) > 0.95), r - sm, -np.inf)
    prot[np.abs(th) > 45 * DEG, :] = -np.inf
    if not np.isfinite(prot).any() or prot.max() < 2.0:
        return 0.0
    i, _ = np.unravel_index(int(np.argmax(prot)), prot.shape)
    return float(th[i])
