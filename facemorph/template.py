"""A face model out of the box: a tricubic Hermite soft-tissue continuum built on any head or face surface,
with muscles of facial expression embedded in it.

:func:`build_face_model` takes a triangulated head or face surface in mm (closed or open) and returns a
:class:`FaceModel`: the host continuum (skin, subcutaneous tissue and SMAS as one body, ``DESIGN.md`` §1)
with face groups ``skin`` (ξ₃ = 1) and ``deep`` (ξ₃ = 0), muscles as their own small tricubic Hermite meshes
inside it, and landmarks as material points. :func:`fsaverage_face_model` builds it on the MRI-derived
average head of the ``mne`` wheel (``DESIGN.md`` §9).

**The chart.** A head centre c and a right-handed face frame (forward f, left l, up u = f × l; left is the
subject's left) give a direction d(θ, e) = cos e (cos θ f + sin θ l) + sin e u for azimuth θ and elevation e.
The host's grid coordinates s ∈ [0, 1]³ map affinely onto a face region θ ∈ [θ₀, θ₁], e ∈ [e₀, e₁] and a
depth s₃ (0 deep, 1 skin)::

    φ(s) = c + (R(s₁, s₂) − T(s₁, s₂) (1 − s₃)) d(θ(s₁), e(s₂)),

with R the skin radius, a bicubic Hermite field on the host's own (n₁, n₂) grid fitted by least squares
to the radii found by casting rays from c onto the surface (the outermost hit whose outward normal faces
the ray), and T a smooth soft-tissue depth (thinner over the forehead and the nasal dorsum, thicker over the
cheeks; the Hermite interpolant on the same grid of :meth:`FaceChart.depth_profile`). The host is
:func:`facemorph.builders.structured_mesh` of φ, so its nodal derivatives are φ's exact partial derivatives
(between nodes it interpolates φ: 0.1 mm RMS, under 1 mm at the nose on fsaverage). Because φ is radial,
det ∂φ/∂s = ρ² ∂ρ/∂s₃ θ′ e′ cos e with ρ = R − T(1 − s₃): positive wherever T > 0 and R > T, so the
continuum cannot fold (the builder checks the host's Jacobian on a dense sample too).

**The region.** From landmarks when given (nasion and a left/right pair such as the preauricular points
``lpa``/``rpa`` fix the frame; nasion, pronasale and menton the vertical extent), otherwise from the
surface: the forward direction of an open surface points away from its centre of curvature, that of a closed
one towards its most protruding point (the nose); the nose tip, nasion and menton are then read off the
midline profile of the ray-cast radius. The region runs from the menton to a forehead line 0.6 × the
nasion–menton angle above the nasion and ±70° in azimuth (less where ear landmarks are closer), shrunk to
the part of the chart where rays find forward-facing skin.

**Muscles.** Each muscle is ``structured_mesh`` of t ↦ x_host(s(t)), the host's own (piecewise tricubic)
point at grid coordinates s(t): a strap between two chart points (zygomaticus major, depressor labii
inferioris, buccinator, both sides) or an elliptic ring around the mouth (orbicularis oris, closed: its last
node layer is the first). s(t) stays inside (0, 1)³, so every muscle node is a host material point: the
muscles lie inside the continuum by construction; :func:`build_face_model` checks it with
:func:`facemorph.hostmesh.embed_many` (``outside="error"``). Attachment sites are the groups ``origin``
(ξ₁ = 0) and ``insertion`` (ξ₁ = 1) of the straps. Placement uses landmarks (eye corners, mouth corners,
stomion, menton) where given and facial proportions scaled by the nasion–menton distance otherwise.

Landmark names are canonical (``nasion``, ``pronasale``, ``subnasale``, ``stomion``, ``menton``,
``cheilion_left``/``_right``, ``exocanthion_left``/``_right``, ``endocanthion_left``/``_right``, ``lpa``,
``rpa``); common aliases and the iBUG-68 index names ``lm00`` .. ``lm67`` (:data:`IBUG68_NAMES`) are
accepted. Side is the subject's.

This module imports torch and numpy at the top; scipy (already a dependency) inside functions.

Example:
    >>> import trimesh  # doctest: +SKIP
    >>> s = trimesh.creation.icosphere(4, radius=90.0)  # doctest: +SKIP
    >>> model = build_face_model(s.vertices, s.faces, forward=(0, 1, 0), up=(0, 0, 1))  # doctest: +SKIP
    >>> model.host.check_inverted(); sorted(model.muscles)[:2]  # doctest: +SKIP
    ['buccinator_left', 'buccinator_right']
"""

from __future__ import annotations

import json
import logging
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Mapping, Sequence

import numpy as np
import torch
from torch import Tensor

from . import hermite
from .builders import structured_mesh
from .errors import FacemorphError
from .landmark_names import IBUG68_NAMES, LANDMARK_ALIASES, MODEL_LANDMARKS, canonical_name
from .mesh import HermiteMesh, Marker, MeshGroup

__all__ = [
    "build_face_model",
    "fsaverage_face_model",
    "FaceModel",
    "FaceChart",
    "StrapSpec",
    "RingSpec",
    "TemplateError",
    "canonical_landmarks",
    "LANDMARK_ALIASES",
    "IBUG68_NAMES",
    "MUSCLE_NAMES",
]

log = logging.getLogger(__name__)

_DEG = math.pi / 180.0

#: The muscles :func:`build_face_model` makes.
MUSCLE_NAMES = (
    "zygomaticus_major_left",
    "zygomaticus_major_right",
    "orbicularis_oris",
    "depressor_labii_inferioris_left",
    "depressor_labii_inferioris_right",
    "buccinator_left",
    "buccinator_right",
)

_CANONICAL = MODEL_LANDMARKS  # (the name callers of this module used)

# Facial proportions (mm for a face whose nasion–menton distance is 120 mm): offsets in the face's tangent
# plane, x towards the subject's left, y up.
_MOUTH_HALF_WIDTH = 25.0
_EXOCANTHION = (45.0, -5.0)  # from the nasion
_ENDOCANTHION = (16.0, -5.0)
_NASION_MENTON = 120.0


class TemplateError(FacemorphError, ValueError):
    """A surface or landmarks that a face model cannot be built on; the message says why."""


# ============================================================================================ surface checks
def _surface(vertices, triangles) -> tuple[np.ndarray, np.ndarray]:
    """Validated ``(V, 3)`` float64 vertices and ``(T, 3)`` int64 triangles (degenerate ones dropped)."""
    try:
        V = np.asarray(vertices, dtype=np.float64)
        F = np.asarray(triangles)
    except (TypeError, ValueError) as exc:
        raise TemplateError(f"surface vertices and triangles must be numeric arrays: {exc}") from None
    if V.ndim != 2 or V.shape[1] != 3 or len(V) == 0:
        raise TemplateError(f"surface vertices must have shape (V, 3) with V > 0, got {V.shape}: the surface is empty")
    if F.ndim != 2 or F.shape[1] != 3 or len(F) == 0:
        raise TemplateError(f"surface triangles must have shape (T, 3) with T > 0, got {F.shape}: the surface is empty")
    if not np.issubdtype(F.dtype, np.integer):
        if not np.all(np.isfinite(F)) or not np.all(F == np.round(F)):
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


class _Surface:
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
def _directions(theta: np.ndarray, elev: np.ndarray, frame: np.ndarray) -> np.ndarray:
    """Unit directions ``(..., 3)`` for azimuth/elevation arrays (frame rows f, l, u)."""
    ce = np.cos(elev)
    local = np.stack([ce * np.cos(theta), ce * np.sin(theta), np.sin(elev)], -1)
    return local @ frame


def _cast(surf: _Surface, centre: np.ndarray, frame: np.ndarray, theta: np.ndarray, elev: np.ndarray,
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
            d = _directions(theta[ii], elev[jj], frame)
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
            hit = good & (uu >= -eps) & (vv >= -eps) & (uu + vv <= 1 + eps) & (t > 0)
            ray = (ii * M2 + jj)[hit]
            th, trh = t[hit], tri[hit]
            if len(ray):
                order = np.lexsort((th, ray))
                ray, th, trh = ray[order], th[order], trh[order]
                last = np.r_[ray[1:] != ray[:-1], True]
                ray, th, trh = ray[last], th[last], trh[last]
                better = th > best_t[ray]
                best_t[ray[better]] = th[better]
                best_tri[ray[better]] = trh[better]
            start = stop
    r = np.full(M1 * M2, np.nan)
    cos = np.full(M1 * M2, np.nan)
    found = best_tri >= 0
    if found.any():
        ia, ja = np.divmod(np.nonzero(found)[0], M2)
        d = _directions(theta[ia], elev[ja], frame)
        cos[found] = np.einsum("ij,ij->i", d, surf.normals[best_tri[found]])
        r[found] = best_t[found]
    r[~(cos >= min_cos)] = np.nan
    return r.reshape(M1, M2), cos.reshape(M1, M2)


# ============================================================================================ landmarks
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


# ============================================================================================ the chart
def _hermite_field(D: Tensor, n1: int, n2: int, s1: Tensor, s2: Tensor) -> Tensor:
    """A bicubic Hermite field on an ``n1 × n2`` grid over [0, 1]²: values ``(N, *C)`` at ``s1``, ``s2`` ``(N,)``.

    ``D`` ``((n1 + 1) (n2 + 1), 4, *C)`` holds per node (direction 1 fastest) value, ∂/∂ξ₁, ∂/∂ξ₂, ∂²/∂ξ₁∂ξ₂
    (per element ξ, as nodal derivatives are stored). Written in plain torch so that forward-mode AD
    (``structured_mesh``) differentiates it; across element boundaries the field is C¹.
    """
    x1, x2 = s1 * n1, s2 * n2
    i = torch.floor(x1).clamp(0, n1 - 1)
    j = torch.floor(x2).clamp(0, n2 - 1)
    H1 = hermite.hermite_1d(x1 - i)  # (N, 2, 2) [node a, label k]
    H2 = hermite.hermite_1d(x2 - j)
    base = i.long() + (n1 + 1) * j.long()
    offs = torch.tensor([0, 1, n1 + 1, n1 + 2], device=base.device)  # local nodes (a, b), a fastest
    Dn = D[base[:, None] + offs].reshape(-1, 2, 2, 2, 2, *D.shape[2:])  # [n, b, a, k2, k1, channels]
    return torch.einsum("nak,nbl,nbalk...->n...", H1, H2, Dn)


def _field_design(n1: int, n2: int, s1: np.ndarray, s2: np.ndarray, d1: int = 0, d2: int = 0):
    """Sparse design matrix ``(N, 4 (n1 + 1)(n2 + 1))`` of :func:`_hermite_field` (or its ξ-derivatives)."""
    import scipy.sparse as sp

    x1, x2 = s1 * n1, s2 * n2
    i = np.clip(np.floor(x1), 0, n1 - 1)
    j = np.clip(np.floor(x2), 0, n2 - 1)
    H1 = hermite.hermite_1d(torch.as_tensor(x1 - i), d1).numpy()
    H2 = hermite.hermite_1d(torch.as_tensor(x2 - j), d2).numpy()
    i, j = i.astype(np.int64), j.astype(np.int64)
    rows, cols, vals = [], [], []
    N = len(s1)
    for a in (0, 1):
        for b in (0, 1):
            node = (i + a) + (n1 + 1) * (j + b)
            for k1 in (0, 1):
                for k2 in (0, 1):
                    rows.append(np.arange(N))
                    cols.append(node * 4 + k1 + 2 * k2)
                    vals.append(H1[:, a, k1] * H2[:, b, k2])
    return sp.csr_matrix(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(N, 4 * (n1 + 1) * (n2 + 1))
    )


def _fit_field(n1: int, n2: int, s1: np.ndarray, s2: np.ndarray, r: np.ndarray, smoothing: float) -> np.ndarray:
    """Least-squares Hermite field ``((n1+1)(n2+1), 4)`` through samples r(s1, s2), with a thin-plate penalty
    ``smoothing`` × ∫ (ρ,₁₁² + 2ρ,₁₂² + ρ,₂₂²) dξ per element (it fills gaps in the data and nothing else)."""
    A = _field_design(n1, n2, s1, s2)
    g, w = hermite.gauss_legendre(4, torch.float64)
    g, w = g.numpy(), w.numpy()
    # Gauss points of every element (ξ-units): second derivatives per element ξ.
    gi, gj = np.meshgrid(np.arange(n1), np.arange(n2), indexing="ij")
    ga, gb = np.meshgrid(g, g, indexing="ij")
    S1 = ((gi.reshape(-1, 1) + ga.reshape(1, -1)) / n1).reshape(-1)
    S2 = ((gj.reshape(-1, 1) + gb.reshape(1, -1)) / n2).reshape(-1)
    W = np.tile(np.outer(w, w).reshape(-1), n1 * n2)
    # Points on element edges would pick the neighbour; Gauss points are interior, so no ambiguity.
    B11 = _field_design(n1, n2, S1, S2, 2, 0)
    B12 = _field_design(n1, n2, S1, S2, 1, 1)
    B22 = _field_design(n1, n2, S1, S2, 0, 2)
    Wd = np.sqrt(W)[:, None]
    R = (B11.multiply(Wd)).T @ B11.multiply(Wd) + 2 * (B12.multiply(Wd)).T @ B12.multiply(Wd) + (B22.multiply(Wd)).T @ B22.multiply(Wd)
    N = max(len(r), 1)
    M = (A.T @ A) / N + smoothing * R / (n1 * n2)
    b = A.T @ r / N
    M = M.toarray() if hasattr(M, "toarray") else np.asarray(M)
    sol = np.linalg.solve(M + 1e-12 * np.trace(M) / len(M) * np.eye(len(M)), np.asarray(b).reshape(-1))
    return sol.reshape(-1, 4)


class _FloatPairs(dict):
    """A dict of (θ, e) pairs that stores plain floats."""

    def __init__(self, items=()):
        super().__init__()
        for k, v in dict(items).items():
            self[k] = v

    def __setitem__(self, key, value) -> None:
        super().__setitem__(key, (float(value[0]), float(value[1])))


@dataclass
class FaceChart:
    """The map φ from host grid coordinates to space (see the module notes), kept so that a model can be
    rebuilt, refined or given more muscles.

    Attributes:
        centre: ``(3,)`` chart centre c (mm). frame: ``(3, 3)`` rows forward, left, up.
        azimuth, elevation: the region ``(θ₀, θ₁)``, ``(e₀, e₁)`` in radians.
        grid: ``(n1, n2)`` elements of the skin radius field (the host's first two directions).
        radius: ``((n1+1)(n2+1), 4)`` Hermite DOFs of the skin radius R (mm).
        thickness: nominal soft-tissue depth (mm); the depth field scales it (see :meth:`depth`).
        keypoints: chart angles ``(θ, e)`` of the landmarks the depth field and the muscles use.
        scale: the face's size relative to a 120 mm nasion–menton distance.
    """

    centre: np.ndarray
    frame: np.ndarray
    azimuth: tuple[float, float]
    elevation: tuple[float, float]
    grid: tuple[int, int]
    radius: np.ndarray
    thickness: float
    keypoints: dict[str, tuple[float, float]]
    scale: float = 1.0
    mean_radius: float = 100.0
    depth_dofs: np.ndarray | None = None

    def __post_init__(self) -> None:
        # Plain floats: numpy scalars times tensors take a slow path under forward-mode AD.
        self.centre = np.asarray(self.centre, dtype=np.float64).reshape(3)
        self.frame = np.asarray(self.frame, dtype=np.float64).reshape(3, 3)
        self.azimuth = (float(self.azimuth[0]), float(self.azimuth[1]))
        self.elevation = (float(self.elevation[0]), float(self.elevation[1]))
        self.grid = (int(self.grid[0]), int(self.grid[1]))
        self.thickness, self.scale, self.mean_radius = float(self.thickness), float(self.scale), float(self.mean_radius)
        self.keypoints = _FloatPairs(self.keypoints)

    # ---------------------------------------------------------------- coordinates
    def angles_of_s(self, s1: Tensor, s2: Tensor) -> tuple[Tensor, Tensor]:
        (t0, t1), (e0, e1) = self.azimuth, self.elevation
        return t0 + (t1 - t0) * s1, e0 + (e1 - e0) * s2

    def s_of_angles(self, theta, elev):
        (t0, t1), (e0, e1) = self.azimuth, self.elevation
        return (theta - t0) / (t1 - t0), (elev - e0) / (e1 - e0)

    def angles(self, points) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Azimuth, elevation (radians) and distance of points ``(N, 3)`` from the centre."""
        P = (np.asarray(points, dtype=np.float64).reshape(-1, 3) - self.centre) @ self.frame.T
        return (
            np.arctan2(P[:, 1], P[:, 0]),
            np.arctan2(P[:, 2], np.hypot(P[:, 0], P[:, 1])),
            np.linalg.norm(P, axis=1),
        )

    def mm_per_radian(self, point: tuple[float, float]) -> tuple[float, float]:
        """Approximate skin mm per radian of azimuth and of elevation at chart point ``point`` (θ, e): the
        skin radius there (clamped into the region) times cos e, and the radius."""
        s1, s2 = self.s_of_angles(point[0], point[1])
        t = torch.tensor([min(max(s1, 0.0), 1.0), min(max(s2, 0.0), 1.0)], dtype=torch.float64)
        with torch.no_grad():
            R = float(self.skin_radius(t[:1], t[1:])[0])
        return R * math.cos(point[1]), R

    def offset(self, point: tuple[float, float], dx: float, dy: float) -> tuple[float, float]:
        """The chart point ``dx`` mm towards the subject's left and ``dy`` mm up from ``point`` (θ, e)."""
        kt, ke = self.mm_per_radian(point)
        return point[0] + dx / kt, point[1] + dy / ke

    # ---------------------------------------------------------------- fields
    def skin_radius(self, s1: Tensor, s2: Tensor) -> Tensor:
        """The skin radius R(s₁, s₂) ``(N,)`` (mm)."""
        D = torch.as_tensor(self.radius, dtype=s1.dtype, device=s1.device)
        return _hermite_field(D, self.grid[0], self.grid[1], s1, s2)

    def depth(self, s1: Tensor, s2: Tensor) -> Tensor:
        """The soft-tissue depth T(s₁, s₂) ``(N,)`` (mm): the Hermite interpolant, on the host's grid, of
        :meth:`depth_profile` (nodal values and derivatives exact)."""
        if self.depth_dofs is None:
            self.depth_dofs = self.depth_nodal()
        D = torch.as_tensor(self.depth_dofs, dtype=s1.dtype, device=s1.device)
        return _hermite_field(D, self.grid[0], self.grid[1], s1, s2)

    def depth_nodal(self) -> np.ndarray:
        """Hermite DOFs ``((n1+1)(n2+1), 4)`` of :meth:`depth_profile` at the grid nodes (per element ξ)."""
        n1, n2 = self.grid
        a1 = torch.linspace(0, 1, n1 + 1, dtype=torch.float64)
        a2 = torch.linspace(0, 1, n2 + 1, dtype=torch.float64)
        g2, g1 = torch.meshgrid(a2, a1, indexing="ij")
        s = torch.stack([g1.reshape(-1), g2.reshape(-1)], -1)  # direction 1 fastest

        # The profile is pointwise, so reverse-mode gradients of its sum are per-node derivatives.
        with torch.enable_grad():
            s = s.requires_grad_(True)
            T = self.depth_profile(*self.angles_of_s(s[:, 0], s[:, 1]))
            (g,) = torch.autograd.grad(T.sum(), s, create_graph=True)
            (g12,) = torch.autograd.grad(g[:, 0].sum(), s)
        vals = [T, g[:, 0] / n1, g[:, 1] / n2, g12[:, 1] / (n1 * n2)]
        return torch.stack(vals, -1).detach().numpy()

    def depth_profile(self, theta: Tensor, elev: Tensor) -> Tensor:
        """Soft-tissue depth (mm) along the ray at (θ, e): ``thickness`` × a smooth profile (0.5 over the
        forehead, about 0.35 over the nasal dorsum, up to 1.25 over the cheeks, 1 elsewhere)."""
        kp, k, R = self.keypoints, self.scale, self.mean_radius

        def mm(p, th, el):  # tangent-plane offsets (mm) of (θ, e) from key point p
            return (th - p[0]) * R * math.cos(p[1]), (el - p[1]) * R

        N, P, S = kp["nasion"], kp["pronasale"], kp["stomion"]
        # Forehead: a smooth step 4 mm above the nasion, 8 mm wide.
        w_fh = torch.sigmoid(((elev - N[1]) * R - 4.0 * k) / (8.0 * k))
        cheek = 0.0
        for side in (1.0, -1.0):
            c = (S[0] + side * 35.0 * k / (R * math.cos(S[1])), S[1] + 12.0 * k / R)
            x, y = mm(c, theta, elev)
            cheek = cheek + torch.exp(-(x**2 + y**2) / (2 * (18.0 * k) ** 2))
        lower = 1.0 + 0.25 * cheek
        f = lower * (1 - w_fh) + 0.5 * w_fh
        # Nasal dorsum: an elongated Gaussian along nasion -> pronasale.
        mid = ((N[0] + P[0]) / 2, (N[1] + P[1]) / 2)
        ax, ay = (P[0] - N[0]) * R * math.cos(mid[1]), (P[1] - N[1]) * R
        L = max(math.hypot(ax, ay), 1e-6)
        x, y = mm(mid, theta, elev)
        a = (x * ax + y * ay) / L
        b = (-x * ay + y * ax) / L
        nose = torch.exp(-(a**2) / (2 * (0.4 * L) ** 2) - b**2 / (2 * (7.0 * k) ** 2))
        return self.thickness * f * (1 - 0.65 * nose)

    def direction(self, theta: Tensor, elev: Tensor) -> Tensor:
        fr = torch.as_tensor(self.frame, dtype=theta.dtype, device=theta.device)
        ce = torch.cos(elev)
        local = torch.stack([ce * torch.cos(theta), ce * torch.sin(theta), torch.sin(elev)], -1)
        return local @ fr

    def phi(self, s: Tensor) -> Tensor:
        """φ(s): host grid coordinates ``(N, 3)`` in [0, 1]³ -> positions ``(N, 3)`` (mm)."""
        if self.depth_dofs is None:
            self.depth_dofs = self.depth_nodal()
        th, el = self.angles_of_s(s[..., 0], s[..., 1])
        D = torch.as_tensor(np.stack([self.radius, self.depth_dofs], -1), dtype=s.dtype, device=s.device)
        RT = _hermite_field(D, self.grid[0], self.grid[1], s[..., 0], s[..., 1])  # (N, 2): R, T
        rho = RT[..., 0] - RT[..., 1] * (1 - s[..., 2])
        c = torch.as_tensor(self.centre, dtype=s.dtype, device=s.device)
        return c + rho[..., None] * self.direction(th, el)

    # ---------------------------------------------------------------- files
    def to_json(self) -> dict:
        return {
            "centre": self.centre.tolist(),
            "frame": self.frame.tolist(),
            "azimuth": list(self.azimuth),
            "elevation": list(self.elevation),
            "grid": list(self.grid),
            "radius": self.radius.tolist(),
            "thickness": self.thickness,
            "keypoints": {k: list(v) for k, v in self.keypoints.items()},
            "scale": self.scale,
            "mean_radius": self.mean_radius,
            "depth": None if self.depth_dofs is None else self.depth_dofs.tolist(),
        }

    @classmethod
    def from_json(cls, d: Mapping) -> "FaceChart":
        return cls(
            np.asarray(d["centre"], dtype=np.float64),
            np.asarray(d["frame"], dtype=np.float64),
            tuple(d["azimuth"]),
            tuple(d["elevation"]),
            tuple(int(n) for n in d["grid"]),
            np.asarray(d["radius"], dtype=np.float64).reshape(-1, 4),
            float(d["thickness"]),
            {k: (float(v[0]), float(v[1])) for k, v in d["keypoints"].items()},
            float(d.get("scale", 1.0)),
            float(d.get("mean_radius", 100.0)),
            None if d.get("depth") is None else np.asarray(d["depth"], dtype=np.float64).reshape(-1, 4),
        )


# ============================================================================================ muscles
@dataclass(frozen=True)
class StrapSpec:
    """A strap muscle: a band from chart point ``start`` (origin) to ``end`` (insertion), ``width`` mm
    across, between grid depths ``depth_start`` = (s₃ low, s₃ high) at the origin and ``depth_end`` at the
    insertion (linear in between). ``shape`` = elements along, across, through."""

    name: str
    start: tuple[float, float]
    end: tuple[float, float]
    width: float
    depth_start: tuple[float, float]
    depth_end: tuple[float, float]
    shape: tuple[int, int, int] = (4, 1, 1)


@dataclass(frozen=True)
class RingSpec:
    """A closed elliptic band around chart point ``centre``: semi-axes (horizontal, vertical) in mm of its
    inner and outer edges, between grid depths ``depth``. ``shape`` = elements around, across, through."""

    name: str
    centre: tuple[float, float]
    inner: tuple[float, float]
    outer: tuple[float, float]
    depth: tuple[float, float]
    shape: tuple[int, int, int] = (12, 1, 1)


def _strap_grid(chart: FaceChart, spec: StrapSpec) -> Callable[[Tensor], Tensor]:
    """t ∈ [0, 1]³ -> the host grid coordinates s of a strap muscle."""
    A, B = spec.start, spec.end
    kt, ke = chart.mm_per_radian((0.5 * (A[0] + B[0]), 0.5 * (A[1] + B[1])))
    mx, my = (B[0] - A[0]) * kt, (B[1] - A[1]) * ke
    L = math.hypot(mx, my)
    if L < 1e-6:
        raise TemplateError(f"muscle {spec.name!r}: origin and insertion coincide")
    # Across the strap: the in-plane normal turned counter-clockwise (keeps (t1, t2, t3) right-handed).
    nt, ne = -my / L * spec.width / kt, mx / L * spec.width / ke

    def g(t: Tensor) -> Tensor:
        t1, t2, t3 = t[..., 0], t[..., 1], t[..., 2]
        th = A[0] + t1 * (B[0] - A[0]) + (t2 - 0.5) * nt
        el = A[1] + t1 * (B[1] - A[1]) + (t2 - 0.5) * ne
        lo = spec.depth_start[0] + t1 * (spec.depth_end[0] - spec.depth_start[0])
        hi = spec.depth_start[1] + t1 * (spec.depth_end[1] - spec.depth_start[1])
        s1, s2 = chart.s_of_angles(th, el)
        return torch.stack([s1, s2, lo + t3 * (hi - lo)], -1)

    return g


def _ring_grid(chart: FaceChart, spec: RingSpec) -> Callable[[Tensor], Tensor]:
    """t ∈ [0, 1]³ -> the host grid coordinates s of a ring muscle (t₁ around, t₂ outwards, t₃ up in depth)."""
    C = spec.centre
    kt, ke = chart.mm_per_radian(C)

    def g(t: Tensor) -> Tensor:
        t1, t2, t3 = t[..., 0], t[..., 1], t[..., 2]
        # Clockwise in (θ, e) with t2 outwards: right-handed with t3 (depth) outwards.
        al = -2 * math.pi * t1
        a = spec.inner[0] + t2 * (spec.outer[0] - spec.inner[0])
        b = spec.inner[1] + t2 * (spec.outer[1] - spec.inner[1])
        s1, s2 = chart.s_of_angles(C[0] + a * torch.cos(al) / kt, C[1] + b * torch.sin(al) / ke)
        s3 = spec.depth[0] + t3 * (spec.depth[1] - spec.depth[0])
        return torch.stack([s1, s2, s3], -1)

    return g


def _muscle_grid(chart: FaceChart, spec) -> Callable[[Tensor], Tensor]:
    return _strap_grid(chart, spec) if isinstance(spec, StrapSpec) else _ring_grid(chart, spec)


def _grid_point_map(host: HermiteMesh, shape: Sequence[int]) -> Callable[[Tensor], Tensor]:
    """s ∈ [0, 1]³ (grid coordinates of a structured host of ``shape``) -> the host's point there ``(N, 3)``.

    Piecewise tricubic and C¹ (one-sided second derivatives on element boundaries); in plain torch, so
    forward-mode AD differentiates it."""
    n = [int(v) for v in shape]

    def x(s: Tensor) -> Tensor:
        nn = torch.tensor(n, dtype=s.dtype, device=s.device)
        g = s * nn
        i = torch.minimum(torch.floor(g).clamp(min=0), nn - 1)
        il = i.long()
        e = il[:, 0] + n[0] * (il[:, 1] + n[1] * il[:, 2])
        return host.evaluate(e, g - i)

    return x


def _muscle_map(chart: FaceChart, spec, host: HermiteMesh, shape: Sequence[int]) -> Callable[[Tensor], Tensor]:
    """t ∈ [0, 1]³ -> positions (mm) of a muscle: the host's points at its grid coordinates, so that every
    muscle point is a host material point (inside the continuum by construction, not only up to the
    Hermite interpolation of φ)."""
    g = _muscle_grid(chart, spec)
    x = _grid_point_map(host, shape)
    return lambda t: x(g(t))


def _close_ring(m: HermiteMesh) -> HermiteMesh:
    """Join a structured mesh's last node layer in direction 1 to its first (a closed ring)."""
    nodes = m.n_nodes
    # Structured meshes number nodes i1 + N1 i2 + N1 N2 i3: N1 is the node stride of direction 2.
    N1 = int(m.element_nodes[0, 2] - m.element_nodes[0, 0])
    i1 = np.arange(nodes) % N1
    rest = np.arange(nodes) // N1
    new_of_old = np.where(i1 == N1 - 1, 0, i1) + (N1 - 1) * rest
    keep = i1 < N1 - 1
    nl = m.n_labels
    kept_nodes = np.nonzero(keep)[0]
    rows = (kept_nodes[:, None] * nl + np.arange(nl)[None]).reshape(-1)
    params = m.params[torch.as_tensor(rows, device=m.device)]
    enodes = new_of_old[m.element_nodes]
    dof_index = (enodes[:, :, None] * nl + np.arange(nl)[None, None]).reshape(m.n_elements, -1)
    groups = {}
    for name, g in m.groups.items():
        if name.startswith("xi1_"):
            continue
        groups[name] = MeshGroup(elements=g.elements, faces=g.faces, nodes=np.unique(new_of_old[g.nodes]))
    return HermiteMesh(
        params, m.basis, dof_index, torch.ones(dof_index.shape, dtype=m.dtype, device=m.device), enodes,
        param_node=np.repeat(np.arange(len(kept_nodes)), nl), param_label=np.tile(m.param_label[:nl], len(kept_nodes)),
        groups=groups,
    )


def _muscle_mesh(chart: FaceChart, spec, host: HermiteMesh, shape: Sequence[int], dtype, device
                 ) -> tuple[HermiteMesh, float]:
    """The muscle's mesh and the length (mm) of its mid-line t = (t₁, ½, ½)."""
    # The muscle must lie inside the region (s ∈ [0, 1]³, with a margin): sample its boundary in t.
    g = _muscle_grid(chart, spec)
    a = torch.linspace(0, 1, 33, dtype=torch.float64)
    tg = torch.stack(torch.meshgrid(a, torch.tensor([0.0, 1.0], dtype=torch.float64), torch.tensor([0.0, 1.0], dtype=torch.float64),
                                    indexing="ij"), -1).reshape(-1, 3)
    with torch.no_grad():
        s = g(tg)
    lo, hi = s.amin(0), s.amax(0)
    if bool((lo < 0.005).any() or (hi > 0.995).any()):
        raise TemplateError(
            f"muscle {spec.name!r} does not fit in the face region (its grid coordinates span "
            f"{[round(float(v), 3) for v in lo]}..{[round(float(v), 3) for v in hi]}; the region is [0, 1]³): the "
            "landmarks place it at the region's border; give landmarks (mouth and eye corners) or a wider region"
        )
    mp = _muscle_map(chart, spec, host, shape)
    t = torch.linspace(0, 1, 129, dtype=host.dtype, device=host.device)
    with torch.no_grad():
        x = mp(torch.stack([t, torch.full_like(t, 0.5), torch.full_like(t, 0.5)], -1))
    length = float((x[1:] - x[:-1]).norm(dim=-1).sum())
    m = structured_mesh(mp, spec.shape, dtype=dtype, device=device)
    if isinstance(spec, StrapSpec):
        m.groups["origin"] = m.groups["xi1_0"]
        m.groups["insertion"] = m.groups["xi1_1"]
        return m, length
    return _close_ring(m), length


def _muscle_specs(chart: FaceChart) -> list:
    """Anatomical placement of the muscles in the chart, from the key points (see the module notes)."""
    kp, k = chart.keypoints, chart.scale
    specs: list = []
    for side, sgn in (("left", 1.0), ("right", -1.0)):
        ex = kp[f"exocanthion_{side}"]
        ch = kp[f"cheilion_{side}"]
        # Zygomaticus major: zygomatic body (below and lateral to the outer eye corner) -> modiolus (lateral to
        # the mouth corner); deep at the bone, superficial at the modiolus.
        zyg_o = chart.offset(ex, sgn * 24.0 * k, -14.0 * k)
        modiolus = chart.offset(ch, sgn * 10.0 * k, 3.0 * k)
        specs.append(StrapSpec(f"zygomaticus_major_{side}", zyg_o, modiolus, 10.0 * k, (0.12, 0.4), (0.4, 0.7)))
        # Depressor labii inferioris: mandible's oblique line (lateral, near the chin) -> lower lip.
        me, st = kp["menton"], kp["stomion"]
        dli_o = chart.offset((st[0], me[1]), sgn * 22.0 * k, 14.0 * k)
        dli_i = chart.offset((st[0], st[1]), sgn * 9.0 * k, -8.0 * k)
        specs.append(StrapSpec(f"depressor_labii_inferioris_{side}", dli_o, dli_i, 12.0 * k, (0.12, 0.38),
                               (0.45, 0.72), (3, 1, 1)))
        # Buccinator: deep cheek sheet from the modiolus back towards the pterygomandibular raphe.
        bu_a = chart.offset(ch, sgn * 6.0 * k, 0.0)
        bu_b = chart.offset(ch, sgn * 55.0 * k, 2.0 * k)
        specs.append(StrapSpec(f"buccinator_{side}", bu_b, bu_a, 24.0 * k, (0.05, 0.2), (0.05, 0.2), (3, 2, 1)))
    st = kp["stomion"]
    hw = 0.5 * abs(kp["cheilion_left"][0] - kp["cheilion_right"][0]) * chart.mm_per_radian(st)[0]
    specs.append(RingSpec("orbicularis_oris", st, (0.6 * hw, 5.0 * k), (hw + 8.0 * k, 18.0 * k), (0.35, 0.8)))
    order = {n: i for i, n in enumerate(MUSCLE_NAMES)}
    return sorted(specs, key=lambda s: order.get(s.name, len(order)))


# ============================================================================================ the model
_NAME_OK = re.compile(r"^[A-Za-z0-9_.\-]+$")


@dataclass
class FaceModel:
    """A face model: host continuum, embedded muscles and landmarks.

    Attributes:
        host: the tricubic Hermite continuum, groups ``skin`` (faces ξ₃ = 1) and ``deep`` (ξ₃ = 0), with the
            landmarks as markers.
        muscles: name -> tricubic Hermite muscle mesh (inside the host).
        landmarks: name -> material point ``(element index, ξ (3,))`` of the host.
        chart: the map the host was built from (None for a model read without one).
        info: what the builder measured (fit residuals, volume, depth range, where the frame came from, ...).
    """

    host: HermiteMesh
    muscles: dict[str, HermiteMesh]
    landmarks: dict[str, tuple[int, np.ndarray]]
    chart: FaceChart | None = None
    info: dict = field(default_factory=dict)

    def landmark_positions(self) -> dict[str, np.ndarray]:
        """Positions ``{name: (3,)}`` (mm) of the landmarks on the host."""
        if not self.landmarks:
            return {}
        names = list(self.landmarks)
        el = torch.as_tensor([int(self.landmarks[n][0]) for n in names], device=self.host.device)
        xi = torch.as_tensor(np.stack([self.landmarks[n][1] for n in names]), dtype=self.host.dtype, device=self.host.device)
        with torch.no_grad():
            x = self.host.evaluate(el, xi).detach().cpu().double().numpy()
        return {n: x[i] for i, n in enumerate(names)}

    def embed(self, **kw):
        """:func:`facemorph.hostmesh.embed_many` of the muscles in the host (``outside="error"`` by default)."""
        from .hostmesh import embed_many

        kw.setdefault("outside", "error")
        return embed_many(self.host, self.muscles, **kw)

    def summary(self) -> dict:
        """Sizes and measures: host elements/volume, each muscle's elements, volume and length."""
        with torch.no_grad():
            out = {
                "host": {"elements": self.host.n_elements, "nodes": self.host.n_nodes,
                         "volume_mm3": float(self.host.volume()), "groups": sorted(self.host.groups)},
                "muscles": {n: {"elements": m.n_elements, "volume_mm3": float(m.volume()),
                                "length_mm": self.info.get("muscle_length_mm", {}).get(n)}
                            for n, m in self.muscles.items()},
                "landmarks": sorted(self.landmarks),
            }
        out.update({k: v for k, v in self.info.items() if k in ("fit_rms_mm", "fit_max_mm", "depth_mm", "frame_from")})
        return out

    # ---------------------------------------------------------------- files
    def write(self, folder: str | Path) -> Path:
        """Write the model into ``folder``: ``host.exf`` (landmarks as markers), ``muscles/<name>.exf``,
        ``landmarks.csv`` (name,x,y,z), ``landmarks_material.csv`` (name,element_id,xi1,xi2,xi3) and
        ``model.json`` (the manifest: muscle names, chart, info), each file atomically and the manifest
        last, so a reader sees either the previous model's manifest or the whole new one.

        Raises:
            TemplateError: a muscle or landmark name that cannot be a file name / CSV field.
        """
        from .io.atomic import atomic_write_text
        from .io.exformat import write_ex
        from .io.landmarks import write_landmarks

        folder = Path(folder)
        for name in self.muscles:
            if not _NAME_OK.match(name):
                raise TemplateError(f"muscle name {name!r} is not usable as a file name (letters, digits, _ . - only)")
        for name in self.landmarks:
            if not name or any(c in name for c in ',"\n\r'):
                raise TemplateError(f"landmark name {name!r} cannot be written to CSV (no commas, quotes or line breaks)")
        folder.mkdir(parents=True, exist_ok=True)
        host = self.host.with_params(self.host.params)
        host.markers = [Marker(n, int(e), np.asarray(xi, dtype=np.float64)) for n, (e, xi) in self.landmarks.items()]
        write_ex(host, folder / "host.exf")
        for name, m in self.muscles.items():
            write_ex(m, folder / "muscles" / f"{name}.exf")
        write_landmarks(self.landmark_positions(), folder / "landmarks.csv")
        lines = ["name,element_id,xi1,xi2,xi3"]
        for n, (e, xi) in self.landmarks.items():
            lines.append(",".join([n, str(int(self.host.element_ids[int(e)]))] + [repr(float(c)) for c in xi]))
        atomic_write_text(folder / "landmarks_material.csv", "\n".join(lines) + "\n")
        manifest = {
            "format": "facemorph-face-model",
            "version": 1,
            "host": "host.exf",
            "muscles": {n: f"muscles/{n}.exf" for n in self.muscles},
            "landmarks": "landmarks_material.csv",
            "landmark_positions": "landmarks.csv",
            "chart": None if self.chart is None else self.chart.to_json(),
            "info": _jsonable(self.info),
        }
        atomic_write_text(folder / "model.json", json.dumps(manifest, indent=1) + "\n")
        return folder

    @classmethod
    def read(cls, folder: str | Path, dtype: torch.dtype = torch.float64, device=None) -> "FaceModel":
        """Read a model written by :meth:`write` (``model.json`` lists the files; without it, ``host.exf``,
        every ``muscles/*.exf`` and ``landmarks_material.csv`` when present).

        Raises:
            FileNotFoundError: no ``host.exf``. FileFormatError: a malformed file.
        """
        from .io.exformat import read_ex
        from .io.landmarks import read_material_points

        folder = Path(folder)
        man_path = folder / "model.json"
        man = json.loads(man_path.read_text(encoding="utf-8")) if man_path.exists() else {}
        host_path = folder / man.get("host", "host.exf")
        if not host_path.exists():
            raise FileNotFoundError(2, "no host mesh in the model folder", str(host_path))
        host = read_ex(host_path).to(device=device, dtype=dtype)
        if "muscles" in man:
            paths = {n: folder / p for n, p in man["muscles"].items()}
        else:
            paths = {p.stem: p for p in sorted((folder / "muscles").glob("*.exf"))}
        muscles = {n: read_ex(p).to(device=device, dtype=dtype) for n, p in paths.items()}
        lm_path = folder / man.get("landmarks", "landmarks_material.csv")
        landmarks: dict[str, tuple[int, np.ndarray]] = {}
        if lm_path.exists():
            pts = read_material_points(lm_path)
            idx = host.element_index([e for e, _ in pts.values()])
            landmarks = {n: (int(i), np.asarray(xi, dtype=np.float64)) for (n, (_, xi)), i in zip(pts.items(), idx)}
        elif host.markers:
            landmarks = {m.name: (int(m.element), np.asarray(m.xi, dtype=np.float64)) for m in host.markers}
        chart = FaceChart.from_json(man["chart"]) if man.get("chart") else None
        return cls(host, muscles, landmarks, chart, dict(man.get("info", {})))


def _jsonable(d):
    if isinstance(d, dict):
        return {str(k): _jsonable(v) for k, v in d.items()}
    if isinstance(d, (list, tuple)):
        return [_jsonable(v) for v in d]
    if isinstance(d, np.ndarray):
        return d.tolist()
    if isinstance(d, (np.floating, np.integer)):
        return d.item()
    return d


# ============================================================================================ building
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


def _choose_frame(surf: _Surface, lms: dict[str, np.ndarray], forward, up) -> tuple[np.ndarray, np.ndarray, str]:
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


def _surface_forward(surf: _Surface) -> np.ndarray:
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
    w, vec = np.linalg.eigh(P.T @ P)
    u = vec[:, -1]
    return u * (1.0 if u[np.argmax(np.abs(u))] > 0 else -1.0)


def _profile_keypoints(chart_theta: float, th_grid: np.ndarray, e_grid: np.ndarray, r: np.ndarray,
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
        win = max(1, int(round(12 * _DEG / (e[1] - e[0]))))
        pr = np.where(valid, prof, np.nan)
        # Running mean over full windows only (a window cut by the profile's end would fake a protrusion).
        sm = np.full(len(e), np.nan)
        for j in range(win, len(e) - win):
            w = pr[j - win: j + win + 1]
            if np.isfinite(w).all():
                sm[j] = w.mean()
        prot = pr - sm
        prot[(e < -55 * _DEG) | (e > 35 * _DEG)] = np.nan  # the nose is near the chart's equator
        if "nasion" in out:
            prot[(e > out["nasion"]) | (e < out["nasion"] - 40 * _DEG)] = np.nan
        if "menton" in out:
            prot[e < out["menton"]] = np.nan
        if np.isfinite(prot).any() and np.nanmax(prot) > 1.0:
            out["pronasale"] = float(e[int(np.nanargmax(prot))])
    if "pronasale" in out and "nasion" not in out:
        sel = valid & (e > out["pronasale"]) & (e < out["pronasale"] + 30 * _DEG)
        if sel.any():
            j = np.nonzero(sel)[0]
            out["nasion"] = float(e[j[np.argmin(prof[j])]])
    if "menton" not in out and "pronasale" in out:
        # Menton: going down from the nose, where the skin turns to face more down than forward.
        j = int(np.argmin(np.abs(e - out["pronasale"])))
        d = _directions(np.full(len(e), th_grid[i]), e, frame)
        # Outward normal from the profile: the radial derivative in e tilts it; n ∝ d − (dr/de / r) ∂d/∂e.
        dr = np.gradient(np.where(valid, prof, np.nan), e)
        de = _directions(np.full(len(e), th_grid[i]), e + math.pi / 2, frame)
        n = d - (dr / np.where(valid, prof, np.nan))[:, None] * de
        down = -(n @ frame[2])
        fwd = n @ frame[0]
        f, u = _profile_xy(th_grid[i], e, prof, frame)
        lowest = None
        for jj in range(j, -1, -1):
            if not valid[jj]:
                break
            lowest = jj
            if e[jj] < out["pronasale"] - 15 * _DEG and down[jj] > fwd[jj] and _turns_back(f, u, valid, jj):
                break
        if lowest is not None:
            out["menton"] = float(e[lowest])
    return out


def _profile_xy(theta: float, e: np.ndarray, prof: np.ndarray, frame: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The midline profile as a plane curve: forward and up coordinates (mm, from the chart centre) of the
    skin at elevations ``e`` (NaN where ``prof`` is)."""
    P = prof[:, None] * _directions(np.full(len(e), theta), e, frame)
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


def _profile_notches(theta: float, e: np.ndarray, r: np.ndarray, frame: np.ndarray, e_prn: float,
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


def _shrink_to_valid(valid: np.ndarray, box: list[int], min_size: tuple[int, int], holes: float = 0.1) -> list[int]:
    """Shrink an index box [i0, i1, j0, j1] of a boolean grid until no border line misses more than
    ``holes`` of its cells and the box as a whole misses at most ``holes`` (scans have holes: eyes,
    nostrils, the mouth; the fit's smoothing bridges them). Raises TemplateError below ``min_size``."""
    i0, i1, j0, j1 = box
    while True:
        if i1 - i0 + 1 < min_size[0] or j1 - j0 + 1 < min_size[1]:
            raise TemplateError("no forward-facing region")
        sub = valid[i0: i1 + 1, j0: j1 + 1]
        bad = {"i0": 1 - sub[0].mean(), "i1": 1 - sub[-1].mean(), "j0": 1 - sub[:, 0].mean(), "j1": 1 - sub[:, -1].mean()}
        if max(bad.values()) <= holes and 1 - sub.mean() <= holes:
            return [i0, i1, j0, j1]
        side = max(bad, key=bad.get)
        if side == "i0":
            i0 += 1
        elif side == "i1":
            i1 -= 1
        elif side == "j0":
            j0 += 1
        else:
            j1 -= 1


def build_face_model(
    surface_vertices,
    surface_triangles,
    landmarks: Mapping[str, object] | None = None,
    shape: Sequence[int] = (10, 8, 2),
    thickness: float = 12.0,
    *,
    forward: Sequence[float] | None = None,
    up: Sequence[float] | None = None,
    azimuth: tuple[float, float] | None = None,
    elevation: tuple[float, float] | None = None,
    samples: int = 20,
    smoothing: float = 1e-5,
    muscles: bool = True,
    check: bool = True,
    dtype: torch.dtype = torch.float64,
    device=None,
) -> FaceModel:
    """Build a face model on a head or face surface.

    Args:
        surface_vertices: ``(V, 3)`` surface points in mm (a closed head or an open face scan).
        surface_triangles: ``(T, 3)`` vertex indices.
        landmarks: optional ``{name: (3,)}`` in mm (canonical names, aliases or iBUG-68 ``lmNN``; see the
            module notes). ``nasion`` with ``lpa``/``rpa`` (or another left/right pair) fixes the frame;
            nasion, pronasale, menton, stomion, mouth and eye corners place the region, the depth field and
            the muscles. Landmarks inside the region become host material points on the skin.
        shape: host elements (azimuth, elevation, depth).
        thickness: nominal soft-tissue depth in mm (mouth, chin; about half over the forehead, a third over the
            nasal dorsum, a quarter more over the cheeks).
        forward, up: the face's forward and up directions when no landmarks give them (default: from the
            surface, see the module notes).
        azimuth, elevation: the region in degrees, overriding the automatic one (azimuth positive towards
            the subject's left, both relative to the chart centre).
        samples: ray-cast samples per element side for the skin fit.
        smoothing: thin-plate penalty of the skin radius fit (relative; fills gaps only).
        muscles: build the embedded muscles.
        check: verify no element is inverted and every muscle embeds in the host (``outside="error"``).

    Returns:
        :class:`FaceModel`. ``info`` holds ``fit_rms_mm`` / ``fit_max_mm`` (radial skin residuals at the ray
        samples), ``volume_mm3``, ``depth_mm`` (min, max), ``region_deg``, ``frame_from``
        (``"landmarks"``, ``"given"`` or ``"geometry"``) and ``landmark_sources``.

    Raises:
        TemplateError: empty surface, NaN/inf vertices, bad triangles, no forward-facing region (the rays
            of the chart find no skin facing them), a region too small, swapped left/right landmarks.
        InvertedElementError, OutsideHostError: with ``check``, a failed construction (a bug: please report).
    """
    shape = tuple(int(n) for n in shape)
    if len(shape) != 3 or min(shape) < 1:
        raise TemplateError(f"shape must be three positive element counts, got {shape}")
    if not (isinstance(thickness, (int, float)) and math.isfinite(thickness) and thickness > 0):
        raise TemplateError(f"thickness must be a positive number of mm, got {thickness!r}")
    V, F = _surface(surface_vertices, surface_triangles)
    surf = _Surface(V, F)
    lms = canonical_landmarks(landmarks)
    centre, frame, how = _choose_frame(surf, lms, forward, up)
    info: dict = {"frame_from": how}

    # ---- coverage: a coarse ray grid over the forward hemisphere
    step = 1.0 * _DEG
    th_g = np.arange(-90, 90 + 1e-9, 1.0) * _DEG
    e_g = np.arange(-80, 80 + 1e-9, 1.0) * _DEG
    r_g, _ = _cast(surf, centre, frame, th_g, e_g)
    valid = np.isfinite(r_g)
    if valid.sum() < 50:
        raise TemplateError(
            f"no forward-facing region: rays from the chart centre {np.round(centre, 1).tolist()} along the face's "
            f"forward direction {np.round(frame[0], 3).tolist()} find no skin that faces them ({int(valid.sum())} "
            "of the forward hemisphere's directions do); check the landmarks or pass forward=/up="
        )

    def ang(p):
        t, e, _ = _angles(centre, frame, p)
        return float(t[0]), float(e[0])

    lm_ang = {k: ang(v) for k, v in lms.items()}
    sources = {k: "given" for k in lms}
    # Midline azimuth: through the nasion / nose when known, else the nose found by protrusion.
    if "nasion" in lm_ang:
        mid_t = lm_ang["nasion"][0]
    elif "pronasale" in lm_ang:
        mid_t = lm_ang["pronasale"][0]
    else:
        mid_t = _nose_azimuth(th_g, e_g, r_g, valid)
    prof = _profile_keypoints(mid_t, th_g, e_g, r_g, frame, lm_ang)
    lower = [lm_ang[k][1] for k in ("stomion", "cheilion_left", "cheilion_right", "subnasale") if k in lm_ang]
    if lower and "menton" not in lm_ang and "menton" in prof:
        # An estimated menton stays a chin's height (~40 mm) below the mouth landmarks given.
        r_mid = np.nanmedian(r_g[int(np.argmin(np.abs(th_g - mid_t)))])
        prof["menton"] = min(prof["menton"], min(lower) - 40.0 / (r_mid if np.isfinite(r_mid) else 100.0))
    ev = e_g[valid[int(np.argmin(np.abs(th_g - mid_t)))]]
    if len(ev) == 0:
        raise TemplateError(
            f"no forward-facing region on the face's midline (azimuth {mid_t / _DEG:.1f}°): no ray there finds skin "
            f"facing it; does the surface face the forward direction {np.round(frame[0], 3).tolist()}?"
        )
    def ordered(p):
        return all(k in p for k in ("menton", "pronasale", "nasion")) and p["menton"] < p["pronasale"] < p["nasion"]

    given = {k: lm_ang[k][1] for k in ("nasion", "pronasale", "menton") if k in lm_ang}
    if len(given) >= 2 and not ordered({"menton": -math.inf, "pronasale": 0.0, "nasion": math.inf, **given} if len(given) < 3 else given):
        g = ", ".join(f"{k} {v / _DEG:.1f}°" for k, v in given.items())
        raise TemplateError(f"landmarks out of order on the face's midline (elevations {g}; expected menton < pronasale < nasion)")
    if not ordered(prof):
        # No nose found (a smooth surface) or estimates out of order: face proportions of the covered
        # midline (or of the region asked for), keeping the landmarks given.
        if elevation is not None:
            lo_e, hi_e = float(elevation[0]) * _DEG, float(elevation[1]) * _DEG
        else:
            lo_e, hi_e = max(float(ev.min()), -70 * _DEG), min(float(ev.max()), 70 * _DEG)
        prof = dict(given)
        prof.setdefault("menton", lo_e)
        prof.setdefault("nasion", prof["menton"] + (hi_e - prof["menton"]) / 1.6)
        prof.setdefault("pronasale", prof["nasion"] - 0.33 * (prof["nasion"] - prof["menton"]))
        log.info("no nose found on the midline: face proportions of the covered region are used")
        if not ordered(prof):
            raise TemplateError(
                f"cannot place the face on the midline: menton {prof['menton'] / _DEG:.1f}°, pronasale "
                f"{prof['pronasale'] / _DEG:.1f}°, nasion {prof['nasion'] / _DEG:.1f}° (elevations; expected increasing)"
            )
    e_n, e_m = prof["nasion"], prof["menton"]
    # ---- region
    if elevation is not None:
        e0, e1 = (float(elevation[0]) * _DEG, float(elevation[1]) * _DEG)
    else:
        e0, e1 = e_m, min(e_n + 0.6 * (e_n - e_m), 75 * _DEG)
    if azimuth is not None:
        t0, t1 = (float(azimuth[0]) * _DEG, float(azimuth[1]) * _DEG)
    else:
        half = 70 * _DEG
        for k in ("lpa", "rpa"):
            if k in lm_ang:
                half = min(half, abs(lm_ang[k][0] - mid_t) - 15 * _DEG)
        t0, t1 = mid_t - half, mid_t + half
    if not (t0 < t1 and e0 < e1 and -90 * _DEG <= t0 and t1 <= 90 * _DEG and -80 * _DEG <= e0 and e1 <= 80 * _DEG):
        raise TemplateError(
            f"bad face region: azimuth {t0 / _DEG:.1f}..{t1 / _DEG:.1f}°, elevation {e0 / _DEG:.1f}..{e1 / _DEG:.1f}° "
            "(azimuth within ±90°, elevation within ±80°, increasing)"
        )
    box = [int(np.ceil((t0 - th_g[0]) / step - 1e-9)), int(np.floor((t1 - th_g[0]) / step + 1e-9)),
           int(np.ceil((e0 - e_g[0]) / step - 1e-9)), int(np.floor((e1 - e_g[0]) / step + 1e-9))]
    try:
        i0, i1, j0, j1 = _shrink_to_valid(valid, box, (20, 20))
    except TemplateError:
        raise TemplateError(
            f"no forward-facing region of at least 20° × 20° in the face region (azimuth {t0 / _DEG:.0f}..{t1 / _DEG:.0f}°, "
            f"elevation {e0 / _DEG:.0f}..{e1 / _DEG:.0f}°): the surface does not cover the front of a face there"
        ) from None
    if [i0, i1, j0, j1] != box:
        t0, t1 = max(t0, th_g[i0]), min(t1, th_g[i1])
        e0, e1 = max(e0, e_g[j0]), min(e1, e_g[j1])
        log.info("face region shrunk to the surface's forward-facing part: azimuth %.1f..%.1f°, elevation %.1f..%.1f°",
                 t0 / _DEG, t1 / _DEG, e0 / _DEG, e1 / _DEG)
    info["region_deg"] = {"azimuth": [float(t0 / _DEG), float(t1 / _DEG)], "elevation": [float(e0 / _DEG), float(e1 / _DEG)]}

    # ---- skin radius: rays on a fine grid, least-squares Hermite field
    n1, n2, _ = shape
    M1, M2 = samples * n1, samples * n2
    s1g = (np.arange(M1) + 0.5) / M1
    s2g = (np.arange(M2) + 0.5) / M2
    th_f = t0 + (t1 - t0) * s1g
    e_f = e0 + (e1 - e0) * s2g
    r_f, _ = _cast(surf, centre, frame, th_f, e_f)
    ok = np.isfinite(r_f)
    if ok.mean() < 0.8:
        raise TemplateError(f"only {ok.mean():.0%} of the face region's rays find forward-facing skin")
    S1, S2 = np.meshgrid(s1g, s2g, indexing="ij")
    D = _fit_field(n1, n2, S1[ok], S2[ok], r_f[ok], smoothing)
    res = _field_design(n1, n2, S1[ok], S2[ok]) @ D.reshape(-1) - r_f[ok]
    info["fit_rms_mm"] = float(np.sqrt(np.mean(res**2)))
    info["fit_max_mm"] = float(np.abs(res).max())
    info["fit_samples"] = int(ok.sum())
    info["fit_coverage"] = float(ok.mean())

    # ---- key points (chart angles): given, or from the midline and proportions
    def radius_at(t, e):
        s1, s2 = (t - t0) / (t1 - t0), (e - e0) / (e1 - e0)
        return float((_field_design(n1, n2, np.clip([s1], 0, 1), np.clip([s2], 0, 1)) @ D.reshape(-1))[0])

    mean_r = float(np.median(r_f[ok]))
    kp: dict[str, tuple[float, float]] = {}
    for k in ("nasion", "pronasale", "menton"):
        kp[k] = lm_ang[k] if k in lm_ang else (mid_t, prof[k])
        sources.setdefault(k, "estimated")
    pts = {k: centre + radius_at(*kp[k]) * _directions(np.array(kp[k][0]), np.array(kp[k][1]), frame) for k in kp}
    scale = float(np.linalg.norm(pts["nasion"] - pts["menton"]) / _NASION_MENTON)
    if not 0.3 < scale < 3.0:
        raise TemplateError(
            f"the nasion–menton distance is {scale * _NASION_MENTON:.3g} mm (expected 40–360 mm): is the surface in mm?"
        )
    chart = FaceChart(centre, frame, (t0, t1), (e0, e1), (n1, n2), D, float(thickness), kp, scale, mean_r)
    kp = chart.keypoints  # (the chart's own copy, plain floats)
    em, ep = kp["menton"][1], kp["pronasale"][1]
    est = {
        "subnasale": (mid_t, ep - 0.12 * (ep - em)),
        "stomion": (mid_t, ep - 0.33 * (ep - em)),
    }
    i_mid = int(np.argmin(np.abs(th_g - mid_t)))
    notches = _profile_notches(th_g[i_mid], e_g, r_g[i_mid], frame, ep, em)
    for k, v in est.items():
        if k in lm_ang:
            kp[k] = lm_ang[k]
        elif k in notches:
            kp[k] = (mid_t, notches[k])
            sources[k] = "profile"
        else:
            kp[k] = v
            sources[k] = "estimated"
    if "stomion" not in lm_ang and "cheilion_left" in lm_ang and "cheilion_right" in lm_ang:
        a, b = lm_ang["cheilion_left"], lm_ang["cheilion_right"]
        kp["stomion"] = ((a[0] + b[0]) / 2, (a[1] + b[1]) / 2)
    for side, sgn in (("left", 1.0), ("right", -1.0)):
        st = kp["stomion"]
        specs = {
            f"cheilion_{side}": (st, sgn * _MOUTH_HALF_WIDTH * scale, 0.0),
            f"exocanthion_{side}": (kp["nasion"], sgn * _EXOCANTHION[0] * scale, _EXOCANTHION[1] * scale),
            f"endocanthion_{side}": (kp["nasion"], sgn * _ENDOCANTHION[0] * scale, _ENDOCANTHION[1] * scale),
        }
        for k, (p, dx, dy) in specs.items():
            if k in lm_ang:
                kp[k] = lm_ang[k]
            else:
                kp[k] = chart.offset(p, dx, dy)
                sources[k] = "estimated"
    info["landmark_sources"] = sources
    chart.depth_dofs = chart.depth_nodal()

    # ---- host
    host = structured_mesh(chart.phi, shape, dtype=dtype, device=device)
    host.groups["skin"] = host.groups["xi3_1"]
    host.groups["deep"] = host.groups["xi3_0"]
    # Landmarks: material points on the skin (ξ₃ = 1) at their chart position; those outside the region
    # (e.g. the preauricular points) are not part of the model.
    landmarks_out: dict[str, tuple[int, np.ndarray]] = {}
    names = list(dict.fromkeys(list(_CANONICAL) + list(lm_ang)))
    for k in names:
        a = kp.get(k, lm_ang.get(k))
        if a is None:
            continue
        s1, s2 = chart.s_of_angles(a[0], a[1])
        if not (-1e-9 <= s1 <= 1 + 1e-9 and -1e-9 <= s2 <= 1 + 1e-9):
            log.info("landmark %r lies outside the face region; not in the model", k)
            continue
        landmarks_out[k] = _material_point(shape, min(max(s1, 0.0), 1.0), min(max(s2, 0.0), 1.0), 1.0)
    host.markers = [Marker(n, e, xi) for n, (e, xi) in landmarks_out.items()]
    with torch.no_grad():
        info["volume_mm3"] = float(host.volume())
        tt = torch.linspace(t0, t1, 4 * n1 * 4 + 1, dtype=torch.float64)
        ee = torch.linspace(e0, e1, 4 * n2 * 4 + 1, dtype=torch.float64)
        TT, EE = torch.meshgrid(tt, ee, indexing="ij")
        dep = chart.depth(*chart.s_of_angles(TT.reshape(-1), EE.reshape(-1)))
        info["depth_mm"] = [float(dep.min()), float(dep.max())]
        rmin = float(chart.skin_radius(*chart.s_of_angles(TT.reshape(-1), EE.reshape(-1))).min())
    if rmin <= info["depth_mm"][1] + 1.0:
        raise TemplateError(f"the soft tissue ({info['depth_mm'][1]:.1f} mm) is deeper than the chart radius ({rmin:.1f} mm)")
    if check:
        host.check_inverted()

    # ---- muscles
    out_muscles: dict[str, HermiteMesh] = {}
    if muscles:
        lengths = {}
        for spec in _muscle_specs(chart):
            out_muscles[spec.name], lengths[spec.name] = _muscle_mesh(chart, spec, host, shape, dtype, device)
        info["muscle_length_mm"] = lengths
        if check:
            for name, m in out_muscles.items():
                try:
                    m.check_inverted()
                except FacemorphError as exc:
                    raise type(exc)(f"muscle {name!r}: {exc}") from exc
            from .hostmesh import embed_many

            embed_many(host, out_muscles, outside="error")
    model = FaceModel(host, out_muscles, landmarks_out, chart, info)
    log.info("face model: %d host elements, %.0f mm³, skin fit RMS %.3f mm, %d muscles", host.n_elements,
             info["volume_mm3"], info["fit_rms_mm"], len(out_muscles))
    return model


def _angles(centre, frame, p):
    P = (np.asarray(p, dtype=np.float64).reshape(-1, 3) - centre) @ frame.T
    return np.arctan2(P[:, 1], P[:, 0]), np.arctan2(P[:, 2], np.hypot(P[:, 0], P[:, 1])), np.linalg.norm(P, axis=1)


def _nose_azimuth(th: np.ndarray, e: np.ndarray, r: np.ndarray, valid: np.ndarray) -> float:
    """Azimuth of the strongest local protrusion of the ray-cast radius (the nose), 0 when there is none."""
    from scipy.ndimage import gaussian_filter

    m = valid.astype(float)
    rr = np.where(valid, r, 0.0)
    sig = 8.0  # grid steps (degrees)
    sm = gaussian_filter(rr, sig) / np.maximum(gaussian_filter(m, sig), 1e-9)
    prot = np.where(valid & (gaussian_filter(m, sig) > 0.95), r - sm, -np.inf)
    prot[np.abs(th) > 45 * _DEG, :] = -np.inf
    if not np.isfinite(prot).any() or prot.max() < 2.0:
        return 0.0
    i, _ = np.unravel_index(int(np.argmax(prot)), prot.shape)
    return float(th[i])


def _material_point(shape, s1: float, s2: float, s3: float) -> tuple[int, np.ndarray]:
    """Host element index and ξ of grid coordinates s (structured numbering, direction 1 fastest)."""
    n = shape
    idx, xi = [], []
    for s, m in zip((s1, s2, s3), n):
        i = min(int(math.floor(s * m)), m - 1)
        idx.append(i)
        xi.append(s * m - i)
    e = idx[0] + n[0] * (idx[1] + n[1] * idx[2])
    return e, np.asarray(xi, dtype=np.float64)


def fsaverage_face_model(atlas: bool = True, **kw) -> FaceModel:
    """:func:`build_face_model` on MNE's fsaverage head (``mne`` wheel, fetched once into the cache; the
    MRI-derived average scalp, 2,033 vertices, in mm) with its fiducials (nasion, lpa, rpa) as landmarks.

    With ``atlas`` (the default) the other facial landmarks come from a real face registered onto it
    (:func:`facemorph.data.fsaverage_atlas_landmarks`: menpo3d's mean face), not from proportions; their
    ``landmark_sources`` say ``"atlas"``. Keyword arguments go to :func:`build_face_model`; ``landmarks``
    given there win over both.
    """
    from .data import fsaverage_atlas_landmarks, fsaverage_head

    head = fsaverage_head()
    lms = dict(head.fiducials)
    placed: set[str] = set()
    if atlas:
        try:
            a = fsaverage_atlas_landmarks(kw.get("shape", (10, 8, 2)), kw.get("thickness", 12.0))
        except (FacemorphError, OSError) as exc:  # the mean face could not be fetched: proportions, said once
            log.warning("fsaverage's landmarks from proportions (the mean face that places them is unavailable: "
                        "%s)", exc)
            a = {}
        placed = {k for k in a if k not in lms}
        lms.update({k: v for k, v in a.items() if k in placed})
    user = canonical_landmarks(kw.pop("landmarks", None) or {})
    lms.update(user)
    model = build_face_model(head.vertices, head.triangles, landmarks=lms, **kw)
    src = model.info.get("landmark_sources", {})
    for k in placed - set(user):
        if src.get(k) == "given":
            src[k] = "atlas"
    model.info["source"] = "mne fsaverage-head.fif"
    return model


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m facemorph.template OUTDIR``: write the fsaverage face model into OUTDIR."""
    import argparse

    p = argparse.ArgumentParser(prog="python -m facemorph.template", description="Write the fsaverage face model.")
    p.add_argument("outdir", help="output folder (host.exf, muscles/, landmarks.csv, model.json)")
    p.add_argument("--shape", type=int, nargs=3, default=(10, 8, 2), metavar=("N1", "N2", "N3"))
    p.add_argument("--thickness", type=float, default=12.0, help="nominal soft-tissue depth in mm")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        model = fsaverage_face_model(shape=tuple(args.shape), thickness=args.thickness)
    except FacemorphError as exc:
        print(f"error: {exc}")
        return 1
    model.write(args.outdir)
    print(json.dumps(_jsonable(model.summary()), indent=1))
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
