"""Closest points on face groups: :func:`project_to_faces` (exact), :func:`reproject` and the
:class:`SurfaceTracker` (warm-started, for a surface that moved a little)."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor

from ...errors import ConfigError, MeshError
from ...mesh import HermiteMesh
from .basis import (
    default_tol,
    face_coefficients,
    flatten_batch,
    h4_orders,
    hermite_coefficients,
)
from .faces import (
    FaceSet,
    edge_touch,
    edge_walk,
    face_grid,
    finish_projection,
    prepare_faces,
    project_flat,
)
from .newton import face_newton, newton_lean

__all__ = ["SLOW_STEP", "Projection", "SurfaceTracker", "project_to_faces", "reproject"]


class Projection(NamedTuple):
    """Closest points on a face group (:func:`project_to_faces`). ``...`` is the batch shape."""

    elements: Tensor  # (..., N) long: element index of the closest point
    faces: Tensor  # (..., N) long: face number 1..6 (0 for a 2-D mesh: the element itself)
    xi: Tensor  # (..., N, dim) element ξ of the closest point
    uv: Tensor  # (..., N, 2) face coordinates (free ξ directions in increasing order)
    points_on_surface: Tensor  # (..., N, 3) mm
    distance: Tensor  # (..., N) mm
    normal: Tensor  # (..., N, 3) outward unit normal of the face at the closest point
    on_boundary: Tensor  # (..., N) bool: closest point on a free edge of the group (point lies beyond it)
    edge_tangent: Tensor  # (..., N, 3) unit tangent of that free edge; zero off the boundary and at corners


@torch.no_grad()
def project_to_faces(
    mesh: HermiteMesh,
    points: Tensor,
    group: str | None = None,
    faces: np.ndarray | None = None,
    resolution: int = 8,
    max_iter: int = 50,
    tol: float | None = None,
    n_seeds: int = 16,
    max_seeds: int = 256,
    seed: str = "auto",
    start: Projection | None = None,
) -> Projection:
    """Closest points of a face group (or of the external faces) to ``points``.

    Seeds come from a tessellation of the faces (``resolution`` cells per face side) through a KD-tree; each
    seed is refined by a projected (box-bounded) Newton iteration in the face's two free ξ. Other faces
    near the point are solved too unless a distance bound rules them out (see ``n_seeds``), and a minimum
    that lands on a face edge is continued on every group face sharing a node of that edge (neighbours
    across the edge and, at a corner, diagonally), keeping strict improvements. Vectorised over points.

    Args:
        mesh: 2-D or 3-D mesh with parameters ``(..., P, 3)``.
        points: ``(N, 3)`` or ``(..., N, 3)`` mm; the batch shapes of mesh and points broadcast.
        group: name of a face group; ``None`` (and no ``faces``): the mesh's external faces. For a 2-D mesh a
            group's elements are its faces.
        faces: explicit ``(F, 2)`` rows ``(element index, face number)``, overriding ``group``.
        resolution: tessellation cells per face side for the seeds.
        max_iter: Newton iterations per solve.
        tol: convergence tolerance on the ξ step (default ``max(1e-13, 50 eps)``).
        n_seeds, max_seeds: tessellation vertices first examined per point, and the most examined. Besides
            the nearest vertex's face, every face among them that could still hold a closer point is
            solved; a point whose k-th vertex is still too near to rule out the rest asks for 4x more,
            up to ``max_seeds`` (beyond that, far from a crumpled surface, a local minimum may be kept).
        seed: ``"auto"`` (KD-tree on the CPU, torch brute force elsewhere), ``"kdtree"`` or ``"brute"``.
        start: an earlier projection of the same points (e.g. before the mesh moved a little, as between ICP
            rounds): its face and uv start each point's first Newton solve in place of the nearest
            tessellation vertex. The search for closer faces is unchanged, so the result is as exact as
            without it; it only converges in fewer iterations. Rows whose face is not in the group are
            seeded as usual.

    Returns:
        :class:`Projection` with batch shape ``broadcast(mesh batch, points batch)``; ``xi`` is
        ``(..., N, mesh.dim)``; ``faces`` is 1..6 (0 for a 2-D mesh). ``on_boundary`` marks closest
        points on an edge of the group that no other group face shares (the point lies beyond the group).
        ``normal`` is the outward unit normal of the face (for faces 1, 4, 5 the sign of x_u × x_v is
        flipped so that it points out of the element).

    Raises:
        MeshError: a 1-D mesh, an unknown or empty group, bad face rows, points not ``(..., N, 3)`` or a
            batch that does not broadcast.

    Example:
        >>> from facemorph.mesh.builders import box_mesh
        >>> m = box_mesh((1, 1, 1))
        >>> pr = project_to_faces(m, torch.tensor([[0.5, 0.5, 2.0]], dtype=torch.float64))
        >>> pr.distance, pr.faces, pr.normal
        (tensor([1.], dtype=torch.float64), tensor([6]), tensor([[0., 0., 1.]], dtype=torch.float64))
    """
    if seed not in ("auto", "kdtree", "brute"):
        raise ConfigError(f"seed must be 'auto', 'kdtree' or 'brute', got {seed!r}")
    fs = prepare_faces(mesh, group, faces, resolution)
    batch, p, sub, N = flatten_batch(mesh, points)
    tol = default_tol(mesh.dtype) if tol is None else float(tol)
    first = None if start is None else (_rows_of(fs, start, len(p), p.device), start.uv.reshape(-1, 2))
    row, uv, _ = project_flat(fs, p, sub, max(1, int(n_seeds)), seed, max_iter, tol, max(1, int(max_seeds)),
                               start=first)
    el, fn, xi, x, dist, nrm, onb, tan = finish_projection(fs, p, sub, row, uv, tol, mesh.dim)
    sh = (*batch, N)
    return Projection(
        el.reshape(sh), fn.reshape(sh), xi.reshape(*sh, mesh.dim), uv.reshape(*sh, 2), x.reshape(*sh, 3),
        dist.reshape(sh), nrm.reshape(*sh, 3), onb.reshape(sh), tan.reshape(*sh, 3),
    )


def _rows_of(fs: FaceSet, proj: Projection, M: int, device, what: str = "start") -> Tensor:
    """Face-table rows ``(M,)`` of an earlier projection's (element, face); −1 where not in this face set."""
    se, sf_ = proj.elements.reshape(-1).to(device), proj.faces.reshape(-1).to(device)
    if len(se) != M:
        raise MeshError(f"{what} has {len(se)} points, expected {M}")
    keys = torch.as_tensor(fs.faces[:, 0] * 8 + fs.faces[:, 1], device=device)
    want = se * 8 + sf_
    pos = torch.searchsorted(keys, want).clamp(max=len(keys) - 1)
    return torch.where(keys[pos] == want, pos, torch.full_like(pos, -1))


@torch.no_grad()
def reproject(
    mesh: HermiteMesh,
    points: Tensor,
    previous: Projection,
    group: str | None = None,
    faces: np.ndarray | None = None,
    max_iter: int = 50,
    tol: float = 1e-13,
    resolution: int = 4,
) -> Projection:
    """Closest points near an earlier projection of the same points, for a surface that moved a little (the
    fit's inner solve re-projects at every evaluation with it).

    Each point's Newton solve starts on its previous face at its previous ξ; a minimum that lands on an
    edge shared with other faces of the group is continued onto them (as in :func:`project_to_faces`). There
    is no global search: it is exact as long as no point's closest face moves farther than a neighbour of
    its previous one, which :func:`project_to_faces` (with ``start=``) re-establishes between rounds.
    Arguments and result are as for :func:`project_to_faces` (``resolution``: the tessellation that seeds
    the neighbouring faces' solves). The defaults suit a surface that moved by a fraction of an element
    since ``previous``: Newton converges quadratically from there, so ``max_iter = 4`` iterations leave a
    ξ error far below the ``tol`` whose square the distance sees.

    Raises:
        MeshError: bad shapes, or ``previous`` of other points or of faces outside the group.
    """
    fs = prepare_faces(mesh, group, faces, resolution)
    batch, p, sub, N = flatten_batch(mesh, points)
    tol = max(float(tol), default_tol(mesh.dtype))
    row = _rows_of(fs, previous, len(p), p.device, "previous")
    if bool((row < 0).any()):
        raise MeshError("reproject: the earlier projection lies on faces outside this face group")
    F = len(fs.faces)
    uv, d2 = face_newton(fs.Q[sub * F + row], p, previous.uv.reshape(-1, 2).to(p).clamp(0, 1), max_iter, tol)
    edge_walk(fs, p, sub, row, uv, d2, torch.arange(len(p), device=p.device), max_iter, tol)
    el, fn, xi, x, dist, nrm, onb, tan = finish_projection(fs, p, sub, row, uv, tol, mesh.dim)
    sh = (*batch, N)
    return Projection(
        el.reshape(sh), fn.reshape(sh), xi.reshape(*sh, mesh.dim), uv.reshape(*sh, 2), x.reshape(*sh, 3),
        dist.reshape(sh), nrm.reshape(*sh, 3), onb.reshape(sh), tan.reshape(*sh, 3),
    )


SLOW_STEP = 2e-3  # SurfaceTracker: a lean Newton step longer than this (in ξ) is followed by a full solve


class SurfaceTracker:
    """Closest points of fixed data points on a face group whose surface moves a little at a time: a fit's
    inner solve, which re-projects at every evaluation of its point-to-surface data term.

    Starts from an exact projection (``previous``, :func:`project_to_faces`); :meth:`update` takes each
    point's closest point from its last one by up to ``newton`` safeguarded Newton steps on its face (solved
    to convergence where the last was not tiny: the surface moved far since) and continues the
    minima that land on an edge shared with other faces onto them (as :func:`project_to_faces` does). No
    global search: exact while no point's closest face moves farther than a neighbour of its last one.
    :meth:`data_term` is the points' weighted squared distance as a differentiable function of the
    parameters, evaluated through each face's bicubic coefficients (16 basis functions a point, summed
    into one 16 × 16 block per face: its cost does not grow with the points).
    """

    def __init__(self, mesh: HermiteMesh, points: Tensor, previous: Projection, faces: np.ndarray,
                 resolution: int = 4, newton: int = 3) -> None:
        self.mesh = mesh
        self.faces = np.unique(np.asarray(faces, dtype=np.int64).reshape(-1, 2), axis=0)
        self.batch, self.p, self.sub, self.N = flatten_batch(mesh, points)
        fs = prepare_faces(mesh, None, self.faces, resolution)
        self.row = _rows_of(fs, previous, len(self.p), self.p.device, "previous")
        if bool((self.row < 0).any()):
            raise MeshError("the earlier projection lies on faces outside this face group")
        self.uv = previous.uv.reshape(-1, 2).to(self.p).clamp(0, 1)
        self.fs = fs
        self.resolution, self.newton = resolution, newton
        self.tol = default_tol(mesh.dtype)

    def update(self, params: Tensor) -> None:
        """New closest points for the parameters ``params`` ``(..., P, 3)`` (no graph)."""
        with torch.no_grad():
            mesh = self.mesh.with_params(params.detach())
            fs = prepare_faces(mesh, None, self.faces, self.resolution, grid=False)
            F = len(fs.faces)
            Q = fs.Q[self.sub * F + self.row]
            uv, d2, last = newton_lean(Q, self.p, self.uv, self.newton, SLOW_STEP)
            # Newton converges quadratically: after a step of size s the ξ error is ~κ s² (κ ~ 1), so rows whose
            # step was below SLOW_STEP = 2e-3 are within ~4e-6 of their minimum in ξ: the squared distance is
            # stationary there (its error is ~(|x_ξ| e / d)², 1e-8 relative for a 10 mm face and 0.5 mm
            # residual) and the gradient's relative error ~|x_ξ| e / d ~ 1e-4. Rows with a larger step (the
            # surface moved far since their last closest point, e.g. a rejected line-search trial) are solved
            # to convergence.
            slow = torch.nonzero(last > SLOW_STEP).reshape(-1)
            if slow.numel():
                uv[slow], d2[slow] = face_newton(Q[slow], self.p[slow], uv[slow], 50, self.tol)
            touch = torch.nonzero(edge_touch(uv, 10 * self.tol).any(1)).reshape(-1)
            if touch.numel():  # minima on an edge continue on the faces beyond it (seeded by a tessellation)
                S = int(fs.Q.shape[0] // F)
                grid_uv, grid, reach = face_grid(fs.Q, S, F, self.resolution)
                fs = fs._replace(grid_uv=grid_uv, grid=grid, reach=reach)
                edge_walk(fs, self.p, self.sub, self.row, uv, d2, touch, 50, self.tol)
            self.fs, self.uv = fs, uv

    def projection(self) -> Projection:
        """The current closest points as a :class:`Projection`."""
        with torch.no_grad():
            el, fn, xi, x, dist, nrm, onb, tan = finish_projection(self.fs, self.p, self.sub, self.row, self.uv,
                                                                    self.tol, self.mesh.dim)
        sh = (*self.batch, self.N)
        return Projection(
            el.reshape(sh), fn.reshape(sh), xi.reshape(*sh, self.mesh.dim), self.uv.reshape(*sh, 2), x.reshape(*sh, 3),
            dist.reshape(sh), nrm.reshape(*sh, 3), onb.reshape(sh), tan.reshape(*sh, 3),
        )

    def data_term(self, params: Tensor, weights: Tensor) -> Tensor:
        """``Σ_n w_n ‖x(e_n, ξ_n; u) − p_n‖²`` ``(B,)`` at the current closest points, differentiable in
        ``params`` ``(B, P, 3)`` (``weights`` ``(B, N)``). At closest points its gradient at fixed ξ is the
        gradient of the squared distances themselves. The residuals are formed point by point (16 bicubic
        functions each) rather than through expanded normal equations, whose constant ``Σ w ‖p‖²`` would
        cancel against the rest to the digits the line search needs."""
        B = params.shape[0]
        F = len(self.faces)
        C = hermite_coefficients(self.mesh, params)  # (B, E, 4, 4, 4, 3)
        Q = face_coefficients(C, self.faces, self.mesh.dim).reshape(B * F, 16, 3)  # [a_u * 4 + a_v]
        with torch.no_grad():
            pu = h4_orders(self.uv[:, 0], 1)[:, 0]  # (M, 4)
            pv = h4_orders(self.uv[:, 1], 1)[:, 0]
            phi = (pu[:, :, None] * pv[:, None, :]).reshape(-1, 16)
        x = (Q.index_select(0, self.sub * F + self.row) * phi[:, :, None]).sum(1)  # (M, 3)
        r = x - self.p
        return (weights.reshape(-1).to(r) * (r * r).sum(-1)).reshape(B, -1).sum(-1)
