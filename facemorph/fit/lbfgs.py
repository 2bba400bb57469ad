"""A batched L-BFGS: B independent problems minimised side by side, each with its own line search.

Every subject has its own history, step length, curvature test and stopping test; only the objective
evaluations are shared. A preconditioner ``P ≈ H⁻¹`` (the fit's Gauss–Newton factor) is the two-loop
recursion's initial matrix. With B = 1 it is plain L-BFGS. Why not ``torch.optim.LBFGS``: ``docs/design.md``,
"The solver". This module imports torch only.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor

__all__ = ["LBFGSInfo", "lbfgs"]


@dataclass
class LBFGSInfo:
    """What :func:`lbfgs` did: shared evaluations, and per subject iterations, stop reason and values."""

    evaluations: int
    iterations: Tensor  # (B,) long
    converged: Tensor  # (B,) bool: stopped by the tolerance (not by max_iter or a failed line search)
    f: Tensor  # (B,)
    decrement: Tensor  # (B,) predicted remaining decrease ½ gᵀ H g at the returned point
    g: Tensor  # (B, n) gradient at the returned point
    feas: Tensor | None = None  # (B,) feasibility measure there, when fun returns one

    def at_end(self) -> tuple[Tensor, ...]:
        """``fun`` at the returned point, as :func:`lbfgs`'s ``start`` takes it."""
        return (self.f, self.g) if self.feas is None else (self.f, self.g, self.feas)


def _call(fun, x: Tensor) -> tuple[Tensor, Tensor, Tensor | None]:
    out = fun(x)
    return (out[0], out[1], out[2] if len(out) > 2 else None)



# Long on purpose: one iteration loop (direction, line search, history update, stopping tests) over shared state.
def lbfgs(
    fun: Callable[[Tensor], tuple[Tensor, ...]],
    x0: Tensor,
    *,
    max_iter: int = 100,
    history: int = 20,
    tol: float = 1e-10,
    c1: float = 1e-4,
    c2: float = 0.9,
    max_backtracks: int = 30,
    active: Tensor | None = None,
    margin: float = 0.05,
    first_step: float | None = None,
    precondition: Callable[[Tensor], Tensor] | None = None,
    start: tuple[Tensor, ...] | None = None,
    max_step: Callable[[Tensor], Tensor] | None = None,
) -> tuple[Tensor, LBFGSInfo]:
    """Minimise B independent objectives ``fun(x) -> (f (B,), ∇f (B, n))`` from ``x0`` ``(B, n)``.

    Line search per subject: from the trial step (1; before the first curvature pair ``first_step``, by
    default min(1, 1/‖g‖₁) as ``torch.optim.LBFGS`` starts),
    expand ×4 up to the unit step while the Armijo condition holds and the slope is still steeper than
    ``c2`` × the initial one, shrink by safeguarded cubic interpolation while it fails (non-finite values
    count as failures). Steps beyond the unit step are never tried: in the fit's preconditioned variables
    that is the Gauss–Newton step, and longer ones can jump over the volume term into folded elements.

    ``fun`` may also return a feasibility measure ``m (B,)`` (the fit: the smallest det J / J₀ at the Gauss
    points). A trial with ``m ≤ 0`` is rejected like a failed one while the current point has ``m >
    margin``: a step may not jump from a sound state into a folded one. Near the boundary (``m ≤ margin``)
    crossing is allowed, so the search cannot stall against it.

    ``precondition(q)`` ``(B, n) -> (B, n)``, when given, applies the initial inverse Hessian ``P``, scaled
    by γ = sᵀy / yᵀPy of the newest curvature pair (without it ``P = I``); ``P`` must be linear (it is
    applied once an iteration: P(q) in the two-loop recursion is assembled from P(g) and the stored P(y)). ``max_step(d)`` ``(B, n) -> (B,)``,
    when given, caps every trial step length along the direction ``d`` (a trust radius: a nearly singular
    model's step can be orders of magnitude too long, and backtracking from it costs evaluations). ``start``, when given, is
    ``fun(x0)`` already evaluated by the caller (it is not evaluated again).

    A subject stops when the predicted remaining decrease ½ gᵀ H g (H the current inverse-Hessian model:
    exact for a quadratic whose Hessian is ``P⁻¹``) or the last decrease falls below ``tol · |f|``, when
    its line search fails (no Armijo decrease in ``max_backtracks`` halvings: it is at the limit of
    precision), or after ``max_iter`` iterations.
    Subjects with ``active`` False are held where they are. Non-finite trial values count as failed
    trials (the step is halved).

    Returns:
        the minimisers ``(B, n)`` and an :class:`LBFGSInfo`.
    """
    B, n = x0.shape
    dev, dt = x0.device, x0.dtype
    x = x0.detach().clone()
    if start is None:
        f, g, feas = _call(fun, x)
        evals = 1
    else:
        f, g, feas = start[0], start[1], (start[2] if len(start) > 2 else None)
        evals = 0
    act = torch.ones(B, dtype=torch.bool, device=dev) if active is None else active.clone().to(dev)
    conv = torch.zeros(B, dtype=torch.bool, device=dev)
    its = torch.zeros(B, dtype=torch.long, device=dev)
    m = max(1, history)
    S = torch.zeros(B, m, n, dtype=dt, device=dev)
    Y = torch.zeros_like(S)
    PY = torch.zeros_like(S) if precondition is not None else None  # P applied to each y (P is linear)
    rho = torch.zeros(B, m, dtype=dt, device=dev)
    gamma = torch.ones(B, dtype=dt, device=dev)
    k = 0

    P = (lambda q: q) if precondition is None else precondition
    Pg = P(g)  # kept current: P(q) in the two-loop is P(g) − Σ a P(y) (one application of P an iteration)
    tiny = torch.finfo(dt).tiny
    dec = torch.zeros(B, dtype=dt, device=dev)
    for _ in range(max_iter + 1):
        if not bool(act.any()):
            break
        # Two-loop recursion, per subject (slots without a valid pair have rho = 0 and drop out).
        q = g.clone()
        Pq = Pg.clone()
        alphas = []
        for j in range(min(k, m)):
            i = (k - 1 - j) % m
            a = rho[:, i] * torch.linalg.vecdot(S[:, i], q)
            q.addcmul_(a[:, None], Y[:, i], value=-1)
            if PY is not None:
                Pq.addcmul_(a[:, None], PY[:, i], value=-1)
            alphas.append((i, a))
        r = gamma[:, None] * (Pq if PY is not None else q)
        for i, a in reversed(alphas):
            bb = rho[:, i] * torch.linalg.vecdot(Y[:, i], r)
            r.addcmul_(S[:, i], (a - bb)[:, None])
        d = -r
        gd = (g * d).sum(-1)
        bad = gd >= 0  # not a descent direction (should not happen): the preconditioned gradient, history dropped
        if bool(bad.any()):
            d = torch.where(bad[:, None], -Pg, d)
            gd = torch.where(bad, -(g * Pg).sum(-1), gd)
            rho[bad] = 0
            gamma[bad] = 1
        # The predicted remaining decrease ½ gᵀ H g of the model this direction comes from.
        dec = torch.where(act, -0.5 * gd, dec)
        done = act & (dec <= tol * f.abs().clamp_min(tiny))
        conv |= done
        act &= ~done
        if not bool(act.any()) or _ == max_iter:
            break
        d = d * act[:, None]
        # Trial step: 1 (the L-BFGS model is scaled by γ), except before any curvature pair is stored, where
        # the preconditioner may be far from the Hessian: first_step, or min(1, 1/‖g‖₁) as torch.optim.LBFGS
        # starts (a caller whose variables are preconditioned by the Hessian passes 1: the Newton step).
        t = torch.ones(B, dtype=dt, device=dev)
        if k == 0:
            if first_step is None:
                t = torch.clamp(1 / g.abs().sum(-1).clamp_min(torch.finfo(dt).tiny), max=1.0)
            else:
                t = torch.full((B,), float(first_step), dtype=dt, device=dev)
        if max_step is not None:
            t = torch.minimum(t, max_step(d).to(t))
        need = act.clone()
        have = torch.zeros(B, dtype=torch.bool, device=dev)  # an Armijo point has been found
        shrunk = torch.zeros(B, dtype=torch.bool, device=dev)
        x_new, f_new, g_new = x.clone(), f.clone(), g.clone()
        feas_new = feas
        for _ls in range(max_backtracks):
            xt = torch.where(need[:, None], x + t[:, None] * d, x_new)
            ft, gt, feas_t = _call(fun, xt)
            evals += 1
            fin = torch.isfinite(ft) & torch.isfinite(gt).all(-1)
            if feas_t is not None:
                assert feas is not None, "fun returned a feasibility measure here but not at the start"
                fin &= (feas_t > 0) | (feas <= margin)
            armijo = need & fin & (ft <= f + c1 * t * gd)
            better = armijo & (~have | (ft < f_new))
            x_new = torch.where(better[:, None], xt, x_new)
            f_new = torch.where(better, ft, f_new)
            g_new = torch.where(better[:, None], gt, g_new)
            if feas_t is not None:
                assert feas_new is not None  # set from feas, checked above
                feas_new = torch.where(better, feas_t, feas_new)
            have |= better
            gdt = (torch.where(fin[:, None], gt, torch.zeros_like(gt)) * d).sum(-1)
            # Expand while the slope is still steep (the curvature condition fails) and nothing was cut;
            # shrink where no Armijo point has been found yet; otherwise the search is over.
            expand = better & ~shrunk & (gdt < c2 * gd) & (t < 1.0)
            shrink = need & ~armijo & ~have
            need = expand | shrink
            if not bool(need.any()):
                break
            # Shrink by the minimiser of the cubic through (0, f, f') and (t, f_t, f_t'), kept within
            # [0.01 t, 0.5 t] (halving where the values are not finite or the cubic has no minimum).
            ftf = torch.where(fin, ft, f)
            d1 = gd + gdt - 3 * (f - ftf) / (-t)
            disc = d1 * d1 - gd * gdt
            d2 = disc.clamp_min(0).sqrt()
            tc = t - t * (gdt + d2 - d1) / (gdt - gd + 2 * d2)
            tc = torch.where(fin & (disc >= 0) & torch.isfinite(tc), tc, 0.5 * t)
            t = torch.where(shrink, torch.minimum(torch.maximum(tc, 0.01 * t), 0.5 * t), torch.where(expand, torch.clamp(4 * t, max=1.0), t))
            shrunk |= shrink
        stalled = act & ~have  # no decrease found: at the limit of precision
        moved = act & ~stalled
        its += moved.long()
        s = x_new - x
        yv = g_new - g
        sy = (s * yv).sum(-1)
        yy = (yv * yv).sum(-1)
        upd = moved & (sy > 1e-12 * yy.sqrt() * s.norm(dim=-1))
        i = k % m
        S[:, i] = torch.where(upd[:, None], s, torch.zeros_like(s))
        Y[:, i] = torch.where(upd[:, None], yv, torch.zeros_like(yv))
        rho[:, i] = torch.where(upd, 1 / torch.where(upd, sy, torch.ones_like(sy)), torch.zeros_like(sy))
        if PY is None:
            yPy = yy
        else:
            Pg_new = P(g_new)
            Py = Pg_new - Pg
            PY[:, i] = torch.where(upd[:, None], Py, torch.zeros_like(Py))
            yPy = (yv * Py).sum(-1)
            Pg = Pg_new
        gamma = torch.where(upd & (yPy > 0), sy / torch.where(upd & (yPy > 0), yPy, torch.ones_like(yPy)), gamma)
        k += 1
        decrease = f - f_new
        x, f, g = x_new, f_new, g_new
        if feas is not None:
            assert feas_new is not None  # starts as feas and is only replaced by tensors
            feas = torch.where(moved, feas_new, feas)
        done = moved & (decrease <= 1e-3 * tol * f.abs())
        conv |= done
        act &= ~(done | stalled)
    return x, LBFGSInfo(evals, its, conv, f, dec, g, feas)
