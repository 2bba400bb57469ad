"""The exact closest-point search over a face group: seeds from a tessellation, Newton on every face that
could hold a closer point, minima on an edge continued onto the neighbouring faces."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import numpy as np
import torch
from torch import Tensor

from ...errors import ConfigError, MeshError
from ...mesh import HermiteMesh
from .basis import (
    eval_face,
    face_blocks,
    face_coefficients,
    hermite_coefficients,
    mesh_subjects,
)
from .newton import face_newton

__all__ = ["FaceSet", "edge_touch", "edge_walk", "face_grid", "finish_projection", "prepare_faces", "project_flat"]


# Per face number f (0: a 2-D mesh's element itself; 1..6: hex faces), the value of the fixed ξ direction,
# whether x_u × x_v points into the element (faces 1, 4, 5) so that the outward normal needs a flip, and
# where element ξ takes its components from: xi = [u, v, value][_XI_SRC[f]] (u, v: the free directions in
# increasing order, as in ``mesh.face_xi``).
_FIXED_VAL = torch.tensor([0.0, 0.0, 1.0, 0.0, 1.0, 0.0, 1.0])
_FLIP = torch.tensor([False, True, False, False, True, True, False])
_XI_SRC = torch.tensor([[0, 1, 2], [2, 0, 1], [2, 0, 1], [0, 2, 1], [0, 2, 1], [0, 1, 2], [0, 1, 2]])
# Face-local corners (u fastest: (0,0), (1,0), (0,1), (1,1)) of the edges u=0, u=1, v=0, v=1.
_EDGE_CORNERS = np.array([[0, 2], [1, 3], [0, 1], [2, 3]])


# ---------------------------------------------------------------------------------------------- seeding
def _nearest(verts: Tensor, p: Tensor, sub: Tensor, k: int, seed: str) -> tuple[Tensor, Tensor]:
    """The ``k`` nearest of ``verts[sub[i]]`` ``(S, V, 3)`` to every ``p[i]``: indices and distances ``(M, k)``."""
    S, V, _ = verts.shape
    k = min(k, V)
    out = torch.empty(len(p), k, dtype=torch.long, device=p.device)
    dist = torch.empty(len(p), k, dtype=p.dtype, device=p.device)
    kdtree: Callable[[np.ndarray], Any] | None = None  # scipy's cKDTree, where the seed search uses it
    if seed == "kdtree" or (seed == "auto" and p.device.type == "cpu"):
        try:
            from scipy.spatial import cKDTree

            kdtree = cKDTree
        except ImportError:  # pragma: no cover - scipy is a dependency; fall back to brute force
            if seed == "kdtree":
                raise
    for s in range(S):
        sel = torch.nonzero(sub == s).reshape(-1) if S > 1 else torch.arange(len(p), device=p.device)
        if len(sel) == 0:
            continue
        if kdtree is not None:
            tree = kdtree(verts[s].detach().cpu().double().numpy())
            dd, ii = tree.query(p[sel].detach().cpu().double().numpy(), k=k)
            out[sel] = torch.as_tensor(np.asarray(ii, dtype=np.int64).reshape(len(sel), k), device=p.device)
            dist[sel] = torch.as_tensor(np.asarray(dd).reshape(len(sel), k), dtype=p.dtype, device=p.device)
        else:
            step = max(1, (1 << 22) // max(V, 1))
            for a in range(0, len(sel), step):
                ss = sel[a : a + step]
                top = torch.cdist(p[ss], verts[s]).topk(k, dim=1, largest=False)
                out[ss], dist[ss] = top.indices, top.values
    return out, dist


# ---------------------------------------------------------------------------------------------- topology
class _FaceTopology(NamedTuple):
    corners: Tensor  # (F, 4) global node index of each face corner (u fastest)
    node_faces: Tensor  # (n_nodes, V) face rows at each node, −1 padded
    free_edges: Tensor  # (F, 4) bool: edge u=0, u=1, v=0, v=1 is on the group's boundary


def _face_topology(mesh: HermiteMesh, faces: np.ndarray) -> _FaceTopology:
    """Corner nodes, node → face incidence and free (boundary) edges of face rows ``(F, 2)``."""
    if mesh.dim == 2:
        corners = mesh.element_nodes[faces[:, 0]]
    else:
        loc = np.stack([mesh.face_nodes(int(f)) for f in range(1, 7)])  # (6, 4)
        corners = np.take_along_axis(mesh.element_nodes[faces[:, 0]], loc[faces[:, 1] - 1], 1)
    F = len(faces)
    nodes = corners.reshape(-1)
    rows = np.repeat(np.arange(F), 4)
    pairs = np.unique(np.stack([nodes, rows], 1), axis=0)
    n_nodes = max(mesh.n_nodes, int(nodes.max()) + 1 if len(nodes) else 0)
    counts = np.bincount(pairs[:, 0], minlength=n_nodes)
    V = max(int(counts.max()) if len(counts) else 1, 1)
    start = np.concatenate([[0], np.cumsum(counts)[:-1]])
    slot = np.arange(len(pairs)) - start[pairs[:, 0]]
    node_faces = np.full((n_nodes, V), -1, dtype=np.int64)
    node_faces[pairs[:, 0], slot] = pairs[:, 1]
    # An edge is free when no other face of the group has the same (unordered) pair of corner nodes;
    # an edge collapsed to a point (apex) is never a boundary.
    e = corners[:, _EDGE_CORNERS]  # (F, 4, 2)
    key = np.sort(e, -1).reshape(-1, 2)
    _, inv, cnt = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    free = (cnt[inv.reshape(-1)] == 1).reshape(F, 4) & (e[..., 0] != e[..., 1])
    dev = mesh.device
    return _FaceTopology(
        torch.as_tensor(corners, device=dev), torch.as_tensor(node_faces, device=dev), torch.as_tensor(free, device=dev)
    )


_TOPOLOGY_CACHE: dict[tuple, _FaceTopology] = {}


def _cached_topology(mesh: HermiteMesh, faces: np.ndarray) -> _FaceTopology:
    """:func:`_face_topology`, kept for the last few (element nodes, faces, device): a fit re-projects onto
    one face group many times."""
    key = (mesh.element_nodes.shape, mesh.element_nodes.tobytes(), faces.tobytes(), mesh.n_nodes, str(mesh.device))
    topo = _TOPOLOGY_CACHE.get(key)
    if topo is None:
        if len(_TOPOLOGY_CACHE) >= 8:
            _TOPOLOGY_CACHE.pop(next(iter(_TOPOLOGY_CACHE)))
        topo = _TOPOLOGY_CACHE[key] = _face_topology(mesh, faces)
    return topo


def edge_touch(uv: Tensor, eps: float) -> Tensor:
    """``(m, 4)`` bool: uv on the edge u=0, u=1, v=0, v=1."""
    return torch.stack([uv[:, 0] <= eps, uv[:, 0] >= 1 - eps, uv[:, 1] <= eps, uv[:, 1] >= 1 - eps], 1)


# ---------------------------------------------------------------------------------------------- projection
class FaceSet(NamedTuple):
    faces: np.ndarray  # (F, 2)
    Q: Tensor  # (S*F, 12, 4) face blocks (see face_blocks)
    # The seed tessellation (see face_grid); None when prepared with grid=False:
    grid: Tensor | None  # (S, F*R, 3)
    grid_uv: Tensor | None  # (R, 2)
    reach: Tensor | None  # (S*F,) every point of a face is within this distance of one of its grid vertices
    topo: _FaceTopology


def face_grid(Q: Tensor, S: int, F: int, resolution: int) -> tuple[Tensor, Tensor, Tensor]:
    """The seed tessellation of face blocks ``Q`` ``(S·F, 12, 4)``: grid uv ``(R, 2)``, vertices ``(S, F·R, 3)``
    and each face's reach (every point of a face is within it of one of its grid vertices)."""
    r = int(resolution)
    t = torch.linspace(0, 1, r + 1, dtype=Q.dtype, device=Q.device)
    gv, gu = torch.meshgrid(t, t, indexing="ij")
    grid_uv = torch.stack([gu.reshape(-1), gv.reshape(-1)], -1)  # (R, 2), u fastest
    R = len(grid_uv)
    grid = eval_face(Q.repeat_interleave(R, 0), grid_uv.repeat(S * F, 1), 0)[:, 0, 0].reshape(S, F * R, 3)
    # Half the longest cell diagonal bounds the distance from any point of a flat cell to its nearest
    # corner; 0.6 leaves room for curved and skewed cells.
    g = grid.reshape(S * F, r + 1, r + 1, 3)
    diag = torch.maximum((g[:, 1:, 1:] - g[:, :-1, :-1]).norm(dim=-1), (g[:, 1:, :-1] - g[:, :-1, 1:]).norm(dim=-1))
    return grid_uv, grid, 0.6 * diag.reshape(S * F, -1).amax(-1)


def prepare_faces(mesh: HermiteMesh, group, faces, resolution: int, grid: bool = True) -> FaceSet:
    """The face blocks (and, with ``grid``, the seed tessellation) of a face group of every subject."""
    if faces is None:
        faces = mesh.faces_of(group)
    faces = np.unique(np.asarray(faces, dtype=np.int64).reshape(-1, 2), axis=0)
    if len(faces) == 0:
        raise MeshError("no faces to project onto")
    if mesh.dim == 3 and not np.isin(faces[:, 1], np.arange(1, 7)).all():
        raise MeshError("face numbers of a volume mesh must be 1..6")
    if mesh.dim == 2 and not (faces[:, 1] == 0).all():
        raise MeshError("faces of a surface (2-D) mesh are (element, 0) rows")
    if faces[:, 0].min() < 0 or faces[:, 0].max() >= mesh.n_elements:
        raise MeshError(f"face elements out of range [0, {mesh.n_elements})")
    r = int(resolution)
    if r < 1:
        raise ConfigError("resolution must be >= 1")
    C = hermite_coefficients(mesh, mesh_subjects(mesh))  # (S, E, 4, 4[, 4], 3)
    Qs = face_coefficients(C, faces, mesh.dim)  # (S, F, 4, 4, 3)
    S, F = Qs.shape[:2]
    Q = face_blocks(Qs.reshape(S * F, 4, 4, 3))
    grid_uv, grid_v, reach = face_grid(Q, S, F, r) if grid else (None, None, None)
    return FaceSet(faces, Q, grid_v, grid_uv, reach, _cached_topology(mesh, faces))


def project_flat(fs: FaceSet, p: Tensor, sub: Tensor, n_seeds: int, seed: str, max_iter: int, tol: float,
                  max_seeds: int = 256, max_rounds: int = 4,
                  start: tuple[Tensor, Tensor] | None = None) -> tuple[Tensor, Tensor, Tensor]:
    """Closest face row ``(M,)``, uv ``(M, 2)`` and squared distance ``(M,)`` of points ``p`` ``(M, 3)``.

    ``start``: optional first guesses ``(row (M,), uv (M, 2))`` (row −1: none) for the first Newton solve,
    instead of the nearest tessellation vertex; the search for closer faces is the same either way.
    """
    grid_uv, grid, reach = fs.grid_uv, fs.grid, fs.reach
    assert grid_uv is not None and grid is not None and reach is not None, "a FaceSet prepared with grid=False"
    F = len(fs.faces)
    R = len(grid_uv)
    M = len(p)
    dev = p.device
    # 1. Seeds: Newton from the nearest tessellation vertex. Then every other face among the k nearest
    #    vertices that could still hold a closer point (its nearest vertex minus its reach is below the
    #    current distance) is solved from its own nearest vertex. A point is settled when even the k-th
    #    vertex minus the largest reach is farther than its distance (no face outside the list can win);
    #    unsettled points query 4x more vertices, up to max_seeds.
    V = grid.shape[1]
    k = min(max(1, n_seeds), V)
    nn, dv = _nearest(grid, p, sub, k, seed)
    row, uv = nn[:, 0] // R, grid_uv[nn[:, 0] % R]
    if start is not None:
        have = start[0] >= 0
        row = torch.where(have, start[0], row)
        uv = torch.where(have[:, None], start[1].to(uv).clamp(0, 1), uv)
    uv, d2 = face_newton(fs.Q[sub * F + row], p, uv, max_iter, tol)
    scale = p.abs().max() if M else p.new_tensor(1.0)
    tiny = (100 * torch.finfo(p.dtype).eps * (1 + scale)) ** 2
    reach_max = reach.reshape(-1, F).amax(-1)  # (S,)
    act = torch.arange(M, device=dev)
    while act.numel():
        rk = nn // R
        # First occurrence of each face in a row (its nearest vertex): sort by (face, rank).
        order = (rk * rk.shape[1] + torch.arange(rk.shape[1], device=dev)).argsort(1)
        srt = rk.gather(1, order)
        lead = torch.ones_like(srt, dtype=torch.bool)
        lead[:, 1:] = srt[:, 1:] != srt[:, :-1]
        first = torch.zeros_like(lead).scatter_(1, order, lead)
        d_act = d2[act].sqrt()
        cand = first & (rk != row[act, None]) & (dv - reach[sub[act, None] * F + rk] < d_act[:, None])
        pi, kj = torch.nonzero(cand, as_tuple=True)
        if pi.numel():
            pt, prow = act[pi], rk[pi, kj]
            qi = sub[pt] * F + prow
            uvc, d2c = face_newton(fs.Q[qi], p[pt], grid_uv[nn[pi, kj] % R], max_iter, tol)
            Dm = torch.full(rk.shape, float("inf"), dtype=p.dtype, device=dev)
            Dm[pi, kj] = d2c
            Um = torch.zeros(*rk.shape, 2, dtype=p.dtype, device=dev)
            Um[pi, kj] = uvc
            bk = Dm.argmin(1)
            dbest = Dm.gather(1, bk[:, None])[:, 0]
            better = dbest < d2[act] * (1 - 1e-12) - tiny
            upd = act[better]
            row[upd], uv[upd], d2[upd] = rk[better, bk[better]], Um[better, bk[better]], dbest[better]
        # With every vertex listed (k = V) every face that could win has been solved.
        unsettled = (dv[:, -1] - reach_max[sub[act]] < d2[act].sqrt()) & (k < V)
        act = act[unsettled]
        if k >= min(V, max_seeds) or act.numel() == 0:
            break
        k = min(4 * k, V, max_seeds)
        nn, dv = _nearest(grid, p[act], sub[act], k, seed)
    # 2. Edges (points still unsettled after max_seeds): a minimum on a face edge may continue on a
    #    neighbouring face.
    edge_walk(fs, p, sub, row, uv, d2, act, max_iter, tol, max_rounds)
    return row, uv, d2


def edge_walk(fs: FaceSet, p: Tensor, sub: Tensor, row: Tensor, uv: Tensor, d2: Tensor, todo: Tensor,
               max_iter: int, tol: float, max_rounds: int = 4) -> None:
    """Continue minima that land on a face edge onto the neighbouring faces (in place on ``row``, ``uv``,
    ``d2``) for the points ``todo``: every group face that shares a corner node of the touched edge(s)
    (across the edge, or diagonally at a corner) is solved from its own nearest tessellation vertex; strict
    improvements are kept and the points that moved are tried again, ``max_rounds`` times at most."""
    grid_uv, grid = fs.grid_uv, fs.grid
    assert grid_uv is not None and grid is not None, "a FaceSet prepared with grid=False"
    F = len(fs.faces)
    R = len(grid_uv)
    dev = p.device
    scale = p.abs().max() if len(p) else p.new_tensor(1.0)
    tiny = (100 * torch.finfo(p.dtype).eps * (1 + scale)) ** 2
    eps_edge = 10 * tol
    for _ in range(max_rounds):
        if todo.numel() == 0:
            break
        t = edge_touch(uv[todo], eps_edge)
        todo, t = todo[t.any(1)], t[t.any(1)]
        if todo.numel() == 0:
            break
        m = len(todo)
        ct = torch.stack([t[:, 0] | t[:, 2], t[:, 1] | t[:, 2], t[:, 0] | t[:, 3], t[:, 1] | t[:, 3]], 1)
        cand = fs.topo.node_faces[fs.topo.corners[row[todo]]]  # (m, 4, V)
        cand = torch.where(ct[:, :, None], cand, torch.full_like(cand, -1)).reshape(m, -1)
        cand = torch.where(cand == row[todo, None], torch.full_like(cand, -1), cand)
        cand = cand.sort(1, descending=True).values
        dup = torch.zeros_like(cand, dtype=torch.bool)
        dup[:, 1:] = cand[:, 1:] == cand[:, :-1]
        cand = torch.where(dup, torch.full_like(cand, -1), cand).sort(1, descending=True).values
        K = int((cand >= 0).sum(1).max())
        if K == 0:
            break
        cand = cand[:, :K]
        pi, kj = torch.nonzero(cand >= 0, as_tuple=True)
        prow, pt = cand[pi, kj], todo[pi]
        qi = sub[pt] * F + prow
        # Seed on each candidate face: its nearest tessellation vertex (chunked gather of R vertices).
        uvs = torch.empty(len(pt), 2, dtype=p.dtype, device=dev)
        gF = grid.reshape(-1, R, 3)
        step = max(1, (1 << 21) // R)
        for a in range(0, len(pt), step):
            sl = slice(a, a + step)
            dd = ((gF[qi[sl]] - p[pt[sl], None]) ** 2).sum(-1)
            uvs[sl] = grid_uv[dd.argmin(1)]
        uvc, d2c = face_newton(fs.Q[qi], p[pt], uvs, max_iter, tol)
        Dm = torch.full((m, K), float("inf"), dtype=p.dtype, device=dev)
        Dm[pi, kj] = d2c
        Um = torch.zeros(m, K, 2, dtype=p.dtype, device=dev)
        Um[pi, kj] = uvc
        bk = Dm.argmin(1)
        dbest = Dm.gather(1, bk[:, None])[:, 0]
        better = dbest < d2[todo] * (1 - 1e-12) - tiny
        upd = todo[better]
        row[upd] = cand[better, bk[better]]
        uv[upd] = Um[better, bk[better]]
        d2[upd] = dbest[better]
        todo = upd


def finish_projection(fs: FaceSet, p: Tensor, sub: Tensor, row: Tensor, uv: Tensor, tol: float, dim: int):
    """Elements, faces, ξ, points, distances, outward normals, boundary flags and free-edge tangents of flat
    projections."""
    F = len(fs.faces)
    dev = p.device
    Q = fs.Q[sub * F + row]
    D = eval_face(Q, uv, 1)
    x, xu, xv = D[:, 0, 0], D[:, 1, 0], D[:, 0, 1]
    faces_t = torch.as_tensor(fs.faces, device=dev)
    el, fn = faces_t[row, 0], faces_t[row, 1]
    n = torch.linalg.cross(xu, xv, dim=-1)
    nn = n.norm(dim=-1)
    # A collapsed corner or edge (apex) has no tangent plane: take the normal a hair inside the face.
    bad = nn <= 1e-12 * ((xu * xu).sum(-1) + (xv * xv).sum(-1)) + torch.finfo(p.dtype).tiny
    if bool(bad.any()):
        uvb = 0.5 + (uv[bad] - 0.5) * (1 - 1e-6)
        Db = eval_face(Q[bad], uvb, 1)
        n[bad] = torch.linalg.cross(Db[:, 1, 0], Db[:, 0, 1], dim=-1)
        nn = n.norm(dim=-1)
    flip = _FLIP.to(dev)[fn]
    n = torch.where(flip[:, None], -n, n) / nn.clamp_min(torch.finfo(p.dtype).tiny)[:, None]
    if dim == 2:
        xi = uv.clone()
    else:
        const = _FIXED_VAL.to(dtype=p.dtype, device=dev)[fn]
        full = torch.cat([uv, const[:, None]], -1)
        xi = full.gather(1, _XI_SRC.to(dev)[fn])
    te = edge_touch(uv, 10 * tol) & fs.topo.free_edges[row]  # (M, 4): on the free edge u=0, u=1, v=0, v=1
    on_b = te.any(1)
    # Along a free edge u = const the tangent is x_v, along v = const x_u; at a corner of two free edges none.
    on_u, on_v = te[:, :2].any(1), te[:, 2:].any(1)
    tan = torch.where(on_u[:, None], xv, xu) * (on_u ^ on_v)[:, None].to(xu)
    tan = tan / tan.norm(dim=-1, keepdim=True).clamp_min(torch.finfo(p.dtype).tiny)
    return el, fn, xi, x, (x - p).norm(dim=-1), n, on_b, tan
