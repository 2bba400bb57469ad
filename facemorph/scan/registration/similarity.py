"""The landmark similarity: a weighted Umeyama fit (torch, float64, any leading batch shape) and its robust
form by least median of squares over minimal 3-point subsets."""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor

from ...errors import require
from ...io.landmarks import LandmarkError


# ---------------------------------------------------------------------------------------------- helpers
def as_tensor(x, dtype=torch.float64, device=None) -> Tensor:
    if isinstance(x, Tensor):
        return x.to(dtype=dtype, device=device if device is not None else x.device)
    return torch.as_tensor(np.asarray(x, dtype=np.float64), dtype=dtype, device=device)


def similarity_matrix(scale: Tensor, rotation: Tensor, translation: Tensor) -> Tensor:
    """``(..., 4, 4)`` homogeneous matrices of x′ = s R x + t from ``s (...)``, ``R (..., 3, 3)``, ``t (..., 3)``.

    Example:
        >>> M = similarity_matrix(torch.tensor(2.0), torch.eye(3), torch.ones(3))
        >>> M[:3, 3].tolist(), M[0, 0].item()
        ([1.0, 1.0, 1.0], 2.0)
    """
    batch = rotation.shape[:-2]
    M = torch.zeros(*batch, 4, 4, dtype=rotation.dtype, device=rotation.device)
    M[..., :3, :3] = scale[..., None, None] * rotation
    M[..., :3, 3] = translation
    M[..., 3, 3] = 1
    return M


def axis_angle(rotation: Tensor) -> Tensor:
    """Axis-angle vectors ``(..., 3)`` (radians) of rotation matrices ``(..., 3, 3)``, via kornia."""
    kc = require("kornia.geometry.conversions", "scan", "axis-angle conversions")
    R = as_tensor(rotation)
    flat = R.reshape(-1, 3, 3)
    return kc.rotation_matrix_to_axis_angle(flat.contiguous()).reshape(*R.shape[:-2], 3)


def rotation_angle(R1, R2=None) -> Tensor:
    """The angle (radians) of ``R1ᵀ R2`` (or of ``R1``): the rotation error between two estimates, ``(...)``.

    Computed from the axis-angle vector (kornia) rather than ``acos((tr − 1)/2)``, which loses half the
    digits for small angles.
    """
    R1 = as_tensor(R1)
    R = R1 if R2 is None else R1.transpose(-1, -2) @ as_tensor(R2)
    return torch.linalg.vector_norm(axis_angle(R), dim=-1)


# ---------------------------------------------------------------------------------------------- Umeyama
def _umeyama_core(src: Tensor, dst: Tensor, w: Tensor, with_scale: bool):
    """Batched weighted Umeyama; returns s, R, t and the singular values of the weighted, centred source and
    target (for degeneracy checks). ``w`` is normalised to sum 1 along the last axis."""
    w = w / w.sum(-1, keepdim=True)
    mu_s = (w[..., None] * src).sum(-2)
    mu_d = (w[..., None] * dst).sum(-2)
    xs = src - mu_s[..., None, :]
    xd = dst - mu_d[..., None, :]
    cov = (w[..., None] * xd).transpose(-1, -2) @ xs  # (..., 3, 3) Σ w (y - ȳ)(x - x̄)ᵀ
    U, S, Vh = torch.linalg.svd(cov)
    # Reflection guard: D = diag(1, 1, sign det(U Vᵀ)) makes R a proper rotation (Umeyama's eq. 39).
    d = torch.sign(torch.linalg.det(U) * torch.linalg.det(Vh))
    d = torch.where(d == 0, torch.ones_like(d), d)
    D = torch.ones(*d.shape, 3, dtype=src.dtype, device=src.device)
    D[..., 2] = d
    R = (U * D[..., None, :]) @ Vh
    var_s = (w * (xs * xs).sum(-1)).sum(-1)
    if with_scale:
        s = (S * D).sum(-1) / var_s.clamp_min(torch.finfo(src.dtype).tiny)
    else:
        s = torch.ones_like(var_s)
    t = mu_d - s[..., None] * (R @ mu_s[..., None])[..., 0]
    sw = w[..., None].sqrt()
    return s, R, t, torch.linalg.svdvals(sw * xs), torch.linalg.svdvals(sw * xd)


def umeyama(
    src,
    dst,
    weights=None,
    with_scale: bool = True,
    collinear_tol: float = 1e-3,
    names: Sequence[str] | None = None,
) -> tuple[Tensor, Tensor, Tensor]:
    """Weighted least-squares similarity (or rigid) transform from ``src`` to ``dst`` (Umeyama 1991).

    Minimises Σ_i w_i ‖s R x_i + t − y_i‖² over s > 0, R ∈ SO(3), t.

    Args:
        src, dst: ``(..., N, 3)`` corresponding points (any leading batch shape; float64 is used).
        weights: ``(..., N)`` non-negative weights (default: all 1).
        with_scale: estimate s (similarity); otherwise s = 1 (rigid).
        collinear_tol: refuse point sets whose second singular value (the RMS spread off the best line) is
            below ``collinear_tol`` times the first: the rotation about that line is then undetermined.
        names: landmark names, for the messages.

    Returns:
        ``s (...)``, ``R (..., 3, 3)``, ``t (..., 3)``, float64 tensors.

    Raises:
        LandmarkError: fewer than 3 points (with non-zero weight), NaN or infinite coordinates or weights,
            collinear or coincident points.

    Example:
        >>> x = torch.tensor([[0., 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=torch.float64)
        >>> s, R, t = umeyama(x, 2 * x + 1)
        >>> round(float(s), 12), [round(v, 12) for v in t.tolist()]
        (2.0, [1.0, 1.0, 1.0])
    """
    src = as_tensor(src)
    dst = as_tensor(dst, device=src.device)
    if src.shape != dst.shape or src.dim() < 2 or src.shape[-1] != 3:
        raise LandmarkError(f"src and dst must both have shape (..., N, 3); got {tuple(src.shape)} and {tuple(dst.shape)}")
    n = src.shape[-2]
    names = list(names) if names is not None else [str(i) for i in range(n)]
    w = torch.ones(src.shape[:-1], dtype=src.dtype, device=src.device) if weights is None else as_tensor(weights, device=src.device)
    w = w.expand(src.shape[:-1])
    bad = ~(torch.isfinite(src).all(-1) & torch.isfinite(dst).all(-1) & torch.isfinite(w))
    if bad.any():
        idx = sorted(set(torch.nonzero(bad)[:, -1].tolist()))
        raise LandmarkError(f"landmarks with NaN or infinite coordinates or weights: {', '.join(names[i] for i in idx)}",
                            [names[i] for i in idx])
    if (w < 0).any():
        raise LandmarkError("landmark weights must be non-negative")
    used = (w > 0).sum(-1)
    if n < 3 or (used < 3).any():
        raise LandmarkError(f"a similarity needs at least 3 landmarks; got {int(used.min()) if n else 0}", names)
    s, R, t, sv_src, sv_dst = _umeyama_core(src, dst, w, with_scale)
    for what, vals in (("scan", sv_src), ("model", sv_dst)):
        ratio = vals[..., 1] / vals[..., 0].clamp_min(torch.finfo(src.dtype).tiny)
        if (vals[..., 0] <= 0).any():
            raise LandmarkError(f"the {what} landmarks all coincide: no transform is determined", names)
        if (ratio < collinear_tol).any():
            raise LandmarkError(
                f"the {what} landmarks are (nearly) collinear: singular values "
                f"{vals.reshape(-1, 3)[0].tolist()} (ratio {float(ratio.min()):.3g} < {collinear_tol:g}); the rotation "
                "about their line is undetermined. Add landmarks off that line",
                names,
            )
    return s, R, t


class RobustFit(NamedTuple):
    """Result of :func:`robust_umeyama`."""

    scale: Tensor  # ()
    rotation: Tensor  # (3, 3)
    translation: Tensor  # (3,)
    inliers: Tensor  # (N,) bool
    residuals: Tensor  # (N,) ‖s R x + t − y‖ (mm) for every landmark under the final fit
    threshold: float  # the rejection threshold used (mm)
    sigma: float  # the robust residual scale from the best minimal subset (mm)
    hypotheses: int  # minimal subsets scored


def _triples(n: int, max_hypotheses: int, gen: torch.Generator) -> Tensor:
    total = math.comb(n, 3)
    if total <= max_hypotheses:
        return torch.tensor(list(itertools.combinations(range(n), 3)), dtype=torch.long)
    # Random distinct triples: argsort of random keys gives a random permutation per row.
    keys = torch.rand(max_hypotheses, n, generator=gen)
    return keys.argsort(-1)[:, :3]


# Over 80 lines for its docstring (35 lines); the code is 48.
def robust_umeyama(
    src,
    dst,
    weights=None,
    with_scale: bool = True,
    threshold: float | None = None,
    min_threshold: float = 0.5,
    max_hypotheses: int = 20000,
    seed: int = 0,
    collinear_tol: float = 1e-3,
    names: Sequence[str] | None = None,
    chunk: int = 8192,
) -> RobustFit:
    """A similarity (or rigid) fit that rejects wrong correspondences (least median of squares + refit).

    Every 3-landmark subset (or ``max_hypotheses`` random ones, seeded) gives a transform, batched through
    :func:`umeyama`'s core; the one with the least median squared residual over all landmarks wins. Its
    residual scale σ = 1.4826 (1 + 5/(N − 3)) √median r² (Rousseeuw & Leroy) sets the threshold
    ``max(2.5 σ, min_threshold)`` unless ``threshold`` (mm) is given; landmarks beyond it are rejected and
    the weighted fit is repeated on the others until the inlier set is stable. With fewer than 5 landmarks
    nothing can be rejected reliably and this is a plain fit.

    Args:
        src, dst: ``(N, 3)`` scan and model landmarks.
        weights: ``(N,)`` weights for the refits.
        with_scale, collinear_tol, names: as in :func:`umeyama`.
        threshold: fixed rejection threshold in mm (default: from σ).
        min_threshold: floor of the σ-based threshold (mm), so exact data reject nothing.
        max_hypotheses: enumerate all C(N, 3) subsets up to this many, else sample this many.
        seed: for the sampled subsets.
        chunk: hypotheses per batch (bounds memory).

    Raises:
        LandmarkError: as :func:`umeyama`, or fewer than 3 inliers left.
    """
    src = as_tensor(src)
    dst = as_tensor(dst, device=src.device)
    if src.dim() != 2:
        raise LandmarkError(f"robust_umeyama takes (N, 3) landmarks, got {tuple(src.shape)}")
    n = src.shape[0]
    names = list(names) if names is not None else [str(i) for i in range(n)]
    w = torch.ones(n, dtype=src.dtype, device=src.device) if weights is None else as_tensor(weights, device=src.device)
    s, R, t = umeyama(src, dst, w, with_scale, collinear_tol, names)  # validates the whole set

    def resid(s, R, t):
        return torch.linalg.vector_norm(s[..., None, None] * (src @ R.transpose(-1, -2)) + t[..., None, :] - dst, dim=-1)

    if n < 5:
        r = resid(s, R, t)
        return RobustFit(s, R, t, torch.ones(n, dtype=torch.bool), r, math.inf, float("nan"), 0)

    gen = torch.Generator().manual_seed(int(seed))
    tri = _triples(n, max_hypotheses, gen).to(src.device)
    best_cost, best = math.inf, None
    ones3 = torch.ones(3, dtype=src.dtype, device=src.device)
    for c0 in range(0, len(tri), chunk):
        idx = tri[c0 : c0 + chunk]
        hs, hR, ht, sv, S = _umeyama_core(src[idx], dst[idx], ones3.expand(len(idx), 3), with_scale)
        ok = (sv[:, 1] > collinear_tol * sv[:, 0]) & (S[:, 1] > collinear_tol * S[:, 0]) & (hs > 0)
        r2 = resid(hs, hR, ht).square()  # (H, N)
        med = r2.median(dim=-1).values  # torch's median: the lower of the two middle values
        med = torch.where(ok, med, torch.full_like(med, math.inf))
        k = int(torch.argmin(med))
        if float(med[k]) < best_cost:
            best_cost, best = float(med[k]), (hs[k], hR[k], ht[k])
    if best is None or not math.isfinite(best_cost):
        raise LandmarkError("every 3-landmark subset is degenerate (collinear); add landmarks off a line", names)
    sigma = 1.4826 * (1 + 5 / (n - 3)) * math.sqrt(best_cost)
    tau = float(threshold) if threshold is not None else max(2.5 * sigma, float(min_threshold))
    inl = resid(*best) < tau
    for _ in range(20):
        if int(inl.sum()) < 3:
            raise LandmarkError(
                f"only {int(inl.sum())} landmarks lie within {tau:.3g} mm of the best fit; too few to register",
                [nm for nm, i in zip(names, inl.tolist()) if not i],
            )
        s, R, t = umeyama(src[inl], dst[inl], w[inl], with_scale, collinear_tol, [nm for nm, i in zip(names, inl.tolist()) if i])
        r = resid(s, R, t)
        new = r < tau
        if torch.equal(new, inl):
            break
        inl = new
    return RobustFit(s, R, t, inl, r, tau, sigma, len(tri))
