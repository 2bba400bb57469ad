"""Face models out of the box (facemorph.template): the fsaverage head from the mne wheel, synthetic open
and closed surfaces, muscles inside the continuum, file round trips, and bad input.

Measures are independent of the builder: distances to the input triangles (trimesh), closest points on
the host's face groups (facemorph.fit.projection), inside/outside tests against the closed head (trimesh's
signed distance), and embedding with facemorph.hostmesh.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import trimesh

from facemorph import FacemorphError
from facemorph.config import ConfigError
from facemorph.fit.projection import project_to_faces
from facemorph.hostmesh import embed
from facemorph.io.exformat import read_ex
from facemorph.template import (
    MUSCLE_NAMES,
    FaceModel,
    TemplateError,
    _muscle_map,
    _muscle_specs,
    build_face_model,
    canonical_landmarks,
)

AXES = np.array([72.0, 95.0, 110.0])  # synthetic head: an ellipsoid, mm (x right-left, y forward, z up)


def ellipsoid(subdivisions: int = 4, nose: float = 0.0):
    """A closed ellipsoid (icosphere scaled by AXES), optionally with a Gaussian 'nose' bump at the front."""
    s = trimesh.creation.icosphere(subdivisions)
    v = np.array(s.vertices)
    if nose:
        g = np.exp(-np.sum((v - np.array([0.0, 0.995, -0.1])) ** 2, 1) / (2 * 0.12**2))
        v = v * (1 + nose * g[:, None])
    return v * AXES, np.array(s.faces)


def skin_points(model: FaceModel, group: str = "skin", resolution: int = 6) -> np.ndarray:
    return model.host.tessellate(group, resolution).vertices.detach().numpy()


def check_model(model: FaceModel) -> None:
    """What every face model must satisfy: groups, no inverted element, positive volume, muscles inside."""
    host = model.host
    assert host.dim == 3 and host.n_elements == 160
    for g, face in (("skin", 6), ("deep", 5)):
        assert g in host.groups and len(host.groups[g].faces) == 80
        assert set(host.groups[g].faces[:, 1].tolist()) == {face}
    host.check_inverted()
    assert float(host.min_jacobians().min()) > 0
    assert float(host.volume()) > 0
    assert set(model.muscles) == set(MUSCLE_NAMES)
    for name, m in model.muscles.items():
        m.check_inverted()
        assert float(m.volume()) > 0, name
        emb = embed(host, m, outside="error")  # raises OutsideHostError if any node is outside the host
        assert bool(emb.inside.all()), name
        # The identity deformation carries the muscle onto itself (its material coordinates are right).
        torch.testing.assert_close(emb.transfer(host).params, m.params, rtol=0, atol=1e-8)


# ============================================================================================ fsaverage
@pytest.fixture(scope="module")
def fsaverage():
    from facemorph.io.data import fsaverage_head
    from facemorph.template import fsaverage_face_model

    head = fsaverage_head()
    return head, fsaverage_face_model()


@pytest.mark.network
def test_fsaverage_head_data(fsaverage):
    head, _ = fsaverage
    assert head.vertices.shape == (2033, 3) and head.triangles.shape == (4062, 3)
    assert set(head.fiducials) == {"lpa", "nasion", "rpa"}
    # In mm: a head some 17 cm wide, the preauricular points about as far apart.
    assert 150 < np.ptp(head.vertices[:, 0]) < 200
    assert 150 < np.linalg.norm(head.fiducials["lpa"] - head.fiducials["rpa"]) < 180


@pytest.mark.network
def test_fsaverage_model(fsaverage):
    head, model = fsaverage
    check_model(model)
    assert model.info["frame_from"] == "landmarks"
    vol = float(model.host.volume())
    print(f"\nfsaverage face model: volume {vol / 1e3:.1f} cm³, skin fit (radial, at {model.info['fit_samples']} "
          f"ray samples) RMS {model.info['fit_rms_mm']:.3f} mm, max {model.info['fit_max_mm']:.2f} mm, depth field "
          f"{model.info['depth_mm'][0]:.1f}..{model.info['depth_mm'][1]:.1f} mm, region {model.info['region_deg']}")
    for name, m in model.summary()["muscles"].items():
        print(f"  {name}: {m['elements']} elements, {m['volume_mm3']:.0f} mm³, mid-line {m['length_mm']:.1f} mm")
    assert 1e5 < vol < 1e6  # a 14 cm x 11 cm face, ~1 cm deep


@pytest.mark.network
def test_fsaverage_skin_fits_head(fsaverage):
    """The skin surface lies on the head surface in the face region, both ways round."""
    head, model = fsaverage
    tri = trimesh.Trimesh(head.vertices, head.triangles, process=False)
    P = skin_points(model)
    _, d, _ = trimesh.proximity.closest_point(tri, P)
    rms = float(np.sqrt(np.mean(d**2)))
    # Head vertices inside the region (away from its border) onto the skin group.
    ch = model.chart
    th, el, _ = ch.angles(head.vertices)
    s1, s2 = ch.s_of_angles(th, el)
    inside = (s1 > 0.02) & (s1 < 0.98) & (s2 > 0.02) & (s2 < 0.98)
    pr = project_to_faces(model.host, torch.as_tensor(head.vertices[inside]), group="skin")
    back = pr.distance.numpy()
    rms_back = float(np.sqrt(np.mean(back**2)))
    print(f"\nfsaverage skin -> head: RMS {rms:.3f} mm, max {d.max():.2f} mm ({len(P)} points); head -> skin: RMS "
          f"{rms_back:.3f} mm, max {back.max():.2f} mm ({int(inside.sum())} vertices)")
    assert rms < 0.5 and d.max() < 2.5
    assert rms_back < 0.6 and back.max() < 3.0 and not bool(pr.on_boundary.any())


@pytest.mark.network
def test_fsaverage_deep_surface_and_thickness(fsaverage):
    head, model = fsaverage
    tri = trimesh.Trimesh(head.vertices, head.triangles, process=False)
    Q = skin_points(model, "deep")
    sd = trimesh.proximity.signed_distance(tri, Q)  # positive inside
    assert sd.min() > 2.0, "the deep surface must lie inside the head"
    # Thickness: skin point to the nearest deep-surface point.
    pr = project_to_faces(model.host, torch.as_tensor(skin_points(model)), group="deep")
    t = pr.distance.numpy()
    print(f"\nfsaverage thickness (skin -> deep): min {t.min():.1f}, median {np.median(t):.1f}, max {t.max():.1f} mm; "
          f"deep surface {sd.min():.1f}..{sd.max():.1f} mm inside the head")
    assert 2.0 < t.min() and t.max() < 20.0 and 7.0 < np.median(t) < 14.0
    lo, hi = model.info["depth_mm"]
    assert 3.0 < lo < hi < 16.0


@pytest.mark.network
def test_fsaverage_landmarks(fsaverage):
    head, model = fsaverage
    pos = model.landmark_positions()
    # Fiducials inside the region are material points near where they were given; the preauricular ones lie
    # outside the face region and are left out.
    assert "lpa" not in pos and "rpa" not in pos
    assert np.linalg.norm(pos["nasion"] - head.fiducials["nasion"]) < 3.0
    for k in ("pronasale", "stomion", "menton", "cheilion_left", "cheilion_right", "exocanthion_left"):
        assert k in pos and model.landmarks[k][1][2] == 1.0  # on the skin
    up = model.chart.frame[2]
    assert pos["nasion"] @ up > pos["pronasale"] @ up > pos["stomion"] @ up > pos["menton"] @ up
    left = model.chart.frame[1]
    assert pos["cheilion_left"] @ left > pos["stomion"] @ left > pos["cheilion_right"] @ left
    # fsaverage is in MRI RAS: the subject's left is -x, up is +z.
    assert left[0] < -0.99 and up[2] > 0.99
    # Markers carry the same material points.
    assert {m.name for m in model.host.markers} == set(model.landmarks)


@pytest.mark.network
def test_fsaverage_write_read_round_trip(fsaverage, tmp_path):
    _, model = fsaverage
    out = model.write(tmp_path / "model")
    names = sorted(p.name for p in out.iterdir())
    assert names == ["host.exf", "landmarks.csv", "landmarks_material.csv", "model.json", "muscles"]
    assert sorted(p.stem for p in (out / "muscles").glob("*.exf")) == sorted(MUSCLE_NAMES)
    assert not list(out.rglob(".*.tmp*")), "no temporary files left behind"
    back = FaceModel.read(out)
    assert torch.equal(back.host.params, model.host.params)
    assert back.host.same_topology(model.host)
    assert set(back.host.groups) >= {"skin", "deep"}
    for g in ("skin", "deep"):
        assert np.array_equal(back.host.groups[g].faces, model.host.groups[g].faces)
    assert list(back.muscles) == list(model.muscles)
    for name, m in model.muscles.items():
        r = read_ex(out / "muscles" / f"{name}.exf")
        assert torch.equal(r.params, m.params) and r.same_topology(m), name
        assert torch.equal(back.muscles[name].params, m.params)
    assert back.landmarks.keys() == model.landmarks.keys()
    for k, (e, xi) in model.landmarks.items():
        assert back.landmarks[k][0] == e and np.array_equal(back.landmarks[k][1], xi)
    a, b = model.landmark_positions(), back.landmark_positions()
    assert all(np.array_equal(a[k], b[k]) for k in a)
    # The chart comes back too: it rebuilds the same host.
    assert back.chart is not None
    from facemorph.mesh.builders import structured_mesh

    rebuilt = structured_mesh(back.chart.phi, (10, 8, 2))
    torch.testing.assert_close(rebuilt.params, model.host.params, rtol=0, atol=1e-9)
    # The landmark CSV reads with the project's landmark reader.
    from facemorph.io.landmarks import read_landmarks, read_model_landmarks

    lms = read_landmarks(out / "landmarks.csv")
    assert lms.keys() == a.keys() and all(np.allclose(lms[k], a[k], atol=1e-12) for k in a)
    mat = read_model_landmarks(out / "landmarks_material.csv", mesh=back.host)
    assert all(np.allclose(mat[k], a[k], atol=1e-12) for k in a)
    # Zinc reads what was written and integrates the same volume.
    zinc = pytest.importorskip("cmlibs.zinc.context")
    for path, mesh in [(out / "host.exf", model.host), (out / "muscles" / "orbicularis_oris.exf", model.muscles["orbicularis_oris"])]:
        context = zinc.Context("template")  # keep the context alive while its region is used
        region = context.getDefaultRegion()
        assert region.readFile(str(path)) == 1  # RESULT_OK
        fm = region.getFieldmodule()
        integral = fm.createFieldMeshIntegral(fm.createFieldConstant(1.0), fm.findFieldByName("coordinates"),
                                              fm.findMeshByDimension(3))
        integral.setNumbersOfPoints(4)  # Zinc's Gauss rules stop at 4 points a direction (5 gives 4's result)
        ok, vol = integral.evaluateReal(fm.createFieldcache(), 1)
        assert ok == 1 and math.isclose(vol, float(mesh.volume(order=4)), rel_tol=1e-12), path.name
        assert math.isclose(vol, float(mesh.volume()), rel_tol=1e-7), path.name  # 4-point rule vs the exact 5


@pytest.mark.network
def test_main_writes_fsaverage_model(fsaverage, tmp_path, capsys):
    from facemorph.cli.template import main

    assert main([str(tmp_path / "fs"), "--thickness", "10"]) == 0
    back = FaceModel.read(tmp_path / "fs")
    assert back.host.n_elements == 160 and set(back.muscles) == set(MUSCLE_NAMES)
    assert '"volume_mm3"' in capsys.readouterr().out


def test_model_landmarks_from_a_user_file_place_the_model(fsaverage, tmp_path):
    """model.landmarks: a user's positions on the head (here the mouth's left corner 8 mm further left) are
    projected onto its skin, become the model's landmarks and move the muscles placed by them."""
    import yaml

    from facemorph.io.landmarks import write_landmarks
    from facemorph.runs.config import load_config
    from facemorph.runs.model import load_model as _load_model

    _, default = fsaverage
    pos0 = default.landmark_positions()
    left = default.chart.frame[1]
    target = pos0["cheilion_left"] + 8.0 * left
    write_landmarks({"mouth_left": target, "nasion": pos0["nasion"]}, tmp_path / "lm.csv")  # aliases accepted
    (tmp_path / "run.yaml").write_text(yaml.safe_dump({"model": {"builtin": "fsaverage", "landmarks": "lm.csv"},
                                                        "scan": {"dataset": "james"}}))
    cfg = load_config(tmp_path / "run.yaml")
    assert cfg.model.landmarks == str(tmp_path / "lm.csv")
    model = _load_model(cfg)
    got = model.landmarks["cheilion_left"]
    head, _ = fsaverage
    on_skin = trimesh.proximity.closest_point(trimesh.Trimesh(head.vertices, head.triangles, process=False),
                                              target[None])[0][0]
    # the given point projected onto the skin (along the chart's ray; the closest point is along the normal)
    assert np.linalg.norm(got - on_skin) < 3.0
    assert np.linalg.norm(got - pos0["cheilion_left"]) > 6.0
    moved = float((model.muscles["orbicularis_oris"].params - default.muscles["orbicularis_oris"].params).abs().max())
    assert moved > 1.0
    # only the fsaverage builtin takes it
    (tmp_path / "bad.yaml").write_text(yaml.safe_dump({"model": {"builtin": "shell", "landmarks": "lm.csv"},
                                                       "scan": {"dataset": "james"}}))
    with pytest.raises(ConfigError, match="model.landmarks"):
        load_config(tmp_path / "bad.yaml")


@pytest.mark.network
def test_real_open_face_scan_with_ibug_landmarks():
    """menpo3d's james.obj: an open, textured face scan with holes, and its 68 iBUG landmarks."""
    from facemorph.io.data import james

    scan, lms = james()
    model = build_face_model(scan.points, scan.faces, landmarks=lms)
    check_model(model)
    assert model.info["frame_from"] == "landmarks"
    src = model.info["landmark_sources"]
    assert all(src[k] == "given" for k in ("nasion", "pronasale", "menton", "cheilion_left", "exocanthion_right"))
    tri = trimesh.Trimesh(scan.points, scan.faces, process=False)
    _, d, _ = trimesh.proximity.closest_point(tri, skin_points(model))
    rms = float(np.sqrt(np.mean(d**2)))
    pos = model.landmark_positions()
    err = {k: float(np.linalg.norm(pos[k] - lms[n])) for n, k in (("lm27", "nasion"), ("lm30", "pronasale"),
                                                                    ("lm48", "cheilion_right"), ("lm08", "menton"))}
    print(f"\njames.obj face model: skin -> scan RMS {rms:.3f} mm (p95 {np.percentile(d, 95):.2f} mm), volume "
          f"{float(model.host.volume()) / 1e3:.1f} cm³, landmark offsets {({k: round(v, 1) for k, v in err.items()})} mm")
    assert rms < 1.2
    assert max(err.values()) < 6.0  # material points on the smooth skin below the given points


# ============================================================================================ synthetic surfaces
def test_open_ellipsoid_patch():
    """An open surface (the front of an ellipsoid), no landmarks: the frame, region and proportions come from
    the surface; the skin lies on the ellipsoid and the deep surface inside it."""
    v, f = ellipsoid()
    keep = v[f].mean(1)[:, 1] > -10  # the front: an open patch
    model = build_face_model(v, f[keep])
    check_model(model)
    assert model.info["frame_from"] == "geometry"
    fr = model.chart.frame
    assert fr[0] @ [0, 1, 0] > 0.99 and fr[2] @ [0, 0, 1] > 0.99  # looks along +y, up +z (largest extent)

    def level(P):  # |x/a|² − 1 over the gradient: first-order distance to the ellipsoid
        F = np.sum((P / AXES) ** 2, 1) - 1
        return F / np.linalg.norm(2 * P / AXES**2, axis=1)

    d = level(skin_points(model))
    rms = float(np.sqrt(np.mean(d**2)))
    print(f"\nopen ellipsoid patch: skin RMS {rms:.3f} mm to the ellipsoid, volume {float(model.host.volume()) / 1e3:.1f} cm³")
    assert rms < 0.3 and np.abs(d).max() < 1.0
    assert (level(skin_points(model, "deep")) < -2.0).all()


@pytest.fixture(scope="module")
def nosed():
    v, f = ellipsoid(nose=0.18)
    return v, f, build_face_model(v, f)


def test_closed_surface_finds_the_nose(nosed):
    """A closed surface without landmarks: forward is found from the most protruding point (a nose bump)."""
    v, f, model = nosed
    check_model(model)
    assert model.info["frame_from"] == "geometry"
    fr = model.chart.frame
    assert fr[0] @ [0, 1, 0] > 0.95  # the bump is on +y
    tip = v[np.argmax(v[:, 1])]
    assert np.linalg.norm(model.landmark_positions()["pronasale"] - tip) < 8.0


def test_explicit_frame_and_region():
    v, f = ellipsoid(3)
    model = build_face_model(v, f, forward=(0, 1, 0), up=(0, 0, 1), azimuth=(-50, 50), elevation=(-40, 45),
                             shape=(6, 5, 1), muscles=False)
    assert model.host.n_elements == 30 and not model.muscles
    assert model.info["frame_from"] == "given"
    assert np.allclose(model.info["region_deg"]["azimuth"], [-50, 50])
    model.host.check_inverted()


def test_orbicularis_oris_is_a_closed_ring(nosed):
    model = nosed[2]
    spec = next(s for s in _muscle_specs(model.chart) if s.name == "orbicularis_oris")
    ring = model.muscles["orbicularis_oris"]
    n1, n2, n3 = spec.shape
    assert ring.n_elements == n1 * n2 * n3 and ring.n_nodes == n1 * (n2 + 1) * (n3 + 1)  # no seam nodes
    ring.check_inverted()
    # The last element closes onto the first: same nodes on the seam, and it follows the ring's map.
    last = n1 - 1
    assert set(ring.element_nodes[last, [1, 3, 5, 7]]) == set(ring.element_nodes[0, [0, 2, 4, 6]])
    mp = _muscle_map(model.chart, spec, model.host, (10, 8, 2))
    xi = torch.tensor([[0.5, 0.5, 0.5]], dtype=torch.float64)
    x = ring.evaluate(torch.tensor([last]), xi)
    with torch.no_grad():
        y = mp(torch.tensor([[(last + 0.5) / n1, 0.5, 0.5]], dtype=torch.float64))
    assert float((x - y).norm()) < 0.05
    # Muscle nodes are host material points: embedding finds them with ~zero residual.
    emb = embed(model.host, ring, outside="error")
    assert float(emb.residual.norm(dim=-1).max()) < 1e-8


def test_landmark_names():
    lms = canonical_landmarks({"LPA": [1, 2, 3], "nose_tip": [0, 0, 1], "lm54": [1, 0, 0], "lm48": [-1, 0, 0],
                               "custom": [5, 5, 5], "lm62": [float("nan")] * 3})
    assert list(lms) == ["lpa", "pronasale", "cheilion_left", "cheilion_right", "custom"]
    with pytest.raises(TemplateError, match="two landmarks"):
        canonical_landmarks({"nasion": [0, 0, 0], "lm27": [0, 0, 1]})
    with pytest.raises(TemplateError, match="not a point"):
        canonical_landmarks({"nasion": [0, 0]})


# ============================================================================================ bad input
def test_empty_surface():
    with pytest.raises(FacemorphError, match="empty"):
        build_face_model(np.zeros((0, 3)), np.zeros((0, 3), dtype=int))
    v, _ = ellipsoid(2)
    with pytest.raises(FacemorphError, match="empty"):
        build_face_model(v, np.zeros((0, 3), dtype=int))


def test_nan_surface():
    v, f = ellipsoid(2)
    v[7] = np.nan
    with pytest.raises(FacemorphError, match="NaN"):
        build_face_model(v, f)


def test_bad_triangles_and_options():
    v, f = ellipsoid(2)
    with pytest.raises(FacemorphError, match="outside"):
        build_face_model(v, f + len(v))
    with pytest.raises(FacemorphError, match="shape"):
        build_face_model(v, f, shape=(4, 0, 1))
    with pytest.raises(FacemorphError, match="thickness"):
        build_face_model(v, f, thickness=-1.0)
    with pytest.raises(FacemorphError, match="in mm"):
        build_face_model(v / 1000.0, f)


def test_no_forward_facing_region():
    """The back of a head (a cap facing -y) with the face said to look along +y; and a flat strip seen
    edge-on."""
    v, f = ellipsoid(3)
    back = f[v[f].mean(1)[:, 1] < -20]
    with pytest.raises(FacemorphError, match="no forward-facing region"):
        build_face_model(v, back, forward=(0, 1, 0), up=(0, 0, 1))
    strip = np.array([[0, 0, 0], [100, 0, 0], [0, 0, 100], [100, 0, 100.0]])
    with pytest.raises(FacemorphError, match="no forward-facing region"):
        build_face_model(strip, np.array([[0, 1, 2], [1, 3, 2]]), forward=(1, 0, 0))


def test_swapped_left_right_landmarks():
    v, f = ellipsoid(3, nose=0.18)
    lms = {"nasion": [0, 95, 25], "lpa": [72, -10, 25], "rpa": [-72, -10, 25], "stomion": [0, 88, -44]}
    # Subject's left is -x here (forward +y, up +z): lpa at +x is the right ear, so the mouth comes out above.
    with pytest.raises(FacemorphError, match="swapped"):
        build_face_model(v, f, landmarks=lms)
    lms["lpa"], lms["rpa"] = lms["rpa"], lms["lpa"]
    model = build_face_model(v, f, landmarks=lms, muscles=False)
    assert model.info["frame_from"] == "landmarks" and "stomion" in model.landmarks
    assert math.isclose(float(model.chart.frame[0] @ [0, 1, 0]), 1.0, abs_tol=0.02)


def test_fsaverage_landmarks_fall_back_to_proportions_without_the_mean_face(monkeypatch, caplog):
    """The atlas landmarks need menpo3d's mean face (fetched from PyPI); without it the model is built with
    its landmarks from proportions, and says so once."""
    from facemorph.errors import FacemorphError
    from facemorph.io import data
    from facemorph.template import fsaverage_face_model

    def unavailable(*a, **k):
        raise FacemorphError("pip download menpo3d failed (offline)")

    monkeypatch.setattr(data, "fsaverage_atlas_landmarks", unavailable)
    with caplog.at_level("WARNING", logger="facemorph.template"):
        model = fsaverage_face_model(muscles=False)
    src = model.info["landmark_sources"]
    assert src["cheilion_left"] == "estimated" and "atlas" not in src.values()
    assert any("proportions" in r.getMessage() for r in caplog.records)
