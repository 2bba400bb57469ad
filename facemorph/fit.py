"""Volume-preserving surface fitting: ICP outer loop × L-BFGS inner loop (the paper's §II.A).

Each outer iteration projects the data onto the current fitting surface (fixed during the inner solve),
re-weights them (boundary, cut-off, normals, robust loss), and assembles the data term's element blocks;
the inner solve minimises data + smoothing + volume + attachment terms with ``torch.optim.LBFGS`` (strong
Wolfe line search) through autograd. Divergence (non-finite values, an objective that explodes) and
inverted elements are detected and raised as :class:`FitError`, never returned as a result.

This module imports torch and numpy only.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np
import torch
from torch import Tensor

from .errors import FacemorphError, MeshError
from .mesh import HermiteMesh, gauss_dx_dxi
from .objective import (
    ElementQuadratic,
    attachment_term,
    data_term,
    reference_jacobians,
    robust_weights,
    smoothing_term,
    volume_smoothing_term,
    volume_terms,
)

__all__ = ["FitOptions", "FitResult", "FitError", "fit_surface", "projection_metrics", "free_rows"]

log = logging.getLogger(__name__)
_TRACE = []


class FitError(FacemorphError, RuntimeError):
    """The fit diverged or produced inverted elements.

    ``history`` holds the iterations done so far, ``elements`` the identifiers of inverted elements, and
    ``mesh`` the rejected state (for diagnosis only; it is never returned as a result).
    """

    def __init__(
        self, message: str, history: list[dict] | None = None, elements: Sequence[int] = (), mesh: HermiteMesh | None = None
    ):
        super().__init__(message)
        self.history = list(history or [])
        self.elements = list(elements)
        self.mesh = mesh


@dataclass(frozen=True)
class FitOptions:
    """Settings of :func:`fit_surface`. Weights are in mm² (see :mod:`facemorph.objective`)."""

    group: str = "skin"
    alpha: tuple[float, float] = (1e-3, 1e-3)  # first-order Sobolev weights (ξ₁, ξ₂ of the face)
    beta: tuple[float, float, float] = (1e-3, 1e-3, 1e-3)  # second-order weights (11, 12, 22)
    volume_smoothing: float = 0.0  # weight of the Sobolev norm over the volume (α = β = this), mm²
    volume_global: float = 0.0  # k of ((V − V₀)/V₀)²
    volume_local: float = 100.0  # k of ∫(J/J₀ − 1)² dV₀ / V₀ (the default: pointwise incompressibility)
    attachment_weight: float = 1.0
    fixed: tuple[str, ...] = ()  # node groups whose parameters are held fixed
    max_outer: int = 15
    max_inner: int = 100  # L-BFGS iterations per ICP round
    tol: float = 1e-4  # stop when the data RMS changes by less than this fraction between ICP rounds
    inner_tol: float = 1e-10  # stop an inner solve when its predicted remaining decrease is below this × F
    cutoff: float | None = None  # mm: points farther than this from the surface are ignored
    normal_angle: float | None = 60.0  # degrees: max angle between data normal and surface normal
    robust: str = "none"  # none | huber | cauchy | tukey (IRLS in the outer loop)
    robust_scale: float = 1.0  # mm
    exclude_boundary: bool = True  # ignore points whose closest point is on the group's boundary
    resolution: int = 8  # projection seed tessellation per face
    history_size: int = 20
    divergence_factor: float = 1e3  # objective above this × its initial value means divergence
    check_samples: int = 6  # per-direction samples for the inverted-element check
    preconditioner: str = "auto"  # full | node | auto (full up to full_limit free unknowns): see fit_surface
    full_limit: int = 3000  # most free scalar unknowns (3 per free parameter row) for the full preconditioner

    def __post_init__(self) -> None:
        for name in ("volume_global", "volume_local", "volume_smoothing", "attachment_weight", "robust_scale", "inner_tol"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.max_outer < 1 or self.max_inner < 1:
            raise ValueError("max_outer and max_inner must be >= 1")
        if self.preconditioner not in ("auto", "full", "node"):
            raise ValueError(f"preconditioner must be auto, full or node, got {self.preconditioner!r}")


@dataclass
class FitResult:
    """A finished fit: the fitted mesh, its metrics and the per-iteration history."""

    mesh: HermiteMesh
    metrics: dict
    history: list[dict] = field(default_factory=list)
    options: FitOptions | None = None

    def summary(self) -> dict:
        return dict(self.metrics)


def free_rows(mesh: HermiteMesh, fixed: Sequence[str]) -> np.ndarray:
    """Parameter rows left free when the parameters of the nodes in groups ``fixed`` are held.

    For a group whose faces all share one ξ direction d (e.g. ``deep``, faces ξ₃ = 0), only the labels
    without a derivative across d are held (the surface's position and in-surface derivatives); the
    through-thickness derivatives stay free. Otherwise every label of the group's nodes is held.
    """
    held = np.zeros(mesh.n_params, dtype=bool)
    for name in fixed:
        if name not in mesh.groups:
            raise MeshError(f"fixed group {name!r} not found; groups are {sorted(mesh.groups)}")
        g = mesh.groups[name]
        rows = np.isin(mesh.param_node, g.nodes)
        if len(g.faces) and mesh.dim == 3:
            dirs = np.unique((g.faces[:, 1] - 1) // 2)
            if len(dirs) == 1:
                bit = 1 << int(dirs[0])
                rows &= (mesh.param_label & bit) == 0
        held |= rows
    return np.nonzero(~held)[0]


def projection_metrics(proj, weights: Tensor | None = None) -> dict:
    """RMS / max / mean of projection distances over the points used (weight > 0)."""
    d = proj.distance
    use = torch.ones_like(d, dtype=torch.bool) if weights is None else weights > 0
    du = d[use]
    if du.numel() == 0:
        return {"rms": float("nan"), "max": float("nan"), "mean": float("nan"), "points_used": 0}
    return {
        "rms": float(du.pow(2).mean().sqrt()),
        "max": float(du.max()),
        "mean": float(du.mean()),
        "points_used": int(du.numel()),
    }


def _weights(proj, opts: FitOptions, base: Tensor | None, normals: Tensor | None) -> Tensor:
    w = torch.ones_like(proj.distance) if base is None else base.to(proj.distance).clone()
    if opts.exclude_boundary:
        w = w * (~proj.on_boundary).to(w)
    if opts.cutoff is not None:
        w = w * (proj.distance <= opts.cutoff).to(w)
    if normals is not None and opts.normal_angle is not None:
        cos = (normals * proj.normal).sum(-1) / normals.norm(dim=-1).clamp(min=1e-300)
        w = w * (cos >= math.cos(math.radians(opts.normal_angle))).to(w)
    if opts.robust != "none":
        w = w * robust_weights(proj.distance, opts.robust, opts.robust_scale)
    return w


def _volume_gauss_newton(ref: HermiteMesh, u0: Tensor, J0: Tensor, gw: Tensor, V0: Tensor, k_local: float, k_global: float) -> Tensor:
    """Element blocks ``(E, L, L)`` of the Gauss–Newton Hessian of the volume terms (coordinates averaged).

    ∂J/∂X_e[l, c] = Σ_i cof(∂x/∂ξ)[c, i] ∂B_l/∂ξ_i at every Gauss point. The global term's coupling between
    elements is dropped (only its element-local part is kept): this is a preconditioner, not the Hessian.
    """
    dB, _ = ref._gauss_first(5)
    Jm = gauss_dx_dxi(dB, ref.element_dofs(u0))  # (E, G, 3, 3)
    cof = torch.linalg.det(Jm)[..., None, None] * torch.linalg.inv(Jm).transpose(-1, -2)
    dJ = torch.einsum("egci,gil->eglc", cof, dB)  # (E, G, L, 3)
    c_loc = k_local * gw / (J0 * V0)  # local term Σ_g k w_g (J_g − J0_g)² / (J0_g V0)
    H = torch.einsum("eglc,egmc,eg->elm", dJ, dJ, c_loc) / 3
    if k_global:
        gvec = (gw[None, :, None, None] * dJ).sum(1) / V0  # (E, L, 3)
        H = H + k_global * torch.einsum("elc,emc->elm", gvec, gvec) / 3
    return 2 * H


def _volume_gauss_newton_full(ref: HermiteMesh, u: Tensor, J0: Tensor, gw: Tensor, V0: Tensor, k_local: float) -> Tensor:
    """Element blocks ``(E, L·3, L·3)`` of the local volume term's Gauss–Newton Hessian at ``u``, coordinates
    coupled (the incompressible motions, e.g. stretch in x with contraction in y, live in that coupling)."""
    dB, _ = ref._gauss_first(5)
    Jm = gauss_dx_dxi(dB, ref.element_dofs(u))  # (E, G, 3, 3)
    cof = torch.linalg.det(Jm)[..., None, None] * torch.linalg.inv(Jm).transpose(-1, -2)
    dJ = torch.einsum("egci,gil->eglc", cof, dB).flatten(-2)  # (E, G, L·3)
    c_loc = 2 * k_local * gw / (J0 * V0)  # (E, G)
    return (dJ * c_loc[..., None]).transpose(1, 2) @ dJ


def _global_volume_gradient(ref: HermiteMesh, u: Tensor, gw: Tensor, V0: Tensor) -> Tensor:
    """∂V/∂u / V₀ ``(P, 3)``: the global term's Gauss–Newton Hessian is 2 k g gᵀ."""
    uu = u.detach().clone().requires_grad_(True)
    V = ref.volume(5, params=uu)
    (g,) = torch.autograd.grad(V, uu)
    return g / V0


def _full_plan(ref: HermiteMesh, free: Tensor) -> dict[str, Tensor]:
    """Where each entry of the element blocks ``(E, L·3, L·3)`` lands in the dense Hessian of the free
    unknowns (3 per free parameter row, row-major like ``u[free]``): fixed by the mesh, built once per fit."""
    E, L, J = ref.dof_index.shape
    dev = ref.device
    pos = torch.full((3 * ref.n_params,), -1, dtype=torch.long, device=dev)
    ff = (3 * free[:, None] + torch.arange(3, device=dev)).reshape(-1)
    pos[ff] = torch.arange(len(ff), device=dev)
    rows = (3 * ref.dof_index[:, :, :, None] + torch.arange(3, device=dev)).permute(0, 1, 3, 2).reshape(E, 3 * L, J)
    coef = ref.dof_coef[:, :, None, :].expand(E, L, 3, J).reshape(E, 3 * L, J)
    n = len(ff)
    src, dst, val = [], [], []
    flat = torch.arange(E * 9 * L * L, device=dev).reshape(E, 3 * L, 3 * L)
    for j in range(J):
        for k in range(J):
            c = coef[:, :, j, None] * coef[:, None, :, k]
            pr, pc = pos[rows[:, :, j]][:, :, None], pos[rows[:, :, k]][:, None, :]
            keep = (c != 0) & (pr >= 0) & (pc >= 0)
            src.append(flat[keep])
            dst.append((pr * n + pc).expand_as(keep)[keep])
            val.append(c[keep])
    return {"src": torch.cat(src), "dst": torch.cat(dst), "coef": torch.cat(val), "n": torch.tensor(n), "ff": ff}


def _full_preconditioner(
    ref: HermiteMesh, plan: dict[str, Tensor], Hq: Tensor, Hv: Tensor | None, gvol: Tensor | None
) -> dict[str, Tensor] | None:
    """Dense Cholesky factor of the Hessian approximation over every free scalar unknown (3 per free row).

    ``Hq`` ``(E, L, L)`` are the quadratic terms' Hessian blocks (the same for each coordinate), ``Hv``
    ``(E, L·3, L·3)`` the volume term's Gauss–Newton blocks, ``gvol`` ``(P, 3)`` the scaled global volume
    gradient (a rank-one term); ``plan`` from :func:`_full_plan`. Returns ``U = Lᵀ`` (upper) with
    ``L Lᵀ = H``: the change of variables y = U Δu makes the inner problem's Hessian close to the identity.
    ``None`` if the matrix is not positive definite even with a diagonal shift (the caller falls back to
    node blocks).
    """
    E, L, _ = Hq.shape
    dev, dt = Hq.device, Hq.dtype
    n = int(plan["n"])
    blk = (Hq[:, :, None, :, None] * torch.eye(3, dtype=dt, device=dev)[None, None, :, None, :]).reshape(E, 3 * L, 3 * L)
    if Hv is not None:
        blk = blk + Hv
    Hf = torch.zeros(n * n, dtype=dt, device=dev).index_add_(0, plan["dst"], blk.reshape(-1)[plan["src"]] * plan["coef"])
    Hf = Hf.reshape(n, n)
    if gvol is not None:
        g = gvol.reshape(-1)[plan["ff"]]
        Hf = Hf + g[:, None] * g[None, :]
    d = torch.diagonal(Hf)
    scale = d[d > 0].mean() if bool((d > 0).any()) else torch.tensor(1.0, dtype=dt, device=dev)
    Hf = Hf + torch.diag(torch.where(d > 1e-12 * scale, torch.zeros_like(d), scale * torch.ones_like(d)))
    for shift in (1e-12, 1e-9, 1e-6, 1e-3):
        Lc, info = torch.linalg.cholesky_ex(Hf + shift * scale * torch.eye(n, dtype=dt, device=dev))
        if int(info) == 0:
            return {"U": Lc.transpose(0, 1).contiguous()}
    return None


def _node_block_preconditioner(ref: HermiteMesh, free: Tensor, H: Tensor) -> dict[str, Tensor]:
    """Per-node blocks of ``Mᵀ blockdiag(H_e) M`` over the free rows, factorised: ``S = L⁻ᵀ`` ``(Nn, K, K)``.

    Entries coupling two different nodes are dropped. Rows without curvature get a unit diagonal scaled to
    the mean curvature, so the change of variables stays well defined.
    """
    E, L, _ = H.shape
    nn, nl = 2**ref.dim, ref.n_labels
    J = ref.dof_index.shape[-1]
    dev, dt = H.device, H.dtype
    Hd = torch.diagonal(H.reshape(E, nn, nl, nn, nl), dim1=1, dim2=3).permute(0, 3, 1, 2)  # (E, nn, nl, nl)
    idx = ref.dof_index.reshape(E, nn, nl, J)
    coef = ref.dof_coef.reshape(E, nn, nl, J)
    vals = coef[:, :, :, None, :, None] * coef[:, :, None, :, None, :] * Hd[..., None, None]  # (E,nn,nl,nl,J,J)
    prow = idx[:, :, :, None, :, None].expand_as(vals)
    pcol = idx[:, :, None, :, None, :].expand_as(vals)
    free_np = free.cpu().numpy()
    pos = np.full(ref.n_params, -1, dtype=np.int64)
    pos[free_np] = np.arange(len(free_np))
    node = ref.param_node[free_np]
    order = np.argsort(node, kind="stable")
    rank = np.zeros(len(free_np), dtype=np.int64)
    starts = np.searchsorted(node[order], node[order])
    rank[order] = np.arange(len(free_np)) - starts
    K = int(rank.max()) + 1 if len(rank) else 1
    pos_t = torch.as_tensor(pos, device=dev)
    node_t = torch.as_tensor(ref.param_node, device=dev)
    rank_full = torch.zeros(ref.n_params, dtype=torch.long, device=dev)
    rank_full[free] = torch.as_tensor(rank, device=dev)
    keep = (vals != 0) & (pos_t[prow] >= 0) & (pos_t[pcol] >= 0) & (node_t[prow] == node_t[pcol])
    n_k, r_k, c_k = node_t[prow[keep]], rank_full[prow[keep]], rank_full[pcol[keep]]
    B = torch.zeros(ref.n_nodes, K, K, dtype=dt, device=dev)
    B.index_put_((n_k, r_k, c_k), vals[keep], accumulate=True)
    diag = torch.diagonal(B, dim1=-2, dim2=-1)
    used = torch.zeros(ref.n_nodes, K, dtype=torch.bool, device=dev)
    used[torch.as_tensor(node, device=dev), torch.as_tensor(rank, device=dev)] = True
    mean_curv = diag[used & (diag > 0)].mean() if bool((used & (diag > 0)).any()) else torch.tensor(1.0, dtype=dt)
    fill = torch.where(used & (diag > 1e-12 * mean_curv), torch.zeros_like(diag), mean_curv * torch.ones_like(diag))
    B = B + torch.diag_embed(fill + 1e-10 * mean_curv)
    Lc, info = torch.linalg.cholesky_ex(B)
    if bool((info != 0).any()):  # not positive definite (should not happen): fall back to the diagonal
        Lc = torch.diag_embed(torch.diagonal(B, dim1=-2, dim2=-1).clamp(min=float(mean_curv) * 1e-6).sqrt())
    eye = torch.eye(K, dtype=dt, device=dev).expand_as(B)
    S = torch.linalg.solve_triangular(Lc, eye, upper=False).transpose(-1, -2)
    slot = torch.as_tensor(node * K + rank, device=dev)
    return {"S": S, "slot": slot, "n_slots": ref.n_nodes * K}


def fit_surface(
    mesh: HermiteMesh,
    points: Tensor,
    options: FitOptions | None = None,
    *,
    weights: Tensor | None = None,
    normals: Tensor | None = None,
    attachments: tuple[Tensor, Tensor, Tensor] | None = None,
    truth: Callable[[HermiteMesh], float] | None = None,
    callback: Callable[[dict], None] | None = None,
    initial: Tensor | None = None,
    device=None,
    dtype: torch.dtype = torch.float64,
) -> FitResult:
    """Fit ``mesh``'s face group to ``points`` with volume preservation.

    Args:
        mesh: the reference (initial) mesh, a volume mesh with the face group ``options.group``.
        points: ``(N, 3)`` data points in the mesh's frame (mm).
        weights: optional ``(N,)`` per-point weights (≥ 0).
        normals: optional ``(N, 3)`` data normals for the normal-compatibility test.
        attachments: optional ``(elements (A,), xi (A, 3), targets (A, 3))``: material points pulled to targets.
        truth: optional function of the fitted mesh returning a material-point RMS error (recorded per round).
        callback: called with each history record (a dict) after every outer iteration.
        initial: optional ``(P, 3)`` parameters to start from (e.g. a checkpoint of an earlier round) while
            ``mesh`` stays the reference of the volume and smoothing terms; held rows keep ``mesh``'s values.
            ``metrics["rms_initial"]`` is always the reference's, ``metrics["rms_start"]`` the start's.
        device, dtype: where and in what precision to fit (float64 on the CPU by default).

    Returns:
        a :class:`FitResult` with the fitted mesh (same topology, ids and groups).

    Raises:
        MeshError: bad input (NaN points, missing group, no usable data).
        FitError: the fit diverged or inverted an element.
    """
    from .projection import project_to_faces

    opts = options or FitOptions()
    t_start = time.perf_counter()
    ref = mesh.to(device=device, dtype=dtype)
    if ref.batch_shape != ():
        raise MeshError("fit_surface fits one subject; batch fits are not supported here")
    pts = torch.as_tensor(points, dtype=dtype, device=ref.device)
    if pts.dim() != 2 or pts.shape[1] != 3 or pts.shape[0] == 0:
        raise MeshError(f"points must have shape (N, 3) with N > 0, got {tuple(pts.shape)}")
    if not bool(torch.isfinite(pts).all()):
        bad = torch.nonzero(~torch.isfinite(pts).all(-1)).reshape(-1)
        raise MeshError(f"{len(bad)} data point(s) are not finite (NaN/inf), first indices {bad[:10].tolist()}")
    nrm = None if normals is None else torch.as_tensor(normals, dtype=dtype, device=ref.device)
    base_w = None if weights is None else torch.as_tensor(weights, dtype=dtype, device=ref.device)
    faces = ref.faces_of(opts.group)
    ref.check_inverted(opts.check_samples)

    u0 = ref.params.detach().clone()
    free = torch.as_tensor(free_rows(ref, opts.fixed), device=ref.device)
    if len(free) == 0:
        raise MeshError("every parameter is held fixed: nothing to fit")
    u_start = u0
    if initial is not None:
        init = torch.as_tensor(initial, dtype=dtype, device=ref.device).detach()
        if init.shape != u0.shape or not bool(torch.isfinite(init).all()):
            raise MeshError(f"initial parameters must be finite with shape {tuple(u0.shape)}, got {tuple(init.shape)}")
        u_start = u0.index_copy(0, free, init[free])
        ref.with_params(u_start).check_inverted(opts.check_samples)
    J0, gw, V0 = reference_jacobians(ref)
    smooth = smoothing_term(ref, faces, opts.alpha, opts.beta)
    if opts.volume_smoothing:
        smooth = (
            smooth.unshifted(ref) + volume_smoothing_term(ref, opts.volume_smoothing, opts.volume_smoothing).unshifted(ref)
        )
    attach = None
    if attachments is not None:
        ae, axi, at = attachments
        attach = attachment_term(ref, torch.as_tensor(ae), torch.as_tensor(axi, dtype=dtype), torch.as_tensor(at, dtype=dtype))
        attach.scale *= opts.attachment_weight

    # Block-Jacobi preconditioning: L-BFGS works on y with u_free = u0_free + S y, S = L⁻ᵀ per node, where
    # L Lᵀ is the node's block (all its labels and versions) of the Hessian of the quadratic terms plus the
    # Gauss–Newton Hessian of the volume terms at the start. A node's value and derivatives are strongly
    # coupled and differ in scale by element sizes; without this the inner solves crawl.
    pre: dict[str, Tensor] = {}
    use_full = opts.preconditioner == "full" or (opts.preconditioner == "auto" and 3 * len(free) <= opts.full_limit)
    plan = _full_plan(ref, free) if use_full else None

    def set_preconditioner(quads: list[ElementQuadratic], u: Tensor) -> None:
        Hq = sum(2 * q.scale * q.H for q in quads)  # (E, L, L): the Hessian of s·tr(XᵀHX) is 2sH
        pre.clear()
        if use_full:
            Hv = _volume_gauss_newton_full(ref, u, J0, gw, V0, opts.volume_local) if opts.volume_local else None
            gv = _global_volume_gradient(ref, u, gw, V0) * math.sqrt(2 * opts.volume_global) if opts.volume_global else None
            full = _full_preconditioner(ref, plan, Hq, Hv, gv)
            if full is not None:
                pre.update(full)
                return
            log.warning("full preconditioner not positive definite: using node blocks")
        H = Hq
        if opts.volume_local or opts.volume_global:
            H = H + _volume_gauss_newton(ref, u, J0, gw, V0, opts.volume_local, opts.volume_global)
        pre.update(_node_block_preconditioner(ref, free, H))

    def params_of(y: Tensor, base: Tensor) -> Tensor:
        if "U" in pre:
            step = torch.linalg.solve_triangular(pre["U"], y.reshape(-1, 1), upper=True).reshape(-1, 3)
        else:
            packed = torch.zeros(pre["n_slots"], 3, dtype=dtype, device=ref.device).index_copy(0, pre["slot"], y)
            step = (pre["S"] @ packed.reshape(pre["S"].shape[0], -1, 3)).reshape(-1, 3).index_select(0, pre["slot"])
        return base.index_copy(0, free, base[free] + step)

    smooth_u = smooth.unshifted(ref)
    zero_q = ElementQuadratic(torch.zeros_like(smooth.H), torch.zeros_like(smooth.b), torch.zeros_like(smooth.c))

    def objective(u: Tensor, quad: ElementQuadratic) -> Tensor:
        f = quad(ref, u)
        if opts.volume_global or opts.volume_local:
            g, l = volume_terms(ref, u, J0, gw, V0)
            f = f + opts.volume_global * g + opts.volume_local * l
        return f

    def terms(u: Tensor, data: ElementQuadratic) -> dict[str, Tensor]:
        out = {"data": data(ref, u), "smoothing": smooth(ref, u)}
        if opts.volume_global or opts.volume_local:
            g, l = volume_terms(ref, u, J0, gw, V0)
            out["volume_global"] = opts.volume_global * g
            out["volume_local"] = opts.volume_local * l
        if attach is not None:
            out["attachment"] = attach(ref, u)
        return out

    def measure(mesh_now: HermiteMesh):
        """Project the data onto the fitting faces (fixed for the next inner solve), weigh, summarise."""
        with torch.no_grad():
            p = project_to_faces(mesh_now, pts, faces=faces, resolution=opts.resolution)
        wt = _weights(p, opts, base_w, nrm)
        return p, wt, projection_metrics(p, wt)

    proj0, w0, m0 = measure(ref)
    if m0["points_used"] == 0:
        raise MeshError("no data point is usable (all beyond the group's boundary, the cut-off or the normal test)")
    log.info("initial data RMS %.4g mm over %d points", m0["rms"], m0["points_used"])

    history: list[dict] = []
    cur = ref
    proj, w, mcur = proj0, w0, m0
    if initial is not None:
        cur = ref.with_params(u_start)
        proj, w, mcur = measure(cur)
        if mcur["points_used"] == 0:
            raise MeshError("no data point is usable from the initial parameters")
    m_start = mcur
    f_initial = None
    u_round = u_start
    prev_rms = mcur["rms"]
    for outer in range(opts.max_outer):
        t_it = time.perf_counter()
        data = data_term(ref, proj.elements, proj.xi, pts, w)
        # All quadratic terms merged into one form for the inner solve (terms stay separate for reporting).
        quad = data + smooth_u + (attach if attach is not None else zero_q)
        # The preconditioner depends only on the round's start and projections, so a run continued from a
        # checkpoint (initial=) takes exactly the steps an uninterrupted one does.
        set_preconditioner([data, smooth] + ([attach] if attach is not None else []), u_round)
        # Stop the inner solve when the predicted remaining decrease ½‖g‖² in the preconditioned variables
        # (whose Hessian is close to the identity) falls below inner_tol × the objective.
        with torch.no_grad():
            f_round = float(objective(u_round, quad))
        gtol = math.sqrt(2 * opts.inner_tol * max(f_round, 1e-300))
        x = torch.zeros(len(free), 3, dtype=dtype, device=ref.device, requires_grad=True)
        opt = torch.optim.LBFGS(
            [x],
            lr=1.0,
            max_iter=opts.max_inner,
            history_size=opts.history_size,
            line_search_fn="strong_wolfe",
            tolerance_grad=gtol,
            tolerance_change=opts.inner_tol * 1e-3 * max(f_round, 1e-300),
        )
        n_eval = [0]

        def closure():
            opt.zero_grad()
            f = objective(params_of(x, u_round), quad)
            f.backward()
            n_eval[0] += 1
            return f

        opt.step(closure)
        with torch.no_grad():
            u = params_of(x, u_round)
            tv = {k: float(v) for k, v in terms(u, data).items()}
            total = sum(tv.values())
            if f_initial is None:
                f_initial = max(float(sum(terms(u_start, data).values())), 1e-300)
            if not all(math.isfinite(v) for v in tv.values()) or not bool(torch.isfinite(u).all()):
                raise FitError(f"fit diverged at outer iteration {outer + 1}: non-finite objective or parameters", history)
            if total > opts.divergence_factor * f_initial:
                raise FitError(
                    f"fit diverged at outer iteration {outer + 1}: objective {total:.4g} > "
                    f"{opts.divergence_factor:g} × initial {f_initial:.4g}",
                    history,
                )
            u_round = u.detach().clone()
            cur = ref.with_params(u_round)
            rep = cur.inverted_elements(opts.check_samples)
            if len(rep.elements):
                raise FitError(
                    f"fit inverted {len(rep.elements)} element(s) at outer iteration {outer + 1}: identifiers "
                    f"{rep.element_ids[:20].tolist()}; raise the volume weight or the smoothing",
                    history,
                    rep.element_ids.tolist(),
                    cur,
                )
            proj, w, mcur = measure(cur)
            V = float(cur.volume())
            rec = {
                "iteration": outer + 1,
                **tv,
                "objective": total,
                "rms": mcur["rms"],
                "max": mcur["max"],
                "points_used": mcur["points_used"],
                "volume_change_percent": 100 * (V - float(V0)) / float(V0),
                "min_jacobian": float(rep.min_jacobian.min()),
                "evaluations": n_eval[0],
                "time_s": time.perf_counter() - t_it,
            }
            if truth is not None:
                rec["material_rms"] = float(truth(cur))
        history.append(rec)
        log.info(
            "outer %d: data RMS %.4g mm, max %.4g, volume %+.4f %%, %d evaluations",
            rec["iteration"], rec["rms"], rec["max"], rec["volume_change_percent"], rec["evaluations"],
        )
        if callback is not None:
            callback(rec)
        if abs(prev_rms - mcur["rms"]) <= opts.tol * max(prev_rms, 1e-12):
            break
        prev_rms = mcur["rms"]

    metrics = {
        "rms_initial": m0["rms"],
        "max_initial": m0["max"],
        "rms_start": m_start["rms"],
        "rms_final": mcur["rms"],
        "max_final": mcur["max"],
        "points_used": mcur["points_used"],
        "points": int(pts.shape[0]),
        "volume_initial": float(V0),
        "volume_final": history[-1]["volume_change_percent"] / 100 * float(V0) + float(V0),
        "volume_change_percent": history[-1]["volume_change_percent"],
        "abs_volume_change_percent": abs(history[-1]["volume_change_percent"]),
        "min_jacobian": history[-1]["min_jacobian"],
        "iterations": len(history),
        "evaluations": sum(h["evaluations"] for h in history),
        "time_s": time.perf_counter() - t_start,
    }
    if truth is not None:
        metrics["material_rms_initial"] = float(truth(ref))
        metrics["material_rms_final"] = history[-1]["material_rms"]
    return FitResult(cur, metrics, history, opts)
