"""Two more real face surfaces with landmarks (``facemorph.io.data.afm_template`` and ``mediapipe_face``, both
average-face templates fetched from PyPI once): their landmark vertices sit where the anatomy says, and the
fsaverage face model fits each to the issue's targets (skin RMS <= 1 mm, landmark RMS <= 2 mm, converged),
also with one scan landmark moved 15 mm (rejected by the registration, the others still within the bound)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from facemorph.io import data

CONFIGS = Path(__file__).resolve().parents[1] / "configs"

FACES = {
    # name: (loader, config, vertex ids, labiale superius id, vertices, triangles)
    "afm_template": ("afm_template", "real_afm.yaml", data.AFM_LANDMARKS, data.AFM_LABIALE_SUPERIUS, 7160, 14050),
    "mediapipe_face": ("mediapipe_face", "real_mediapipe.yaml", data.MEDIAPIPE_LANDMARKS,
                       data.MEDIAPIPE_LABIALE_SUPERIUS, 468, 898),
}


@pytest.fixture(scope="module", params=sorted(FACES))
def face(request):
    name = request.param
    scan, lms = getattr(data, FACES[name][0])()
    return name, scan, lms


def _frame(lms):
    """Unit lateral (towards the subject's left), up and forward axes of a face from its eye and mouth corners."""
    unit = lambda v: v / np.linalg.norm(v)  # noqa: E731
    l = unit(lms["endocanthion_left"] - lms["endocanthion_right"])
    u = (lms["endocanthion_left"] + lms["endocanthion_right"]) / 2 - (lms["cheilion_left"] + lms["cheilion_right"]) / 2
    u = unit(u - l * (u @ l))
    return l, u, np.cross(l, u)


@pytest.mark.network
def test_the_landmark_vertices_land_where_they_should(face):
    name, scan, lms = face
    _, _, ids, ls, nv, nt = FACES[name]
    assert scan.n_points == nv and len(scan.faces) == nt and scan.is_mesh
    assert set(lms) == set(ids)
    for k, i in ids.items():  # each landmark is its vertex, in mm
        np.testing.assert_array_equal(lms[k], scan.points[i])
    # the size of an adult face in mm: eye corners ~30-40 mm apart, mouth ~45-55 mm wide
    en = np.linalg.norm(lms["endocanthion_left"] - lms["endocanthion_right"])
    ch = np.linalg.norm(lms["cheilion_left"] - lms["cheilion_right"])
    print(f"\n{name}: intercanthal {en:.1f} mm, mouth width {ch:.1f} mm, extent {np.ptp(scan.points, 0).round(1)} mm")
    assert 28 < en < 40 and 44 < ch < 56
    l, u, f = _frame(lms)
    c = np.mean([lms[k] for k in ("endocanthion_left", "endocanthion_right", "cheilion_left", "cheilion_right")], 0)
    # left and right are the subject's: with l from right to left and u up, the nose is in front (l x u)
    assert (lms["pronasale"] - c) @ f > 15.0
    # x is towards the subject's left in both files
    for k in ("endocanthion", "cheilion", "exocanthion"):
        if f"{k}_left" in lms:
            assert lms[f"{k}_left"][0] > 10 > -10 > lms[f"{k}_right"][0]
    if "exocanthion_left" in lms:  # outer eye corners lateral of the inner ones, at about their height
        for side, s in (("left", 1), ("right", -1)):
            d = lms[f"exocanthion_{side}"] - lms[f"endocanthion_{side}"]
            assert s * (d @ l) > 20 and abs(d @ u) < 8
    # the midline, top to bottom: nasion, pronasale, subnasale, stomion (, menton), all within 2 mm of it
    mid = [k for k in ("nasion", "pronasale", "subnasale", "stomion", "menton") if k in lms]
    heights = [(lms[k] - c) @ u for k in mid]
    assert heights == sorted(heights, reverse=True), dict(zip(mid, heights))
    assert all(abs((lms[k] - c) @ l) < 2.0 for k in mid)
    # the nose in front of the mouth and of the nasion; the stomion behind the lips' plane of the subnasale
    assert (lms["pronasale"] - lms["stomion"]) @ f > 15 and (lms["pronasale"] - lms["nasion"]) @ f > 15
    assert (lms["subnasale"] - lms["stomion"]) @ f > 0
    # the eye corners above the nose tip above the mouth corners
    assert (lms["endocanthion_left"] - lms["pronasale"]) @ u > 15 and (lms["pronasale"] - lms["cheilion_left"]) @ u > 15
    # the ruled vertices are what facemorph.io.data's placement rules give
    ruled = data.face_frame_rules(scan.points, lms, scan.points[ls])
    assert ruled == {k: ids[k] for k in ruled}


def _fit(name, tmp_path, monkeypatch=None, move=None):
    """Run the face's config through the CLI at 1 thread (figures off); return metrics.json and transform.json."""
    from facemorph.cli import main

    if move is not None:
        loader = getattr(data, FACES[name][0])

        def moved():
            scan, lms = loader()
            lms = dict(lms)
            _, u, _ = _frame(lms)
            lms[move] = lms[move] + 15.0 * u  # 15 mm up the face
            return scan, lms

        monkeypatch.setattr(data, FACES[name][0], moved)
    d = tmp_path / "run"
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        rc = main(["fit", str(CONFIGS / FACES[name][1]), "output.figures=false", "--run-dir", str(d), "-q"])
    finally:
        torch.set_num_threads(n)
    assert rc == 0
    return json.loads((d / "metrics.json").read_text()), json.loads((d / "transform.json").read_text())


def _report(name, m):
    lm, fit = m["landmarks"], m["fit"]
    print(f"\n{name}: skin RMS {fit['rms_initial']:.2f} -> {fit['rms_final']:.3f} mm, landmark RMS "
          f"{lm['rms_before']:.2f} -> {lm['rms_after']:.2f} mm over {len(lm['names'])} (rejected {lm['rejected']}), "
          f"{fit['rounds']} rounds, converged {fit['converged']}, volume {fit['volume_change_percent']:+.3f} %, "
          f"fit {fit['fit_time_s']:.1f} s")


@pytest.mark.network
@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(FACES))
def test_the_face_model_fits_the_face(name, tmp_path):
    m, _ = _fit(name, tmp_path)
    _report(name, m)
    assert m["fit"]["converged"]
    assert m["structures"]["host"]["customized_rms_mm"] <= 1.0
    assert m["landmarks"]["rms_after"] <= 2.0 and len(m["landmarks"]["names"]) >= 6
    assert abs(m["fit"]["volume_change_percent"]) < 0.5


@pytest.mark.network
@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(FACES))
def test_a_landmark_moved_15_mm_is_rejected_and_the_others_still_land(name, tmp_path, monkeypatch):
    m, t = _fit(name, tmp_path, monkeypatch, move="cheilion_left")
    _report(name + " (cheilion_left moved 15 mm)", m)
    assert "cheilion_left" in t["rejected"] and t["residuals"]["cheilion_left"] > 10.0
    lm = m["landmarks"]
    assert "cheilion_left" in lm["rejected"] and "cheilion_left" not in lm["names"]
    assert lm["rms_after"] <= 2.0 and len(lm["names"]) >= 5
    assert m["fit"]["converged"] and m["structures"]["host"]["customized_rms_mm"] <= 1.0


def test_cache_write_is_atomic(tmp_path):
    """The fetched data's one cache writer: bytes or a file object land whole, readable by all; a source that
    fails midway leaves neither the file nor a temporary beside it."""
    import io

    out = data._cache_write(tmp_path / "sub" / "a.bin", b"abc")
    assert out.read_bytes() == b"abc" and (out.stat().st_mode & 0o777) == 0o644
    data._cache_write(tmp_path / "sub" / "b.bin", io.BytesIO(b"xyz" * 1000))
    assert (tmp_path / "sub" / "b.bin").read_bytes() == b"xyz" * 1000

    class Broken(io.RawIOBase):
        def readable(self):
            return True

        def readinto(self, b):
            raise OSError("the archive ended early")

    with pytest.raises(OSError, match="ended early"):
        data._cache_write(tmp_path / "sub" / "c.bin", Broken())
    assert sorted(p.name for p in (tmp_path / "sub").iterdir()) == ["a.bin", "b.bin"]
