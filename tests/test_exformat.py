"""Zinc EX files (:mod:`facemorph.io.exformat`), checked against cmlibs-zinc itself.

Meshes come from scaffoldmaker (generated here, written by Zinc into ``tmp_path``; nothing generated is
committed). facemorph must evaluate what Zinc evaluates, Zinc must read what facemorph writes, and
read → write → read must be exact.

Volumes: Zinc's ``FieldMeshIntegral`` caps Gaussian quadrature at 4 points per axis (``fieldmeshoperators.h``),
which is *not* exact for a tricubic det J (degree 8 per direction). So the exact reference is the
determinant-based integral: Zinc's own det(∂x/∂ξ) evaluated at the 5-point Gauss points; Zinc's mesh
integral is compared with facemorph's 4-point rule, which must agree to rounding.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("cmlibs.zinc")  # guards only: both are installed in the project's environment
pytest.importorskip("scaffoldmaker")

from cmlibs.zinc.context import Context  # noqa: E402
from cmlibs.zinc.element import Element, Elementbasis  # noqa: E402
from cmlibs.zinc.field import Field  # noqa: E402
from cmlibs.zinc.result import RESULT_OK  # noqa: E402

from facemorph.errors import FileFormatError, MeshError  # noqa: E402
from facemorph.io.exformat import read_ex, write_ex  # noqa: E402
from facemorph.mesh import (  # noqa: E402
    FACE_NAMES,
    HermiteMesh,
    Marker,
    MeshGroup,
    face_xi,
    hermite,  # noqa: E402
)
from facemorph.mesh.builders import box_mesh, shell_map, shell_mesh, structured_mesh  # noqa: E402

N_POINTS = 1000


# ====================================================================== Zinc helpers
def zinc_read(*paths: Path):
    """A Zinc context and region holding the given files (read in order); fails with Zinc's messages."""
    ctx = Context("facemorph-test")
    region = ctx.getDefaultRegion()
    for p in paths:
        if region.readFile(str(p)) != RESULT_OK:
            log = ctx.getLogger()
            msgs = [log.getMessageTextAtIndex(i) for i in range(1, log.getNumberOfMessages() + 1)]
            pytest.fail(f"Zinc could not read {p}: {msgs}")
    return ctx, region


def zinc_evaluate(region, dim: int, element_ids, xi: np.ndarray) -> np.ndarray:
    """Zinc's ``coordinates`` at (element identifier, ξ) points: ``(N, 3)``."""
    fm = region.getFieldmodule()
    coords = fm.findFieldByName("coordinates")
    mesh = fm.findMeshByDimension(dim)
    cache = fm.createFieldcache()
    out = np.empty((len(xi), 3))
    for i, (eid, x) in enumerate(zip(element_ids, xi)):
        assert cache.setMeshLocation(mesh.findElementByIdentifier(int(eid)), x.tolist()) == RESULT_OK
        result, out[i] = coords.evaluateReal(cache, 3)
        assert result == RESULT_OK
    return out


def zinc_det_volume(region, element_ids, n: int = 5) -> float:
    """Σ_e Σ_g w_g det(∂x/∂ξ) with Zinc's det J at an ``n``-point tensor Gauss rule (exact for n = 5)."""
    fm = region.getFieldmodule()
    det = fm.createFieldDeterminant(fm.createFieldGradient(fm.findFieldByName("coordinates"), fm.findFieldByName("xi")))
    mesh = fm.findMeshByDimension(3)
    cache = fm.createFieldcache()
    pts, w = hermite.gauss_rule(3, n)
    total = 0.0
    for eid in element_ids:
        el = mesh.findElementByIdentifier(int(eid))
        for p, wt in zip(pts.tolist(), w.tolist()):
            cache.setMeshLocation(el, p)
            result, d = det.evaluateReal(cache, 1)
            assert result == RESULT_OK
            total += wt * d
    return total


def zinc_mesh_integral(region, dim: int) -> float:
    """Zinc's FieldMeshIntegral of 1 (volume or area) with its maximum Gauss rule, 4 points per axis."""
    fm = region.getFieldmodule()
    integral = fm.createFieldMeshIntegral(
        fm.createFieldConstant(1.0), fm.findFieldByName("coordinates"), fm.findMeshByDimension(dim)
    )
    integral.setNumbersOfPoints(4)
    integral.setElementQuadratureRule(Element.QUADRATURE_RULE_GAUSSIAN)
    result, value = integral.evaluateReal(fm.createFieldcache(), 1)
    assert result == RESULT_OK
    return value


def zinc_group(region, name: str) -> dict[str, int]:
    """Sizes of a Zinc group: elements of the top mesh, faces (2-D elements) and nodes."""
    fm = region.getFieldmodule()
    group = fm.findFieldByName(name).castGroup()
    assert group.isValid(), f"no group {name!r} in Zinc"
    sizes = {}
    for key, dim in (("mesh3d", 3), ("mesh2d", 2)):
        mg = group.getMeshGroup(fm.findMeshByDimension(dim))
        sizes[key] = mg.getSize() if mg.isValid() else 0
    ng = group.getNodesetGroup(fm.findNodesetByFieldDomainType(Field.DOMAIN_TYPE_NODES))
    sizes["nodes"] = ng.getSize() if ng.isValid() else 0
    return sizes


def assert_groups_in_zinc(mesh: HermiteMesh, region) -> None:
    """Every group arrives in Zinc with its elements, nodes and faces (each row: the parent's face f)."""
    fm = region.getFieldmodule()
    parents = fm.findMeshByDimension(mesh.dim)
    for name, g in mesh.groups.items():
        sizes = zinc_group(region, name)
        assert (sizes[f"mesh{mesh.dim}d"], sizes["nodes"]) == (len(g.elements), len(g.nodes)), name
        if mesh.dim == 3:
            zinc_faces = fm.findFieldByName(name).castGroup().getMeshGroup(fm.findMeshByDimension(2))
            ids = set()
            for e, f in g.faces.tolist():
                face = parents.findElementByIdentifier(int(mesh.element_ids[e])).getFaceElement(f)
                assert zinc_faces.containsElement(face), (name, e, f)
                ids.add(face.getIdentifier())
            assert sizes["mesh2d"] == len(ids), name


def random_points(mesh: HermiteMesh, rng: np.random.Generator, n: int = N_POINTS):
    el = rng.integers(0, mesh.n_elements, n)
    xi = rng.random((n, mesh.dim))
    return el, xi


def facemorph_evaluate(mesh: HermiteMesh, el, xi) -> np.ndarray:
    return mesh.evaluate(torch.as_tensor(el), torch.as_tensor(xi, dtype=mesh.dtype)).detach().numpy()


def assert_matches_zinc(mesh: HermiteMesh, region, rng, check_volume: bool = True) -> None:
    """facemorph evaluates Zinc's coordinates at random points (1e-10 mm) and has Zinc's volume (1e-8)."""
    el, xi = random_points(mesh, rng)
    ours = facemorph_evaluate(mesh, el, xi)
    theirs = zinc_evaluate(region, mesh.dim, mesh.element_ids[el], xi)
    np.testing.assert_allclose(ours, theirs, rtol=0, atol=1e-10)
    # Zinc's 4-point mesh integral is the same rule as facemorph's order 4: equal to rounding.
    np.testing.assert_allclose(float(mesh.volume(order=4)), zinc_mesh_integral(region, mesh.dim), rtol=1e-12)
    if check_volume and mesh.dim == 3:
        np.testing.assert_allclose(float(mesh.volume()), zinc_det_volume(region, mesh.element_ids), rtol=1e-8)


def assert_same_mesh(a: HermiteMesh, b: HermiteMesh) -> None:
    """Exact equality of parameters, DOF map, topology, groups, markers and data points."""
    assert a.basis == b.basis
    assert torch.equal(a.params, b.params)
    assert torch.equal(a.dof_index, b.dof_index)
    assert torch.equal(a.dof_coef, b.dof_coef)
    for name in ("element_nodes", "node_ids", "element_ids", "param_node", "param_label", "param_version"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    assert sorted(a.groups) == sorted(b.groups)
    for name, g in a.groups.items():
        h = b.groups[name]
        for part in ("elements", "faces", "nodes"):
            np.testing.assert_array_equal(getattr(g, part), getattr(h, part), err_msg=f"{name}.{part}")
    assert [(m.name, m.element) for m in a.markers] == [(m.name, m.element) for m in b.markers]
    for m, n in zip(a.markers, b.markers):
        np.testing.assert_array_equal(m.xi, n.xi)
    if a.datapoints is None:
        assert b.datapoints is None
    else:
        np.testing.assert_array_equal(a.datapoints, b.datapoints)
        np.testing.assert_array_equal(a.datapoint_ids, b.datapoint_ids)


# ====================================================================== scaffoldmaker meshes
def _generate(name: str, folder: Path) -> Path:
    """Generate a scaffoldmaker mesh with Zinc and write it as EX 3 (what users' files look like)."""
    ctx = Context(name)
    region = ctx.getDefaultRegion()
    if name in ("box", "box_cross"):
        from scaffoldmaker.meshtypes.meshtype_3d_box1 import MeshType_3d_box1 as T

        options = T.getDefaultOptions()
        options.update({"Number of elements 1": 3, "Number of elements 2": 2, "Number of elements 3": 2,
                        "Use cross derivatives": name == "box_cross"})
        T.generateBaseMesh(region, options)
    elif name == "sphereshell":
        from scaffoldmaker.meshtypes.meshtype_3d_sphereshell1 import MeshType_3d_sphereshell1 as T

        T.generateBaseMesh(region, T.getDefaultOptions())
    elif name == "boxnetwork":
        from scaffoldmaker.meshtypes.meshtype_3d_boxnetwork1 import MeshType_3d_boxnetwork1 as T
        from scaffoldmaker.scaffoldpackage import ScaffoldPackage

        ScaffoldPackage(T, {"scaffoldSettings": T.getDefaultOptions("Bifurcation")}).generate(region)
    elif name == "sphere2d":
        from scaffoldmaker.meshtypes.meshtype_2d_sphere1 import MeshType_2d_sphere1 as T

        T.generateBaseMesh(region, T.getDefaultOptions())
    else:  # pragma: no cover
        raise KeyError(name)
    path = folder / f"{name}.exf"
    assert region.writeFile(str(path)) == RESULT_OK
    return path


@pytest.fixture(scope="module")
def scaffold_dir(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("scaffolds")
    for name in ("box_cross", "box", "sphereshell", "boxnetwork", "sphere2d"):
        _generate(name, folder)
    return folder


@pytest.fixture(scope="module")
def annotated(tmp_path_factory) -> Path:
    """A scaffoldmaker box written by Zinc with faces, groups (elements, faces, nodes), a marker and data points."""
    from scaffoldmaker.meshtypes.meshtype_3d_box1 import MeshType_3d_box1 as T

    ctx = Context("annotated")
    region = ctx.getDefaultRegion()
    options = T.getDefaultOptions()
    options.update({"Number of elements 1": 3, "Number of elements 2": 2, "Number of elements 3": 1})
    T.generateBaseMesh(region, options)
    fm = region.getFieldmodule()
    fm.beginChange()
    fm.defineAllFaces()
    mesh3d, mesh2d = fm.findMeshByDimension(3), fm.findMeshByDimension(2)
    nodes = fm.findNodesetByFieldDomainType(Field.DOMAIN_TYPE_NODES)

    def group(name):
        g = fm.createFieldGroup()
        g.setName(name)
        g.setManaged(True)
        return g

    skin = group("skin")  # the top faces (ξ3 = 1) of every element, with their nodes, as Zinc's users make them
    skin.setSubelementHandlingMode(skin.SUBELEMENT_HANDLING_MODE_FULL)
    skin_faces = skin.createMeshGroup(mesh2d)
    for eid in range(1, 7):
        skin_faces.addElement(mesh3d.findElementByIdentifier(eid).getFaceElement(6))
    left = group("left").createMeshGroup(mesh3d)
    for eid in (1, 4):
        left.addElement(mesh3d.findElementByIdentifier(eid))
    septum = group("septum")  # an interior face: both parents' sides
    septum.createMeshGroup(mesh2d).addElement(mesh3d.findElementByIdentifier(1).getFaceElement(2))
    pins = group("pins").createNodesetGroup(nodes)
    for nid in (1, 5):
        pins.addNode(nodes.findNodeByIdentifier(nid))
    location = fm.createFieldStoredMeshLocation(mesh3d)
    location.setName("marker_location")
    location.setManaged(True)
    label = fm.createFieldStoredString()
    label.setName("marker_name")
    label.setManaged(True)
    template = nodes.createNodetemplate()
    template.defineField(location)
    template.defineField(label)
    cache = fm.createFieldcache()
    marker_group = group("marker").createNodesetGroup(nodes)
    for i, (name, eid, xi) in enumerate([("nose tip", 2, [0.25, 0.5, 0.75]), ("chin \"pogonion\"", 5, [0.1, 0.9, 0.3])]):
        node = nodes.createNode(1001 + i, template)
        marker_group.addNode(node)
        cache.setNode(node)
        label.assignString(cache, name)
        location.assignMeshLocation(cache, mesh3d.findElementByIdentifier(eid), xi)
    coordinates = fm.findFieldByName("coordinates")
    datapoints = fm.findNodesetByFieldDomainType(Field.DOMAIN_TYPE_DATAPOINTS)
    dtemplate = datapoints.createNodetemplate()
    dtemplate.defineField(coordinates)
    for i in range(3):
        cache.setNode(datapoints.createNode(11 + i, dtemplate))
        coordinates.assignReal(cache, [0.1 * i, 0.2, 0.3 + 1e-3 * i])
    fm.endChange()
    path = tmp_path_factory.mktemp("annotated") / "annotated.exf"
    assert region.writeFile(str(path)) == RESULT_OK
    return path


SCAFFOLDS = ["box_cross", "box", "sphereshell", "boxnetwork", "sphere2d"]


@pytest.mark.parametrize("name", SCAFFOLDS)
def test_scaffoldmaker_mesh_matches_zinc(scaffold_dir, name, rng):
    path = scaffold_dir / f"{name}.exf"
    mesh = read_ex(path)
    _, region = zinc_read(path)
    assert mesh.n_elements == region.getFieldmodule().findMeshByDimension(mesh.dim).getSize()
    assert_matches_zinc(mesh, region, rng)
    # What each mesh exercises in the one DOF map.
    zero_rows = (mesh.dof_coef == 0).all(-1)
    if name == "box_cross":
        assert mesh.n_params == 8 * mesh.n_nodes and not bool(zero_rows.any())
    if name == "box":  # no cross derivatives: 4 labels stored, the cross-derivative DOFs map to zero
        assert mesh.n_params == 4 * mesh.n_nodes
        assert set(mesh.param_label.tolist()) == {0, 1, 2, 4}
        assert bool(zero_rows[:, [n * 8 + k for n in range(8) for k in (3, 5, 6, 7)]].all())
    if name == "sphereshell":  # apex elements: general maps d/ds1+d/ds2 with scale factors
        assert mesh.dof_index.shape[-1] >= 2
        assert bool(((mesh.dof_coef != 0) & (mesh.dof_coef != 1)).any())
        assert mesh.volume() > 0
    if name == "boxnetwork":  # versions d/ds1(2), 3-term maps, a mixed Hermite/Lagrange basis
        assert mesh.basis == ("hermite", "linear", "linear")
        assert mesh.param_version.max() >= 2 and mesh.dof_index.shape[-1] >= 3
    if name == "sphere2d":
        assert mesh.dim == 2 and mesh.basis == ("hermite", "hermite")


@pytest.mark.parametrize("name", SCAFFOLDS)
def test_written_file_read_by_zinc_and_round_trip(scaffold_dir, tmp_path, name, rng):
    mesh = read_ex(scaffold_dir / f"{name}.exf")
    out = tmp_path / f"{name}-facemorph.exf"
    write_ex(mesh, out)
    _, region = zinc_read(out)
    assert_matches_zinc(mesh, region, rng)
    again = read_ex(out)
    assert_same_mesh(mesh, again)
    write_ex(again, tmp_path / "again.exf")
    assert (tmp_path / "again.exf").read_text() == out.read_text()


def test_annotated_groups_markers_datapoints(annotated, tmp_path, rng):
    mesh = read_ex(annotated)
    _, zregion = zinc_read(annotated)
    assert_matches_zinc(mesh, zregion, rng)
    # Faces of a group are (parent element index, face number) through the parents' Faces lists.
    skin = mesh.groups["skin"]
    np.testing.assert_array_equal(skin.faces, np.stack([np.arange(6), np.full(6, 6)], 1))
    assert len(skin.nodes) == zinc_group(zregion, "skin")["nodes"] == 12
    np.testing.assert_array_equal(mesh.groups["left"].elements, [0, 3])
    np.testing.assert_array_equal(mesh.groups["septum"].faces, [[0, 2], [1, 1]])  # both sides of an interior face
    np.testing.assert_array_equal(mesh.node_ids[mesh.groups["pins"].nodes], [1, 5])
    assert "marker" not in mesh.groups  # it holds only marker nodes, which are not mesh nodes
    assert [(m.name, m.element) for m in mesh.markers] == [("nose tip", 1), ('chin "pogonion"', 4)]
    np.testing.assert_array_equal(mesh.markers[1].xi, [0.1, 0.9, 0.3])
    np.testing.assert_allclose(mesh.datapoints, [[0.0, 0.2, 0.3], [0.1, 0.2, 0.301], [0.2, 0.2, 0.302]], rtol=0, atol=1e-15)
    np.testing.assert_array_equal(mesh.datapoint_ids, [11, 12, 13])

    out = tmp_path / "annotated-facemorph.exf"
    write_ex(mesh, out)
    _, region = zinc_read(out)
    assert_matches_zinc(mesh, region, rng)
    assert_groups_in_zinc(mesh, region)
    # Markers arrive in Zinc as marker nodes.
    fm = region.getFieldmodule()
    location = fm.findFieldByName("marker_location").castStoredMeshLocation()
    label = fm.findFieldByName("marker_name")
    marker_nodes = fm.findFieldByName("marker").castGroup().getNodesetGroup(fm.findNodesetByName("nodes"))
    assert marker_nodes.getSize() == len(mesh.markers)
    cache = fm.createFieldcache()
    it = marker_nodes.createNodeiterator()
    for m in mesh.markers:
        cache.setNode(it.next())
        element, xi = location.evaluateMeshLocation(cache, 3)
        assert label.evaluateString(cache) == m.name
        assert element.getIdentifier() == mesh.element_ids[m.element]
        np.testing.assert_array_equal(xi, m.xi)
    assert fm.findNodesetByFieldDomainType(Field.DOMAIN_TYPE_DATAPOINTS).getSize() == 3
    assert_same_mesh(mesh, read_ex(out))


# ====================================================================== faces
def test_face_numbering_matches_zinc(tmp_path):
    """docs/design.md#mesh-conventions: face f of an element's Faces list is 1: ξ1=0, 2: ξ1=1, 3: ξ2=0, 4: ξ2=1, 5: ξ3=0, 6: ξ3=1."""
    mesh = structured_mesh(shell_map(radius=50.0, thickness=10.0), (1, 1, 1))  # one curved element
    mesh.groups = {}  # no faces in the file: Zinc makes and numbers its own
    path = tmp_path / "one.exf"
    write_ex(mesh, path)
    _, region = zinc_read(path)
    fm = region.getFieldmodule()
    fm.defineAllFaces()  # Zinc's own faces, numbered by Zinc
    parent = fm.findMeshByDimension(3).findElementByIdentifier(1)
    coords = fm.findFieldByName("coordinates")
    cache = fm.createFieldcache()
    uv = torch.tensor([[0.5, 0.5], [0, 0], [1, 0], [0, 1], [1, 1]], dtype=torch.float64)
    for f in range(1, 7):
        face = parent.getFaceElement(f)
        assert face.isValid()
        zinc_pts = []
        for p in uv.tolist():
            cache.setMeshLocation(face, p)
            zinc_pts.append(coords.evaluateReal(cache, 3)[1])
        ours = mesh.evaluate(torch.zeros(5, dtype=torch.long), face_xi(f, uv)).numpy()
        # The face's own ξ may be oriented differently from the parent's: the centre is the same point and
        # the corners the same set.
        np.testing.assert_allclose(ours[0], zinc_pts[0], rtol=0, atol=1e-10, err_msg=FACE_NAMES[f])
        ours_c = sorted(map(tuple, np.round(ours[1:], 9)))
        zinc_c = sorted(map(tuple, np.round(np.array(zinc_pts[1:]), 9)))
        np.testing.assert_allclose(ours_c, zinc_c, rtol=0, atol=1e-8, err_msg=FACE_NAMES[f])
    # And a group of Zinc's face f reads back as (element 0, face f).
    for f in range(1, 7):
        g = fm.createFieldGroup()
        g.setName(f"face{f}")
        g.setManaged(True)
        g.createMeshGroup(fm.findMeshByDimension(2)).addElement(parent.getFaceElement(f))
    region.writeFile(str(tmp_path / "faces.exf"))
    back = read_ex(tmp_path / "faces.exf")
    for f in range(1, 7):
        np.testing.assert_array_equal(back.groups[f"face{f}"].faces, [[0, f]])


def test_face_group_from_face_element_nodes(tmp_path):
    """Without Faces lists, a group's face element is placed by its nodes (here: a face with its own field)."""
    mesh = box_mesh((2, 1, 1), basis="linear")
    mesh.groups = {}
    path = tmp_path / "box.exf"
    write_ex(mesh, path)
    _, region = zinc_read(path)
    fm = region.getFieldmodule()
    mesh2d = fm.findMeshByDimension(2)
    eft = mesh2d.createElementfieldtemplate(fm.createElementbasis(2, Elementbasis.FUNCTION_TYPE_LINEAR_LAGRANGE))
    template = mesh2d.createElementtemplate()
    template.setElementShapeType(Element.SHAPE_TYPE_SQUARE)
    template.defineField(fm.findFieldByName("coordinates"), -1, eft)
    face = mesh2d.createElement(77, template)
    top_of_second = [int(mesh.node_ids[n]) for n in mesh.element_nodes[1, mesh.face_nodes(6)]]
    assert face.setNodesByIdentifier(eft, top_of_second) == RESULT_OK
    g = fm.createFieldGroup()
    g.setName("lid")
    g.setManaged(True)
    g.createMeshGroup(mesh2d).addElement(face)
    path2 = tmp_path / "lid.exf"
    region.writeFile(str(path2))
    assert "Faces:" not in path2.read_text()
    np.testing.assert_array_equal(read_ex(path2).groups["lid"].faces, [[1, 6]])


# ====================================================================== other bases and files
def test_bicubic_surface_round_trip(tmp_path, rng):
    phi = shell_map(radius=80.0, thickness=5.0)
    surface = structured_mesh(lambda s: phi(torch.cat([s, torch.ones_like(s[..., :1])], -1)), (4, 3))
    assert surface.dim == 2 and surface.basis == ("hermite", "hermite")
    surface.groups = {"patch": MeshGroup(elements=[0, 1, 5], nodes=[0, 3])}
    surface.markers = [Marker("glabella", 4, np.array([0.5, 0.25]))]
    out = tmp_path / "surface.exf"
    write_ex(surface, out)
    _, region = zinc_read(out)
    assert_matches_zinc(surface, region, rng)
    assert_groups_in_zinc(surface, region)
    back = read_ex(out)
    assert_same_mesh(surface, back)


def test_trilinear_round_trip(tmp_path, rng):
    mesh = structured_mesh(shell_map(radius=60.0, thickness=12.0), (3, 2, 2), basis="linear")
    assert mesh.basis_name() == "l.Lagrange*l.Lagrange*l.Lagrange" and mesh.n_params == mesh.n_nodes
    out = tmp_path / "trilinear.exf"
    write_ex(mesh, out)
    assert "l.Lagrange*l.Lagrange*l.Lagrange" in out.read_text()
    _, region = zinc_read(out)
    assert_matches_zinc(mesh, region, rng)
    assert_groups_in_zinc(mesh, region)
    assert_same_mesh(mesh, read_ex(out))


def test_builder_mesh_with_groups_round_trip(tmp_path, rng):
    mesh = shell_mesh((3, 2, 1), radius=90.0, thickness=12.0)
    mesh.datapoints = np.array([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]])
    mesh.datapoint_ids = np.array([1, 2])
    out = tmp_path / "shell.exf"
    write_ex(mesh, out)
    _, region = zinc_read(out)
    assert_matches_zinc(mesh, region, rng)
    assert_groups_in_zinc(mesh, region)
    assert_same_mesh(mesh, read_ex(out))


def _write_legacy(mesh: HermiteMesh, stem: Path, scale: float = 2.0) -> tuple[Path, Path]:
    """A legacy exnode/exelem pair (CMISS grammar: Value indices, per-basis scale factor set, triple ids).

    Stored derivatives are divided by ``scale`` and the element scale factors multiply them back, so the
    scale factors matter. Group ``block`` holds everything; group ``top`` the ξ3 = 1 faces (face elements with
    legacy ``Faces:`` triples in the parents).
    """
    derivs = "(d/ds1,d/ds2,d2/ds1ds2,d/ds3,d2/ds1ds3,d2/ds2ds3,d3/ds1ds2ds3)"
    u = mesh.params.numpy().reshape(-1, 8, 3)
    lines = [" Group name: block", " #Fields=1", " 1) coordinates, coordinate, rectangular cartesian, #Components=3"]
    lines += [f"   {c}.  Value index={1 + 8 * i:2d}, #Derivatives= 7 {derivs}" for i, c in enumerate("xyz")]
    sf = np.array([1.0] + [scale] * 7)
    for n in range(mesh.n_nodes):
        lines.append(f" Node:{int(mesh.node_ids[n]):12d}")
        lines += ["   " + " ".join(f"{v:.17e}" for v in u[n, :, c] / sf) for c in range(3)]
    exnode = stem.with_suffix(".exnode")
    exnode.write_text("\n".join(lines) + "\n")

    # Face i + 1 is the top (ξ3 = 1) face of element i.
    lines = [" Group name: top", " Shape.  Dimension=2", " #Scale factor sets= 0", " #Nodes=           0", " #Fields=0"]
    lines += [f" Element:            0 {e + 1:5d}     0" for e in range(mesh.n_elements)]
    lines += [" Group name: block", " Shape.  Dimension=3", " #Scale factor sets= 1",
              "   c.Hermite*c.Hermite*c.Hermite, #Scale factors=64", " #Nodes=           8", " #Fields=1",
              " 1) coordinates, coordinate, rectangular cartesian, #Components=3"]
    for c in "xyz":
        lines += [f"   {c}.  c.Hermite*c.Hermite*c.Hermite, no modify, standard node based.", "     #Nodes= 8"]
        for n in range(8):
            lines += [f"      {n + 1}.  #Values=8", "       Value indices:     1   2   3   4   5   6   7   8",
                      "       Scale factor indices: " + " ".join(str(8 * n + k + 1) for k in range(8))]
    for e in range(mesh.n_elements):
        faces = ["0 0 0"] * 5 + [f"0 {e + 1} 0"]
        lines += [f" Element:{int(mesh.element_ids[e]):13d} 0 0", "   Faces:", "   " + "   ".join(faces), "   Nodes:",
                  "   " + " ".join(str(int(mesh.node_ids[n])) for n in mesh.element_nodes[e]), "   Scale factors:",
                  "   " + " ".join(f"{v:.17e}" for v in np.tile(sf, 8))]
    exelem = stem.with_suffix(".exelem")
    exelem.write_text("\n".join(lines) + "\n")
    return exnode, exelem


def test_legacy_exnode_exelem(tmp_path, rng):
    original = shell_mesh((2, 2, 1), radius=70.0, thickness=10.0)
    exnode, exelem = _write_legacy(original, tmp_path / "legacy")
    _, region = zinc_read(exnode, exelem)
    for path, kwargs in ((exnode, {}), (exelem, {}), (exnode, {"elem_path": exelem})):
        mesh = read_ex(path, **kwargs)
        assert_matches_zinc(mesh, region, rng)
        el, xi = random_points(mesh, rng, 200)
        np.testing.assert_allclose(facemorph_evaluate(mesh, el, xi), facemorph_evaluate(original, el, xi), atol=1e-10)
        np.testing.assert_allclose(mesh.dof_coef[:, [n * 8 + k for n in range(8) for k in range(1, 8)]].numpy(), 2.0)
        np.testing.assert_array_equal(mesh.groups["block"].elements, np.arange(4))
        assert len(mesh.groups["block"].nodes) == mesh.n_nodes
        np.testing.assert_array_equal(mesh.groups["top"].faces, np.stack([np.arange(4), np.full(4, 6)], 1))
        assert_groups_in_zinc(mesh, region)
    write_ex(mesh, tmp_path / "modern.exf")
    assert_same_mesh(mesh, read_ex(tmp_path / "modern.exf"))


def test_several_scale_factor_sets(scaffold_dir, tmp_path, rng):
    """Scale factor indices count over all of an element's sets; a component uses one set (offsets)."""
    lines = (scaffold_dir / "box_cross.exf").read_text().splitlines()
    out, in_template = [], False
    sf_of = {"d/ds1": "2", "d/ds2": "3", "d2/ds1ds2": "2*3"}  # set B (indices 2, 3); set A (1) is unused
    for s in lines:
        if s.startswith("Define element template"):
            in_template = True
        elif s.startswith("Element template"):
            in_template = False
        if in_template and s == "#Scale factor sets=0":
            out += ["#Scale factor sets=2", '  setA, #Scale factors=1, identifiers="element_general(0)"',
                    '  setB, #Scale factors=2, identifiers="element_general(0,0)"']
            continue
        if in_template and "standard node based." in s:
            s += " scale factor set=setB"
        out.append(s)
        if in_template and s.startswith("   Value labels:"):
            out.append("   Scale factor indices: " + " ".join(sf_of.get(t, "0") for t in s.split(":")[1].split()))
        if not in_template and re.fullmatch(r" [0-9 ]+", s) and out[-2] == " Nodes:":
            out += [" Scale factors:", " 7.0 0.5 4.0"]
    path = tmp_path / "sets.exf"
    path.write_text("\n".join(out) + "\n")
    mesh = read_ex(path)
    _, region = zinc_read(path)
    assert_matches_zinc(mesh, region, rng)
    coef = mesh.dof_coef[..., 0].reshape(mesh.n_elements, 8, 8)
    assert bool((coef[:, :, 1] == 0.5).all() and (coef[:, :, 2] == 4.0).all() and (coef[:, :, 3] == 2.0).all())
    assert bool((coef[:, :, [0, 4, 5, 6, 7]] == 1.0).all())
    back = tmp_path / "sets-facemorph.exf"
    write_ex(mesh, back)
    assert_same_mesh(mesh, read_ex(back))


# ====================================================================== writing rules
def test_write_batch_and_atomic(tmp_path):
    mesh = box_mesh((1, 1, 1))
    write_ex(mesh.with_params(mesh.params[None]), tmp_path / "b1.exf")
    assert_same_mesh(mesh, read_ex(tmp_path / "b1.exf"))
    with pytest.raises(MeshError, match="batch"):
        write_ex(mesh.with_params(mesh.params.expand(2, -1, -1)), tmp_path / "b2.exf")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["b1.exf"]  # no temporary files left behind
    write_ex(mesh, tmp_path / "sub" / "region.exf", region="head")
    assert "Region: /head" in (tmp_path / "sub" / "region.exf").read_text()
    _, region = zinc_read(tmp_path / "sub" / "region.exf")
    assert region.findChildByName("head").getFieldmodule().findMeshByDimension(3).getSize() == 1
    assert_same_mesh(mesh, read_ex(tmp_path / "sub" / "region.exf"))


def test_field_chosen_by_name(tmp_path):
    """Several fields: the coordinate field is chosen by name, the others are parsed and ignored."""
    mesh = box_mesh((2, 1, 1))
    path = tmp_path / "box.exf"
    write_ex(mesh, path)
    _, region = zinc_read(path)
    fm = region.getFieldmodule()
    other = fm.createFieldFiniteElement(3)
    other.setName("reference")
    other.setManaged(True)
    fm.beginChange()
    nodes = fm.findNodesetByFieldDomainType(Field.DOMAIN_TYPE_NODES)
    nt = nodes.createNodetemplate()
    nt.defineField(other)
    cache = fm.createFieldcache()
    it = nodes.createNodeiterator()
    node = it.next()
    while node.isValid():
        node.merge(nt)
        cache.setNode(node)
        other.assignReal(cache, [2.0 * node.getIdentifier(), 0.0, 1.0])
        node = it.next()
    mesh3d = fm.findMeshByDimension(3)
    eft = mesh3d.createElementfieldtemplate(fm.createElementbasis(3, Elementbasis.FUNCTION_TYPE_LINEAR_LAGRANGE))
    et = mesh3d.createElementtemplate()
    et.defineField(other, -1, eft)
    for e in range(mesh.n_elements):
        el = mesh3d.findElementByIdentifier(int(mesh.element_ids[e]))
        el.merge(et)
        el.setNodesByIdentifier(eft, [int(mesh.node_ids[n]) for n in mesh.element_nodes[e]])
    fm.endChange()
    path2 = tmp_path / "two-fields.exf"
    region.writeFile(str(path2))
    a = read_ex(path2)
    np.testing.assert_array_equal(a.params.numpy(), mesh.params.numpy())
    b = read_ex(path2, field="reference")
    assert b.basis == ("linear",) * 3
    np.testing.assert_array_equal(b.params[:, 0].numpy(), 2.0 * b.node_ids)
    with pytest.raises(FileFormatError, match="no elements define field 'nothing'"):
        read_ex(path2, field="nothing")


# ====================================================================== bad input
def _line_of(lines: list[str], pattern: str, start: int = 0) -> int:
    """1-based number of the first line at or after ``start`` matching ``pattern``."""
    return next(i + 1 for i, s in enumerate(lines) if i >= start and re.search(pattern, s))


def _bad(kind: str, lines: list[str]) -> tuple[list[str], int]:
    """A corrupted copy of a Zinc-written file and the line the error must name."""
    lines = list(lines)
    node1 = _line_of(lines, r"^Node: 1$")
    elem1 = _line_of(lines, r"^Element: 1$")
    if kind == "truncated in a node":
        return lines[: node1 + 1] + [lines[node1 + 1].split()[0]], node1 + 2
    if kind == "truncated in an element":
        return lines[: elem1 + 1], elem1 + 1
    if kind == "wrong value count":
        lines[node1] = " ".join(lines[node1].split()[:-1])  # node 1's x values lose one
        return lines, node1 + 4  # where the next node starts too early
    if kind == "extra value":
        lines[node1 + 2] += " 1.0"  # node 1's z values gain one
        return lines, node1 + 3
    if kind == "unknown basis":
        i = _line_of(lines, r"c\.Hermite\*c\.Hermite\*c\.Hermite")
        lines[i - 1] = lines[i - 1].replace("c.Hermite*c.Hermite*c.Hermite", "c.Hermite*q.Hermite*c.Hermite", 1)
        return lines, i
    if kind == "missing node":
        lines[elem1 + 1] = " 999 " + " ".join(lines[elem1 + 1].split()[1:])
        return lines, elem1
    if kind == "NaN value":
        vals = lines[node1].split()
        lines[node1] = " nan " + " ".join(vals[1:])
        return lines, node1 + 1
    if kind == "undefined field":
        i = _line_of(lines, r"^1\) coordinates", _line_of(lines, "^!#mesh"))
        lines[i - 1] = lines[i - 1].replace("coordinates", "geometry")
        return lines, elem1
    if kind == "label missing at node":  # every component asks for d2/ds1ds2, which the nodes do not store
        lines = [s.replace("Value labels: value d/ds1 d/ds2", "Value labels: value d/ds1 d2/ds1ds2") for s in lines]
        return lines, elem1
    if kind == "empty file":
        return [], 1
    if kind == "components with different maps":
        i = _line_of(lines, r"^ y\. c\.Hermite")
        j = _line_of(lines, "Value labels: value d/ds1 d/ds2", i)
        lines[j - 1] = lines[j - 1].replace("value d/ds1 d/ds2", "value d/ds2 d/ds1")
        return lines, i
    raise KeyError(kind)  # pragma: no cover


BAD = ["truncated in a node", "truncated in an element", "wrong value count", "extra value", "unknown basis",
       "missing node", "NaN value", "undefined field", "label missing at node", "empty file",
       "components with different maps"]


@pytest.mark.parametrize("kind", BAD)
def test_bad_input_names_file_and_line(scaffold_dir, tmp_path, kind):
    good = (scaffold_dir / "box.exf").read_text().splitlines()
    lines, line = _bad(kind, good)
    path = tmp_path / "bad.exf"
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(FileFormatError) as info:
        read_ex(path)
    err = info.value
    assert err.path == str(path)
    assert err.line == line, str(err)
    assert str(err).startswith(f"{path}:{line}: ")
    expected = {
        "truncated in a node": "truncated", "truncated in an element": "truncated",
        "wrong value count": "wrong value count", "extra value": "wrong value count", "unknown basis": "basis",
        "missing node": "node 999", "NaN value": "not finite", "undefined field": "field 'geometry'",
        "label missing at node": "has no d2/ds1ds2", "empty file": "empty",
        "components with different maps": "different element maps",
    }[kind]
    assert expected in err.reason
