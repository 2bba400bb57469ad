"""The writers: :func:`write_ex` (a mesh as EX Version 3, which cmlibs-zinc reads) and
:func:`write_datapoints` (scaffoldfitter's data files), both atomic and in shortest round-trip form."""

from __future__ import annotations

import os
from collections.abc import Iterable
from pathlib import Path

import numpy as np
import torch

from ...errors import MeshError
from ...mesh import HermiteMesh, MeshGroup
from ..atomic import atomic_write_text
from .build import face_corner_keys
from .records import label_text, ranges


def fmt(values: Iterable[float]) -> str:
    """Shortest round-trip decimal forms (``repr``), so reading back is exact."""
    return " ".join(repr(float(v)) for v in values)


def quote(s: str) -> str:
    return '"' + s.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n") + '"'


def write_ex(mesh: HermiteMesh, path: str | os.PathLike, field: str = "coordinates", region: str | None = None) -> None:
    """Write ``mesh`` as an EX Version 3 file that cmlibs-zinc reads (atomically: temp file + ``os.replace``).

    Nodes keep their identifiers, labels and versions; one element template is written per distinct element
    map (node use, labels, general maps, which terms are scaled), with ``element_general`` scale factors for
    every coefficient that is not 1 and ``zero`` for rows without terms. Groups keep elements, nodes and faces
    (face elements are numbered by their corner nodes, shared where two elements share a face, as Zinc's
    ``defineFaces`` would; every element then gets a ``Faces:`` list). Markers become nodes with
    ``marker_location``/``marker_name`` after the mesh nodes, in a ``marker`` group; data points go to the
    ``datapoints`` nodeset. Values are written in shortest round-trip form, so reading back is exact.

    Args:
        mesh: a mesh whose parameters have no batch dimension or batch size 1.
        path: the output file (``.exf``).
        field: the name of the coordinate field.
        region: a region path such as ``"/face"`` (default the root region ``/``).

    Raises:
        MeshError: a batch of several subjects, or parameter rows that cannot be expressed in EX (two rows for
            the same node, label and version).
    """
    u = _params(mesh)
    region_path = "/" if not region else ("/" + region.strip("/"))
    lines: list[str] = ["EX Version: 3", f"Region: {region_path}", "!#nodeset nodes"]
    n_node_templates = _node_lines(mesh, u, field, lines)
    marker_ids = _marker_lines(mesh, f"node{n_node_templates + 1}", lines)
    face_ids = _face_lines(mesh, lines)
    face_mesh = f", face mesh=mesh{mesh.dim - 1}d" if face_ids is not None else ""
    _element_lines(mesh, field, face_ids, face_mesh, lines)
    _datapoint_lines(mesh, field, f"node{n_node_templates + 2}", lines)
    _group_lines(mesh, marker_ids, face_ids, face_mesh, lines)
    atomic_write_text(path, "\n".join(lines) + "\n")


def _params(mesh: HermiteMesh) -> np.ndarray:
    """The mesh's parameters as a ``(P, 3)`` float64 array (one subject; finite)."""
    params = mesh.params.detach()
    if params.dim() > 2:
        if int(np.prod(params.shape[:-2])) != 1:
            raise MeshError(f"write_ex writes one subject; params have batch shape {tuple(params.shape[:-2])}")
        params = params.reshape(mesh.n_params, 3)
    u = params.to("cpu", torch.float64).numpy()
    if not np.isfinite(u).all():
        raise MeshError("parameters contain NaN or infinity")
    return u


def _node_lines(mesh: HermiteMesh, u: np.ndarray, field: str, lines: list[str]) -> int:
    """Append the node templates and nodes; the number of node templates defined."""
    pn, pl, pv = mesh.param_node, mesh.param_label, mesh.param_version
    key = pn * 64 * 1024 + pl * 1024 + pv
    if len(np.unique(key)) != len(key):
        raise MeshError("two parameter rows share a node, value label and version; EX cannot store them")
    order = np.argsort(pn, kind="stable")
    starts = np.searchsorted(pn[order], np.arange(mesh.n_nodes + 1))
    node_templates: dict[tuple, str] = {}
    current = None
    for n in range(mesh.n_nodes):
        rows = order[starts[n] : starts[n + 1]]
        labels = list(dict.fromkeys(pl[rows].tolist()))
        nver = {k: int(pv[rows][pl[rows] == k].max()) for k in labels}
        layout = tuple((k, nver[k]) for k in labels)
        if layout not in node_templates:
            name = f"node{len(node_templates) + 1}"
            node_templates[layout] = name
            nvals = sum(v for _, v in layout)
            labs = ",".join(label_text(k, v) for k, v in layout)  # v: the number of versions
            lines += [f"Define node template: {name}", "Shape. Dimension=0"]
            if layout:
                lines += ["#Fields=1", f"1) {field}, coordinate, rectangular cartesian, real, #Components=3"]
                lines += [f" {c}. #Values={nvals} ({labs})" for c in "xyz"]
            else:
                lines += ["#Fields=0"]
        if node_templates[layout] != current:
            current = node_templates[layout]
            lines.append(f"Node template: {current}")
        lines.append(f"Node: {int(mesh.node_ids[n])}")
        if layout:
            want = [(k, v) for k, nv in layout for v in range(1, nv + 1)]
            in_order = pl[rows].tolist() == [k for k, _ in want] and pv[rows].tolist() == [v for _, v in want]
            if len(rows) == len(want) and in_order:
                vals = u[rows]  # the usual case: rows already in EX order
            else:  # rows out of order, or versions missing (written as 0: nothing refers to them)
                at = {(int(pl[r]), int(pv[r])): r for r in rows}
                vals = np.array([u[at[kv]] if kv in at else np.zeros(3) for kv in want])
            lines += [" " + fmt(vals[:, c]) for c in range(3)]
    return len(node_templates)


def _marker_lines(mesh: HermiteMesh, template: str, lines: list[str]) -> list[int]:
    """Append the markers as nodes of node template ``template``, after the mesh nodes; their identifiers."""
    marker_ids: list[int] = []
    if not mesh.markers:
        return marker_ids
    dim = mesh.dim
    base = int(mesh.node_ids.max()) if mesh.n_nodes else 0
    lines += [
        f"Define node template: {template}",
        "Shape. Dimension=0",
        "#Fields=2",
        f"1) marker_location, field, element_xi, #Components=1, host mesh=mesh{dim}d, host mesh dimension={dim}",
        " 1. #Values=1 (value)",
        "2) marker_name, field, string, #Components=1",
        " 1. #Values=1 (value)",
        f"Node template: {template}",
    ]
    for i, mk in enumerate(mesh.markers):
        nid = base + 1 + i
        marker_ids.append(nid)
        xi = np.asarray(mk.xi, dtype=np.float64).reshape(-1)
        if len(xi) != dim or not 0 <= int(mk.element) < mesh.n_elements:
            raise MeshError(f"marker {mk.name!r}: element {mk.element} / xi {xi.tolist()} do not fit the mesh")
        lines += [f"Node: {nid}", f" {int(mesh.element_ids[mk.element])} {fmt(xi)}", f" {quote(mk.name)}"]
    return marker_ids


def _face_lines(mesh: HermiteMesh, lines: list[str]) -> np.ndarray | None:
    """Only when a group of a 3-D mesh has faces: append the face elements (numbered by their corner nodes,
    shared where two elements share a face); each element's face identifiers ``(E, 6)``, else None."""
    if not (mesh.dim == 3 and any(len(g.faces) for g in mesh.groups.values())):
        return None
    face_ids = np.full((mesh.n_elements, 6), -1, dtype=np.int64)
    for fid, rows in enumerate(face_corner_keys(mesh).values(), start=1):
        for e, f in rows:
            face_ids[e, f - 1] = fid
    n_face_elements = int(face_ids.max())
    for g_name, g in mesh.groups.items():
        bad = [tuple(r) for r in g.faces.tolist() if face_ids[r[0], r[1] - 1] < 0]
        if bad:
            raise MeshError(f"group {g_name!r} has collapsed faces {bad[:5]} that EX cannot name")
    lines += [
        "!#mesh mesh2d, dimension=2, nodeset=nodes",
        "Define element template: element1",
        "Shape. Dimension=2, line*line",
        "#Scale factor sets=0",
        "#Nodes=0",
        "#Fields=0",
        "Element template: element1",
    ]
    lines += [f"Element: {i}" for i in range(1, n_face_elements + 1)]
    return face_ids


def _element_lines(mesh: HermiteMesh, field: str, face_ids: np.ndarray | None, face_mesh: str,
                   lines: list[str]) -> None:
    """Append the elements: one element template per distinct map (node use, labels, general maps, which terms
    are scaled), ``element_general`` scale factors for every coefficient that is not 1."""
    idx = mesh.dof_index.cpu().numpy()
    coef = mesh.dof_coef.detach().cpu().to(torch.float64).numpy()
    E, L, J = idx.shape
    dim, nl = mesh.dim, mesh.n_labels
    lines.append(f"!#mesh mesh{dim}d, dimension={dim}{face_mesh}, nodeset=nodes")
    basis_name = mesh.basis_name()
    templates: dict[tuple, str] = {}
    current = None
    n_templates = 1 if face_ids is not None else 0
    nonzero = coef != 0
    pn, pl, pv = mesh.param_node, mesh.param_label, mesh.param_version
    t_node, t_label, t_version = pn[idx], pl[idx], pv[idx]  # (E, L, J) per term
    scaled = nonzero & (coef != 1.0)
    for e in range(E):
        m = nonzero[e]
        used = t_node[e][m]  # in (function, term) order
        uniq, first = np.unique(used, return_index=True)
        rank = np.argsort(np.argsort(first))  # local node numbers in order of first use
        local_nodes = uniq[np.argsort(first)]
        loc = np.zeros((L, J), np.int64)
        loc[m] = rank[np.searchsorted(uniq, used)] + 1
        sf_index = np.zeros((L, J), np.int64)
        sf_index[scaled[e]] = np.arange(1, int(scaled[e].sum()) + 1)  # one element scale factor per scaled term
        lab, ver = np.where(m, t_label[e], -1), np.where(m, t_version[e], 0)
        sig = (loc.tobytes(), lab.tobytes(), ver.tobytes(), sf_index.tobytes(), len(local_nodes))
        if sig not in templates:
            n_templates += 1
            templates[sig] = f"element{n_templates}"
            funcs = [
                tuple((int(loc[l, j]), int(lab[l, j]), int(ver[l, j]), (int(sf_index[l, j]),) if sf_index[l, j] else ())
                      for j in range(J) if m[l, j])
                for l in range(L)
            ]
            n_sf = int(scaled[e].sum())
            lines += _element_template_lines(templates[sig], dim, basis_name, field, funcs, len(local_nodes), n_sf, nl)
        if templates[sig] != current:
            current = templates[sig]
            lines.append(f"Element template: {current}")
        lines.append(f"Element: {int(mesh.element_ids[e])}")
        if face_ids is not None:
            lines += [" Faces:", " " + " ".join(map(str, face_ids[e].tolist()))]
        if len(local_nodes):
            lines += [" Nodes:", " " + " ".join(map(str, mesh.node_ids[local_nodes].tolist()))]
        if scaled[e].any():
            lines += [" Scale factors:", " " + fmt(coef[e][scaled[e]])]


def _datapoint_lines(mesh: HermiteMesh, field: str, template: str, lines: list[str]) -> None:
    """Append the mesh's data points (if any) to the ``datapoints`` nodeset, with node template ``template``."""
    if mesh.datapoints is None or not len(mesh.datapoints):
        return
    dp = np.asarray(mesh.datapoints, dtype=np.float64).reshape(-1, 3)
    if not np.isfinite(dp).all():
        raise MeshError("data points contain NaN or infinity")
    ids = mesh.datapoint_ids if mesh.datapoint_ids is not None else np.arange(1, len(dp) + 1)
    lines += [
        "!#nodeset datapoints",
        f"Define node template: {template}",
        "Shape. Dimension=0",
        "#Fields=1",
        f"1) {field}, coordinate, rectangular cartesian, real, #Components=3",
    ]
    lines += [f" {c}. #Values=1 (value)" for c in "xyz"]
    lines.append(f"Node template: {template}")
    for i, p in zip(ids, dp):
        lines += [f"Node: {int(i)}", " " + fmt(p)]


def _group_lines(mesh: HermiteMesh, marker_ids: list[int], face_ids: np.ndarray | None, face_mesh: str,
                 lines: list[str]) -> None:
    """Append the groups (elements, nodes, faces as face elements); the markers go to a ``marker`` group."""
    dim = mesh.dim
    groups = dict(mesh.groups)
    if marker_ids:
        groups.setdefault("marker", MeshGroup())
    for name, g in groups.items():
        if "\n" in name or not name.strip():
            raise MeshError(f"group name {name!r} cannot be written to EX")
        lines.append(f"Group name: {name}")
        node_list = [int(mesh.node_ids[n]) for n in g.nodes] + (marker_ids if name == "marker" else [])
        if node_list:
            lines += ["!#nodeset nodes", "Node group:", ranges(node_list)]
        if len(g.faces) and dim == 3:
            assert face_ids is not None  # a 3-D group with faces: _face_lines numbered them
            lines += ["!#mesh mesh2d, dimension=2, nodeset=nodes", "Element group:",
                      ranges(face_ids[g.faces[:, 0], g.faces[:, 1] - 1])]
        els = g.elements.tolist() + (g.faces[:, 0].tolist() if dim == 2 and len(g.faces) else [])
        if els:
            lines += [f"!#mesh mesh{dim}d, dimension={dim}{face_mesh}, nodeset=nodes", "Element group:",
                      ranges(mesh.element_ids[np.asarray(els, np.int64)])]


def write_datapoints(path: str | os.PathLike, points, markers=None, groups=None, field: str = "data_coordinates",
                     region: str | None = None) -> Path:
    """Write points (and named markers) as a Zinc EX data-point file, as scaffoldfitter reads them: the
    ``datapoints`` nodeset with a 3-component coordinate field ``field``, markers as data points with a
    string field ``marker_name`` in a ``marker`` group, and ``groups`` ``{name: indices into points}`` (e.g.
    the fitted face group's name, which scaffoldfitter projects onto the model's group of the same name).
    Written atomically; :func:`read_datapoints` and cmlibs-zinc read it back."""
    P = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    mk = {str(k): np.asarray(v, dtype=np.float64).reshape(3) for k, v in dict(markers or {}).items()}
    if not np.isfinite(P).all() or not all(np.isfinite(v).all() for v in mk.values()):
        raise MeshError("data points contain NaN or infinity")
    lines = ["EX Version: 3", f"Region: {region or '/'}", "!#nodeset datapoints",
             "Define node template: datapoint", "Shape. Dimension=0", "#Fields=1",
             f"1) {field}, coordinate, rectangular cartesian, real, #Components=3"]
    lines += [f" {c}. #Values=1 (value)" for c in "xyz"]
    lines.append("Node template: datapoint")
    for i, p in enumerate(P, 1):
        lines += [f"Node: {i}", " " + fmt(p)]
    marker_ids = []
    if mk:
        lines += ["Define node template: marker", "Shape. Dimension=0", "#Fields=2",
                  f"1) {field}, coordinate, rectangular cartesian, real, #Components=3"]
        lines += [f" {c}. #Values=1 (value)" for c in "xyz"]
        lines += ["2) marker_name, field, string, #Components=1", " 1. #Values=1 (value)", "Node template: marker"]
        for j, (name, v) in enumerate(mk.items()):
            nid = len(P) + 1 + j
            marker_ids.append(nid)
            lines += [f"Node: {nid}", " " + fmt(v), f" {quote(name)}"]
    for name, idx in dict(groups or {}).items():
        idx = np.asarray(idx, dtype=np.int64).reshape(-1)
        if len(idx):
            lines += [f"Group name: {name}", "!#nodeset datapoints", "Node group:", ranges((idx + 1).tolist())]
    if marker_ids:
        lines += ["Group name: marker", "!#nodeset datapoints", "Node group:", ranges(marker_ids)]
    atomic_write_text(path, "\n".join(lines) + "\n")
    return Path(path)


def _element_template_lines(
    name: str, dim: int, basis_name: str, field: str, funcs: list[tuple], n_nodes: int, n_sf: int, nl: int
) -> list[str]:
    """The ``Define element template`` block for one element map signature."""
    out = [f"Define element template: {name}", f"Shape. Dimension={dim}, {'*'.join(['line'] * dim)}"]
    if n_sf:
        ids = ",".join(["0"] * n_sf)  # Zinc requires identifier 0 for element-type scale factors
        out += ["#Scale factor sets=1", f'  scaling1, #Scale factors={n_sf}, identifiers="element_general({ids})"']
    else:
        out.append("#Scale factor sets=0")
    out += [f"#Nodes={n_nodes}", "#Fields=1", f"1) {field}, coordinate, rectangular cartesian, real, #Components=3"]
    body = [f"  #Nodes={n_nodes}"]
    # Runs of consecutive functions of one basis node with the same local-node expression.
    l = 0
    while l < len(funcs):
        expr = "+".join(str(t[0]) for t in funcs[l]) or "0"
        r = l + 1
        while r < len(funcs) and r // nl == l // nl and ("+".join(str(t[0]) for t in funcs[r]) or "0") == expr:
            r += 1
        run = funcs[l:r]
        body.append(f"  {expr}. #Values={len(run)}")
        body.append("   Value labels: " + " ".join("+".join(label_text(t[1], t[2]) for t in f) or "zero" for f in run))
        if n_sf:
            body.append(
                "   Scale factor indices: "
                + " ".join("+".join("*".join(map(str, t[3])) or "0" for t in f) or "0" for f in run)
            )
        l = r
    sf_key = " scale factor set=scaling1" if n_sf else ""
    for c in "xyz":
        out.append(f" {c}. {basis_name}, no modify, standard node based.{sf_key}")
        out += body
    return out
