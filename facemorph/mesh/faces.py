"""Faces of a mesh: the external ones, a group's, points on them, and their triangulation (the bodies of
:class:`~facemorph.mesh.HermiteMesh`'s face methods)."""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from ..errors import ConfigError, MeshError
from .parts import Tessellation, face_xi

__all__ = ["external_faces", "face_points", "faces_of", "tessellate"]


def external_faces(mesh) -> np.ndarray:
    """:meth:`HermiteMesh.external_faces`."""
    if mesh.dim == 2:
        return np.stack([np.arange(mesh.n_elements), np.zeros(mesh.n_elements, np.int64)], 1)
    if mesh.dim != 3:
        raise MeshError("external faces need a 2-D or 3-D mesh")
    keys: dict[tuple, list] = {}
    for f in range(1, 7):
        corners = mesh.element_nodes[:, mesh.face_nodes(f)]
        for e in range(mesh.n_elements):
            c = corners[e]
            if len(set(c.tolist())) < 3:
                continue
            keys.setdefault(tuple(sorted(c.tolist())), []).append((e, f))
    ext = [v[0] for v in keys.values() if len(v) == 1]
    ext.sort()
    return np.array(ext, dtype=np.int64).reshape(-1, 2)


def faces_of(mesh, group: str | None = None) -> np.ndarray:
    """:meth:`HermiteMesh.faces_of`."""
    if group is None:
        return mesh.external_faces()
    if group not in mesh.groups:
        raise MeshError(f"no group {group!r}; groups are {sorted(mesh.groups)}")
    faces = mesh.groups[group].faces
    if len(faces) == 0 and mesh.dim == 2 and len(mesh.groups[group].elements):
        els = mesh.groups[group].elements
        faces = np.stack([els, np.zeros_like(els)], 1)
    if len(faces) == 0:
        raise MeshError(f"group {group!r} has no faces")
    return faces


def face_points(mesh, faces: np.ndarray, uv: Tensor) -> tuple[Tensor, Tensor]:
    """:meth:`HermiteMesh.face_points`."""
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 2)
    uv = torch.as_tensor(uv, dtype=mesh.dtype, device=mesh.device)
    n = uv.shape[0]
    if mesh.dim == 2:
        xi = uv.expand(len(faces), n, 2)
    else:
        xi_by_face = torch.stack([face_xi(f, uv) for f in range(1, 7)])  # (6, n, 3)
        xi = xi_by_face[torch.as_tensor(faces[:, 1] - 1, device=mesh.device)]
    el = torch.as_tensor(faces[:, 0], device=mesh.device).repeat_interleave(n)
    return el, xi.reshape(-1, mesh.dim)


def tessellate(mesh, group: str | None = None, resolution: int = 4, faces: np.ndarray | None = None) -> Tessellation:
    """:meth:`HermiteMesh.tessellate`."""
    faces = mesh.faces_of(group) if faces is None else np.asarray(faces, np.int64).reshape(-1, 2)
    r = int(resolution)
    if r < 1:
        raise ConfigError("resolution must be >= 1")
    t = torch.linspace(0, 1, r + 1, dtype=mesh.dtype, device=mesh.device)
    gu, gv = torch.meshgrid(t, t, indexing="xy")  # u fastest
    uv = torch.stack([gu.reshape(-1), gv.reshape(-1)], -1)
    el, xi = mesh.face_points(faces, uv)
    verts = mesh.evaluate(el, xi)
    q = np.arange((r + 1) ** 2).reshape(r + 1, r + 1)  # [v, u]
    a, b, c, d = q[:-1, :-1].ravel(), q[:-1, 1:].ravel(), q[1:, :-1].ravel(), q[1:, 1:].ravel()
    tri1 = np.stack([np.stack([a, b, d], 1), np.stack([a, d, c], 1)], 1).reshape(-1, 3)
    tris = (tri1[None] + (np.arange(len(faces)) * (r + 1) ** 2)[:, None, None]).reshape(-1, 3)
    # Orient triangles outward: (u, v) order is right-handed outward for faces 2, 3, 6 (and 2-D elements).
    flip = np.isin(faces[:, 1], [1, 4, 5])
    tf = tris.reshape(len(faces), -1, 3)
    tf[flip] = tf[flip][..., [0, 2, 1]]
    return Tessellation(verts, tf.reshape(-1, 3), el, torch.as_tensor(faces[:, 1]).repeat_interleave(len(uv)), xi)
