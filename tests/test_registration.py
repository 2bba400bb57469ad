"""Landmark similarity (Umeyama), robust rejection, the Transform, ICP, real data and the ``register`` CLI.

Measured errors are printed (``pytest -s`` or ``-rP`` shows them) and bounded.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from facemorph.errors import FacemorphError
from facemorph.io.landmarks import LandmarkError, write_landmarks
from facemorph.io.scans import Scan, write_scan
from facemorph.scan.registration import (
    IBUG68_RIGID,
    RegistrationOptions,
    Transform,
    icp,
    model_surface,
    register,
    robust_umeyama,
    rotation_angle,
    umeyama,
)

ROOT = Path(__file__).resolve().parents[1]


def random_rotation(rng: np.random.Generator, angle: float | None = None) -> np.ndarray:
    """A rotation matrix via kornia's axis-angle map (random axis; random angle in [0, π) unless given)."""
    import kornia.geometry.conversions as kc

    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    a = rng.uniform(0, math.pi) if angle is None else angle
    return kc.axis_angle_to_rotation_matrix(torch.tensor(axis * a)[None])[0].numpy()


def naive_umeyama(x: np.ndarray, y: np.ndarray, w: np.ndarray | None = None, scale: bool = True):
    """A plain numpy loop version of the weighted Umeyama estimate (the reference)."""
    w = np.ones(len(x)) if w is None else np.asarray(w, float)
    w = w / w.sum()
    mx, my = (w[:, None] * x).sum(0), (w[:, None] * y).sum(0)
    C = np.zeros((3, 3))
    var = 0.0
    for i in range(len(x)):
        C += w[i] * np.outer(y[i] - my, x[i] - mx)
        var += w[i] * np.dot(x[i] - mx, x[i] - mx)
    U, S, Vt = np.linalg.svd(C)
    D = np.diag([1, 1, np.sign(np.linalg.det(U) * np.linalg.det(Vt))])
    R = U @ D @ Vt
    s = np.trace(np.diag(S) @ D) / var if scale else 1.0
    return s, R, my - s * R @ mx


@pytest.fixture
def face_like(rng):
    """12 landmark-like points spread over a 150 mm face-sized region (not coplanar)."""
    return rng.uniform(-75, 75, size=(12, 3)) * np.array([1.0, 1.2, 0.4])


# ---------------------------------------------------------------------------------------------- Umeyama
def test_umeyama_exact_and_naive(rng, face_like):
    R = random_rotation(rng)
    s, t = 1.37, np.array([12.0, -40.0, 250.0])
    y = s * face_like @ R.T + t
    s_, R_, t_ = umeyama(face_like, y)
    assert s_.dtype == torch.float64 and R_.shape == (3, 3) and t_.shape == (3,)
    np.testing.assert_allclose(float(s_), s, rtol=1e-12)
    np.testing.assert_allclose(R_.numpy(), R, atol=1e-12)
    np.testing.assert_allclose(t_.numpy(), t, atol=1e-9)
    # Noisy and weighted: equals the naive loop.
    yn = y + rng.normal(scale=2.0, size=y.shape)
    w = rng.uniform(0.1, 2.0, size=len(y))
    for scale in (True, False):
        s_, R_, t_ = umeyama(face_like, yn, w, with_scale=scale)
        sn, Rn, tn = naive_umeyama(face_like, yn, w, scale)
        np.testing.assert_allclose(float(s_), sn, rtol=1e-12)
        np.testing.assert_allclose(R_.numpy(), Rn, atol=1e-12)
        np.testing.assert_allclose(t_.numpy(), tn, atol=1e-9)


def test_umeyama_batch_equals_loop_and_zero_weights(rng, face_like):
    B = (2, 3)
    x = torch.as_tensor(face_like + rng.normal(size=(*B, *face_like.shape)))
    y = torch.as_tensor(rng.normal(size=(*B, *face_like.shape)) * 30)
    s, R, t = umeyama(x, y)
    assert s.shape == B and R.shape == (*B, 3, 3) and t.shape == (*B, 3)
    for i in range(B[0]):
        for j in range(B[1]):
            si, Ri, ti = umeyama(x[i, j], y[i, j])
            torch.testing.assert_close(s[i, j], si, rtol=1e-12, atol=0)
            torch.testing.assert_close(R[i, j], Ri, rtol=0, atol=1e-12)
            torch.testing.assert_close(t[i, j], ti, rtol=0, atol=1e-10)
    # A zero weight is the same as leaving the point out.
    w = torch.ones(len(face_like), dtype=torch.float64)
    w[3] = 0
    a = umeyama(x[0, 0], y[0, 0], w)
    keep = torch.arange(len(face_like)) != 3
    b = umeyama(x[0, 0][keep], y[0, 0][keep])
    for u, v in zip(a, b):
        torch.testing.assert_close(u, v, rtol=1e-12, atol=1e-10)


def test_umeyama_reflection_gives_a_rotation(rng, face_like):
    y = face_like * np.array([-1.0, 1.0, 1.0])  # a mirror image: the best *rotation* is not the reflection
    _, R, _ = umeyama(face_like, y)
    assert abs(float(torch.linalg.det(R)) - 1) < 1e-12


def test_umeyama_gradcheck(rng):
    x = torch.tensor(rng.normal(size=(6, 3)), requires_grad=True)
    y = torch.tensor(rng.normal(size=(6, 3)) * 2 + 1)
    torch.autograd.gradcheck(lambda a: torch.cat([u.reshape(-1) for u in umeyama(a, y)]), (x,))


# ---------------------------------------------------------------------------------------------- robust
def test_known_similarity_with_noise_and_one_wrong_landmark(rng, face_like):
    """The issue's first check: recover a similarity from noisy landmarks with one wrong one, and match
    Open3D's TransformationEstimationPointToPoint(with_scaling=True) on the inliers."""
    import open3d as o3d

    R = random_rotation(rng, angle=math.radians(35))
    s, t = 0.85, np.array([30.0, -12.0, 410.0])
    names = [f"p{i}" for i in range(len(face_like))]
    noise = 0.3
    y = s * face_like @ R.T + t + rng.normal(scale=noise, size=face_like.shape)
    y[4] += np.array([18.0, -20.0, 9.0])  # a mis-clicked landmark
    fit = robust_umeyama(face_like, y, names=names)
    rejected = [n for n, i in zip(names, fit.inliers.tolist()) if not i]
    ang = math.degrees(float(rotation_angle(fit.rotation, torch.as_tensor(R))))
    dt = float(np.linalg.norm(fit.translation.numpy() - t))
    ds = abs(float(fit.scale) - s) / s
    print(f"\nsimilarity recovery (noise {noise} mm, 1 of {len(names)} wrong): rotation error {ang:.4f} deg, "
          f"translation error {dt:.4f} mm, relative scale error {ds:.2e}; rejected {rejected}; "
          f"sigma {fit.sigma:.3f} mm, threshold {fit.threshold:.3f} mm, {fit.hypotheses} subsets")
    assert rejected == ["p4"]
    assert ang < 0.5 and dt < 1.0 and ds < 5e-3
    # Open3D on the inliers gives the same transform.
    inl = fit.inliers.numpy()
    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(face_like[inl]))
    dst = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(y[inl]))
    corr = o3d.utility.Vector2iVector(np.repeat(np.arange(inl.sum()), 2).reshape(-1, 2).astype(np.int32))
    M = o3d.pipelines.registration.TransformationEstimationPointToPoint(with_scaling=True).compute_transformation(src, dst, corr)
    T = Transform.from_similarity(fit.scale, fit.rotation, fit.translation)
    err = np.abs(T.matrix - M).max()
    print(f"max |facemorph - Open3D| matrix entry on the inliers: {err:.2e}")
    np.testing.assert_allclose(T.matrix, M, rtol=0, atol=1e-8)
    # The same through register(), which also reports per-landmark residuals.
    Tr = register(None, dict(zip(names, face_like)), dict(zip(names, y)))
    assert Tr.rejected == ("p4",) and Tr.residuals["p4"] > 20 and max(v for k, v in Tr.residuals.items() if k != "p4") < 4 * noise


def test_robust_many_outliers_sampled(rng):
    x = rng.uniform(-80, 80, size=(40, 3))
    R = random_rotation(rng)
    y = 1.2 * x @ R.T + 5 + rng.normal(scale=0.2, size=x.shape)
    bad = rng.choice(40, 12, replace=False)
    y[bad] += rng.normal(scale=40, size=(12, 3))
    fit = robust_umeyama(x, y, max_hypotheses=2000, seed=1)  # C(40, 3) = 9880 > 2000: sampled
    assert fit.hypotheses == 2000
    assert set(np.nonzero(~fit.inliers.numpy())[0]) == set(bad)
    assert float(rotation_angle(fit.rotation, torch.as_tensor(R))) < math.radians(0.2)


def test_exact_data_rejects_nothing(rng, face_like):
    y = face_like @ random_rotation(rng).T
    fit = robust_umeyama(face_like, y)
    assert bool(fit.inliers.all()) and float(fit.residuals.max()) < 1e-9


# ---------------------------------------------------------------------------------------------- bad input
def test_fewer_than_three_landmarks():
    lm = {"a": np.zeros(3), "b": np.ones(3)}
    with pytest.raises(LandmarkError, match="at least 3"):
        register(None, lm, lm)
    with pytest.raises(LandmarkError, match="at least 3"):
        umeyama(np.zeros((2, 3)), np.zeros((2, 3)))


def test_collinear_landmarks(rng):
    x = np.outer(np.linspace(0, 100, 6), [1.0, 2.0, 0.5]) + rng.normal(scale=1e-5, size=(6, 3))
    with pytest.raises(LandmarkError, match="collinear"):
        umeyama(x, x + 1)
    names = [f"n{i}" for i in range(6)]
    with pytest.raises(LandmarkError, match="collinear"):
        register(None, dict(zip(names, x)), dict(zip(names, x)))
    with pytest.raises(LandmarkError, match="coincide"):
        umeyama(np.zeros((4, 3)), rng.normal(size=(4, 3)))


def test_names_that_do_not_match(face_like):
    scan = {f"s{i}": p for i, p in enumerate(face_like)}
    model = {f"m{i}": p for i, p in enumerate(face_like)}
    with pytest.raises(LandmarkError, match="no model landmark") as exc:
        register(None, scan, model)
    assert exc.value.names[:2] == ["s0", "s1"] and "s11" in str(exc.value)
    # A name map fixes it; a partial one lists what is left.
    mapping = {f"s{i}": f"m{i}" for i in range(12)}
    assert register(None, scan, model, mapping=mapping).landmark_rms < 1e-9
    with pytest.raises(LandmarkError) as exc:
        register(None, scan, model, mapping={k: v for k, v in list(mapping.items())[:10]})
    assert exc.value.names == ["s10", "s11"]


def test_nan_landmarks(face_like):
    names = [f"p{i}" for i in range(len(face_like))]
    x = face_like.copy()
    x[2, 1] = np.nan
    with pytest.raises(LandmarkError, match="NaN") as exc:
        register(None, dict(zip(names, x)), dict(zip(names, face_like)))
    assert exc.value.names == ["p2"]


# ---------------------------------------------------------------------------------------------- Transform
def test_transform_apply_inverse_compose_json(rng, tmp_path):
    R = random_rotation(rng)
    T = Transform.from_similarity(2.5, R, np.array([1.0, 2.0, 3.0]), names=("a", "b"), residuals={"a": 0.1, "b": float("nan")},
                                  rejected=("b",), landmark_rms=0.1)
    assert abs(T.scale - 2.5) < 1e-12 and np.allclose(T.rotation, R, atol=1e-12)
    np.testing.assert_allclose(T.axis_angle, np.asarray(
        __import__("kornia").geometry.conversions.rotation_matrix_to_axis_angle(torch.as_tensor(R)[None])[0]), atol=1e-12)
    x = rng.normal(size=(5, 4, 3))
    y = T.apply(x)
    np.testing.assert_allclose(y, 2.5 * x @ R.T + [1, 2, 3], atol=1e-12)
    xt = torch.as_tensor(x, dtype=torch.float32)
    assert T.apply(xt).dtype == torch.float32 and torch.allclose(T.apply(xt), torch.as_tensor(y, dtype=torch.float32), atol=1e-4)
    np.testing.assert_allclose(T.inverse().apply(y), x, atol=1e-12)
    np.testing.assert_allclose(T.compose(T.inverse()).matrix, np.eye(4), atol=1e-12)
    path = tmp_path / "T.json"
    T.to_json(path)
    d = json.loads(path.read_text())
    assert {"matrix", "scale", "residuals", "rejected"} <= set(d) and d["residuals"]["b"] is None
    U = Transform.from_json(path)
    np.testing.assert_array_equal(U.matrix, T.matrix)
    assert U.rejected == ("b",) and U.residuals["a"] == 0.1 and U.names == ("a", "b")
    assert Transform.from_json(T.to_json()).scale == pytest.approx(2.5)
    bad = tmp_path / "bad.json"
    bad.write_text('{"matrix": [[1, 0], [0, 1]]}')
    with pytest.raises(FacemorphError, match="bad.json"):
        Transform.from_json(bad)


def test_transform_applies_to_scan_trimesh_and_hermite_mesh(rng):
    import trimesh

    from facemorph.mesh.builders import shell_mesh

    T = Transform.from_similarity(1.3, random_rotation(rng), np.array([5.0, -3.0, 40.0]))
    sph = trimesh.creation.icosphere(2, radius=50.0)
    scan = Scan(sph.vertices, sph.vertex_normals, np.full((len(sph.vertices), 3), 0.5), sph.faces)
    moved = T.apply(scan)
    np.testing.assert_allclose(moved.points, T.apply(scan.points))
    np.testing.assert_allclose(moved.normals, scan.normals @ T.rotation.T, atol=1e-12)
    np.testing.assert_array_equal(moved.faces, scan.faces)
    tm = T.apply(sph)
    np.testing.assert_allclose(tm.vertices, T.apply(np.asarray(sph.vertices)), atol=1e-9)
    assert np.allclose(sph.vertices, scan.points)  # the input is untouched
    mesh = shell_mesh((3, 2, 1))
    mm = T.apply(mesh)
    el = torch.tensor([0, 2, 5])
    xi = torch.tensor([[0.3, 0.6, 1.0], [0.5, 0.5, 0.5], [0.9, 0.1, 0.2]], dtype=torch.float64)
    derivs = [(0, 0, 0), (1, 0, 0), (0, 1, 1), (1, 1, 1)]
    a, b = mesh.evaluate(el, xi, derivs), mm.evaluate(el, xi, derivs)
    A = torch.as_tensor(T.linear)
    torch.testing.assert_close(b[:, 0], T.apply(a[:, 0]), rtol=0, atol=1e-10)
    torch.testing.assert_close(b[:, 1:], a[:, 1:] @ A.T, rtol=0, atol=1e-10)
    assert float(mm.volume()) == pytest.approx(1.3**3 * float(mesh.volume()), rel=1e-12)


# ---------------------------------------------------------------------------------------------- ICP
def test_icp_refines_a_perturbed_alignment(rng):
    """A wavy surface moved by a small rigid error: point-to-plane ICP with a Tukey kernel recovers it."""
    u, v = np.meshgrid(np.linspace(-60, 60, 81), np.linspace(-60, 60, 81))
    z = 12 * np.sin(u / 17) * np.cos(v / 23) + 0.004 * u * v
    pts = np.c_[u.ravel(), v.ravel(), z.ravel()]
    from scipy.spatial import Delaunay

    tri = Delaunay(pts[:, :2]).simplices
    nrm = model_surface(Scan(pts, faces=tri))[1]
    G = Transform.from_similarity(1.0, random_rotation(rng, math.radians(2.0)), np.array([1.5, -1.0, 0.8]))
    scan = G.inverse().apply(pts[::3]) + rng.normal(scale=0.05, size=(len(pts[::3]), 3))
    res = icp(scan, pts, nrm, np.eye(4), max_distance=5.0, kernel="tukey")
    err_t = np.linalg.norm(res.matrix[:3, 3] - G.matrix[:3, 3])
    err_r = math.degrees(float(rotation_angle(res.matrix[:3, :3], G.rotation)))
    print(f"\nICP: fitness {res.fitness:.3f}, rmse {res.rmse:.4f} mm, rotation error {err_r:.4f} deg, translation "
          f"error {err_t:.4f} mm")
    assert res.fitness > 0.9 and err_r < 0.05 and err_t < 0.1
    with pytest.raises(FacemorphError, match="no scan point"):
        icp(scan + 1000, pts, nrm, max_distance=1.0)


# ---------------------------------------------------------------------------------------------- real data
@pytest.fixture(scope="module")
def james():
    from facemorph.io import data

    return data.james()


@pytest.fixture(scope="module")
def mean_face():
    from facemorph.io import data

    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        out = data.mean_face()
    assert any("micrometres" in str(x.message) for x in w), "the µm template must be detected and reported"
    return out


@pytest.mark.network
def test_james_rigid_round_trip(james):
    """james.obj moved by a random rigid transform, registered back on its 68 landmarks (with 1 mm
    annotation noise on the scan's landmarks), then ICP on the surface."""
    rng = np.random.default_rng(7)
    scan, lms = james
    assert scan.n_points == 6393 and scan.is_mesh and len(lms) == 68
    G = Transform.from_similarity(1.0, random_rotation(rng, math.radians(40)), rng.uniform(-150, 150, 3))
    moved = G.apply(scan)
    names = list(lms)
    moved_lms = {k: G.apply(lms[k]) + rng.normal(scale=1.0, size=3) for k in names}
    model = Scan(scan.points, faces=scan.faces)
    T = register(moved, moved_lms, lms, model=model, options=RegistrationOptions(scale=False, icp=True, icp_max_distance=5.0))
    T_lm = Transform(np.array(T.stages["landmarks"]["matrix"]))
    surf = lambda TT: float(np.sqrt(np.mean(np.sum((TT.apply(moved.points) - scan.points) ** 2, axis=1))))
    exact_lm = np.sqrt(np.mean([np.sum((T.apply(G.apply(lms[k])) - lms[k]) ** 2) for k in names]))
    print(f"\njames rigid round trip: landmarks-only surface RMS {surf(T_lm):.4f} mm, after ICP {surf(T):.2e} mm "
          f"(ICP fitness {T.icp_fitness:.3f}, rmse {T.icp_rmse:.2e} mm); landmark residual RMS {T.landmark_rms:.3f} mm "
          f"(1 mm noise), true-landmark RMS after ICP {exact_lm:.2e} mm; rejected {list(T.rejected)}")
    assert abs(T.scale - 1) < 1e-12
    assert surf(T_lm) < 0.6  # 68 landmarks with 1 mm noise
    assert surf(T) < 1e-6 and exact_lm < 1e-6 and T.icp_fitness > 0.99  # the same surface: ICP is exact
    assert 0.5 < T.landmark_rms < 2.5  # what is left is the noise
    # Without noise and without ICP the landmarks alone are exact.
    T0 = register(moved, {k: G.apply(lms[k]) for k in names}, lms, options=RegistrationOptions(scale=False, icp=False))
    assert surf(T0) < 1e-9 and T0.rejected == ()


@pytest.mark.network
def test_james_to_mean_face(james, mean_face):
    """james.obj to the dense mean face through their 68 landmarks (similarity), then ICP on rigid regions."""
    scan, lms = james
    tmpl, tl = mean_face
    assert tmpl.n_points == 53349 and tmpl.colors is not None and len(tl) == 68
    assert 200 < tmpl.bbox_diagonal() < 500  # mm, after the µm -> mm scaling
    plain = register(scan, lms, tl, options=RegistrationOptions(robust=False, icp=False))
    robust = register(scan, lms, tl, options=RegistrationOptions(icp=False))
    from facemorph.io import data

    # Paired in the file's index order (no JAMES_TO_IBUG68) the landmarks do not correspond: refused, unless
    # the check is turned off (max_rms_ratio 0) to measure how far off they are.
    with pytest.raises(LandmarkError, match="do not correspond"):
        register(scan, data.james(ibug=False)[1], tl, options=RegistrationOptions(robust=False, icp=False))
    naive = register(scan, data.james(ibug=False)[1], tl,
                     options=RegistrationOptions(robust=False, icp=False, max_rms_ratio=0.0))
    rigid_icp = register(scan, lms, tl, model=tmpl, options=RegistrationOptions(icp=True, icp_region=IBUG68_RIGID,
                                                                                icp_region_radius=25.0))
    rms_all = lambda T: float(np.sqrt(np.mean(np.square(list(T.residuals.values())))))
    print(f"\njames -> mean face (similarity, 68 landmarks): all-landmark RMS {plain.landmark_rms:.3f} mm, scale "
          f"{plain.scale:.4f}; robust: inlier RMS {robust.landmark_rms:.3f} mm, all {rms_all(robust):.3f} mm, "
          f"rejected {len(robust.rejected)} {list(robust.rejected)}; index-order pairing (no JAMES_TO_IBUG68): "
          f"{naive.landmark_rms:.3f} mm; + ICP on nose bridge / eye corners: fitness {rigid_icp.icp_fitness:.3f}, "
          f"rmse {rigid_icp.icp_rmse:.3f} mm, landmark RMS {rigid_icp.landmark_rms:.3f} mm")
    assert 0.85 < plain.scale < 0.97  # the mean face is a little smaller than James
    assert plain.landmark_rms < 12.0  # two different faces; the jaw-line landmarks differ most
    assert robust.landmark_rms < 6.0
    assert naive.landmark_rms > 2.5 * plain.landmark_rms  # the group reordering matters
    assert all(int(k[2:]) <= 26 for k in robust.rejected)  # only jaw-line and brow points (iBUG 0-26)
    assert rigid_icp.icp_rmse < 3.0 and rigid_icp.landmark_rms < robust.landmark_rms + 2.0
    # Eye contours and mouth corners agree to a few mm (James's nose tip, lm30, sits ~10 mm lower than the mean's).
    assert max(robust.residuals[f"lm{i}"] for i in [*range(36, 48), 48, 54]) < 5.0


# ---------------------------------------------------------------------------------------------- CLI
def _run(*args: str):
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return subprocess.run([sys.executable, "-m", "facemorph", *args], capture_output=True, text=True, env=env, timeout=300)


def test_cli_register_end_to_end(tmp_path, rng):
    import trimesh

    sph = trimesh.creation.icosphere(3, radius=80.0)
    sph.vertices *= np.array([1.0, 1.25, 0.8])
    model = Scan(np.asarray(sph.vertices), faces=np.asarray(sph.faces))
    write_scan(model, tmp_path / "model.ply")
    idx = rng.choice(len(model.points), 10, replace=False)
    model_lms = {f"m{i}": model.points[j] for i, j in enumerate(idx)}
    write_landmarks(model_lms, tmp_path / "model_lms.csv")
    G = Transform.from_similarity(1.2, random_rotation(rng, math.radians(25)), np.array([10.0, 20.0, -30.0]))
    scan = G.inverse().apply(model)
    write_scan(scan, tmp_path / "scan.obj")
    write_landmarks({f"s{i}": G.inverse().apply(p) for i, p in enumerate(model_lms.values())}, tmp_path / "scan_lms.json")
    (tmp_path / "map.csv").write_text("scan,model\n" + "".join(f"s{i},m{i}\n" for i in range(10)))
    r = _run("register", "--scan", str(tmp_path / "scan.obj"), "--scan-landmarks", str(tmp_path / "scan_lms.json"),
             "--model", str(tmp_path / "model.ply"), "--model-landmarks", str(tmp_path / "model_lms.csv"),
             "-o", str(tmp_path / "T.json"), "--scale", "--map", str(tmp_path / "map.csv"),
             "--apply", str(tmp_path / "moved.ply"))
    assert r.returncode == 0, r.stderr
    d = json.loads((tmp_path / "T.json").read_text())
    assert {"matrix", "scale", "residuals", "rejected"} <= set(d)
    np.testing.assert_allclose(np.array(d["matrix"]), G.matrix, atol=1e-6)
    assert d["scale"] == pytest.approx(1.2, rel=1e-9) and d["rejected"] == [] and len(d["residuals"]) == 10
    from facemorph.io.scans import read_scan

    np.testing.assert_allclose(read_scan(tmp_path / "moved.ply", units="mm").points, model.points, atol=1e-6)
    # Bad input: names that do not match without the map -> exit 2 and one line on stderr.
    r = _run("register", "--scan", str(tmp_path / "scan.obj"), "--scan-landmarks", str(tmp_path / "scan_lms.json"),
             "--model", str(tmp_path / "model.ply"), "--model-landmarks", str(tmp_path / "model_lms.csv"),
             "-o", str(tmp_path / "T2.json"), "--no-icp")
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "no model landmark" in r.stderr
    assert not (tmp_path / "T2.json").exists()


def test_cli_register_hermite_markers(tmp_path, rng):
    """An EX model with markers as the model landmarks (material points evaluated on the mesh)."""
    from facemorph.io.exformat import write_ex
    from facemorph.mesh import Marker
    from facemorph.mesh.builders import shell_mesh

    mesh = shell_mesh((4, 3, 1))
    mesh.markers = [Marker(f"k{i}", int(e), np.array([a, b, 1.0])) for i, (e, a, b) in
                    enumerate([(0, 0.2, 0.3), (3, 0.8, 0.5), (5, 0.5, 0.5), (8, 0.1, 0.9), (11, 0.7, 0.2), (6, 0.4, 0.6)])]
    write_ex(mesh, tmp_path / "model.exf")
    from facemorph.io.landmarks import evaluate_material_points, marker_points

    pos = evaluate_material_points(mesh, marker_points(mesh))
    G = Transform.from_similarity(1.0, random_rotation(rng, math.radians(15)), np.array([3.0, -4.0, 5.0]))
    from facemorph.io.meshes import surface_arrays

    s = surface_arrays(mesh, "skin", 6)
    write_scan(Scan(G.inverse().apply(s.vertices), faces=s.triangles), tmp_path / "scan.ply")
    write_landmarks({k: G.inverse().apply(v) for k, v in pos.items()}, tmp_path / "scan.csv")
    r = _run("register", "--scan", str(tmp_path / "scan.ply"), "--scan-landmarks", str(tmp_path / "scan.csv"),
             "--model", str(tmp_path / "model.exf"), "-o", str(tmp_path / "T.json"))
    assert r.returncode == 0, r.stderr
    np.testing.assert_allclose(np.array(json.loads((tmp_path / "T.json").read_text())["matrix"]), G.matrix, atol=1e-6)
    # Fewer than three landmarks: exit 2.
    (tmp_path / "two.csv").write_text("k0,1,2,3\nk1,4,5,6\n")
    r = _run("register", "--scan", str(tmp_path / "scan.ply"), "--scan-landmarks", str(tmp_path / "two.csv"),
             "--model", str(tmp_path / "model.exf"), "-o", str(tmp_path / "T3.json"))
    assert r.returncode == 2 and "at least 3" in r.stderr


def test_cli_register_scan_in_metres(tmp_path, rng, capsys):
    """A scan (and its landmarks) in metres: detected, scaled to mm with a warning, registered (in-process)."""
    from facemorph import cli
    from facemorph.io.scans import UnitsWarning

    pts = rng.uniform(-60, 60, size=(400, 3)) * [1, 1.2, 0.5]
    write_scan(Scan(pts), tmp_path / "model.xyz")
    lms = {f"p{i}": pts[i] for i in range(8)}
    write_landmarks(lms, tmp_path / "model.csv")
    G = Transform.from_similarity(1.0, random_rotation(rng, 0.3), np.array([5.0, 0.0, -7.0]))
    write_scan(Scan(G.inverse().apply(pts) / 1000), tmp_path / "scan.xyz")
    write_landmarks({k: G.inverse().apply(v) / 1000 for k, v in lms.items()}, tmp_path / "scan.csv")
    with pytest.warns(UnitsWarning, match="metres"):
        code = cli.main(["register", "--scan", str(tmp_path / "scan.xyz"), "--scan-landmarks", str(tmp_path / "scan.csv"),
                         "--model", str(tmp_path / "model.xyz"), "--model-landmarks", str(tmp_path / "model.csv"),
                         "-o", str(tmp_path / "T.json"), "--no-icp", "--model-units", "mm"])
    assert code == 0, capsys.readouterr().err
    np.testing.assert_allclose(Transform.from_json(tmp_path / "T.json").matrix, G.matrix, atol=1e-8)
    # ICP against a bare point-cloud model (no normals, no faces): a clear error, exit 2.
    code = cli.main(["register", "--scan", str(tmp_path / "scan.xyz"), "--scan-landmarks", str(tmp_path / "scan.csv"),
                     "--model", str(tmp_path / "model.xyz"), "--model-landmarks", str(tmp_path / "model.csv"),
                     "-o", str(tmp_path / "T2.json"), "--model-units", "mm", "--units", "m"])
    err = capsys.readouterr().err
    assert code == 2 and "needs model normals" in err


@pytest.mark.parametrize("kind", ["mesh", "cloud"])
def test_a_scan_landmark_off_the_scan_surface_is_left_out(kind, rng):
    """A landmark is a point of the skin: one 10 mm off the scan's surface (its triangles, or a cloud's local
    plane) is rejected before the similarity and reported with its distance; the others register exactly.
    When more than half are off, the landmarks are not the scan's: refused, the worst named."""
    import trimesh

    from facemorph.scan import surface_distance

    sphere = trimesh.creation.icosphere(subdivisions=4, radius=80.0)
    pts = np.asarray(sphere.vertices)
    scan = Scan(pts, faces=np.asarray(sphere.faces)) if kind == "mesh" else Scan(pts)
    ids = [0, 40, 200, 700, 1500, 2300]
    lms = {f"p{i}": pts[k] for i, k in enumerate(ids)}
    assert float(np.abs(surface_distance(np.stack(list(lms.values())), scan)).max()) < 0.05
    G = Transform.from_similarity(1.1, random_rotation(rng, 0.3), np.array([3.0, -2.0, 5.0]))
    model = {k: G.apply_points(v[None])[0] for k, v in lms.items()}
    moved = dict(lms)
    moved["p3"] = lms["p3"] * (1 + 10.0 / 80.0)  # 10 mm outward, off the sphere
    T = register(scan, moved, model, options=RegistrationOptions(icp=False))
    assert T.rejected == ("p3",) and T.stages["off_surface"]["p3"] == pytest.approx(10.0, abs=0.3)
    np.testing.assert_allclose(T.matrix, G.matrix, atol=1e-8)
    # no surface test without a scan or with surface_tolerance=None: the similarity's own rejection is all
    T2 = register(scan, moved, model, options=RegistrationOptions(icp=False, surface_tolerance=None))
    assert "off_surface" not in T2.stages or not T2.stages["off_surface"]
    far = {k: v * 1.2 for k, v in lms.items()}  # every landmark 16 mm out: another frame or units
    with pytest.raises(LandmarkError, match="from the scan's surface") as e:
        register(scan, far, model, options=RegistrationOptions(icp=False))
    assert "are they this scan's" in str(e.value)
