"""Landmarks: the model's named material points pulled to a subject's, each weighing as the data near it
through a robust loss; their per-round term and the before/after report."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import torch
from torch import Tensor

from ..errors import MeshError
from ..mesh import HermiteMesh
from .objective import ElementQuadratic, quadratic_from_points, robust_weights
from .problem import _per_subject_mean

if TYPE_CHECKING:
    from .data import _Round
    from .problem import _Problem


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


def landmark_report(lm: Landmarks, before: HermiteMesh, after: HermiteMesh, weights: Tensor | None = None) -> dict:
    """Landmark RMS and per-landmark error before and after a fit, and the landmarks the robust loss
    turned down (weight below a tenth of the others' median)."""
    b, a = lm.errors(before), lm.errors(after)

    def rms(d: dict) -> float:
        return float(np.sqrt(np.mean(np.square(list(d.values()))))) if d else float("nan")

    out = {"names": list(lm.names), "rms_before": rms(b), "rms_after": rms(a),
           "per_landmark": {n: {"before": b[n], "after": a[n]} for n in lm.names}}
    if weights is not None and len(weights):
        w = weights.detach().cpu().numpy()
        med = float(np.median(w)) if len(w) else 0.0
        out["down_weighted"] = [n for n, v in zip(lm.names, w) if v < 0.1 * med]
        out["weights"] = {n: float(v) for n, v in zip(lm.names, w)}
    return out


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
    assert prob.selected is not None, "the points in use are chosen (FitRounds) before the landmarks' counts"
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


def _landmark_form(prob: _Problem, state: _Round) -> ElementQuadratic | _LandmarkTerm | None:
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
        """``H`` ``(B, E, 3L, 3L)`` plus the term's Hessian (2 Σ w Bᵀ B per coordinate) in its elements, added
        in place (``H`` is returned)."""
        from .objective import _basis

        B_ = self.el.shape[0]
        Bs = _basis(prob.ref, self.xi.reshape(-1, 3), [(0, 0, 0)], prob.live)[:, 0].to(H)  # (B·K, L)
        L = Bs.shape[-1]
        # in the coupled rows (l, c): (B ⊗ I)ᵀ (B ⊗ I) = (Bᵀ B) ⊗ I
        Gk = torch.eye(3, dtype=H.dtype, device=H.device) * (2 * self.w.reshape(-1, 1, 1).to(H))
        outer = Bs[:, :, None] * Bs[:, None, :]  # (B·K, L, L)
        blocks = (outer[:, :, None, :, None] * Gk[:, None, :, None, :]).reshape(-1, 3 * L, 3 * L)
        flat = H.view(B_ * H.shape[1], 3 * L, 3 * L)  # a view: the sum lands in H
        key = (self.el + torch.arange(B_, device=H.device)[:, None] * H.shape[1]).reshape(-1)
        flat.index_add_(0, key, blocks)
        return H


def _landmark_value(prob: _Problem, lm: ElementQuadratic | _LandmarkTerm, u: Tensor) -> Tensor:
    """The landmark term at ``u`` ``(B,)`` from its points (see :func:`_landmark_form`)."""
    assert lm.direct is not None, "a landmark form carries its points (_landmark_form sets direct)"
    el, xi, t, w = lm.direct
    x = prob.ref.evaluate(el, xi, params=u) if u.shape[0] > 1 else prob.ref.evaluate(el[0], xi[0], params=u[0])[None]
    r = x - t
    return (w * (r * r).sum(-1)).sum(-1)
