"""Landmark files (CSV, JSON, MeshLab .pp, menpo .ljson), name maps, matching and material-point landmarks."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from facemorph.errors import FileFormatError
from facemorph.io.landmarks import (
    LandmarkError,
    evaluate_material_points,
    marker_points,
    match_landmarks,
    read_landmarks,
    read_material_points,
    read_model_landmarks,
    read_name_map,
    rename,
    write_landmarks,
)

LMS = {"nasion": np.array([0.0, 95.5, 20.25]), "pronasale": np.array([0.0, 60.0, 45.0]), "left eye": np.array([-32.0, 90.0, 10.0])}


def _same(a: dict, b: dict, atol: float = 0.0) -> None:
    assert list(a) == list(b)
    for k in a:
        np.testing.assert_allclose(a[k], b[k], rtol=0, atol=atol)


@pytest.mark.parametrize("suffix", [".csv", ".json"])
def test_write_read_round_trip(tmp_path, suffix):
    lms = dict(LMS, weird=np.array([1 / 3, -2e-9, 1e6]))
    p = write_landmarks(lms, tmp_path / f"l{suffix}")
    _same(read_landmarks(p), lms)  # exact: repr floats
    _same(read_landmarks(p, scale=1000.0), {k: v * 1000 for k, v in lms.items()})


def test_csv_with_and_without_header(tmp_path):
    (tmp_path / "a.csv").write_text("# picked in MeshLab\nnasion, 0, 95.5, 20.25\npronasale,0,60,45\n\"left eye\",-32,90,10\n")
    _same(read_landmarks(tmp_path / "a.csv"), LMS)
    (tmp_path / "b.csv").write_text("x,y,z,name\n0,95.5,20.25,nasion\n0,60,45,pronasale\n-32,90,10,left eye\n")
    _same(read_landmarks(tmp_path / "b.csv"), LMS)
    (tmp_path / "c.csv").write_text("a,1,2,3\nb,1,x,3\n")
    with pytest.raises(FileFormatError, match=r"c\.csv:2: not a number"):
        read_landmarks(tmp_path / "c.csv")
    (tmp_path / "d.csv").write_text("a,1,2,3\na,1,2,3\n")
    with pytest.raises(FileFormatError, match=r"d\.csv:2: landmark 'a' appears twice"):
        read_landmarks(tmp_path / "d.csv")
    (tmp_path / "e.csv").write_text("name,x,y,z\n")
    with pytest.raises(FileFormatError, match="no landmarks"):
        read_landmarks(tmp_path / "e.csv")


def test_json_dict_and_list(tmp_path):
    (tmp_path / "a.json").write_text(json.dumps({k: v.tolist() for k, v in LMS.items()}))
    _same(read_landmarks(tmp_path / "a.json"), LMS)
    items = [{"name": k, "x": v[0], "y": v[1], "z": v[2]} for k, v in LMS.items()]
    (tmp_path / "b.json").write_text(json.dumps(items))
    _same(read_landmarks(tmp_path / "b.json"), LMS)
    (tmp_path / "c.json").write_text(json.dumps({"landmarks": [{"name": k, "point": v.tolist()} for k, v in LMS.items()]}))
    _same(read_landmarks(tmp_path / "c.json"), LMS)
    (tmp_path / "d.json").write_text('{"a": [1, 2]}')
    with pytest.raises(FileFormatError, match="has 2 coordinates"):
        read_landmarks(tmp_path / "d.json")
    (tmp_path / "e.json").write_text('{"a": [1, 2, 3],\n "b": ')
    with pytest.raises(FileFormatError, match=r"e\.json:2: invalid JSON"):
        read_landmarks(tmp_path / "e.json")


def test_meshlab_pp(tmp_path):
    pp = """<!DOCTYPE PickedPoints>
<PickedPoints>
 <DocumentData>
  <DateTime time="10:00:00" date="2024-05-06"/>
  <User name="someone"/>
  <DataFileName name="face.ply"/>
  <templateName name=""/>
 </DocumentData>
 <point x="0" y="95.5" z="20.25" active="1" name="nasion"/>
 <point x="0" y="60" z="45" active="1" name="pronasale"/>
 <point x="9" y="9" z="9" active="0" name="discarded"/>
 <point x="-32" y="90" z="10" active="1" name="left eye"/>
</PickedPoints>
"""
    (tmp_path / "a.pp").write_text(pp)
    _same(read_landmarks(tmp_path / "a.pp"), LMS)
    (tmp_path / "b.pp").write_text("<PickedPoints><point x='1' name='a'/></PickedPoints>")
    with pytest.raises(FileFormatError, match="lacks a numeric"):
        read_landmarks(tmp_path / "b.pp")
    (tmp_path / "c.pp").write_text("<PickedPoints><point")
    with pytest.raises(FileFormatError, match="invalid XML"):
        read_landmarks(tmp_path / "c.pp")


def _ljson_v3(points, labels):
    return {"version": 3, "groups": {"LJSON": {"landmarks": {"points": points, "connectivity": []}, "labels": labels}}}


def test_menpo_ljson_versions_and_naming(tmp_path):
    pts = [[float(i), 2.0 * i, -1.0] for i in range(68)]
    labels = [{"label": "jaw", "mask": list(range(17))}, {"label": "rest", "mask": list(range(17, 68))}]
    (tmp_path / "a.ljson").write_text(json.dumps(_ljson_v3(pts, labels)))
    lm = read_landmarks(tmp_path / "a.ljson")
    assert list(lm)[:2] == ["lm00", "lm01"] and list(lm)[-1] == "lm67" and np.allclose(lm["lm30"], [30, 60, -1])
    lab = read_landmarks(tmp_path / "a.ljson", naming="label")
    assert list(lab)[16:19] == ["jaw_16", "rest_00", "rest_01"] and np.allclose(lab["rest_00"], [17, 34, -1])
    # Version 2 (no groups), a null (missing) point becomes NaN.
    pts2 = [[1.0, 2.0, 3.0], None, [4.0, 5.0, 6.0]]
    (tmp_path / "b.ljson").write_text(json.dumps({"version": 2, "landmarks": {"points": pts2}, "labels": []}))
    lm2 = read_landmarks(tmp_path / "b.ljson")
    assert np.isnan(lm2["lm01"]).all() and np.allclose(lm2["lm02"], [4, 5, 6])
    # Version 1: groups are the labels.
    v1 = {"version": 1, "groups": [{"label": "eye", "landmarks": [{"point": [0, 0, 0]}, {"point": [1, 0, 0]}]},
                                   {"label": "nose", "landmarks": [{"point": [0, 1, 0]}]}]}
    (tmp_path / "c.ljson").write_text(json.dumps(v1))
    assert list(read_landmarks(tmp_path / "c.ljson", naming="label")) == ["eye_00", "eye_01", "nose_00"]
    (tmp_path / "d.ljson").write_text(json.dumps({"version": 3, "groups": {}}))
    with pytest.raises(FileFormatError, match="no landmark groups"):
        read_landmarks(tmp_path / "d.ljson")
    with pytest.raises(FileFormatError, match="no landmark group 'x'"):
        read_landmarks(tmp_path / "a.ljson", group="x")


def test_unsupported_and_write_errors(tmp_path):
    (tmp_path / "a.txt").write_text("a 1 2 3\n")
    with pytest.raises(FileFormatError, match="unsupported landmark format"):
        read_landmarks(tmp_path / "a.txt")
    with pytest.raises(FileFormatError, match=r"\.csv or \.json"):
        write_landmarks(LMS, tmp_path / "a.pp")
    with pytest.raises(FileNotFoundError):
        read_landmarks(tmp_path / "missing.csv")


def test_name_maps_and_matching(tmp_path):
    (tmp_path / "m1.csv").write_text("scan,model\nn,nasion\np,pronasale\n")
    (tmp_path / "m2.csv").write_text("model,scan\nnasion,n\npronasale,p\n")
    (tmp_path / "m3.csv").write_text("n,nasion\np,pronasale\n")
    maps = [read_name_map(tmp_path / f"m{i}.csv") for i in (1, 2, 3)]
    assert maps[0] == maps[1] == maps[2] == {"n": "nasion", "p": "pronasale"} == read_name_map({"n": "nasion", "p": "pronasale"})
    scan = {"n": LMS["nasion"] + 1, "p": LMS["pronasale"] + 1, "left eye": LMS["left eye"] + 1}
    names, src, dst = match_landmarks(scan, LMS, maps[0])
    assert names == ["nasion", "pronasale", "left eye"] and np.allclose(src - dst, 1)
    with pytest.raises(LandmarkError, match="n->nasion|no model landmark") as exc:
        match_landmarks({"n": np.zeros(3), "p": np.ones(3), "q": np.ones(3), "left eye": np.ones(3)}, LMS)
    assert exc.value.names == ["n", "p", "q"]
    # Not strict: unmatched scan names are dropped, but three pairs are still needed.
    with pytest.raises(LandmarkError, match="at least 3"):
        match_landmarks({"n": np.zeros(3), "left eye": np.ones(3)}, LMS, strict=False)
    with pytest.raises(LandmarkError, match="renamed to"):
        rename({"a": np.zeros(3), "b": np.ones(3)}, {"a": "b"})
    (tmp_path / "bad.csv").write_text("scan,model\nn,\n")
    with pytest.raises(FileFormatError, match=r"bad\.csv:2"):
        read_name_map(tmp_path / "bad.csv")


def test_material_point_landmarks(tmp_path):
    """Model landmarks as (element, ξ) material points: a CSV and EX markers, evaluated on the mesh."""
    from facemorph.io.exformat import read_ex, write_ex
    from facemorph.mesh import Marker
    from facemorph.mesh.builders import shell_mesh

    mesh = shell_mesh((4, 3, 1))
    rows = [("tip", 6, (0.5, 0.5, 1.0)), ("brow", 9, (0.25, 0.75, 1.0)), ("cheek", 1, (0.1, 0.2, 0.9))]
    (tmp_path / "m.csv").write_text("name,element_id,xi1,xi2,xi3\n" + "".join(
        f"{n},{mesh.element_ids[e]},{x[0]},{x[1]},{x[2]}\n" for n, e, x in rows))
    mats = read_material_points(tmp_path / "m.csv")
    pos = evaluate_material_points(mesh, mats)
    direct = mesh.evaluate(torch.tensor([e for _, e, _ in rows]), torch.tensor([x for _, _, x in rows], dtype=torch.float64))
    for i, (n, _, _) in enumerate(rows):
        np.testing.assert_allclose(pos[n], direct[i].numpy(), atol=1e-12)
    # Auto-detection: with the header, and without (five fields, an integer second one).
    _same(read_model_landmarks(tmp_path / "m.csv", mesh), pos)
    (tmp_path / "m2.csv").write_text("".join(f"{n},{mesh.element_ids[e]},{x[0]},{x[1]},{x[2]}\n" for n, e, x in rows))
    _same(read_model_landmarks(tmp_path / "m2.csv", mesh), pos)
    with pytest.raises(FileFormatError, match="need a Hermite mesh"):
        read_model_landmarks(tmp_path / "m.csv", None)
    # EX markers survive a file round trip and evaluate to the same positions.
    mesh.markers = [Marker(n, e, np.array(x)) for n, e, x in rows]
    write_ex(mesh, tmp_path / "m.exf")
    back = read_ex(tmp_path / "m.exf")
    assert {k: (e, tuple(x)) for k, (e, x) in marker_points(back).items()} == {
        n: (int(mesh.element_ids[e]), tuple(x)) for n, e, x in rows}
    _same(read_model_landmarks("markers", back), pos, atol=1e-12)
    with pytest.raises(LandmarkError, match="markers"):
        read_model_landmarks("markers", shell_mesh((2, 2, 1)))
    (tmp_path / "bad.csv").write_text("name,element_id,xi1,xi2,xi3\na,1,0.5,1.5,0\n")
    with pytest.raises(FileFormatError, match=r"bad\.csv:2: xi .* outside"):
        read_material_points(tmp_path / "bad.csv")
    (tmp_path / "bad2.csv").write_text("a,999,0.5,0.5,0\nb,1,0,0,0\nc,1,1,1,1\n")
    with pytest.raises(Exception, match="unknown element"):
        read_model_landmarks(tmp_path / "bad2.csv", mesh)
