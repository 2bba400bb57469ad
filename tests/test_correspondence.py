"""Correspondence: landmarks in the fit (robust, weighted as the data near them, along the skin), ABI's EX
data-point files (written by Zinc, read and fitted; ours read by Zinc), fit-surface with markers, and
landmark sets that cannot fix a registration."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from facemorph import MeshError
from facemorph.cli import main
from facemorph.errors import FileFormatError
from facemorph.fit import FitOptions, Landmarks, fit_surface
from facemorph.io.exformat import read_datapoints, write_datapoints, write_ex
from facemorph.mesh import Marker
from facemorph.mesh.builders import shell_mesh
from facemorph.mesh.synthetic import make_case, sample_surface


@pytest.fixture(scope="module")
def cheek():
    mesh = shell_mesh((6, 4, 1))
    case = make_case("cheek", mesh, n_points=2500, seed=8, n_attachments=20)
    g = torch.Generator().manual_seed(4)
    _, el, xi = sample_surface(mesh, "skin", 9, None, generator=g)
    with torch.no_grad():
        targets = case.phi(mesh.evaluate(el, xi))
    return mesh, case, Landmarks(el, xi, targets, tuple(f"lm{i}" for i in range(9)))


def _material(case):
    truth = case.material_truth()
    return lambda m: float(((m.evaluate(*case.material) - truth) ** 2).sum(-1).mean().sqrt())


def test_landmarks_pull_the_anatomy_into_place_and_are_reported(cheek):
    mesh, case, lm = cheek
    plain = fit_surface(mesh, case.points, attachments=case.attachments, truth=_material(case))
    with_lm = fit_surface(mesh, case.points, attachments=case.attachments, landmarks=lm, truth=_material(case))
    rep = with_lm.metrics["landmarks"]
    assert rep["names"] == list(lm.names) and set(rep["per_landmark"]) == set(lm.names)
    assert rep["rms_after"] < 0.2 * rep["rms_before"] and rep["rms_after"] < 0.3
    assert with_lm.metrics["material_rms_final"] < plain.metrics["material_rms_final"]
    assert with_lm.metrics["rms_final"] == pytest.approx(plain.metrics["rms_final"], rel=0.02)
    assert with_lm.converged and not rep["down_weighted"]


def test_a_wrong_landmark_is_turned_down_and_the_others_still_land(cheek):
    """One landmark moved 15 mm along the skin: the robust loss gives it next to no weight; the others end
    where they would without it."""
    mesh, case, lm = cheek
    t = lm.targets.clone()
    el, xi = lm.elements[:1], lm.xi[:1]
    tangent = mesh.dx_dxi(el, xi)[0, :, 0]
    t[0] = t[0] + 15.0 * tangent / tangent.norm()
    bad = Landmarks(lm.elements, lm.xi, t, lm.names)
    r = fit_surface(mesh, case.points, attachments=case.attachments, landmarks=bad)
    rep = r.metrics["landmarks"]
    assert rep["down_weighted"] == ["lm0"]
    others = [rep["per_landmark"][n]["after"] for n in lm.names[1:]]
    assert float(np.sqrt(np.mean(np.square(others)))) < 0.5
    assert rep["per_landmark"]["lm0"]["after"] > 10.0  # it was not followed


def test_landmarks_validate_their_input():
    with pytest.raises(MeshError, match="targets"):
        Landmarks(torch.tensor([0, 1]), torch.zeros(2, 3), torch.zeros(3, 3))
    with pytest.raises(MeshError, match="finite"):
        Landmarks(torch.tensor([0]), torch.zeros(1, 3), torch.tensor([[float("nan"), 0.0, 0.0]]))
    with pytest.raises(ValueError, match="landmark_loss"):
        FitOptions(landmark_loss="magic")


# ----------------------------------------------------------------------------------------------- EX data files
def _zinc_data_file(path, points, markers, group="skin"):
    """A data file as Zinc (and scaffoldfitter's users) write it: datapoints with data_coordinates, the markers
    as data points with marker_name in a 'marker' group, the surface points in a group named as the model's."""
    from cmlibs.zinc.context import Context
    from cmlibs.zinc.field import Field

    ctx = Context("data")
    region = ctx.getDefaultRegion()
    fm = region.getFieldmodule()
    fm.beginChange()
    coords = fm.createFieldFiniteElement(3)
    coords.setName("data_coordinates")
    coords.setTypeCoordinate(True)
    coords.setManaged(True)
    name = fm.createFieldStoredString()
    name.setName("marker_name")
    name.setManaged(True)
    dps = fm.findNodesetByFieldDomainType(Field.DOMAIN_TYPE_DATAPOINTS)
    nt = dps.createNodetemplate()
    nt.defineField(coords)
    mt = dps.createNodetemplate()
    mt.defineField(coords)
    mt.defineField(name)
    cache = fm.createFieldcache()
    groups = {}
    for gname in (group, "marker"):
        g = fm.createFieldGroup()
        g.setName(gname)
        g.setManaged(True)
        groups[gname] = g.createNodesetGroup(dps)
    for i, p in enumerate(np.asarray(points).tolist()):
        node = dps.createNode(i + 1, nt)
        cache.setNode(node)
        coords.assignReal(cache, p)
        groups[group].addNode(node)
    for j, (k, p) in enumerate(markers.items()):
        node = dps.createNode(len(points) + 1 + j, mt)
        cache.setNode(node)
        coords.assignReal(cache, list(map(float, p)))
        name.assignString(cache, k)
        groups["marker"].addNode(node)
    fm.endChange()
    assert region.writeFile(str(path)) == 1


@pytest.fixture(scope="module")
def ex_files(cheek, tmp_path_factory):
    pytest.importorskip("cmlibs.zinc")
    mesh, case, lm = cheek
    d = tmp_path_factory.mktemp("exdata")
    model = mesh.with_params(mesh.params.clone())
    model.markers = [Marker(n, int(e), x.numpy()) for n, e, x in zip(lm.names, lm.elements, lm.xi)]
    write_ex(model, d / "model.exf")
    _zinc_data_file(d / "data.exf", case.points.numpy(), {n: t.numpy() for n, t in zip(lm.names, lm.targets)})
    _zinc_data_file(d / "plain.exf", case.points.numpy(), {})
    return d


def test_a_zinc_data_file_reads_with_its_markers(ex_files, cheek):
    _, case, lm = cheek
    d = read_datapoints(ex_files / "data.exf")
    np.testing.assert_allclose(d.points, case.points.numpy(), rtol=0, atol=1e-12)
    assert list(d.markers) == list(lm.names) and d.field == "data_coordinates" and list(d.groups) == ["skin"]
    np.testing.assert_allclose(np.stack(list(d.markers.values())), lm.targets.numpy(), atol=1e-12)
    plain = read_datapoints(ex_files / "plain.exf")
    assert plain.markers == {} and len(plain.points) == len(case.points)


def test_our_data_file_reads_in_zinc_and_back(tmp_path):
    pytest.importorskip("cmlibs.zinc")
    from cmlibs.zinc.context import Context
    from cmlibs.zinc.field import Field

    P = np.random.default_rng(0).uniform(-50, 50, (30, 3))
    write_datapoints(tmp_path / "d.exf", P, {"nose tip": [1.0, 2.0, 3.0]}, {"skin": np.arange(30)})
    back = read_datapoints(tmp_path / "d.exf")
    np.testing.assert_array_equal(back.points, P)
    assert list(back.markers) == ["nose tip"] and list(back.groups) == ["skin"]
    ctx = Context("t")  # the region lives as long as its context
    region = ctx.getDefaultRegion()
    assert region.readFile(str(tmp_path / "d.exf")) == 1
    fm = region.getFieldmodule()
    dps = fm.findNodesetByFieldDomainType(Field.DOMAIN_TYPE_DATAPOINTS)
    assert dps.getSize() == 31
    assert fm.findFieldByName("marker").castGroup().getNodesetGroup(dps).getSize() == 1


def test_malformed_data_files_name_the_file(tmp_path):
    bad = tmp_path / "nocoords.exf"
    bad.write_text("EX Version: 3\nRegion: /\n!#nodeset datapoints\nDefine node template: n\nShape. Dimension=0\n"
                   "#Fields=1\n1) marker_name, field, string, #Components=1\n 1. #Values=1 (value)\nNode template: n\n"
                   "Node: 1\n \"a\"\n")
    with pytest.raises(FileFormatError, match="nocoords.exf.*coordinate field"):
        read_datapoints(bad)
    write_datapoints(tmp_path / "ok.exf", np.zeros((2, 3)), {"a": [0, 0, 0]})
    text = (tmp_path / "ok.exf").read_text().replace('"a"', '"b"', 0)
    # two markers of one name
    lines = text.splitlines()
    i = lines.index("Node: 3")
    dup = lines[: i + 3] + ["Node: 4", " 1.0 1.0 1.0", ' "a"'] + lines[i + 3:]
    (tmp_path / "dup.exf").write_text("\n".join(dup) + "\n")
    with pytest.raises(FileFormatError, match="dup.exf.*two markers named 'a'"):
        read_datapoints(tmp_path / "dup.exf")
    (tmp_path / "none.exf").write_text("EX Version: 3\nRegion: /\n")
    with pytest.raises(FileFormatError, match="no data points"):
        read_datapoints(tmp_path / "none.exf")


def test_fit_surface_takes_the_model_and_data_files_markers(ex_files, capsys):
    d = ex_files
    assert main(["fit-surface", str(d / "model.exf"), str(d / "data.exf"), "-o", str(d / "fit.exf"), "--json", "-q"]) == 0
    m = json.loads(capsys.readouterr().out)
    assert m["landmarks"]["rms_after"] < 0.3 and len(m["landmarks"]["names"]) == 9
    # without markers the data file works as plain points
    assert main(["fit-surface", str(d / "model.exf"), str(d / "plain.exf"), "-o", str(d / "fit2.exf"), "--json", "-q"]) == 0
    m2 = json.loads(capsys.readouterr().out)
    assert "landmarks" not in m2 and m2["rms_final"] < 0.3
    # markers whose names match none of the model's: an error naming the file, nothing written
    _zinc_data_file(d / "alien.exf", read_datapoints(d / "plain.exf").points, {"zz": [0, 0, 0]})
    assert main(["fit-surface", str(d / "model.exf"), str(d / "alien.exf"), "-o", str(d / "fit3.exf")]) == 2
    err = capsys.readouterr().err
    assert "alien.exf" in err and "match" in err and not (d / "fit3.exf").exists()


# ----------------------------------------------------------------------------------------------- registration
def test_landmarks_that_cannot_fix_a_similarity_are_refused_or_refined_by_icp():
    """Four landmarks nearly on a line (eye corners) do not fix the rotation about that line: without a
    surface to refine on, a clear refusal; with one, ICP refines the landmark fit."""
    from facemorph.io.landmarks import LandmarkError
    from facemorph.scan.registration import RegistrationOptions, register

    eye = {"exo_l": [45.0, 0, 0], "endo_l": [15.0, 0.5, 1.0], "endo_r": [-15.0, 0.4, 1.1], "exo_r": [-45.0, 0.2, 0.0]}
    model = {k: np.asarray(v) for k, v in eye.items()}
    scan = {k: np.asarray(v) + [1.0, 2.0, 3.0] for k, v in eye.items()}
    with pytest.raises(LandmarkError, match="nearly on a line"):
        register(None, scan, model, options=RegistrationOptions(scale=False))
    mesh = shell_mesh((6, 4, 1))
    case = make_case("sag", mesh, n_points=3000, seed=2)
    pts = case.points.numpy()
    # (these made-up eye corners are not on the sagged shell's points: the surface test is off here)
    T = register(pts, scan, model, model=mesh, options=RegistrationOptions(scale=False, icp=False, surface_group="skin",
                                                                          surface_tolerance=None))
    assert T.stages["icp_forced"] and T.icp_fitness is not None
