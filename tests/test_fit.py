"""The ICP × L-BFGS fit on the synthetic validation cases (exactly volume-preserving known deformations)."""


import numpy as np
import pytest
import torch

from facemorph import MeshError
from facemorph.fit import FitError, FitOptions, FitResult, fit_surface, free_rows
from facemorph.mesh.builders import shell_mesh
from facemorph.mesh.synthetic import make_case


def _material_rms(case):
    truth = case.material_truth()

    def f(mesh):
        return float(((mesh.evaluate(*case.material) - truth) ** 2).sum(-1).mean().sqrt())

    return f


@pytest.fixture(scope="module")
def sag():
    return make_case("sag", n_points=4000, seed=1)


@pytest.fixture(scope="module")
def cheek():
    return make_case("cheek", n_points=4000, seed=2)


def _fit(case, **kw):
    opts = FitOptions(**kw)
    return fit_surface(case.mesh, case.points, opts, attachments=case.attachments, truth=_material_rms(case))


@pytest.fixture(scope="module")
def sag_fit(sag):
    return _fit(sag)


@pytest.fixture(scope="module")
def cheek_fit(cheek):
    return _fit(cheek)


def test_sag_case_meets_paper_targets(sag, sag_fit):
    m = sag_fit.metrics
    print("sag", {k: round(v, 5) if isinstance(v, float) else v for k, v in m.items()})
    assert m["rms_initial"] > 5 * sag.noise
    assert abs(m["rms_final"] - sag.noise) <= 0.1 * sag.noise
    # Bounds a few times what the fit achieves (0.0016 %, 0.29 mm), so that a regression fails them: a volume
    # term 100x weaker gives 0.042 %.
    assert m["abs_volume_change_percent"] <= 0.01
    assert m["material_rms_final"] <= 0.45  # mm, from 2.16
    assert m["min_jacobian"] > 0


def test_cheek_case_meets_paper_targets(cheek, cheek_fit):
    m = cheek_fit.metrics
    print("cheek", {k: round(v, 5) if isinstance(v, float) else v for k, v in m.items()})
    assert m["rms_initial"] > 10 * cheek.noise
    assert abs(m["rms_final"] - cheek.noise) <= 0.1 * cheek.noise
    # achieved: 0.0038 %, 0.83 mm (from 3.01); a volume term 100x weaker gives 0.149 %
    assert m["abs_volume_change_percent"] <= 0.02
    assert m["material_rms_final"] <= 1.1  # mm


def test_volume_term_matters():
    """k = 0 against the default k on the cheek case, on a one-layer mesh (all nodes on the skin or the deep
    surface: on the two-layer mesh, with k = 0 nothing carries the middle nodes along and the inner layer
    folds, which the fit reports as inverted elements), with dense attachments."""
    case = make_case("cheek", mesh=shell_mesh((10, 8, 1)), n_points=3000, n_attachments=600, seed=4)
    # A little Sobolev smoothing over the volume in both runs: with k = 0 nothing else holds the corners of
    # the deep surface, which no skin data reach.
    with_k = _fit(case, max_outer=4, volume_smoothing=1e-5)
    without = _fit(case, volume_local=0.0, volume_global=0.0, max_outer=4, volume_smoothing=1e-5)
    a, b = with_k.metrics["abs_volume_change_percent"], without.metrics["abs_volume_change_percent"]
    print(f"cheek volume change: {a:.4f} % with k = 100, {b:.4f} % with k = 0 ({b / max(a, 1e-12):.0f}x)")
    assert a <= 0.05 and b > 10 * a


def test_history_and_result_shape(sag_fit, sag):
    h = sag_fit.history
    assert len(h) == sag_fit.metrics["iterations"] >= 1
    assert sag_fit.converged and sag_fit.metrics["stop_reason"] in ("decrease", "rms_change", "rms_predicted", "noise")
    for key in ("data", "smoothing", "volume_local", "attachment", "rms", "max", "volume_change_percent", "min_jacobian", "time_s"):
        assert key in h[0]
    assert h[-1]["rms"] < h[0]["rms"] or len(h) == 1
    # same topology, ids and groups as the input
    assert sag_fit.mesh.same_topology(sag.mesh)
    assert sorted(sag_fit.mesh.groups) == sorted(sag.mesh.groups)


def test_deterministic_and_fixed_parameters(sag):
    opts = dict(max_outer=2, max_inner=20, fixed=("deep",))
    a = _fit(sag, **opts)
    b = _fit(sag, **opts)
    assert torch.equal(a.mesh.params, b.mesh.params)
    held = np.setdiff1d(np.arange(sag.mesh.n_params), free_rows(sag.mesh, ("deep",)))
    assert len(held) > 0
    assert torch.equal(a.mesh.params[held], sag.mesh.params[held])
    # d/ds3 at deep nodes stays free: only in-surface labels are held
    deep_nodes = sag.mesh.groups["deep"].nodes
    labels_held = set(sag.mesh.param_label[held].tolist())
    assert labels_held == {0, 1, 2, 3} and set(np.unique(sag.mesh.param_node[held])) <= set(deep_nodes.tolist())


def test_callback_receives_every_iteration(sag):
    seen = []
    fit_surface(sag.mesh, sag.points, FitOptions(max_outer=2, max_inner=10), callback=seen.append)
    assert [r["iteration"] for r in seen] == list(range(1, len(seen) + 1)) and seen


def test_bad_input_is_reported(sag):
    pts = sag.points.clone()
    pts[7, 0] = float("nan")
    with pytest.raises(MeshError, match="not finite"):
        fit_surface(sag.mesh, pts)
    with pytest.raises(MeshError, match="no group"):
        fit_surface(sag.mesh, sag.points, FitOptions(group="nose"))
    with pytest.raises(MeshError, match="centre lies"):
        fit_surface(sag.mesh, sag.points + 1e4)
    with pytest.raises(MeshError, match="extent"):
        fit_surface(sag.mesh, sag.points * 100)
    with pytest.raises(MeshError, match="usable"):
        fit_surface(sag.mesh, sag.points + 2.0, FitOptions(cutoff=1e-6))
    with pytest.raises(ValueError, match="volume_local"):
        FitOptions(volume_local=-1.0)


def test_inverted_elements_raise_fit_error():
    """Attachments that drag the deep surface through the skin fold elements: reported, not returned."""
    m = shell_mesh((4, 3, 1))
    case = make_case("sag", mesh=m, n_points=500, seed=3)
    ae, axi, at = case.attachments
    # pull deep points 40 mm outward, far beyond the 15 mm thick skin
    outward = at + 40.0 * at / at.norm(dim=-1, keepdim=True)
    with pytest.raises(FitError, match="inverted") as info:
        fit_surface(m, case.points, FitOptions(volume_local=0.0, attachment_weight=1e4, max_outer=3), attachments=(ae, axi, outward))
    assert info.value.elements


def test_rounds_from_initial_parameters_equal_one_multi_round_fit():
    """Two rounds in one call equal one round, then one more started from its parameters (``initial=``):
    what makes a resumed run end where an uninterrupted one does. Within one call the second round's
    projection is seeded by the first's (``start=``), in the resumed call from the tessellation; both are
    exact, so the rounds agree to rounding once the inner solves converge (here: full preconditioner)."""
    from facemorph.mesh.builders import shell_mesh

    case = make_case("sag", shell_mesh((4, 3, 1)), n_points=1500, seed=3, n_attachments=15)
    opts = dict(max_outer=2, max_inner=100, tol=0.0, decrease_tol=0.0)  # two rounds, whatever they gain
    both = _fit(case, **opts)
    first = _fit(case, **{**opts, "max_outer": 1})
    second = fit_surface(case.mesh, case.points, FitOptions(**{**opts, "max_outer": 1}), attachments=case.attachments,
                         initial=first.mesh.params)
    assert max(h["evaluations"] for h in both.history + second.history) < 100  # converged, not capped
    torch.testing.assert_close(second.mesh.params, both.mesh.params, rtol=0, atol=1e-8)
    assert second.metrics["rms_initial"] == both.metrics["rms_initial"]
    assert second.metrics["rms_start"] == pytest.approx(first.metrics["rms_final"])
    assert second.metrics["volume_change_percent"] == pytest.approx(both.metrics["volume_change_percent"], abs=1e-9)


# ------------------------------------------------------------------------------------- batched fitting
@pytest.fixture(scope="module")
def small_subjects():
    from facemorph.mesh.builders import shell_mesh

    mesh = shell_mesh((4, 3, 1))
    cases = [make_case("sag", mesh, n_points=800 + 150 * i, seed=10 + i, n_attachments=10 + 5 * i) for i in range(2)]
    cases.append(make_case("cheek", mesh, n_points=900, seed=12, n_attachments=12))
    return mesh, cases


def _positions(mesh):
    """The mesh at a grid of material points of every element (what a fit's result is judged by: the
    parameters of weakly determined derivative modes may differ where the positions do not)."""
    xi = mesh.sample_grid(4, include_boundary=True)
    el = torch.arange(mesh.n_elements).repeat_interleave(len(xi))
    return mesh.evaluate(el, xi.repeat(mesh.n_elements, 1))


@pytest.mark.parametrize("data,sliding", [("surface", 1.0), ("point", 1.0), ("point", 0.3)])
def test_batched_fit_equals_one_fit_per_subject(small_subjects, data, sliding):
    """Subjects of different sizes fitted as one batched problem get each subject's own fit (with the
    point-to-surface, the point-to-point and the sliding data term). The preconditioner is factored in
    float32, so rounding differences of the batched kernels move the L-BFGS path within the inner tolerance:
    the fitted meshes agree to 1e-4 mm (measured: up to 5e-5, the point terms' rounds stopping a little
    short of their minimum)."""
    from facemorph.fit import fit_surfaces

    mesh, cases = small_subjects
    opts = FitOptions(max_outer=3, max_inner=40, data=data, sliding=sliding)
    batched = fit_surfaces(mesh, [c.points for c in cases], opts, attachments=[c.attachments for c in cases],
                           truth=[_material_rms(c) for c in cases])
    for c, rb in zip(cases, batched):
        ra = fit_surface(mesh, c.points, opts, attachments=c.attachments, truth=_material_rms(c))
        assert isinstance(rb, FitResult)
        assert float((_positions(rb.mesh) - _positions(ra.mesh)).norm(dim=-1).max()) <= 1e-4
        assert rb.metrics["iterations"] == ra.metrics["iterations"]
        for k in ("rms_initial", "rms_final", "volume_change_percent", "material_rms_final"):
            assert rb.metrics[k] == pytest.approx(ra.metrics[k], rel=1e-5, abs=1e-5), k
        assert rb.metrics["points"] == len(c.points) and rb.metrics["batch_size"] == 3


def test_a_batch_subject_without_normals_keeps_its_points(small_subjects):
    """Normals for one subject and none for another: the batch pads the missing ones with zeros, which must
    read as no normals (every point kept), not as normals failing the angle test (every point dropped)."""
    from facemorph.fit import fit_surfaces

    mesh, cases = small_subjects
    opts = FitOptions(max_outer=1)
    from facemorph.fit.projection import project_to_faces

    normals0 = project_to_faces(mesh, cases[0].points, "skin").normal  # the reference's: every point passes
    batched = fit_surfaces(mesh, [cases[0].points, cases[1].points], opts, normals=[normals0, None])
    alone = fit_surface(mesh, cases[1].points, opts)
    assert batched[1].metrics["points_used"] == alone.metrics["points_used"] == len(cases[1].points)
    assert batched[0].metrics["points_used"] == len(cases[0].points)


def test_batched_fit_isolates_a_failing_subject(small_subjects):
    """A subject whose attachments fold elements fails with its own FitError; the others finish as alone."""
    from facemorph.fit import fit_surfaces

    mesh, cases = small_subjects
    # solved tightly (the defaults stop each round at 1e-4 of F, and the fit once another round is predicted
    # to change the RMS by < 0.5 %): the comparison below is of two solves
    opts = FitOptions(volume_local=0.0, attachment_weight=1e4, max_outer=3, max_inner=40, inner_tol=3e-6,
                      decrease_tol=1e-5, tol=1e-4)
    ae, axi, at = cases[1].attachments
    outward = (ae, axi, at + 40.0 * at / at.norm(dim=-1, keepdim=True))  # deep points dragged through the skin
    out = fit_surfaces(mesh, [cases[0].points, cases[1].points], opts, attachments=[cases[0].attachments, outward])
    assert isinstance(out[1], FitError) and "subject 1" in str(out[1]) and "inverted" in str(out[1])
    assert out[1].elements
    alone = fit_surface(mesh, cases[0].points, opts, attachments=cases[0].attachments)
    assert isinstance(out[0], FitResult)
    # Without the volume term (volume_local=0, needed to fold elements) the interior is left to the weak
    # smoothing alone and rounding differences of the batched kernels move it (0.8 mm); the skin agrees.
    skin = make_case("sag", mesh, n_points=500, seed=0).points
    from facemorph.fit.projection import project_to_faces

    d0, d1 = (project_to_faces(r.mesh, skin, "skin").distance for r in (out[0], alone))
    assert float((d0 - d1).pow(2).mean().sqrt()) <= 3e-3  # measured 6e-4 mm RMS, 1.1e-2 max
    assert float((d0 - d1).abs().max()) <= 3e-2
    assert out[0].metrics["rms_final"] == pytest.approx(alone.metrics["rms_final"], rel=1e-4)


def test_batched_lbfgs_line_searches_are_per_subject():
    """Two quadratics of very different scale: each converges as it does alone (one shared step would not)."""
    from facemorph.fit.lbfgs import lbfgs

    g = torch.Generator().manual_seed(0)
    n = 12
    A = [torch.diag(torch.linspace(1, 3, n, dtype=torch.float64)), 1e4 * torch.diag(torch.linspace(1, 30, n, dtype=torch.float64))]
    bvec = torch.randn(2, n, dtype=torch.float64, generator=g)

    def fun(x, which=(0, 1)):
        f = torch.stack([0.5 * x[i] @ A[k] @ x[i] - bvec[k] @ x[i] + 1.0 for i, k in enumerate(which)])
        gr = torch.stack([A[k] @ x[i] - bvec[k] for i, k in enumerate(which)])
        return f, gr

    x, info = lbfgs(fun, torch.zeros(2, n, dtype=torch.float64), max_iter=200, tol=1e-20)
    for k in (0, 1):
        xs, inf1 = lbfgs(lambda z: fun(z, (k,)), torch.zeros(1, n, dtype=torch.float64), max_iter=200, tol=1e-20)
        assert torch.allclose(x[k], xs[0], atol=1e-12, rtol=1e-10)
        assert int(info.iterations[k]) == int(inf1.iterations[0])
        assert torch.allclose(x[k], torch.linalg.solve(A[k], bvec[k]), atol=1e-8, rtol=1e-8)


def test_lbfgs_first_step_one_is_the_newton_step_of_a_preconditioned_quadratic():
    """With an identity Hessian (what the fit's preconditioning aims at) ``first_step=1`` lands on the
    minimum with one evaluation after the start; torch's rule min(1, 1/‖g‖₁) starts far shorter."""
    from facemorph.fit.lbfgs import lbfgs

    b = torch.linspace(-3, 5, 40, dtype=torch.float64)[None]

    def fun(x):
        return 0.5 * (x * x).sum(-1) - (b * x).sum(-1), x - b

    x, info = lbfgs(fun, torch.zeros_like(b), max_iter=50, tol=1e-14, first_step=1.0)
    assert info.evaluations == 2 and bool(info.converged[0])
    torch.testing.assert_close(x, b)
    _, slow = lbfgs(fun, torch.zeros_like(b), max_iter=50, tol=1e-14)
    assert slow.evaluations > info.evaluations


def test_lbfgs_refuses_a_jump_into_a_fold_but_not_a_crossing_at_its_edge():
    """A trial beyond the feasibility boundary (m ≤ 0) is refused from a sound point (m > 0.05) and allowed
    from near the boundary, so the search neither jumps into a fold nor stalls in front of one."""
    from facemorph.fit.lbfgs import lbfgs

    def fun(x):
        return ((x - 3) ** 2).sum(-1), 2 * (x - 3), 1 - x[:, 0] / 2  # m ≤ 0 beyond x = 2

    x0 = torch.zeros(1, 1, dtype=torch.float64)
    one, _ = lbfgs(fun, x0, max_iter=1)
    assert 0 < float(one) < 2  # the unit step (to x = 6) was refused
    many, info = lbfgs(fun, x0, max_iter=50, tol=1e-20)
    assert float(many) == pytest.approx(3.0, abs=1e-8) and int(info.iterations[0]) > 1


def test_forms_over_live_local_dofs_equal_the_full_ones(monkeypatch):
    """A mesh without cross derivatives (as scaffoldmaker writes) has half of its tricubic local DOFs mapped
    with coefficient 0; the fit builds its forms over the live ones only, with the same result."""
    from facemorph.mesh import HermiteMesh, hermite
    from facemorph.mesh.builders import shell_mesh

    m = shell_mesh((4, 3, 1))
    cross = torch.tensor([sum(k) >= 2 for k in hermite.label_multi_indices(m.basis)] * 8)
    coef = m.dof_coef.clone()
    coef[:, cross] = 0
    plain = HermiteMesh(m.params, m.basis, m.dof_index, coef, m.element_nodes, m.node_ids, m.param_node,
                        m.param_label, m.param_version, m.element_ids, m.groups)
    assert m.live_dofs() is None and plain.live_dofs().tolist() == torch.nonzero(~cross).reshape(-1).tolist()
    case = make_case("cheek", plain, n_points=1200, seed=4, n_attachments=10)
    for data, sliding in (("surface", 1.0), ("point", 1.0), ("point", 0.3)):
        opts = FitOptions(max_outer=2, tol=0.0, data=data, sliding=sliding)
        live = fit_surface(case.mesh, case.points, opts, attachments=case.attachments)
        with monkeypatch.context() as mp:
            mp.setattr(HermiteMesh, "live_dofs", lambda self: None)
            full = fit_surface(case.mesh, case.points, opts, attachments=case.attachments)
        # The float32 preconditioner rounds the two block layouts differently: equal to the inner tolerance
        # (parameters measured to 9e-5 in mm per unit ξ; the fitted meshes to 3e-5 mm).
        torch.testing.assert_close(live.mesh.params, full.mesh.params, rtol=0, atol=3e-4)
        assert float((_positions(live.mesh) - _positions(full.mesh)).norm(dim=-1).max()) <= 1e-4  # measured 3e-5
        assert live.metrics["rms_final"] == pytest.approx(full.metrics["rms_final"], rel=1e-6)
