"""Rigid and similarity registration of a scan to a model: landmarks first, then ICP on the surface.

The pipeline (``DESIGN.md`` §2) takes a scan and its landmarks to the model's frame:

1. **Landmarks.** A weighted Umeyama (1991) fit x′ = s R x + t (:func:`umeyama`, torch, float64, any
   leading batch shape). Wrong landmarks are found by least median of squares over minimal 3-point subsets
   (all of them when there are few, else a seeded random sample; :func:`robust_umeyama`): the best subset
   gives a robust scale σ of the residuals, landmarks beyond ``2.5 σ`` (or a given threshold) are rejected
   and the fit is repeated on the rest until the set is stable.
2. **ICP.** Open3D's point-to-plane ICP with a robust kernel (Tukey or Huber) refines the rotation and
   translation against the model's surface (a Hermite mesh's ``skin`` face group, a triangle mesh, or
   points with normals), optionally restricted to rigid regions: model points within a radius of chosen
   model landmarks (forehead, nose bridge), or an explicit mask. ICP keeps the landmark scale.

The result is a :class:`Transform` (4 × 4 matrix, scan → model) that applies to points, scans, triangle
meshes and Hermite meshes, with per-landmark residuals, the rejected landmarks and the ICP statistics,
and that round-trips through JSON.

torch, numpy and kornia (axis-angle conversions) are the math; Open3D is imported only inside the ICP
functions, so ``import facemorph.registration`` does not load it.
"""

from __future__ import annotations

import itertools
import json
import logging
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping, NamedTuple, Optional, Sequence

import numpy as np
import torch
from torch import Tensor

from .errors import FacemorphError, FileFormatError, require
from .io.landmarks import LandmarkError, match_landmarks
from .landmark_names import IBUG68_RIGID

__all__ = [
    "LandmarkError",
    "Transform",
    "RobustFit",
    "IcpResult",
    "RegistrationOptions",
    "umeyama",
    "robust_umeyama",
    "similarity_matrix",
    "rotation_angle",
    "axis_angle",
    "model_surface",
    "region_mask",
    "icp",
    "register",
    "IBUG68_RIGID",
]

log = logging.getLogger(__name__)


# ---------------------------------------------------------------------------------------------- helpers
def _as_tensor(x, dtype=torch.float64, device=None) -> Tensor:
    if isinstance(x, Tensor):
        return x.to(dtype=dtype, device=device if device is not None else x.device)
    return torch.as_tensor(np.asarray(x, dtype=np.float64), dtype=dtype, device=device)


def similarity_matrix(scale: Tensor, rotation: Tensor, translation: Tensor) -> Tensor:
    """``(..., 4, 4)`` homogeneous matrices of x′ = s R x + t from ``s (...)``, ``R (..., 3, 3)``, ``t (..., 3)``.

    Example:
        >>> M = similarity_matrix(torch.tensor(2.0), torch.eye(3), torch.ones(3))
        >>> M[:3, 3].tolist(), M[0, 0].item()
        ([1.0, 1.0, 1.0], 2.0)
    """
    batch = rotation.shape[:-2]
    M = torch.zeros(*batch, 4, 4, dtype=rotation.dtype, device=rotation.device)
    M[..., :3, :3] = scale[..., None, None] * rotation
    M[..., :3, 3] = translation
    M[..., 3, 3] = 1
    return M


def axis_angle(rotation: Tensor) -> Tensor:
    """Axis-angle vectors ``(..., 3)`` (radians) of rotation matrices ``(..., 3, 3)``, via kornia."""
    kc = require("kornia.geometry.conversions", "scan", "axis-angle conversions")
    R = _as_tensor(rotation)
    flat = R.reshape(-1, 3, 3)
    return kc.rotation_matrix_to_axis_angle(flat.contiguous()).reshape(*R.shape[:-2], 3)


def rotation_angle(R1, R2=None) -> Tensor:
    """The angle (radians) of ``R1ᵀ R2`` (or of ``R1``): the rotation error between two estimates, ``(...)``.

    Computed from the axis-angle vector (kornia) rather than ``acos((tr − 1)/2)``, which loses half the
    digits for small angles.
    """
    R1 = _as_tensor(R1)
    R = R1 if R2 is None else R1.transpose(-1, -2) @ _as_tensor(R2)
    return torch.linalg.vector_norm(axis_angle(R), dim=-1)


# ---------------------------------------------------------------------------------------------- Umeyama
def _umeyama_core(src: Tensor, dst: Tensor, w: Tensor, with_scale: bool):
    """Batched weighted Umeyama; returns s, R, t and the singular values of the weighted, centred source and
    target (for degeneracy checks). ``w`` is normalised to sum 1 along the last axis."""
    w = w / w.sum(-1, keepdim=True)
    mu_s = (w[..., None] * src).sum(-2)
    mu_d = (w[..., None] * dst).sum(-2)
    xs = src - mu_s[..., None, :]
    xd = dst - mu_d[..., None, :]
    cov = (w[..., None] * xd).transpose(-1, -2) @ xs  # (..., 3, 3) Σ w (y - ȳ)(x - x̄)ᵀ
    U, S, Vh = torch.linalg.svd(cov)
    # Reflection guard: D = diag(1, 1, sign det(U Vᵀ)) makes R a proper rotation (Umeyama's eq. 39).
    d = torch.sign(torch.linalg.det(U) * torch.linalg.det(Vh))
    d = torch.where(d == 0, torch.ones_like(d), d)
    D = torch.ones(*d.shape, 3, dtype=src.dtype, device=src.device)
    D[..., 2] = d
    R = (U * D[..., None, :]) @ Vh
    var_s = (w * (xs * xs).sum(-1)).sum(-1)
    if with_scale:
        s = (S * D).sum(-1) / var_s.clamp_min(torch.finfo(src.dtype).tiny)
    else:
        s = torch.ones_like(var_s)
    t = mu_d - s[..., None] * (R @ mu_s[..., None])[..., 0]
    sw = w[..., None].sqrt()
    return s, R, t, torch.linalg.svdvals(sw * xs), torch.linalg.svdvals(sw * xd)


def umeyama(
    src,
    dst,
    weights=None,
    with_scale: bool = True,
    collinear_tol: float = 1e-3,
    names: Sequence[str] | None = None,
) -> tuple[Tensor, Tensor, Tensor]:
    """Weighted least-squares similarity (or rigid) transform from ``src`` to ``dst`` (Umeyama 1991).

    Minimises Σ_i w_i ‖s R x_i + t − y_i‖² over s > 0, R ∈ SO(3), t.

    Args:
        src, dst: ``(..., N, 3)`` corresponding points (any leading batch shape; float64 is used).
        weights: ``(..., N)`` non-negative weights (default: all 1).
        with_scale: estimate s (similarity); otherwise s = 1 (rigid).
        collinear_tol: refuse point sets whose second singular value (the RMS spread off the best line) is
            below ``collinear_tol`` times the first: the rotation about that line is then undetermined.
        names: landmark names, for the messages.

    Returns:
        ``s (...)``, ``R (..., 3, 3)``, ``t (..., 3)``, float64 tensors.

    Raises:
        LandmarkError: fewer than 3 points (with non-zero weight), NaN or infinite coordinates or weights,
            collinear or coincident points.

    Example:
        >>> x = torch.tensor([[0., 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=torch.float64)
        >>> s, R, t = umeyama(x, 2 * x + 1)
        >>> round(float(s), 12), [round(v, 12) for v in t.tolist()]
        (2.0, [1.0, 1.0, 1.0])
    """
    src = _as_tensor(src)
    dst = _as_tensor(dst, device=src.device)
    if src.shape != dst.shape or src.dim() < 2 or src.shape[-1] != 3:
        raise LandmarkError(f"src and dst must both have shape (..., N, 3); got {tuple(src.shape)} and {tuple(dst.shape)}")
    n = src.shape[-2]
    names = list(names) if names is not None else [str(i) for i in range(n)]
    w = torch.ones(src.shape[:-1], dtype=src.dtype, device=src.device) if weights is None else _as_tensor(weights, device=src.device)
    w = w.expand(src.shape[:-1])
    bad = ~(torch.isfinite(src).all(-1) & torch.isfinite(dst).all(-1) & torch.isfinite(w))
    if bad.any():
        idx = sorted(set(torch.nonzero(bad)[:, -1].tolist()))
        raise LandmarkError(f"landmarks with NaN or infinite coordinates or weights: {', '.join(names[i] for i in idx)}",
                            [names[i] for i in idx])
    if (w < 0).any():
        raise LandmarkError("landmark weights must be non-negative")
    used = (w > 0).sum(-1)
    if n < 3 or (used < 3).any():
        raise LandmarkError(f"a similarity needs at least 3 landmarks; got {int(used.min()) if n else 0}", names)
    s, R, t, sv_src, sv_dst = _umeyama_core(src, dst, w, with_scale)
    for what, vals in (("scan", sv_src), ("model", sv_dst)):
        ratio = vals[..., 1] / vals[..., 0].clamp_min(torch.finfo(src.dtype).tiny)
        if (vals[..., 0] <= 0).any():
            raise LandmarkError(f"the {what} landmarks all coincide: no transform is determined", names)
        if (ratio < collinear_tol).any():
            raise LandmarkError(
                f"the {what} landmarks are (nearly) collinear: singular values "
                f"{vals.reshape(-1, 3)[0].tolist()} (ratio {float(ratio.min()):.3g} < {collinear_tol:g}); the rotation "
                "about their line is undetermined. Add landmarks off that line",
                names,
            )
    return s, R, t


class RobustFit(NamedTuple):
    """Result of :func:`robust_umeyama`."""

    scale: Tensor  # ()
    rotation: Tensor  # (3, 3)
    translation: Tensor  # (3,)
    inliers: Tensor  # (N,) bool
    residuals: Tensor  # (N,) ‖s R x + t − y‖ (mm) for every landmark under the final fit
    threshold: float  # the rejection threshold used (mm)
    sigma: float  # the robust residual scale from the best minimal subset (mm)
    hypotheses: int  # minimal subsets scored


def _triples(n: int, max_hypotheses: int, gen: torch.Generator) -> Tensor:
    total = math.comb(n, 3)
    if total <= max_hypotheses:
        return torch.tensor(list(itertools.combinations(range(n), 3)), dtype=torch.long)
    # Random distinct triples: argsort of random keys gives a random permutation per row.
    keys = torch.rand(max_hypotheses, n, generator=gen)
    return keys.argsort(-1)[:, :3]


def robust_umeyama(
    src,
    dst,
    weights=None,
    with_scale: bool = True,
    threshold: float | None = None,
    min_threshold: float = 0.5,
    max_hypotheses: int = 20000,
    seed: int = 0,
    collinear_tol: float = 1e-3,
    names: Sequence[str] | None = None,
    chunk: int = 8192,
) -> RobustFit:
    """A similarity (or rigid) fit that rejects wrong correspondences (least median of squares + refit).

    Every 3-landmark subset (or ``max_hypotheses`` random ones, seeded) gives a transform, batched through
    :func:`umeyama`'s core; the one with the least median squared residual over all landmarks wins. Its
    residual scale σ = 1.4826 (1 + 5/(N − 3)) √median r² (Rousseeuw & Leroy) sets the threshold
    ``max(2.5 σ, min_threshold)`` unless ``threshold`` (mm) is given; landmarks beyond it are rejected and
    the weighted fit is repeated on the others until the inlier set is stable. With fewer than 5 landmarks
    nothing can be rejected reliably and this is a plain fit.

    Args:
        src, dst: ``(N, 3)`` scan and model landmarks.
        weights: ``(N,)`` weights for the refits.
        with_scale, collinear_tol, names: as in :func:`umeyama`.
        threshold: fixed rejection threshold in mm (default: from σ).
        min_threshold: floor of the σ-based threshold (mm), so exact data reject nothing.
        max_hypotheses: enumerate all C(N, 3) subsets up to this many, else sample this many.
        seed: for the sampled subsets.
        chunk: hypotheses per batch (bounds memory).

    Raises:
        LandmarkError: as :func:`umeyama`, or fewer than 3 inliers left.
    """
    src = _as_tensor(src)
    dst = _as_tensor(dst, device=src.device)
    if src.dim() != 2:
        raise LandmarkError(f"robust_umeyama takes (N, 3) landmarks, got {tuple(src.shape)}")
    n = src.shape[0]
    names = list(names) if names is not None else [str(i) for i in range(n)]
    w = torch.ones(n, dtype=src.dtype, device=src.device) if weights is None else _as_tensor(weights, device=src.device)
    s, R, t = umeyama(src, dst, w, with_scale, collinear_tol, names)  # validates the whole set

    def resid(s, R, t):
        return torch.linalg.vector_norm(s[..., None, None] * (src @ R.transpose(-1, -2)) + t[..., None, :] - dst, dim=-1)

    if n < 5:
        r = resid(s, R, t)
        return RobustFit(s, R, t, torch.ones(n, dtype=torch.bool), r, math.inf, float("nan"), 0)

    gen = torch.Generator().manual_seed(int(seed))
    tri = _triples(n, max_hypotheses, gen).to(src.device)
    best_cost, best = math.inf, None
    ones3 = torch.ones(3, dtype=src.dtype, device=src.device)
    for c0 in range(0, len(tri), chunk):
        idx = tri[c0 : c0 + chunk]
        hs, hR, ht, sv, S = _umeyama_core(src[idx], dst[idx], ones3.expand(len(idx), 3), with_scale)
        ok = (sv[:, 1] > collinear_tol * sv[:, 0]) & (S[:, 1] > collinear_tol * S[:, 0]) & (hs > 0)
        r2 = resid(hs, hR, ht).square()  # (H, N)
        med = r2.median(dim=-1).values  # torch's median: the lower of the two middle values
        med = torch.where(ok, med, torch.full_like(med, math.inf))
        k = int(torch.argmin(med))
        if float(med[k]) < best_cost:
            best_cost, best = float(med[k]), (hs[k], hR[k], ht[k])
    if best is None or not math.isfinite(best_cost):
        raise LandmarkError("every 3-landmark subset is degenerate (collinear); add landmarks off a line", names)
    sigma = 1.4826 * (1 + 5 / (n - 3)) * math.sqrt(best_cost)
    tau = float(threshold) if threshold is not None else max(2.5 * sigma, float(min_threshold))
    inl = resid(*best) < tau
    for _ in range(20):
        if int(inl.sum()) < 3:
            raise LandmarkError(
                f"only {int(inl.sum())} landmarks lie within {tau:.3g} mm of the best fit; too few to register",
                [nm for nm, i in zip(names, inl.tolist()) if not i],
            )
        s, R, t = umeyama(src[inl], dst[inl], w[inl], with_scale, collinear_tol, [nm for nm, i in zip(names, inl.tolist()) if i])
        r = resid(s, R, t)
        new = r < tau
        if torch.equal(new, inl):
            break
        inl = new
    return RobustFit(s, R, t, inl, r, tau, sigma, int(len(tri)))


# ---------------------------------------------------------------------------------------------- Transform
def _json_float(x: float | None):
    return None if x is None or not math.isfinite(float(x)) else float(x)


@dataclass(frozen=True, eq=False)
class Transform:
    """A similarity transform x′ = s R x + t taking scan coordinates to model coordinates (mm).

    Attributes:
        matrix: ``(4, 4)`` float64 homogeneous matrix (scan → model).
        names: the landmarks used (model names, matched), in order.
        residuals: ``{name: ‖T(x_scan) − x_model‖}`` (mm) for every matched landmark under this transform.
        rejected: landmarks left out as wrong by the robust fit.
        landmark_rms: RMS residual over the landmarks not rejected (mm).
        threshold: the rejection threshold (mm), if a robust fit was made.
        icp_fitness: Open3D's fitness (fraction of scan points with a correspondence), if ICP ran.
        icp_rmse: Open3D's inlier RMSE (mm), if ICP ran.
        stages: what each stage gave (e.g. ``{"landmarks": {...}, "icp": {...}}``).
    """

    matrix: np.ndarray
    names: tuple = ()
    residuals: dict = field(default_factory=dict)
    rejected: tuple = ()
    landmark_rms: Optional[float] = None
    threshold: Optional[float] = None
    icp_fitness: Optional[float] = None
    icp_rmse: Optional[float] = None
    stages: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        M = np.asarray(self.matrix.detach().cpu().numpy() if isinstance(self.matrix, Tensor) else self.matrix, dtype=np.float64)
        if M.shape != (4, 4) or not np.isfinite(M).all():
            raise FacemorphError(f"a transform matrix must be a finite 4 x 4 array, got shape {M.shape}")
        if not np.allclose(M[3], [0, 0, 0, 1]):
            raise FacemorphError(f"the last row of a similarity matrix must be [0, 0, 0, 1], got {M[3].tolist()}")
        object.__setattr__(self, "matrix", M)
        object.__setattr__(self, "names", tuple(self.names))
        object.__setattr__(self, "rejected", tuple(self.rejected))

    # ------------------------------------------------------------------ parts
    @classmethod
    def identity(cls) -> "Transform":
        return cls(np.eye(4))

    @classmethod
    def from_similarity(cls, scale, rotation, translation, **kw) -> "Transform":
        """From s, R ``(3, 3)``, t ``(3,)`` (tensors or arrays)."""
        M = similarity_matrix(_as_tensor(scale), _as_tensor(rotation), _as_tensor(translation))
        return cls(M.cpu().numpy(), **kw)

    @property
    def linear(self) -> np.ndarray:
        """``s R`` ``(3, 3)``."""
        return self.matrix[:3, :3]

    @property
    def scale(self) -> float:
        """s = det(s R)^(1/3)."""
        return float(np.cbrt(np.linalg.det(self.linear)))

    @property
    def rotation(self) -> np.ndarray:
        """R ``(3, 3)``."""
        return self.linear / self.scale

    @property
    def translation(self) -> np.ndarray:
        """t ``(3,)`` (mm)."""
        return self.matrix[:3, 3].copy()

    @property
    def axis_angle(self) -> np.ndarray:
        """R as an axis-angle vector ``(3,)`` (radians; kornia)."""
        return axis_angle(torch.as_tensor(self.rotation)).numpy()

    @property
    def angle_deg(self) -> float:
        """The rotation angle in degrees."""
        return float(np.degrees(np.linalg.norm(self.axis_angle)))

    def inverse(self) -> "Transform":
        """The model → scan transform (statistics dropped)."""
        return Transform(np.linalg.inv(self.matrix))

    def compose(self, first: "Transform") -> "Transform":
        """``self ∘ first``: apply ``first``, then ``self`` (statistics dropped)."""
        return Transform(self.matrix @ first.matrix)

    # ------------------------------------------------------------------ applying
    def apply(self, obj):
        """Apply to points (``(..., 3)`` array or tensor, same type/dtype/device back), a
        :class:`~facemorph.io.scans.Scan`, a ``trimesh.Trimesh``/``PointCloud`` (a copy), or a
        :class:`~facemorph.mesh.HermiteMesh` (value rows s R x + t, derivative rows s R d)."""
        from .io.scans import Scan
        from .mesh import HermiteMesh

        if isinstance(obj, Scan):
            return self.apply_scan(obj)
        if isinstance(obj, HermiteMesh):
            return self.apply_mesh(obj)
        if type(obj).__module__.startswith("trimesh"):
            return self.apply_trimesh(obj)
        return self.apply_points(obj)

    def apply_points(self, points):
        """x′ = s R x + t on ``(..., 3)`` points (numpy → numpy float64; torch → torch, same dtype/device)."""
        if isinstance(points, Tensor):
            M = torch.as_tensor(self.matrix, dtype=points.dtype, device=points.device)
            return points @ M[:3, :3].T + M[:3, 3]
        p = np.asarray(points, dtype=np.float64)
        if p.shape[-1:] != (3,):
            raise FacemorphError(f"points must have shape (..., 3), got {p.shape}")
        return p @ self.linear.T + self.matrix[:3, 3]

    def apply_vectors(self, vectors):
        """Rotate direction vectors (normals) by R (no scale, no translation); unit vectors stay unit."""
        if isinstance(vectors, Tensor):
            return vectors @ torch.as_tensor(self.rotation, dtype=vectors.dtype, device=vectors.device).T
        return np.asarray(vectors, dtype=np.float64) @ self.rotation.T

    def apply_scan(self, scan):
        """The scan moved into the model frame: points transformed, normals rotated, faces and colours kept."""
        return scan.replace(
            points=self.apply_points(scan.points),
            normals=None if scan.normals is None else self.apply_vectors(scan.normals),
        )

    def apply_trimesh(self, tm):
        """A transformed copy of a trimesh object."""
        out = tm.copy()
        out.apply_transform(self.matrix)
        return out

    def apply_mesh(self, mesh):
        """A Hermite mesh with transformed parameters: value rows (label 0) s R x + t, derivative rows s R d.

        Every nodal derivative is a tangent, so the linear part alone carries it; the element DOF map
        (versions, scale factors, general maps) is unchanged.
        """
        u = mesh.params
        A = torch.as_tensor(self.linear, dtype=u.dtype, device=u.device)
        b = torch.as_tensor(self.matrix[:3, 3], dtype=u.dtype, device=u.device)
        is_value = torch.as_tensor(mesh.param_label == 0, device=u.device)[:, None]
        new = u @ A.T + torch.where(is_value, b, torch.zeros_like(b))
        return mesh.with_params(new)

    # ------------------------------------------------------------------ JSON
    def to_dict(self) -> dict:
        """A JSON-ready dict: ``matrix`` (scan → model), ``scale``, ``rotation``, ``translation``, ``axis_angle``,
        ``angle_deg``, ``residuals``, ``rejected``, ``landmarks``, ``landmark_rms``, ``threshold``,
        ``icp`` {``fitness``, ``rmse``}, ``stages``."""
        return {
            "matrix": self.matrix.tolist(),
            "direction": "scan -> model",
            "units": "mm",
            "scale": self.scale,
            "rotation": self.rotation.tolist(),
            "translation": self.translation.tolist(),
            "axis_angle": self.axis_angle.tolist(),
            "angle_deg": self.angle_deg,
            "landmarks": list(self.names),
            "residuals": {k: _json_float(v) for k, v in self.residuals.items()},
            "rejected": list(self.rejected),
            "landmark_rms": _json_float(self.landmark_rms),
            "threshold": _json_float(self.threshold),
            "icp": {"fitness": _json_float(self.icp_fitness), "rmse": _json_float(self.icp_rmse)},
            "stages": _jsonable(self.stages),
        }

    def to_json(self, path: str | os.PathLike | None = None, indent: int = 1) -> str:
        """The JSON text of :meth:`to_dict`; written atomically to ``path`` when given."""
        text = json.dumps(self.to_dict(), indent=indent, allow_nan=False) + "\n"
        if path is not None:
            from .io.atomic import atomic_write_text

            atomic_write_text(path, text)
        return text

    @classmethod
    def from_dict(cls, d: Mapping) -> "Transform":
        icp = d.get("icp") or {}
        return cls(
            np.asarray(d["matrix"], dtype=np.float64),
            names=tuple(d.get("landmarks", ())),
            residuals={k: (math.nan if v is None else float(v)) for k, v in (d.get("residuals") or {}).items()},
            rejected=tuple(d.get("rejected", ())),
            landmark_rms=d.get("landmark_rms"),
            threshold=d.get("threshold"),
            icp_fitness=icp.get("fitness"),
            icp_rmse=icp.get("rmse"),
            stages=d.get("stages") or {},
        )

    @classmethod
    def from_json(cls, source: str | os.PathLike) -> "Transform":
        """From JSON text or a file written by :meth:`to_json`.

        Raises:
            FileFormatError: malformed JSON or no 4 × 4 ``matrix``.
        """
        s = str(source)
        is_text = s.lstrip().startswith("{")
        where = "<json>" if is_text else s
        try:
            text = s if is_text else Path(s).read_text(encoding="utf-8")
            d = json.loads(text)
            return cls.from_dict(d)
        except json.JSONDecodeError as exc:
            raise FileFormatError(where, exc.lineno, f"invalid JSON: {exc.msg}") from None
        except (KeyError, TypeError, ValueError, FacemorphError) as exc:
            raise FileFormatError(where, None, f"not a transform: {exc}") from None

    def __repr__(self) -> str:
        extra = f", landmark RMS {self.landmark_rms:.3g} mm" if self.landmark_rms is not None else ""
        rej = f", rejected {list(self.rejected)}" if self.rejected else ""
        icp = f", ICP fitness {self.icp_fitness:.3g} rmse {self.icp_rmse:.3g} mm" if self.icp_fitness is not None else ""
        return f"Transform(scale {self.scale:.6g}, rotation {self.angle_deg:.4g} deg, t {np.round(self.translation, 4).tolist()}{extra}{rej}{icp})"


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, (np.floating, float)):
        return _json_float(float(x))
    if isinstance(x, np.integer):
        return int(x)
    return x


# ---------------------------------------------------------------------------------------------- surfaces
def model_surface(model, group: str | None = None, resolution: int = 6) -> tuple[np.ndarray, np.ndarray]:
    """Points ``(M, 3)`` and unit normals ``(M, 3)`` of a model surface, for ICP.

    ``model`` is a :class:`~facemorph.mesh.HermiteMesh` (its ``group`` face group, default ``skin`` when the
    mesh has one, else the external faces, tessellated at ``resolution``), a ``trimesh.Trimesh``, a
    :class:`~facemorph.io.scans.Scan` (its normals, or normals from its triangles), or a ``(points,
    normals)`` pair.

    Raises:
        FacemorphError: a model without normals (a bare point cloud).
    """
    from .io.scans import Scan
    from .mesh import HermiteMesh
    from .scan import vertex_normals as _vertex_normals

    if isinstance(model, HermiteMesh):
        from .io.meshes import surface_arrays

        if group is None and "skin" in model.groups:
            group = "skin"
        s = surface_arrays(model, group, resolution)
        return s.vertices, _vertex_normals(s.vertices, s.triangles)
    if isinstance(model, Scan):
        if model.normals is not None:
            return model.points, model.normals
        if model.is_mesh:
            return model.points, _vertex_normals(model.points, model.faces)
        raise FacemorphError(f"{model.path or 'model'}: ICP needs model normals; estimate them (facemorph.scan.preprocess)")
    if type(model).__module__.startswith("trimesh") and hasattr(model, "faces"):
        v = np.asarray(model.vertices, dtype=np.float64)
        return v, _vertex_normals(v, np.asarray(model.faces, dtype=np.int64))
    if isinstance(model, (tuple, list)) and len(model) == 2:
        p, n = (np.asarray(a, dtype=np.float64) for a in model)
        if p.shape != n.shape or p.ndim != 2 or p.shape[1] != 3:
            raise FacemorphError(f"(points, normals) must both be (M, 3); got {p.shape} and {n.shape}")
        return p, n
    raise FacemorphError(f"cannot take a surface from a {type(model).__name__}")


def region_mask(points: np.ndarray, centres: np.ndarray, radius: float) -> np.ndarray:
    """``(M,)`` bool: points within ``radius`` mm of any of ``centres`` ``(K, 3)`` (a rigid region)."""
    from scipy.spatial import cKDTree

    c = np.asarray(centres, dtype=np.float64).reshape(-1, 3)
    if not len(c):
        return np.zeros(len(points), dtype=bool)
    d, _ = cKDTree(c).query(points, k=1)
    return d <= radius


# ---------------------------------------------------------------------------------------------- ICP
class IcpResult(NamedTuple):
    """Result of :func:`icp`."""

    matrix: np.ndarray  # (4, 4) the refined scan -> model transform (init included)
    fitness: float  # fraction of source points with a correspondence within max_distance
    rmse: float  # RMS of the correspondence distances (mm)
    correspondences: int


def icp(
    source: np.ndarray,
    target: np.ndarray,
    target_normals: np.ndarray,
    init: np.ndarray | Transform | None = None,
    max_distance: float = 5.0,
    kernel: str = "tukey",
    kernel_k: float | None = None,
    max_iterations: int = 50,
    relative_fitness: float = 1e-8,
    relative_rmse: float = 1e-8,
) -> IcpResult:
    """Point-to-plane ICP (Open3D) with a robust kernel, refining ``init`` (scan → model).

    The similarity ``init`` is applied to the source first and Open3D refines a rigid correction, so the
    scale of ``init`` is kept: T = T_icp ∘ init.

    Args:
        source: ``(N, 3)`` scan points (scan frame); target, target_normals: ``(M, 3)`` model surface.
        init: initial transform (default identity).
        max_distance: correspondence distance cut-off (mm).
        kernel: ``"tukey"``, ``"huber"`` or ``"none"``; ``kernel_k`` its scale (mm; default max_distance/2).
        max_iterations, relative_fitness, relative_rmse: Open3D's convergence criteria.

    Raises:
        FacemorphError: empty inputs, an unknown kernel, or no correspondences at all.
    """
    o3d = require("open3d", "scan", "ICP refinement (facemorph.registration.icp)")
    reg = o3d.pipelines.registration
    T0 = np.eye(4) if init is None else (init.matrix if isinstance(init, Transform) else np.asarray(init, np.float64))
    src = np.asarray(source, dtype=np.float64) @ T0[:3, :3].T + T0[:3, 3]
    if not len(src) or not len(target):
        raise FacemorphError("ICP needs scan points and model surface points; one of them is empty")
    k = float(kernel_k) if kernel_k is not None else max_distance / 2
    losses = {"tukey": lambda: reg.TukeyLoss(k=k), "huber": lambda: reg.HuberLoss(k=k), "none": lambda: reg.L2Loss()}
    if kernel not in losses:
        raise FacemorphError(f"unknown ICP kernel {kernel!r}; use one of {sorted(losses)}")
    ps = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(src))
    pt = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(target, dtype=np.float64)))
    pt.normals = o3d.utility.Vector3dVector(np.asarray(target_normals, dtype=np.float64))
    res = reg.registration_icp(
        ps,
        pt,
        float(max_distance),
        np.eye(4),
        reg.TransformationEstimationPointToPlane(losses[kernel]()),
        reg.ICPConvergenceCriteria(relative_fitness=relative_fitness, relative_rmse=relative_rmse, max_iteration=int(max_iterations)),
    )
    ncorr = len(np.asarray(res.correspondence_set))
    if ncorr == 0:
        raise FacemorphError(
            f"ICP found no scan point within {max_distance:g} mm of the model surface: the landmark alignment is "
            "off, or the scan and model are not in the same units"
        )
    return IcpResult(np.asarray(res.transformation) @ T0, float(res.fitness), float(res.inlier_rmse), ncorr)


# ---------------------------------------------------------------------------------------------- the pipeline
@dataclass(frozen=True)
class RegistrationOptions:
    """How :func:`register` works (all lengths in mm).

    Attributes:
        scale: similarity (True) or rigid (False) landmark fit.
        robust: reject wrong landmarks (:func:`robust_umeyama`); otherwise a plain :func:`umeyama` fit.
        threshold: fixed rejection threshold (default: 2.5 σ of the best minimal subset, at least
            ``min_threshold``).
        min_threshold, max_hypotheses, seed, collinear_tol: see :func:`robust_umeyama`.
        spread_tol: the landmarks kept must spread off a line by this fraction of their extent (the ratio of
            the second to the first singular value of their centred positions) for the similarity to be
            well fixed; below it (four eye corners, once the nose and mouth are rejected) the landmark fit is
            refined by ICP on the surface when a model and scan points are given, else refused.
        strict_names: a scan landmark that the model lacks is an error (else it is left out).
        max_rms_ratio: the landmarks must correspond: after the landmark fit, their RMS residual (over those
            kept) may be at most this fraction of the model landmarks' RMS distance from their centroid (the
            face's size in landmarks). Beyond it (wrong names, another landmark order, a mirrored set) the
            registration is refused with the worst landmarks named, rather than passed on to a fit. Measured
            on the fsaverage model: james and two face templates 0.1–0.15 (~5 mm over a ~40 mm spread);
            james's landmarks named in their file's order instead of iBUG-68's 0.82 (that fit inverted
            elements).
        surface_tolerance: a scan landmark is a point of the skin: one farther than this (mm) from the scan's
            surface (its triangles, or the local plane of a point cloud) is left out of the registration and
            the fit as misplaced, and reported with its distance. ``None`` turns the test off. Landmarks
            picked on james.obj lie within 0.14 mm of it (the face templates' are vertices: 0); a landmark
            moved 15 mm in a random direction leaves a face's surface by more than 2 mm three times in four
            (one moved along the skin is caught by no distance: :mod:`facemorph.fit`'s robust loss is what
            remains). When more than half of them are off, the landmarks are not this scan's (another frame
            or units) and the registration is refused.
        icp: refine by ICP when a model surface is given.
        icp_max_distance, icp_kernel, icp_kernel_k, icp_max_iterations: see :func:`icp`.
        icp_region: model landmark names whose neighbourhoods (``icp_region_radius``) form the rigid region
            ICP uses, on the model surface and on the (aligned) scan; empty: the whole surface.
        surface_group, surface_resolution: the Hermite-mesh face group and tessellation for ICP.
    """

    scale: bool = True
    robust: bool = True
    threshold: float | None = None
    min_threshold: float = 0.5
    max_hypotheses: int = 20000
    seed: int = 0
    collinear_tol: float = 1e-3
    spread_tol: float = 0.15
    strict_names: bool = True
    max_rms_ratio: float = 0.35
    surface_tolerance: float | None = 2.0
    icp: bool = True
    icp_max_distance: float = 5.0
    icp_kernel: str = "tukey"
    icp_kernel_k: float | None = None
    icp_max_iterations: int = 50
    icp_region: tuple = ()
    icp_region_radius: float = 30.0
    surface_group: str | None = None
    surface_resolution: int = 6

    def __post_init__(self) -> None:
        def finite(name: str, v, strict: bool, optional: bool = False) -> None:
            if v is None and optional:
                return
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0 or (strict and v == 0):
                raise ValueError(f"{name} must be a finite number {'> 0' if strict else '>= 0'}"
                                 f"{' (or null)' if optional else ''}, got {v!r}")

        finite("threshold", self.threshold, True, optional=True)
        finite("icp_kernel_k", self.icp_kernel_k, True, optional=True)
        finite("surface_tolerance", self.surface_tolerance, True, optional=True)
        for name in ("min_threshold", "collinear_tol", "max_rms_ratio"):
            finite(name, getattr(self, name), False)
        for name in ("icp_max_distance", "icp_region_radius"):
            finite(name, getattr(self, name), True)
        if not 0.0 <= self.spread_tol <= 1.0:
            raise ValueError(f"spread_tol must be in [0, 1], got {self.spread_tol!r}")
        for name in ("max_hypotheses", "icp_max_iterations", "surface_resolution"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)!r}")
        if self.icp_kernel not in ("tukey", "huber", "none"):
            raise ValueError(f"icp_kernel must be tukey, huber or none, got {self.icp_kernel!r}")


def _points_of(scan) -> np.ndarray:
    from .io.scans import Scan

    if isinstance(scan, Scan):
        return scan.points
    return np.asarray(scan, dtype=np.float64).reshape(-1, 3)


def register(
    scan,
    scan_landmarks: Mapping[str, np.ndarray],
    model_landmarks: Mapping[str, np.ndarray],
    model=None,
    mapping: Mapping[str, str] | None = None,
    weights: Mapping[str, float] | None = None,
    options: RegistrationOptions = RegistrationOptions(),
    target_mask: np.ndarray | None = None,
) -> Transform:
    """Register a scan to a model: robust landmark similarity, then (optionally) ICP on the surface.

    Args:
        scan: a :class:`~facemorph.io.scans.Scan` or ``(N, 3)`` points (used by ICP only).
        scan_landmarks, model_landmarks: ``{name: (3,)}`` (mm).
        model: the model surface for ICP (see :func:`model_surface`); ``None`` skips ICP.
        mapping: ``{scan_name: model_name}``.
        weights: optional per-landmark weights (model names).
        options: :class:`RegistrationOptions`.
        target_mask: optional ``(M,)`` bool over the model surface points: the rigid region for ICP
            (overrides ``options.icp_region``).

    Returns:
        a :class:`Transform` (scan → model) with residuals under the final transform, the rejected
        landmarks, ICP statistics and, in ``stages``, what the landmark stage alone gave.

    Raises:
        LandmarkError: too few, unmatched, collinear or NaN landmarks (names listed).
        FacemorphError: ICP failures (no correspondences) and bad model surfaces.
    """
    o = options
    names, src, dst = match_landmarks(scan_landmarks, model_landmarks, mapping, strict=o.strict_names)
    w = None if weights is None else np.array([float(weights.get(k, 1.0)) for k in names])
    on, off = _on_scan(scan, names, src, o.surface_tolerance)
    sub = [k for k, i in zip(names, on) if i]
    if o.robust:
        fit = robust_umeyama(src[on], dst[on], None if w is None else w[on], o.scale, o.threshold, o.min_threshold,
                             o.max_hypotheses, o.seed, o.collinear_tol, sub)
        s, R, t = fit.scale, fit.rotation, fit.translation
        inl = on.copy()
        inl[on] = fit.inliers.cpu().numpy()
        thr = None if not math.isfinite(fit.threshold) else fit.threshold
        sigma = fit.sigma
    else:
        s, R, t = umeyama(src[on], dst[on], None if w is None else w[on], o.scale, o.collinear_tol, sub)
        inl, thr, sigma = on.copy(), None, float("nan")
    T_lm = Transform.from_similarity(s, R, t)
    rejected = tuple(k for k, i in zip(names, inl) if not i)
    if len(rejected) > len(off):
        log.info("rejected landmarks (beyond %.3g mm): %s", thr, ", ".join(k for k in rejected if k not in off))
    kept = np.asarray(dst)[np.asarray(inl, dtype=bool)]
    sv = np.linalg.svd(kept - kept.mean(0), compute_uv=False) if len(kept) >= 2 else np.zeros(3)
    spread = float(sv[1] / sv[0]) if len(sv) > 1 and sv[0] > 0 else 0.0
    force_icp = False
    if spread < o.spread_tol:
        kept_names = [k for k, i in zip(names, inl) if i]
        what = (f"the {len(kept_names)} landmarks kept ({', '.join(kept_names)}) lie nearly on a line (spread "
                f"{spread:.3g} < spread_tol {o.spread_tol:g}{'; rejected: ' + ', '.join(rejected) if rejected else ''})")
        if model is None or scan is None:
            raise LandmarkError(f"{what}: they do not fix a similarity; add landmarks off that line (nose tip, "
                                "mouth corners, chin) or register by ICP with a model surface", kept_names)
        log.warning("%s: refining the registration by ICP on the surface", what)
        force_icp = True

    def lm_stats(T: Transform):
        r = np.linalg.norm(T.apply_points(src) - dst, axis=1)
        return r, float(np.sqrt(np.mean(r[inl] ** 2)))

    r_lm, rms_lm = lm_stats(T_lm)
    size = float(np.sqrt(np.mean(np.sum((kept - kept.mean(0)) ** 2, axis=1)))) if len(kept) else 0.0
    if o.max_rms_ratio > 0 and size > 0 and rms_lm > o.max_rms_ratio * size:
        worst = sorted(((float(v), k) for k, v, i in zip(names, r_lm, inl) if i), reverse=True)[:4]
        raise LandmarkError(
            f"the landmarks do not correspond: after the best {'similarity' if o.scale else 'rigid'} fit their RMS "
            f"residual is {rms_lm:.3g} mm, {rms_lm / size:.2f} of their spread ({size:.3g} mm RMS from their "
            f"centroid; max_rms_ratio {o.max_rms_ratio:g}); worst: "
            + ", ".join(f"{k} {v:.3g} mm" for v, k in worst)
            + ". Are the names (or the landmark order, e.g. iBUG-68) and the left/right sides the model's?",
            [k for _, k in worst])
    stages = {
        "landmarks": {
            "matrix": T_lm.matrix.tolist(),
            "rms": rms_lm,
            "residuals": {k: float(v) for k, v in zip(names, r_lm)},
            "sigma": sigma,
            "threshold": thr,
        }
    }
    T = T_lm
    fitness = rmse = None
    if o.icp and model is not None and scan is None:
        log.info("no scan points given: ICP skipped")
    if (o.icp or force_icp) and model is not None and scan is not None:
        pts, nrm = model_surface(model, o.surface_group, o.surface_resolution)
        source = _points_of(scan)
        if target_mask is not None:
            m = np.asarray(target_mask, dtype=bool)
            if m.shape != (len(pts),):
                raise FacemorphError(f"target_mask has shape {m.shape}; the model surface has {len(pts)} points")
            pts, nrm = pts[m], nrm[m]
        elif o.icp_region:
            missing = [k for k in o.icp_region if k not in model_landmarks]
            if missing:
                raise LandmarkError(f"ICP region landmarks not among the model landmarks: {', '.join(missing)}", missing)
            centres = np.stack([np.asarray(model_landmarks[k], np.float64) for k in o.icp_region])
            m = region_mask(pts, centres, o.icp_region_radius)
            pts, nrm = pts[m], nrm[m]
            source = source[region_mask(T_lm.apply_points(source), centres, o.icp_region_radius + o.icp_max_distance)]
            if not len(pts) or not len(source):
                raise FacemorphError(
                    f"the ICP region ({', '.join(o.icp_region)}, radius {o.icp_region_radius:g} mm) holds no model or "
                    "scan points"
                )
        res = icp(
            source, pts, nrm, T_lm, o.icp_max_distance, o.icp_kernel, o.icp_kernel_k, o.icp_max_iterations
        )
        T = Transform(res.matrix)
        fitness, rmse = res.fitness, res.rmse
        r_icp, rms_icp = lm_stats(T)
        stages["icp"] = {
            "fitness": fitness,
            "rmse": rmse,
            "correspondences": res.correspondences,
            "source_points": int(len(source)),
            "target_points": int(len(pts)),
            "landmark_rms": rms_icp,
        }
        if rms_icp > 2 * rms_lm + o.icp_max_distance:
            log.warning(
                "ICP moved the landmarks away from their model positions (RMS %.3g mm -> %.3g mm): check the "
                "surface overlap and ICP region", rms_lm, rms_icp
            )
    r, rms = lm_stats(T)
    return Transform(
        T.matrix,
        names=tuple(names),
        residuals={k: float(v) for k, v in zip(names, r)},
        rejected=rejected,
        landmark_rms=rms,
        threshold=thr,
        icp_fitness=fitness,
        icp_rmse=rmse,
        stages={**stages, "spread": spread, "icp_forced": force_icp, "off_surface": off},
    )


def _on_scan(scan, names: Sequence[str], src: np.ndarray, tol: float | None) -> tuple[np.ndarray, dict]:
    """Which scan landmarks ``src`` lie within ``tol`` mm of the scan's surface (all when there is no scan or
    no tolerance), and the distances of those that do not (see ``RegistrationOptions.surface_tolerance``)."""
    on = np.ones(len(names), dtype=bool)
    if tol is None or scan is None:
        return on, {}
    from .io.scans import Scan
    from .scan import surface_distance

    sc = scan if isinstance(scan, Scan) else Scan(_points_of(scan))
    if sc.n_points < 3:
        return on, {}
    d = surface_distance(src, sc)
    on = d <= tol
    off = {k: float(v) for k, v, i in zip(names, d, on) if not i}
    listed = ", ".join(f"{k} {v:.3g} mm" for k, v in sorted(off.items(), key=lambda kv: -kv[1]))
    if 2 * len(off) > len(names):
        raise LandmarkError(
            f"{len(off)} of {len(names)} scan landmarks lie more than surface_tolerance {tol:g} mm from the scan's "
            f"surface ({listed[:300]}): are they this scan's, in its frame and units?", list(off))
    if off:
        log.warning("scan landmarks off the scan's surface (more than %g mm), left out: %s", tol, listed)
    return on, off
