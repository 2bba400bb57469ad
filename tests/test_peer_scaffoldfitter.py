"""Smoke version of ``bench/peer_scaffoldfitter.py``: facemorph and ABI's scaffoldfitter on one small problem.

A 3 × 2 × 1 scaffoldmaker box (120 × 80 × 15 mm), a volume-preserving 5 mm shear bump, 1000 noisy skin
points. Checks that both peers run end to end through their EX files (Zinc writes, ``read_ex`` reads) and
that facemorph keeps the volume where scaffoldfitter (no volume term) does not. No timing assertions: the
machine is shared. Skipped without cmlibs-zinc, scaffoldmaker and scaffoldfitter.
"""

from __future__ import annotations

import pytest
from conftest import load_bench

for _mod in ("cmlibs.zinc", "scaffoldmaker", "scaffoldfitter"):
    pytest.importorskip(_mod)


@pytest.fixture(scope="module")
def bench():
    return load_bench("peer_scaffoldfitter")


def test_truth_distance_is_exact_on_the_surface(bench, rng):
    """Points on the deformed surface are at distance 0; offsets along the normal are recovered."""
    import numpy as np

    pts = bench.sample_skin(200, 5.0, 0.0, rng)
    assert np.abs(bench.truth_distance(pts, 5.0)).max() < 1e-9
    gx, gy = bench.bump_grad(pts[:, 0], pts[:, 1], 5.0)
    n = np.stack([-gx, -gy, np.ones_like(gx)], 1)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    d = bench.truth_distance(pts + 0.3 * n, 5.0)
    np.testing.assert_allclose(d, 0.3, atol=1e-6)


def test_peers_smoke(bench, tmp_path):
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        prob = bench.Problem(str(tmp_path), elements=(3, 2, 1), n_points=1000, seed=1, n_material=(200, 100))
        assert abs(prob.V0 - 120 * 80 * 15) < 1e-6 * prob.V0
        sf = dict(bench.SF_SETTINGS, iterations=1)
        res = bench.compare(prob, repeat=1, sf_settings=sf, one_iteration=False, fm_repeat=1)
    finally:
        torch.set_num_threads(threads)
    fm, sfr = res["facemorph"], res["scaffoldfitter"]
    for r in (fm, sfr):
        assert r["time_s"] > 0 and r["min_jacobian"] > 0
        # both fit to the noise level (0.2 mm; a 40 mm bicubic element adds model error)
        assert r["data_rms"] < 0.35, r
        assert r["material_rms"] < 1.0, r
    # the fitted scaffoldfitter file, read by read_ex, agrees with scaffoldfitter's own RMS
    assert abs(sfr["data_rms"] - sfr["own_rms"]) < 5e-3 * sfr["own_rms"]
    assert abs(fm["volume_change_percent"]) < 0.01
    assert abs(fm["volume_change_percent"]) < abs(sfr["volume_change_percent"])
    assert res["speedup"] > 0


def test_sliding_reaches_the_edge_points_in_fewer_rounds(bench, tmp_path):
    """On the peer problem the data extend to the patch's free edge (noise puts some beyond it). With a
    point-to-point term ICP creeps towards those points a round at a time; the sliding term (points beyond
    the edge slide only along it) gets closer in the same two rounds, and still keeps the volume."""
    import torch

    prob = bench.Problem(str(tmp_path), elements=(3, 2, 1), n_points=1500, seed=2, n_material=(100, 50))
    base = dict(exclude_boundary=False, tol=0.0, decrease_tol=0.0, max_outer=2, data="point", smoothing_units="xi",
                volume_local=100.0, volume_smoothing=1e-5, alpha=(1e-5, 1e-5), beta=(1e-5, 1e-5, 1e-5))
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        out = {}
        for s in (1.0, 0.3):
            info, mesh = bench.run_facemorph(prob.model_path, prob.points, dict(base, sliding=s))
            out[s] = prob.measure(mesh)
    finally:
        torch.set_num_threads(threads)
    assert out[0.3]["data_rms"] < out[1.0]["data_rms"], out
    assert abs(out[0.3]["volume_change_percent"]) < 0.01
