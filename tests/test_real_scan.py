"""The real face end to end: ``configs/real_scan.yaml`` (the fsaverage face model fitted to menpo3d's
``james.obj`` with its landmarks, both fetched from PyPI) meets the correspondence targets, writes what it
promises, and turns down a scan landmark moved 15 mm while the others still land."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from facemorph.cli import main

pytestmark = pytest.mark.network
CONFIG = Path(__file__).resolve().parents[1] / "configs" / "real_scan.yaml"
# the targets: skin RMS <= 1.0 mm, landmark RMS after the fit <= 2.0 mm, converged
SKIN, LANDMARKS = 1.0, 2.0


def _fit(run_dir: Path, *overrides: str) -> dict:
    rc = main(["fit", str(CONFIG), f"output.dir={run_dir}", "output.figures=false", "-q", *overrides])
    assert rc == 0
    return json.loads((run_dir / "metrics.json").read_text())


@pytest.fixture(scope="module")
def real_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("real") / "run"
    return d, _fit(d)


def test_the_real_face_meets_the_correspondence_targets(real_run):
    d, m = real_run
    assert m["fit"]["converged"]
    assert m["structures"]["host"]["customized_rms_mm"] <= SKIN
    lm = m["landmarks"]
    assert len(lm["used"]) >= 10 and lm["rejected"] == []
    assert lm["rms_after"] <= LANDMARKS < lm["rms_before"]
    assert max(v["after"] for v in lm["per_landmark"].values()) <= 2 * LANDMARKS
    assert m["structures"]["host"]["abs_volume_change_percent"] <= 0.1


def test_the_registered_scan_is_written_for_zinc_and_paraview(real_run):
    d, m = real_run
    pts = np.load(d / "scan_points.npy")
    pv = pytest.importorskip("pyvista")
    cloud = pv.read(d / "scan_registered.vtp")
    assert cloud.n_points == len(pts) and cloud.n_cells == len(pts)
    np.testing.assert_allclose(np.asarray(cloud.points), pts, atol=1e-5)
    lms = pv.read(d / "scan_landmarks.vtp")
    assert set(lms.point_data["name"]) >= set(m["landmarks"]["used"])
    from facemorph.io.exformat import read_datapoints

    data = read_datapoints(d / "scan_registered.exf")
    assert len(data.points) == len(pts) and set(data.markers) >= set(m["landmarks"]["used"])
    # and the subject's model in the scan's own frame
    assert (d / "subject" / "host.exf").is_file() and list((d / "subject" / "muscles").glob("*.exf"))


def test_a_scan_landmark_moved_15_mm_is_turned_down_and_the_others_land(real_run, tmp_path):
    from facemorph.io import data
    from facemorph.io.landmarks import write_landmarks

    _, m0 = real_run
    scan, lms = data.james()  # iBUG-68 names
    moved = dict(lms)
    moved["lm54"] = np.asarray(lms["lm54"]) + np.array([15.0, 0.0, 0.0])  # the left mouth corner (iBUG 54)
    write_landmarks(moved, tmp_path / "james_moved.csv")
    m = _fit(tmp_path / "run", "scan.dataset=null", f"scan.path={data.menpo3d_file('james.obj')}",
             f"scan.landmarks={tmp_path / 'james_moved.csv'}")
    lm = m["landmarks"]
    assert "cheilion_left" in lm["rejected"] and "cheilion_left" not in lm["used"]
    others = [v["after"] for k, v in lm["per_landmark"].items() if k != "cheilion_left"]
    assert float(np.sqrt(np.mean(np.square(others)))) <= LANDMARKS
    assert m["structures"]["host"]["customized_rms_mm"] <= SKIN and m["fit"]["converged"]


def test_landmarks_that_do_not_correspond_are_refused_before_the_fit(tmp_path, capsys):
    """james's landmarks named in their file's order (not iBUG-68's): the best similarity leaves them 0.8 of
    their spread apart. Refused with the worst named, exit 2, no run directory (the fit inverted elements)."""
    from facemorph.io import data
    from facemorph.io.landmarks import write_landmarks

    _, lms = data.james(ibug=False)
    write_landmarks(lms, tmp_path / "file_order.csv")
    rc = main(["fit", str(CONFIG), f"output.dir={tmp_path / 'run'}", "-q", "scan.dataset=null",
               f"scan.path={data.menpo3d_file('james.obj')}", f"scan.landmarks={tmp_path / 'file_order.csv'}"])
    err = capsys.readouterr().err
    assert rc == 2 and "do not correspond" in err and "worst" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "run").exists()


def test_a_sparse_scan_does_not_fold_the_face_model():
    """A fifth of james's points (1,279): the first round's line search, allowed to cross the fold boundary
    near it, folded 26 elements (exit 3). A round that folds is now redone with a strict boundary."""
    from facemorph.fit import fit_surface
    from facemorph.runs import prepare
    from facemorph.runs.config import load_config

    cfg = load_config(CONFIG)
    inp = prepare(cfg)
    r = fit_surface(inp.host, inp.points[::5], cfg.fit, landmarks=inp.landmarks, threads=1)
    assert r.metrics["min_jacobian"] > 0 and not len(r.mesh.inverted_elements().elements)
    assert r.metrics["rms_final"] <= SKIN and r.metrics["landmarks"]["rms_after"] <= LANDMARKS
