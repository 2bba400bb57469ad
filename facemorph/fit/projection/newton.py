"""Newton iterations for the closest point on one bicubic face (box-bounded in its uv)."""

from __future__ import annotations

import torch
from torch import Tensor

from .basis import eval_face

__all__ = ["face_newton", "newton_lean"]


# ---------------------------------------------------------------------------------------------- face Newton
def _solve2(a: Tensor, b: Tensor, c: Tensor, g: Tensor, fix: Tensor) -> tuple[Tensor, Tensor]:
    """Solve the symmetric 2×2 systems [[a, b], [b, c]] s = −g with fixed components held at 0.

    Returns the step ``(m, 2)`` and whether the (reduced) matrix was positive definite.
    """
    fu, fv = fix[:, 0], fix[:, 1]
    a = torch.where(fu, torch.ones_like(a), a)
    c = torch.where(fv, torch.ones_like(c), c)
    b = torch.where(fu | fv, torch.zeros_like(b), b)
    g = torch.where(fix, torch.zeros_like(g), g)
    det = a * c - b * b
    pd = (a > 0) & (c > 0) & (det > 1e-14 * a * c)
    det = torch.where(pd, det, torch.ones_like(det))
    s = torch.stack([-(c * g[:, 0] - b * g[:, 1]) / det, -(a * g[:, 1] - b * g[:, 0]) / det], -1)
    return s, pd



def _newton_step(w: Tensor, D: Tensor, r: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """One Newton step of ½‖x(w) − p‖² over a face from ``w`` ``(M, 2)``, with ``D`` the face's derivatives
    there (``eval_face(.., 2)``) and ``r = x(w) − p``: the full Hessian where it is positive definite (``pd``),
    else Gauss–Newton (lightly damped); coordinates at a bound whose gradient pushes outward stay fixed.
    Returns the step, the gradient at ``w`` and ``pd``; ``(w + step).clamp(0, 1)`` is the new point."""
    xu, xv = D[:, 1, 0], D[:, 0, 1]
    g = torch.stack([(r * xu).sum(-1), (r * xv).sum(-1)], -1)
    ga, gb, gc = (xu * xu).sum(-1), (xu * xv).sum(-1), (xv * xv).sum(-1)
    fix = ((w <= 0) & (g > 0)) | ((w >= 1) & (g < 0))
    step, pd = _solve2(ga + (r * D[:, 2, 0]).sum(-1), gb + (r * D[:, 1, 1]).sum(-1), gc + (r * D[:, 0, 2]).sum(-1),
                       g, fix)
    if not bool(pd.all()):
        lam = 1e-10 * (ga + gc) + torch.finfo(ga.dtype).tiny
        s_gn, _ = _solve2(ga + lam, gb, gc + lam, g, fix)
        step = torch.where(pd[:, None], step, s_gn)
    return step, g, pd

def face_newton(Q: Tensor, p: Tensor, uv: Tensor, max_iter: int, tol: float) -> tuple[Tensor, Tensor]:
    """Minimise ½‖x(u, v) − p‖² over [0, 1]² per row: projected Newton with a Gauss–Newton fallback.

    Q ``(m, 12, 4)`` face blocks, p ``(m, 3)``, uv ``(m, 2)`` start. Returns uv ``(m, 2)`` and the squared
    distance ``(m,)`` there.

    Active set: a coordinate at a bound whose gradient points out of the box is held fixed and the Newton
    system is solved in the free one(s); the step is projected back onto the box and backtracked (Armijo)
    on the true objective. The full Hessian JᵀJ + Σ r·x,ij gives quadratic convergence; where it is not
    positive definite (far points on concave sides) the damped Gauss–Newton matrix JᵀJ is used instead.
    Second derivatives are evaluated at every trial point, so an accepted trial needs no new evaluation.
    A row stops when its step is below ``tol``, or when a full Newton step (no backtracking, exact Hessian)
    is below ``max(tol, min(1e-7, √tol))``: quadratic convergence leaves an error of the order of its
    square, so the confirming iteration is skipped.
    """
    M = len(uv)
    uv_out = uv.clone()
    d2_out = uv.new_empty(M)
    # A full Newton step this short is in the quadratic regime: the error after it is ~ its square.
    quad_tol = max(tol, min(1e-7, tol**0.5))
    idx = torch.arange(M, device=uv.device)
    q, pp, w = Q, p, uv
    D = eval_face(q, w, 2)
    for it in range(max_iter):
        if idx.numel() == 0:
            break
        r = D[:, 0, 0] - pp
        f0 = 0.5 * (r * r).sum(-1)
        step, g, pd = _newton_step(w, D, r)
        new = (w + step).clamp(0, 1)
        Dn = eval_face(q, new, 2)
        rn = Dn[:, 0, 0] - pp
        fn = 0.5 * (rn * rn).sum(-1)
        dlt = new - w
        # Near convergence f is at rounding level, where the Armijo test cannot pass: a step that is tiny, or
        # a full Newton step of the exact Hessian short enough to be in the quadratic regime (its error is
        # ~ its square), is accepted as it is.
        size = dlt.abs().amax(-1)
        ok = (fn <= f0 + 1e-4 * (g * dlt).sum(-1)) | (size <= 1e-9) | (pd & (size <= quad_tol))
        bad = torch.nonzero(~ok).reshape(-1)
        alpha = torch.ones_like(f0)
        for _ls in range(40):
            if bad.numel() == 0:
                break
            alpha[bad] *= 0.5
            nb = (w[bad] + alpha[bad, None] * step[bad]).clamp(0, 1)
            Db = eval_face(q[bad], nb, 2)
            rb = Db[:, 0, 0] - pp[bad]
            fb = 0.5 * (rb * rb).sum(-1)
            db = nb - w[bad]
            gd = (fb <= f0[bad] + 1e-4 * (g[bad] * db).sum(-1)) | (db.abs().amax(-1) <= 1e-9)
            new[bad], Dn[bad], fn[bad], ok[bad] = nb, Db, fb, gd
            bad = bad[~gd]
        new = torch.where(ok[:, None], new, w)
        D = torch.where(ok[:, None, None, None], Dn, D)
        fcur = torch.where(ok, fn, f0)
        stepn = (new - w).abs().amax(-1)
        done = (stepn <= tol) | ((stepn <= quad_tol) & (alpha == 1) & pd) | ~ok
        if it == max_iter - 1:
            done = torch.ones_like(done)
        di = idx[done]
        uv_out[di], d2_out[di] = new[done], 2 * fcur[done]
        keep = ~done
        idx, q, pp, w, D = idx[keep], q[keep], pp[keep], new[keep], D[keep]
    if idx.numel():  # max_iter == 0
        uv_out[idx], d2_out[idx] = w, ((D[:, 0, 0] - pp) ** 2).sum(-1)
    return uv_out, d2_out


def newton_lean(Q: Tensor, p: Tensor, uv: Tensor, iters: int, done_step: float = 0.0
                 ) -> tuple[Tensor, Tensor, Tensor]:
    """Up to ``iters`` safeguarded Newton steps of ½‖x(u, v) − p‖² over [0, 1]² from ``uv`` (no line search):
    for a start close to the minimum (a surface that moved a little) one or two are converged to rounding.
    A step that does not lower the distance is not taken; a row stops once its step is at most
    ``done_step``. Returns uv, the squared distance and the size of the last step (max-norm in uv; ``inf``
    where a step longer than ``done_step`` was refused: that row has not converged)."""
    M = len(uv)
    last = torch.zeros_like(uv[:, 0])
    uv = uv.clone()
    D = eval_face(Q, uv, 2)
    r = D[:, 0, 0] - p
    f0 = (r * r).sum(-1)
    idx = torch.arange(M, device=uv.device)
    q, pp, w, Da, ra, fa = Q, p, uv, D, r, f0
    for it in range(iters):
        step, _, _ = _newton_step(w, Da, ra)
        new = (w + step).clamp(0, 1)
        Dn = eval_face(q, new, 2)
        rn = Dn[:, 0, 0] - pp
        fn = (rn * rn).sum(-1)
        size = (new - w).abs().amax(-1)
        ok = fn <= fa
        # A refused step this short is rounding at the minimum, not a failure.
        lst = torch.where(ok | (size <= done_step), size, torch.full_like(size, float("inf")))
        w = torch.where(ok[:, None], new, w)
        Da = torch.where(ok[:, None, None, None], Dn, Da)
        ra = torch.where(ok[:, None], rn, ra)
        fa = torch.where(ok, fn, fa)
        uv[idx], f0[idx], last[idx] = w, fa, lst
        keep = lst > done_step
        if it == iters - 1 or not bool(keep.any()):
            break
        idx, q, pp, w, Da, ra, fa = idx[keep], q[keep], pp[keep], w[keep], Da[keep], ra[keep], fa[keep]
    return uv, f0, last
