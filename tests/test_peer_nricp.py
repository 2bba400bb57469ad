"""Smoke version of ``bench/peer_nricp.py``: facemorph and trimesh's ``nricp_amberg`` on the real James scan.

The face model (fsaverage when ``facemorph.template`` is installed, else the bench's shell fallback), James
registered to it by landmarks, a subset of the face-region points, two ICP rounds for facemorph and a short
nricp schedule. Checks that both methods run end to end and are measured by the same code, that facemorph
fits the scan to a sensible data RMS and keeps the volume. No timing assertions: the machine is shared.
Fetches menpo3d from PyPI once (cached): marked ``network``.
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import load_bench

pytest.importorskip("trimesh")
pytest.importorskip("scipy")

#: A short nricp schedule (ws, wl, wn, max_iter): trimesh's default steps, 3 iterations each.
SHORT_STEPS = [[0.01, 10, 0.5, 3], [0.02, 5, 0.5, 3], [0.03, 2.5, 0.5, 3], [0.01, 0, 0.0, 3]]


@pytest.fixture(scope="module")
def bench():
    return load_bench("peer_nricp")


@pytest.fixture(scope="module")
def problem(bench):
    return bench.make_problem("auto", resolution=3, max_points=800, seed=1)


@pytest.mark.network
def test_problem_is_consistent(bench, problem):
    """Registration, face region, template and landmarks agree with each other."""
    p = problem
    assert len(p.points) == 800 and p.keep.sum() == 800 and p.keep.shape == (6393,)
    assert len(p.names) >= 3 and p.targets.shape == (len(p.names), 3)
    assert 0.5 < p.transform.scale < 2.0  # James and the model are both adult heads, in mm
    # The template's landmark points (barycentric on the undeformed tessellation) are the model landmarks.
    pos = bench.landmark_positions(p.case.host, {k: p.case.landmarks[k] for k in p.names})
    on_tri = bench.tri_landmarks(p, np.asarray(p.template.vertices))
    assert np.abs(on_tri - np.stack([pos[k] for k in p.names])).max() < 2.0  # tessellation error only
    # The face region lies near the template.
    d, beyond = bench.tri_distances(np.asarray(p.template.vertices), np.asarray(p.template.faces), p.points)
    assert d.max() < p.crop + 1.0 and beyond.mean() < 0.05


def test_tri_distances_flags_points_beyond_the_edge(bench):
    """Closest points on a free edge are flagged; interior ones and those on a closed surface are not."""
    import trimesh

    n = 5
    X, Y = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n))
    V = np.stack([X.ravel(), Y.ravel(), np.zeros(n * n)], 1)
    q = np.arange(n * n).reshape(n, n)
    a, b, c, d = q[:-1, :-1].ravel(), q[:-1, 1:].ravel(), q[1:, :-1].ravel(), q[1:, 1:].ravel()
    F = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
    P = np.array([[0.5, 0.5, 0.3], [1.5, 0.5, 0.1], [0.3, -0.2, 0.0], [0.99, 0.5, 1.0], [2.0, 2.0, 0.0]])
    dist, beyond = bench.tri_distances(V, F, P)
    np.testing.assert_allclose(dist, [0.3, np.hypot(0.5, 0.1), 0.2, 1.0, np.sqrt(2)], atol=1e-12)
    assert beyond.tolist() == [False, True, True, False, True]
    box = trimesh.creation.box().subdivide()
    _, beyond = bench.tri_distances(box.vertices, box.faces, np.random.default_rng(0).uniform(-1, 1, (100, 3)))
    assert not beyond.any()


def test_landmark_map_agrees_with_the_template(bench):
    """The bench's explicit model -> iBUG map agrees with facemorph.template's own iBUG names."""
    template = pytest.importorskip("facemorph.template")
    ibug = {v: k for k, v in template.IBUG68_NAMES.items()}  # canonical -> lmNN
    for name, lm in bench.MODEL_TO_IBUG.items():
        if isinstance(lm, str) and name in ibug:
            assert ibug[name] == lm, name


@pytest.mark.network
def test_peers_smoke(bench, problem):
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        res = bench.compare(problem, {"facemorph": {"max_outer": 2, "max_inner": 60}}, {"nricp": SHORT_STEPS})
    finally:
        torch.set_num_threads(threads)
    fm, nr, ini = res["facemorph"], res["nricp"], res["initial"]
    for r in (fm, nr):
        assert r["time_s"] > 0
        assert np.isfinite(r["data_rms"]) and np.isfinite(r["landmark_rms"])
        assert r["data_rms_tri"] < ini["data_rms_tri"]  # both moved the template towards the scan
    assert fm["data_rms"] < 2.0, fm  # mm, on a real scan of another head
    assert abs(fm["data_rms_tri"] - fm["data_rms"]) < 0.5  # the tessellation is close to the Hermite skin
    assert abs(fm["volume_change_percent"]) < 0.5, fm
    assert fm["min_jacobian"] > 0
    assert fm["landmark_rms"] < ini["landmark_rms"]
