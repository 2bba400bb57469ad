"""HermiteMesh as a PyTorch citizen: .to in every form torch.Tensor.to takes, float/double/cpu/cuda, detach and
clone, torch.save / torch.load under weights_only=True, dtype kept by the fit, and torch.compile(fullgraph=True)
of evaluate, dx_dxi, volume and the objective's terms equal to eager."""

from __future__ import annotations

import io

import pytest
import torch

from facemorph.errors import FacemorphError
from facemorph.mesh.builders import shell_mesh


@pytest.fixture(scope="module")
def mesh():
    return shell_mesh((3, 2, 1))


def test_to_in_every_form(mesh):
    for args, kw, dt in [((torch.float32,), {}, torch.float32), (("cpu", torch.float64), {}, torch.float64),
                         ((), {"dtype": torch.float32}, torch.float32), ((), {"device": "cpu"}, torch.float64),
                         ((torch.zeros(1, dtype=torch.float32),), {}, torch.float32)]:
        m = mesh.to(*args, **kw)
        assert m.dtype == dt and m.dof_coef.dtype == dt and m.device.type == "cpu", (args, kw)
    assert mesh.float().dtype == torch.float32 and mesh.float().double().dtype == torch.float64
    assert mesh.cpu().device.type == "cpu"
    with pytest.raises(FacemorphError, match="floating point"):
        mesh.to(torch.int64)


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the error where CUDA is absent")
def test_cuda_where_there_is_none_is_a_clear_error(mesh):
    for call in (lambda: mesh.cuda(), lambda: mesh.to("cuda"), lambda: mesh.to("cuda:0", torch.float32)):
        with pytest.raises(FacemorphError, match="CUDA is not available"):
            call()


def test_detach_clone_and_save_load_under_weights_only(mesh):
    p = mesh.params.clone().requires_grad_(True)
    m = mesh.with_params(p * 2)
    assert m.detach().params.requires_grad is False and m.params.requires_grad
    c = mesh.clone()
    c.params += 1.0
    c.groups["skin"].faces[0, 0] = -7
    assert float((mesh.params - c.params).abs().max()) == pytest.approx(1.0) and mesh.groups["skin"].faces[0, 0] != -7
    buf = io.BytesIO()
    torch.save({"mesh": mesh, "note": "x"}, buf)
    buf.seek(0)
    back = torch.load(buf, weights_only=True)["mesh"]
    assert torch.equal(back.params, mesh.params) and back.same_topology(mesh)
    assert sorted(back.groups) == sorted(mesh.groups) and back.basis == mesh.basis
    for k, g in mesh.groups.items():
        assert (back.groups[k].faces == g.faces).all() and (back.groups[k].nodes == g.nodes).all()


def test_the_fit_keeps_the_input_dtype(mesh):
    from facemorph.fit import fit_surface
    from facemorph.mesh.synthetic import make_case

    case = make_case("sag", mesh, n_points=600, seed=3, n_attachments=8)
    m32 = mesh.float()
    att = (case.attachments[0], case.attachments[1].float(), case.attachments[2].float())
    r32 = fit_surface(m32, case.points.float(), attachments=att)
    r64 = fit_surface(mesh, case.points, attachments=case.attachments)
    assert r32.mesh.dtype == torch.float32 and r64.mesh.dtype == torch.float64
    assert r32.metrics["rms_final"] == pytest.approx(r64.metrics["rms_final"], rel=2e-3)


def test_compile_fullgraph_equals_eager(mesh):
    from facemorph.fit.objective import reference_jacobians, smoothing_term, volume_terms

    el = torch.tensor([0, 2, 5])
    xi = torch.rand(3, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    u = mesh.params + 0.1 * torch.randn(mesh.params.shape, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    J0, w, V0 = reference_jacobians(mesh)
    sm = smoothing_term(mesh, mesh.faces_of("skin"))
    mesh.volume()  # the Gauss basis is built once, outside the compiled region
    fns = {
        "evaluate": lambda p: mesh.evaluate(el, xi, params=p),
        "dx_dxi": lambda p: mesh.dx_dxi(el, xi, params=p),
        "volume": lambda p: mesh.volume(params=p),
        "objective": lambda p: sm(mesh, p) + sum(volume_terms(mesh, p, J0, w, V0)),
    }
    for name, fn in fns.items():
        compiled = torch.compile(fn, fullgraph=True, backend="aot_eager")
        torch.testing.assert_close(compiled(u), fn(u), rtol=1e-12, atol=1e-12, msg=name)
