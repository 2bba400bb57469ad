"""Landmarks read off the face's midline profile (the ray-cast radius along the chart's midline azimuth)."""

from __future__ import annotations

import math

import numpy as np

from .surface import DEG, directions

__all__ = ["profile_keypoints", "profile_notches"]


def profile_keypoints(chart_theta: float, th_grid: np.ndarray, e_grid: np.ndarray, r: np.ndarray,
                      frame: np.ndarray, lms_angles: dict[str, tuple[float, float]]) -> dict[str, float]:
    """Elevations of nasion, pronasale and menton on the midline (given ones kept, the rest estimated)."""
    i = int(np.argmin(np.abs(th_grid - chart_theta)))
    prof = r[i]
    valid = np.isfinite(prof)
    out: dict[str, float] = {}
    for k in ("nasion", "pronasale", "menton"):
        if k in lms_angles:
            out[k] = lms_angles[k][1]
    if not valid.any():
        return out
    e = e_grid
    # Pronasale: the largest protrusion of the midline over its ±12° running mean.
    if "pronasale" not in out:
        win = max(1, int(round(12 * DEG / (e[1] - e[0]))))  # noqa: RUF046 (NumPy 1 rounds a float64 to a float64)
        pr = np.where(valid, prof, np.nan)
        # Running mean over full windows only (a window cut by the profile's end would fake a protrusion).
        sm = np.full(len(e), np.nan)
        for j in range(win, len(e) - win):
            w = pr[j - win: j + win + 1]
            if np.isfinite(w).all():
                sm[j] = w.mean()
        prot = pr - sm
        prot[(e < -55 * DEG) | (e > 35 * DEG)] = np.nan  # the nose is near the chart's equator
        if "nasion" in out:
            prot[(e > out["nasion"]) | (e < out["nasion"] - 40 * DEG)] = np.nan
        if "menton" in out:
            prot[e < out["menton"]] = np.nan
        if np.isfinite(prot).any() and np.nanmax(prot) > 1.0:
            out["pronasale"] = float(e[int(np.nanargmax(prot))])
    if "pronasale" in out and "nasion" not in out:
        sel = valid & (e > out["pronasale"]) & (e < out["pronasale"] + 30 * DEG)
        if sel.any():
            js = np.nonzero(sel)[0]
            out["nasion"] = float(e[js[np.argmin(prof[js])]])
    if "menton" not in out and "pronasale" in out:
        # Menton: going down from the nose, where the skin turns to face more down than forward.
        j = int(np.argmin(np.abs(e - out["pronasale"])))
        d = directions(np.full(len(e), th_grid[i]), e, frame)
        # Outward normal from the profile: the radial derivative in e tilts it; n ∝ d − (dr/de / r) ∂d/∂e.
        dr = np.gradient(np.where(valid, prof, np.nan), e)
        de = directions(np.full(len(e), th_grid[i]), e + math.pi / 2, frame)
        n = d - (dr / np.where(valid, prof, np.nan))[:, None] * de
        down = -(n @ frame[2])
        fwd = n @ frame[0]
        f, u = _profile_xy(th_grid[i], e, prof, frame)
        lowest = None
        for jj in range(j, -1, -1):
            if not valid[jj]:
                break
            lowest = jj
            if e[jj] < out["pronasale"] - 15 * DEG and down[jj] > fwd[jj] and _turns_back(f, u, valid, jj):
                break
        if lowest is not None:
            out["menton"] = float(e[lowest])
    return out


def _profile_xy(theta: float, e: np.ndarray, prof: np.ndarray, frame: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The midline profile as a plane curve: forward and up coordinates (mm, from the chart centre) of the
    skin at elevations ``e`` (NaN where ``prof`` is)."""
    P = prof[:, None] * directions(np.full(len(e), theta), e, frame)
    return P @ frame[0], P @ frame[2]


def _turns_back(f: np.ndarray, u: np.ndarray, valid: np.ndarray, j: int, arc: float = 25.0) -> bool:
    """Whether the profile below index ``j`` (decreasing elevation) runs back under the chin: within ``arc`` mm
    of profile it goes at least 0.6·arc back and less than 0.6·arc down. The underside of a lip turns down
    again within a few millimetres (the chin's front below it), so it does not count."""
    s = 0.0
    for k in range(j - 1, -1, -1):
        if not (valid[k] and valid[k + 1]):
            return False
        s += math.hypot(f[k] - f[k + 1], u[k] - u[k + 1])
        if s >= arc:
            return f[j] - f[k] >= 0.6 * arc and u[j] - u[k] < 0.6 * arc
    return False


def profile_notches(theta: float, e: np.ndarray, r: np.ndarray, frame: np.ndarray, e_prn: float,
                    e_men: float) -> dict[str, float]:
    """Elevations of the subnasale and the stomion on a midline profile ``r`` (ray-cast radii at ``e``), from
    the pronasale ``e_prn`` and menton ``e_men`` elevations: the subnasale is the deepest point behind the
    chord from the pronasale to the upper lip (the profile's most forward point 15-35 % of the way down to
    the menton, in elevation), the stomion the deepest behind the chord from the upper lip to the lower lip
    (most forward 40-65 % down). A notch shallower than 0.5 mm (a smooth average surface) is not reported."""
    valid = np.isfinite(r)
    f, u = _profile_xy(theta, e, np.where(valid, r, np.nan), frame)
    H = e_prn - e_men
    out: dict[str, float] = {}

    def most_forward(lo: float, hi: float) -> int | None:
        sel = np.nonzero(valid & (e >= e_prn - hi * H) & (e <= e_prn - lo * H))[0]
        return int(sel[np.argmax(f[sel])]) if len(sel) else None

    def deepest(ja: int, jb: int) -> int | None:
        lo, hi = min(ja, jb), max(ja, jb)
        if hi - lo < 2 or not valid[lo: hi + 1].all():
            return None
        a, b = np.array([f[ja], u[ja]]), np.array([f[jb], u[jb]])
        t = (b - a) / max(np.linalg.norm(b - a), 1e-9)
        nrm = np.array([t[1], -t[0]])  # the chord's normal, made to point forward
        if nrm[0] < 0:
            nrm = -nrm
        idx = np.arange(lo + 1, hi)
        depth = (a - np.stack([f[idx], u[idx]], 1)) @ nrm
        k = int(np.argmax(depth))
        return int(idx[k]) if depth[k] > 0.5 else None

    j_prn = int(np.argmin(np.abs(e - e_prn)))
    j_ls, j_li = most_forward(0.15, 0.35), most_forward(0.40, 0.65)
    if j_ls is not None:
        j = deepest(j_prn, j_ls)
        if j is not None:
            out["subnasale"] = float(e[j])
        if j_li is not None:
            j = deepest(j_ls, j_li)
            if j is not None:
                out["stomion"] = float(e[j])
    return out
