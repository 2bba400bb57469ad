"""HermiteMesh: evaluation against a naive loop, volumes, Jacobians, inverted elements, faces, builders."""

import itertools
import math

import numpy as np
import pytest
import torch

from facemorph import HermiteMesh, InvertedElementError, MeshError
from facemorph.mesh import hermite
from facemorph.mesh.builders import box_mesh, hermite_from_hexahedra, shell_mesh, shell_volume, structured_mesh


def _rand_points(mesh, n, seed=0):
    g = torch.Generator().manual_seed(seed)
    el = torch.randint(0, mesh.n_elements, (n,), generator=g)
    xi = torch.rand(n, mesh.dim, generator=g, dtype=mesh.dtype)
    return el, xi


def _naive_evaluate(mesh: HermiteMesh, e: int, xi, deriv):
    """Deliberately naive: loop over local nodes, labels and DOF-map terms with 1-D basis products."""
    basis = mesh.basis
    multis = hermite.label_multi_indices(basis)
    out = np.zeros(3)
    params = mesh.params.detach().numpy()
    for n in range(2**mesh.dim):
        for k, m in enumerate(multis):
            l = n * len(multis) + k
            phi = 1.0
            for d in range(mesh.dim):
                i = (n >> d) & 1
                f = hermite.basis_1d(basis[d], torch.tensor(float(xi[d]), dtype=torch.float64), deriv[d])
                phi *= float(f[i, m[d]])
            for j in range(mesh.dof_index.shape[2]):
                out += phi * float(mesh.dof_coef[e, l, j]) * params[int(mesh.dof_index[e, l, j])]
    return out


def _warped_mesh(shape=(2, 2, 1)):
    def phi(s):
        x, y, z = s[..., 0], s[..., 1], s[..., 2]
        return torch.stack([3 * x + 0.3 * torch.sin(2 * y), 2 * y + 0.2 * x * z, 1.5 * z + 0.1 * torch.cos(x + y)], -1)

    return structured_mesh(phi, shape)


def _general_map_mesh():
    """A mesh whose DOF map uses versions, a general map (d/ds1 + d/ds2 with a scale factor), zero labels."""
    m = _warped_mesh((2, 1, 1))
    P = m.n_params
    extra = torch.randn(2, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(5)) * 0.1
    params = torch.cat([m.params, extra])
    E, L, _ = m.dof_index.shape
    idx = torch.zeros(E, L, 2, dtype=torch.long)
    coef = torch.zeros(E, L, 2, dtype=torch.float64)
    idx[..., 0] = m.dof_index[..., 0]
    coef[..., 0] = 1
    # element 1, local node 0, label d/ds1: 0.5 * (d/ds1 + version-2 parameter); label d2/ds1ds2 -> zero
    idx[1, 1, 1] = P
    coef[1, 1, 0] = 0.5
    coef[1, 1, 1] = 0.5
    coef[1, 3, 0] = 0
    idx[1, 7, 0] = P + 1
    pn = np.concatenate([m.param_node, [m.element_nodes[1, 0]] * 2])
    pl = np.concatenate([m.param_label, [1, 7]])
    pv = np.concatenate([m.param_version, [2, 2]])
    return HermiteMesh(params, m.basis, idx, coef, m.element_nodes, param_node=pn, param_label=pl, param_version=pv)


@pytest.mark.parametrize("make", [_warped_mesh, _general_map_mesh, lambda: shell_mesh((2, 2, 1), basis="linear")])
def test_evaluate_matches_naive_loop(make):
    mesh = make()
    el, xi = _rand_points(mesh, 12)
    derivs = [(0, 0, 0), (1, 0, 0), (0, 1, 0), (0, 0, 1), (1, 1, 0), (2, 0, 1), (1, 1, 1), (0, 3, 0)]
    got = mesh.evaluate(el, xi, derivs)
    for p in range(len(el)):
        for j, a in enumerate(derivs):
            ref = _naive_evaluate(mesh, int(el[p]), xi[p].numpy(), a)
            np.testing.assert_allclose(got[p, j].numpy(), ref, rtol=1e-12, atol=1e-11)


def test_dof_matrix_equals_gather():
    mesh = _general_map_mesh()
    M = mesh.dof_matrix()
    torch.testing.assert_close((M @ mesh.params).reshape(mesh.n_elements, mesh.n_local, 3), mesh.element_dofs())


def test_evaluate_derivatives_match_finite_differences():
    mesh = _warped_mesh()
    el, xi = _rand_points(mesh, 20, seed=1)
    xi = xi.clamp(0.05, 0.95)
    h = 1e-6
    for d in range(3):
        e = torch.zeros(3, dtype=torch.float64)
        e[d] = h
        fd = (mesh.evaluate(el, xi + e) - mesh.evaluate(el, xi - e)) / (2 * h)
        a = [0, 0, 0]
        a[d] = 1
        torch.testing.assert_close(mesh.evaluate(el, xi, [tuple(a)])[:, 0], fd, atol=1e-7, rtol=1e-7)


def test_batched_equals_loop_and_shared_equals_batched_points():
    mesh = _warped_mesh()
    g = torch.Generator().manual_seed(2)
    params = mesh.params + 0.05 * torch.randn(2, 3, *mesh.params.shape, generator=g, dtype=torch.float64)
    mb = mesh.with_params(params)
    el, xi = _rand_points(mesh, 30)
    derivs = [(0, 0, 0), (1, 0, 0)]
    out = mb.evaluate(el, xi, derivs)
    assert out.shape == (2, 3, 30, 2, 3)
    vols = mb.volume()
    assert vols.shape == (2, 3)
    for i, j in itertools.product(range(2), range(3)):
        single = mesh.with_params(params[i, j])
        torch.testing.assert_close(out[i, j], single.evaluate(el, xi, derivs))
        torch.testing.assert_close(vols[i, j], single.volume())
    # per-subject points
    elb = el.expand(2, 3, 30)
    xib = xi.expand(2, 3, 30, 3)
    torch.testing.assert_close(mb.evaluate(elb, xib, derivs), out)
    # chunking does not change results
    torch.testing.assert_close(mb.evaluate(el, xi, derivs, chunk=7), out)


def test_gradcheck_wrt_params_and_xi():
    mesh = _general_map_mesh()
    el, xi = _rand_points(mesh, 5)
    u = mesh.params.clone().requires_grad_(True)
    xr = xi.clone().requires_grad_(True)
    f = lambda u_, x_: mesh.evaluate(el, x_, [(0, 0, 0), (1, 0, 0), (0, 1, 1)], params=u_)
    assert torch.autograd.gradcheck(f, (u, xr))
    assert torch.autograd.gradcheck(lambda u_: mesh.volume(params=u_), (u,))
    assert torch.autograd.gradcheck(lambda u_: mesh.jacobian(el, xi, params=u_), (u,))


def test_box_volume_exact():
    m = box_mesh((3, 2, 2), size=(30.0, 20.0, 7.5), origin=(-4.0, 2.0, 1.0))
    assert abs(float(m.volume()) - 30 * 20 * 7.5) / (30 * 20 * 7.5) < 1e-12
    ev = m.element_volumes()
    assert ev.shape == (12,)
    torch.testing.assert_close(ev, torch.full((12,), 30 * 20 * 7.5 / 12, dtype=torch.float64), rtol=1e-13, atol=0)
    # An affine map of all parameters (positions get A x + b, derivatives A d) scales volume by det A.
    A = torch.tensor([[1.2, 0.3, 0.0], [0.1, 0.9, 0.2], [0.0, -0.4, 1.1]], dtype=torch.float64)
    vals = torch.as_tensor(m.param_label == 0)[:, None]
    p = m.params @ A.T + vals * torch.tensor([5.0, -3.0, 2.0], dtype=torch.float64)
    v = float(m.with_params(p).volume())
    assert abs(v - float(torch.linalg.det(A)) * 4500) / 4500 < 1e-12


def test_shell_volume_converges_at_fourth_order():
    """Cubic Hermite interpolation of a smooth map: position error O(h⁴), hence volume error O(h⁴)."""
    V = shell_volume()
    errs = []
    for n in (2, 4, 8):
        m = shell_mesh((n, n, 1))
        errs.append(abs(float(m.volume()) - V) / V)
    rates = [math.log2(errs[i] / errs[i + 1]) for i in range(2)]
    assert all(3.6 < r < 4.4 for r in rates), (errs, rates)
    assert errs[-1] < 2e-5


def test_gauss_order_five_is_exact_for_tricubic():
    m = shell_mesh((2, 2, 1), azimuth=(-1.5, 1.5), elevation=(-1.0, 1.0), thickness=40.0)
    v5, v8 = float(m.volume(order=5)), float(m.volume(order=8))
    assert abs(v5 - v8) / v8 < 1e-13
    assert abs(float(m.volume(order=3)) - v8) / v8 > 1e-12  # and the 5-point rule is needed


def test_jacobian_and_deformation_gradient():
    ref = _warped_mesh()
    A = torch.tensor([[1.1, 0.2, 0.0], [0.0, 0.95, 0.3], [0.1, 0.0, 1.05]], dtype=torch.float64)
    vals = torch.as_tensor(ref.param_label == 0)[:, None]
    deformed = ref.with_params(ref.params @ A.T + vals * torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64))
    el, xi = _rand_points(ref, 40)
    F = deformed.deformation_gradient(ref, el, xi)
    torch.testing.assert_close(F, A.expand(40, 3, 3), atol=1e-12, rtol=1e-12)
    torch.testing.assert_close(deformed.jacobian(el, xi) / ref.jacobian(el, xi), torch.linalg.det(A).expand(40))
    with pytest.raises(MeshError, match="topology"):
        box_mesh((1, 1, 1)).deformation_gradient(ref, el[:1] * 0, xi[:1])


def test_inverted_element_detection():
    m = box_mesh((3, 1, 1), size=(3.0, 1.0, 1.0))
    assert len(m.inverted_elements().elements) == 0
    m.check_inverted()
    # Push node (x=2, y=0, z=0) far past its neighbour at x=1: the middle element (id 2) folds over.
    p = m.params.clone()
    node = int(np.nonzero((m.params[m.param_label == 0] - torch.tensor([2.0, 0, 0], dtype=torch.float64)).norm(dim=1) < 1e-12)[0][0])
    p[node * 8] = torch.tensor([0.2, 0.0, 0.0], dtype=torch.float64)
    bad = m.with_params(p)
    rep = bad.inverted_elements()
    assert 2 in rep.element_ids.tolist()
    assert rep.min_jacobian.shape == (3,)
    with pytest.raises(InvertedElementError, match="inverted") as info:
        bad.check_inverted()
    assert 2 in info.value.elements


def test_external_faces_and_groups():
    m = box_mesh((2, 3, 1))
    ext = m.external_faces()
    assert len(ext) == 2 * (2 * 3 + 3 * 1 + 2 * 1)
    assert set(map(tuple, m.faces_of("xi3_1").tolist())) == {(e, 6) for e in range(6)}
    with pytest.raises(MeshError, match="no group"):
        m.faces_of("nope")


def test_tessellation_is_closed_and_outward():
    """Divergence theorem on the tessellated external surface recovers the volume with positive sign."""
    m = _warped_mesh()
    t = m.tessellate(None, resolution=12)
    v = t.vertices[torch.as_tensor(t.triangles)]  # (T, 3, 3)
    signed = (torch.linalg.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]) * (v[:, 0] + v[:, 1] + v[:, 2])).sum() / 18
    assert abs(float(signed) - float(m.volume())) / float(m.volume()) < 1e-3
    assert t.elements.shape == (t.vertices.shape[0],) and t.xi.shape == (t.vertices.shape[0], 3)


def test_hermite_from_hexahedra_reproduces_affine_grid():
    ref = box_mesh((2, 2, 2), size=(2.0, 2.0, 2.0))
    A = torch.tensor([[1.0, 0.5, 0.0], [0.0, 1.0, 0.2], [0.3, 0.0, 1.0]], dtype=torch.float64)
    pts = ref.params[ref.param_label == 0] @ A.T
    m = hermite_from_hexahedra(pts, ref.element_nodes)
    el, xi = _rand_points(m, 50)
    torch.testing.assert_close(m.evaluate(el, xi), ref.evaluate(el, xi) @ A.T, atol=1e-12, rtol=1e-12)
    flipped = ref.element_nodes.copy()
    flipped[0] = flipped[0][[1, 0, 3, 2, 5, 4, 7, 6]]  # element 0 with ξ₁ reversed
    with pytest.raises(MeshError, match="orientation"):
        hermite_from_hexahedra(pts, flipped)


def test_constructor_errors():
    m = box_mesh((1, 1, 1))
    with pytest.raises(MeshError, match=r"\(\.\.\., P, 3\)"):
        HermiteMesh(m.params[:, :2], m.basis, m.dof_index, m.dof_coef, m.element_nodes)
    with pytest.raises(MeshError, match="unknown basis"):
        HermiteMesh(m.params, ("hermite", "hermite", "q.Lagrange"), m.dof_index, m.dof_coef, m.element_nodes)
    with pytest.raises(MeshError, match="out of range"):
        HermiteMesh(m.params[:10], m.basis, m.dof_index, m.dof_coef, m.element_nodes)
    with pytest.raises(MeshError, match="xi must have shape"):
        m.evaluate(torch.tensor([0]), torch.zeros(1, 2, dtype=torch.float64))
    with pytest.raises(MeshError, match="out of range"):
        m.evaluate(torch.tensor([3]), torch.zeros(1, 3, dtype=torch.float64))


def test_float32_and_describe():
    m = box_mesh((2, 1, 1), size=(2.0, 1.0, 1.0)).to(dtype=torch.float32)
    assert m.volume().dtype == torch.float32
    assert abs(float(m.volume()) - 2.0) < 1e-5
    d = m.describe()
    for k in ("elements", "nodes", "groups", "volume", "min_jacobian", "bbox"):
        assert k in d
    assert d["elements"] == 2 and d["nodes"] == 12
