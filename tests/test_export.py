"""Export to VTK volume grids and triangle surfaces (facemorph.io.meshes)."""

from __future__ import annotations

import sys

import numpy as np
import pytest
import torch

from facemorph import FileFormatError, MeshError, MissingDependencyError
from facemorph.io import meshes
from facemorph.io.meshes import export, surface_arrays, to_pyvista_surface, to_trimesh, to_unstructured_grid
from facemorph.mesh.builders import box_mesh, shell_mesh, structured_mesh

pv = pytest.importorskip("pyvista")
trimesh = pytest.importorskip("trimesh")


def _left_handed_box():
    # Swapping ξ₁ and ξ₂ makes every element left-handed (det J < 0).
    return structured_mesh(lambda s: s[..., [1, 0, 2]] * torch.tensor([2.0, 1.0, 1.0], dtype=s.dtype), (2, 1, 1))


# ---------------------------------------------------------------------------------------------- volume grid
@pytest.mark.parametrize("r", [1, 2, 3])
def test_vtu_cells_and_volume_of_box(r):
    m = box_mesh((2, 3, 1), size=(2.0, 3.0, 0.5))
    g = to_unstructured_grid(m, resolution=r)
    assert g.n_cells == m.n_elements * r**3
    assert g.n_points == m.n_elements * (r + 1) ** 3
    assert set(np.unique(g.celltypes)) == {pv.CellType.HEXAHEDRON}
    sizes = g.compute_cell_sizes(length=False, area=False, volume=True).cell_data["Volume"]
    assert (sizes > 0).all()  # a wrong (Zinc instead of VTK) corner order gives twisted, non-positive cells
    np.testing.assert_allclose(sizes.sum(), float(m.volume()), rtol=1e-12)
    np.testing.assert_allclose(sizes, 3.0 / (m.n_elements * r**3), rtol=1e-12)


def test_vtu_volume_converges_on_a_curved_shell():
    m = shell_mesh((4, 3, 1))
    exact = float(m.volume())
    err = [abs(to_unstructured_grid(m, r).compute_cell_sizes().cell_data["Volume"].sum() - exact) / exact for r in (2, 4)]
    assert err[0] < 0.05 and err[1] < err[0] / 3  # trilinear cells between exact points: second order


def test_vtk_hex_corner_order():
    m = box_mesh((1, 1, 1), size=(1.0, 2.0, 3.0))
    g = to_unstructured_grid(m, resolution=1)
    corners = g.points[g.cells_dict[pv.CellType.HEXAHEDRON][0]]
    vtk_unit = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]])
    np.testing.assert_allclose(corners, vtk_unit * [1.0, 2.0, 3.0], atol=1e-12)
    assert meshes.ZINC_TO_VTK_HEX.tolist() == [0, 1, 3, 2, 4, 5, 7, 6]


def test_vtu_point_data():
    m = box_mesh((2, 1, 1), size=(2.0, 1.0, 1.0))
    per_element = np.array([10.0, 20.0])
    g = to_unstructured_grid(
        m,
        resolution=2,
        point_data={
            "height": lambda el, xi: m.evaluate(el, xi)[:, 2],
            "per_element": per_element,
            "per_point": np.arange(2 * 27),
        },
    )
    pd = g.point_data
    assert pd["xi"].shape == (g.n_points, 3) and pd["xi"].min() == 0 and pd["xi"].max() == 1
    np.testing.assert_array_equal(np.unique(pd["element_id"]), m.element_ids)
    np.testing.assert_allclose(pd["jacobian"], 1.0, rtol=1e-12)  # element 1 × 1 × 1 mm, ξ ∈ [0, 1]³
    np.testing.assert_allclose(pd["height"], g.points[:, 2], atol=1e-12)
    np.testing.assert_array_equal(pd["per_element"], np.repeat(per_element, 27))
    np.testing.assert_array_equal(pd["per_point"], np.arange(54))
    np.testing.assert_array_equal(g.cell_data["element_id"], np.repeat(m.element_ids, 8))
    with pytest.raises(MeshError, match="point_data"):
        to_unstructured_grid(m, point_data={"bad": np.zeros(5)})


def test_vtu_jacobian_matches_mesh_on_a_shell():
    m = shell_mesh((3, 2, 1))
    g = to_unstructured_grid(m, resolution=2)
    el, xi = meshes.volume_sample_points(m, 2)
    np.testing.assert_allclose(g.point_data["jacobian"], m.jacobian(el, xi).numpy(), rtol=1e-12)
    np.testing.assert_allclose(g.points, m.evaluate(el, xi).numpy(), rtol=1e-12)


def test_vtu_of_a_group_and_of_a_surface_mesh():
    m = box_mesh((2, 2, 1))
    g = to_unstructured_grid(m, 1, group="xi1_0")
    assert g.n_cells == 2
    s = structured_mesh(lambda s: torch.stack([s[..., 0], s[..., 1], s[..., 0] * s[..., 1]], -1), (3, 2))
    g2 = to_unstructured_grid(s, 2)
    assert g2.n_cells == 6 * 4 and set(np.unique(g2.celltypes)) == {pv.CellType.QUAD}


def test_dtype_and_device(dtype, device):
    m = box_mesh((2, 1, 1), size=(2.0, 1.0, 1.0), dtype=dtype, device=device)
    g = to_unstructured_grid(m, 2)
    np.testing.assert_allclose(g.compute_cell_sizes().cell_data["Volume"].sum(), 2.0, rtol=1e-5)
    tm = to_trimesh(m, resolution=2)
    assert tm.is_watertight
    np.testing.assert_allclose(tm.volume, 2.0, rtol=1e-5)


# ---------------------------------------------------------------------------------------------- surfaces
@pytest.mark.parametrize("r", [1, 2, 4])
def test_closed_box_surface_is_merged_watertight_and_outward(r):
    m = box_mesh((2, 2, 2), size=(1.0, 2.0, 3.0))
    tm = to_trimesh(m, resolution=r)
    # Each side of the 2x2x2 box is a (2r+1)² grid of vertices; the six sides share edges and corners.
    n = 2 * r
    assert len(tm.vertices) == 2 * (n + 1) ** 2 + 2 * (n + 1) * (n - 1) + 2 * (n - 1) ** 2
    assert tm.is_watertight and tm.is_winding_consistent
    assert tm.volume > 0
    np.testing.assert_allclose(tm.volume, 6.0, rtol=1e-12)
    attrs = tm.vertex_attributes
    assert attrs["xi"].shape == (len(tm.vertices), 3)
    assert set(np.unique(attrs["face"])) == set(range(1, 7))
    # Material coordinates reproduce the vertex positions.
    el = torch.as_tensor(m.element_index(attrs["element_id"]))
    np.testing.assert_allclose(m.evaluate(el, torch.as_tensor(attrs["xi"])).numpy(), tm.vertices, atol=1e-12)


def test_left_handed_elements_still_give_an_outward_surface():
    m = _left_handed_box()
    assert float(m.volume()) < 0
    tm = to_trimesh(m, resolution=2)
    assert tm.is_watertight
    np.testing.assert_allclose(tm.volume, 2.0, rtol=1e-12)


def test_shell_skin_group_and_external_surface():
    m = shell_mesh((4, 3, 1))
    skin = to_trimesh(m, group="skin", resolution=3)
    assert len(skin.vertices) == (4 * 3 + 1) * (3 * 3 + 1)
    assert len(skin.faces) == 4 * 3 * 2 * 9
    assert (skin.vertex_attributes["face"] == 6).all()
    np.testing.assert_allclose(skin.vertex_attributes["xi"][:, 2], 1.0)
    # The skin faces away from the centre (+y outward on the shell of radius 100).
    n = skin.face_normals
    c = skin.triangles_center
    assert (np.einsum("ij,ij->i", n, c / np.linalg.norm(c, axis=1, keepdims=True)) > 0.9).all()
    ext = to_trimesh(m, resolution=4)
    assert ext.is_watertight and ext.volume > 0
    np.testing.assert_allclose(ext.volume, float(m.volume()), rtol=0.01)


def test_pyvista_surface_matches_trimesh():
    m = shell_mesh((3, 2, 1))
    tm = to_trimesh(m, resolution=3)
    poly = to_pyvista_surface(m, resolution=3)
    assert poly.n_points == len(tm.vertices) and poly.n_cells == len(tm.faces)
    np.testing.assert_allclose(poly.points, tm.vertices)
    for k in ("element_id", "face", "xi"):
        np.testing.assert_array_equal(poly.point_data[k], tm.vertex_attributes[k])


def test_surface_arrays_errors():
    m = box_mesh((1, 1, 1))
    with pytest.raises(MeshError, match="no group"):
        surface_arrays(m, group="nope")
    batched = m.with_params(torch.stack([m.params, m.params]))
    with pytest.raises(MeshError, match="batch"):
        to_trimesh(batched)
    with pytest.raises(MeshError, match="batch"):
        to_unstructured_grid(batched)


# ---------------------------------------------------------------------------------------------- files
@pytest.mark.parametrize("suffix", [".vtp", ".ply", ".obj", ".stl"])
def test_export_surface_formats_round_trip(tmp_path, suffix):
    m = box_mesh((1, 1, 1), size=(1.0, 2.0, 3.0))
    path = export(m, tmp_path / f"box{suffix}", resolution=2)
    assert path.exists() and [p.name for p in tmp_path.iterdir()] == [f"box{suffix}"]  # no temp file left
    n_vertices, n_triangles = 8 + 12 + 6, 6 * 8
    if suffix == ".vtp":
        back = pv.read(path)
        assert back.n_points == n_vertices and back.n_cells == n_triangles
        assert set(back.point_data.keys()) >= {"element_id", "face", "xi"}
        closed = trimesh.Trimesh(back.points, back.regular_faces, process=False)
    else:
        closed = trimesh.load(path, force="mesh")
        assert len(closed.vertices) == n_vertices and len(closed.faces) == n_triangles
    assert closed.is_watertight
    assert closed.volume > 0
    np.testing.assert_allclose(closed.volume, 6.0, rtol=1e-5)  # PLY/STL store float32


def test_export_ply_keeps_material_coordinates(tmp_path):
    m = box_mesh((2, 1, 1))
    path = export(m, tmp_path / "box.ply", resolution=2)
    raw = trimesh.load(path, process=False).metadata["_ply_raw"]["vertex"]["data"]
    assert {"element_id", "face", "xi1", "xi2", "xi3"} <= set(raw.dtype.names)
    assert set(np.unique(raw["element_id"])) == {1, 2}
    assert raw["face"].min() >= 1 and raw["face"].max() <= 6


def test_export_vtu_and_group_surface(tmp_path):
    m = shell_mesh((3, 2, 1))
    vtu = export(m, tmp_path / "sub" / "shell.vtu")  # parent folders are made
    g = pv.read(vtu)
    assert g.n_cells == m.n_elements * 8
    assert set(g.point_data.keys()) >= {"element_id", "xi", "jacobian"}
    skin = pv.read(export(m, tmp_path / "skin.vtp", group="skin", resolution=2))
    assert skin.n_points == (3 * 2 + 1) * (2 * 2 + 1)


def test_export_errors(tmp_path):
    m = box_mesh((1, 1, 1))
    with pytest.raises(FileFormatError, match="unsupported"):
        export(m, tmp_path / "box.xyz")
    with pytest.raises(MeshError):
        export(m, tmp_path / "box.stl", group="nope")
    assert list(tmp_path.iterdir()) == []


def test_missing_dependency_message(monkeypatch):
    monkeypatch.setitem(sys.modules, "pyvista", None)  # makes `import pyvista` raise ImportError
    with pytest.raises(MissingDependencyError, match=r"pip install 'facemorph\[vis\]'"):
        to_unstructured_grid(box_mesh((1, 1, 1)))
