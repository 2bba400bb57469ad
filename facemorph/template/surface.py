"""The surface a face model is built on: checks, outward normals, and rays cast from the chart centre."""

from __future__ import annotations

import math

import numpy as np

from ..errors import check_shape
from .errors import TemplateError

__all__ = ["DEG", "Surface", "cast_rays", "check_surface", "directions"]

DEG = math.pi / 180.0


# ============================================================================================ surface checks
def check_surface(vertices, triangles) -> tuple[np.ndarray, np.ndarray]:
    """Validated ``(V, 3)`` float64 vertices and ``(T, 3)`` int64 triangles (degenerate ones dropped)."""
    try:
        V = np.asarray(vertices, dtype=np.float64)
        F = np.asarray(triangles)
    except (TypeError, ValueError) as exc:
        raise TemplateError(f"surface vertices and triangles must be numeric arrays: {exc}") from None
    check_shape("surface vertices", V, ("V", 3), error=TemplateError, nonempty=True, suffix=": the surface is empty")
    check_shape("surface triangles", F, ("T", 3), error=TemplateError, nonempty=True, suffix=": the surface is empty")
    if not np.issubdtype(F.dtype, np.integer) and (not np.all(np.isfinite(F)) or not np.all(F == np.round(F))):
        raise TemplateError("surface triangles must hold integer vertex indices")
    F = F.astype(np.int64)
    if F.min() < 0 or F.max() >= len(V):
        raise TemplateError(f"surface triangles refer to vertices outside [0, {len(V)})")
    bad = ~np.isfinite(V).all(1)
    if bad.any():
        idx = np.nonzero(bad)[0]
        raise TemplateError(f"{len(idx)} of {len(V)} surface vertices are NaN or infinite (first indices {idx[:10].tolist()})")
    n = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    area = np.linalg.norm(n, axis=1)
    keep = area > 1e-12 * max(1.0, float(np.ptp(V, axis=0).max()) ** 2)
    if not keep.any():
        raise TemplateError("every surface triangle is degenerate (zero area)")
    return V, F[keep]


def _closed_consistent(F: np.ndarray) -> bool:
    """Whether every edge is used by exactly two triangles, in opposite directions (a closed, oriented mesh)."""
    e = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    key = e[:, 0] * (F.max() + 1) + e[:, 1]
    if len(np.unique(key)) != len(key):
        return False
    rev = e[:, 1] * (F.max() + 1) + e[:, 0]
    return bool(np.isin(rev, key).all())


def _sphere_fit(P: np.ndarray) -> tuple[np.ndarray, float]:
    """Least-squares sphere through points: centre and radius (radius inf when the points are planar)."""
    A = np.concatenate([2 * P, np.ones((len(P), 1))], 1)
    b = (P**2).sum(1)
    sol, *_ = np.linalg.lstsq(A, b, rcond=None)
    c = sol[:3]
    r2 = sol[3] + c @ c
    return c, (math.sqrt(r2) if r2 > 0 else math.inf)


class Surface:
    """A triangle surface with outward unit normals.

    Closed, consistently oriented surfaces take their normals from the winding (flipped if the enclosed
    volume is negative); others per triangle, pointing away from the surface's best-fit sphere centre (a
    skin patch is convex outward), so that triangle soups with random winding work too.
    """

    def __init__(self, V: np.ndarray, F: np.ndarray):
        self.V, self.F = V, F
        p0, p1, p2 = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
        n = np.cross(p1 - p0, p2 - p0)
        self.area = 0.5 * np.linalg.norm(n, axis=1)
        n = n / (2 * self.area[:, None])
        self.tri_centroid = (p0 + p1 + p2) / 3
        self.centroid = (self.tri_centroid * self.area[:, None]).sum(0) / self.area.sum()
        self.closed = _closed_consistent(F)
        self.sphere_centre, self.sphere_radius = _sphere_fit(V)
        if self.closed:
            vol = np.einsum("ij,ij->i", p0, np.cross(p1, p2)).sum() / 6
            self.normals = n if vol > 0 else -n
        else:
            c = self.sphere_centre if math.isfinite(self.sphere_radius) and self.sphere_radius < 1e4 else None
            if c is None:
                # (Nearly) planar: keep the winding, made consistent with the mean normal.
                sign = np.sign(n @ (n * self.area[:, None]).sum(0))
            else:
                sign = np.sign(np.einsum("ij,ij->i", n, self.tri_centroid - c))
            self.normals = n * np.where(sign == 0, 1.0, sign)[:, None]


# ============================================================================================ ray casting
def directions(theta: np.ndarray, elev: np.ndarray, frame: np.ndarray) -> np.ndarray:
    """Unit directions ``(..., 3)`` for azimuth/elevation arrays (frame rows f, l, u)."""
    ce = np.cos(elev)
    local = np.stack([ce * np.cos(theta), ce * np.sin(theta), np.sin(elev)], -1)
    return local @ frame


def _intersect(V: np.ndarray, F: np.ndarray, tri: np.ndarray, centre: np.ndarray, d: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray]:
    """Möller–Trumbore for rays from ``centre`` along ``d`` ``(K, 3)`` against triangles ``tri`` ``(K,)``: whether
    each ray hits its triangle in front of the centre, and the distance along the ray."""
    p0 = V[F[tri, 0]]
    e1 = V[F[tri, 1]] - p0
    e2 = V[F[tri, 2]] - p0
    pv = np.cross(d, e2)
    det = np.einsum("ij,ij->i", e1, pv)
    good = np.abs(det) > 1e-14 * np.einsum("ij,ij->i", e1, e1)
    inv = np.where(good, 1.0 / np.where(good, det, 1.0), 0.0)
    tv = centre - p0
    uu = np.einsum("ij,ij->i", tv, pv) * inv
    qv = np.cross(tv, e1)
    vv = np.einsum("ij,ij->i", d, qv) * inv
    t = np.einsum("ij,ij->i", e2, qv) * inv
    eps = 1e-9
    return good & (uu >= -eps) & (vv >= -eps) & (uu + vv <= 1 + eps) & (t > 0), t


def _keep_outermost(ray: np.ndarray, th: np.ndarray, trh: np.ndarray, best_t: np.ndarray, best_tri: np.ndarray
                    ) -> None:
    """Record in ``best_t``/``best_tri`` (per ray, in place) the farthest of the hits (ray index, distance,
    triangle) where it lies beyond the farthest so far."""
    if len(ray):
        order = np.lexsort((th, ray))
        ray, th, trh = ray[order], th[order], trh[order]
        last = np.r_[ray[1:] != ray[:-1], True]
        ray, th, trh = ray[last], th[last], trh[last]
        better = th > best_t[ray]
        best_t[ray[better]] = th[better]
        best_tri[ray[better]] = trh[better]


def cast_rays(surf: Surface, centre: np.ndarray, frame: np.ndarray, theta: np.ndarray, elev: np.ndarray,
              min_cos: float = 0.1, chunk: int = 1 << 20) -> tuple[np.ndarray, np.ndarray]:
    """Cast rays from ``centre`` along d(θ_i, e_j) for uniform grids ``theta`` (M1,), ``elev`` (M2,).

    Returns the distance to the outermost hit ``(M1, M2)`` and the cosine between the ray and the outward
    normal there; rays with no hit, or whose outermost hit does not face them (cosine below ``min_cos``:
    the back of an open surface, a grazing hit), get NaN distance.

    Candidate (ray, triangle) pairs come from each triangle's padded bounding box in (θ, e); the exact test
    is Möller–Trumbore, vectorised over the pairs.
    """
    V, F = surf.V, surf.F
    M1, M2 = len(theta), len(elev)
    dth = (theta[-1] - theta[0]) / max(M1 - 1, 1)
    de = (elev[-1] - elev[0]) / max(M2 - 1, 1)
    P = (V - centre) @ frame.T
    th_v = np.arctan2(P[:, 1], P[:, 0])
    e_v = np.arctan2(P[:, 2], np.hypot(P[:, 0], P[:, 1]))
    tt, te = th_v[F], e_v[F]
    lo_t, hi_t, lo_e, hi_e = tt.min(1), tt.max(1), te.min(1), te.max(1)
    span = (hi_t - lo_t) + (hi_e - lo_e)
    ok = (hi_t - lo_t) < math.pi / 2  # straddles the seam behind the head or a pole: never in a face chart
    # Great-circle edges bow away from straight lines in (θ, e): pad the boxes.
    pad = 0.25 * span + 1e-9
    i0 = np.ceil((lo_t - pad - theta[0]) / dth).astype(np.int64).clip(0, M1)
    i1 = np.floor((hi_t + pad - theta[0]) / dth).astype(np.int64).clip(-1, M1 - 1)
    j0 = np.ceil((lo_e - pad - elev[0]) / de).astype(np.int64).clip(0, M2)
    j1 = np.floor((hi_e + pad - elev[0]) / de).astype(np.int64).clip(-1, M2 - 1)
    ni, nj = (i1 - i0 + 1).clip(0), (j1 - j0 + 1).clip(0)
    cnt = np.where(ok, ni * nj, 0)
    best_t = np.full(M1 * M2, -np.inf)
    best_tri = np.full(M1 * M2, -1, dtype=np.int64)
    tris = np.nonzero(cnt)[0]
    if len(tris):
        csum = np.cumsum(cnt[tris])
        start = 0
        while start < len(tris):
            # A block of triangles with at most ~chunk candidate pairs.
            base = csum[start - 1] if start else 0
            stop = int(np.searchsorted(csum, base + chunk, side="right"))
            stop = max(stop, start + 1)
            blk = tris[start:stop]
            c = cnt[blk]
            tri = np.repeat(blk, c)
            local = np.arange(c.sum()) - np.repeat(np.cumsum(c) - c, c)
            ii = i0[tri] + local // nj[tri]
            jj = j0[tri] + local % nj[tri]
            hit, t = _intersect(V, F, tri, centre, directions(theta[ii], elev[jj], frame))
            _keep_outermost((ii * M2 + jj)[hit], t[hit], tri[hit], best_t, best_tri)
            start = stop
    r = np.full(M1 * M2, np.nan)
    cos = np.full(M1 * M2, np.nan)
    found = best_tri >= 0
    if found.any():
        ia, ja = np.divmod(np.nonzero(found)[0], M2)
        d = directions(theta[ia], elev[ja], frame)
        cos[found] = np.einsum("ij,ij->i", d, surf.normals[best_tri[found]])
        r[found] = best_t[found]
    r[~(cos >= min_cos)] = np.nan
    return r.reshape(M1, M2), cos.reshape(M1, M2)
