"""Parsed regions → :class:`~facemorph.mesh.HermiteMesh`: the coordinate field's element maps become the mesh's
one element DOF map; groups, markers and data points follow; incomplete (cut short) files are refused."""

from __future__ import annotations

import logging

import numpy as np
import torch

from ...errors import FileFormatError, MeshError
from ...mesh import HermiteMesh, Marker, MeshGroup, hermite
from .records import BASIS_KIND, Element, ElementField, Node, Region, Term, ranges

log = logging.getLogger(__package__)


def _pick_region(regions: dict[str, Region], field: str) -> Region:
    for r in regions.values():
        for dim in sorted(r.meshes, reverse=True):
            if any(field in e.fields for e in r.meshes[dim].values()):
                return r
    return next(iter(regions.values())) if regions else Region("/")


def build(regions: dict[str, Region], field: str, path: str) -> HermiteMesh:
    """The mesh of ``field``'s highest-dimensional elements in the first region that has them (see read_ex)."""
    region = _pick_region(regions, field)
    _check_all_element_fields(region)
    dims = [d for d in sorted(region.meshes, reverse=True) if any(field in e.fields for e in region.meshes[d].values())]
    if not dims:
        names = sorted({n for r in regions.values() for m in r.meshes.values() for e in m.values() for n in e.fields})
        raise FileFormatError(path, None, f"no elements define field {field!r}; element fields are {names}")
    dim = dims[0]
    elements = [e for e in region.meshes[dim].values() if field in e.fields]
    by_field, basis = _field_maps(elements, field, dim)
    nl = len(hermite.label_multi_indices(basis))
    L = 2**dim * nl
    nodeset = region.nodesets.get("nodes", {})
    params = _NodeParams([n for n in nodeset.values() if field in n.fields], field)

    # ---------------------------------------------------------------- element DOF map, one template at a time
    E = len(elements)
    J = max(max((len(t) for t in ef.components[0].functions), default=1) for ef, _ in by_field.values())
    dof_index = np.zeros((E, L, max(J, 1)), dtype=np.int64)
    dof_coef = np.zeros((E, L, max(J, 1)), dtype=np.float64)
    element_nodes = np.zeros((E, 2**dim), dtype=np.int64)
    for ef, members in by_field.values():
        _template_map(ef, [elements[i] for i in members], field, nodeset, params, nl,
                      (dof_index, dof_coef, element_nodes), np.asarray(members))
    _check_complete(region, elements, params.nodes, field, dim, path)
    dof_index, dof_coef = _drop_zero_terms(dof_index, dof_coef)
    element_ids = np.array([e.id for e in elements], dtype=np.int64)
    datapoints, datapoint_ids = _datapoints(region, field)
    try:
        mesh = HermiteMesh(
            torch.as_tensor(params.values, dtype=torch.float64),
            basis,
            dof_index,
            torch.as_tensor(dof_coef, dtype=torch.float64),
            element_nodes,
            node_ids=params.ids,
            param_node=params.row_node,
            param_label=params.row_label,
            param_version=params.row_version,
            element_ids=element_ids,
            datapoints=datapoints,
            datapoint_ids=datapoint_ids,
        )
    except MeshError as exc:  # pragma: no cover - the checks above should make this unreachable
        raise FileFormatError(path, None, f"inconsistent mesh: {exc}") from exc
    mesh.groups = _mesh_groups(region, elements, mesh)
    mesh.markers = _markers(region, mesh)
    return mesh


def _field_maps(
    elements: list[Element], field: str, dim: int
) -> tuple[dict[int, tuple[ElementField, list[int]]], tuple[str, ...]]:
    """The element field templates of ``field`` (each with the indices of its elements) and the mesh's one
    basis; refuses shapes, component counts, coordinate systems, maps and bases facemorph does not build."""
    by_field: dict[int, tuple[ElementField, list[int]]] = {}  # one entry per element field template
    for ei, e in enumerate(elements):
        tmpl = e.fields[field][0]
        ef = next(f for f in tmpl.fields if f.name == field)
        by_field.setdefault(id(ef), (ef, []))[1].append(ei)
    basis: tuple[str, ...] | None = None
    for ef, members in by_field.values():
        tmpl = elements[members[0]].fields[field][0]
        if tmpl.shape != "*".join(["line"] * dim):
            raise FileFormatError(
                tmpl.file, tmpl.line, f"element shape {tmpl.shape!r} is not supported (only line*line*line)"
            )
        if len(ef.components) != 3:
            raise FileFormatError(tmpl.file, ef.line, f"field {field!r} has {len(ef.components)} components; 3 are needed")
        if ef.coordinate_system not in (None, "rectangular cartesian"):
            raise FileFormatError(tmpl.file, ef.line, f"coordinate system {ef.coordinate_system!r} is not supported")
        c0 = ef.components[0]
        if c0.mode != "node":
            raise FileFormatError(tmpl.file, c0.line, f"field {field!r}: only node-based element maps are supported")
        found = [BASIS_KIND.get(b) for b in c0.basis.split("*")]
        kinds = tuple(k for k in found if k is not None)
        if len(kinds) < len(found):
            raise FileFormatError(tmpl.file, c0.line, f"field {field!r}: unsupported basis {c0.basis!r}")
        if basis is None:
            basis = kinds
        elif kinds != basis:
            raise FileFormatError(
                tmpl.file, c0.line, f"element {elements[members[0]].id}: basis {c0.basis!r} differs from the mesh's "
                f"{'*'.join(hermite.BASIS_KINDS[k] for k in basis)!r} (one basis per mesh)"
            )
        for c in ef.components[1:]:
            if c.mode != c0.mode or c.basis != c0.basis or c.functions != c0.functions:
                raise FileFormatError(
                    tmpl.file, c.line, f"field {field!r}: components {c0.name} and {c.name} use different element maps "
                    "(unsupported: facemorph needs one map for all three coordinates)"
                )
    assert basis is not None
    return by_field, basis


class _NodeParams:
    """The mesh nodes' parameter rows, one per (node, value label, version) in file order, with the look-ups
    the element maps need: (node, label, version) → row, and each node's component-1 value layout (for
    legacy value indices)."""

    def __init__(self, mesh_nodes: list[Node], field: str) -> None:
        self.nodes = mesh_nodes
        self.n = Nn = len(mesh_nodes)
        rows_node, rows_label, rows_version, values = [], [], [], []
        self.max_values = max((len(n.fields[field][0][0]) for n in mesh_nodes if n.fields[field][0]), default=1)
        self.lay_label = np.zeros((Nn, self.max_values), np.int64)  # legacy value index -> label (component 1)
        self.lay_version = np.zeros((Nn, self.max_values), np.int64)  # ... and version
        self.n_values = np.zeros(Nn, np.int64)
        self.same_layout = np.ones(Nn, bool)
        for i, n in enumerate(mesh_nodes):
            lay, vals = n.fields[field]
            if len(lay) != 3 or not all(isinstance(v, np.ndarray) for v in vals):
                raise FileFormatError(n.file, n.line, f"node {n.id}: field {field!r} must be real with 3 components")
            keys = list(dict.fromkeys(kv for comp in lay for kv in comp))
            per = [dict(zip(comp, v.tolist())) for comp, v in zip(lay, vals)]
            for k, v in keys:
                rows_node.append(i)
                rows_label.append(k)
                rows_version.append(v)
                values.append([p.get((k, v), 0.0) for p in per])
            self.n_values[i] = len(lay[0])
            if lay[0]:
                self.lay_label[i, : len(lay[0])], self.lay_version[i, : len(lay[0])] = np.asarray(lay[0]).T
            self.same_layout[i] = lay[0] == lay[1] == lay[2]
        self.values = np.asarray(values, dtype=np.float64).reshape(-1, 3)
        self.row_node, self.row_label, self.row_version = (
            np.asarray(a, np.int64) for a in (rows_node, rows_label, rows_version)
        )
        self.max_version = int(self.row_version.max()) if len(self.row_version) else 1
        self.row_table = np.full((max(Nn, 1), 8, self.max_version), -1, np.int64)  # (node, label, version - 1) -> row
        self.row_table[self.row_node, self.row_label, self.row_version - 1] = np.arange(len(self.row_node))
        self.ids = np.array([n.id for n in mesh_nodes], dtype=np.int64)
        self._id_order = np.argsort(self.ids)

    def index(self, ids: np.ndarray) -> np.ndarray:
        """Mesh node indices of node identifiers; -1 where a node is missing or lacks the field."""
        if not self.n:
            return np.full(ids.shape, -1, np.int64)
        pos = np.searchsorted(self.ids, ids, sorter=self._id_order).clip(0, self.n - 1)
        idx = self._id_order[pos]
        return np.where(self.ids[idx] == ids, idx, -1)

    def rows(self, ni: np.ndarray, label: np.ndarray, version: np.ndarray, has: np.ndarray) -> np.ndarray:
        """The parameter rows of terms (node index, label, version); -1 where there is none (or no term)."""
        ok_version = (version >= 1) & (version <= self.max_version)
        at = self.row_table[ni.clip(0), label, (version - 1).clip(0, self.max_version - 1)]
        return np.where(has & ok_version, at, -1)


def _template_terms(funcs: list[tuple[Term, ...]], L: int) -> tuple[np.ndarray, ...]:
    """One element map as ``(L, Jt)`` arrays of its terms' local node (0-based; -1: no term), label, version,
    legacy value index, and ``(L, Jt, S)`` scale factor indices (into [1, scale factors...]: 0 is unscaled)."""
    Jt = max(max((len(t) for t in funcs), default=1), 1)
    S = max(max((len(t.sf) for terms in funcs for t in terms), default=0), 1)
    t_node = np.full((L, Jt), -1, np.int64)
    t_label, t_version, t_vindex = (np.zeros((L, Jt), np.int64) for _ in range(3))
    t_sf = np.zeros((L, Jt, S), np.int64)
    for l, terms in enumerate(funcs):
        for j, t in enumerate(terms):
            t_node[l, j], t_label[l, j], t_version[l, j], t_vindex[l, j] = t.node - 1, t.label, t.version, t.value_index
            t_sf[l, j, : len(t.sf)] = t.sf
    return t_node, t_label, t_version, t_vindex, t_sf


def _first_bad(bad: np.ndarray, *arrays: np.ndarray) -> tuple[int, ...]:
    """The first element (in template order) with a bad term, and each array's value at its first bad term."""
    g = int(np.nonzero(bad.any((1, 2)))[0][0])
    return (g, *(int(a[g][bad[g]][0]) for a in arrays))


def _template_map(ef: ElementField, els: list[Element], field: str, nodeset: dict[int, Node], params: _NodeParams,
                  nl: int, out: tuple[np.ndarray, np.ndarray, np.ndarray], members: np.ndarray) -> None:
    """Fill the rows ``members`` of ``out`` = (dof_index, dof_coef, element_nodes) for the elements ``els`` of
    one element field template: each term's node, label and version become a parameter row."""
    dof_index, dof_coef, element_nodes = out
    t_node, t_label, t_version, t_vindex, t_sf = _template_terms(ef.components[0].functions, dof_index.shape[1])
    Jt = t_node.shape[1]
    enodes = np.stack([e.fields[field][1] for e in els])  # (Eg, n_nodes) identifiers
    sfv = np.stack([np.concatenate([[1.0], e.fields[field][2]]) for e in els])
    has = t_node >= 0
    nid = enodes[:, np.where(has, t_node, 0)]  # (Eg, L, Jt)
    ni = params.index(nid)
    bad = has & (ni < 0)
    if bad.any():
        g, n_bad = _first_bad(bad, nid)
        why = "is not defined" if n_bad not in nodeset else f"does not define field {field!r}"
        e = els[g]
        raise FileFormatError(e.file, e.line, f"element {e.id} refers to node {n_bad}, which {why}")
    label = np.broadcast_to(t_label, ni.shape).copy()
    version = np.broadcast_to(t_version, ni.shape).copy()
    legacy = has & (t_vindex > 0)
    if legacy.any():  # legacy value indices: look the label and version up in each node's values
        vi = np.broadcast_to(t_vindex, ni.shape)
        nsafe = ni.clip(0)
        bad = legacy & ((vi > params.n_values[nsafe]) | ~params.same_layout[nsafe])
        if bad.any():
            g, n_bad = _first_bad(bad, nid)
            raise FileFormatError(
                els[g].file, els[g].line, f"element {els[g].id}: a value index beyond node {n_bad}'s values, or "
                "a node whose components store different values (unsupported)"
            )
        vsafe = (vi - 1).clip(0, params.max_values - 1)
        label = np.where(legacy, params.lay_label[nsafe, vsafe], label)
        version = np.where(legacy, params.lay_version[nsafe, vsafe], version)
    rows = params.rows(ni, label, version, has)
    bad = has & (rows < 0)
    if bad.any():
        g, n_bad, k, v = _first_bad(bad, nid, label, version)
        raise FileFormatError(
            els[g].file, els[g].line, f"element {els[g].id}: node {n_bad} has no {hermite.LABEL_NAMES[k]}"
            f"{f' version {v}' if v > 1 else ''} for field {field!r}"
        )
    coef = np.where(has, sfv[np.arange(len(els))[:, None, None, None], t_sf[None]].prod(-1), 0.0)
    dof_index[members, :, :Jt] = np.where(has, rows, 0)
    dof_coef[members, :, :Jt] = coef
    # The node of each basis node: its value function's first term, else any term of its functions.
    for b in range(element_nodes.shape[1]):
        block = [l for l in range(b * nl, (b + 1) * nl) if t_node[l, 0] >= 0]
        if block:
            element_nodes[members, b] = ni[:, block[0], 0]
        elif enodes.shape[1]:  # only zero functions: fall back on the element's node list
            element_nodes[members, b] = params.index(enodes[:, min(b, enodes.shape[1] - 1)]).clip(0)


def _drop_zero_terms(dof_index: np.ndarray, dof_coef: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A term scaled by 0 is no term: drop it (terms keep their order), so the map is canonical, as written."""
    nonzero = dof_coef != 0
    order = np.argsort(~nonzero, axis=-1, kind="stable")
    dof_index = np.where(nonzero, dof_index, 0)
    dof_index = np.take_along_axis(dof_index, order, -1)
    dof_coef = np.take_along_axis(dof_coef, order, -1)
    used = max(int(nonzero.sum(-1).max()) if len(dof_coef) else 1, 1)
    return dof_index[..., :used], dof_coef[..., :used]


def _datapoints(region: Region, field: str) -> tuple[np.ndarray | None, np.ndarray | None]:
    """The region's data points that define ``field``, and their identifiers (None, None without any)."""
    dps = [n for n in region.nodesets.get("datapoints", {}).values() if field in n.fields]
    if not dps:
        return None, None
    pts = [real3(n, field) for n in dps]
    return np.asarray(pts, dtype=np.float64), np.array([n.id for n in dps], dtype=np.int64)


def real3(n: Node, field: str) -> list[float] | None:
    """A data point's value of a real 3-component field (None where the node lacks it)."""
    if field not in n.fields:
        return None
    lay, vals = n.fields[field]
    if len(vals) != 3 or not all(isinstance(v, np.ndarray) for v in vals):
        raise FileFormatError(n.file, n.line, f"data point {n.id}: field {field!r} must be real with 3 components")
    return [float(v[lay[c].index((0, 1))]) if (0, 1) in lay[c] else 0.0 for c, v in enumerate(vals)]


def _check_complete(region: Region, elements: list[Element], mesh_nodes: list[Node], field: str, dim: int,
                    path: str) -> None:
    """A file cut on a record boundary parses, as a smaller mesh: refuse it. Zinc writes the nodes, then the face
    elements, then the elements that use them (and the groups last), so a file that ends early has coordinate
    nodes no element uses, or face elements no element lists. (Marker nodes, with an element_xi location, are
    not mesh nodes.)"""
    used = {int(n) for e in elements for n in e.fields[field][1]}
    unused = sorted(n.id for n in mesh_nodes if n.id not in used and "marker_location" not in n.fields)
    listed = {f for e in elements for f in (e.faces or ())}
    faces = region.meshes.get(dim - 1, {}) if dim > 1 else {}
    orphan = sorted(fid for fid, f in faces.items() if fid not in listed and not f.fields) if listed else []
    if not unused and not orphan:
        return
    last = max(elements, key=lambda e: e.line)
    what = (f"{len(unused)} node(s) with field {field!r} (identifiers {ranges(unused[:20])}) that no element uses"
            if unused else f"{len(orphan)} face element(s) (identifiers {ranges(orphan[:20])}) that no element lists")
    raise FileFormatError(path, last.line, f"{what}: the file looks cut short after element {last.id} ({len(elements)} "
                                           f"{dim}-D elements read); a complete mesh uses every node and face it defines")


def _mesh_groups(region: Region, elements: list[Element], mesh: HermiteMesh) -> dict[str, MeshGroup]:
    """The file's groups restricted to the mesh; face elements become ``(parent index, face number)`` rows.

    A group that names only entities outside the mesh (marker nodes, lines, data points) is left out.
    """
    el_pos = {e.id: i for i, e in enumerate(elements)}
    node_pos = {int(nid): i for i, nid in enumerate(mesh.node_ids.tolist())}
    face_parents = _face_parents(region, elements, mesh, node_pos) if mesh.dim == 3 else {}
    groups: dict[str, MeshGroup] = {}
    for g in region.groups.values():
        in_file = sum(len(v) for v in g.elements.values()) + sum(len(v) for v in g.nodes.values())
        els = [el_pos[i] for i in g.elements.get(mesh.dim, []) if i in el_pos]
        faces: list[tuple[int, int]] = []
        if mesh.dim == 3:
            for fid in dict.fromkeys(g.elements.get(2, [])):
                rows = face_parents.get(fid)
                if rows is None:
                    raise FileFormatError(
                        g.file, g.line, f"group {g.name!r}: face element {fid} has no parent element (no Faces list "
                        "names it and its nodes match no element face)"
                    )
                faces.extend(rows)
        nds = [node_pos[i] for i in g.nodes.get("nodes", []) if i in node_pos]
        if in_file and not (els or faces or nds):
            continue
        groups[g.name] = MeshGroup(elements=np.asarray(els, np.int64), faces=np.array(faces, np.int64).reshape(-1, 2),
                                   nodes=np.asarray(nds, np.int64))
    return groups


def _markers(region: Region, mesh: HermiteMesh) -> list[Marker]:
    """Nodes with ``marker_location`` (element_xi) and ``marker_name`` (string), in file order."""
    el_pos = {int(eid): i for i, eid in enumerate(mesh.element_ids.tolist())}
    markers: list[Marker] = []
    for ns in region.nodesets.values():
        for n in ns.values():
            if "marker_location" not in n.fields:
                continue
            eid, xi = n.fields["marker_location"][1][0]
            name = str(n.fields["marker_name"][1][0]) if "marker_name" in n.fields else str(n.id)
            if eid < 0 or len(xi) != mesh.dim:
                log.warning("%s:%d: marker %r is not located in the %d-D mesh; skipped", n.file, n.line, name, mesh.dim)
                continue
            if eid not in el_pos:
                raise FileFormatError(
                    n.file, n.line, f"marker {name!r} (node {n.id}) lies in element {eid}, which is not in the mesh"
                )
            markers.append(Marker(name, el_pos[eid], np.asarray(xi, dtype=np.float64)))
    return markers


def _check_all_element_fields(region: Region) -> None:
    """Every node-based element field must be defined at the nodes its elements name (as Zinc requires)."""
    nodeset = region.nodesets.get("nodes", {})
    used_cache: dict[int, list[int]] = {}  # id(element field) -> local nodes its maps use
    for mesh in region.meshes.values():
        for e in mesh.values():
            for fname, (tmpl, enodes, _) in e.fields.items():
                ef = next(f for f in tmpl.fields if f.name == fname)
                used = used_cache.get(id(ef))
                if used is None:
                    used = used_cache[id(ef)] = sorted(
                        {t.node for c in ef.components if c.mode == "node" for terms in c.functions for t in terms}
                    )
                for local in used:
                    nid = int(enodes[local - 1])
                    node = nodeset.get(nid)
                    if node is None:
                        raise FileFormatError(e.file, e.line, f"element {e.id} refers to node {nid}, which is not defined")
                    if fname not in node.fields:
                        raise FileFormatError(
                            e.file, e.line, f"element {e.id} names field {fname!r}, which node {nid} does not define"
                        )


def _face_parents(
    region: Region, elements: list[Element], mesh: HermiteMesh, node_pos: dict[int, int]
) -> dict[int, list[tuple[int, int]]]:
    """Face element identifier → ``(parent index, face number)`` rows, from Faces lists or the face's nodes."""
    out: dict[int, list[tuple[int, int]]] = {}
    for ei, e in enumerate(elements):
        for f, fid in enumerate(e.faces or []):
            if fid >= 0:
                out.setdefault(fid, []).append((ei, f + 1))
    faces2d = region.meshes.get(2, {})
    unplaced = [fe for fid, fe in faces2d.items() if fid not in out and fe.nodes is not None and len(fe.nodes)]
    if unplaced:
        by_corners = face_corner_keys(mesh)
        for fe in unplaced:
            assert fe.nodes is not None  # unplaced faces have nodes
            key = tuple(sorted({node_pos.get(int(n), -1) for n in fe.nodes}))
            if key in by_corners:
                out[fe.id] = by_corners[key]
    return out


def face_corner_keys(mesh: HermiteMesh) -> dict[tuple[int, ...], list[tuple[int, int]]]:
    """Faces by their sorted distinct corner nodes → ``(element, face)`` rows; collapsed faces (fewer than
    three distinct corners, as at an apex) are left out, as Zinc's ``defineFaces`` leaves them out."""
    keys: dict[tuple[int, ...], list[tuple[int, int]]] = {}
    for f in range(1, 7):
        corners = mesh.element_nodes[:, mesh.face_nodes(f)]
        for e in range(mesh.n_elements):
            key = tuple(sorted(set(corners[e].tolist())))
            if len(key) >= 3:
                keys.setdefault(key, []).append((e, f))
    return keys
