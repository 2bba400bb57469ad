"""Host-mesh transfer: exactness under affine host maps, agreement with φ and its derivatives computed
independently (finite differences through an inverse map), convergence under slave refinement, the full
rule against the paper's first-order rule, gradients, batches, and errors.

The reference host is a curved slab whose map is a polynomial of degree <= 3 in each grid coordinate, so
the tricubic host reproduces it exactly and slave nodes placed at ``R(g(s))`` (g a smooth warp into the
host's grid) sit exactly at known host material points.
"""

from __future__ import annotations

import functools
import itertools
import math

import numpy as np
import pytest
import torch

from facemorph import MeshError
from facemorph.hostmesh import TriangleSurface, deformation_derivatives, embed, embed_many
from facemorph.mesh import HermiteMesh, hermite
from facemorph.mesh.builders import box_mesh, shell_mesh, structured_mesh

DT = torch.float64
HOST_SHAPE = (2, 2, 1)


# ------------------------------------------------------------------------------------------ geometry
def ref_map(s):
    """Curved slab, degree <= 3 per grid coordinate (exact in a tricubic Hermite host)."""
    s1, s2, s3 = s[..., 0], s[..., 1], s[..., 2]
    x = 80 * (s1 - 0.5) + 4 * s3 * (s2 - 0.5) ** 2
    y = 60 * (s2 - 0.5) + 3 * s1**2 * s3
    z = 15 * s3 + 12 * (s1 - 0.5) ** 2 + 5 * s1 * s2 * (1 - s2)
    return torch.stack([x, y, z], -1)


def poly_bulge(s):
    """A bulge ('puffed cheek') plus shear, still degree <= 3 per grid coordinate: φ is globally smooth."""
    s1, s2, s3 = s[..., 0], s[..., 1], s[..., 2]
    d = torch.stack([3 * s2**2 * s3, -2 * s1 * s3**2, 18 * s1 * (1 - s1) * s2 * (1 - s2) * (0.5 + s3)], -1)
    return ref_map(s) + d


def gauss_bulge(x):
    """A smooth non-polynomial deformation of space: Gaussian bulge, radial swell and a twist about z."""
    c = torch.tensor([0.0, 0.0, 8.0], dtype=x.dtype)
    r = x - c
    w = torch.exp(-(r**2).sum(-1) / (2 * 18.0**2))[..., None]
    up = torch.tensor([0.0, 0.0, 1.0], dtype=x.dtype)
    y = x + 7.0 * w * up + 0.15 * w * r
    a = 0.004 * x[..., 2:3]
    ca, sa = torch.cos(a), torch.sin(a)
    return torch.cat([ca * y[..., :1] - sa * y[..., 1:2], sa * y[..., :1] + ca * y[..., 1:2], y[..., 2:]], -1)


def warp(s):
    """Smooth warp of [0, 1]^3 into the host's grid interior (slave nodes stay off host element faces)."""
    s1, s2, s3 = s[..., 0], s[..., 1], s[..., 2]
    return torch.stack(
        [
            0.1 + 0.8 * s1 + 0.04 * torch.sin(math.pi * s2),
            0.1 + 0.7 * s2 + 0.03 * torch.sin(2 * math.pi * s1) * s3,
            0.2 + 0.6 * s3 + 0.05 * s1 * s2,
        ],
        -1,
    )


def _lift(s):
    """2-D slave grid coordinates -> 3-D (a sheet at s3 = 0.4 of the warp)."""
    return s if s.shape[-1] == 3 else torch.cat([s, torch.full_like(s[..., :1], 0.4)], -1)


def node_grid(shape):
    """Node grid coordinates of :func:`structured_mesh` ``(Nn, d)``, direction 1 fastest."""
    axes = [torch.linspace(0, 1, n + 1, dtype=DT) for n in shape]
    g = torch.meshgrid(*reversed(axes), indexing="ij")
    return torch.stack([a.reshape(-1) for a in reversed(g)], -1)


def material(gs, host_shape=HOST_SHAPE):
    """Host element index and ξ of host grid coordinates ``(N, 3)`` (structured element order)."""
    n = torch.tensor(host_shape, dtype=DT)
    t = gs * n
    i = torch.minimum(t.floor(), n - 1)
    xi = t - i
    i = i.long()
    return i[:, 0] + host_shape[0] * (i[:, 1] + host_shape[1] * i[:, 2]), xi


@functools.cache
def make_host(deform=None):
    """Reference host (``None``) or a deformed one: ``"poly"`` (exact, φ globally smooth) or ``"gauss"``
    (Hermite mesh of gauss_bulge∘R: φ smooth inside host elements, C¹ across them). Cached: don't mutate."""
    if deform is None:
        return structured_mesh(ref_map, HOST_SHAPE)
    if deform == "poly":
        return structured_mesh(poly_bulge, HOST_SHAPE)
    return structured_mesh(lambda s: gauss_bulge(ref_map(s)), HOST_SHAPE)


def with_version(m: HermiteMesh, grid) -> HermiteMesh:
    """Add version 2 of d/ds1 (and of the cross derivatives containing s1) at the node nearest the middle
    of the grid, used with scale factor 0.5 by the elements on its +s1 side: a kinked slave with versions
    and scale factors (a cross derivative's scale factor = the product of its directions')."""
    node = int(np.argmin(((grid.numpy() - 0.5) ** 2).sum(-1)))
    g = torch.Generator().manual_seed(7)
    labels = [k for k in range(m.n_labels) if k & 1]
    old_rows = [int(np.nonzero((m.param_node == node) & (m.param_label == k))[0][0]) for k in labels]
    base = m.params[old_rows]
    delta = torch.randn(len(labels), 3, generator=g, dtype=DT) * 0.2 * base.norm(dim=-1, keepdim=True)
    new = 2.0 * (base + delta)
    P = m.n_params
    params = torch.cat([m.params, new])
    dof_index, dof_coef = m.dof_index.clone(), m.dof_coef.clone()
    nl = m.n_labels
    for e in range(m.n_elements):
        for n in range(2**m.dim):
            if m.element_nodes[e, n] == node and (n & 1) == 0:
                for j, k in enumerate(labels):
                    dof_index[e, n * nl + k, 0] = P + j
                    dof_coef[e, n * nl + k, 0] = 0.5
    return HermiteMesh(
        params, m.basis, dof_index, dof_coef, m.element_nodes, node_ids=m.node_ids,
        param_node=np.concatenate([m.param_node, np.full(len(labels), node)]),
        param_label=np.concatenate([m.param_label, labels]),
        param_version=np.concatenate([m.param_version, np.full(len(labels), 2)]),
        element_ids=m.element_ids, groups=m.groups,
    )


@functools.cache
def make_slave(shape, version=False):
    """Slave over R∘g (curved, not polynomial) with its nodes' known host material coordinates.
    Cached: don't mutate."""
    m = structured_mesh(lambda s: ref_map(warp(_lift(s))), shape)
    grid = node_grid(shape)
    if version:
        m = with_version(m, grid)
    el, xi = material(warp(_lift(grid)))
    return m, el, xi


def inverse_map(host: HermiteMesh, X, el, xi, iters=8):
    """Naive inverse map for tests, independent of facemorph.fit.projection: Newton for x(el, ξ) = X from the
    guess ``xi`` in the given elements (the points lie near the guesses, inside those elements)."""
    d = [(0, 0, 0), (1, 0, 0), (0, 1, 0), (0, 0, 1)]
    xi = xi.clone()
    for _ in range(iters):
        D = host.evaluate(el, xi, d)
        xi = xi - torch.linalg.solve(D[:, 1:].transpose(-1, -2), (D[:, 0] - X).unsqueeze(-1)).squeeze(-1)
    assert float((host.evaluate(el, xi) - X).norm(dim=-1).max()) < 1e-10
    assert float(torch.maximum(-xi, xi - 1).max()) < 0, "inverse_map: a point left its element"
    return xi


def corner_fd(slave, node_el, node_xi, host_ref, host_def, h=1e-3):
    """Element DOFs of φ∘X_slave at every slave element corner by central finite differences along the
    slave's parametric lines (Richardson-extrapolated from steps h and 2h), φ(X) evaluated by inverse-mapping
    X through the reference host (Newton from the corner node's material point ``node_el``, ``node_xi``) and
    evaluating the deformed host. Returns ``(E, 2**d * n_labels, 3)`` like ``element_dofs``."""
    d = slave.dim
    multis = hermite.label_multi_indices(slave.basis)
    nl = len(multis)
    E = slave.n_elements
    out = []
    for step in (h, 2 * h):
        etas, wts, tgt, corner_of = [], [], [], []
        for n in range(2**d):
            corner = [float((n >> i) & 1) for i in range(d)]
            for k, m in enumerate(multis):
                dirs = [i for i in range(d) if m[i]]
                for sig in itertools.product((-1.0, 1.0), repeat=len(dirs)):
                    eta = list(corner)
                    for i, sg in zip(dirs, sig):
                        eta[i] += sg * step
                    etas.append(eta)
                    wts.append(float(np.prod(sig)) / (2 * step) ** len(dirs))
                    tgt.append(n * nl + k)
                    corner_of.append(n)
        Q = len(etas)
        eta = torch.tensor(etas, dtype=DT).repeat(E, 1)
        el = torch.arange(E).repeat_interleave(Q)
        node = torch.as_tensor(slave.element_nodes)[el, torch.tensor(corner_of).repeat(E)]
        X = slave.evaluate(el, eta)
        xih = inverse_map(host_ref, X, node_el[node], node_xi[node])
        x = host_def.evaluate(node_el[node], xih).reshape(E, Q, 3) * torch.tensor(wts, dtype=DT)[None, :, None]
        out.append(torch.zeros(E, 2**d * nl, 3, dtype=DT).index_add_(1, torch.tensor(tgt), x))
    return (4 * out[0] - out[1]) / 3


@functools.cache
def gauss_fd(shape, version):
    """:func:`corner_fd` of the slave ``make_slave(shape, version)`` under the Gaussian bulge."""
    slave, el, xi = make_slave(shape, version)
    return corner_fd(slave, el, xi, make_host(), make_host("gauss"), h=4e-3)


def order_errors(got, ref, slave):
    """Max error / max magnitude of element DOFs by derivative order (0..3)."""
    multis = hermite.label_multi_indices(slave.basis)
    order = torch.tensor([sum(m) for m in multis]).repeat(2**slave.dim)
    out = {}
    for o in sorted(set(order.tolist())):
        sel = order == o
        out[o] = float((got[:, sel] - ref[:, sel]).abs().max() / ref[:, sel].abs().max())
    return out


def affine(params, labels, A, b):
    """x -> A x + b on nodal parameters: values get A·+b, derivatives A·."""
    return params @ A.T + torch.as_tensor(labels == 0)[:, None] * b


A_MAT = torch.tensor([[1.1, 0.2, -0.1], [0.05, 0.9, 0.3], [-0.2, 0.1, 1.2]], dtype=DT)
B_VEC = torch.tensor([3.0, -2.0, 5.0], dtype=DT)


# ------------------------------------------------------------------------------------------ tests
def test_fixture_geometry():
    """The helpers are what the tests assume: exact host, slave nodes on known material points, off faces."""
    host = make_host()
    g = torch.Generator().manual_seed(0)
    s = torch.rand(200, 3, generator=g, dtype=DT)
    torch.testing.assert_close(host.evaluate(*material(s)), ref_map(s), atol=1e-11, rtol=0)
    slave, el, xi = make_slave((3, 2, 2), version=True)
    pos = slave.params[torch.as_tensor(slave.param_label == 0)]
    torch.testing.assert_close(host.evaluate(el, xi), pos, atol=1e-11, rtol=0)
    assert float(torch.minimum(xi, 1 - xi)[:, :2].min()) > 0.02


@pytest.mark.parametrize("host_kind", ["slab", "shell"])
def test_affine_host_carries_any_slave_exactly(host_kind):
    """x -> A x + b on the host gives exactly A·+b / A· on every slave row (tricubic with a version and
    scale factors; bicubic; points; a triangle surface with normals by A⁻ᵀ)."""
    if host_kind == "slab":
        host = make_host()
        slave, el, xi = make_slave((3, 2, 2), version=True)
        sheet, el2, xi2 = make_slave((3, 2))
    else:  # a non-polynomial curved host; slave positions moved onto its material points
        host = shell_mesh((4, 3, 1))
        (slave, el, xi), (sheet, el2, xi2) = make_slave((3, 2, 2), version=True), make_slave((3, 2))
        el, el2 = el * 3 % 12, el2 * 5 % 12  # spread over the shell's 12 elements
        moved_onto = []
        for m, e, x in ((slave, el, xi), (sheet, el2, xi2)):
            p = m.params.clone()
            p[torch.as_tensor(m.param_label == 0)] = host.evaluate(e, x)
            moved_onto.append(m.with_params(p))
        slave, sheet = moved_onto
    moved = host.with_params(affine(host.params, host.param_label, A_MAT, B_VEC))
    for m, e, x in ((slave, el, xi), (sheet, el2, xi2)):
        emb = embed(host, m, elements=e, xi=x)
        expect = affine(m.params, m.param_label, A_MAT, B_VEC)
        for method in ("matrix", "direct"):
            got = emb.transfer(moved, method=method)
            torch.testing.assert_close(got.params, expect, atol=1e-10, rtol=0)
    # points and a surface (normals transform by A^-T, renormalised)
    g = torch.Generator().manual_seed(1)
    e = torch.randint(0, host.n_elements, (50,), generator=g)
    x = torch.rand(50, 3, generator=g, dtype=DT)
    pts = host.evaluate(e, x)
    nrm = torch.nn.functional.normalize(torch.randn(50, 3, generator=g, dtype=DT), dim=-1)
    torch.testing.assert_close(embed(host, pts, elements=e, xi=x).transfer(moved), pts @ A_MAT.T + B_VEC, atol=1e-10, rtol=0)
    surf = embed(host, (pts, np.zeros((0, 3), np.int64), nrm), elements=e, xi=x).transfer(moved)
    n_exp = torch.nn.functional.normalize(nrm @ torch.linalg.inv(A_MAT), dim=-1)
    torch.testing.assert_close(surf.normals, n_exp, atol=1e-12, rtol=0)
    torch.testing.assert_close(surf.vertices, pts @ A_MAT.T + B_VEC, atol=1e-10, rtol=0)


FD_TOL = {0: 1e-12, 1: 1e-9, 2: 1e-7, 3: 5e-6}  # relative, by derivative order (FD truncation/rounding)


@pytest.mark.parametrize("shape", [(3, 2, 2), (3, 2)], ids=["tricubic", "bicubic"])
def test_general_deformation_matches_phi_derivatives(shape):
    """Deformed host = Hermite mesh of (Gaussian bulge + twist)∘R. Every transferred slave element DOF
    (value, first, cross, third; versions and scale factors included) equals the derivative of φ∘X_slave
    along the slave's parametric lines, computed by finite differences through an inverse map."""
    host, moved = make_host(), make_host("gauss")
    slave, el, xi = make_slave(shape, version=len(shape) == 3)
    emb = embed(host, slave, elements=el, xi=xi)
    fd = gauss_fd(shape, len(shape) == 3)
    got = emb.transfer(moved)
    err = order_errors(got.element_dofs(), fd, slave)
    print(f"\n{len(shape)}-D slave vs finite differences of φ (relative, by order): {err}")
    for o, e in err.items():
        assert e < FD_TOL[o], (o, e)
    # matrix and direct paths agree to rounding
    torch.testing.assert_close(emb.transfer(moved, method="direct").params, got.params, atol=1e-10, rtol=0)


def _interior_errors(host, moved, slave, meshes, n=500, seed=3):
    """Max position error (mm) and max relative tangent error of transferred slave meshes at random
    interior slave points, against directly embedded material points: x = φ(X), ∂x/∂η = F ∂X/∂η."""
    g = torch.Generator().manual_seed(seed)
    se = torch.randint(0, slave.n_elements, (n,), generator=g)
    seta = torch.rand(n, slave.dim, generator=g, dtype=DT)
    first = [tuple(int(i == j) for i in range(slave.dim)) for j in range(-1, slave.dim)]
    Xd = slave.evaluate(se, seta, first)
    e = embed(host, Xd[:, 0])
    ph = deformation_derivatives(host, moved, e.elements, e.xi)
    tx, tt = ph.value, torch.einsum("niI,nkI->nki", ph.first, Xd[:, 1:])
    out = []
    for m in meshes:
        d = m.evaluate(se, seta, first)
        out.append(
            (float((d[:, 0] - tx).norm(dim=-1).max()), float(((d[:, 1:] - tt).norm(dim=-1) / tt.norm(dim=-1)).max()))
        )
    return out


def test_full_transfer_beats_first_order_on_a_bulge():
    """The paper's first-order rule (eq. 5-6: first derivatives by F, cross derivatives left as they were)
    against the full rule: nodal derivatives by order on the Gaussian bulge (vs finite differences of φ),
    and positions / tangents inside slave elements on a smooth polynomial bulge."""
    host, moved = make_host(), make_host("gauss")
    slave, el, xi = make_slave((3, 2, 2), version=True)
    emb = embed(host, slave, elements=el, xi=xi)
    fd = gauss_fd((3, 2, 2), True)
    full, first = emb.transfer(moved), emb.transfer_first_order(moved)
    e_full, e_first = order_errors(full.element_dofs(), fd, slave), order_errors(first.element_dofs(), fd, slave)
    print(f"\nnodal relative error by derivative order, full {e_full}\n{'':42}first-order {e_first}")
    assert e_full[0] < 1e-12 and e_full[1] < 1e-9 and e_first[1] < 1e-9  # both exact to first order
    assert e_full[2] < 1e-4 * e_first[2] and e_full[3] < 1e-4 * e_first[3]

    moved = make_host("poly")
    slave, el, xi = make_slave((4, 4, 4))
    emb = embed(host, slave, elements=el, xi=xi)
    (pf, tf), (p1, t1) = _interior_errors(host, moved, slave, [emb.transfer(moved), emb.transfer_first_order(moved)])
    print(f"interior points, 4x4x4 slave: position error full {pf:.2e} mm, first-order {p1:.2e} mm ({p1 / pf:.1f}x); "
          f"tangent relative error full {tf:.2e}, first-order {t1:.2e} ({t1 / tf:.0f}x)")
    assert pf < 0.5 * p1 and tf < 0.1 * t1


def test_refinement_convergence_rates():
    """A smooth φ (polynomial bulge): the transferred slave's error at random interior points against
    directly embedded material points falls like h^4 as the slave is refined (first-order rule: ~h^2)."""
    host, moved = make_host(), make_host("poly")
    g = torch.Generator().manual_seed(4)
    rows = []
    for n in (2, 4, 8):
        slave, el, xi = make_slave((n, n, n))
        emb = embed(host, slave, elements=el, xi=xi)
        se = torch.randint(0, slave.n_elements, (1000,), generator=g)
        seta = torch.rand(1000, 3, generator=g, dtype=DT)
        truth = embed(host, slave.evaluate(se, seta)).transfer(moved)
        row = []
        for m in (emb.transfer(moved), emb.transfer_first_order(moved)):
            e = (m.evaluate(se, seta) - truth).norm(dim=-1)
            row += [float(e.max()), float(e.pow(2).mean().sqrt())]
        rows.append(row)
    r = np.array(rows)  # (levels, [full max, full rms, first max, first rms])
    rates = np.log2(r[:-1] / r[1:])
    print("\nslave n = 2, 4, 8; error at random interior points (mm) and rates log2(e_h / e_h/2):")
    for j, name in enumerate(["full max", "full rms", "first-order max", "first-order rms"]):
        print(f"  {name:16s} {' '.join(f'{v:.2e}' for v in r[:, j])}   rates {' '.join(f'{v:.2f}' for v in rates[:, j])}")
    assert rates[:, 0].min() > 3.0 and rates[:, 1].min() > 3.4  # pre-asymptotic: -> 4 (rms 3.97, max 3.6 at n = 16)
    gain = r[:, 2] / r[:, 0]  # first-order max error / full max error: grows under refinement
    assert gain[0] > 2 and np.all(np.diff(gain) > 0)


def _small_setup():
    host = structured_mesh(ref_map, (1, 1, 1))
    slave = structured_mesh(lambda s: ref_map(0.2 + 0.6 * warp(s)), (1, 1, 1))
    el, xi = material(0.2 + 0.6 * warp(node_grid((1, 1, 1))), (1, 1, 1))
    return host, slave, el, xi


def test_gradcheck_wrt_host_params():
    host, slave, el, xi = _small_setup()
    emb = embed(host, slave, elements=el, xi=xi)
    g = torch.Generator().manual_seed(5)
    u = (host.params + 0.5 * torch.randn(host.params.shape, generator=g, dtype=DT)).requires_grad_(True)
    for method in ("matrix", "direct"):
        assert torch.autograd.gradcheck(lambda p: emb.transfer_params(p, method), (u,), fast_mode=True)
    # second order through the matrix path (a linear map: its Hessian is zero, but double backward works)
    assert torch.autograd.gradgradcheck(lambda p: emb.transfer_params(p) ** 2, (u,), fast_mode=True)
    # a surface: normals by F^-T n (nonlinear in the host parameters)
    pts = slave.params[::8]
    nrm = torch.nn.functional.normalize(torch.randn(8, 3, generator=g, dtype=DT), dim=-1)
    surf = embed(host, (pts, np.zeros((0, 3), np.int64), nrm), elements=el, xi=xi)
    for method in ("matrix", "direct"):
        assert torch.autograd.gradcheck(lambda p: surf.transfer(p, method).normals, (u,), fast_mode=True)


def test_dtype_and_device(dtype, device, tol):
    """The embedding is built in the host's dtype and on its device; the affine exactness holds there."""
    host, slave, el, xi = _small_setup()
    host, slave = host.to(device, dtype), slave.to(device, dtype)
    emb = embed(host, slave, elements=el.to(device), xi=xi.to(device, dtype))
    assert emb.matrix.dtype == dtype and emb.matrix.device.type == device.type
    A, b = A_MAT.to(device, dtype), B_VEC.to(device, dtype)
    moved = affine(host.params, host.param_label, A, b)
    for method in ("matrix", "direct"):
        got = emb.transfer_params(moved, method)
        torch.testing.assert_close(got, affine(slave.params, slave.param_label, A, b), **tol)


def test_batch_equals_loop_and_matrix_equals_direct():
    host = make_host()
    slave, el, xi = make_slave((3, 2, 2), version=True)
    emb = embed(host, slave, elements=el, xi=xi)
    g = torch.Generator().manual_seed(6)
    u = host.params + 0.3 * torch.randn(2, 3, *host.params.shape, generator=g, dtype=DT)
    batch = emb.transfer(host.with_params(u))
    assert batch.params.shape == (2, 3, slave.n_params, 3)
    loop = torch.stack([torch.stack([emb.transfer_params(u[i, j]) for j in range(3)]) for i in range(2)])
    torch.testing.assert_close(batch.params, loop, atol=1e-12, rtol=0)
    torch.testing.assert_close(emb.transfer_params(u, "direct"), batch.params, atol=1e-10, rtol=0)
    first = emb.transfer_first_order(u)
    torch.testing.assert_close(first.params[1, 2], emb.transfer_first_order(u[1, 2]).params, atol=1e-12, rtol=0)


def _general_map_host():
    """The slab host with a two-term DOF map: every local DOF split 0.5/0.5 over the same parameter
    (duplicate columns), and element 0's d/ds1 at local node 7 split over its own parameter and an extra
    version-2 row holding the same value (a general map). Same geometry as the plain host."""
    h = make_host()
    E, L, _ = h.dof_index.shape
    idx = torch.cat([h.dof_index, h.dof_index], -1)
    coef = torch.cat([h.dof_coef, h.dof_coef], -1) * 0.5
    src = int(h.dof_index[0, 7 * 8 + 1, 0])
    idx[0, 7 * 8 + 1, 1] = h.n_params
    params = torch.cat([h.params, h.params[src : src + 1]])
    extra = lambda a, v: np.concatenate([a, [v]])  # noqa: E731
    g = HermiteMesh(
        params, h.basis, idx, coef, h.element_nodes, param_node=extra(h.param_node, h.param_node[src]),
        param_label=extra(h.param_label, 1), param_version=extra(h.param_version, 2),
    )
    return h, g, src


def test_host_with_general_dof_map():
    plain, host, src = _general_map_host()
    slave, el, xi = make_slave((3, 2, 2), version=True)
    e_plain, e_gen = embed(plain, slave, elements=el, xi=xi), embed(host, slave, elements=el, xi=xi)
    # affine: exact; random parameters: matrix == direct; extra row = its source: same as the plain host
    moved = affine(host.params, host.param_label, A_MAT, B_VEC)
    torch.testing.assert_close(e_gen.transfer_params(moved), affine(slave.params, slave.param_label, A_MAT, B_VEC), atol=1e-10, rtol=0)
    u = host.params + torch.randn(host.params.shape, generator=torch.Generator().manual_seed(9), dtype=DT)
    torch.testing.assert_close(e_gen.transfer_params(u), e_gen.transfer_params(u, "direct"), atol=1e-10, rtol=0)
    u[-1] = u[src]
    torch.testing.assert_close(e_gen.transfer_params(u), e_plain.transfer_params(u[:-1]), atol=1e-10, rtol=0)


def test_transferred_mesh_keeps_structure():
    host, moved = make_host(), make_host("gauss")
    slave, el, xi = make_slave((3, 2, 2), version=True)
    out = embed(host, slave, elements=el, xi=xi).transfer(moved)
    assert out.dof_index is slave.dof_index and torch.equal(out.dof_coef, slave.dof_coef)
    assert np.array_equal(out.param_version, slave.param_version) and np.array_equal(out.param_label, slave.param_label)
    assert np.array_equal(out.node_ids, slave.node_ids) and np.array_equal(out.element_ids, slave.element_ids)
    assert sorted(out.groups) == sorted(slave.groups)
    assert int((slave.param_version == 2).sum()) == 4


def test_points_and_surface_normals():
    """Points go to φ; surface normals by F^-T n equal the normals of the transferred bicubic sheet."""
    host, moved = make_host(), make_host("gauss")
    sheet, el, xi = make_slave((3, 2))
    t = embed(host, sheet, elements=el, xi=xi).transfer(moved)
    rows = {k: torch.as_tensor(sheet.param_label == k) for k in (0, 1, 2)}
    nrm = torch.nn.functional.normalize(torch.linalg.cross(sheet.params[rows[1]], sheet.params[rows[2]]), dim=-1)
    faces = np.array([[0, 1, 4], [1, 5, 4]])
    surf = embed(host, (sheet.params[rows[0]], faces, nrm), elements=el, xi=xi)
    for method in ("matrix", "direct"):
        out = surf.transfer(moved, method)
        assert isinstance(out, TriangleSurface) and out.faces is faces
        torch.testing.assert_close(out.vertices, moved.evaluate(el, xi), atol=1e-11, rtol=0)
        expect = torch.nn.functional.normalize(torch.linalg.cross(t.params[rows[1]], t.params[rows[2]]), dim=-1)
        torch.testing.assert_close(out.normals, expect, atol=1e-12, rtol=0)
    pts = embed(host, sheet.params[rows[0]], elements=el, xi=xi).transfer(moved, "direct")
    torch.testing.assert_close(pts, moved.evaluate(el, xi), atol=1e-11, rtol=0)
    assert embed(host, (sheet.params[rows[0]], faces), elements=el, xi=xi).transfer(moved).normals is None


def test_deformation_derivatives_against_autograd():
    """∇φ, ∇²φ, ∇³φ from the closed forms against jacobians of φ = x_def∘X_ref⁻¹ by nested autograd
    through a differentiable Newton inverse map (one point)."""
    host, moved = make_host(), make_host("gauss")
    el, xi = torch.tensor([1]), torch.tensor([[0.3, 0.6, 0.45]], dtype=DT)
    d = deformation_derivatives(host, moved, el, xi)
    X0 = host.evaluate(el, xi)[0]

    def phi(X):
        z = xi[0].detach().clone()
        for _ in range(4):  # Newton from the solution: k steps make derivatives to order 2^k - 1 exact
            D = host.evaluate(el, z[None], [(0, 0, 0), (1, 0, 0), (0, 1, 0), (0, 0, 1)])[0]
            z = z - torch.linalg.solve(D[1:].T, D[0] - X)
        return moved.evaluate(el, z[None])[0]

    F = torch.autograd.functional.jacobian(phi, X0)
    H = torch.autograd.functional.jacobian(lambda X: torch.autograd.functional.jacobian(phi, X, create_graph=True), X0)
    torch.testing.assert_close(d.value[0], phi(X0), atol=1e-12, rtol=0)
    torch.testing.assert_close(d.first[0], F, atol=1e-10, rtol=0)
    torch.testing.assert_close(d.second[0], H, atol=1e-10, rtol=0)
    # third: finite differences of the closed-form Hessian along X
    h = 1e-4
    K = torch.stack(
        [
            (deformation_derivatives(host, moved, *_loc(host, X0 + h * e, el, xi)).second[0]
             - deformation_derivatives(host, moved, *_loc(host, X0 - h * e, el, xi)).second[0]) / (2 * h)
            for e in torch.eye(3, dtype=DT)
        ],
        -1,
    )
    torch.testing.assert_close(d.third[0], K, atol=1e-8, rtol=1e-6)


def _loc(host, X, el, xi):
    return el, inverse_map(host, X[None], el, xi)


# ------------------------------------------------------------------------------------------ errors
def test_error_slave_outside_host():
    host = make_host()
    slave, el, xi = make_slave((2, 1, 1))
    bad = slave.with_params(slave.params.clone())
    bad.params[0] += torch.tensor([0.0, 0.0, 50.0], dtype=DT)
    with pytest.raises(MeshError, match=r"slave node\(s\) \[1\] outside the host"):
        embed(host, bad)
    with pytest.raises(MeshError, match=r"'muscle' node\(s\) \[1\] outside"):
        embed_many(host, {"points": torch.zeros(1, 3, dtype=DT), "muscle": bad})
    with pytest.raises(MeshError, match="outside"):
        embed(host, torch.tensor([[0.0, 0.0, -30.0]], dtype=DT))
    with pytest.raises(MeshError, match="outside"):
        embed(host, slave, elements=el, xi=xi + torch.tensor([0.0, 0.0, 0.9], dtype=DT))
    # a given material point that is not where the slave node is
    with pytest.raises(MeshError, match="not at their material points"):
        embed(host, slave, elements=el, xi=xi.flip(0))


def test_outside_policies_are_exact_for_affine_maps():
    """Points a little outside the host: ``nearest`` carries them as φ(X̂) + F (X − X̂), ``extrapolate`` by
    the element's polynomial extension; both are exact for an affine host map."""
    host = make_host()
    pts = torch.tensor([[0.0, 0.0, -1.0], [10.0, 5.0, 8.0], [41.5, 0.0, 10.0]], dtype=DT)
    moved = host.with_params(affine(host.params, host.param_label, A_MAT, B_VEC))
    for policy in ("nearest", "extrapolate"):
        emb = embed(host, pts, outside=policy)
        assert emb.inside.tolist() == [False, True, False]
        torch.testing.assert_close(emb.transfer(moved), pts @ A_MAT.T + B_VEC, atol=1e-9, rtol=0)
        torch.testing.assert_close(emb.transfer(moved, "direct"), pts @ A_MAT.T + B_VEC, atol=1e-9, rtol=0)


def test_error_degenerate_host_element():
    host = box_mesh((1, 1, 1), size=(10.0, 10.0, 10.0))
    flat = host.params.clone()
    lab, node = host.param_label, host.param_node
    top = node >= 4
    flat[torch.as_tensor(top & (lab == 0))] = flat[torch.as_tensor((node < 4) & (lab == 0))]  # top face onto bottom
    flat[torch.as_tensor(lab == 4)] = 0.0
    flat_host = host.with_params(flat)
    xi = torch.tensor([[0.5, 0.5, 0.5], [0.2, 0.3, 0.9]], dtype=DT)
    pts = flat_host.evaluate(torch.tensor([0, 0]), xi)
    with pytest.raises(MeshError, match="degenerate"):
        embed(flat_host, pts, elements=torch.tensor([0, 0]), xi=xi)


def test_error_bad_deformed_host():
    host = make_host()
    slave, el, xi = make_slave((2, 1, 1))
    emb = embed(host, slave, elements=el, xi=xi)
    with pytest.raises(MeshError, match="different topology"):
        emb.transfer(box_mesh((2, 1, 1)))
    with pytest.raises(MeshError, match="different topology"):
        emb.transfer(structured_mesh(ref_map, (2, 1, 2)))
    with pytest.raises(MeshError, match="shape"):
        emb.transfer(host.params[:-1])
    with pytest.raises(MeshError, match="float32"):
        emb.transfer(host.params.float())
    sheet = structured_mesh(lambda s: ref_map(_lift(s)), (2, 2))
    with pytest.raises(MeshError, match="volume"):
        embed(sheet, torch.zeros(1, 3, dtype=DT))
    with pytest.raises(ValueError, match="method"):
        emb.transfer(host, method="fast")


# ------------------------------------------------------------------------------------------ search
def test_embed_by_search_and_embed_many():
    """embed() finding (e, ξ) itself (facemorph.fit.projection.embed_points) gives the known-coordinate
    result; embed_many embeds several named slaves in one search."""
    host, moved = make_host(), make_host("gauss")
    slave, el, xi = make_slave((3, 2, 2), version=True)
    sheet, el2, xi2 = make_slave((3, 2))
    g = torch.Generator().manual_seed(8)
    pe, px = torch.randint(0, 4, (30,), generator=g), torch.rand(30, 3, generator=g, dtype=DT)
    pts = host.evaluate(pe, px)
    known = {
        "zygomaticus": embed(host, slave, elements=el, xi=xi),
        "sheet": embed(host, sheet, elements=el2, xi=xi2),
        "points": embed(host, pts, elements=pe, xi=px),
    }
    found = embed(host, slave)
    torch.testing.assert_close(found.xi, xi, atol=1e-10, rtol=0)
    many = embed_many(host, {"zygomaticus": slave, "sheet": sheet, "points": pts})
    assert sorted(many) == sorted(known)
    out = many.transfer(moved)
    for name, emb in known.items():
        ref = emb.transfer(moved)
        got = out[name]
        torch.testing.assert_close(got if name == "points" else got.params, ref if name == "points" else ref.params,
                                   atol=1e-8, rtol=0)
    firsts = many.transfer_first_order(moved)
    assert firsts["sheet"].params.shape == sheet.params.shape


def test_full_transfer_vs_first_order_on_the_puffing_cheek_case():
    """The paper's puffing-cheek case: a muscle-like slave inside the cheek of the face patch, the host
    deformed by the exactly volume-preserving cheek bulge. Against the true deformed slave (the composed map's
    exact derivatives), the full transfer is closer than the first-order rule (paper eq. 5–6 only)."""
    from facemorph.mesh.builders import shell_map, structured_mesh
    from facemorph.mesh.synthetic import cheek_map

    shell = shell_map()
    bulge = cheek_map()
    host = structured_mesh(shell, (10, 8, 2))
    host_def = structured_mesh(lambda s: bulge(shell(s)), (10, 8, 2))
    lo = torch.tensor([0.2, 0.25, 0.3], dtype=torch.float64)
    hi = torch.tensor([0.45, 0.5, 0.7], dtype=torch.float64)
    sub = lambda s: lo + s * (hi - lo)  # noqa: E731
    slave = structured_mesh(lambda s: shell(sub(s)), (4, 3, 1), groups=False)
    truth = structured_mesh(lambda s: bulge(shell(sub(s))), (4, 3, 1), groups=False)
    emb = embed(host, slave)
    full, first = emb.transfer(host_def), emb.transfer_first_order(host_def)
    rows = {"value": [0], "first": [1, 2, 4], "second": [3, 5, 6], "third": [7]}
    report = {}
    for name, labels in rows.items():
        sel = torch.as_tensor(np.isin(slave.param_label, labels))
        err = lambda m: float((m.params[sel] - truth.params[sel]).norm(dim=-1).pow(2).mean().sqrt())  # noqa: E731
        ref = float(truth.params[sel].norm(dim=-1).pow(2).mean().sqrt())
        report[name] = (err(full) / ref, err(first) / ref)
    print("cheek case, relative nodal RMS error (full, first-order):", {k: tuple(f"{x:.2e}" for x in v) for k, v in report.items()})
    assert report["value"][0] == pytest.approx(report["value"][1])  # positions: the same rule
    assert report["first"][0] == pytest.approx(report["first"][1])
    assert report["second"][0] < 0.2 * report["second"][1]
    assert report["third"][0] < 0.2 * report["third"][1]
    # and inside the slave elements
    g = torch.Generator().manual_seed(7)
    el = torch.randint(0, slave.n_elements, (500,), generator=g)
    xi = torch.rand(500, 3, dtype=torch.float64, generator=g)
    tx = truth.evaluate(el, xi)
    e_full = float((full.evaluate(el, xi) - tx).norm(dim=-1).pow(2).mean().sqrt())
    e_first = float((first.evaluate(el, xi) - tx).norm(dim=-1).pow(2).mean().sqrt())
    print(f"cheek case, interior RMS position error: full {e_full:.3e} mm, first-order {e_first:.3e} mm")
    assert e_full < e_first
