"""Embedding slaves in a reference host: :func:`embed` and :func:`embed_many`."""

from __future__ import annotations

import contextlib
from collections.abc import Mapping

import numpy as np
import torch
from torch import Tensor

from .. import errors
from ..errors import ConfigError, MeshError
from ..mesh import HermiteMesh
from .derivatives import DERIV_MULTI, IDX1, host_derivatives
from .embedded import Embedded, EmbeddedSet
from .matrix import transfer_matrix, xi_weights
from .slaves import Slave, as_slave, point_names
from .sparse import csr_transpose

__all__ = ["embed", "embed_many"]


def _OutsideHostError(message: str, indices) -> MeshError:
    """``facemorph.errors.OutsideHostError`` (a MeshError) for slave points outside the host."""
    cls = getattr(errors, "OutsideHostError", None)
    return cls(message, indices=indices) if cls is not None else MeshError(message)


def _default_residual_tol(host: HermiteMesh) -> float:
    """``max(1e-10, 1000 eps)`` × the extent of the host's nodes (``embed_points``' default, near enough)."""
    pos = host.params[torch.as_tensor(host.param_label == 0, device=host.device)]
    extent = float((pos.amax(0) - pos.amin(0)).norm()) if len(pos) else 1.0
    return max(1e-10, 1000 * torch.finfo(host.dtype).eps) * max(extent, 1.0)


def _locate(host_ref: HermiteMesh, points: Tensor, outside: str, tol: float, residual_tol, elements, xi):
    """(e, ξ) of points: given, or found by :func:`facemorph.fit.projection.embed_points`."""
    if outside not in ("error", "nearest", "extrapolate"):
        raise ConfigError(f"outside must be 'error', 'nearest' or 'extrapolate', got {outside!r}")
    N = points.shape[0]
    if elements is None and xi is None:
        try:
            from ..fit.projection import embed_points
        except ImportError as exc:  # pragma: no cover - depends on the development state
            raise MeshError(
                "finding slave material coordinates needs facemorph.fit.projection.embed_points; pass elements= and xi="
            ) from exc
        emb = embed_points(host_ref, points, tol=tol, outside=outside, residual_tol=residual_tol)
        return (
            torch.as_tensor(emb.elements, device=points.device).long(),
            torch.as_tensor(emb.xi, dtype=points.dtype, device=points.device),
            torch.as_tensor(emb.inside, device=points.device).bool(),
        )
    if elements is None or xi is None:
        raise MeshError("give both elements= and xi=, or neither")
    el = torch.as_tensor(elements, device=points.device).long()
    x = torch.as_tensor(xi, dtype=points.dtype, device=points.device)
    if el.shape != (N,) or x.shape != (N, 3):
        raise MeshError(f"elements must be ({N},) and xi ({N}, 3); got {tuple(el.shape)}, {tuple(x.shape)}")
    if N and (int(el.min()) < 0 or int(el.max()) >= host_ref.n_elements):
        raise MeshError(f"host element indices out of range [0, {host_ref.n_elements})")
    inside = ((x >= -tol) & (x <= 1 + tol)).all(-1)
    if outside == "error" and not bool(inside.all()):
        bad = torch.nonzero(~inside).reshape(-1).cpu().numpy()
        raise _OutsideHostError(
            f"{len(bad)} given material point(s) have ξ outside [0, 1] (tolerance {tol:g}): indices "
            f"{bad[:20].tolist()}; pass outside='extrapolate' to accept them",
            indices=bad,
        )
    return el, x, inside


@contextlib.contextmanager
def _naming_outside(parts):
    """Re-raise an outside-host error naming the slaves' nodes / points (``parts``: (name, kind, slave,
    rows, n_points) in the order the points were concatenated)."""
    try:
        yield
    except MeshError as exc:
        idx = getattr(exc, "indices", None)
        if idx is None or np.ndim(idx) != 1 or not len(idx):
            raise
        idx = np.asarray(idx, dtype=np.int64)
        said, start = [], 0
        for name, kind, slave, rows, n in parts:
            mine = idx[(idx >= start) & (idx < start + n)] - start
            if len(mine):
                said.append(point_names(kind, slave, rows, mine[:20], name))
            start += n
        raise _OutsideHostError(f"{'; '.join(said)} outside the host ({exc})", indices=idx) from exc


def _build(kind, slave, host_ref, points, rows, ref_rows, el, xi, inside, residual_tol, what, chunk=8192):
    dev, dt = host_ref.device, host_ref.dtype
    with torch.no_grad():
        ref = host_derivatives(host_ref, el, xi)
        X_xi = ref.first
        # Degenerate host element at a slave point: |det X_ξ| tiny relative to its columns' lengths.
        det = torch.linalg.det(X_xi)
        scale = X_xi.norm(dim=-2).prod(-1)
        bad = det.abs() <= 1e-10 * scale
        if bool(bad.any()):
            i = torch.nonzero(bad).reshape(-1)[:10].cpu().numpy()
            raise MeshError(
                f"the host is degenerate (det ∂X/∂ξ ≈ 0) at {int(bad.sum())} slave point(s), e.g. "
                f"{point_names(kind, slave, rows, i, what)} in host element(s) "
                f"{np.unique(host_ref.element_ids[el[i].cpu().numpy()]).tolist()}; det ∂X/∂ξ = "
                f"{[float(f'{v:.3g}') for v in det[i].cpu().numpy()]}"
            )
        residual = points - ref.value
        if len(el):
            lim = residual_tol if residual_tol is not None else _default_residual_tol(host_ref)
            rn = residual.norm(dim=-1)
            off = inside & (rn > lim)
            if bool(off.any()):
                i = int(torch.nonzero(off)[0])
                raise MeshError(
                    f"{int(off.sum())} slave point(s) are not at their material points (tolerance {lim:.3g} mm): e.g. "
                    f"{point_names(kind, slave, rows, np.array([i]), what)} is {float(rn[i]):.3g} mm from the host "
                    f"point at element {int(host_ref.element_ids[int(el[i])])}, ξ {xi[i].tolist()}"
                )
        G = torch.linalg.inv(X_xi)
        W = xi_weights(rows, ref_rows, G, ref.second, ref.third, residual)  # (R, 20)
        T = transfer_matrix(host_ref, el, xi, torch.as_tensor(rows.point, device=dev), W, chunk)
        extra = None
        if kind == "surface" and slave.normals is not None:
            W1 = torch.zeros(3 * len(el), len(DERIV_MULTI), dtype=dt, device=dev)
            W1[torch.arange(3 * len(el), device=dev), torch.as_tensor(np.tile(IDX1, len(el)), device=dev)] = 1
            Jm = transfer_matrix(host_ref, el, xi, torch.arange(len(el), device=dev).repeat_interleave(3), W1, chunk)
            n = slave.normals.detach().to(dtype=dt, device=dev)
            extra = (Jm, csr_transpose(Jm), torch.einsum("nia,ni->na", X_xi, n))
    return Embedded(kind, slave, host_ref, el, xi, residual, inside, rows, T, ref_rows, extra)


def embed(
    host_ref: HermiteMesh,
    slave: Slave,
    *,
    outside: str = "error",
    tol: float = 1e-10,
    residual_tol: float | None = None,
    elements: Tensor | None = None,
    xi: Tensor | None = None,
) -> Embedded:
    """Embed a slave in a reference host once and build its transfer matrix.

    Args:
        host_ref: the reference (undeformed) volume host, unbatched.
        slave: a :class:`HermiteMesh` (tricubic, bicubic, multilinear; versions and scale factors kept), an
            ``(N, 3)`` point tensor, or ``(vertices (V, 3), faces (T, 3), normals (V, 3) or None)``.
        outside: what to do with slave points outside the host (passed to
            :func:`facemorph.fit.projection.embed_points`): ``"error"``, ``"nearest"`` or ``"extrapolate"``.
        tol: how far outside [0, 1] a ξ may be and still count as inside (as ``embed_points``).
        residual_tol: largest accepted ‖X(e, ξ) − X_slave‖ (mm) for points inside; default as
            ``embed_points``, ``max(1e-10, 1000 eps)`` × the host's extent.
        elements, xi: known material coordinates ``(N,)``, ``(N, 3)`` of the slave's points (mesh: its
            position rows in row order), instead of searching; checked against ``tol`` and ``residual_tol``.

    Returns:
        :class:`Embedded`.

    Raises:
        OutsideHostError: slave points outside the host (from ``embed_points``, or given ξ outside [0, 1])
            with ``outside="error"``.
        MeshError: degenerate host element (det ∂X/∂ξ ≈ 0)
            at a slave point, a slave point away from its given material point, a derivative row whose
            lower-order rows the node lacks.

    Example:
        >>> from facemorph.mesh.builders import box_mesh
        >>> host = box_mesh((1, 1, 1), size=(10.0, 10.0, 10.0))
        >>> pts = torch.tensor([[2.0, 3.0, 4.0]], dtype=torch.float64)
        >>> emb = embed(host, pts, elements=torch.tensor([0]), xi=pts / 10)
        >>> moved = host.with_params(host.params * 2)  # x -> 2x
        >>> emb.transfer(moved).round(decimals=10)
        tensor([[4., 6., 8.]], dtype=torch.float64)
    """
    if not isinstance(host_ref, HermiteMesh) or host_ref.dim != 3:
        raise MeshError("the host must be a volume (3-D) HermiteMesh")
    if host_ref.params.dim() != 2:
        raise MeshError(f"the reference host must be unbatched (P, 3), got {tuple(host_ref.params.shape)}")
    host_ref = host_ref.with_params(host_ref.params.detach())
    kind, obj, points, rows, ref_rows = as_slave(slave, host_ref)
    with _naming_outside([("slave", kind, obj, rows, len(points))]):
        el, x, inside = _locate(host_ref, points, outside, tol, residual_tol, elements, xi)
    return _build(kind, obj, host_ref, points, rows, ref_rows, el, x, inside, residual_tol, "slave")


def embed_many(
    host_ref: HermiteMesh,
    slaves: Mapping[str, Slave],
    *,
    outside: str = "error",
    tol: float = 1e-10,
    residual_tol: float | None = None,
) -> EmbeddedSet:
    """Embed several named slaves (e.g. ``{"zygomaticus": mesh, "skin_points": pts}``) with one search.

    Arguments as :func:`embed`; an outside error's indices refer to the slaves' points concatenated in
    the mapping's order.

    Returns:
        :class:`EmbeddedSet`, a mapping name → :class:`Embedded` whose ``transfer`` returns a dict.
    """
    if not isinstance(host_ref, HermiteMesh) or host_ref.dim != 3:
        raise MeshError("the host must be a volume (3-D) HermiteMesh")
    host_ref = host_ref.with_params(host_ref.params.detach())
    parts = {name: as_slave(s, host_ref) for name, s in slaves.items()}
    if not parts:
        return EmbeddedSet({})
    allpts = torch.cat([p[2] for p in parts.values()])
    with _naming_outside([(repr(name), p[0], p[1], p[3], len(p[2])) for name, p in parts.items()]):
        el, x, inside = _locate(host_ref, allpts, outside, tol, residual_tol, None, None)
    out, s = {}, 0
    for name, (kind, obj, pts, rows, ref_rows) in parts.items():
        n = len(pts)
        sl = slice(s, s + n)
        out[name] = _build(kind, obj, host_ref, pts, rows, ref_rows, el[sl], x[sl], inside[sl], residual_tol, f"{name!r}")
        s += n
    return EmbeddedSet(out)
