"""Scan preprocessing (Open3D): crop, boundary trimming, voxel downsampling, outlier removal, normals.

:func:`preprocess` runs the steps a :class:`PreprocessOptions` turns on, in a fixed order, and reports each
(points in, points out) as a :class:`StepReport`. Open3D is imported inside the functions that use it. The
steps, their order and options: ``docs/scans.md#preprocessing-facemorphscan``.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from ..errors import FacemorphError, require
from ..io.scans import Scan, read_scan

__all__ = [
    "PreprocessOptions",
    "Scan",
    "StepReport",
    "boundary_edges",
    "distance_to_boundary",
    "estimate_normals",
    "orient_normals",
    "preprocess",
    "read_scan",
    "region_mask",
    "surface_distance",
    "vertex_normals",
]

log = logging.getLogger(__name__)


class StepReport(NamedTuple):
    """One preprocessing step: its name, points before and after, and what it did."""

    step: str
    points_in: int
    points_out: int
    detail: str = ""

    def __str__(self) -> str:
        return f"{self.step}: {self.points_in} -> {self.points_out} points" + (f" ({self.detail})" if self.detail else "")


@dataclass(frozen=True)
class PreprocessOptions:
    """Which preprocessing steps run, and how (lengths in mm). ``None`` turns a step off.

    Attributes:
        crop_box: ``((xmin, ymin, zmin), (xmax, ymax, zmax))``.
        crop_sphere: ``((cx, cy, cz), radius)``.
        landmark_radius: keep points within this distance of the landmarks passed to :func:`preprocess`.
        boundary_distance: drop points within this distance of the open boundary.
        boundary_radius, boundary_max_nn, boundary_angle: Open3D's boundary detection for point clouds
            (search radius, neighbours, angle threshold in degrees).
        voxel_size: voxel-grid downsampling edge.
        statistical_neighbors, statistical_std_ratio: statistical outlier removal (``k``, ratio).
        radius_min_points, radius_radius: radius outlier removal.
        normals: estimate/orient normals at the end.
        recompute_normals: estimate even when the scan has normals.
        normal_radius, normal_max_nn: Open3D's hybrid search for normal estimation.
        orient: ``"centroid"``, ``"viewpoint"``, ``"tangent"`` or ``"none"``.
        viewpoint: the point normals face towards with ``orient="viewpoint"``.
        tangent_k: neighbours for ``orient="tangent"``.
    """

    crop_box: tuple | None = None
    crop_sphere: tuple | None = None
    landmark_radius: float | None = None
    boundary_distance: float | None = None
    boundary_radius: float = 5.0
    boundary_max_nn: int = 30
    boundary_angle: float = 90.0
    voxel_size: float | None = None
    statistical_neighbors: int | None = None
    statistical_std_ratio: float = 2.0
    radius_min_points: int | None = None
    radius_radius: float = 5.0
    normals: bool = True
    recompute_normals: bool = False
    normal_radius: float = 5.0
    normal_max_nn: int = 30
    orient: str = "centroid"
    viewpoint: tuple = (0.0, 0.0, 1000.0)
    tangent_k: int = 15

    def __post_init__(self) -> None:
        if self.orient not in ("centroid", "viewpoint", "tangent", "none"):
            raise FacemorphError(f"orient must be 'centroid', 'viewpoint', 'tangent' or 'none', got {self.orient!r}")
        for name in ("landmark_radius", "boundary_distance", "voxel_size"):
            v = getattr(self, name)
            if v is not None and not v > 0:
                raise FacemorphError(f"{name} must be positive, got {v}")


# ---------------------------------------------------------------------------------------------- geometry
def boundary_edges(faces: np.ndarray) -> np.ndarray:
    """``(B, 2)`` vertex pairs of the edges that belong to exactly one triangle."""
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    e = np.sort(e, axis=1)
    uniq, counts = np.unique(e, axis=0, return_counts=True)
    return uniq[counts == 1]


def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ab = b - a
    t = np.einsum("ij,ij->i", p - a, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-300)
    q = a + np.clip(t, 0.0, 1.0)[:, None] * ab
    return np.linalg.norm(p - q, axis=1)


def distance_to_boundary(points: np.ndarray, faces: np.ndarray, cutoff: float) -> np.ndarray:
    """``(N,)`` exact distance from each point to the mesh's boundary edges, ``inf`` beyond ``cutoff``
    (and everywhere when the mesh is closed)."""
    from scipy.spatial import cKDTree

    pts = np.asarray(points, dtype=np.float64)
    be = boundary_edges(faces)
    out = np.full(len(pts), np.inf)
    if not len(be):
        return out
    a, b = pts[be[:, 0]], pts[be[:, 1]]
    mid = 0.5 * (a + b)
    half = 0.5 * float(np.linalg.norm(b - a, axis=1).max())
    # Any segment within `cutoff` of p has its midpoint within cutoff + half its length.
    lists = cKDTree(mid).query_ball_point(pts, cutoff + half)
    counts = np.fromiter((len(x) for x in lists), dtype=np.int64, count=len(pts))
    if counts.sum() == 0:
        return out
    pi = np.repeat(np.arange(len(pts)), counts)
    si = np.fromiter((j for x in lists for j in x), dtype=np.int64, count=int(counts.sum()))
    d = _segment_distance(pts[pi], a[si], b[si])
    np.minimum.at(out, pi, d)
    out[out > cutoff] = np.inf
    return out


def vertex_normals(points: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals ``(N, 3)`` of a triangle mesh (zero for unused vertices)."""
    v = np.asarray(points, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    vn = np.zeros_like(v)
    for k in range(3):
        np.add.at(vn, f[:, k], fn)
    n = np.linalg.norm(vn, axis=1, keepdims=True)
    return vn / np.where(n > 0, n, 1.0)


def region_mask(points: np.ndarray, centres: np.ndarray, radius: float) -> np.ndarray:
    """``(M,)`` bool: points within ``radius`` mm of any of ``centres`` ``(K, 3)`` (a rigid region)."""
    from scipy.spatial import cKDTree

    c = np.asarray(centres, dtype=np.float64).reshape(-1, 3)
    if not len(c):
        return np.zeros(len(points), dtype=bool)
    d, _ = cKDTree(c).query(points, k=1)
    return d <= radius


def surface_distance(query: np.ndarray, scan: Scan, k: int = 8) -> np.ndarray:
    """Distance (mm) ``(M,)`` of each of the points ``query`` ``(M, 3)`` from the scan's surface: to the
    closest point of its triangles for a mesh; for a point cloud, to its nearest point or to the plane through
    its ``k`` nearest points (least squares), whichever is nearer (a cloud's spacing would otherwise count as
    distance)."""
    q = np.asarray(query, dtype=np.float64).reshape(-1, 3)
    if not len(q):
        return np.zeros(0)
    if scan.is_mesh:
        import trimesh

        tm = trimesh.Trimesh(scan.points, scan.faces, process=False)
        return np.asarray(trimesh.proximity.closest_point(tm, q)[1], dtype=np.float64)
    from scipy.spatial import cKDTree

    k = max(1, min(int(k), scan.n_points))
    dist, idx = cKDTree(scan.points).query(q, k=k)
    nearest = np.asarray(dist, dtype=np.float64).reshape(len(q), k)[:, 0]
    if k < 3:
        return nearest
    nb = scan.points[np.asarray(idx).reshape(len(q), k)]  # (M, k, 3)
    c = nb.mean(axis=1)
    _, _, vt = np.linalg.svd(nb - c[:, None], full_matrices=False)
    return np.minimum(nearest, np.abs(np.einsum("mj,mj->m", q - c, vt[:, -1])))


def orient_normals(points: np.ndarray, normals: np.ndarray, mode: str = "centroid", viewpoint=None) -> np.ndarray:
    """Flip normals per point: ``"centroid"`` away from the centroid, ``"viewpoint"`` towards ``viewpoint``."""
    p = np.asarray(points, dtype=np.float64)
    n = np.asarray(normals, dtype=np.float64).copy()
    if mode == "centroid":
        d = p - p.mean(axis=0)
    elif mode == "viewpoint":
        d = np.asarray(viewpoint, dtype=np.float64).reshape(1, 3) - p
    else:
        raise FacemorphError(f"unknown orientation {mode!r}")
    flip = np.einsum("ij,ij->i", n, d) < 0
    n[flip] *= -1
    return n


def estimate_normals(points: np.ndarray, radius: float = 5.0, max_nn: int = 30) -> np.ndarray:
    """Unoriented unit normals ``(N, 3)`` by local PCA (Open3D, hybrid radius / k-NN search)."""
    o3d = require("open3d", "scan", "normal estimation")
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=float(radius), max_nn=int(max_nn)))
    return np.asarray(pc.normals).copy()


# ---------------------------------------------------------------------------------------------- pipeline
def preprocess(
    scan: Scan,
    options: PreprocessOptions = PreprocessOptions(),
    landmarks: Mapping[str, np.ndarray] | np.ndarray | None = None,
) -> tuple[Scan, list[StepReport]]:
    """Run the preprocessing steps that ``options`` turns on (see the module notes for the order).

    Args:
        scan: the scan (mm).
        options: :class:`PreprocessOptions`.
        landmarks: ``{name: (3,)}`` or ``(K, 3)``, for ``landmark_radius`` cropping.

    Returns:
        the processed scan and one :class:`StepReport` per step that ran.

    Raises:
        FacemorphError: a step leaves no points (naming it), landmark cropping without landmarks.
    """
    where = scan.path or "scan"
    report: list[StepReport] = []
    for name, run in _enabled_steps(options, landmarks, where):
        new, detail = run(scan)
        report.append(StepReport(name, scan.n_points, new.n_points, detail))
        log.info("%s: %s", where, report[-1])
        if new.n_points == 0:
            raise FacemorphError(f"{where}: preprocessing step {name!r} removed every point ({detail})")
        scan = new
    return scan, report


def _enabled_steps(o: PreprocessOptions, landmarks, where: str) -> list[tuple[str, Callable[[Scan], tuple[Scan, str]]]]:
    """The steps ``o`` turns on, in the module notes' order: ``(name, scan -> (new scan, detail))``."""
    steps = [
        ("crop_box", o.crop_box is not None, lambda s: _crop_box(s, o)),
        ("crop_sphere", o.crop_sphere is not None, lambda s: _crop_sphere(s, o)),
        ("crop_landmarks", o.landmark_radius is not None, lambda s: _crop_landmarks(s, o, landmarks, where)),
        ("boundary", o.boundary_distance is not None, lambda s: _trim_boundary(s, o)),
        ("voxel", o.voxel_size is not None, lambda s: _voxel_down(s, o)),
        ("statistical_outliers", o.statistical_neighbors is not None, lambda s: _statistical_outliers(s, o)),
        ("radius_outliers", o.radius_min_points is not None, lambda s: _radius_outliers(s, o)),
        ("normals", bool(o.normals), lambda s: _normals(s, o)),
    ]
    return [(name, run) for name, on, run in steps if on]


def _crop_box(scan: Scan, o: PreprocessOptions) -> tuple[Scan, str]:
    assert o.crop_box is not None  # the step runs only when it is set (_enabled_steps)
    lo, hi = (np.asarray(v, dtype=np.float64).reshape(3) for v in o.crop_box)
    keep = np.asarray(((scan.points >= lo) & (scan.points <= hi)).all(axis=1))
    return scan.select(keep), f"box {lo.tolist()} .. {hi.tolist()}"


def _crop_sphere(scan: Scan, o: PreprocessOptions) -> tuple[Scan, str]:
    assert o.crop_sphere is not None  # the step runs only when it is set (_enabled_steps)
    c, r = np.asarray(o.crop_sphere[0], dtype=np.float64).reshape(3), float(o.crop_sphere[1])
    keep = np.linalg.norm(scan.points - c, axis=1) <= r
    return scan.select(keep), f"centre {c.tolist()}, radius {r:g}"


def _crop_landmarks(scan: Scan, o: PreprocessOptions, landmarks, where: str) -> tuple[Scan, str]:
    if landmarks is None:
        raise FacemorphError(f"{where}: landmark_radius cropping needs landmarks")
    lm = np.stack(list(landmarks.values())) if isinstance(landmarks, Mapping) else np.asarray(landmarks, np.float64)
    lm = lm.reshape(-1, 3)
    lm = lm[np.isfinite(lm).all(axis=1)]
    assert o.landmark_radius is not None  # the step runs only when it is set (_enabled_steps)
    keep = region_mask(scan.points, lm, o.landmark_radius)
    return scan.select(keep), f"within {o.landmark_radius:g} mm of {len(lm)} landmarks"


def _trim_boundary(scan: Scan, o: PreprocessOptions) -> tuple[Scan, str]:
    assert o.boundary_distance is not None  # the step runs only when it is set (_enabled_steps)
    if scan.faces is not None and scan.is_mesh:
        d = distance_to_boundary(scan.points, scan.faces, o.boundary_distance)
        nb = len(boundary_edges(scan.faces))
        keep = ~(d <= o.boundary_distance)
        return scan.select(keep), f"{nb} boundary edges, distance {o.boundary_distance:g} mm"
    keep, nb = _cloud_boundary_keep(scan, o)
    return scan.select(keep), f"{nb} boundary points (Open3D), distance {o.boundary_distance:g} mm"


def _voxel_down(scan: Scan, o: PreprocessOptions) -> tuple[Scan, str]:
    assert o.voxel_size is not None  # the step runs only when it is set (_enabled_steps)
    pc = scan.to_open3d()
    down = pc.voxel_down_sample(float(o.voxel_size))
    new = Scan(
        np.asarray(down.points),
        np.asarray(down.normals) if scan.normals is not None and down.has_normals() else None,
        np.asarray(down.colors) if scan.colors is not None and down.has_colors() else None,
        None,
        scan.path,
        scan.units,
        scan.scale,
    )
    if new.normals is not None:
        nn = np.linalg.norm(new.normals, axis=1, keepdims=True)
        new = new.replace(normals=new.normals / np.where(nn > 0, nn, 1.0))
    return new, f"voxel {o.voxel_size:g} mm" + ("; triangles dropped" if scan.is_mesh else "")


def _statistical_outliers(scan: Scan, o: PreprocessOptions) -> tuple[Scan, str]:
    assert o.statistical_neighbors is not None  # the step runs only when it is set (_enabled_steps)
    _, idx = scan.to_open3d().remove_statistical_outlier(int(o.statistical_neighbors), float(o.statistical_std_ratio))
    detail = f"k {o.statistical_neighbors}, std ratio {o.statistical_std_ratio:g}"
    return scan.select(np.asarray(idx, dtype=np.int64)), detail


def _radius_outliers(scan: Scan, o: PreprocessOptions) -> tuple[Scan, str]:
    assert o.radius_min_points is not None  # the step runs only when it is set (_enabled_steps)
    _, idx = scan.to_open3d().remove_radius_outlier(int(o.radius_min_points), float(o.radius_radius))
    detail = f"at least {o.radius_min_points} neighbours within {o.radius_radius:g} mm"
    return scan.select(np.asarray(idx, dtype=np.int64)), detail


def _cloud_boundary_keep(scan: Scan, o: PreprocessOptions) -> tuple[np.ndarray, int]:
    o3d = require("open3d", "scan", "boundary detection for point clouds")
    from scipy.spatial import cKDTree

    pts = scan.points
    normals = scan.normals if scan.normals is not None else estimate_normals(pts, o.normal_radius, o.normal_max_nn)
    tpc = o3d.t.geometry.PointCloud(o3d.core.Tensor(pts))
    tpc.point.normals = o3d.core.Tensor(normals)
    _, mask = tpc.compute_boundary_points(float(o.boundary_radius), int(o.boundary_max_nn), float(o.boundary_angle))
    is_b = mask.numpy().astype(bool)
    if not is_b.any():
        return np.ones(len(pts), dtype=bool), 0
    d, _ = cKDTree(pts[is_b]).query(pts, k=1)
    return d > o.boundary_distance, int(is_b.sum())


def _normals(scan: Scan, o: PreprocessOptions) -> tuple[Scan, str]:
    if scan.normals is not None and not o.recompute_normals:
        n, how = scan.normals, "kept the scan's normals"
    elif scan.faces is not None and scan.is_mesh:
        n, how = vertex_normals(scan.points, scan.faces), "area-weighted vertex normals from the triangles"
        bad = np.linalg.norm(n, axis=1) == 0
        if bad.any():  # vertices used by no triangle: fall back to PCA there
            n[bad] = estimate_normals(scan.points, o.normal_radius, o.normal_max_nn)[bad]
    else:
        n, how = estimate_normals(scan.points, o.normal_radius, o.normal_max_nn), (
            f"estimated (radius {o.normal_radius:g} mm, max {o.normal_max_nn} neighbours)"
        )
    if o.orient == "centroid":
        if scan.is_mesh and how.startswith("area"):
            # Triangle winding already orients the normals consistently; flip them all if most point inwards.
            if np.einsum("ij,ij->i", n, scan.points - scan.points.mean(0)).mean() < 0:
                n = -n
            how += ", winding kept, outward on average"
        else:
            n = orient_normals(scan.points, n, "centroid")
            how += ", oriented away from the centroid"
    elif o.orient == "viewpoint":
        n = orient_normals(scan.points, n, "viewpoint", o.viewpoint)
        how += f", oriented towards {list(o.viewpoint)}"
    elif o.orient == "tangent":
        o3d = require("open3d", "scan", "normal orientation")
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(scan.points))
        pc.normals = o3d.utility.Vector3dVector(n)
        try:
            pc.orient_normals_consistent_tangent_plane(int(o.tangent_k))
        except RuntimeError as exc:  # Open3D's Qhull step fails on degenerate (e.g. cospherical) input
            raise FacemorphError(
                f"{scan.path or 'scan'}: consistent tangent-plane orientation failed ({str(exc).splitlines()[0]}); "
                "use orient='centroid' or 'viewpoint'"
            ) from exc
        n = np.asarray(pc.normals).copy()
        if np.einsum("ij,ij->i", n, scan.points - scan.points.mean(0)).mean() < 0:
            n = -n
        how += f", consistent tangent planes (k {o.tangent_k}), outward on average"
    return scan.replace(normals=n), how
