"""ICP on the model surface: the surface of a model (Hermite mesh, triangle mesh, scan, points with normals),
and Open3D's point-to-plane ICP with a robust kernel (imported inside :func:`icp` only)."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ...errors import FacemorphError, require
from ..preprocess import vertex_normals
from .transform import Transform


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
    from ...io.scans import Scan
    from ...mesh import HermiteMesh

    if isinstance(model, HermiteMesh):
        from ...io.meshes import surface_arrays

        if group is None and "skin" in model.groups:
            group = "skin"
        s = surface_arrays(model, group, resolution)
        return s.vertices, vertex_normals(s.vertices, s.triangles)
    if isinstance(model, Scan):
        if model.normals is not None:
            return model.points, model.normals
        if model.faces is not None and model.is_mesh:
            return model.points, vertex_normals(model.points, model.faces)
        raise FacemorphError(f"{model.path or 'model'}: ICP needs model normals; estimate them (facemorph.scan.preprocess)")
    if type(model).__module__.startswith("trimesh") and hasattr(model, "faces"):
        v = np.asarray(model.vertices, dtype=np.float64)
        return v, vertex_normals(v, np.asarray(model.faces, dtype=np.int64))
    if isinstance(model, (tuple, list)) and len(model) == 2:
        p, n = (np.asarray(a, dtype=np.float64) for a in model)
        if p.shape != n.shape or p.ndim != 2 or p.shape[1] != 3:
            raise FacemorphError(f"(points, normals) must both be (M, 3); got {p.shape} and {n.shape}")
        return p, n
    raise FacemorphError(f"cannot take a surface from a {type(model).__name__}")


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
    o3d = require("open3d", "scan", "ICP refinement (facemorph.scan.registration.icp)")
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
