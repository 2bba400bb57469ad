"""The EX vocabulary (value labels, bases, value types) and the plain structures a file parses into.

A file is parsed completely into these structures (:mod:`.parse`) before any mesh is built from them
(:mod:`.build`), so a malformed file never yields half a mesh.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from dataclasses import field as dc_field

import numpy as np

from ...mesh import hermite

#: Zinc's node value label names → label index k = k₁ + 2k₂ + 4k₃.
LABEL_INDEX = {name: k for k, name in enumerate(hermite.LABEL_NAMES)}
#: EX 1-D basis names → facemorph basis kinds.
BASIS_KIND = {v: k for k, v in hermite.BASIS_KINDS.items()}
#: Functions per direction of other 1-D bases Zinc knows: fields in them are parsed (to be skipped), not built.
OTHER_BASES = {"constant": 1, "q.Lagrange": 3, "c.Lagrange": 4, "LagrangeHermite": 4, "HermiteLagrange": 4}

VALUE_TYPES = {"real", "integer", "string", "element_xi", "url", "short", "unsigned", "double", "float", "mesh_location"}
COORDINATE_SYSTEMS = {"rectangular cartesian", "cylindrical polar", "spherical polar", "prolate spheroidal",
                      "oblate spheroidal", "fibre"}


def label_text(k: int, v: int) -> str:
    """Label index and version → ``d/ds1(2)`` (the version left out when it is 1)."""
    return hermite.LABEL_NAMES[k] + (f"({v})" if v > 1 else "")


def ranges(ids: Iterable[int]) -> str:
    """Identifiers (a list, an integer array) as EX ranges: ``1..4,7,9..10``."""
    ids = sorted({int(i) for i in ids})
    out, s = [], 0
    while s < len(ids):
        t = s
        while t + 1 < len(ids) and ids[t + 1] == ids[t] + 1:
            t += 1
        out.append(str(ids[s]) if s == t else f"{ids[s]}..{ids[t]}")
        s = t + 1
    return ",".join(out)


@dataclass
class NodeField:
    """A field in a node template: per component, the (label k, version) of each stored value, in file order."""

    name: str
    value_type: str
    coordinate_system: str | None
    layouts: list[list[tuple[int, int]]]
    host_dim: int | None
    line: int


@dataclass
class Node:
    id: int
    line: int
    file: str
    # field name -> (layouts, values): real fields: one float array per component; string: str per component;
    # element_xi: (element id, xi array) per component.
    fields: dict[str, tuple[list[list[tuple[int, int]]], list]] = dc_field(default_factory=dict)


@dataclass
class Term:
    node: int  # 1-based index into the element's node list
    label: int  # label index k (-1 for a legacy value index)
    version: int
    value_index: int  # legacy 1-based value index (0 when labels are used)
    sf: tuple[int, ...]  # 1-based indices into the element's scale factors (all sets, in order)


@dataclass
class ElementComponent:
    name: str
    basis: str
    mode: str  # "node", "grid", "element", "field"
    functions: list[tuple[Term, ...]]  # node mode: terms per basis function (empty tuple: zero)
    n_values: int  # grid / element modes: values per element
    line: int


@dataclass
class ElementField:
    name: str
    value_type: str
    coordinate_system: str | None
    components: list[ElementComponent]
    line: int


@dataclass
class ElementTemplate:
    dim: int
    shape: str
    n_scale_factors: int
    n_nodes: int
    fields: list[ElementField]
    line: int
    file: str


@dataclass
class Element:
    id: int
    dim: int
    line: int
    file: str
    # field name -> (template, node identifiers, scale factors)
    fields: dict[str, tuple[ElementTemplate, np.ndarray, np.ndarray]] = dc_field(default_factory=dict)
    nodes: np.ndarray | None = None  # node identifiers of the last template that had nodes
    faces: list[int] | None = None  # face element identifiers in face order 1..2*dim (-1: none)


@dataclass
class Group:
    name: str
    line: int
    file: str
    nodes: dict[str, list[int]] = dc_field(default_factory=dict)  # nodeset name -> identifiers
    elements: dict[int, list[int]] = dc_field(default_factory=dict)  # dimension -> identifiers


@dataclass
class Region:
    path: str
    nodesets: dict[str, dict[int, Node]] = dc_field(default_factory=dict)
    meshes: dict[int, dict[int, Element]] = dc_field(default_factory=dict)
    groups: dict[str, Group] = dc_field(default_factory=dict)
