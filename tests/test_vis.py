"""facemorph.vis: off-screen figures are real pictures, and the surface fields they show are right."""

from __future__ import annotations

import sys

import numpy as np
import pytest
import torch

pv = pytest.importorskip("pyvista")
Image = pytest.importorskip("PIL.Image")

from facemorph import vis  # noqa: E402
from facemorph.fit import FitOptions, fit_surface  # noqa: E402
from facemorph.hostmesh import embed_many  # noqa: E402
from facemorph.mesh.synthetic import make_case, sample_surface  # noqa: E402
from facemorph.runs import shell_face_model  # noqa: E402


def _picture(path, min_bytes: int = 15_000) -> np.ndarray:
    """A PNG that shows something: big enough, not one colour, many colours."""
    assert path.is_file() and path.stat().st_size > min_bytes, path
    img = np.asarray(Image.open(path).convert("RGB"))
    assert img.shape[0] >= 200 and img.shape[1] >= 200
    assert img.reshape(-1, 3).std(0).max() > 10, "uniform image"
    assert len(np.unique(img.reshape(-1, 3), axis=0)) > 200, "too few colours"
    return img


@pytest.fixture(scope="module")
def fitted():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        host, muscles = shell_face_model((6, 4, 1))
        case = make_case("cheek", mesh=host, n_points=1000, seed=1)
        res = fit_surface(host, case.points, FitOptions(max_outer=2), attachments=case.attachments)
        moved = embed_many(host, muscles).transfer(res.mesh)
    finally:
        torch.set_num_threads(n)
    return host, muscles, res, moved, case


def test_surface_error_field_measures_distance_to_the_surface(fitted):
    host = fitted[0]
    g = torch.Generator().manual_seed(0)
    pts, el, xi = sample_surface(host, "skin", 3000, generator=g)
    field = vis.surface_error_field(host, pts, "skin")
    tess = host.tessellate("skin", 3)
    assert np.nanmax(field(tess.elements, tess.xi)) < 1e-6
    # Points 1 mm out along the normal: an error of 1 mm everywhere inside the group.
    from facemorph.fit.projection import project_to_faces

    n = project_to_faces(host, pts, group="skin").normal
    field = vis.surface_error_field(host, pts + n, "skin")
    v = field(tess.elements, tess.xi)
    assert np.isfinite(v).mean() > 0.9
    np.testing.assert_allclose(v[np.isfinite(v)], 1.0, atol=1e-6)


def test_surface_polydata_and_save_surface(fitted, tmp_path):
    host, _, res, _, _ = fitted
    disp = lambda el, xi: res.mesh.evaluate(el, xi) - host.evaluate(el, xi)  # noqa: E731
    path = vis.save_surface(res.mesh, tmp_path / "skin.vtp", "skin", 3, {"displacement": disp})
    poly = pv.read(path)
    assert poly.n_points > 100 and poly.point_data["displacement"].shape == (poly.n_points, 3)
    assert {"element_id", "face", "xi"} <= set(poly.point_data.keys())
    assert np.abs(poly.point_data["displacement"]).max() > 1.0  # the cheek moved
    from facemorph.errors import MeshError

    with pytest.raises(MeshError, match="leading size"):
        vis.surface_polydata(host, "skin", 3, {"bad": np.zeros(3)})


def test_skin_error_figure(fitted, tmp_path):
    host, _, res, _, case = fitted
    img = _picture(vis.skin_error_figure({"initial": host, "customized": res.mesh}, case.points, tmp_path / "s.png",
                                         window_size=(600, 450)))
    assert img.shape[:2] == (450, 960)
    left, right = img[:, :480], img[:, 480:]
    assert np.abs(left.astype(int) - right.astype(int)).mean() > 5  # two different error maps


def test_muscle_figures(fitted, tmp_path):
    host, muscles, res, moved, case = fitted
    values = {n: (lambda r, m: lambda el, xi: (m.evaluate(el, xi) - r.evaluate(el, xi)).norm(dim=-1))(muscles[n], moved[n])
              for n in muscles}
    img = _picture(vis.muscle_figure(res.mesh, muscles, moved, values, tmp_path / "m.png", window_size=(960, 450)))
    left, right = img[:, :480], img[:, 480:]
    assert np.abs(left.astype(int) - right.astype(int)).mean() > 3  # front and side views differ
    with pytest.raises(ValueError, match="views"):
        vis.muscle_figure(res.mesh, muscles, moved, values, tmp_path / "v.png", views=["top"])
    _picture(vis.muscle_figure(res.mesh, muscles, moved, values, tmp_path / "z.png", focus="zygomaticus",
                               window_size=(640, 480)))
    with pytest.raises(Exception, match="no muscle"):
        vis.muscle_figure(res.mesh, muscles, moved, values, tmp_path / "x.png", focus="masseter")


def test_convergence_figure_with_and_without_matplotlib(fitted, tmp_path, monkeypatch):
    history = [dict(h, round=i + 1, rms_initial=fitted[2].metrics["rms_initial"]) for i, h in enumerate(fitted[2].history)]
    _picture(vis.convergence_figure(history, tmp_path / "c.png"))
    for name in [m for m in sys.modules if m == "matplotlib" or m.startswith("matplotlib.")]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # import matplotlib -> ImportError
    _picture(vis.convergence_figure(history, tmp_path / "c2.png"), min_bytes=5_000)
    with pytest.raises(ValueError):
        vis.convergence_figure([], tmp_path / "c3.png")
