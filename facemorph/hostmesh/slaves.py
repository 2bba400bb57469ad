"""What a host can carry (a mesh, points, a triangle surface) and the structure of its parameter rows."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor

from ..errors import MeshError, check_shape
from ..mesh import HermiteMesh, hermite

__all__ = ["Rows", "Slave", "TriangleSurface", "as_slave", "point_names"]


class TriangleSurface(NamedTuple):
    """A triangle mesh carried by the host: vertices ``(..., V, 3)``, faces ``(T, 3)``, unit normals or None."""

    vertices: Tensor
    faces: object
    normals: Tensor | None = None


Slave = HermiteMesh | Tensor | TriangleSurface | tuple


class Rows(NamedTuple):
    """Structure of a slave's parameter rows: their embedded point, label, and lower-order rows."""

    point: np.ndarray  # (R,) index of the embedded point (position row) each row belongs to
    label: np.ndarray  # (R,) label bitmask k
    sub: np.ndarray  # (R, 8) row of label b ⊂ k (same node; version v, else 1) for b = 1..7; -1 if none
    pos_rows: np.ndarray  # (N,) row of each embedded point's position


def _mesh_rows(slave: HermiteMesh) -> Rows:
    """Resolve every slave parameter row's point and lower-order rows (versions: same, else version 1)."""
    node, label, version = slave.param_node, slave.param_label, slave.param_version
    if np.any(label < 0) or np.any(label > 7):
        raise MeshError("slave parameter labels must be 0..7")
    V = int(version.max()) + 1 if len(version) else 1
    keys = (node * 8 + label) * V + version
    order = np.argsort(keys, kind="stable")
    skeys = keys[order]
    if len(skeys) > 1 and np.any(skeys[1:] == skeys[:-1]):
        raise MeshError("slave has duplicate (node, label, version) parameter rows")

    def lookup(n: np.ndarray, k: np.ndarray | int, v: np.ndarray) -> np.ndarray:
        res = np.full(len(n), -1, dtype=np.int64)
        for vv in (v, np.ones_like(v)):
            q = (n * 8 + k) * V + vv
            pos = np.searchsorted(skeys, q).clip(0, max(len(skeys) - 1, 0))
            hit = (res < 0) & (skeys[pos] == q) if len(skeys) else np.zeros(len(n), bool)
            res[hit] = order[pos[hit]]
        return res

    pos_rows = np.nonzero(label == 0)[0]
    point_of_row = np.full(slave.n_params, -1, dtype=np.int64)
    point_of_row[pos_rows] = np.arange(len(pos_rows))
    prow = lookup(node, 0, version)
    if np.any(prow < 0):
        bad = np.unique(slave.node_ids[node[prow < 0]])
        raise MeshError(f"slave node(s) {bad[:10].tolist()} have derivative rows but no position (value) row")
    sub = np.full((slave.n_params, 8), -1, dtype=np.int64)
    for b in range(1, 8):
        need = (label & b) == b
        need &= label != b
        if not need.any():
            continue
        r = np.nonzero(need)[0]
        sub[r, b] = lookup(node[r], b, version[r])
        missing = r[sub[r, b] < 0]
        if len(missing):
            i = missing[0]
            raise MeshError(
                f"slave node {int(slave.node_ids[node[i]])}: {hermite.LABEL_NAMES[label[i]]} (version "
                f"{int(version[i])}) needs {hermite.LABEL_NAMES[b]}, which the node lacks"
            )
    sub[np.arange(slave.n_params), label] = np.arange(slave.n_params)
    return Rows(point_of_row[prow], label.copy(), sub, pos_rows)


def _point_rows(n: int) -> Rows:
    return Rows(np.arange(n), np.zeros(n, np.int64), np.full((n, 8), -1, np.int64), np.arange(n))


def as_slave(slave: Slave, host_ref: HermiteMesh):
    """Normalise a slave to (kind, object, points (N, 3), rows structure, reference rows (R, 3))."""
    dt, dev = host_ref.dtype, host_ref.device
    if isinstance(slave, HermiteMesh):
        if slave.params.dim() != 2:
            raise MeshError(f"a slave mesh must be unbatched (P, 3), got params {tuple(slave.params.shape)}")
        if slave.dtype != dt or slave.device != dev:
            raise MeshError(f"slave is {slave.dtype} on {slave.device}, host is {dt} on {dev}")
        rows = _mesh_rows(slave)
        ref = slave.params.detach()
        return "mesh", slave, ref[torch.as_tensor(rows.pos_rows, device=dev)], rows, ref
    if isinstance(slave, Tensor):
        check_shape("slave points", slave, ("N", 3))
        pts = slave.detach().to(dtype=dt, device=dev)
        return "points", slave, pts, _point_rows(len(pts)), pts
    if isinstance(slave, tuple) and len(slave) in (2, 3):
        v = slave[0]
        surf = TriangleSurface(v, slave[1], slave[2] if len(slave) == 3 else None)
        if not isinstance(v, Tensor) or v.dim() != 2 or v.shape[-1] != 3:
            raise MeshError("a slave surface is (vertices (V, 3) tensor, faces (T, 3), normals (V, 3) or None)")
        if surf.normals is not None and tuple(surf.normals.shape) != tuple(v.shape):
            raise MeshError(f"normals {tuple(surf.normals.shape)} must match vertices {tuple(v.shape)}")
        pts = v.detach().to(dtype=dt, device=dev)
        return "surface", surf, pts, _point_rows(len(pts)), pts
    raise MeshError(
        f"a slave must be a HermiteMesh, an (N, 3) tensor or (vertices, faces[, normals]); got {type(slave).__name__}"
    )


def point_names(kind: str, slave, rows: Rows, idx: np.ndarray, what: str) -> str:
    """Say which slave points: EX node identifiers of a mesh, indices of points / vertices."""
    if kind == "mesh":
        ids = slave.node_ids[slave.param_node[rows.pos_rows[idx]]]
        return f"{what} node(s) {ids.tolist()}"
    return f"{what} point(s) {idx.tolist()}"
