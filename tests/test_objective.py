"""Objective terms: the precomputed element-block forms equal direct evaluation; gradcheck in float64."""

import numpy as np
import pytest
import torch

from facemorph import MeshError
from facemorph.fit.objective import (
    data_term,
    global_volume_penalty,
    local_volume_penalty,
    quadratic_from_points,
    reference_jacobians,
    robust_weights,
    smoothing_term,
    volume_terms,
)
from facemorph.mesh.builders import box_mesh, shell_mesh


@pytest.fixture
def mesh():
    return shell_mesh((3, 2, 1))


def _points(mesh, n, seed=0):
    g = torch.Generator().manual_seed(seed)
    el = torch.randint(0, mesh.n_elements, (n,), generator=g)
    xi = torch.rand(n, 3, generator=g, dtype=torch.float64)
    return el, xi, g


def _perturbed(mesh, g, s=0.3):
    return mesh.params + s * torch.randn(mesh.params.shape, generator=g, dtype=torch.float64)


def test_data_term_equals_direct_evaluation(mesh):
    el, xi, g = _points(mesh, 400)
    pts = mesh.evaluate(el, xi) + torch.randn(400, 3, generator=g, dtype=torch.float64)
    w = torch.rand(400, generator=g, dtype=torch.float64)
    q = data_term(mesh, el, xi, pts, w)
    u = _perturbed(mesh, g)
    direct = (w * ((mesh.evaluate(el, xi, params=u) - pts) ** 2).sum(-1)).sum() / w.sum()
    torch.testing.assert_close(q(mesh, u), direct, rtol=1e-10, atol=1e-10)
    # and its gradient equals the gradient of the direct form
    ua = u.clone().requires_grad_(True)
    ub = u.clone().requires_grad_(True)
    q(mesh, ua).backward()
    ((w * ((mesh.evaluate(el, xi, params=ub) - pts) ** 2).sum(-1)).sum() / w.sum()).backward()
    torch.testing.assert_close(ua.grad, ub.grad, rtol=1e-9, atol=1e-11)


def test_quadratic_with_derivatives_equals_direct(mesh):
    el, xi, g = _points(mesh, 50)
    derivs = [(1, 0, 0), (0, 2, 0), (1, 1, 0)]
    t = torch.randn(50, 3, 3, generator=g, dtype=torch.float64)
    q = quadratic_from_points(mesh, el, xi, t, derivs=derivs)
    u = _perturbed(mesh, g)
    direct = ((mesh.evaluate(el, xi, derivs, params=u) - t) ** 2).sum()
    torch.testing.assert_close(q(mesh, u), direct, rtol=1e-10, atol=1e-9)


def test_batched_quadratic_equals_loop(mesh):
    el, xi, g = _points(mesh, 60)
    elb = torch.stack([el, el.flip(0)])
    xib = torch.stack([xi, xi.flip(0)])
    pts = torch.randn(2, 60, 3, generator=g, dtype=torch.float64) * 50
    qb = quadratic_from_points(mesh, elb, xib, pts)
    ub = torch.stack([_perturbed(mesh, g), _perturbed(mesh, g)])
    vals = qb(mesh, ub)
    assert vals.shape == (2,)
    for i in range(2):
        qi = quadratic_from_points(mesh, elb[i], xib[i], pts[i])
        torch.testing.assert_close(vals[i], qi(mesh, ub[i]))


def test_smoothing_is_zero_for_rigid_translation_and_matches_quadrature(mesh):
    faces = mesh.faces_of("skin")
    s = smoothing_term(mesh, faces, alpha=(1.0, 2.0), beta=(0.5, 0.25, 3.0))
    vals = torch.as_tensor(mesh.param_label == 0)[:, None]
    shifted = mesh.params + vals * torch.tensor([3.0, -1.0, 2.0], dtype=torch.float64)
    assert abs(float(s(mesh, shifted))) < 1e-9
    # independent check: dense midpoint quadrature of the displacement derivatives on the faces
    g = torch.Generator().manual_seed(3)
    u = _perturbed(mesh, g, 0.5)
    n = 60
    t = (torch.arange(n, dtype=torch.float64) + 0.5) / n
    uu, vv = torch.meshgrid(t, t, indexing="xy")
    uv = torch.stack([uu.reshape(-1), vv.reshape(-1)], -1)
    el, xi = mesh.face_points(faces, uv)
    derivs = [(1, 0, 0), (0, 1, 0), (2, 0, 0), (1, 1, 0), (0, 2, 0)]
    D = mesh.evaluate(el, xi, derivs, params=u - mesh.params)
    wts = torch.tensor([1.0, 2.0, 0.5, 2 * 0.25, 3.0], dtype=torch.float64)
    ref = ((D**2).sum(-1) * wts).sum() / (n * n) / len(faces)
    torch.testing.assert_close(s(mesh, u), ref, rtol=2e-3, atol=0)


def test_volume_terms(mesh):
    J0, w, V0 = reference_jacobians(mesh)
    torch.testing.assert_close(V0, mesh.volume())
    g, l = volume_terms(mesh, mesh.params, J0, w, V0)
    assert float(g) == 0 and float(l) < 1e-28
    # uniform scaling by s: J = s³ J0, so global = local = (s³ − 1)²
    u = mesh.params * 1.01
    g, l = volume_terms(mesh, u, J0, w, V0)
    torch.testing.assert_close(g, torch.tensor((1.01**3 - 1) ** 2, dtype=torch.float64))
    torch.testing.assert_close(l, torch.tensor((1.01**3 - 1) ** 2, dtype=torch.float64))
    torch.testing.assert_close(global_volume_penalty(mesh, u, V0), g)
    torch.testing.assert_close(local_volume_penalty(mesh, u, J0), l)


def test_local_and_global_differ_for_volume_neutral_redistribution():
    """Expanding one element and contracting its neighbour by the same volume: global ≈ 0, local > 0."""
    m = box_mesh((2, 1, 1), size=(2.0, 1.0, 1.0))
    J0, w, V0 = reference_jacobians(m)
    p = m.params.clone()
    mid = np.nonzero((m.params[m.param_label == 0][:, 0] - 1.0).abs().numpy() < 1e-12)[0]
    for node in mid:
        p[node * 8, 0] += 0.2  # move the middle plane: element 1 grows, element 2 shrinks
    g, l = volume_terms(m, p, J0, w, V0)
    assert float(g) < 1e-20 and float(l) > 1e-3


def test_gradcheck_every_term(mesh):
    el, xi, g = _points(mesh, 30)
    pts = torch.randn(30, 3, generator=g, dtype=torch.float64) * 10
    u = _perturbed(mesh, g, 0.1).requires_grad_(True)
    dq = data_term(mesh, el, xi, pts)
    sq = smoothing_term(mesh, mesh.faces_of("skin"))
    J0, w, V0 = reference_jacobians(mesh)
    assert torch.autograd.gradcheck(lambda x: dq(mesh, x), (u,))
    assert torch.autograd.gradcheck(lambda x: sq(mesh, x), (u,))
    assert torch.autograd.gradcheck(lambda x: volume_terms(mesh, x, J0, w, V0)[0], (u,))
    assert torch.autograd.gradcheck(lambda x: volume_terms(mesh, x, J0, w, V0)[1], (u,))


def test_robust_weights():
    d = torch.tensor([0.0, 0.5, 1.0, 2.0, 4.0], dtype=torch.float64)
    assert torch.equal(robust_weights(d), torch.ones(5, dtype=torch.float64))
    torch.testing.assert_close(robust_weights(d, "huber", 1.0), torch.tensor([1, 1, 1, 0.5, 0.25], dtype=torch.float64))
    torch.testing.assert_close(robust_weights(d, "cauchy", 1.0), 1 / (1 + d**2))
    assert float(robust_weights(d, "tukey", 1.0)[-1]) == 0
    with pytest.raises(ValueError, match="unknown robust loss"):
        robust_weights(d, "l7")


def test_bad_targets(mesh):
    el, xi, _ = _points(mesh, 5)
    t = torch.zeros(5, 3, dtype=torch.float64)
    t[2, 1] = float("nan")
    with pytest.raises(MeshError, match="finite"):
        data_term(mesh, el, xi, t)
    with pytest.raises(MeshError, match="shapes disagree"):
        data_term(mesh, el, xi, torch.zeros(4, 3, dtype=torch.float64))


def test_grouped_and_scattered_assembly_agree():
    """Evenly spread points take the grouped (padded, batched-matmul) assembly; points crowded into one
    element of a 200-element mesh take the scatter path. Both equal direct evaluation."""
    mesh = shell_mesh((20, 10, 1))
    el, xi, g = _points(mesh, 1000)
    pts = torch.randn(1000, 3, generator=g, dtype=torch.float64) * 20
    u = _perturbed(mesh, g)
    crowded = torch.zeros_like(el)
    crowded[:3] = torch.tensor([1, 2, 3])
    for e in (el, crowded):
        q = quadratic_from_points(mesh, e, xi, pts)
        direct = ((mesh.evaluate(e, xi, params=u) - pts) ** 2).sum()
        torch.testing.assert_close(q(mesh, u), direct, rtol=1e-10, atol=1e-8)


def _metrics(n, g, sliding=0.3):
    """Random sliding metrics: s²I + (1 − s²) n nᵀ (a surface normal) and some edge-like I − (1 − s²) t tᵀ."""
    nrm = torch.nn.functional.normalize(torch.randn(n, 3, generator=g, dtype=torch.float64), dim=-1)
    eye = torch.eye(3, dtype=torch.float64)
    s2 = sliding**2
    G = s2 * eye + (1 - s2) * nrm[:, :, None] * nrm[:, None, :]
    G[::7] = eye - (1 - s2) * nrm[::7, :, None] * nrm[::7, None, :]
    return G


def test_metric_data_term_equals_direct_evaluation_on_both_assembly_paths():
    """A per-point metric rᵀ G r (the sliding data term) gives a coupled form (E, 3L, 3L) that equals the
    direct sum, with its gradient, on the grouped and the scattered assembly; identity metrics give the
    separable form back."""
    mesh = shell_mesh((20, 10, 1))
    el, xi, g = _points(mesh, 600)
    pts = torch.randn(600, 3, generator=g, dtype=torch.float64) * 20
    w = torch.rand(600, generator=g, dtype=torch.float64)
    G = _metrics(600, g)
    crowded = torch.zeros_like(el)
    crowded[:3] = torch.tensor([1, 2, 3])
    for e in (el, crowded):
        q = quadratic_from_points(mesh, e, xi, pts, w, metric=G)
        assert q.coupled and q.H.shape == (mesh.n_elements, 3 * mesh.n_local, 3 * mesh.n_local)
        ua = _perturbed(mesh, g).requires_grad_(True)
        ub = ua.detach().clone().requires_grad_(True)
        fa = q(mesh, ua)
        r = mesh.evaluate(e, xi, params=ub) - pts
        fb = (w * torch.einsum("nc,ncd,nd->n", r, G, r)).sum()
        torch.testing.assert_close(fa, fb, rtol=1e-10, atol=1e-8)
        fa.backward()
        fb.backward()
        torch.testing.assert_close(ua.grad, ub.grad, rtol=1e-9, atol=1e-8)
        eye = torch.eye(3, dtype=torch.float64).expand(600, 3, 3)
        qi = quadratic_from_points(mesh, e, xi, pts, w, metric=eye)
        qs = quadratic_from_points(mesh, e, xi, pts, w)
        u = ua.detach()
        torch.testing.assert_close(qi(mesh, u), qs(mesh, u), rtol=1e-11, atol=1e-8)
        torch.testing.assert_close(qi.H, qs.coupled_hessian(), rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(qi.coordinate_mean(), qs.H, rtol=1e-12, atol=1e-12)


def test_coupled_forms_add_shift_and_gradcheck(mesh):
    el, xi, g = _points(mesh, 40)
    pts = torch.randn(40, 3, generator=g, dtype=torch.float64) * 10
    q = data_term(mesh, el, xi, pts)
    qc = quadratic_from_points(mesh, el, xi, pts, metric=_metrics(40, g))
    s = smoothing_term(mesh, mesh.faces_of("skin"))
    u = _perturbed(mesh, g, 0.1)
    total = qc + s.unshifted(mesh) + q
    assert total.coupled
    torch.testing.assert_close(total(mesh, u), qc(mesh, u) + s(mesh, u) + q(mesh, u), rtol=1e-11, atol=1e-9)
    # a coupled form shifted by a reference acts on displacements, like the separable ones
    shifted = type(qc)(qc.H, qc.b, qc.c, 1.0, mesh.params.detach())
    torch.testing.assert_close(shifted.unshifted(mesh)(mesh, u), shifted(mesh, u), rtol=1e-11, atol=1e-9)
    assert torch.autograd.gradcheck(lambda x: qc(mesh, x), (u.clone().requires_grad_(True),))


def test_bad_metric_is_reported(mesh):
    el, xi, _ = _points(mesh, 5)
    t = torch.zeros(5, 3, dtype=torch.float64)
    with pytest.raises(MeshError, match="metric must be"):
        quadratic_from_points(mesh, el, xi, t, metric=torch.eye(3, dtype=torch.float64).expand(4, 3, 3))
    G = torch.eye(3, dtype=torch.float64).repeat(5, 1, 1)
    G[1, 0, 0] = float("nan")
    with pytest.raises(MeshError, match="finite"):
        quadratic_from_points(mesh, el, xi, t, metric=G)
