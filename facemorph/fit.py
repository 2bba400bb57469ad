"""Volume-preserving surface fitting: ICP rounds × a preconditioned L-BFGS inner solve (the paper's §II.A).

The objective (``docs/design.md``) is F = F_D + F_S + F_V + F_A over the free nodal parameters:

- **data** ``F_D``: by default the *point-to-surface* distance, the mean of ``w_d dist(x_d, S(u))²``: every
  evaluation re-projects the points onto the current surface (warm-started, :func:`~facemorph.projection.reproject`)
  and differentiates ``‖x(e_d, ξ_d; u) − x_d‖²`` at the closest points by autograd (at a closest point the
  residual is normal to the surface, or to the free edge it lies beyond, so the gradient at fixed ξ is the
  exact gradient: the envelope theorem). ``data="point"`` is the paper's point-to-point term with material
  points fixed for a round (``sliding`` < 1 weighs their tangential part less);
- smoothing ``F_S``, volume ``F_V``, a through-thickness prior and attachments ``F_A``: :mod:`facemorph.objective`,
  with dimensionless weights (``smoothing_units="relative"``) scaled by the model's length scale.

Each ICP round projects the data exactly (:func:`~facemorph.projection.project_to_faces`), decides the
points' weights (boundary rule, cut-off, normals, robust loss), assembles the Gauss–Newton Hessian of the
round (data through the normal projector, the quadratic terms exactly, the volume terms by Gauss–Newton)
and factors it once (:mod:`facemorph.precondition`); L-BFGS (:mod:`facemorph.lbfgs`, one history and line
search per subject) uses that factor as its initial inverse Hessian, so its first step is the Gauss–Newton
step. A fit stops when the predicted remaining decrease, the relative change of the data RMS or the
noise floor says so, and reports which (``metrics["stop_reason"]``). Divergence and inverted elements are
:class:`FitError`, never a result.

This module imports torch and numpy only.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from typing import Callable, Mapping, Sequence

import numpy as np
import torch
from torch import Tensor

from .errors import FacemorphError, MeshError
from .mesh import HermiteMesh, det3, gauss_dx_dxi
from .objective import (
    ElementQuadratic,
    length_scale,
    quadratic_from_points,
    reference_jacobians,
    robust_weights,
    smoothing_term,
    through_thickness_term,
    volume_smoothing_term,
    volume_terms,
)

__all__ = ["FitOptions", "FitResult", "FitError", "Landmarks", "landmark_report", "fit_surface", "fit_surfaces",
           "projection_metrics", "free_rows", "STOP_REASONS"]

log = logging.getLogger(__name__)

#: Gauss order of the volume terms' Gauss–Newton blocks: the objective's own 5-point rule (a 3-point rule
#: misjudged the softest modes' curvature by 1.6×, and L-BFGS then crept).
GN_ORDER = 5
#: A round factors its Gauss–Newton Hessian a second time (after its first step) only below this cost
#: (n·b² flops of the banded factorization, about a second on one core); above it, once a round.
REFACTOR_FLOPS = 5e10

#: Why a fit stopped (``metrics["stop_reason"]``).
STOP_REASONS = {
    "decrease": "the predicted remaining decrease fell below decrease_tol",
    "rms_change": "the data RMS changed by less than tol in a round",
    "noise": "the data RMS reached the scan's noise level",
    "max_outer": "max_outer rounds were run",
    "stopped": "the caller's on_round hook stopped it (e.g. a run's own round budget)",
}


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
    """Settings of :func:`fit_surface`.

    Weights are dimensionless (``smoothing_units="relative"``, the default): every prior is measured against
    the data term (mm²) through the model's length scale ℓ (:func:`facemorph.objective.length_scale`: the
    tissue's mean thickness under the fitted faces), so one value serves any element size and unit. With
    ``smoothing_units="xi"`` the smoothing weights are the paper's (mm² per unit ξ) and the volume weights
    are in mm².
    """

    group: str = "skin"
    data: str = "surface"  # surface: point-to-surface, re-projected in the solve | point: fixed material points
    alpha: tuple[float, float] = (1e-2, 1e-2)  # first-order Sobolev weights of the surface (ξ₁, ξ₂ of the face)
    beta: tuple[float, float, float] = (1e-2, 1e-2, 1e-2)  # second-order weights (11, 12, 22)
    volume_smoothing: float = 1e-4  # Sobolev norm of the displacement over the volume (α = β)
    through_thickness: float = 0.0  # the displacement's gradient across the wall, over the volume
    displacement: float = 0.0  # the displacement itself, over the volume (rigid sliding costs something)
    smoothing_units: str = "relative"  # relative (dimensionless, × ℓ²) | xi (the paper's: mm² per unit ξ)
    volume_global: float = 0.0  # k of ((V − V₀)/V₀)² (× ℓ²)
    volume_local: float = 0.5  # k of ∫(J/J₀ − 1)² dV₀ / V₀ (× ℓ²; the default: pointwise incompressibility)
    attachment_weight: float = 1.0  # the attachments' share against the data (both are means)
    landmark_radius: float = 10.0  # mm: a landmark weighs as much as the data points within this radius of it
    landmark_loss: str = "cauchy"  # none | huber | cauchy | tukey: robust to a wrong landmark (IRLS per round)
    landmark_scale: float = 3.0  # mm: the landmark loss's knee
    fixed: tuple[str, ...] = ()  # node groups whose parameters are held fixed
    max_outer: int = 10  # ICP rounds at most
    max_inner: int = 20  # L-BFGS iterations per ICP round
    tol: float = 5e-3  # stop when the data RMS changes by less than this fraction in a round
    # stop when the predicted remaining decrease is below this × F after a round: 0.1 % of F is a data RMS
    # change of at most ~0.05 %, ten times under tol (measured on the shells, the box and three real faces)
    decrease_tol: float = 1e-3
    noise: float | None = None  # mm: the scan's noise, if known; a data RMS at or below it stops the fit
    inner_tol: float = 1e-4  # stop an inner solve when its predicted remaining decrease is below this × F
    # (ten times tighter than decrease_tol: a round solves no closer than the fit's own stopping test needs)
    cutoff: float | None = None  # mm: points farther than this from the surface are ignored
    normal_angle: float | None = 60.0  # degrees: max angle between data normal and surface normal
    robust: str = "none"  # none | huber | cauchy | tukey (IRLS in the outer loop)
    robust_scale: float = 1.0  # mm
    exclude_boundary: bool | str = "auto"  # points whose closest point is on the group's free edge: True
    # excludes them, False keeps them, auto keeps those within edge_width noise widths of the surface
    edge_width: float = 3.0  # the auto rule's width, in robust noise widths of the interior points
    sliding: float = 1.0  # data="point" only: weight of a residual's tangential part (1: point-to-point)
    resolution: int = 8  # projection seed tessellation per face
    history_size: int = 20
    divergence_factor: float = 1e3  # objective above this × its initial value means divergence
    check_samples: int = 6  # per-direction samples for the inverted-element check
    preconditioner: str = "auto"  # auto | banded | sparse | dense | node (facemorph.precondition)

    def __post_init__(self) -> None:
        for name in ("volume_global", "volume_local", "volume_smoothing", "through_thickness", "displacement",
                     "attachment_weight", "robust_scale", "inner_tol", "tol", "decrease_tol", "edge_width",
                     "divergence_factor", "landmark_radius", "landmark_scale"):
            v = getattr(self, name)
            if not math.isfinite(v) or v < 0:
                raise ValueError(f"{name} must be a finite number >= 0, got {v}")
        for name in ("alpha", "beta"):
            if any(not math.isfinite(a) or a < 0 for a in getattr(self, name)):
                raise ValueError(f"{name} must be finite numbers >= 0, got {getattr(self, name)}")
        for name in ("cutoff", "noise", "normal_angle"):
            v = getattr(self, name)
            if v is not None and (not math.isfinite(v) or v <= 0):
                raise ValueError(f"{name} must be a finite number > 0 (or null), got {v}")
        if self.max_outer < 1 or self.max_inner < 1:
            raise ValueError("max_outer and max_inner must be >= 1")
        if self.resolution < 1 or self.history_size < 1 or self.check_samples < 1:
            raise ValueError("resolution, history_size and check_samples must be >= 1")
        if not 0.0 <= self.sliding <= 1.0:
            raise ValueError(f"sliding must be in [0, 1], got {self.sliding}")
        if self.data not in ("surface", "point"):
            raise ValueError(f"data must be surface or point, got {self.data!r}")
        if self.smoothing_units not in ("relative", "xi"):
            raise ValueError(f"smoothing_units must be relative or xi, got {self.smoothing_units!r}")
        for name in ("robust", "landmark_loss"):
            if getattr(self, name) not in ("none", "huber", "cauchy", "tukey"):
                raise ValueError(f"{name} must be none, huber, cauchy or tukey, got {getattr(self, name)!r}")
        for name in ("landmark_radius", "landmark_scale", "robust_scale"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if self.exclude_boundary not in (True, False, "auto"):
            raise ValueError(f"exclude_boundary must be true, false or auto, got {self.exclude_boundary!r}")
        from .precondition import KINDS

        if self.preconditioner not in KINDS:
            raise ValueError(f"preconditioner must be one of {', '.join(KINDS)}, got {self.preconditioner!r}")


@dataclass
class Landmarks:
    """Named material points of the model pulled to a subject's landmarks: ``elements`` ``(K,)`` and ``xi``
    ``(K, 3)`` of the model's landmarks (material points, e.g. on the skin), ``targets`` ``(K, 3)`` the
    subject's landmarks in the model's frame (mm), ``names`` (for reports).

    In the fit each landmark weighs as much as the data within ``FitOptions.landmark_radius`` of it (the
    count of the selected data points there; at least one point's worth), and a robust loss
    (``landmark_loss``, knee ``landmark_scale``) lets a wrong one go.
    """

    elements: Tensor
    xi: Tensor
    targets: Tensor
    names: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        self.elements = torch.as_tensor(self.elements).long().reshape(-1)
        self.xi = torch.as_tensor(self.xi, dtype=torch.float64).reshape(len(self.elements), -1)
        self.targets = torch.as_tensor(self.targets, dtype=torch.float64).reshape(-1, 3)
        if len(self.targets) != len(self.elements):
            raise MeshError(f"landmarks: {len(self.elements)} material points but {len(self.targets)} targets")
        if not bool(torch.isfinite(self.targets).all()) or not bool(torch.isfinite(self.xi).all()):
            raise MeshError("landmarks: targets and ξ must be finite")
        self.names = tuple(self.names) or tuple(f"landmark{i + 1}" for i in range(len(self.elements)))
        if len(self.names) != len(self.elements):
            raise MeshError(f"landmarks: {len(self.names)} names for {len(self.elements)} landmarks")

    def __len__(self) -> int:
        return len(self.elements)

    def errors(self, mesh: HermiteMesh) -> dict[str, float]:
        """Distance (mm) of every model landmark on ``mesh`` from its target."""
        with torch.no_grad():
            x = mesh.evaluate(self.elements.to(mesh.device), self.xi.to(mesh.device, mesh.dtype))
            d = (x - self.targets.to(x)).norm(dim=-1).cpu().numpy()
        return {n: float(v) for n, v in zip(self.names, d)}


def landmark_report(lm: "Landmarks", before: HermiteMesh, after: HermiteMesh, weights: Tensor | None = None) -> dict:
    """Landmark RMS and per-landmark error before and after a fit, and the landmarks the robust loss
    turned down (weight below a tenth of the others' median)."""
    b, a = lm.errors(before), lm.errors(after)
    rms = lambda d: float(np.sqrt(np.mean(np.square(list(d.values()))))) if d else float("nan")  # noqa: E731
    out = {"names": list(lm.names), "rms_before": rms(b), "rms_after": rms(a),
           "per_landmark": {n: {"before": b[n], "after": a[n]} for n in lm.names}}
    if weights is not None and len(weights):
        w = weights.detach().cpu().numpy()
        med = float(np.median(w)) if len(w) else 0.0
        out["down_weighted"] = [n for n, v in zip(lm.names, w) if v < 0.1 * med]
        out["weights"] = {n: float(v) for n, v in zip(lm.names, w)}
    return out


@dataclass
class FitResult:
    """A finished fit: the fitted mesh, its metrics and the per-iteration history."""

    mesh: HermiteMesh
    metrics: dict
    history: list[dict] = field(default_factory=list)
    options: FitOptions | None = None

    @property
    def converged(self) -> bool:
        """Whether the fit stopped on a convergence test (not on ``max_outer``)."""
        return bool(self.metrics.get("converged"))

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


# ---------------------------------------------------------------------------------------------- data weights
def _select(proj, opts: FitOptions, base: Tensor, normals: Tensor | None) -> tuple[Tensor, Tensor, Tensor]:
    """Which points a fit uses, decided once on the projection onto the reference: weights ``(B, N)``
    (``base`` where used, else 0) and per subject how many points beyond the group's free edge were kept
    and excluded ``(B,)``.

    The boundary rule: ``exclude_boundary=True`` excludes every point whose closest point is on the group's
    free edge, ``False`` keeps them, ``"auto"`` decides per edge of a face: where the points beyond it lie
    within ``edge_width`` widths σ of the surface (the scan covers exactly the model's skin there, and the
    edge may still have to move) they are kept; where more than a quarter of them lie farther (the scan
    extends past the model there: neck, ears, hair) all of them are excluded. σ is the interior points'
    robust scale (1.4826 × their median distance: on the reference it includes the misfit; at least
    ``noise`` when given).
    The normal test drops points whose normal is more than ``normal_angle`` from the surface's. The
    selection is not revisited by later rounds: a fit that could drop the points it fits worst would slide
    its surface away from them.
    """
    w = base.to(proj.distance).clone()
    onb = proj.on_boundary & (w > 0)
    if opts.exclude_boundary is True:
        keep_edge = torch.zeros_like(onb)
    elif opts.exclude_boundary is False:
        keep_edge = onb
    else:
        inner = (w > 0) & ~proj.on_boundary
        d = torch.where(inner, proj.distance, torch.full_like(proj.distance, float("nan")))
        sigma = 1.4826 * torch.nanmedian(d, dim=-1).values
        if opts.noise is not None:
            sigma = torch.clamp(sigma, min=opts.noise)
        thr = torch.nan_to_num(opts.edge_width * sigma, nan=float("inf"))
        near = proj.distance <= thr[:, None]
        # The face edge each point lies beyond (u = 0, u = 1, v = 0, v = 1: the first one its uv touches).
        uv = proj.uv
        eps = 1e-9
        side = torch.stack([uv[..., 0] <= eps, uv[..., 0] >= 1 - eps, uv[..., 1] <= eps, uv[..., 1] >= 1 - eps], -1)
        side = side.to(torch.int64).argmax(-1)
        B = w.shape[0]
        key = ((torch.arange(B, device=w.device)[:, None] * (8 * prob_elements(proj)) + proj.elements * 8 + proj.faces)
               * 4 + side)
        k_on, k_far = key[onb], (onb & ~near)[onb].to(w)
        if len(k_on):
            uniq, inv = torch.unique(k_on, return_inverse=True)
            frac = torch.zeros(len(uniq), dtype=w.dtype, device=w.device).index_add_(0, inv, k_far)
            frac = frac / torch.bincount(inv, minlength=len(uniq)).to(w)
            ok_edge = torch.zeros_like(onb)
            ok_edge[onb] = (frac <= 0.25)[inv]
            keep_edge = onb & near & ok_edge
        else:
            keep_edge = onb
    w = w * (~proj.on_boundary | keep_edge).to(w)
    if normals is not None and opts.normal_angle is not None:
        cos = (normals * proj.normal).sum(-1) / normals.norm(dim=-1).clamp(min=1e-300)
        w = w * (cos >= math.cos(math.radians(opts.normal_angle))).to(w)
    return w, (keep_edge & (w > 0)).sum(-1), (onb & ~keep_edge).sum(-1)


def prob_elements(proj) -> int:
    """An upper bound of the element indices of a projection (for keys that combine subject and element)."""
    return int(proj.elements.max()) + 1 if proj.elements.numel() else 1


def _weights(proj, opts: FitOptions, selected: Tensor) -> Tensor:
    """A round's weights ``(B, N)``: the selected points' (:func:`_select`), less those beyond the cut-off,
    times the robust loss's IRLS weights."""
    w = selected.to(proj.distance)
    if opts.cutoff is not None:
        w = w * (proj.distance <= opts.cutoff).to(w)
    if opts.robust != "none":
        w = w * robust_weights(proj.distance, opts.robust, opts.robust_scale)
    return w


def _metric(proj, sliding: float) -> Tensor:
    """Per-point residual metrics ``G`` ``(..., N, 3, 3)``, ``rᵀ G r`` with ``r = x(e, ξ) − p``.

    Inside the group ``G = n nᵀ + s² (I − n nᵀ)``: the residual's part along the surface normal ``n`` counts
    fully and its tangential part with weight ``s²``. Points beyond a free edge (closest point on it) keep
    their full residual across the edge and slide only along it, ``G = I − (1 − s²) t tᵀ``; at a corner
    ``G = I``. With ``s = 0`` this is the Gauss–Newton Hessian of the squared distance to the surface (the
    normal projector, or the projector across the edge): the point-to-surface term's.
    """
    n, t = proj.normal, proj.edge_tangent
    eye = torch.eye(3, dtype=n.dtype, device=n.device)
    s2 = sliding * sliding
    inside = s2 * eye + (1 - s2) * n[..., :, None] * n[..., None, :]
    edge = eye - (1 - s2) * t[..., :, None] * t[..., None, :]
    return torch.where(proj.on_boundary[..., None, None], edge, inside)


# ---------------------------------------------------------------------------------------------- volume GN
def _volume_jacobian_rows(ref: HermiteMesh, u: Tensor, dofs: Tensor | None = None, order: int = 5) -> Tensor:
    """∂J/∂X_e ``(E, G, L, 3)`` at the ``order``-point Gauss points: ∂J/∂X[l, c] = Σ_i cof(∂x/∂ξ)[c, i] ∂B_l/∂ξ_i
    (over the local DOFs ``dofs``, default all); rows ``(l, c)`` as the coupled blocks'."""
    dB, _ = ref.gauss_first(order, dofs)  # (G, 3, L)
    Jm = gauss_dx_dxi(dB, ref.element_dofs(u, dofs))  # (E, G, 3, 3), columns ∂x/∂ξ_i
    # The cofactor matrix by cross products of the columns (det · inverse-transpose, without an inverse).
    c0, c1, c2 = Jm.unbind(-1)
    cof = torch.stack([torch.linalg.cross(c1, c2, dim=-1), torch.linalg.cross(c2, c0, dim=-1),
                       torch.linalg.cross(c0, c1, dim=-1)], -1)  # (E, G, 3 [c], 3 [i])
    return torch.einsum("egci,gil->eglc", cof, dB)


def _volume_gauss_newton(ref: HermiteMesh, u: Tensor, k_local: float, k_global: float, dofs: Tensor | None = None,
                         order: int | None = None, reference: tuple[Tensor, Tensor, Tensor] | None = None,
                         dtype: torch.dtype | None = None) -> Tensor:
    """Element blocks ``(E, L·3, L·3)`` of the volume terms' Gauss–Newton Hessian at ``u``, coordinates
    coupled (the incompressible motions, e.g. stretch in x with contraction in y, live in that coupling),
    by the ``order``-point Gauss rule (default :data:`GN_ORDER`). The global term's coupling between
    elements is dropped (its element-local part is kept): this is a preconditioner, not the Hessian.
    ``reference``: :func:`~facemorph.objective.reference_jacobians` of ``ref`` at that order, if at hand;
    ``dtype``: the blocks' precision (the products are formed in it)."""
    order = GN_ORDER if order is None else order
    J0, gw, V0 = reference_jacobians(ref, order) if reference is None else reference
    dJ = _volume_jacobian_rows(ref, u, dofs, order).flatten(-2)  # (E, G, L·3), rows (l, c)
    dt = dJ.dtype if dtype is None else dtype
    E, n = dJ.shape[0], dJ.shape[-1]
    if k_local:
        A = (dJ * (2 * k_local * gw / (J0 * V0)).sqrt()[..., None]).to(dt)
        H = A.transpose(1, 2) @ A
    else:
        H = torch.zeros(E, n, n, dtype=dt, device=dJ.device)
    if k_global:
        gvec = ((gw[None, :, None] * dJ).sum(1) / V0).to(dt)  # (E, L·3)
        H = H + 2 * k_global * gvec[:, :, None] * gvec[:, None, :]
    return H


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
    pattern: object  # facemorph.precondition.HessianPattern
    length: float
    k_local: float
    k_global: float
    gn_reference: tuple[Tensor, Tensor, Tensor]  # reference Jacobians at the Gauss–Newton blocks' rule
    quad_blocks: Tensor | None = None  # the quadratic terms' Hessian as coupled blocks (B or 1, E, 3L, 3L)
    selected: Tensor | None = None  # (B, N) the points in use and their weights (_select), set by fit_surfaces
    lm: tuple | None = None  # landmarks (elements (B, K), xi (B, K, 3), targets (B, K, 3), data counts (B, K))
    edge_counts: tuple | None = None  # kept / excluded points beyond the free edge (B,) each
    value_rows: Tensor | None = None  # positions among the free rows of the nodes' positions (label 0)
    node_rows: Tensor | None = None  # the parameter rows of the nodes' positions (label 0)
    check_dB: Tensor | None = None  # (S, 3, L) first-derivative basis at the inverted-element check's grid
    check_J0: Tensor | None = None  # (E, S) the reference's det J there

    def __post_init__(self) -> None:
        H = self.quad.coupled_hessian() * (2 * self.quad.scale)
        self.quad_blocks = H if H.dim() == 4 else H[None]
        from . import hermite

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
    pts_l = []
    for b, pb in enumerate(points):
        pb = torch.as_tensor(pb, dtype=dtype, device=dev)
        who = f"subject {b}: " if B > 1 else ""
        if pb.dim() != 2 or pb.shape[1] != 3 or pb.shape[0] == 0:
            raise MeshError(f"{who}points must have shape (N, 3) with N > 0, got {tuple(pb.shape)}")
        if not bool(torch.isfinite(pb).all()):
            bad = torch.nonzero(~torch.isfinite(pb).all(-1)).reshape(-1)
            raise MeshError(f"{who}{len(bad)} data point(s) are not finite (NaN/inf), first indices {bad[:10].tolist()}")
        if weights[b] is not None:
            wb = torch.as_tensor(weights[b], dtype=dtype)
            if wb.shape != (len(pb),) or not bool(torch.isfinite(wb).all()) or bool((wb < 0).any()):
                raise MeshError(f"{who}weights must be {len(pb)} finite values >= 0")
        pts_l.append(pb)
    n_pts = [len(pb) for pb in pts_l]
    N = max(n_pts)
    from .resources import check_memory, fit_memory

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
    rel = opts.smoothing_units == "relative"
    ell = length_scale(ref, faces)
    length = ell if rel else None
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
    attach = None
    if any(a is not None for a in attachments):
        A = max(len(a[0]) for a in attachments if a is not None)
        ae = _pad([None if a is None else a[0] for a in attachments], A, (), 0, torch.long, dev)
        axi = _pad([None if a is None else a[1] for a in attachments], A, (3,), 0.5, dtype, dev)
        at = _pad([None if a is None else a[2] for a in attachments], A, (3,), 0.0, dtype, dev)
        aw = _pad([None if a is None else torch.ones(len(a[0])) for a in attachments], A, (), 0.0, dtype, dev)
        q = quadratic_from_points(ref, ae, axi, at, aw, dofs=live)
        attach = _per_subject_mean(q, aw.sum(-1) / opts.attachment_weight)
    quad = smooth if attach is None else attach + ElementQuadratic(smooth.H[None], smooth.b[None], smooth.c[None],
                                                                   dofs=live)
    kv = ell**2 if rel else 1.0
    prob = _Problem(opts, ref, pts, base_w, nrm, n_pts, faces, free, u0, live, J0, gw, V0, quad, attach, smooth,
                    _pattern(ref, free, live), ell, opts.volume_local * kv, opts.volume_global * kv,
                    reference_jacobians(ref, GN_ORDER))
    return prob, u_start


# ---------------------------------------------------------------------------------------------- one round
class _SurfaceData:
    """The point-to-surface data term of one round: the points' weights are the round's; their closest
    points are renewed at every evaluation (:class:`~facemorph.projection.SurfaceTracker`, from the last
    ones)."""

    def __init__(self, prob: _Problem, proj, w: Tensor) -> None:
        from .projection import SurfaceTracker

        self.prob, self.w = prob, w
        self.wsum = w.sum(-1).clamp_min(1e-300)
        self.idx = None
        self.full = proj
        if prob.B == 1:  # only the points in use are re-projected
            self.idx = torch.nonzero(w[0] > 0).reshape(-1)
            proj = _take(proj, self.idx)
            self.pts, self.wu = prob.pts[:, self.idx], w[:, self.idx]
        else:
            self.pts, self.wu = prob.pts, w
        self.tracker = SurfaceTracker(prob.ref.with_params(prob.u0.expand(prob.B, *prob.u0.shape)), self.pts, proj,
                                      prob.faces)

    @property
    def proj(self):
        return self.tracker.projection()

    landmarks: ElementQuadratic | None = None  # the round's landmark term (_landmark_form)

    def __call__(self, u: Tensor) -> Tensor:
        self.tracker.update(u)
        f = self.tracker.data_term(u, self.wu) / self.wsum
        return f if self.landmarks is None else f + _landmark_value(self.prob, self.landmarks, u)


def _expand(prob: _Problem, data: "_SurfaceData", proj):
    """A surface data term's current projection for all points (it may hold the used points only)."""
    if data.idx is None:
        return proj
    full = data.full
    return type(full)(*[f.index_copy(1, data.idx, p) for f, p in zip(full, proj)])


def _projector_vectors(proj) -> Tensor:
    """``(B, N, 3, 3)`` vectors whose outer products sum to the point-to-surface Gauss–Newton metric of
    :func:`_metric` with ``s = 0``: the normal inside the group; the normal and the in-plane normal of the
    free edge beyond it; the three axes at a corner (zero vectors elsewhere)."""
    n, t, onb = proj.normal, proj.edge_tangent, proj.on_boundary
    edge = onb & (t.norm(dim=-1) > 0.5)
    corner = onb & ~edge
    m = torch.linalg.cross(n, t, dim=-1)
    eye = torch.eye(3, dtype=n.dtype, device=n.device).expand(*n.shape[:-1], 3, 3)
    V = torch.zeros(*n.shape[:-1], 3, 3, dtype=n.dtype, device=n.device)
    V[..., 0, :] = torch.where(corner[..., None], eye[..., 0, :], n)
    V[..., 1, :] = torch.where(corner[..., None], eye[..., 1, :], torch.where(edge[..., None], m, torch.zeros_like(m)))
    V[..., 2, :] = torch.where(corner[..., None], eye[..., 2, :], torch.zeros_like(m))
    return V


def _data_blocks(prob: _Problem, proj, w: Tensor, data=None) -> Tensor:
    """The round's data Hessian as coupled element blocks ``(B, E, 3L, 3L)``: exact for ``data="point"``
    (from the round's form ``data`` when given), the Gauss–Newton Hessian of the point-to-surface term for
    ``data="surface"``."""
    if prob.opts.data == "point":
        return 2 * (data if isinstance(data, ElementQuadratic) else _data_form(prob, proj, w)).coupled_hessian()
    from .objective import gauss_newton_blocks

    H = gauss_newton_blocks(prob.ref, proj.elements, proj.xi, _projector_vectors(proj), w, prob.live)
    H = H * (2 / w.sum(-1).clamp_min(1e-300))[:, None, None, None]
    lm = getattr(data, "landmarks", None)
    return H if lm is None else lm.add_hessian(prob, H)


def _data_form(prob: _Problem, proj, w: Tensor) -> ElementQuadratic:
    """The round's data form: the point-to-point (or sliding) term of ``data="point"``, or the Gauss–Newton
    model of the point-to-surface term (the normal projector, or the projector across a free edge)."""
    opts = prob.opts
    sliding = 0.0 if opts.data == "surface" else opts.sliding
    metric = _metric(proj, sliding) if sliding < 1 else None
    q = quadratic_from_points(prob.ref, proj.elements, proj.xi, prob.pts, w, metric=metric, dofs=prob.live)
    return _per_subject_mean(q, w.sum(-1))


class _Preconditioners:
    """One factorization per subject of the round's Gauss–Newton Hessian; ``apply`` acts on ``(B, n)``.

    The blocks are assembled in float32 on the CPU: the factor is a preconditioner (L-BFGS corrects its
    errors), it is factored in float32 (:class:`~facemorph.precondition.BandedCholesky`), and the products
    of the volume term's rows, the largest part of its cost, run twice as fast."""

    def __init__(self, prob: _Problem, u: Tensor, data_blocks: Tensor, active: Tensor) -> None:
        self.parts: list = [None] * prob.B
        self.count = [0] * prob.B  # factorizations per subject
        self.kind = ""
        self.update(prob, u, data_blocks, active)

    def update(self, prob: _Problem, u: Tensor, data_blocks: Tensor, which: Tensor) -> None:
        """Refactor the subjects ``which`` at ``u`` (the others keep theirs)."""
        from .precondition import factor

        dt = torch.float32 if prob.ref.device.type == "cpu" else prob.ref.dtype
        for b in range(prob.B):
            if not bool(which[b]):
                continue
            blocks = data_blocks[b].to(dt) + prob.quad_blocks[min(b, len(prob.quad_blocks) - 1)].to(dt)
            if prob.k_local or prob.k_global:
                blocks += _volume_gauss_newton(prob.ref, u[b], prob.k_local, prob.k_global, prob.live,
                                               reference=prob.gn_reference, dtype=dt)
            self.parts[b] = factor(prob.opts.preconditioner, prob.pattern, prob.pattern.values(blocks))
            self.count[b] += 1
        kinds = {type(p).__name__ for p in self.parts if p is not None}
        self.kind = ",".join(sorted(kinds))

    def apply(self, q: Tensor) -> Tensor:
        out = q.clone()
        for b, p in enumerate(self.parts):
            if p is not None:
                out[b] = p.apply(q[b])
        return out


@dataclass
class _Round:
    """The state between rounds: parameters, the exact projection and weights there, and the data RMS."""

    u: Tensor  # (B, P, 3)
    proj: object
    w: Tensor
    metrics: list[dict]
    lm_weights: Tensor | None = None  # (B, K) the landmarks' weights in the round that starts here


def _measure(prob: _Problem, u: Tensor, previous: _Round | None = None) -> _Round:
    """Project the data onto the fitting faces exactly, weigh them, summarise (``previous``: the round
    before, whose projection seeds the Newton solves: the same minima, found in fewer steps)."""
    from .projection import project_to_faces

    with torch.no_grad():
        mesh = prob.ref.with_params(u)
        start = None if previous is None else previous.proj
        if prob.B == 1 and previous is not None:
            # One subject: only the points in use are projected; the others keep their earlier projection.
            idx = torch.nonzero(prob.selected[0] > 0).reshape(-1)
            sub = project_to_faces(mesh, prob.pts[:, idx], faces=prob.faces, resolution=prob.opts.resolution,
                                   start=_take(start, idx))
            p = type(start)(*[f.index_copy(1, idx, q) for f, q in zip(start, sub)])
        else:
            p = project_to_faces(mesh, prob.pts, faces=prob.faces, resolution=prob.opts.resolution, start=start)
    w = _weights(p, prob.opts, prob.selected)
    return _Round(u, p, w, [projection_metrics(p.distance[b], w[b]) for b in range(prob.B)])


def _subject_projection(prob: _Problem, state: _Round, b: int) -> dict[str, Tensor]:
    """Subject ``b``'s exact projection in ``state`` (its ``N`` rows), as ``on_round`` hands it out."""
    n = prob.n_pts[b]
    return {k: t[b, :n].detach() for k, t in zip(state.proj._fields, state.proj)}


def _restore_projection(prob: _Problem, state: _Round, stored) -> _Round:
    """``state`` with each subject's stored projection (``initial_projection``) in place of the one just
    measured, and its weights and metrics from it."""
    if len(stored) != prob.B:
        raise MeshError(f"initial_projection: {len(stored)} entries for {prob.B} subjects")
    fields = [t.clone() for t in state.proj]
    for b, s in enumerate(stored):
        if s is None:
            continue
        n = prob.n_pts[b]
        for k, name in enumerate(state.proj._fields):
            t = torch.as_tensor(s[name]).to(fields[k].device, fields[k].dtype)
            if t.shape != fields[k][b, :n].shape:
                raise MeshError(f"initial_projection: subject {b}'s {name} has shape {tuple(t.shape)}, the fit's "
                                f"{tuple(fields[k][b, :n].shape)}")
            fields[k][b, :n] = t
    proj = type(state.proj)(*fields)
    w = _weights(proj, prob.opts, prob.selected)
    return _Round(state.u, proj, w, [projection_metrics(proj.distance[b], w[b]) for b in range(prob.B)])


def _objective_fn(prob: _Problem, data):
    """``fun(x) -> (F, ∇F[, min J/J₀])`` over the free unknowns ``x`` ``(B, n)``, for :func:`~facemorph.lbfgs.lbfgs`."""

    def fun(x: Tensor):
        with torch.enable_grad():
            xx = x.detach().requires_grad_(True)
            u = prob.params(xx)
            fd = data(prob.ref, u) if isinstance(data, ElementQuadratic) else data(u)
            f = prob.quad(prob.ref, u).expand(x.shape[0]) + fd
            vol, feas = prob.volume(u, with_min=True)
            if vol is not None:
                f = f + vol
            (g,) = torch.autograd.grad(f.sum(), xx)
        return (f.detach(), g) if feas is None else (f.detach(), g, feas)

    return fun


def _terms(prob: _Problem, state: _Round, data=None) -> dict[str, Tensor]:
    """The objective's terms ``(B,)`` at a round's end, with its projections and weights (for the history;
    ``data``: the point form of those projections, when at hand)."""
    u = state.u
    B = u.shape[0]
    if prob.opts.data == "surface":
        fd = (state.w * state.proj.distance**2).sum(-1) / state.w.sum(-1).clamp_min(1e-300)
    else:
        fd = (data if isinstance(data, ElementQuadratic) else _data_form(prob, state.proj, state.w))(prob.ref, u)
    out = {"data": fd, "smoothing": prob.smooth(prob.ref, u).expand(B)}
    if prob.k_local or prob.k_global:
        g, l = volume_terms(prob.ref, u, prob.J0, prob.gw, prob.V0, dofs=prob.live)
        out["volume_global"] = prob.k_global * g
        out["volume_local"] = prob.k_local * l
    if prob.attach is not None:
        out["attachment"] = prob.attach(prob.ref, u)
    lm = getattr(data, "landmarks", None) if prob.opts.data == "surface" else None
    if prob.lm is not None:
        if lm is None:
            lm = _landmark_form(prob, state)
        out["landmarks"] = lm(prob.ref, u)
        if prob.opts.data == "point":
            out["data"] = out["data"] - out["landmarks"]  # the point form holds both
    return {k: v.expand(B) for k, v in out.items()}


def _merge_solve(x, info, x2, info2, mask: Tensor, add: bool):
    """``x2``/``info2`` (an L-BFGS run for the subjects ``mask``) taken into ``x``/``info``: their iterations
    added to the earlier run's (``add``, a continuation) or instead of them (a redo); evaluations add up."""
    x = torch.where(mask[:, None], x2, x)
    info.evaluations += info2.evaluations
    info.iterations = info.iterations + info2.iterations if add else torch.where(mask, info2.iterations, info.iterations)
    info.converged = torch.where(mask, info2.converged, info.converged)
    return x, info


#: The line search's feasibility margin (:func:`facemorph.lbfgs.lbfgs`): from a state whose smallest J/J₀
#: is above it no trial step may fold an element; at or below it one may cross (so the search does not stall
#: against the boundary). A round that ends folded is redone with 0 (strict).
FEASIBILITY_MARGIN = 0.05


def _landmark_form(prob: _Problem, state: _Round) -> "ElementQuadratic | _LandmarkTerm | None":
    """The round's landmark term, relative to the data mean: ``Σ_k w_k ‖x(e_k, ξ_k) − t_k‖² / Σ w_data`` with
    ``w_k`` the data points near landmark k (:class:`Landmarks`) times its robust IRLS weight at the round's
    start. ``None`` without landmarks."""
    if prob.lm is None:
        return None
    el, xi, t, count = prob.lm
    with torch.no_grad():
        # The whole residual: a scan landmark lies on the scan, so where the skin fits the scan its normal part
        # is the fit's own error there; counting only the part along the skin (as this term first did) left
        # the landmarks 1-2 mm off the scan's where the skin data are sparse or the scan creased, the nasion
        # of the 468-vertex MediaPipe face 5 mm (docs/landmarks.md).
        r = (prob.ref.evaluate(el, xi, params=state.u) - t).norm(dim=-1)
        w = count * robust_weights(r, prob.opts.landmark_loss, prob.opts.landmark_scale)
    state.lm_weights = w
    wn = w / state.w.sum(-1).clamp_min(1e-300)[:, None]
    if prob.opts.data == "surface":
        return _LandmarkTerm(el, xi, t, wn)
    q = quadratic_from_points(prob.ref, el, xi, t, w, dofs=prob.live)
    form = _per_subject_mean(q, state.w.sum(-1))
    form.direct = (el, xi, t, wn)
    return form


@dataclass
class _LandmarkTerm:
    """The landmark term of a point-to-surface fit: ``Σ_k w_k ‖rₖ‖²`` with ``rₖ = x(e_k, ξ_k) − t_k``,
    evaluated at its K material points; its Gauss–Newton blocks are the K landmarks' own (added into the
    data blocks of their elements), not a form over every element."""

    el: Tensor  # (B, K)
    xi: Tensor  # (B, K, 3)
    t: Tensor  # (B, K, 3)
    w: Tensor  # (B, K), relative to the data's total weight

    @property
    def direct(self):
        return self.el, self.xi, self.t, self.w

    def __call__(self, ref: HermiteMesh, u: Tensor) -> Tensor:
        r = (ref.evaluate(self.el, self.xi, params=u) if u.shape[0] > 1 else
             ref.evaluate(self.el[0], self.xi[0], params=u[0])[None]) - self.t
        return (self.w * (r * r).sum(-1)).sum(-1)

    def add_hessian(self, prob: _Problem, H: Tensor) -> Tensor:
        """``H`` ``(B, E, 3L, 3L)`` plus the term's Hessian (2 Σ w Bᵀ B per coordinate) in its elements."""
        from .objective import _basis

        B_, K = self.el.shape
        Bs = _basis(prob.ref, self.xi.reshape(-1, 3), [(0, 0, 0)], prob.live)[:, 0].to(H)  # (B·K, L)
        L = Bs.shape[-1]
        # in the coupled rows (l, c): (B ⊗ I)ᵀ (B ⊗ I) = (Bᵀ B) ⊗ I
        Gk = torch.eye(3, dtype=H.dtype, device=H.device) * (2 * self.w.reshape(-1, 1, 1).to(H))
        outer = Bs[:, :, None] * Bs[:, None, :]  # (B·K, L, L)
        blocks = (outer[:, :, None, :, None] * Gk[:, None, :, None, :]).reshape(-1, 3 * L, 3 * L)
        flat = H.reshape(B_ * H.shape[1], 3 * L, 3 * L)
        key = (self.el + torch.arange(B_, device=H.device)[:, None] * H.shape[1]).reshape(-1)
        return flat.index_add(0, key, blocks).reshape(H.shape)


def _landmark_value(prob: _Problem, lm: ElementQuadratic, u: Tensor) -> Tensor:
    """The landmark term at ``u`` ``(B,)`` from its points (see :func:`_landmark_form`)."""
    el, xi, t, w = lm.direct
    x = prob.ref.evaluate(el, xi, params=u) if u.shape[0] > 1 else prob.ref.evaluate(el[0], xi[0], params=u[0])[None]
    r = x - t
    return (w * (r * r).sum(-1)).sum(-1)


def _data_term(prob: _Problem, state: _Round):
    """The round's data term: the point-to-surface one (re-projected) or the point form; with the landmark
    term added where there are landmarks."""
    lm = _landmark_form(prob, state)
    if prob.opts.data == "surface":
        d = _SurfaceData(prob, state.proj, state.w)
        d.landmarks = lm
        return d
    form = _data_form(prob, state.proj, state.w)
    return form if lm is None else form + lm


# ---------------------------------------------------------------------------------------------- drivers
def fit_surface(
    mesh: HermiteMesh,
    points: Tensor,
    options: FitOptions | None = None,
    *,
    weights: Tensor | None = None,
    normals: Tensor | None = None,
    attachments: tuple[Tensor, Tensor, Tensor] | None = None,
    landmarks: Landmarks | None = None,
    truth: Callable[[HermiteMesh], float] | None = None,
    callback: Callable[[dict], None] | None = None,
    initial: Tensor | None = None,
    device=None,
    dtype: torch.dtype | None = None,
    threads: int | str | None = "auto",
    progress: bool = False,
    on_round: Callable[[dict, Tensor], bool | None] | None = None,
) -> FitResult:
    """Fit ``mesh``'s face group to ``points`` with volume preservation.

    Args:
        mesh: the reference (initial) mesh, a volume mesh with the face group ``options.group``.
        points: ``(N, 3)`` data points in the mesh's frame (mm).
        weights: optional ``(N,)`` per-point weights (≥ 0).
        normals: optional ``(N, 3)`` data normals for the normal-compatibility test.
        attachments: optional ``(elements (A,), xi (A, 3), targets (A, 3))``: material points pulled to targets.
        landmarks: optional :class:`Landmarks`: the model's named material points pulled to the subject's
            landmarks, each weighing as the data near it, through a robust loss; ``metrics["landmarks"]``
            reports their errors before and after.
        truth: optional function of the fitted mesh returning a material-point RMS error (recorded per round).
        callback: called with each history record (a dict) after every outer iteration.
        initial: optional ``(P, 3)`` parameters to start from (e.g. a checkpoint of an earlier round) while
            ``mesh`` stays the reference of the volume and smoothing terms; held rows keep ``mesh``'s values.
            ``metrics["rms_initial"]`` is always the reference's, ``metrics["rms_start"]`` the start's.
        device, dtype: where and in what precision to fit (default: the mesh's). The result is on that
            device in that dtype; in float32 the preconditioner and the tolerances are float32's too.
        threads: torch and BLAS threads for the fit (see :func:`fit_surfaces`).
        progress: show a progress bar of the rounds (``tqdm.auto``: a widget in a notebook).
        on_round: called after every round (after ``callback``) with its record and the parameters
            ``(P, 3)`` it ended at (detached): where to checkpoint. Returning True stops the fit there
            (``stop_reason`` ``"stopped"``).

    Returns:
        a :class:`FitResult` with the fitted mesh (same topology, ids and groups); ``metrics["converged"]``
        and ``metrics["stop_reason"]`` (:data:`STOP_REASONS`) say why it stopped.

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
        landmarks=None if landmarks is None else [landmarks],
        truth=None if truth is None else [truth],
        callback=None if callback is None else (lambda b, rec: callback(rec)),
        initial=None if initial is None else [initial],
        device=device,
        dtype=dtype,
        threads=threads,
        progress=progress,
        on_round=None if on_round is None else (lambda b, rec, u, _proj: on_round(rec, u)),
    )
    if isinstance(res, BaseException):
        raise res
    return res


def fit_surfaces(
    mesh: HermiteMesh,
    points: Sequence[Tensor],
    options: FitOptions | None = None,
    *,
    weights: Sequence[Tensor | None] | None = None,
    normals: Sequence[Tensor | None] | None = None,
    attachments: Sequence[tuple[Tensor, Tensor, Tensor] | None] | None = None,
    landmarks: Sequence[Landmarks | None] | None = None,
    truth: Sequence[Callable[[HermiteMesh], float] | None] | None = None,
    callback: Callable[[int, dict], None] | None = None,
    initial: Sequence[Tensor | None] | None = None,
    device=None,
    dtype: torch.dtype | None = None,
    measure_reference: bool = True,
    threads: int | str | None = "auto",
    progress: bool = False,
    on_round: Callable[[int, dict, Tensor, dict], bool | None] | None = None,
    initial_projection: Sequence[Mapping[str, Tensor] | None] | None = None,
) -> list[FitResult | FitError]:
    """Fit one template to B subjects' points as one batched problem (the leading batch dimension of the
    parameters): one projection, one objective evaluation and one inner solver call serve all subjects.

    Subjects are independent: each has its own data weights, attachment points, preconditioner, L-BFGS
    history and line search (:mod:`facemorph.lbfgs`), stopping test and failure checks. A subject that
    converges or fails is held fixed while the others go on; a failure (divergence, inverted elements) is
    returned in its place as a :class:`FitError` and does not stop the others.

    Args are as for :func:`fit_surface`, each one a sequence with one entry per subject (``None`` entries
    allowed); ``callback(b, record)`` is called after each subject's round. ``measure_reference`` is kept for
    callers of earlier versions: the data are always projected onto the reference (the points in use are
    decided there), and ``rms_initial`` is always the reference's.

    ``threads``: torch and BLAS threads for the fit (:func:`facemorph.threads.resolve`; ``"auto"``: one
    unless the problem is large and cores are free; ``None``: the current settings), restored after.
    ``progress``: a progress bar of the rounds (``tqdm.auto``). ``on_round(b, record, params, projection)``:
    called after each subject's round with the parameters ``(P, 3)`` it ended at and the exact projection of
    its points there (a dict of :class:`~facemorph.projection.Projection`'s fields, ``N`` rows each); True
    stops that subject (a batch of runs checkpoints every round there and stops each at its own round
    budget). ``initial_projection``: per subject, that projection for its ``initial`` parameters: the fit then
    starts from it instead of projecting afresh, and goes on exactly as the fit that checkpointed it would
    have (a fresh projection is seeded by the reference's, not by the rounds before, and can differ in the
    last digits: 1e-5 mm in the end).

    Returns:
        one :class:`FitResult` or :class:`FitError` per subject, in order.

    Raises:
        MeshError: bad input (NaN points, missing group, no usable data for a subject: named by index).
    """
    from .threads import limited, resolve

    opts = options or FitOptions()
    n_unknowns = 3 * len(free_rows(mesh, opts.fixed)) if opts.fixed else 3 * mesh.n_params
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=opts.max_outer, desc="fit", unit="round", leave=True)
        inner_cb = callback

        def callback(b, rec, _cb=inner_cb):  # noqa: F811 - the bar wraps the caller's callback
            if b == 0:
                bar.update(1)
                bar.set_postfix(rms=f"{rec['rms']:.4g}", dV=f"{rec['volume_change_percent']:+.3g}%")
            if _cb is not None:
                _cb(b, rec)
    try:
        with limited(resolve(threads, n_unknowns)):
            return _fit_surfaces(mesh, points, opts, weights, normals, attachments, landmarks, truth, callback,
                                 initial, device, dtype, on_round, initial_projection)
    finally:
        if bar is not None:
            bar.close()


def _landmark_tensors(prob: _Problem, landmarks, p_ref) -> tuple | None:
    """The subjects' landmarks padded to ``(B, K)`` with the data counts that weigh them (0 on padding)."""
    if landmarks is None or all(lm is None or len(lm) == 0 for lm in landmarks):
        return None
    B = prob.B
    if len(landmarks) != B:
        raise MeshError(f"landmarks: {len(landmarks)} entries for {B} subjects")
    dev, dt = prob.ref.device, prob.ref.dtype
    K = max(len(lm) for lm in landmarks if lm is not None)
    el = torch.zeros(B, K, dtype=torch.long, device=dev)
    xi = torch.full((B, K, 3), 0.5, dtype=dt, device=dev)
    t = torch.zeros(B, K, 3, dtype=dt, device=dev)
    count = torch.zeros(B, K, dtype=dt, device=dev)
    r = prob.opts.landmark_radius
    for b, lm in enumerate(landmarks):
        if lm is None or len(lm) == 0:
            continue
        if int(lm.elements.max()) >= prob.ref.n_elements or int(lm.elements.min()) < 0:
            raise MeshError(f"landmarks: element indices out of range [0, {prob.ref.n_elements})")
        k = len(lm)
        el[b, :k] = lm.elements.to(dev)
        xi[b, :k] = lm.xi.to(dev, dt)
        t[b, :k] = lm.targets.to(dev, dt)
        use = prob.selected[b] > 0
        near = (torch.cdist(t[b, :k], prob.pts[b][use]) <= r).sum(-1).to(dt)
        count[b, :k] = near.clamp_min(1.0)
    return el, xi, t, count


def _fit_surfaces(mesh, points, opts, weights, normals, attachments, landmarks, truth, callback, initial, device,
                  dtype, on_round=None, initial_projection=None):
    """:func:`fit_surfaces` under its thread setting."""
    t_start = time.perf_counter()
    prob, u_start = _prepare(mesh, points, opts, weights, normals, attachments, initial, device, dtype)
    B = prob.B
    truth = [None] * B if truth is None else list(truth)
    u0 = prob.u0

    def who(b: int) -> str:
        return f"subject {b}: " if B > 1 else ""

    # The points in use are decided on the reference (so a fit resumed round by round decides as an
    # uninterrupted one); the reference's projection gives rms_initial too.
    from .projection import project_to_faces

    started = any(i is not None for i in (initial or [])) and not bool((u_start == u0).all())
    with torch.no_grad():
        p_ref = project_to_faces(prob.ref, prob.pts, faces=prob.faces, resolution=opts.resolution)
    prob.selected, kept, excl = _select(p_ref, opts, prob.base_w, prob.normals)
    prob.edge_counts = (kept, excl)
    landmarks = None if landmarks is None else list(landmarks)
    prob.lm = _landmark_tensors(prob, landmarks, p_ref)
    first = _Round(u0.expand(B, *u0.shape), p_ref, _weights(p_ref, opts, prob.selected), [])
    first.metrics = [projection_metrics(p_ref.distance[b], first.w[b]) for b in range(B)]
    state = _measure(prob, u_start, first) if started else first
    if started and initial_projection is not None:
        state = _restore_projection(prob, state, initial_projection)
    m0 = first.metrics
    for b in range(B):
        if state.metrics[b]["points_used"] == 0:
            raise MeshError(f"{who(b)}no data point is usable (all beyond the group's boundary, the cut-off or the "
                            "normal test)")
        log.info("%sinitial data RMS %.4g mm over %d points", who(b), m0[b]["rms"], m0[b]["points_used"])
    m_start = list(state.metrics)
    history: list[list[dict]] = [[] for _ in range(B)]
    results: list[FitResult | FitError | None] = [None] * B
    active = torch.ones(B, dtype=torch.bool, device=prob.ref.device)
    stop = ["max_outer"] * B
    data = _data_term(prob, state)
    with torch.no_grad():
        f_initial = [max(float(sum(v[b] for v in _terms(prob, state, data).values())), 1e-300) for b in range(B)]
    kinds = set()
    truth0 = [None if t is None else float(t(prob.ref)) for t in truth]  # the reference's material error
    start_eval = None  # fun at the round's start, when the previous round's end test evaluated it
    from .lbfgs import lbfgs
    from .precondition import cost

    refactor_ok = prob.ref.device.type != "cpu" or cost(prob.pattern) <= REFACTOR_FLOPS

    pre = None
    for outer in range(opts.max_outer):
        t_it = time.perf_counter()
        counts0 = [0] * B if pre is None else list(pre.count)
        if pre is None:
            pre = _Preconditioners(prob, state.u, _data_blocks(prob, state.proj, state.w, data), active)
        else:
            # Refactored at every round's start, from the round's state alone, so a round resumed from its
            # checkpoint (parameters and projection: initial_projection) starts exactly as the uninterrupted one
            # did. (Reusing the previous round's factor where the mesh barely moved saved a factorization at
            # times, but a resumed fit does not have it: their rounds ended 3e-3 mm apart.)
            pre.update(prob, state.u, _data_blocks(prob, state.proj, state.w, data), active)
        kinds.add(pre.kind)
        fun = _objective_fn(prob, data)
        if start_eval is None:
            start_eval = fun(prob.unknowns(state.u))
        f_first = start_eval[0]

        def solve(act: Tensor, margin: float):
            """The round's solve for the subjects ``act``: the Gauss–Newton step, then L-BFGS; ``margin`` is
            the line search's feasibility margin (:func:`~facemorph.lbfgs.lbfgs`)."""
            x, info = lbfgs(fun, prob.unknowns(state.u), max_iter=1, history=opts.history_size, tol=opts.inner_tol,
                            active=act, margin=margin, first_step=1.0, precondition=pre.apply, start=start_eval,
                            max_step=prob.max_step)
            # Where the Gauss–Newton step took the objective below half its start, the state moved far (the
            # volume term's Hessian and the normals move with it): the factor is rebuilt where the step ended
            # and L-BFGS goes on from there. Elsewhere, and where a factorization costs more than a second
            # (large meshes: one factorization a round), the round's factor serves the whole round.
            more = act & ~info.converged & (info.iterations > 0)
            f_round = start_eval[0] if start_eval is not None else f_first
            far = (info.f < 0.5 * f_round) & bool(refactor_ok)

            def go_on(x, info, mask):  # the rest of the round's L-BFGS iterations for the subjects ``mask``
                x2, info2 = lbfgs(fun, x, max_iter=opts.max_inner - 1, history=opts.history_size, tol=opts.inner_tol,
                                  active=mask, margin=margin, first_step=1.0, precondition=pre.apply,
                                  start=info.at_end(), max_step=prob.max_step)
                return _merge_solve(x, info, x2, info2, mask, add=True)

            if opts.max_inner > 1 and bool((more & ~far).any()):
                x, info = go_on(x, info, more & ~far)
            more = more & far
            if opts.max_inner > 1 and bool(more.any()):
                u1 = prob.params(x).detach()
                p1 = _expand(prob, data, data.proj) if isinstance(data, _SurfaceData) else state.proj
                pre.update(prob, u1, _data_blocks(prob, p1, state.w, data), more)
                x, info = go_on(x, info, more)
            return x, info

        def inversions(x, mask) -> dict:  # subject -> its inverted-element report, for the subjects ``mask``
            with torch.no_grad():
                u = prob.params(x).detach()
                return {b: prob.ref.with_params(u[b]).inverted_elements(opts.check_samples)
                        for b in range(B) if bool(mask[b])}

        x, info = solve(active, FEASIBILITY_MARGIN)
        reports = inversions(x, active)
        folded = torch.tensor([b in reports and len(reports[b].elements) > 0 for b in range(B)], device=active.device)
        if bool(folded.any()):
            # A round that folded an element (the line search may cross the fold boundary from within
            # FEASIBILITY_MARGIN of it, so as not to stall there) is redone from its start with a strict
            # boundary: slower near a fold, but no element turns inside out. Only if that folds too does
            # the fit fail (below).
            log.info("%d subject(s) folded an element in round %d: the round is redone with a strict "
                     "feasibility boundary", int(folded.sum()), outer + 1)
            pre.update(prob, state.u, _data_blocks(prob, state.proj, state.w, data), folded)
            x_r, info_r = solve(folded, 0.0)
            x, info = _merge_solve(x, info, x_r, info_r, folded, add=False)
            reports.update(inversions(x, folded))
        with torch.no_grad():
            u_new = torch.where(active[:, None, None], prob.params(x), state.u).detach()
        prev, state = state, _measure(prob, u_new, state)
        # The next round's data term, and the predicted remaining decrease ½ gᵀ P g at the round's end with its
        # projections and weights and this round's factor: what another round would still gain.
        data = _data_term(prob, state)
        start_eval = _objective_fn(prob, data)(x)
        dec = 0.5 * (start_eval[1] * pre.apply(start_eval[1])).sum(-1)
        with torch.no_grad():
            tv_all = _terms(prob, state, data)
            V = prob.ref.volume(params=u_new).reshape(B)
        for b in range(B):
            if not bool(active[b]):
                continue
            tv = {k: float(v[b]) for k, v in tv_all.items()}
            total = sum(tv.values())
            err = None
            cur = prob.ref.with_params(u_new[b])
            rep = None
            if not all(math.isfinite(v) for v in tv.values()) or not bool(torch.isfinite(u_new[b]).all()):
                err = FitError(f"{who(b)}fit diverged at outer iteration {outer + 1}: non-finite objective or "
                               "parameters", history[b])
            elif total > opts.divergence_factor * f_initial[b]:
                err = FitError(f"{who(b)}fit diverged at outer iteration {outer + 1}: objective {total:.4g} > "
                               f"{opts.divergence_factor:g} × initial {f_initial[b]:.4g}", history[b])
            else:
                rep = reports[b]  # of the parameters the round ended at (checked above, after any redo)
                if len(rep.elements):
                    err = FitError(
                        f"{who(b)}fit inverted {len(rep.elements)} element(s) at outer iteration {outer + 1}: "
                        f"identifiers {rep.element_ids[:20].tolist()}; raise the volume weight or the smoothing",
                        history[b], rep.element_ids.tolist(), cur,
                    )
            if err is None and state.metrics[b]["points_used"] == 0:
                err = FitError(f"{who(b)}no data point is usable after outer iteration {outer + 1}", history[b])
            if err is not None:
                results[b] = err
                active[b] = False
                log.error("%s", err, extra={"facemorph_raised": True})  # run.log keeps it; the CLI prints the error
                continue
            mb = state.metrics[b]
            rms_prev = prev.metrics[b]["rms"]
            rel_change = abs(rms_prev - mb["rms"]) / max(rms_prev, 1e-300)
            predicted = float(dec[b]) / max(abs(float(start_eval[0][b])), 1e-300)
            reason = None
            if predicted <= opts.decrease_tol:
                reason = "decrease"
            elif opts.noise is not None and mb["rms"] <= opts.noise:
                reason = "noise"
            elif rel_change <= opts.tol:
                reason = "rms_change"
            rec = {
                "iteration": outer + 1,
                **tv,
                "objective": total,
                "rms": mb["rms"],
                "max": mb["max"],
                "points_used": mb["points_used"],
                "points_edge_kept": int(prob.edge_counts[0][b]),
                "points_edge_excluded": int(prob.edge_counts[1][b]),
                "volume_change_percent": 100 * (float(V[b]) - float(prob.V0)) / float(prob.V0),
                "min_jacobian": float(rep.min_jacobian.min()),
                "evaluations": info.evaluations + 1,
                "inner_iterations": int(info.iterations[b]),
                "inner_converged": bool(info.converged[b]),
                "predicted_decrease": predicted,
                "rms_change": rel_change,
                "rms_round_start": rms_prev,
                "length_scale_mm": prob.length,
                "converged": reason is not None,
                "stop_reason": reason,
                "preconditioner": pre.kind,
                "factorizations": pre.count[b] - counts0[b],
                "time_s": time.perf_counter() - t_it,
            }
            if truth[b] is not None:
                rec["material_rms"] = float(truth[b](cur))
                rec["material_rms_initial"] = truth0[b]
            history[b].append(rec)
            log.info(
                "%sround %d: data RMS %.4g mm, max %.4g, volume %+.4f %%, %d evaluations%s",
                who(b), rec["iteration"], rec["rms"], rec["max"], rec["volume_change_percent"], rec["evaluations"],
                f", converged ({reason})" if reason else "",
            )
            if callback is not None:
                callback(b, rec)
            if on_round is not None and on_round(b, rec, u_new[b].detach(), _subject_projection(prob, state, b)) \
                    and reason is None:
                reason = "stopped"
            if reason is not None:
                stop[b] = reason
                active[b] = False
        if not bool(active.any()):
            break

    t_total = time.perf_counter() - t_start
    for b in range(B):
        if results[b] is not None:
            continue
        h = history[b]
        mb = state.metrics[b]
        metrics = {
            "rms_initial": m0[b]["rms"],
            "max_initial": m0[b]["max"],
            "rms_start": m_start[b]["rms"],
            "rms_final": mb["rms"],
            "max_final": mb["max"],
            "points_used": mb["points_used"],
            "points": prob.n_pts[b],
            "points_edge_kept": h[-1]["points_edge_kept"],
            "points_edge_excluded": h[-1]["points_edge_excluded"],
            "volume_initial": float(prob.V0),
            "volume_final": h[-1]["volume_change_percent"] / 100 * float(prob.V0) + float(prob.V0),
            "volume_change_percent": h[-1]["volume_change_percent"],
            "abs_volume_change_percent": abs(h[-1]["volume_change_percent"]),
            "min_jacobian": h[-1]["min_jacobian"],
            "iterations": len(h),
            "rounds": len(h),
            "converged": stop[b] not in ("max_outer", "stopped"),
            "stop_reason": stop[b],
            "evaluations": sum(r["evaluations"] for r in h),
            "length_scale_mm": prob.length,
            "preconditioner": ",".join(sorted(kinds)),
            "time_s": t_total,
        }
        if B > 1:
            metrics["batch_size"] = B
        if truth[b] is not None:
            metrics["material_rms_initial"] = truth0[b]
            metrics["material_rms_final"] = h[-1]["material_rms"]
        if landmarks is not None and landmarks[b] is not None and len(landmarks[b]):
            k = len(landmarks[b])
            lw = None if state.lm_weights is None else state.lm_weights[b, :k]
            start = prob.ref.with_params(u_start[b])
            metrics["landmarks"] = landmark_report(landmarks[b], start, prob.ref.with_params(state.u[b]), lw)
        results[b] = FitResult(prob.ref.with_params(state.u[b].clone()), metrics, h, opts)
    return results  # type: ignore[return-value]
