"""The fixed parts of a fit, built once before its rounds: the checked inputs padded to a batch, the free
rows, the quadratic priors (smoothing, attachments) and the Hessian's sparsity pattern (:class:`_Problem`)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
import torch
from torch import Tensor

from ..errors import MeshError, check_shape
from ..mesh import HermiteMesh, det3, gauss_dx_dxi
from .hessian import GN_ORDER
from .objective import (
    ElementQuadratic,
    length_scale,
    quadratic_from_points,
    reference_jacobians,
    smoothing_term,
    through_thickness_term,
    volume_smoothing_term,
    volume_terms,
)
from .options import FitOptions

if TYPE_CHECKING:
    from .precondition import HessianPattern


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


# ---------------------------------------------------------------------------------------------- set-up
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


def _take(proj, idx: Tensor):
    """The projection of the points ``idx`` (of one subject: ``proj`` has batch 1)."""
    return type(proj)(*[t.index_select(1, idx) for t in proj])


@dataclass
class _Problem:
    """What a fit holds fixed over its rounds (built once by :func:`_prepare`)."""

    opts: FitOptions
    ref: HermiteMesh
    pts: Tensor  # (B, N, 3)
    base_w: Tensor  # (B, N): 0 on padding rows
    normals: Tensor | None
    n_pts: list[int]
    faces: np.ndarray
    free: Tensor
    u0: Tensor  # (P, 3)
    live: Tensor | None
    J0: Tensor
    gw: Tensor
    V0: Tensor
    quad: ElementQuadratic  # smoothing (+ attachments), unshifted, (B,)-batched when there are attachments
    attach: ElementQuadratic | None
    smooth: ElementQuadratic
    pattern: HessianPattern
    length: float
    k_local: float
    k_global: float
    gn_reference: tuple[Tensor, Tensor, Tensor]  # reference Jacobians at the Gauss–Newton blocks' rule
    # the preconditioner's own stiffness (opts.preconditioner_smoothing), in no objective term
    stiffening: ElementQuadratic | None = None
    selected: Tensor | None = None  # (B, N) the points in use and their weights (_select), set by fit_surfaces
    lm: tuple | None = None  # landmarks (elements (B, K), xi (B, K, 3), targets (B, K, 3), data counts (B, K))
    edge_counts: tuple | None = None  # kept / excluded points beyond the free edge (B,) each
    # Derived from the fields above by __post_init__:
    quad_blocks: Tensor = field(init=False)  # the quadratic terms' Hessian as coupled blocks (B or 1, E, 3L, 3L)
    value_rows: Tensor = field(init=False)  # positions among the free rows of the nodes' positions (label 0)
    node_rows: Tensor = field(init=False)  # the parameter rows of the nodes' positions (label 0)
    check_dB: Tensor = field(init=False)  # (S, 3, L) first-derivative basis at the inverted-element check's grid
    check_J0: Tensor = field(init=False)  # (E, S) the reference's det J there

    def __post_init__(self) -> None:
        H = self.quad.coupled_hessian() * (2 * self.quad.scale)
        if self.stiffening is not None:
            H = H + self.stiffening.coupled_hessian() * (2 * self.stiffening.scale)
        # kept in the precision the preconditioner is assembled in (float32 on the CPU: _Preconditioners)
        H = H.to(torch.float32) if self.ref.device.type == "cpu" else H
        self.quad_blocks = H if H.dim() == 4 else H[None]
        from ..mesh import hermite

        self.node_rows = torch.nonzero(torch.as_tensor(self.ref.param_label, device=self.free.device) == 0).reshape(-1)
        self.value_rows = torch.nonzero(torch.as_tensor(self.ref.param_label, device=self.free.device)[self.free] == 0
                                        ).reshape(-1)
        grid = self.ref.sample_grid(self.opts.check_samples)
        dB = hermite.tensor_basis(self.ref.basis, grid, [(1, 0, 0), (0, 1, 0), (0, 0, 1)])
        self.check_dB = dB if self.live is None else dB.index_select(-1, self.live)
        with torch.no_grad():
            self.check_J0 = det3(gauss_dx_dxi(self.check_dB, self.ref.element_dofs(self.u0, self.live)))

    @property
    def B(self) -> int:
        return self.pts.shape[0]

    @property
    def nf(self) -> int:
        return len(self.free)

    def params(self, x: Tensor) -> Tensor:
        """Parameters ``(B, P, 3)`` from the free unknowns ``x`` ``(B, nf·3)``."""
        B = x.shape[0]
        return self.u0.expand(B, *self.u0.shape).index_copy(1, self.free, x.reshape(B, self.nf, 3))

    def unknowns(self, u: Tensor) -> Tensor:
        return u[:, self.free].reshape(u.shape[0], -1)

    def max_step(self, d: Tensor) -> Tensor:
        """The longest step ``t`` ``(B,)`` along directions ``d`` ``(B, n)`` that moves no node by more than
        the length scale ℓ: a trust radius for the line search's trial steps."""
        rows = d.reshape(d.shape[0], self.nf, 3)[:, self.value_rows]
        move = rows.norm(dim=-1).amax(-1) if rows.shape[1] else torch.zeros(d.shape[0], dtype=d.dtype)
        return torch.where(move > 0, self.length / move.clamp_min(torch.finfo(d.dtype).tiny), torch.ones_like(move))

    def volume(self, u: Tensor, with_min: bool = False):
        """The volume terms' weighted sum ``(B,)``, or None without volume terms; with ``with_min`` also the
        smallest J/J₀ over the Gauss points and the inverted-element check's sample grid ``(B,)`` (detached):
        the line search's feasibility measure, so that no step folds an element between the Gauss points."""
        if not (self.k_local or self.k_global):
            return (None, None) if with_min else None  # no volume term: nothing holds folds off anyway
        g, l, rmin = volume_terms(self.ref, u, self.J0, self.gw, self.V0, with_min=True, dofs=self.live)
        f = self.k_global * g + self.k_local * l
        if not with_min:
            return f
        with torch.no_grad():
            Jc = det3(gauss_dx_dxi(self.check_dB, self.ref.element_dofs(u.detach(), self.live)))  # (B, E, S)
            rc = (Jc / self.check_J0).flatten(-2).amin(-1)
        return f, torch.minimum(rmin, rc)


def _check_scale(ref: HermiteMesh, faces: np.ndarray, points: Sequence[Tensor], group: str) -> None:
    """Data and model in the same units and place: the data's extent (bounding-box diagonal) within 10× of
    the fitted faces', and the data's centre within that many extents of them. A scan in metres on a mesh in
    millimetres (1000×), or an unregistered scan, is an error before any work, not a fit that moves the mesh
    rigidly and reports a tiny RMS."""
    with torch.no_grad():
        V = ref.tessellate(None, 2, faces=faces).vertices.reshape(-1, 3)
    lo, hi = V.amin(0), V.amax(0)
    ext = float((hi - lo).norm())
    for b, p in enumerate(points):
        who = f"subject {b}: " if len(points) > 1 else ""
        plo, phi = p.amin(0), p.amax(0)
        pext = float((phi - plo).norm())
        ratio = pext / max(ext, 1e-300)
        if not 0.1 <= ratio <= 10.0 and len(p) > 1:
            raise MeshError(f"{who}the data's extent is {pext:.4g} (bounding-box diagonal) and the {group!r} faces' is "
                            f"{ext:.4g} mesh units: {ratio:.3g}× apart. Are they in the same units (a scan in metres on "
                            "a mesh in millimetres is 1000×)? Convert one (runs: scan.units) or register the scan first")
        gap = float((0.5 * (plo + phi) - 0.5 * (lo + hi)).norm())
        if gap > 10.0 * max(ext, pext):
            raise MeshError(f"{who}the data's centre lies {gap:.4g} mesh units from the {group!r} faces' (their extent "
                            f"{ext:.4g}): the data are not in the model's frame (register the scan first)")


_PATTERNS: dict[tuple, object] = {}


def _pattern(ref: HermiteMesh, free: Tensor, live: Tensor | None):
    """The Hessian pattern of a template's free unknowns, kept for the last few templates (a batch, a bench
    or a notebook fits one template many times; the pattern and its band ordering depend on the topology
    only)."""
    from .precondition import HessianPattern

    key = (ref.dof_index.cpu().numpy().tobytes(), ref.dof_coef.cpu().numpy().tobytes(), free.cpu().numpy().tobytes(),
           None if live is None else live.cpu().numpy().tobytes(), str(ref.device), str(ref.dtype))
    pat = _PATTERNS.get(key)
    if pat is None:
        if len(_PATTERNS) >= 4:
            _PATTERNS.pop(next(iter(_PATTERNS)))
        pat = _PATTERNS[key] = HessianPattern(ref, free, live)
    return pat


def _prepare(mesh, points, opts, weights, normals, attachments, initial, device, dtype) -> tuple[_Problem, Tensor]:
    """Check the inputs and build the fixed parts of the fit; returns them and the start ``(B, P, 3)``."""
    ref = mesh.to(device=device if device is not None else mesh.device, dtype=dtype if dtype is not None else mesh.dtype)
    dtype = ref.dtype
    if ref.batch_shape != ():
        raise MeshError("the template must be one mesh (the subjects are the batch)")
    if ref.dim != 3:
        raise MeshError(f"the fit needs a volume (3-D) mesh, got dimension {ref.dim}")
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

    weights, normals, attachments, initial = (per(weights, "weights"), per(normals, "normals"),
                                              per(attachments, "attachments"), per(initial, "initial"))
    dev = ref.device
    pts_l = _checked_points(points, weights, dtype, dev)
    n_pts = [len(pb) for pb in pts_l]
    N = max(n_pts)
    from ..resources import check_memory, fit_memory

    check_memory(fit_memory(B * N, torch.finfo(dtype).bits // 8) if dev.type == "cpu" else 0.0,
                 f"a fit of {B} x {N} data points",
                 "keep fewer points (a run config's scan.max_points or scan.voxel_size, fit-surface --max-points)")
    # Padding rows repeat the subject's first point with weight 0: they project like real points and
    # contribute nothing.
    pts = torch.stack([torch.cat([pb, pb[:1].expand(N - len(pb), 3)]) for pb in pts_l])
    real = torch.arange(N, device=dev)[None, :] < torch.as_tensor(n_pts, device=dev)[:, None]
    base_w = real.to(dtype) * _pad(weights, N, (), 1.0, dtype, dev)
    nrm = None if all(x is None for x in normals) else _pad(normals, N, (3,), 0.0, dtype, dev)
    faces = ref.faces_of(opts.group)
    ref.check_inverted(opts.check_samples)
    _check_scale(ref, faces, pts_l, opts.group)
    u0 = ref.params.detach().clone()
    free = torch.as_tensor(free_rows(ref, opts.fixed), device=dev)
    if len(free) == 0:
        raise MeshError("every parameter is held fixed: nothing to fit")
    u_start = _start(ref, u0, free, initial, opts)
    J0, gw, V0 = reference_jacobians(ref)
    # Forms over the mesh's live local DOFs: without cross derivatives half of a tricubic element's are zero.
    live = ref.live_dofs()
    rel = opts.smoothing_units == "relative"
    ell = length_scale(ref, faces)
    smooth = _smoothing(ref, faces, opts, live, ell if rel else None)
    attach = _attachment_form(ref, attachments, opts, live)
    quad = smooth if attach is None else attach + ElementQuadratic(smooth.H[None], smooth.b[None], smooth.c[None],
                                                                   dofs=live)
    kv = ell**2 if rel else 1.0
    # The stiffening in the dimensionless (relative) form whatever smoothing_units say: a fraction of the
    # volume terms' weights (mm²: × ℓ² when relative, as given when "xi"), per ℓ².
    ps = opts.preconditioner_smoothing * (opts.volume_local + opts.volume_global) * (kv / ell**2)
    stiff = volume_smoothing_term(ref, ps, ps, dofs=live, length=ell) if ps else None
    prob = _Problem(opts, ref, pts, base_w, nrm, n_pts, faces, free, u0, live, J0, gw, V0, quad, attach, smooth,
                    _pattern(ref, free, live), ell, opts.volume_local * kv, opts.volume_global * kv,
                    reference_jacobians(ref, GN_ORDER), stiff)
    return prob, u_start


def _checked_points(points, weights, dtype, dev) -> list[Tensor]:
    """The subjects' points as ``(N_b, 3)`` tensors, checked with their weights (a subject named by index)."""
    B = len(points)
    pts_l = []
    for b, pb in enumerate(points):
        pb = torch.as_tensor(pb, dtype=dtype, device=dev)
        who = f"subject {b}: " if B > 1 else ""
        check_shape("points", pb, ("N", 3), nonempty=True, prefix=who)
        if not bool(torch.isfinite(pb).all()):
            bad = torch.nonzero(~torch.isfinite(pb).all(-1)).reshape(-1)
            raise MeshError(f"{who}{len(bad)} data point(s) are not finite (NaN/inf), first indices {bad[:10].tolist()}")
        if weights[b] is not None:
            wb = torch.as_tensor(weights[b], dtype=dtype)
            if wb.shape != (len(pb),) or not bool(torch.isfinite(wb).all()) or bool((wb < 0).any()):
                raise MeshError(f"{who}weights must be {len(pb)} finite values >= 0")
        pts_l.append(pb)
    return pts_l


def _start(ref: HermiteMesh, u0: Tensor, free: Tensor, initial, opts: FitOptions) -> Tensor:
    """The subjects' start ``(B, P, 3)``: the reference, or their ``initial`` parameters in the free rows
    (checked: finite, the right shape, no inverted element)."""
    u_start = u0.expand(len(initial), *u0.shape).clone()
    for b, init in enumerate(initial):
        if init is None:
            continue
        init = torch.as_tensor(init, dtype=ref.dtype, device=ref.device).detach()
        if init.shape != u0.shape or not bool(torch.isfinite(init).all()):
            raise MeshError(f"initial parameters must be finite with shape {tuple(u0.shape)}, got {tuple(init.shape)}")
        u_start[b] = u0.index_copy(0, free, init[free])
        ref.with_params(u_start[b]).check_inverted(opts.check_samples)
    return u_start


def _smoothing(ref: HermiteMesh, faces: np.ndarray, opts: FitOptions, live, length: float | None) -> ElementQuadratic:
    """The smoothing priors' form (surface, volume, through-thickness, displacement), unshifted."""
    smooth = smoothing_term(ref, faces, opts.alpha, opts.beta, dofs=live, length=length).unshifted(ref)
    if opts.volume_smoothing:
        smooth = smooth + volume_smoothing_term(ref, opts.volume_smoothing, opts.volume_smoothing, dofs=live,
                                                length=length).unshifted(ref)
    if opts.through_thickness:
        dirs = np.unique((faces[:, 1] - 1) // 2)
        if len(dirs) != 1:
            raise MeshError(f"through_thickness needs the faces of group {opts.group!r} to share one ξ direction "
                            f"(the wall's); they lie across directions {sorted((dirs + 1).tolist())}")
        smooth = smooth + through_thickness_term(ref, opts.through_thickness, int(dirs[0]), length=length,
                                                 dofs=live).unshifted(ref)
    if opts.displacement:
        from .objective import displacement_term

        smooth = smooth + displacement_term(ref, opts.displacement, dofs=live).unshifted(ref)
    return smooth


def _attachment_form(ref: HermiteMesh, attachments, opts: FitOptions, live) -> ElementQuadratic | None:
    """The attachments' form ``(B, ...)``, each subject's the mean over its points × ``attachment_weight``;
    None without attachments."""
    if not any(a is not None for a in attachments):
        return None
    dtype, dev = ref.dtype, ref.device
    A = max(len(a[0]) for a in attachments if a is not None)
    ae = _pad([None if a is None else a[0] for a in attachments], A, (), 0, torch.long, dev)
    axi = _pad([None if a is None else a[1] for a in attachments], A, (3,), 0.5, dtype, dev)
    at = _pad([None if a is None else a[2] for a in attachments], A, (3,), 0.0, dtype, dev)
    aw = _pad([None if a is None else torch.ones(len(a[0])) for a in attachments], A, (), 0.0, dtype, dev)
    q = quadratic_from_points(ref, ae, axi, at, aw, dofs=live)
    return _per_subject_mean(q, aw.sum(-1) / opts.attachment_weight)
