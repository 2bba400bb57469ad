"""Closest-point projection onto face groups and embedding of points in a host (facemorph.fit.projection).

References are independent of the module under test: a dense brute-force search over a fine face grid
(``HermiteMesh.face_points`` / ``evaluate``, scipy KD-tree) polished per candidate by a naive projected
Gauss–Newton written here with ``HermiteMesh.evaluate``; the box has a closed-form distance.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from facemorph.errors import MeshError, OutsideHostError
from facemorph.fit.projection import embed_points, hermite_coefficients, project_to_faces
from facemorph.mesh import face_xi
from facemorph.mesh.builders import box_mesh, shell_map, shell_mesh, structured_mesh

F64 = torch.float64


# ------------------------------------------------------------------------------------------- references
def _free_derivs(face: int, dim: int) -> list[tuple[int, ...]]:
    if dim == 2:
        return [(1, 0), (0, 1)]
    d = (face - 1) // 2
    free = [j for j in range(3) if j != d]
    out = []
    for j in free:
        m = [0, 0, 0]
        m[j] = 1
        out.append(tuple(m))
    return out


def _to_xi(mesh, face: int, uv):
    return uv if mesh.dim == 2 else face_xi(face, uv)


def _polish(mesh, faces, rows, uv, pts, iters=60):
    """Naive projected Gauss–Newton on each (point, face) pair via ``mesh.evaluate``: distances ``(n,)``."""
    d = torch.empty(len(rows), dtype=F64)
    for f in np.unique(faces[rows, 1]):
        sel = torch.as_tensor(np.nonzero(faces[rows, 1] == f)[0])
        el = torch.as_tensor(faces[rows[sel.numpy()], 0])
        w, p = uv[sel].clone(), pts[sel]
        ders = [(0,) * mesh.dim] + _free_derivs(int(f), mesh.dim)
        act = torch.arange(len(sel))
        for _ in range(iters):
            D = mesh.evaluate(el[act], _to_xi(mesh, int(f), w[act]), ders)
            r, J = D[:, 0] - p[act], D[:, 1:].transpose(1, 2)  # (n, 3), (n, 3, 2)
            g = (J * r[:, :, None]).sum(1)
            wa = w[act]
            fix = ((wa <= 0) & (g > 0)) | ((wa >= 1) & (g < 0))
            fx = fix.to(F64)  # fixed coordinates: identity rows and columns, zero gradient
            H = (J.transpose(1, 2) @ J) * ((1 - fx)[:, :, None] * (1 - fx)[:, None, :]) + torch.diag_embed(fx)
            g = torch.where(fix, torch.zeros_like(g), g)
            new = (wa - torch.linalg.solve(H, g[..., None])[..., 0]).clamp(0, 1)
            w[act] = new
            act = act[(new - wa).abs().amax(-1) > 1e-15]
            if len(act) == 0:
                break
        d[sel] = (mesh.evaluate(el, _to_xi(mesh, int(f), w)) - p).norm(dim=-1)
    return d


def brute_force_distance(mesh, faces, pts, n=60, k=256):
    """Closest distance to the faces: a dense ``n × n`` grid per face rules faces out, the rest are polished.

    A face can hold the closest point only if one of its grid vertices lies within ``d₀ + h`` of the point
    (``d₀``: the nearest vertex overall, ``h``: the longest cell diagonal, a bound on the distance from any
    surface point to its cell's corners); every such face is polished from its nearest vertex. Asserts that
    the ``k`` nearest vertices reach that far, so no face is missed.
    """
    from scipy.spatial import cKDTree

    t = torch.linspace(0, 1, n + 1, dtype=F64)
    gv, gu = torch.meshgrid(t, t, indexing="ij")
    grid = torch.stack([gu.reshape(-1), gv.reshape(-1)], -1)
    R = len(grid)
    el, xi = mesh.face_points(faces, grid)
    X = mesh.evaluate(el, xi).reshape(len(faces), n + 1, n + 1, 3)
    diag = torch.maximum((X[:, 1:, 1:] - X[:, :-1, :-1]).norm(dim=-1), (X[:, 1:, :-1] - X[:, :-1, 1:]).norm(dim=-1))
    h = float(diag.max())
    dd, ii = cKDTree(X.reshape(-1, 3).numpy()).query(pts.numpy(), k=min(k, len(faces) * R))
    assert (dd[:, -1] > dd[:, 0] + h).all() or dd.shape[1] == len(faces) * R
    rows = ii // R
    rows = np.where(dd <= dd[:, :1] + h, rows, -1)
    order = np.argsort(rows * dd.shape[1] + np.arange(dd.shape[1]), axis=1, kind="stable")
    srt = np.take_along_axis(rows, order, 1)
    lead = np.ones_like(srt, dtype=bool)
    lead[:, 1:] = srt[:, 1:] != srt[:, :-1]
    pi, kj = np.nonzero(lead & (srt >= 0))
    col = order[pi, kj]
    d = _polish(mesh, faces, srt[pi, kj], grid[torch.as_tensor(ii[pi, col] % R)], pts[torch.as_tensor(pi)])
    out = np.full(len(pts), np.inf)
    np.minimum.at(out, pi, d.numpy())
    return torch.as_tensor(out)


def box_distance(pts, lo, hi):
    """Exact distance from points to the surface of the box [lo, hi]."""
    out = (torch.maximum(lo - pts, pts - hi)).clamp_min(0).norm(dim=-1)
    inside = ((pts > lo) & (pts < hi)).all(-1)
    ins = torch.minimum(pts - lo, hi - pts).amin(-1)
    return torch.where(inside, ins, out)


# ------------------------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module", autouse=True)
def _one_thread():
    """Many small batched ops: on shared cores one intra-op thread is much faster than a contended pool."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def shell():
    return shell_mesh()


@pytest.fixture(scope="module")
def shell_points():
    """10⁴ points within ±5 mm of the skin, 5 % of the patch width beyond its sides; grid coordinates s."""
    g = torch.Generator().manual_seed(7)
    s = torch.rand(10_000, 3, generator=g, dtype=F64) * 1.1 - 0.05
    s[:, 2] = 1 + (torch.rand(10_000, generator=g, dtype=F64) - 0.5) * (10.0 / 15.0)
    return shell_map()(s), s


@pytest.fixture(scope="module")
def shell_projection(shell, shell_points):
    return project_to_faces(shell, shell_points[0], "skin")


# ------------------------------------------------------------------------------------------- coefficients
@pytest.mark.parametrize("basis", ["hermite", "linear"])
def test_coefficients_reproduce_evaluate(basis):
    m = shell_mesh((3, 2, 2), basis=basis)
    C = hermite_coefficients(m)
    assert C.shape == (m.n_elements, 4, 4, 4, 3)
    g = torch.Generator().manual_seed(1)
    el = torch.randint(0, m.n_elements, (50,), generator=g)
    xi = torch.rand(50, 3, generator=g, dtype=F64)
    from facemorph.mesh.hermite import hermite_1d

    B = [hermite_1d(xi[:, d]).reshape(50, 4) for d in range(3)]
    x = torch.einsum("nabcx,na,nb,nc->nx", C[el], *B)
    torch.testing.assert_close(x, m.evaluate(el, xi), rtol=0, atol=1e-12)


def test_coefficients_gradcheck():
    m = box_mesh((1, 1, 1))
    u = m.params.clone().requires_grad_()
    assert torch.autograd.gradcheck(lambda v: hermite_coefficients(m, v)[..., :2, :, 1:3, :], (u,))


# ------------------------------------------------------------------------------------------- shell
def test_shell_matches_brute_force(shell, shell_points, shell_projection):
    pts, _ = shell_points
    pr = shell_projection
    ref = brute_force_distance(shell, shell.faces_of("skin"), pts)
    err = (pr.distance - ref).abs()
    assert (err <= 1e-6).double().mean() >= 0.999, f"max error {err.max():.3g}, worst {(err > 1e-6).sum()}"
    # Never meaningfully worse than the brute force, anywhere.
    assert float((pr.distance - ref).max()) <= 1e-6


def test_shell_result_is_consistent(shell, shell_points, shell_projection):
    pts, s = shell_points
    pr = shell_projection
    n = len(pts)
    assert pr.elements.shape == (n,) and pr.elements.dtype == torch.long
    assert pr.xi.shape == (n, 3) and pr.uv.shape == (n, 2) and pr.normal.shape == (n, 3)
    assert bool((pr.faces == 6).all()) and bool((pr.xi[:, 2] == 1).all())
    torch.testing.assert_close(pr.xi[:, :2], pr.uv)
    torch.testing.assert_close(shell.evaluate(pr.elements, pr.xi), pr.points_on_surface, rtol=0, atol=1e-10)
    torch.testing.assert_close((pts - pr.points_on_surface).norm(dim=-1), pr.distance, rtol=0, atol=1e-12)
    torch.testing.assert_close(pr.normal.norm(dim=-1), torch.ones(n, dtype=F64))
    # Outward: the skin of the spherical patch faces away from its centre.
    radial = pr.points_on_surface / pr.points_on_surface.norm(dim=-1, keepdim=True)
    assert float((pr.normal * radial).sum(-1).min()) > 0.999
    # Interior closest points: the offset is along the normal (first-order optimality).
    interior = ~pr.on_boundary
    off = torch.linalg.cross(pts - pr.points_on_surface, pr.normal, dim=-1).norm(dim=-1)
    assert float(off[interior].max()) < 1e-8


def test_shell_beyond_the_edge_is_on_boundary(shell_points, shell_projection):
    _, s = shell_points
    pr = shell_projection
    beyond = ((s[:, :2] < -0.01) | (s[:, :2] > 1.01)).any(-1)
    within = ((s[:, :2] > 0.01) & (s[:, :2] < 0.99)).all(-1)
    assert int(beyond.sum()) > 500 and int(within.sum()) > 5000
    assert bool(pr.on_boundary[beyond].all())
    assert not bool(pr.on_boundary[within].any())


def test_surface_mesh_equals_skin(shell, shell_points, shell_projection):
    """A 2-D mesh of the same map (face 0 = element) gives the same closest points as the skin faces."""
    phi = shell_map()
    surf = structured_mesh(lambda t: phi(torch.cat([t, torch.ones_like(t[..., :1])], -1)), (8, 6))
    pts = shell_points[0][:2000]
    pr2 = project_to_faces(surf, pts)
    pr3 = shell_projection
    assert bool((pr2.faces == 0).all()) and pr2.xi.shape == (2000, 2)
    torch.testing.assert_close(pr2.distance, pr3.distance[:2000], rtol=0, atol=1e-9)
    torch.testing.assert_close(pr2.points_on_surface, pr3.points_on_surface[:2000], rtol=0, atol=1e-8)
    torch.testing.assert_close(pr2.normal, pr3.normal[:2000], rtol=0, atol=1e-8)
    assert bool((pr2.on_boundary == pr3.on_boundary[:2000]).all())


def test_start_from_an_earlier_projection_gives_the_same_result(shell, shell_points, shell_projection):
    """Seeding each point's first Newton solve with its projection onto the mesh before it moved (ICP's
    next round) changes nothing but the work: the same faces, distances and ξ as a fresh projection."""
    pts = shell_points[0][:3000]
    g = torch.Generator().manual_seed(5)
    moved = shell.with_params(shell.params + 0.02 * torch.randn(shell.params.shape, generator=g, dtype=F64))
    cold = project_to_faces(moved, pts, "skin")
    warm = project_to_faces(moved, pts, "skin", start=_take(shell_projection, 3000))
    torch.testing.assert_close(warm.distance, cold.distance, rtol=0, atol=1e-10)
    torch.testing.assert_close(warm.points_on_surface, cold.points_on_surface, rtol=0, atol=1e-9)
    assert bool((warm.on_boundary == cold.on_boundary).all())
    with pytest.raises(MeshError, match="start has"):
        project_to_faces(moved, pts[:10], "skin", start=_take(shell_projection, 3000))


def _take(pr, n):
    return type(pr)(*(t[:n] for t in pr))


def test_brute_force_seed_agrees(shell, shell_points, shell_projection):
    pts = shell_points[0][:1000]
    pr = project_to_faces(shell, pts, "skin", seed="brute")
    torch.testing.assert_close(pr.distance, shell_projection.distance[:1000], rtol=0, atol=1e-9)


def test_float32(shell_points, shell_projection):
    m = shell_mesh(dtype=torch.float32)
    pts = shell_points[0][:500]
    pr = project_to_faces(m, pts.float(), "skin")
    assert pr.distance.dtype == torch.float32
    torch.testing.assert_close(pr.distance.double(), shell_projection.distance[:500], rtol=0, atol=2e-3)


# ------------------------------------------------------------------------------------------- box
def test_box_external_faces_exact_and_outward():
    lo = torch.tensor([1.0, -2.0, 0.5], dtype=F64)
    size = torch.tensor([2.0, 3.0, 4.0], dtype=F64)
    m = box_mesh((2, 2, 2), size=size.tolist(), origin=lo.tolist())
    g = torch.Generator().manual_seed(3)
    pts = lo - 1 + torch.rand(4000, 3, generator=g, dtype=F64) * (size + 2)
    pr = project_to_faces(m, pts)  # external faces
    hi = lo + size
    torch.testing.assert_close(pr.distance, box_distance(pts, lo, hi), rtol=0, atol=1e-12)
    ref = brute_force_distance(m, m.external_faces(), pts[:1000], n=20, k=512)
    torch.testing.assert_close(pr.distance[:1000], ref, rtol=0, atol=1e-9)
    # The normal of face f is the outward axis normal of its side, and the closest point lies on that side.
    axis = torch.tensor([[-1, 0, 0], [1, 0, 0], [0, -1, 0], [0, 1, 0], [0, 0, -1], [0, 0, 1]], dtype=F64)
    torch.testing.assert_close(pr.normal, axis[pr.faces - 1], rtol=0, atol=1e-12)
    d = (pr.faces - 1) // 2
    side = torch.where((pr.faces - 1) % 2 == 0, lo[d], hi[d])
    torch.testing.assert_close(pr.points_on_surface.gather(1, d[:, None])[:, 0], side, rtol=0, atol=1e-12)
    # A closed surface has no boundary.
    assert not bool(pr.on_boundary.any())


def test_box_face_group_boundary(dtype, tol):
    """Group xi3_1 (top of the box): points off to the side land on its rim and are flagged."""
    m = box_mesh((2, 2, 1), dtype=dtype)
    pts = torch.tensor(
        [[0.5, 0.5, 1.3], [0.2, 0.7, 0.9], [1.4, 0.5, 1.2], [0.5, -0.3, 0.8], [-0.2, 1.2, 1.0]], dtype=dtype
    )
    pr = project_to_faces(m, pts, "xi3_1")
    assert pr.on_boundary.tolist() == [False, False, True, True, True]
    ref = torch.tensor([0.3, 0.1, (0.4**2 + 0.2**2) ** 0.5, (0.3**2 + 0.2**2) ** 0.5, 0.08**0.5], dtype=dtype)
    torch.testing.assert_close(pr.distance, ref, **tol)
    torch.testing.assert_close(pr.normal, torch.tensor([[0, 0, 1.0]], dtype=dtype).expand(5, 3), **tol)
    assert pr.distance.dtype == dtype and bool((pr.faces == 6).all())
    # Beyond an edge the tangent is that edge's (x = 1: along y; y = 0: along x); none inside or at a corner.
    expect = torch.tensor([[0, 0, 0], [0, 0, 0], [0, 1, 0], [1, 0, 0], [0, 0, 0.0]], dtype=dtype)
    torch.testing.assert_close(pr.edge_tangent.abs(), expect, **tol)


def test_edge_walk_reaches_other_faces():
    """Seeds on one face whose minimum lies on another (coarse seeds) still end at the true minimum."""
    m = box_mesh((3, 3, 3))
    g = torch.Generator().manual_seed(5)
    pts = torch.rand(3000, 3, generator=g, dtype=F64) * 1.4 - 0.2
    pts = pts[((pts < 0) | (pts > 1)).any(-1)]  # outside: edge walks on a convex surface reach the minimum
    pr = project_to_faces(m, pts, resolution=1, n_seeds=1, max_seeds=1)  # one seed at a face corner
    ref = box_distance(pts, torch.zeros(3, dtype=F64), torch.ones(3, dtype=F64))
    torch.testing.assert_close(pr.distance, ref, rtol=0, atol=1e-12)


# ------------------------------------------------------------------------------------------- batch, errors
def _perturbed_shells(n=3):
    m = shell_mesh((4, 3, 1))
    g = torch.Generator().manual_seed(11)
    params = m.params + 0.5 * torch.randn(n, *m.params.shape, generator=g, dtype=F64)
    return m.with_params(params)


def test_batch_equals_loop():
    mb = _perturbed_shells()
    g = torch.Generator().manual_seed(2)
    s = torch.rand(3, 300, 3, generator=g, dtype=F64)
    s[..., 2] = 1 + (s[..., 2] - 0.5) * 0.5
    pts = shell_map()(s)
    pr = project_to_faces(mb, pts, "skin")
    assert pr.distance.shape == (3, 300) and pr.xi.shape == (3, 300, 3)
    shared = project_to_faces(mb, pts[0], "skin")  # (N, 3) points broadcast over the mesh batch
    assert shared.distance.shape == (3, 300)
    for b in range(3):
        mi = mb.with_params(mb.params[b])
        for got, pb in ((pr, pts[b]), (shared, pts[0])):
            one = project_to_faces(mi, pb, "skin")
            for name in one._fields:
                a, c = getattr(got, name)[b], getattr(one, name)
                if a.dtype.is_floating_point:
                    torch.testing.assert_close(a, c, rtol=0, atol=1e-10)
                else:
                    assert torch.equal(a, c), name


def test_projection_errors(shell):
    with pytest.raises(MeshError, match="no group"):
        project_to_faces(shell, torch.zeros(3, 3, dtype=F64), "cheek")
    with pytest.raises(MeshError, match=r"\(\.\.\., N, 3\)"):
        project_to_faces(shell, torch.zeros(3, 2, dtype=F64), "skin")
    with pytest.raises(MeshError, match="broadcast"):
        project_to_faces(_perturbed_shells(3), torch.zeros(2, 4, 3, dtype=F64), "skin")
    with pytest.raises(ValueError, match="seed"):
        project_to_faces(shell, torch.zeros(3, 3, dtype=F64), "skin", seed="octree")
    empty = project_to_faces(shell, torch.zeros(0, 3, dtype=F64), "skin")
    assert empty.distance.shape == (0,)
    # Fixed-point results: no graph even when the parameters require gradients.
    live = shell.with_params(shell.params.clone().requires_grad_())
    pr = project_to_faces(live, torch.ones(4, 3, dtype=F64) * 90, "skin")
    assert not pr.distance.requires_grad and not pr.points_on_surface.requires_grad


# ------------------------------------------------------------------------------------------- embedding
@pytest.fixture(scope="module")
def host():
    return shell_mesh((4, 3, 2))


def test_embed_recovers_known_coordinates(host):
    g = torch.Generator().manual_seed(4)
    n = 4000
    el = torch.randint(0, host.n_elements, (n,), generator=g)
    xi = 1e-3 + (1 - 2e-3) * torch.rand(n, 3, generator=g, dtype=F64)
    X = host.evaluate(el, xi)
    emb = embed_points(host, X)
    assert bool(emb.inside.all())
    assert torch.equal(emb.elements, el)
    torch.testing.assert_close(emb.xi, xi, rtol=0, atol=1e-10)
    assert float(emb.residual.max()) < 1e-10


def test_embed_shared_faces_take_lowest_element(host):
    # Points on the xi1 = 0 face of elements that have a neighbour at lower xi1 (element index − 1), and
    # points at nodes shared by up to 8 elements.
    ec = np.stack(np.meshgrid(np.arange(2), np.arange(3), np.arange(4), indexing="ij"), -1).reshape(-1, 3)[:, ::-1]
    e = torch.as_tensor(np.nonzero(ec[:, 0] > 0)[0])
    g = torch.Generator().manual_seed(6)
    xi = torch.rand(len(e), 3, generator=g, dtype=F64)
    xi[:, 0] = 0
    emb = embed_points(host, host.evaluate(e, xi))
    assert torch.equal(emb.elements, e - 1)
    torch.testing.assert_close(emb.xi[:, 0], torch.ones(len(e), dtype=F64), rtol=0, atol=1e-10)
    torch.testing.assert_close(emb.xi[:, 1:], xi[:, 1:], rtol=0, atol=1e-10)
    corner = host.evaluate(torch.tensor([23]), torch.zeros(1, 3, dtype=F64))
    emb = embed_points(host, corner)  # grid node (3, 2, 1): elements 6, 7, 10, 11, 18, 19, 22, 23 share it
    assert int(emb.elements) == 6
    torch.testing.assert_close(emb.xi, torch.ones(1, 3, dtype=F64), rtol=0, atol=1e-10)


def _mixed_points(host, n_in=100, n_out=30):
    g = torch.Generator().manual_seed(8)
    s = torch.rand(n_in + n_out, 3, generator=g, dtype=F64) * 0.9 + 0.05
    s[n_in:, 2] = 1 + 2.0 / 15.0  # 2 mm outside the skin
    perm = torch.randperm(n_in + n_out, generator=g)
    return shell_map()(s[perm]), torch.nonzero(perm >= n_in).reshape(-1)


def test_embed_outside_raises_with_indices(host):
    pts, out = _mixed_points(host)
    with pytest.raises(OutsideHostError) as info:
        embed_points(host, pts)
    assert np.array_equal(np.sort(info.value.indices), out.numpy())
    msg = str(info.value)
    assert msg.startswith("30 point(s)") and "and 10 more" in msg and str(out[:20].tolist()) in msg


def test_embed_nearest_policy(host):
    pts, out = _mixed_points(host)
    emb = embed_points(host, pts, outside="nearest")
    mask = torch.zeros(len(pts), dtype=torch.bool)
    mask[out] = True
    assert torch.equal(~emb.inside, mask)
    pr = project_to_faces(host, pts[out])
    torch.testing.assert_close(emb.residual[out], pr.distance, rtol=0, atol=1e-10)
    torch.testing.assert_close(emb.residual[out], torch.full((len(out),), 2.0, dtype=F64), rtol=0, atol=0.05)
    assert bool(((emb.xi >= 0) & (emb.xi <= 1)).all())
    torch.testing.assert_close(host.evaluate(emb.elements[out], emb.xi[out]), pr.points_on_surface, rtol=0, atol=1e-9)


def test_embed_extrapolate_policy(host):
    pts, out = _mixed_points(host)
    emb = embed_points(host, pts, outside="extrapolate")
    assert not bool(emb.inside[out].any()) and bool(emb.inside.sum() == len(pts) - len(out))
    assert bool((emb.xi[out, 2] > 1).all())
    assert float(emb.residual[out].max()) < 1e-9
    torch.testing.assert_close(host.evaluate(emb.elements, emb.xi), pts, rtol=0, atol=1e-9)


def test_embed_batch_equals_loop_and_errors():
    mb = _perturbed_shells(2)
    g = torch.Generator().manual_seed(9)
    el = torch.randint(0, mb.n_elements, (2, 200), generator=g)
    xi = 0.01 + 0.98 * torch.rand(2, 200, 3, generator=g, dtype=F64)
    X = mb.evaluate(el, xi)
    emb = embed_points(mb, X)
    assert emb.xi.shape == (2, 200, 3)
    assert torch.equal(emb.elements, el)
    torch.testing.assert_close(emb.xi, xi, rtol=0, atol=1e-10)
    for b in range(2):
        one = embed_points(mb.with_params(mb.params[b]), X[b])
        assert torch.equal(one.elements, emb.elements[b])
        torch.testing.assert_close(one.xi, emb.xi[b], rtol=0, atol=1e-12)
    with pytest.raises(MeshError, match="volume"):
        embed_points(structured_mesh(lambda t: torch.cat([t, t[..., :1] * 0], -1), (2, 2)), X[0])
    with pytest.raises(ValueError, match="outside"):
        embed_points(mb, X, outside="ignore")
    Xo = X.clone()
    Xo[1, 5] += 1000.0
    with pytest.raises(OutsideHostError) as info:
        embed_points(mb, Xo)
    assert info.value.indices.tolist() == [[1, 5]]
