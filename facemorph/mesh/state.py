"""A mesh as data: its state dict (what ``torch.save`` stores), the mesh rebuilt from one, and its summary
(the bodies of :class:`~facemorph.mesh.HermiteMesh`'s ``state_dict``, ``from_state_dict`` and ``describe``)."""

from __future__ import annotations

import numpy as np
import torch

from .parts import Marker, MeshGroup

__all__ = ["describe", "from_state_dict", "state_dict"]


def state_dict(mesh) -> dict:
    """:meth:`HermiteMesh.state_dict`."""
    def t(a):
        return torch.as_tensor(np.asarray(a))

    return {
        "version": 1,
        "params": mesh.params.detach(),
        "basis": list(mesh.basis),
        "dof_index": mesh.dof_index,
        "dof_coef": mesh.dof_coef,
        "element_nodes": t(mesh.element_nodes),
        "node_ids": t(mesh.node_ids),
        "param_node": t(mesh.param_node),
        "param_label": t(mesh.param_label),
        "param_version": t(mesh.param_version),
        "element_ids": t(mesh.element_ids),
        "groups": {k: {"elements": t(g.elements), "faces": t(g.faces), "nodes": t(g.nodes)}
                   for k, g in mesh.groups.items()},
        "markers": [{"name": m.name, "element": int(m.element), "xi": t(m.xi)} for m in mesh.markers],
        "datapoints": None if mesh.datapoints is None else t(mesh.datapoints),
        "datapoint_ids": None if mesh.datapoint_ids is None else t(mesh.datapoint_ids),
    }


def from_state_dict(cls, state: dict):
    """:meth:`HermiteMesh.from_state_dict` (``cls``: the class to build)."""
    def n(a):
        return None if a is None else a.cpu().numpy()

    groups = {k: MeshGroup(n(g["elements"]), n(g["faces"]), n(g["nodes"])) for k, g in state["groups"].items()}
    markers = [Marker(m["name"], int(m["element"]), n(m["xi"])) for m in state["markers"]]
    return cls(state["params"], tuple(state["basis"]), state["dof_index"], state["dof_coef"],
               n(state["element_nodes"]), n(state["node_ids"]), n(state["param_node"]), n(state["param_label"]),
               n(state["param_version"]), n(state["element_ids"]), groups, markers, n(state["datapoints"]),
               n(state["datapoint_ids"]))


def describe(mesh) -> dict:
    """:meth:`HermiteMesh.describe`."""
    with torch.no_grad():
        p = mesh.params.reshape(-1, mesh.n_params, 3)[0]
        m = mesh.with_params(p)
        vol = float(m.volume()) if mesh.n_elements else 0.0
        minj = float(m.min_jacobians().min()) if mesh.n_elements else float("nan")
        # Bounding box of the geometry: sampled on the element grid (nodes alone miss bulging faces).
        xi = m.sample_grid(4, include_boundary=True)
        el = torch.arange(mesh.n_elements, device=mesh.device).repeat_interleave(len(xi))
        pts = m.evaluate(el, xi.repeat(mesh.n_elements, 1)) if mesh.n_elements else p[:0]
        bbox = [pts.amin(0).tolist(), pts.amax(0).tolist()] if len(pts) else [[0, 0, 0], [0, 0, 0]]
    return {
        "elements": mesh.n_elements,
        "nodes": mesh.n_nodes,
        "parameters": mesh.n_params,
        "dimension": mesh.dim,
        "basis": mesh.basis_name(),
        "groups": {k: g.sizes() for k, g in sorted(mesh.groups.items())},
        "markers": len(mesh.markers),
        "datapoints": 0 if mesh.datapoints is None else len(mesh.datapoints),
        "measure": "volume" if mesh.dim == 3 else "area",
        "volume": vol,
        "min_jacobian": minj,
        "bbox": bbox,
    }
