"""Scan readers and writers (every format), units, bad input, and Open3D preprocessing."""

from __future__ import annotations

import dataclasses
import struct
import warnings

import numpy as np
import pytest

from facemorph.errors import FacemorphError, FileFormatError
from facemorph.io.scans import SCAN_SUFFIXES, Scan, UnitsWarning, read_scan, write_scan
from facemorph.scan import (
    PreprocessOptions,
    boundary_edges,
    distance_to_boundary,
    preprocess,
    vertex_normals,
)


def grid_mesh(n: int = 21, size: float = 100.0, z=None) -> Scan:
    """A planar (or height-field) square grid [0, size]² triangulated, normals +z-ish."""
    u, v = np.meshgrid(np.linspace(0, size, n), np.linspace(0, size, n))
    pts = np.c_[u.ravel(), v.ravel(), np.zeros(n * n) if z is None else z(u, v).ravel()]
    q = np.arange(n * n).reshape(n, n)
    a, b, c, d = q[:-1, :-1].ravel(), q[:-1, 1:].ravel(), q[1:, :-1].ravel(), q[1:, 1:].ravel()
    faces = np.r_[np.c_[a, b, d], np.c_[a, d, c]]
    return Scan(pts, faces=faces)


@pytest.fixture
def mesh_scan(rng) -> Scan:
    s = grid_mesh(6, 120.0, z=lambda u, v: 10 * np.sin(u / 30))
    n = vertex_normals(s.points, s.faces)
    return s.replace(normals=n, colors=rng.integers(0, 256, size=(s.n_points, 3)) / 255.0)


# ---------------------------------------------------------------------------------------------- round trips
@pytest.mark.parametrize(
    "suffix, binary", [(s, True) for s in SCAN_SUFFIXES] + [(".ply", False), (".pcd", False)],
    ids=[s[1:] for s in SCAN_SUFFIXES] + ["ply-ascii", "pcd-ascii"],
)
def test_write_read_round_trip(tmp_path, mesh_scan, suffix, binary):
    p = write_scan(mesh_scan, tmp_path / f"s{suffix}", binary=binary)
    back = read_scan(p, units="mm")
    assert back.path == str(p) and back.units == "mm"
    keeps = {  # what each format holds
        ".ply": "pncf", ".obj": "pncf", ".off": "pncf", ".stl": "pf", ".xyz": "pnc", ".xyzn": "pn",
        ".xyzrgb": "pc", ".pts": "pc", ".pcd": "pnc",
    }[suffix]
    if suffix == ".stl":  # float32 triangle soup, re-merged: same triangles up to vertex order
        tri_a = np.sort(mesh_scan.points[mesh_scan.faces].reshape(-1, 9).round(3), axis=0)
        tri_b = np.sort(back.points[back.faces].reshape(-1, 9).round(3), axis=0)
        np.testing.assert_allclose(tri_a, tri_b, atol=1e-3)
        assert back.n_points == mesh_scan.n_points
        return
    atol = 1e-12
    np.testing.assert_allclose(back.points, mesh_scan.points, atol=atol)
    if "n" in keeps:
        np.testing.assert_allclose(back.normals, mesh_scan.normals, atol=1e-9)
    else:
        assert back.normals is None
    if "c" in keeps:
        np.testing.assert_allclose(back.colors, mesh_scan.colors, atol=0.5 / 255)
    else:
        assert back.colors is None
    if "f" in keeps:
        np.testing.assert_array_equal(back.faces, mesh_scan.faces)
    else:
        assert back.faces is None


def test_point_cloud_ply_and_stl_refused_for_clouds(tmp_path, rng):
    cloud = Scan(rng.normal(size=(50, 3)) * 40)
    back = read_scan(write_scan(cloud, tmp_path / "c.ply"), units="mm")
    assert back.faces is None and np.allclose(back.points, cloud.points)
    with pytest.raises(FileFormatError, match="point cloud"):
        write_scan(cloud, tmp_path / "c.stl")


# ---------------------------------------------------------------------------------------------- hand-written files
def test_parse_obj_with_colours_polygons_and_normals(tmp_path):
    p = tmp_path / "a.obj"
    p.write_text(
        "# a quad and a triangle\nmtllib x.mtl\nv 0 0 0 1 0 0\nv 100 0 0 0 1 0\nv 100 100 0 0 0 1\nv 0 100 0 1 1 1\n"
        "vt 0 0\nvn 0 0 1\nf 1/1/1 2/1/1 3/1/1 4/1/1\nf -4//1 -2//1 -1//1\n"
    )
    s = read_scan(p)
    assert s.n_points == 4 and s.faces.tolist() == [[0, 1, 2], [0, 2, 3], [0, 2, 3]]
    np.testing.assert_allclose(s.colors[1], [0, 1, 0])
    np.testing.assert_allclose(s.normals, np.tile([0, 0, 1.0], (4, 1)))
    p.write_text("v 0 0 0\nv 1 x 0\n")
    with pytest.raises(FileFormatError, match=r"a\.obj:2"):
        read_scan(p)
    p.write_text("v 0 0 0\nf 1 2 3\n")
    with pytest.raises(FileFormatError, match=r"a\.obj:2: face refers"):
        read_scan(p)


def test_parse_off_variants(tmp_path):
    p = tmp_path / "a.off"
    p.write_text("COFF\n# comment\n4 2 0\n0 0 0 255 0 0 255\n90 0 0 0 255 0 255\n90 90 0 0 0 255 255\n0 90 0 9 9 9 255\n"
                 "3 0 1 2\n3 0 2 4\n")
    with pytest.raises(FileFormatError, match=r"a\.off:9: face refers to a vertex outside"):
        read_scan(p)
    p.write_text("COFF\n4 2 0\n0 0 0 255 0 0 255\n90 0 0 0 255 0 255\n90 90 0 0 0 255 255\n0 90 0 9 9 9 255\n"
                 "3 0 1 2\n3 0 2 3\n")
    s = read_scan(p)
    assert s.faces.tolist() == [[0, 1, 2], [0, 2, 3]] and np.allclose(s.colors[0], [1, 0, 0])
    p.write_text("OFF 3 1 0\n0 0 0\n50 0 0\n0 50 0\n3 0 1 2\n")
    assert read_scan(p).n_points == 3
    p.write_text("PLY\n")
    with pytest.raises(FileFormatError, match="not an OFF file"):
        read_scan(p)


def test_parse_xyz_pts_pcd(tmp_path):
    (tmp_path / "n.xyz").write_text("0 0 0 0 0 1\n10 0 0 0 1 0\n0 20 30 1 0 0\n")
    s = read_scan(tmp_path / "n.xyz")
    assert s.normals is not None and s.colors is None
    (tmp_path / "c.xyz").write_text("0 0 0 255 0 0\n10 0 0 0 128 0\n0 20 30 0 0 255\n")
    s = read_scan(tmp_path / "c.xyz")
    assert s.normals is None and np.allclose(s.colors[0], [1, 0, 0])
    (tmp_path / "a.pts").write_text("3\n0 0 0 0.5 255 0 0\n10 0 0 0.5 0 255 0\n0 20 30 0.5 0 0 255\n")
    s = read_scan(tmp_path / "a.pts")
    assert s.n_points == 3 and np.allclose(s.colors[2], [0, 0, 1])
    (tmp_path / "b.pts").write_text("5\n0 0 0\n1 1 1\n")
    with pytest.raises(FileFormatError, match="says 5 points"):
        read_scan(tmp_path / "b.pts")
    (tmp_path / "lm.pts").write_text("version: 1\nn_points: 2\n{\n1 2\n3 4\n}\n")
    with pytest.raises(FileFormatError, match="landmark"):
        read_scan(tmp_path / "lm.pts")
    # PCD ASCII with a PCL-packed float rgb, and binary.
    rgb = struct.unpack("<f", struct.pack("<I", (10 << 16) | (20 << 8) | 30))[0]
    (tmp_path / "a.pcd").write_text(
        "# .PCD v0.7\nVERSION 0.7\nFIELDS x y z rgb\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\nWIDTH 2\nHEIGHT 1\n"
        f"VIEWPOINT 0 0 0 1 0 0 0\nPOINTS 2\nDATA ascii\n1 2 3 {rgb!r}\n40 50 60 {rgb!r}\n"
    )
    s = read_scan(tmp_path / "a.pcd")
    np.testing.assert_allclose(s.points, [[1, 2, 3], [40, 50, 60]])
    np.testing.assert_allclose(s.colors[0] * 255, [10, 20, 30])
    head = b"VERSION 0.7\nFIELDS x y z normal_x normal_y normal_z\nSIZE 4 4 4 4 4 4\nTYPE F F F F F F\nCOUNT 1 1 1 1 1 1\nWIDTH 2\nHEIGHT 1\nPOINTS 2\nDATA binary\n"
    data = np.array([[0, 0, 0, 0, 0, 1], [30, 40, 50, 1, 0, 0]], dtype="<f4").tobytes()
    (tmp_path / "b.pcd").write_bytes(head + data)
    s = read_scan(tmp_path / "b.pcd")
    assert np.allclose(s.points[1], [30, 40, 50]) and np.allclose(s.normals[1], [1, 0, 0])
    (tmp_path / "c.pcd").write_bytes(head + data[:10])
    with pytest.raises(FileFormatError, match="too short"):
        read_scan(tmp_path / "c.pcd")


def test_binary_compressed_pcd_through_open3d(tmp_path, rng):
    import open3d as o3d

    pts = rng.normal(size=(30, 3)) * 50
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    o3d.io.write_point_cloud(str(tmp_path / "z.pcd"), pc, write_ascii=False, compressed=True)
    assert b"binary_compressed" in (tmp_path / "z.pcd").read_bytes()[:400]
    np.testing.assert_allclose(read_scan(tmp_path / "z.pcd", units="mm").points, pts, atol=1e-4)


def test_ascii_ply_and_stl_written_by_hand(tmp_path):
    (tmp_path / "a.ply").write_text(
        "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nelement face 1\n"
        "property list uchar int vertex_indices\nend_header\n0 0 0 255 0 0\n80 0 0 0 255 0\n0 80 0 0 0 255\n3 0 1 2\n"
    )
    s = read_scan(tmp_path / "a.ply")
    assert s.faces.tolist() == [[0, 1, 2]] and np.allclose(s.colors[1], [0, 1, 0])
    (tmp_path / "a.stl").write_text(
        "solid t\nfacet normal 0 0 1\nouter loop\nvertex 0 0 0\nvertex 80 0 0\nvertex 0 80 0\nendloop\nendfacet\n"
        "facet normal 0 0 1\nouter loop\nvertex 80 0 0\nvertex 80 80 0\nvertex 0 80 0\nendloop\nendfacet\nendsolid t\n"
    )
    s = read_scan(tmp_path / "a.stl")
    assert s.n_points == 4 and len(s.faces) == 2 and len(boundary_edges(s.faces)) == 4


# ---------------------------------------------------------------------------------------------- bad input, units
def test_empty_scan(tmp_path):
    (tmp_path / "e.xyz").write_text("# nothing\n")
    with pytest.raises(FileFormatError, match=r"e\.xyz.*no points"):
        read_scan(tmp_path / "e.xyz")
    (tmp_path / "e.obj").write_text("")
    with pytest.raises(FileFormatError, match="no points"):
        read_scan(tmp_path / "e.obj")


def test_nan_points(tmp_path):
    (tmp_path / "n.xyz").write_text("0 0 0\nnan 1 2\n3 4 5\n")
    with pytest.raises(FileFormatError, match=r"n\.xyz: 1 point\(s\) have NaN.*index 1"):
        read_scan(tmp_path / "n.xyz")


def test_scan_in_metres_is_scaled_with_a_warning(tmp_path, rng):
    pts = rng.uniform(-0.1, 0.1, size=(100, 3))  # a 20 cm head in metres
    write_scan(Scan(pts), tmp_path / "m.ply")
    with pytest.warns(UnitsWarning, match=r"looks like metres; scaled by 1000 to millimetres"):
        s = read_scan(tmp_path / "m.ply")
    assert s.units == "m" and s.scale == 1000.0
    np.testing.assert_allclose(s.points, pts * 1000)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert read_scan(tmp_path / "m.ply", units="m").units == "m"  # declared: no warning
        np.testing.assert_allclose(read_scan(tmp_path / "m.ply", units="mm").points, pts)
    write_scan(Scan(pts * 1e6), tmp_path / "u.ply")
    with pytest.warns(UnitsWarning, match="micrometres"):
        assert read_scan(tmp_path / "u.ply").units == "um"
    with pytest.raises(FacemorphError, match="unknown units"):
        read_scan(tmp_path / "u.ply", units="inch")


def test_unsupported_and_missing(tmp_path):
    (tmp_path / "a.vrml").write_text("x")
    with pytest.raises(FileFormatError, match="unsupported scan format"):
        read_scan(tmp_path / "a.vrml")
    with pytest.raises(FileNotFoundError):
        read_scan(tmp_path / "nope.ply")
    (tmp_path / "bad.ply").write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 5\nproperty float x\nend_header\n\x00")
    with pytest.raises(FileFormatError, match=r"bad\.ply"):
        read_scan(tmp_path / "bad.ply")


# ---------------------------------------------------------------------------------------------- preprocessing
def test_crops_and_report():
    s = grid_mesh(21, 100.0)
    lm = {"a": np.array([0.0, 0, 0]), "b": np.array([100.0, 100, 0])}
    out, rep = preprocess(
        s,
        PreprocessOptions(crop_box=((10, 10, -1), (90, 90, 1)), crop_sphere=((50, 50, 0), 45.0), landmark_radius=50.0,
                          normals=False),
        landmarks=lm,
    )
    assert [r.step for r in rep] == ["crop_box", "crop_sphere", "crop_landmarks"]
    assert rep[0].points_in == 441 and rep[0].points_out == 17 * 17
    assert all(r.points_out == r2.points_in for r, r2 in zip(rep, rep[1:]))
    p = out.points
    assert (np.linalg.norm(p - [50, 50, 0], axis=1) <= 45).all()
    assert (np.minimum(np.linalg.norm(p - lm["a"], axis=1), np.linalg.norm(p - lm["b"], axis=1)) <= 50).all()
    assert out.is_mesh and out.faces.max() < out.n_points
    with pytest.raises(FacemorphError, match="removed every point"):
        preprocess(s, PreprocessOptions(crop_sphere=((500, 0, 0), 1.0)))
    with pytest.raises(FacemorphError, match="needs landmarks"):
        preprocess(s, PreprocessOptions(landmark_radius=5.0))


def test_boundary_removal_mesh_is_exact():
    s = grid_mesh(26, 100.0)  # spacing 4 mm
    d = distance_to_boundary(s.points, s.faces, 50.0)
    x, y = s.points[:, 0], s.points[:, 1]
    exact = np.minimum.reduce([x, y, 100 - x, 100 - y])
    np.testing.assert_allclose(d, exact, atol=1e-12)
    # A point off the surface, nearest a boundary edge's interior: point-to-segment, not point-to-vertex.
    q = np.array([[102.0, 50.0, 3.0]])
    pts = np.r_[s.points, q]
    np.testing.assert_allclose(distance_to_boundary(pts, s.faces, 50.0)[-1], np.hypot(2, 3), atol=1e-12)
    out, rep = preprocess(s, PreprocessOptions(boundary_distance=10.0, normals=False))
    assert rep[0].points_out == (exact > 10).sum() and "100 boundary edges" in rep[0].detail
    assert out.points[:, :2].min() > 10 and out.points[:, :2].max() < 90


def test_boundary_removal_point_cloud(rng):
    s = grid_mesh(41, 100.0)
    cloud = Scan(s.points + rng.normal(scale=0.01, size=s.points.shape))
    out, rep = preprocess(cloud, PreprocessOptions(boundary_distance=6.0, boundary_radius=6.0, normals=True,
                                                   normal_radius=6.0, orient="viewpoint", viewpoint=(50, 50, 100)))
    print("\n" + "\n".join(map(str, rep)))
    p = out.points[:, :2]
    edge = np.minimum.reduce([p[:, 0], p[:, 1], 100 - p[:, 0], 100 - p[:, 1]])
    assert edge.min() > 5.0  # nothing within ~6 mm of the rim survives
    assert rep[0].points_out > 0.5 * rep[0].points_in  # but the interior does
    assert (out.normals[:, 2] > 0.99).all()  # towards the viewpoint above the plane


def test_voxel_and_outliers(rng):
    base = rng.uniform(0, 100, size=(4000, 3)) * [1, 1, 0.05]
    far = rng.uniform(300, 400, size=(8, 3))
    s = Scan(np.r_[base, far], colors=np.full((4008, 3), 0.25))
    out, rep = preprocess(s, PreprocessOptions(statistical_neighbors=20, statistical_std_ratio=2.0, normals=False))
    assert rep[0].points_in == 4008 and np.linalg.norm(out.points, axis=1).max() < 200
    out, rep = preprocess(s, PreprocessOptions(radius_min_points=3, radius_radius=8.0, normals=False))
    assert rep[0].points_out <= 4000 and (out.points < 200).all()
    assert out.colors.shape == (out.n_points, 3)
    out, rep = preprocess(s, PreprocessOptions(voxel_size=10.0, normals=False))
    assert rep[0].points_out < 200 and out.colors is not None


def test_normals_outward_on_a_sphere(rng):
    d = rng.normal(size=(3000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    cloud = Scan(80 * d * [1.0, 1.2, 0.9] + [10, -20, 300])  # an ellipsoid (a sphere trips Open3D's Qhull step)
    d = d * [1 / 1.0, 1 / 1.2, 1 / 0.9]  # the ellipsoid's normal directions
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    for orient in ("centroid", "tangent"):
        out, rep = preprocess(cloud, PreprocessOptions(normal_radius=15.0, orient=orient))
        assert rep[-1].step == "normals" and ("centroid" if orient == "centroid" else "tangent") in rep[-1].detail
        cos = np.einsum("ij,ij->i", out.normals, d)
        assert cos.min() > 0.95, (orient, cos.min())
    # A mesh keeps its winding: flipping all triangles flips the (then re-flipped outward) normals.
    import trimesh

    sph = trimesh.creation.icosphere(3, radius=80.0)
    m = Scan(np.asarray(sph.vertices), faces=np.asarray(sph.faces)[:, ::-1])
    out, rep = preprocess(m, PreprocessOptions())
    assert "winding" in rep[-1].detail
    assert (np.einsum("ij,ij->i", out.normals, out.points) > 0).all()


def test_options_are_frozen_and_checked():
    o = PreprocessOptions()
    with pytest.raises(dataclasses.FrozenInstanceError):
        o.voxel_size = 1.0  # type: ignore[misc]
    with pytest.raises(FacemorphError, match="orient"):
        PreprocessOptions(orient="inward")
    with pytest.raises(FacemorphError, match="positive"):
        PreprocessOptions(voxel_size=0.0)


def test_scan_select_and_repr(mesh_scan):
    keep = mesh_scan.points[:, 0] < 60
    sub = mesh_scan.select(keep)
    assert sub.n_points == keep.sum() and sub.normals.shape == (sub.n_points, 3)
    assert sub.faces.max() < sub.n_points
    assert "triangles" in repr(sub)
    with pytest.raises(FacemorphError, match=r"\(N, 3\)"):
        Scan(np.zeros((3, 2)))
