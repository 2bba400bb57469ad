"""The scan -> model similarity :class:`Transform`: applies to points, scans, triangle and Hermite meshes, and
round-trips through JSON."""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from ...errors import FacemorphError, FileFormatError, MeshError, check_shape
from .similarity import as_tensor, axis_angle, similarity_matrix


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
    landmark_rms: float | None = None
    threshold: float | None = None
    icp_fitness: float | None = None
    icp_rmse: float | None = None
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
    def identity(cls) -> Transform:
        return cls(np.eye(4))

    @classmethod
    def from_similarity(cls, scale, rotation, translation, **kw) -> Transform:
        """From s, R ``(3, 3)``, t ``(3,)`` (tensors or arrays)."""
        M = similarity_matrix(as_tensor(scale), as_tensor(rotation), as_tensor(translation))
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

    def inverse(self) -> Transform:
        """The model → scan transform (statistics dropped)."""
        return Transform(np.linalg.inv(self.matrix))

    def compose(self, first: Transform) -> Transform:
        """``self ∘ first``: apply ``first``, then ``self`` (statistics dropped)."""
        return Transform(self.matrix @ first.matrix)

    # ------------------------------------------------------------------ applying
    def apply(self, obj):
        """Apply to points (``(..., 3)`` array or tensor, same type/dtype/device back), a
        :class:`~facemorph.io.scans.Scan`, a ``trimesh.Trimesh``/``PointCloud`` (a copy), or a
        :class:`~facemorph.mesh.HermiteMesh` (value rows s R x + t, derivative rows s R d)."""
        from ...io.scans import Scan
        from ...mesh import HermiteMesh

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
        check_shape("points", p, (..., 3), error=MeshError)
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
            from ...io.atomic import atomic_write_text

            atomic_write_text(path, text)
        return text

    @classmethod
    def from_dict(cls, d: Mapping) -> Transform:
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
    def from_json(cls, source: str | os.PathLike) -> Transform:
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
