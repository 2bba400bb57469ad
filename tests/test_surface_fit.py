"""The point-to-surface fit: its data term, the priors it adds, the Gauss–Newton preconditioner, scale-free
weights, stopping and bad input. References: direct evaluation, finite differences of the re-projected
distance, float64 gradcheck, dense solves, and the point-to-point fit's minimum."""

from __future__ import annotations

import os

import numpy as np
import pytest
import torch

from facemorph import MeshError
from facemorph.errors import ConfigError
from facemorph.fit import FitOptions, _data_blocks, _metric, _prepare, fit_surface
from facemorph.fit.objective import (
    gauss_newton_blocks,
    length_scale,
    quadratic_from_points,
    smoothing_term,
    through_thickness_term,
    volume_smoothing_term,
)
from facemorph.fit.projection import SurfaceTracker, project_to_faces
from facemorph.mesh.builders import shell_mesh
from facemorph.mesh.synthetic import make_case


@pytest.fixture(scope="module")
def small():
    mesh = shell_mesh((4, 3, 1))
    case = make_case("sag", mesh, n_points=600, seed=5, n_attachments=10)
    return mesh, case


def _perturbed(mesh, scale=0.3, seed=0):
    g = torch.Generator().manual_seed(seed)
    return mesh.params + scale * torch.randn(mesh.params.shape, dtype=mesh.dtype, generator=g)


def _positions(mesh):
    xi = mesh.sample_grid(4, include_boundary=True)
    el = torch.arange(mesh.n_elements).repeat_interleave(len(xi))
    return mesh.evaluate(el, xi.repeat(mesh.n_elements, 1))


# ----------------------------------------------------------------------------------------------- data term
def test_tracker_data_term_equals_direct_evaluation(small):
    """Σ w ‖x(e, ξ; u) − p‖² through the faces' bicubic blocks equals evaluating the mesh at the points."""
    mesh, case = small
    u = _perturbed(mesh)
    pts = case.points[None]
    proj = project_to_faces(mesh.with_params(u[None]), pts, "skin")
    tr = SurfaceTracker(mesh.with_params(u[None]), pts, proj, mesh.faces_of("skin"))
    w = torch.rand(1, len(case.points), dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    got = tr.data_term(u[None], w)
    x = mesh.evaluate(proj.elements[0], proj.xi[0], params=u)
    want = (w[0] * ((x - case.points) ** 2).sum(-1)).sum()
    torch.testing.assert_close(got[0], want, rtol=1e-12, atol=1e-9)
    # and the squared distances themselves: the tracker's closest points are the projection's
    torch.testing.assert_close(got[0], (w[0] * proj.distance[0] ** 2).sum(), rtol=1e-10, atol=1e-9)


def test_tracker_data_term_gradcheck(small):
    mesh, case = small
    u = _perturbed(mesh)[None]
    pts = case.points[None, :40]
    # points 0.3 mm off the surface: values of order 1, so the finite differences resolve every entry
    near = project_to_faces(mesh.with_params(u), pts, "skin")
    pts = near.points_on_surface + 0.3 * near.normal
    proj = project_to_faces(mesh.with_params(u), pts, "skin")
    tr = SurfaceTracker(mesh.with_params(u), pts, proj, mesh.faces_of("skin"))
    w = torch.ones(1, 40, dtype=torch.float64)
    uu = u.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda x: tr.data_term(x, w), (uu,))


def test_envelope_gradient_is_the_gradient_of_the_distance(small):
    """At exact closest points the gradient at fixed ξ is the gradient of Σ dist²: central differences of
    the exactly re-projected squared distances agree with it along random directions."""
    mesh, case = small
    u = _perturbed(mesh, 0.2)[None]
    pts = case.points[None]
    faces = mesh.faces_of("skin")

    def dist2(params):
        p = project_to_faces(mesh.with_params(params), pts, faces=faces)
        return float((p.distance**2).sum())

    proj = project_to_faces(mesh.with_params(u), pts, faces=faces)
    tr = SurfaceTracker(mesh.with_params(u), pts, proj, faces)
    uu = u.clone().requires_grad_(True)
    (g,) = torch.autograd.grad(tr.data_term(uu, torch.ones(1, len(case.points), dtype=torch.float64)).sum(), uu)
    gen = torch.Generator().manual_seed(3)
    for _ in range(3):
        d = torch.randn(u.shape, dtype=torch.float64, generator=gen)
        eps = 1e-5
        fd = (dist2(u + eps * d) - dist2(u - eps * d)) / (2 * eps)
        assert fd == pytest.approx(float((g * d).sum()), rel=1e-5)


def test_tracker_update_follows_a_moving_surface(small):
    """After a small move the tracker's closest points equal a fresh exact projection."""
    mesh, case = small
    pts = case.points[None]
    faces = mesh.faces_of("skin")
    proj = project_to_faces(mesh.with_params(mesh.params[None]), pts, faces=faces)
    tr = SurfaceTracker(mesh.with_params(mesh.params[None]), pts, proj, faces)
    u = _perturbed(mesh, 0.5)[None]
    tr.update(u)
    exact = project_to_faces(mesh.with_params(u), pts, faces=faces)
    torch.testing.assert_close(tr.projection().distance, exact.distance, rtol=0, atol=1e-8)


def test_gauss_newton_blocks_equal_the_metric_form(small):
    """The projector rows (normal; normal and in-plane normal beyond a free edge; three axes at a corner)
    give the same blocks as the point-to-plane metric form G = n nᵀ / I − t tᵀ / I."""
    mesh, case = small
    pts = case.points * torch.tensor([1.3, 1.0, 1.3], dtype=torch.float64)  # some beyond the free edges
    proj = project_to_faces(mesh.with_params(mesh.params[None]), pts[None], "skin")
    assert bool(proj.on_boundary.any()) and bool((proj.edge_tangent.norm(dim=-1) == 0)[proj.on_boundary].any())
    w = torch.rand(1, len(case.points), dtype=torch.float64, generator=torch.Generator().manual_seed(2))
    opts = FitOptions()
    prob, _ = _prepare(mesh, [pts], opts, None, None, None, None, None, torch.float64)
    blocks = _data_blocks(prob, proj, w)
    q = quadratic_from_points(mesh, proj.elements, proj.xi, pts[None], w, metric=_metric(proj, 0.0))
    torch.testing.assert_close(blocks, 2 * q.coupled_hessian() / w.sum(), rtol=1e-10, atol=1e-12)
    from facemorph.fit import _projector_vectors

    V = _projector_vectors(proj)
    G = (V[..., :, :, None] * V[..., :, None, :]).sum(-3)
    torch.testing.assert_close(G, _metric(proj, 0.0), rtol=0, atol=1e-12)
    raw = gauss_newton_blocks(mesh, proj.elements, proj.xi, V, w)
    torch.testing.assert_close(raw, q.coupled_hessian(), rtol=1e-10, atol=1e-12)


# ----------------------------------------------------------------------------------------------- priors
def test_through_thickness_term_equals_direct_quadrature_and_ignores_in_wall_motion():
    mesh = shell_mesh((3, 2, 2))
    ell = length_scale(mesh, mesh.faces_of("skin"))
    tt = through_thickness_term(mesh, 0.7, 2, length=ell)
    u = _perturbed(mesh, 0.2, 4)
    # direct: (1/V) Σ_e ∫ 0.7 ℓ² ‖∂Δx/∂ξ₃ / h₃,e‖² |det J| dξ by a 5-point rule, h₃,e the mean ‖∂X/∂ξ₃‖
    from facemorph.mesh import hermite

    pts, w = hermite.gauss_rule(3, 5, torch.float64)
    total, V = 0.0, 0.0
    for e in range(mesh.n_elements):
        el = torch.full((len(pts),), e)
        dX = mesh.dx_dxi(el, pts)
        dU = mesh.dx_dxi(el, pts, params=u) - dX
        p4, w4 = hermite.gauss_rule(3, 4, torch.float64)
        h3 = float((mesh.dx_dxi(torch.full((len(p4),), e), p4)[..., 2].norm(dim=-1) * w4).sum() / w4.sum())
        vol4 = float((torch.linalg.det(mesh.dx_dxi(torch.full((len(p4),), e), p4)).abs() * w4).sum())
        total += vol4 * float((w * (dU[..., 2] ** 2).sum(-1)).sum()) * 0.7 * ell**2 / h3**2
        V += vol4
    assert float(tt(mesh, u)) == pytest.approx(total / V, rel=1e-10)
    # a rigid translation costs nothing; so does a displacement that does not vary across the wall
    shift = mesh.params.clone()
    shift[torch.as_tensor(mesh.param_label == 0)] += torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64)
    assert float(tt(mesh, shift)) == pytest.approx(0.0, abs=1e-18)
    uu = u.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda x: tt(mesh, x), (uu,))


def test_relative_smoothing_is_the_same_for_any_unit_and_refinement():
    """Dimensionless weights: the same displacement field on a mesh in millimetres and in metres, and on a
    mesh refined twice, costs the same (to the discretisation error)."""
    phi = lambda X: X + torch.stack([0.02 * X[..., 2], 0.03 * torch.sin(X[..., 0] / 30.0) * 10, 0.01 * X[..., 0]], -1)  # noqa: E731
    from facemorph.mesh.builders import shell_map, structured_mesh

    def energy(shape, scale):
        base = shell_mesh(shape)
        moved = structured_mesh(lambda s: phi(shell_map()(s)), shape)
        m = base.with_params(base.params * scale)
        u = moved.params * scale
        ell = length_scale(m, m.faces_of("skin"))
        s = smoothing_term(m, m.faces_of("skin"), (1.0, 1.0), (1.0, 1.0, 1.0), length=ell)
        v = volume_smoothing_term(m, 1.0, 1.0, length=ell)
        return float(s(m, u)) / scale**2, float(v(m, u)) / scale**2

    mm = energy((4, 3, 1), 1.0)
    metres = energy((4, 3, 1), 1e-3)
    fine = energy((8, 6, 1), 1.0)
    for a, b in zip(mm, metres):
        assert b == pytest.approx(a, rel=1e-9)
    for a, b in zip(mm, fine):
        assert b == pytest.approx(a, rel=0.15)


def test_a_fit_in_metres_equals_the_fit_in_millimetres(small):
    mesh, case = small
    opts = FitOptions(max_outer=3)
    a = fit_surface(mesh, case.points, opts, attachments=case.attachments)
    ae, axi, at = case.attachments
    m = mesh.with_params(mesh.params * 1e-3)
    b = fit_surface(m, case.points * 1e-3, opts, attachments=(ae, axi, at * 1e-3))
    assert b.metrics["rms_final"] * 1e3 == pytest.approx(a.metrics["rms_final"], rel=1e-4)
    assert float((_positions(b.mesh) * 1e3 - _positions(a.mesh)).norm(dim=-1).max()) <= 1e-3
    assert b.metrics["length_scale_mm"] * 1e3 == pytest.approx(a.metrics["length_scale_mm"], rel=1e-12)


# ----------------------------------------------------------------------------------------------- solver
def test_point_to_point_and_point_to_surface_end_at_the_same_minimum(small):
    """Where an ICP with fixed material points converges (its material points are then the closest points of
    its own result), its minimum is a stationary point of the point-to-surface objective too: the
    point-to-plane rounds (``data="point"``, ``sliding=0``) converge in 5 rounds to the point-to-surface
    fit's minimum (1 round). The point-to-point term (``sliding=1``) heads there too, a little a round."""
    mesh, case = small
    base = dict(exclude_boundary=False, volume_smoothing=1e-3, alpha=(0.03, 0.03), beta=(0.03, 0.03, 0.03),
                decrease_tol=1e-9, inner_tol=1e-9, max_inner=100, tol=0.0)
    surf = fit_surface(mesh, case.points, FitOptions(**base), attachments=case.attachments)
    plane = fit_surface(mesh, case.points, FitOptions(**base, data="point", sliding=0.0, max_outer=40),
                        attachments=case.attachments)
    p2p = fit_surface(mesh, case.points, FitOptions(**base, data="point", max_outer=8), attachments=case.attachments)
    assert surf.converged and plane.converged
    assert plane.metrics["rms_final"] == pytest.approx(surf.metrics["rms_final"], rel=1e-5)
    assert float((_positions(plane.mesh) - _positions(surf.mesh)).norm(dim=-1).max()) <= 1e-3
    assert surf.metrics["rounds"] < plane.metrics["rounds"]
    # point-to-point: not there after 8 rounds, but on its way
    assert not p2p.converged
    assert surf.metrics["rms_final"] < p2p.metrics["rms_final"] < p2p.history[0]["rms"]


def test_preconditioner_stiffening_changes_the_path_not_the_minimum(small):
    """``preconditioner_smoothing`` adds a Sobolev stiffness to the factored Gauss–Newton Hessian only: the
    objective is the same (its terms at any parameters are), a tightly solved fit ends at the same minimum
    with it and without it, and without a volume term there is nothing for it to stand in for (none)."""
    mesh, case = small
    tight = dict(decrease_tol=1e-9, inner_tol=1e-10, max_inner=200, tol=0.0, max_outer=6)
    runs = {ps: fit_surface(mesh, case.points, FitOptions(**tight, preconditioner_smoothing=ps),
                            attachments=case.attachments) for ps in (0.0, 2e-3, 2e-2)}
    base = runs[0.0]
    for ps, r in runs.items():
        assert r.metrics["rounds"] <= 6
        assert r.history[-1]["objective"] == pytest.approx(base.history[-1]["objective"], rel=1e-6), ps
        assert float((_positions(r.mesh) - _positions(base.mesh)).norm(dim=-1).max()) <= 1e-3, ps
    # the objective's terms do not see the option; the preconditioner's blocks do (by the volume weights)
    u = mesh.params + 0.1 * torch.randn(mesh.params.shape, generator=torch.Generator().manual_seed(3),
                                        dtype=mesh.params.dtype)
    def prob(attachments=None, **kw):  # the fit's fixed set-up for these options
        return _prepare(mesh, [case.points], FitOptions(**kw), None, None, attachments, None, None, None)[0]

    a, b = (prob([case.attachments], preconditioner_smoothing=ps) for ps in (0.0, 2e-3))
    assert float(a.quad(a.ref, u[None])) == float(b.quad(b.ref, u[None]))
    assert a.stiffening is None and b.stiffening is not None
    assert float((b.quad_blocks - a.quad_blocks).abs().max()) > 0
    assert prob(volume_local=0.0, volume_global=0.0).stiffening is None
    # the same stiffening whatever the smoothing units, for the same volume weight (mm²)
    xi = prob(smoothing_units="xi", volume_local=0.5 * b.length**2)
    assert xi.k_local == pytest.approx(b.k_local, rel=1e-12)
    assert torch.allclose(xi.stiffening.H, b.stiffening.H, rtol=1e-10, atol=0)
    with pytest.raises(ConfigError):
        FitOptions(preconditioner_smoothing=-1e-3)


def test_preconditioners_solve_the_assembled_matrix(small):
    """Banded Cholesky, SuperLU and dense Cholesky all apply H⁻¹ (to float32 precision); the assembled
    matrix equals Mᵀ blockdiag(H_e) M built from the sparse DOF matrix; node blocks give a positive map."""
    from facemorph.fit.precondition import BandedCholesky, DenseCholesky, HessianPattern, NodeBlocks, SparseLU

    mesh, case = small
    free = torch.arange(mesh.n_params)
    pat = HessianPattern(mesh, free)
    g = torch.Generator().manual_seed(7)
    L = mesh.n_local
    A = torch.randn(mesh.n_elements, 3 * L, 3 * L + 4, dtype=torch.float64, generator=g)
    blocks = A @ A.transpose(1, 2) / (3 * L) + 1e-3 * torch.eye(3 * L, dtype=torch.float64)
    H = pat.dense(pat.values(blocks))
    # the reference assembly: M (E·L, P) ⊗ I₃ from dof_matrix
    M = mesh.dof_matrix().to_dense()
    M3 = torch.kron(M, torch.eye(3, dtype=torch.float64))  # rows (e, l, c), columns (p, c)
    Bd = torch.block_diag(*blocks)
    torch.testing.assert_close(H, M3.T @ Bd @ M3, rtol=1e-10, atol=1e-10)
    rhs = torch.randn(pat.n, dtype=torch.float64, generator=g)
    x = torch.linalg.solve(H, rhs)
    for cls in (BandedCholesky, SparseLU, DenseCholesky):
        y = cls(pat, pat.values(blocks)).apply(rhs)
        assert float((y - x).norm() / x.norm()) < 1e-3, cls.__name__
    nb = NodeBlocks(pat, pat.values(blocks)).apply(rhs)
    assert float((nb * rhs).sum()) > 0


@pytest.mark.parametrize("variant", ["fixed rows", "scale factors"])
def test_hessian_pattern_assembles_fixed_rows_and_scale_factors(small, variant):
    """The pattern's assembly equals Mᵀ blockdiag(H_e) M restricted to the free rows, where rows are fixed
    (some local pairs dropped) and where the DOF map carries coefficients other than 1 (scale factors, as
    scaffoldmaker's meshes have); a batch of blocks assembles as each alone."""
    import copy

    from facemorph.fit.precondition import HessianPattern

    mesh, _ = small
    g = torch.Generator().manual_seed(3)
    if variant == "scale factors":
        mesh = copy.copy(mesh)
        mesh.dof_coef = mesh.dof_coef * (0.5 + torch.rand(mesh.dof_coef.shape, generator=g, dtype=torch.float64))
        free = torch.arange(mesh.n_params)
    else:
        free = torch.as_tensor([p for p in range(mesh.n_params) if p % 5 != 2])
    pat = HessianPattern(mesh, free)
    assert pat.scaled == (variant == "scale factors") and (pat.src is not None) == (variant == "fixed rows")
    L = mesh.n_local
    A = torch.randn(2, mesh.n_elements, 3 * L, 3 * L, dtype=torch.float64, generator=g)
    blocks = A + A.transpose(-1, -2)
    M3 = torch.kron(mesh.dof_matrix().to_dense(), torch.eye(3, dtype=torch.float64))
    cols = (3 * free[:, None] + torch.arange(3)).reshape(-1)
    both = pat.values(blocks)
    for b in range(2):
        want = (M3.T @ torch.block_diag(*blocks[b]) @ M3)[cols][:, cols]
        torch.testing.assert_close(pat.dense(pat.values(blocks[b])), want, rtol=1e-10, atol=1e-10)
        assert torch.equal(both[b], pat.values(blocks[b]))


def test_stop_reasons(small):
    mesh, case = small
    r = fit_surface(mesh, case.points, FitOptions(), attachments=case.attachments)
    assert r.converged and r.metrics["stop_reason"] in ("decrease", "rms_change", "rms_predicted")
    r = fit_surface(mesh, case.points, FitOptions(noise=0.5, decrease_tol=0.0, tol=0.0), attachments=case.attachments)
    assert r.metrics["stop_reason"] == "noise" and r.metrics["rms_final"] <= 0.5
    r = fit_surface(mesh, case.points, FitOptions(max_outer=1, decrease_tol=0.0, tol=0.0), attachments=case.attachments)
    assert not r.converged and r.metrics["stop_reason"] == "max_outer"


def test_edge_rule_keeps_a_scan_that_covers_the_skin_and_drops_one_that_extends_past_it(small):
    """exclude_boundary=auto: points just beyond the free edge (noise on a scan that covers the skin exactly)
    are kept; where the scan goes on far past the edge (neck, hair) the points beyond it are excluded; the
    counts are reported."""
    mesh, case = small
    # points on the skin's side edges (ξ₁ = 0 of elements 0, 4, 8 and ξ₁ = 1 of 3, 7, 11: the 4 × 3 × 1 shell),
    # 0.3 mm beyond them along ∓∂x/∂ξ₁
    k = 14
    t = torch.linspace(0.05, 0.95, k, dtype=torch.float64)
    pts = []
    for els, side in (((0, 4, 8), 0.0), ((3, 7, 11), 1.0)):
        for e in els:
            xi = torch.stack([torch.full((k,), side, dtype=torch.float64), t, torch.ones(k, dtype=torch.float64)], -1)
            el = torch.full((k,), e)
            d = mesh.dx_dxi(el, xi)[..., 0]
            d = d / d.norm(dim=-1, keepdim=True) * (1 if side else -1)
            pts.append(mesh.evaluate(el, xi) + 0.3 * d)
    edge = torch.cat(pts).detach()
    n = len(edge) // 2
    near = torch.cat([case.points, edge])
    r = fit_surface(mesh, near, FitOptions(max_outer=1), attachments=case.attachments)
    assert r.metrics["points_edge_kept"] >= 2 * n - 4 and r.metrics["points_edge_excluded"] == 0
    # extend the scan far past the top and bottom edges: points up to 40 mm beyond the skin there
    far = case.points.clone()
    far[:, 2] = far[:, 2] * 1.6
    r2 = fit_surface(mesh, torch.cat([near, far]), FitOptions(max_outer=1), attachments=case.attachments)
    assert r2.metrics["points_edge_excluded"] > 100
    assert r2.metrics["points_edge_kept"] >= 2 * n - 4  # the side edges' points are still kept


# ----------------------------------------------------------------------------------------------- bad input
def test_bad_input_is_a_clear_error(small):
    mesh, case = small
    with pytest.raises(MeshError, match="usable"):  # no point near the group
        fit_surface(mesh, case.points + 500.0, FitOptions(cutoff=5.0))
    beyond = case.points.clone()
    beyond[:, 0] += 400.0  # every point beyond the skin's edge
    with pytest.raises(MeshError, match="usable"):
        fit_surface(mesh, beyond, FitOptions(exclude_boundary=True))
    bad = case.points.clone()
    bad[3, 1] = float("inf")
    with pytest.raises(MeshError, match="not finite"):
        fit_surface(mesh, bad)
    folded = mesh.params.clone()
    deep = torch.as_tensor(np.isin(mesh.param_node, mesh.groups["deep"].nodes) & (mesh.param_label == 0))
    folded[deep] *= 1.5  # the deep surface pushed out through the skin
    with pytest.raises(MeshError, match="inverted"):
        fit_surface(mesh.with_params(folded), case.points)
    for kw in ({"alpha": (-1.0, 1.0)}, {"volume_local": float("inf")}, {"tol": float("nan")}, {"noise": 0.0},
               {"data": "plane"}, {"exclude_boundary": "maybe"}, {"preconditioner": "magic"}):
        with pytest.raises(ValueError):
            FitOptions(**kw)


def test_threads_setting_is_applied_and_restored():
    from facemorph.errors import FacemorphError
    from facemorph.threads import AUTO_MIN_UNKNOWNS, limited, resolve

    assert resolve("auto", 1000) == 1 and resolve(3) == 3 and resolve("2") == 2 and resolve(None) is None
    assert resolve("auto", AUTO_MIN_UNKNOWNS + 1) >= 1
    for bad in (0, -1, "many", 1.5, True):
        with pytest.raises(FacemorphError):
            resolve(bad)
    before = torch.get_num_threads()
    with limited(1):
        assert torch.get_num_threads() == 1
    assert torch.get_num_threads() == before


def test_threads_limit_reaches_scipys_blas_in_a_fresh_process():
    """The limit reaches the BLAS of scipy's banded factor although nothing had loaded scipy yet (the first
    fit of a CLI run), and the first fit of a process is the same as the next one."""
    import subprocess
    import sys

    code = (
        "import sys, torch, threadpoolctl\n"
        "assert 'scipy.linalg' not in sys.modules\n"
        "from facemorph.threads import limited\n"
        "with limited(1):\n"
        "    import scipy.linalg\n"
        "    n = {i['num_threads'] for i in threadpoolctl.threadpool_info() if 'scipy' in i['filepath']}\n"
        "from facemorph.fit import FitOptions, fit_surface\n"
        "from facemorph.mesh.builders import shell_mesh\n"
        "from facemorph.mesh.synthetic import make_case\n"
        "mesh = shell_mesh((4, 3, 1)); case = make_case('sag', mesh, n_points=600, seed=5, n_attachments=10)\n"
        "a, b = (fit_surface(mesh, case.points, FitOptions(max_outer=2), threads=1).mesh.params for _ in range(2))\n"
        "print(sorted(n), torch.equal(a, b))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split("\n")[-2]
    assert out == "[1] True", out


def test_pooled_memory_serves_large_blocks_from_the_heap_inside_and_restores_glibc_after(monkeypatch, small):
    """Inside pooled_memory a 24 MB tensor comes from the heap (glibc's mmapped bytes do not grow while it
    lives: freed, its pages stay for the next one); after the outermost block glibc's default threshold is
    back and the same tensor is mapped afresh. Off where asked. A fit is the same with and without it.
    (In a fresh process: after other fits a free chunk of the heap may be large enough to serve the tensor
    whatever the threshold, as glibc takes free chunks before it maps.)"""
    import json
    import subprocess
    import sys

    from facemorph import resources

    libc = resources._glibc()
    if libc is None or not hasattr(libc, "mallinfo2"):
        pytest.skip("not glibc >= 2.33")
    code = (
        "import ctypes, json, os, torch\n"
        "from facemorph import resources\n"
        "libc = resources._glibc()\n"
        "class M(ctypes.Structure):\n"
        "    _fields_ = [(n, ctypes.c_size_t) for n in ('arena', 'ordblks', 'smblks', 'hblks', 'hblkhd', 'usmblks',"
        " 'fsmblks', 'uordblks', 'fordblks', 'keepcost')]\n"
        "libc.mallinfo2.restype = M\n"
        "def mapped_by(n):\n"
        "    before = libc.mallinfo2().hblkhd\n"
        "    t = torch.ones(n, dtype=torch.float64)\n"
        "    grown = libc.mallinfo2().hblkhd - before\n"
        "    del t\n"
        "    return grown\n"
        "out = []\n"
        "with resources.pooled_memory() as on:\n"
        "    with resources.pooled_memory() as inner:\n"
        "        pass\n"
        "    out += [on, inner, mapped_by(3_000_000)]\n"
        "out.append(mapped_by(3_000_000))\n"
        "os.environ['FACEMORPH_POOLED_MEMORY'] = '0'\n"
        "with resources.pooled_memory() as on:\n"
        "    out += [on, mapped_by(3_000_000)]\n"
        "print(json.dumps(out))\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "FACEMORPH_POOLED_MEMORY" and k not in resources._MALLOC_ENV}
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, env=env)
    on, inner, inside, after, on_off, off_mapped = json.loads(res.stdout.strip().splitlines()[-1])
    assert on and inner  # nested: the outer block's setting stays after the inner one
    assert inside == 0
    assert after >= 24_000_000
    assert not on_off and off_mapped >= 24_000_000
    monkeypatch.setenv("FACEMORPH_POOLED_MEMORY", "0")
    mesh, case = small
    off = fit_surface(mesh, case.points, FitOptions(max_outer=2)).mesh.params
    monkeypatch.delenv("FACEMORPH_POOLED_MEMORY")
    assert torch.equal(fit_surface(mesh, case.points, FitOptions(max_outer=2)).mesh.params, off)


def test_data_in_other_units_than_the_mesh_is_an_error(small):
    mesh, case = small
    with pytest.raises(MeshError, match=r"1e\+03×|1000×|units"):
        fit_surface(mesh, case.points * 1e-3)  # metres on a millimetre mesh
    with pytest.raises(MeshError, match="units"):
        fit_surface(mesh, case.points * 1e3)
    with pytest.raises(MeshError, match="frame"):
        fit_surface(mesh, case.points + 1e5)
