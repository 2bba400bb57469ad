"""Volume-preserving surface fitting: ICP outer loop × L-BFGS inner loop (the paper's §II.A).

Each outer iteration projects the data onto the current fitting surface (fixed during the inner solve),
re-weights them (boundary, cut-off, normals, robust loss), and assembles the data term's element blocks;
the inner solve minimises data + smoothing + volume + attachment terms by L-BFGS through autograd, on
preconditioned variables (:mod:`facemorph.lbfgs`: one history and line search per subject, so that
:func:`fit_surfaces` can fit several subjects as one batched problem). Divergence (non-finite values, an
objective that explodes) and inverted elements are detected and raised as :class:`FitError`, never
returned as a result (in a batch, returned in the failing subject's place).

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
    quadratic_from_points,
    reference_jacobians,
    robust_weights,
    smoothing_term,
    volume_smoothing_term,
    volume_terms,
)

__all__ = ["FitOptions", "FitResult", "FitError", "fit_surface", "fit_surfaces", "projection_metrics", "free_rows"]

log = logging.getLogger(__name__)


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
    volume_smoothing: float = 1e-5  # α = β of the Sobolev norm over the volume (mm²): fixes the motions that
    # neither data nor volume constrain to first order (a free deep surface sliding), so the fit is well posed
    volume_global: float = 0.0  # k of ((V − V₀)/V₀)²
    volume_local: float = 100.0  # k of ∫(J/J₀ − 1)² dV₀ / V₀ (the default: pointwise incompressibility)
    attachment_weight: float = 1.0
    fixed: tuple[str, ...] = ()  # node groups whose parameters are held fixed
    max_outer: int = 15
    max_inner: int = 100  # L-BFGS iterations per ICP round
    tol: float = 1e-4  # stop when the data RMS changes by less than this fraction between ICP rounds
    inner_tol: float = 1e-7  # stop an inner solve when its predicted remaining decrease is below this × F
    cutoff: float | None = None  # mm: points farther than this from the surface are ignored
    normal_angle: float | None = 60.0  # degrees: max angle between data normal and surface normal
    robust: str = "none"  # none | huber | cauchy | tukey (IRLS in the outer loop)
    robust_scale: float = 1.0  # mm
    exclude_boundary: bool = True  # ignore points whose closest point is on the group's boundary
    sliding: float = 1.0  # weight of a residual's tangential part (1: point-to-point; < 1: the surface may
    # slide along itself between re-projections; points on a free edge slide only along the edge): see _metric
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
        if not 0.0 <= self.sliding <= 1.0:
            raise ValueError(f"sliding must be in [0, 1], got {self.sliding}")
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
    """RMS / max / mean of projection distances over the points used (weight > 0); ``proj`` is a
    :class:`~facemorph.projection.Projection` or its ``distance`` tensor."""
    d = proj if isinstance(proj, Tensor) else proj.distance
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


def _metric(proj, sliding: float) -> Tensor:
    """Per-point residual metrics ``G`` ``(..., N, 3, 3)`` of the sliding data term, ``rᵀ G r`` with
    ``r = x(e, ξ) − p``.

    Inside the group ``G = n nᵀ + s² (I − n nᵀ)``: the residual's part along the surface normal ``n`` counts
    fully and its tangential part with weight ``s²``. A point-to-point term (``s = 1``) anchors each point to
    the material point it projected to, which resists the surface's sliding along itself until the next
    re-projection: ICP then creeps over many rounds (a mesh edge growing towards data beyond it moves a
    fraction of the way per round). Points beyond a free edge (closest point on it) keep their full
    residual across the edge and slide only along it, ``G = I − (1 − s²) t tᵀ``; at a corner ``G = I``.
    """
    n, t = proj.normal, proj.edge_tangent
    eye = torch.eye(3, dtype=n.dtype, device=n.device)
    s2 = sliding * sliding
    inside = s2 * eye + (1 - s2) * n[..., :, None] * n[..., None, :]
    edge = eye - (1 - s2) * t[..., :, None] * t[..., None, :]
    return torch.where(proj.on_boundary[..., None, None], edge, inside)


def _volume_jacobian_rows(ref: HermiteMesh, u: Tensor, dofs: Tensor | None = None) -> Tensor:
    """∂J/∂X_e ``(E, G, 3, L)`` at the 5-point Gauss points: ∂J/∂X[l, c] = Σ_i cof(∂x/∂ξ)[c, i] ∂B_l/∂ξ_i
    (over the local DOFs ``dofs``, default all)."""
    dB, _ = ref._gauss_first(5, dofs)  # (G, 3, L)
    Jm = gauss_dx_dxi(dB, ref.element_dofs(u, dofs))  # (E, G, 3, 3)
    cof = torch.linalg.det(Jm)[..., None, None] * torch.linalg.inv(Jm).transpose(-1, -2)
    return cof @ dB  # (E, G, 3, L): [c, l]


def _volume_gauss_newton(ref: HermiteMesh, u0: Tensor, J0: Tensor, gw: Tensor, V0: Tensor, k_local: float, k_global: float,
                         dofs: Tensor | None = None) -> Tensor:
    """Element blocks ``(E, L, L)`` of the Gauss–Newton Hessian of the volume terms (coordinates averaged).

    The global term's coupling between elements is dropped (only its element-local part is kept): this is a
    preconditioner, not the Hessian. One batched matmul per element (the rows weighted by √c).
    """
    dJ = _volume_jacobian_rows(ref, u0, dofs)  # (E, G, 3, L)
    E, G, _, L = dJ.shape
    c_loc = 2 * k_local * gw / (J0 * V0) / 3  # local term Σ_g k w_g (J_g − J0_g)² / (J0_g V0), coordinates averaged
    A = (dJ * c_loc.sqrt()[..., None, None]).reshape(E, G * 3, L)
    H = A.transpose(1, 2) @ A
    if k_global:
        gvec = (gw[None, :, None, None] * dJ).sum(1) / V0  # (E, 3, L)
        H = H + (2 * k_global / 3) * gvec.transpose(1, 2) @ gvec
    return H


def _volume_gauss_newton_full(ref: HermiteMesh, u: Tensor, J0: Tensor, gw: Tensor, V0: Tensor, k_local: float,
                              dofs: Tensor | None = None) -> Tensor:
    """Element blocks ``(E, L·3, L·3)`` of the local volume term's Gauss–Newton Hessian at ``u``, coordinates
    coupled (the incompressible motions, e.g. stretch in x with contraction in y, live in that coupling)."""
    dJ = _volume_jacobian_rows(ref, u, dofs).transpose(-1, -2).flatten(-2)  # (E, G, L·3), rows (l, c)
    c_loc = 2 * k_local * gw / (J0 * V0)  # (E, G)
    A = dJ * c_loc.sqrt()[..., None]
    return A.transpose(1, 2) @ A


def _global_volume_gradient(ref: HermiteMesh, u: Tensor, gw: Tensor, V0: Tensor) -> Tensor:
    """∂V/∂u / V₀ ``(P, 3)``: the global term's Gauss–Newton Hessian is 2 k g gᵀ."""
    uu = u.detach().clone().requires_grad_(True)
    V = ref.volume(5, params=uu)
    (g,) = torch.autograd.grad(V, uu)
    return g / V0


def _full_plan(ref: HermiteMesh, free: Tensor, dofs: Tensor | None = None) -> dict[str, Tensor]:
    """Where each local pair (l, m) of the element blocks (over the local DOFs ``dofs``, default all) lands
    in the dense matrix over the free rows: fixed by the mesh, built once per fit. A pair's 3 × 3 coordinate
    block then goes to rows ``3·r + c`` (``r`` the free row's position, ``c`` the coordinate: row-major like
    ``u[free]``)."""
    idx, coef = ref.dof_map(dofs)
    E, L, J = idx.shape
    dev = ref.device
    nf = len(free)
    pos = torch.full((ref.n_params,), -1, dtype=torch.long, device=dev)
    pos[free] = torch.arange(nf, device=dev)
    prow = pos[idx]  # (E, L, J)
    flat = torch.arange(E * L * L, device=dev).reshape(E, L, L)
    src, dst, val = [], [], []
    for j in range(J):
        for k in range(J):
            c = coef[:, :, j, None] * coef[:, None, :, k]
            pr, pc = prow[:, :, j, None], prow[:, None, :, k]
            keep = (c != 0) & (pr >= 0) & (pc >= 0)
            src.append(flat[keep])
            dst.append((pr * nf + pc).expand_as(keep)[keep])
            val.append(c[keep])
    ff = (3 * free[:, None] + torch.arange(3, device=dev)).reshape(-1)
    src_t = torch.cat(src)
    # Flat positions of each kept pair's 3 × 3 block in (E, L·3, L·3) blocks: entry (e, (l, c), (m, d)).
    e, lm = src_t // (L * L), src_t % (L * L)
    c, d = torch.arange(3, device=dev).repeat_interleave(3), torch.arange(3, device=dev).repeat(3)
    rows = (e * L + lm // L)[:, None] * 3 + c
    gather = (rows * (3 * L) + (lm % L)[:, None] * 3 + d).reshape(-1)
    return {"gather": gather, "dst": torch.cat(dst), "coef": torch.cat(val), "nf": torch.tensor(nf), "ff": ff}


def _dense(plan: dict[str, Tensor], blk: Tensor) -> Tensor:
    """The dense ``(3·nf, 3·nf)`` matrix of element blocks ``(E, L·3, L·3)`` (rows ``(l, c)``) over the free
    unknowns: each local pair's 3 × 3 block scattered once (:func:`_full_plan`)."""
    nf = int(plan["nf"])
    pairs = blk.reshape(-1).index_select(0, plan["gather"]).reshape(-1, 9)  # only the kept pairs
    D = torch.zeros(nf * nf, 9, dtype=blk.dtype, device=blk.device)
    D.index_add_(0, plan["dst"], pairs * plan["coef"][:, None])
    return D.reshape(nf, nf, 3, 3).permute(0, 2, 1, 3).reshape(3 * nf, 3 * nf)


def _full_preconditioner(
    plan: dict[str, Tensor], Hq: Tensor | None, Hv: Tensor | None, gvol: Tensor | None,
    Hq_dense: Tensor | None = None,
) -> dict[str, Tensor] | None:
    """Dense Cholesky factor of the Hessian approximation over every free scalar unknown (3 per free row).

    ``Hq`` ``(E, L·3, L·3)`` are the quadratic terms' coupled Hessian blocks (rows ``(l, c)``; a separable
    form's are ``H ⊗ I₃``: :meth:`ElementQuadratic.coupled_hessian`), ``Hv`` the volume term's Gauss–Newton
    blocks, ``gvol`` ``(P, 3)`` the scaled global volume gradient (a rank-one term); ``plan`` from
    :func:`_full_plan`. Returns ``U = Lᵀ`` (upper) with ``L Lᵀ = H``: the change of variables y = U Δu makes
    the inner problem's Hessian close to the identity; and ``Hq``, the quadratic terms' exact dense Hessian
    ``(n, n)`` (the inner solve evaluates them with it: one matrix-vector product per evaluation).
    ``None`` if the matrix is not positive definite even with a diagonal shift (the caller falls back to
    node blocks). ``Hq_dense``, when given (the same round's quadratic terms), is used instead of ``Hq``.
    """
    if Hq_dense is None:
        Hq_dense = _dense(plan, Hq)
    dev, dt = Hq_dense.device, Hq_dense.dtype
    Hf = Hq_dense + _dense(plan, Hv) if Hv is not None else Hq_dense.clone()
    if gvol is not None:
        g = gvol.reshape(-1)[plan["ff"]]
        Hf = Hf + g[:, None] * g[None, :]
    d = torch.diagonal(Hf)  # a view: the shifts below are added in place
    scale = d[d > 0].mean() if bool((d > 0).any()) else torch.tensor(1.0, dtype=dt, device=dev)
    d.add_(torch.where(d > 1e-12 * scale, torch.zeros_like(d), scale * torch.ones_like(d)))
    added = 0.0
    for shift in (1e-12, 1e-9, 1e-6, 1e-3):
        d.add_((shift - added) * scale)
        added = shift
        Lc, info = torch.linalg.cholesky_ex(Hf)
        if int(info) == 0:
            return {"U": Lc.transpose(0, 1).contiguous(), "Hq": Hq_dense}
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
    (res,) = fit_surfaces(
        mesh,
        [points],
        options,
        weights=None if weights is None else [weights],
        normals=None if normals is None else [normals],
        attachments=None if attachments is None else [attachments],
        truth=None if truth is None else [truth],
        callback=None if callback is None else (lambda b, rec: callback(rec)),
        initial=None if initial is None else [initial],
        device=device,
        dtype=dtype,
    )
    if isinstance(res, BaseException):
        raise res
    return res


def _pad(rows: Sequence[Tensor | None], n: int, width: tuple[int, ...], fill, dtype, device) -> Tensor:
    """Stack per-subject tensors ``(n_b, *width)`` into ``(B, n, *width)``, padding with ``fill``."""
    out = torch.full((len(rows), n, *width), fill, dtype=dtype, device=device)
    for b, r in enumerate(rows):
        if r is not None and len(r):
            out[b, : len(r)] = torch.as_tensor(r, dtype=dtype, device=device)
    return out


def _per_subject_mean(q: ElementQuadratic, wsum: Tensor) -> ElementQuadratic:
    """A batched sum form ``(B, ...)`` divided by each subject's total weight: a weighted mean (mm²)."""
    s = 1.0 / wsum.clamp_min(1e-300)
    return ElementQuadratic(q.H * s[:, None, None, None], q.b * s[:, None, None, None], q.c * s, 1.0, None, q.dofs)


def fit_surfaces(
    mesh: HermiteMesh,
    points: Sequence[Tensor],
    options: FitOptions | None = None,
    *,
    weights: Sequence[Tensor | None] | None = None,
    normals: Sequence[Tensor | None] | None = None,
    attachments: Sequence[tuple[Tensor, Tensor, Tensor] | None] | None = None,
    truth: Sequence[Callable[[HermiteMesh], float] | None] | None = None,
    callback: Callable[[int, dict], None] | None = None,
    initial: Sequence[Tensor | None] | None = None,
    device=None,
    dtype: torch.dtype = torch.float64,
    measure_reference: bool = True,
) -> list[FitResult | FitError]:
    """Fit one template to B subjects' points as one batched problem (the leading batch dimension of the
    parameters): one projection, one objective evaluation and one inner solver call serve all subjects.

    Subjects are independent: each has its own data weights, attachment points, preconditioner, L-BFGS
    history and line search (:mod:`facemorph.lbfgs`), ICP stopping test and failure checks. A subject
    that converges or fails is held fixed while the others go on; a failure (divergence, inverted
    elements) is returned in its place as a :class:`FitError` and does not stop the others.

    Args are as for :func:`fit_surface`, each one a sequence with one entry per subject (``None`` entries
    allowed); ``callback(b, record)`` is called after each subject's round. With ``measure_reference``
    False and starts given (a caller that fits round by round and keeps the reference's metrics), the data
    are not projected onto the reference: ``rms_initial`` / ``max_initial`` are then the start's.

    Returns:
        one :class:`FitResult` or :class:`FitError` per subject, in order.

    Raises:
        MeshError: bad input (NaN points, missing group, no usable data for a subject: named by index).
    """
    from .lbfgs import lbfgs
    from .projection import project_to_faces

    opts = options or FitOptions()
    t_start = time.perf_counter()
    ref = mesh.to(device=device, dtype=dtype)
    if ref.batch_shape != ():
        raise MeshError("the template must be one mesh (the subjects are the batch)")
    B = len(points)
    if B == 0:
        raise MeshError("no subjects to fit")

    def per(seq, name):
        if seq is None:
            return [None] * B
        seq = list(seq)
        if len(seq) != B:
            raise MeshError(f"{name}: {len(seq)} entries for {B} subjects")
        return seq

    weights, normals, attachments = per(weights, "weights"), per(normals, "normals"), per(attachments, "attachments")
    truth, initial = per(truth, "truth"), per(initial, "initial")
    dev = ref.device
    pts_l = []
    for b, pb in enumerate(points):
        pb = torch.as_tensor(pb, dtype=dtype, device=dev)
        who = f"subject {b}: " if B > 1 else ""
        if pb.dim() != 2 or pb.shape[1] != 3 or pb.shape[0] == 0:
            raise MeshError(f"{who}points must have shape (N, 3) with N > 0, got {tuple(pb.shape)}")
        if not bool(torch.isfinite(pb).all()):
            bad = torch.nonzero(~torch.isfinite(pb).all(-1)).reshape(-1)
            raise MeshError(f"{who}{len(bad)} data point(s) are not finite (NaN/inf), first indices {bad[:10].tolist()}")
        pts_l.append(pb)
    n_pts = [len(pb) for pb in pts_l]
    N = max(n_pts)
    # Padding rows repeat the subject's first point with weight 0: they project like real points and
    # contribute nothing.
    pts = torch.stack([torch.cat([pb, pb[:1].expand(N - len(pb), 3)]) for pb in pts_l])
    real = torch.arange(N, device=dev)[None, :] < torch.as_tensor(n_pts, device=dev)[:, None]
    base_w = real.to(dtype) * _pad(weights, N, (), 1.0, dtype, dev)
    nrm = None if all(x is None for x in normals) else _pad(normals, N, (3,), 0.0, dtype, dev)
    faces = ref.faces_of(opts.group)
    ref.check_inverted(opts.check_samples)

    u0 = ref.params.detach().clone()
    free = torch.as_tensor(free_rows(ref, opts.fixed), device=dev)
    if len(free) == 0:
        raise MeshError("every parameter is held fixed: nothing to fit")
    u_start = u0.expand(B, *u0.shape).clone()
    for b, init in enumerate(initial):
        if init is None:
            continue
        init = torch.as_tensor(init, dtype=dtype, device=dev).detach()
        if init.shape != u0.shape or not bool(torch.isfinite(init).all()):
            raise MeshError(f"initial parameters must be finite with shape {tuple(u0.shape)}, got {tuple(init.shape)}")
        u_start[b] = u0.index_copy(0, free, init[free])
        ref.with_params(u_start[b]).check_inverted(opts.check_samples)
    J0, gw, V0 = reference_jacobians(ref)
    # Forms over the mesh's live local DOFs: without cross derivatives half of a tricubic element's are zero.
    live = ref.live_dofs()
    smooth = smoothing_term(ref, faces, opts.alpha, opts.beta, dofs=live)
    if opts.volume_smoothing:
        smooth = (
            smooth.unshifted(ref) + volume_smoothing_term(ref, opts.volume_smoothing, opts.volume_smoothing, dofs=live).unshifted(ref)
        )
    attach = None
    if any(a is not None for a in attachments):
        A = max(len(a[0]) for a in attachments if a is not None)
        ae = _pad([None if a is None else a[0] for a in attachments], A, (), 0, torch.long, dev)
        axi = _pad([None if a is None else a[1] for a in attachments], A, (3,), 0.5, dtype, dev)
        at = _pad([None if a is None else a[2] for a in attachments], A, (3,), 0.0, dtype, dev)
        aw = _pad([None if a is None else torch.ones(len(a[0])) for a in attachments], A, (), 0.0, dtype, dev)
        q = quadratic_from_points(ref, ae, axi, at, aw, dofs=live)
        attach = _per_subject_mean(q, aw.sum(-1) / opts.attachment_weight)

    # Preconditioning: L-BFGS works on y with u_free = u_round_free + S y per subject, S S^T ≈ H⁻¹ for the
    # round's Hessian approximation H (quadratic terms exact, volume terms Gauss–Newton): a dense Cholesky
    # factor (S = U⁻¹) up to full_limit free unknowns, else per-node blocks (S = L⁻ᵀ per node). A node's
    # value and derivatives are strongly coupled and differ in scale by element sizes, and the volume
    # term couples coordinates and neighbouring nodes; without this the inner solves crawl.
    use_full = opts.preconditioner == "full" or (opts.preconditioner == "auto" and 3 * len(free) <= opts.full_limit)
    plan = _full_plan(ref, free, live) if use_full else None
    pre: dict[str, Tensor] = {}

    def one_preconditioner(quads: list[ElementQuadratic], u: Tensor, node: bool = False,
                           Hq_dense: Tensor | None = None) -> dict[str, Tensor]:
        # The Hessian of s·tr(XᵀHX) is 2sH: coupled blocks (E, 3L, 3L) for the full factor, each
        # coordinate's mean block (E, L, L) for node blocks.
        if use_full and not node:
            Hq = None if Hq_dense is not None else sum(2 * q.scale * q.coupled_hessian() for q in quads)
            Hv = _volume_gauss_newton_full(ref, u, J0, gw, V0, opts.volume_local, live) if opts.volume_local else None
            gv = _global_volume_gradient(ref, u, gw, V0) * math.sqrt(2 * opts.volume_global) if opts.volume_global else None
            full = _full_preconditioner(plan, Hq, Hv, gv, Hq_dense)
            if full is not None:
                return full
            log.warning("full preconditioner not positive definite: using node blocks")
        H = sum(2 * q.scale * q.coordinate_mean() for q in quads)
        if opts.volume_local or opts.volume_global:
            H = H + _volume_gauss_newton(ref, u, J0, gw, V0, opts.volume_local, opts.volume_global, live)
        if live is not None:  # node blocks need every local DOF (their node-label layout)
            L = ref.n_local
            Hfull = H.new_zeros(H.shape[0], L, L)
            Hfull[:, live[:, None], live[None, :]] = H
            H = Hfull
        return _node_block_preconditioner(ref, free, H)

    def set_preconditioner(data: ElementQuadratic, u: Tensor, cache: dict[int, Tensor]) -> None:
        """Preconditioners of every subject at ``u``; ``cache`` keeps each subject's dense quadratic Hessian
        for the rest of the round (it depends on the round's projections only)."""
        quads = []
        for b in range(B):
            qb = [ElementQuadratic(data.H[b], data.b[b], data.c[b], dofs=live), smooth]
            if attach is not None:
                qb.append(ElementQuadratic(attach.H[b], attach.b[b], attach.c[b], dofs=live))
            quads.append(qb)
        parts = [one_preconditioner(quads[b], u[b], Hq_dense=cache.get(b)) for b in range(B)]
        for b, p_ in enumerate(parts):
            if "Hq" in p_:
                cache[b] = p_["Hq"]
        if any("U" in p_ for p_ in parts) and not all("U" in p_ for p_ in parts):
            # a subject fell back to node blocks: node blocks for all (one kind per batched solve)
            parts = [p_ if "S" in p_ else one_preconditioner(quads[b], u[b], node=True) for b, p_ in enumerate(parts)]
        pre.clear()
        if "U" in parts[0]:
            pre["U"] = torch.stack([p_["U"] for p_ in parts])
            pre["Hq"] = torch.stack([p_["Hq"] for p_ in parts])
        else:
            pre.update(S=torch.stack([p_["S"] for p_ in parts]), slot=parts[0]["slot"], n_slots=parts[0]["n_slots"])

    nf = len(free)

    def params_of(y: Tensor, base: Tensor, with_step: bool = False):
        """Parameters ``(B, P, 3)`` from preconditioned variables ``y`` ``(B, nf·3)`` around ``base`` (and,
        with ``with_step``, the step of the free unknowns ``(B, nf, 3)``)."""
        if "U" in pre:
            step = torch.linalg.solve_triangular(pre["U"], y[..., None], upper=True).reshape(B, nf, 3)
        else:
            packed = torch.zeros(B, pre["n_slots"], 3, dtype=dtype, device=dev).index_copy(1, pre["slot"], y.reshape(B, nf, 3))
            S = pre["S"]
            step = (S @ packed.reshape(B, S.shape[1], -1, 3)).reshape(B, -1, 3).index_select(1, pre["slot"])
        u = base.index_copy(1, free, base[:, free] + step)
        return (u, step) if with_step else u

    smooth_u = smooth.unshifted(ref)

    def objective(u: Tensor, quad, with_min: bool = False):
        """F (and, with ``with_min``, the smallest J/J₀ at the Gauss points, or None without volume terms).
        ``quad`` is an :class:`ElementQuadratic` or the value of the quadratic terms, already evaluated."""
        f = quad(ref, u) if isinstance(quad, ElementQuadratic) else quad
        rmin = None
        if opts.volume_global or opts.volume_local:
            g, l, rmin = volume_terms(ref, u, J0, gw, V0, with_min=True, dofs=live)
            f = f + opts.volume_global * g + opts.volume_local * l
        return (f, rmin) if with_min else f

    def terms(u: Tensor, data: ElementQuadratic) -> dict[str, Tensor]:
        out = {"data": data(ref, u), "smoothing": smooth(ref, u)}
        if opts.volume_global or opts.volume_local:
            g, l = volume_terms(ref, u, J0, gw, V0, dofs=live)
            out["volume_global"] = opts.volume_global * g
            out["volume_local"] = opts.volume_local * l
        if attach is not None:
            out["attachment"] = attach(ref, u)
        return {k: v.expand(B) for k, v in out.items()}

    def measure(u: Tensor, start=None):
        """Project the data onto the fitting faces (fixed for the next inner solve), weigh, summarise;
        ``start``: the previous round's projection, which seeds the Newton solves (same result, fewer steps)."""
        with torch.no_grad():
            p = project_to_faces(ref.with_params(u), pts, faces=faces, resolution=opts.resolution, start=start)
        wt = _weights(p, opts, base_w, nrm)
        return p, wt, [projection_metrics(p.distance[b], wt[b]) for b in range(B)]

    def who(b: int) -> str:
        return f"subject {b}: " if B > 1 else ""

    # A start equal to the reference (a run's first round) needs no second projection.
    started = any(i is not None for i in initial) and not bool((u_start == u0).all())
    if started and not measure_reference:
        proj, w, m0 = measure(u_start)
        mcur = m0
    else:
        proj, w, m0 = measure(u0.expand(B, *u0.shape))  # rms_initial is the reference's
        mcur = m0
        if started:
            proj, w, mcur = measure(u_start)
    for b in range(B):
        if mcur[b]["points_used"] == 0:
            raise MeshError(f"{who(b)}no data point is usable (all beyond the group's boundary, the cut-off or the "
                            "normal test)")
        log.info("%sinitial data RMS %.4g mm over %d points", who(b), m0[b]["rms"], m0[b]["points_used"])
    m_start = list(mcur)
    history: list[list[dict]] = [[] for _ in range(B)]
    results: list[FitResult | FitError | None] = [None] * B
    active = torch.ones(B, dtype=torch.bool, device=dev)
    f_initial: list[float | None] = [None] * B
    prev_rms = [m["rms"] for m in mcur]
    u_round = u_start.clone()
    for outer in range(opts.max_outer):
        t_it = time.perf_counter()
        metric = _metric(proj, opts.sliding) if opts.sliding < 1 else None
        data = _per_subject_mean(quadratic_from_points(ref, proj.elements, proj.xi, pts, w, metric=metric, dofs=live), w.sum(-1))
        # All quadratic terms merged into one form for the inner solve (terms stay separate for reporting).
        quad = data + smooth_u + attach if attach is not None else data + smooth_u
        # One subject: evaluate without the batch dimension (the unbatched kernels are ~20 % faster).
        quad1 = ElementQuadratic(quad.H[0], quad.b[0], quad.c[0], dofs=live) if B == 1 else quad
        round_cache: dict[int, Tensor] = {}

        def inner(base: Tensor, act: Tensor, max_iter: int) -> tuple[Tensor, object]:
            """L-BFGS from ``base`` on variables preconditioned at ``base``; returns the parameters and info."""
            set_preconditioner(data, base, round_cache)
            dense = None
            if "Hq" in pre:
                # With the dense factor the quadratic terms are exactly f₀ + g₀ᵀδ + ½ δᵀ H δ in the step δ of
                # the free unknowns: one matrix-vector product per evaluation instead of element blocks and
                # their DOF map (the coupled blocks of a sliding data term are 3× wider in each direction).
                with torch.enable_grad():
                    ub = base.detach().clone().requires_grad_(True)
                    f0 = quad(ref, ub)
                    (g0,) = torch.autograd.grad(f0.sum(), ub)
                dense = (f0.detach(), g0[:, free].reshape(B, -1), pre["Hq"])

            def fun(y: Tensor) -> tuple[Tensor, ...]:
                with torch.enable_grad():
                    yy = y.detach().requires_grad_(True)
                    u, step = params_of(yy, base, with_step=True)
                    if dense is not None:
                        d = step.reshape(B, -1)
                        qv = dense[0] + (d * (dense[1] + 0.5 * (dense[2] @ d[..., None])[..., 0])).sum(-1)
                    if B == 1:
                        f, feas = objective(u[0], quad1 if dense is None else qv[0], with_min=True)
                        f, feas = f[None], None if feas is None else feas[None]
                    else:
                        f, feas = objective(u, quad if dense is None else qv, with_min=True)
                    (g,) = torch.autograd.grad(f.sum(), yy)
                # The smallest det J / J₀ at the Gauss points lets the line search refuse steps into folds.
                return (f.detach(), g) if feas is None else (f.detach(), g, feas)

            y, inf = lbfgs(fun, torch.zeros(B, nf * 3, dtype=dtype, device=dev), max_iter=max_iter,
                           history=opts.history_size, tol=opts.inner_tol, active=act, first_step=1.0)
            with torch.no_grad():
                return torch.where(act[:, None, None], params_of(y, base), base).detach(), inf

        # The round's first iteration is the Gauss–Newton step of its model, preconditioned at the round's
        # start. Where that does not already meet the tolerance, the preconditioner is rebuilt where the step
        # ended (the volume term's Hessian moves with a large step) and L-BFGS goes on from there: the
        # remaining steps are then nearly Newton steps (on the peer problem ~50 evaluations became ~5).
        # Both depend only on the round's start and projections, so a run continued from a checkpoint
        # (initial=) takes exactly the steps an uninterrupted one does (to the projections' rounding).
        u_first, info = inner(u_round, active, 1)
        evaluations = info.evaluations
        more = active & ~info.converged & (info.iterations > 0)
        u = u_first
        if opts.max_inner > 1 and bool(more.any()):
            u_more, info2 = inner(u_first, more, opts.max_inner - 1)
            u = torch.where(more[:, None, None], u_more, u_first)
            evaluations += info2.evaluations
        with torch.no_grad():
            tv_all = terms(u, data)
            if None in f_initial:
                f0_all = terms(u_start, data)
            u_round = torch.where(active[:, None, None], u, u_round).detach().clone()
            proj, w, mcur = measure(u_round, start=proj)
            V = ref.volume(params=u_round)
            V = V.expand(B) if V.dim() == 0 else V
        for b in range(B):
            if not bool(active[b]):
                continue
            tv = {k: float(v[b]) for k, v in tv_all.items()}
            total = sum(tv.values())
            if f_initial[b] is None:
                f_initial[b] = max(float(sum(v[b] for v in f0_all.values())), 1e-300)
            err = None
            cur = ref.with_params(u_round[b])
            if not all(math.isfinite(v) for v in tv.values()) or not bool(torch.isfinite(u_round[b]).all()):
                err = FitError(f"{who(b)}fit diverged at outer iteration {outer + 1}: non-finite objective or "
                               "parameters", history[b])
            elif total > opts.divergence_factor * f_initial[b]:
                err = FitError(f"{who(b)}fit diverged at outer iteration {outer + 1}: objective {total:.4g} > "
                               f"{opts.divergence_factor:g} × initial {f_initial[b]:.4g}", history[b])
            else:
                rep = cur.inverted_elements(opts.check_samples)
                if len(rep.elements):
                    err = FitError(
                        f"{who(b)}fit inverted {len(rep.elements)} element(s) at outer iteration {outer + 1}: "
                        f"identifiers {rep.element_ids[:20].tolist()}; raise the volume weight or the smoothing",
                        history[b], rep.element_ids.tolist(), cur,
                    )
            if err is not None:
                results[b] = err
                active[b] = False
                log.error("%s", err)
                continue
            mb = mcur[b]
            rec = {
                "iteration": outer + 1,
                **tv,
                "objective": total,
                "rms": mb["rms"],
                "max": mb["max"],
                "points_used": mb["points_used"],
                "volume_change_percent": 100 * (float(V[b]) - float(V0)) / float(V0),
                "min_jacobian": float(rep.min_jacobian.min()),
                "evaluations": evaluations,
                "time_s": time.perf_counter() - t_it,
            }
            if truth[b] is not None:
                rec["material_rms"] = float(truth[b](cur))
            history[b].append(rec)
            log.info(
                "%souter %d: data RMS %.4g mm, max %.4g, volume %+.4f %%, %d evaluations",
                who(b), rec["iteration"], rec["rms"], rec["max"], rec["volume_change_percent"], rec["evaluations"],
            )
            if callback is not None:
                callback(b, rec)
            if abs(prev_rms[b] - mb["rms"]) <= opts.tol * max(prev_rms[b], 1e-12):
                active[b] = False
            prev_rms[b] = mb["rms"]
        if not bool(active.any()):
            break

    t_total = time.perf_counter() - t_start
    for b in range(B):
        if results[b] is not None:
            continue
        h = history[b]
        metrics = {
            "rms_initial": m0[b]["rms"],
            "max_initial": m0[b]["max"],
            "rms_start": m_start[b]["rms"],
            "rms_final": mcur[b]["rms"],
            "max_final": mcur[b]["max"],
            "points_used": mcur[b]["points_used"],
            "points": n_pts[b],
            "volume_initial": float(V0),
            "volume_final": h[-1]["volume_change_percent"] / 100 * float(V0) + float(V0),
            "volume_change_percent": h[-1]["volume_change_percent"],
            "abs_volume_change_percent": abs(h[-1]["volume_change_percent"]),
            "min_jacobian": h[-1]["min_jacobian"],
            "iterations": len(h),
            "evaluations": sum(r["evaluations"] for r in h),
            "time_s": t_total,
        }
        if B > 1:
            metrics["batch_size"] = B
        if truth[b] is not None:
            metrics["material_rms_initial"] = float(truth[b](ref))
            metrics["material_rms_final"] = h[-1]["material_rms"]
        results[b] = FitResult(ref.with_params(u_round[b].clone()), metrics, h, opts)
    return results  # type: ignore[return-value]

