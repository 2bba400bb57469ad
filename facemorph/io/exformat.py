"""Zinc EX files: read EX Version 3 (``.exf``), EX Version 2 and legacy ``.exnode`` + ``.exelem``; write EX 3.

The grammar is the one cmlibs-zinc reads and writes (``src/finite_element/import_finite_element.cpp``):

- *nodes*: node templates list each field component's value labels with versions, e.g.
  ``#Values=5 (value,d/ds1(2),d/ds2,d/ds3)``; versions of one label are consecutive (EX 2+), while legacy
  files repeat the whole ``value, derivatives`` block per version.
- *elements*: an element field component lists, for its basis functions in order, runs of
  ``LOCAL_NODES. #Values=N`` with ``Value labels:`` (``value``, ``d/ds1(2)``, ``zero``, general maps such as
  ``d/ds1+d/ds2`` with one local node per term, ``1+1.``) and, with a scale factor set,
  ``Scale factor indices:`` (``0`` unscaled, ``2`` or products ``3*4`` per term). Legacy files use
  ``Value indices:`` into the node's values instead of labels.
- *groups*, *faces* (an element's ``Faces:`` list, faces numbered 1: ξ₁=0, 2: ξ₁=1, 3: ξ₂=0, 4: ξ₂=1,
  5: ξ₃=0, 6: ξ₃=1), *data points* (``!#nodeset datapoints``) and *markers* (nodes with an element_xi field
  ``marker_location`` and a string field ``marker_name``).

Everything the coordinate field's element templates say becomes entries of the mesh's one element DOF map
(``X_e[l] = Σ_j dof_coef[e, l, j] · u[dof_index[e, l, j]]``): node sharing, versions, ``zero`` labels, general
maps and scale factors alike. A file is parsed completely into plain structures first and only then turned
into a :class:`~facemorph.mesh.HermiteMesh`, so a malformed file raises
:class:`~facemorph.errors.FileFormatError` (file, line, reason) and nothing half-read is returned.

Scale factors are taken per element, as the file lists them. (Zinc stores ``global_*`` and ``node_*``
scale factors once per identifier, so a file whose elements disagree on a shared scale factor evaluates with
the last value in Zinc; files Zinc writes never disagree.)

This module imports numpy and torch only.
"""

from __future__ import annotations

import logging
import math
import os
import re
from dataclasses import dataclass, field as dc_field
from pathlib import Path
from typing import Iterable, NamedTuple, Sequence

import numpy as np
import torch

from .. import hermite
from ..errors import FileFormatError, MeshError
from ..mesh import HermiteMesh, Marker, MeshGroup
from .atomic import atomic_write_text

__all__ = ["read_ex", "write_ex", "read_datapoints", "DataPoints", "write_datapoints"]

log = logging.getLogger(__name__)

#: Zinc's node value label names → label index k = k₁ + 2k₂ + 4k₃.
_LABEL_INDEX = {name: k for k, name in enumerate(hermite.LABEL_NAMES)}
#: EX 1-D basis names → facemorph basis kinds.
_BASIS_KIND = {v: k for k, v in hermite.BASIS_KINDS.items()}
#: Functions per direction of other 1-D bases Zinc knows: fields in them are parsed (to be skipped), not built.
_OTHER_BASES = {"constant": 1, "q.Lagrange": 3, "c.Lagrange": 4, "LagrangeHermite": 4, "HermiteLagrange": 4}

_VALUE_TYPES = {"real", "integer", "string", "element_xi", "url", "short", "unsigned", "double", "float", "mesh_location"}
_COORDINATE_SYSTEMS = {"rectangular cartesian", "cylindrical polar", "spherical polar", "prolate spheroidal",
                       "oblate spheroidal", "fibre"}
_TOKEN = re.compile(r"\s*(\S+)")
_INT = re.compile(r"[+-]?\d+$")


# ====================================================================== parsed structures
@dataclass
class _NodeField:
    """A field in a node template: per component, the (label k, version) of each stored value, in file order."""

    name: str
    value_type: str
    coordinate_system: str | None
    layouts: list[list[tuple[int, int]]]
    host_dim: int | None
    line: int


@dataclass
class _Node:
    id: int
    line: int
    file: str
    # field name -> (layouts, values): real fields: one float array per component; string: str per component;
    # element_xi: (element id, xi array) per component.
    fields: dict[str, tuple[list[list[tuple[int, int]]], list]] = dc_field(default_factory=dict)


@dataclass
class _Term:
    node: int  # 1-based index into the element's node list
    label: int  # label index k (-1 for a legacy value index)
    version: int
    value_index: int  # legacy 1-based value index (0 when labels are used)
    sf: tuple[int, ...]  # 1-based indices into the element's scale factors (all sets, in order)


@dataclass
class _ElementComponent:
    name: str
    basis: str
    mode: str  # "node", "grid", "element", "field"
    functions: list[tuple[_Term, ...]]  # node mode: terms per basis function (empty tuple: zero)
    n_values: int  # grid / element modes: values per element
    line: int


@dataclass
class _ElementField:
    name: str
    value_type: str
    coordinate_system: str | None
    components: list[_ElementComponent]
    line: int


@dataclass
class _ElementTemplate:
    dim: int
    shape: str
    n_scale_factors: int
    n_nodes: int
    fields: list[_ElementField]
    line: int
    file: str


@dataclass
class _Element:
    id: int
    dim: int
    line: int
    file: str
    # field name -> (template, node identifiers, scale factors)
    fields: dict[str, tuple[_ElementTemplate, np.ndarray, np.ndarray]] = dc_field(default_factory=dict)
    nodes: np.ndarray | None = None  # node identifiers of the last template that had nodes
    faces: list[int] | None = None  # face element identifiers in face order 1..2*dim (-1: none)


@dataclass
class _Group:
    name: str
    line: int
    file: str
    nodes: dict[str, list[int]] = dc_field(default_factory=dict)  # nodeset name -> identifiers
    elements: dict[int, list[int]] = dc_field(default_factory=dict)  # dimension -> identifiers


@dataclass
class _Region:
    path: str
    nodesets: dict[str, dict[int, _Node]] = dc_field(default_factory=dict)
    meshes: dict[int, dict[int, _Element]] = dc_field(default_factory=dict)
    groups: dict[str, _Group] = dc_field(default_factory=dict)


# ====================================================================== the cursor
class _Cursor:
    """A position in the text (line, column) with token, number and rest-of-line reads that know the line."""

    def __init__(self, path: str, text: str) -> None:
        self.path = path
        self.text = text
        self.lines = text.splitlines()
        self.i = 0
        self.c = 0

    @property
    def lineno(self) -> int:
        return min(self.i, max(len(self.lines) - 1, 0)) + 1

    def error(self, reason: str, line: int | None = None) -> FileFormatError:
        return FileFormatError(self.path, self.lineno if line is None else line, reason)

    def skip(self) -> bool:
        """Skip white space over lines; False at the end of the file."""
        while self.i < len(self.lines):
            m = _TOKEN.match(self.lines[self.i], self.c)
            if m:
                self.c = m.start(1)
                return True
            self.i += 1
            self.c = 0
        return False

    def peek_line(self) -> str | None:
        """The rest of the current line from the next non-blank character, without consuming it."""
        return self.lines[self.i][self.c :].rstrip() if self.skip() else None

    def rest(self, what: str) -> str:
        """Consume and return the rest of the current line (stripped)."""
        if not self.skip():
            raise self.error(f"unexpected end of file while reading {what} (truncated file?)")
        s = self.lines[self.i][self.c :].strip()
        self.i += 1
        self.c = 0
        return s

    def expect(self, pattern: str, expected: str) -> tuple[re.Match, int]:
        """Consume the next line, which must match ``pattern``: the match and the line's number."""
        self.skip()
        ln = self.lineno
        text = self.rest(expected)
        m = re.fullmatch(pattern, text)
        if not m:
            raise self.error(f"expected {expected}, got {text!r}", ln)
        return m, ln

    def token(self, what: str) -> str:
        if not self.skip():
            raise self.error(f"unexpected end of file while reading {what} (truncated file?)")
        m = _TOKEN.match(self.lines[self.i], self.c)
        self.c = m.end(1)
        return m.group(1)

    def peek_token(self) -> str | None:
        if not self.skip():
            return None
        return _TOKEN.match(self.lines[self.i], self.c).group(1)

    def _chunks(self, n: int, what: str, noun: str) -> list[tuple[int, list[str]]]:
        """``n`` tokens as (line number, tokens) chunks, a whole line at a time where it holds no more."""
        chunks: list[tuple[int, list[str]]] = []
        got = 0
        while got < n:
            if not self.skip():
                raise self.error(f"unexpected end of file after {got} of {n} {noun} of {what} (truncated file?)")
            ln = self.lineno
            toks = self.lines[self.i][self.c :].split()
            if len(toks) <= n - got:
                self.i += 1
                self.c = 0
            else:
                toks = [self.token(what) for _ in range(n - got)]
            chunks.append((ln, toks))
            got += len(toks)
        return chunks

    def floats(self, n: int, what: str) -> np.ndarray:
        """``n`` finite real numbers over any number of lines."""
        out: list[float] = []
        for ln, toks in self._chunks(n, what, "values"):
            try:
                vals = [float(t) for t in toks]
            except ValueError:
                k = next(k for k, t in enumerate(toks) if not _is_float(t))
                raise self.error(
                    f"{what}: expected {n} values, found {len(out) + k} before {toks[k]!r} (wrong value count)", ln
                )
            bad = [t for t, v in zip(toks, vals) if not math.isfinite(v)]
            if bad:
                raise self.error(f"{what}: value {bad[0]!r} is not finite (NaN or infinity)", ln)
            out.extend(vals)
        return np.asarray(out, dtype=np.float64)

    def ints(self, n: int, what: str) -> list[int]:
        """``n`` integers over any number of lines."""
        out: list[int] = []
        for ln, toks in self._chunks(n, what, "identifiers"):
            for k, t in enumerate(toks):
                if not _INT.match(t):
                    raise self.error(f"{what}: expected {n} integers, found {len(out)} before {t!r} (wrong value count)", ln)
                out.append(int(t))
        return out

    def string(self, what: str) -> str:
        """A quoted ("..." or '...', backslash escapes) or white-space delimited string."""
        if not self.skip():
            raise self.error(f"unexpected end of file while reading {what} (truncated file?)")
        line = self.lines[self.i]
        q = line[self.c]
        if q not in "\"'":
            return self.token(what)
        out, j = [], self.c + 1
        while j < len(line):
            ch = line[j]
            if ch == "\\" and j + 1 < len(line):
                nxt = line[j + 1]
                out.append({"n": "\n", "t": "\t", "r": "\r"}.get(nxt, nxt))
                j += 2
                continue
            if ch == q:
                self.c = j + 1
                return "".join(out)
            out.append(ch)
            j += 1
        raise self.error(f"unterminated quoted string in {what}")

    def expect_no_more_numbers(self, what: str) -> None:
        """Raise if the next token is a number: a block had more values than its header declares."""
        tok = self.peek_token()
        if tok is not None and _is_float(tok):
            raise self.error(f"{what}: more values than the template declares (wrong value count); next is {tok!r}")


# ====================================================================== parsing
def _is_float(tok: str) -> bool:
    try:
        float(tok)
    except ValueError:
        return False
    return True


def _split_label(tok: str, cur: _Cursor) -> tuple[int, int]:
    """``d/ds1(2)`` → (label index, version)."""
    m = re.fullmatch(r"\s*([^()\s]+)\s*(?:\((\d+)\))?\s*", tok)
    if not m or m.group(1) not in _LABEL_INDEX:
        raise cur.error(f"unknown node value label {tok.strip()!r}; expected one of {', '.join(hermite.LABEL_NAMES)}")
    v = int(m.group(2)) if m.group(2) else 1
    if v < 1:
        raise cur.error(f"invalid version in {tok!r}")
    return _LABEL_INDEX[m.group(1)], v


class _Parser:
    """Reads one EX file into :class:`_Region` structures (no mesh building here)."""

    def __init__(self, path: str, text: str, regions: dict[str, _Region] | None = None) -> None:
        self.cur = _Cursor(path, text)
        self.regions: dict[str, _Region] = {} if regions is None else regions
        self.version = 1
        self.region: _Region | None = None
        self.group: _Group | None = None
        self.nodeset: str = "nodes"
        self.mesh_dim: int | None = None
        self.node_templates: dict[str, list[_NodeField]] = {}
        self.element_templates: dict[str, _ElementTemplate] = {}
        self.node_template: list[_NodeField] | None = None
        self.element_template: _ElementTemplate | None = None

    # ------------------------------------------------------------------ driver
    def parse(self) -> dict[str, _Region]:
        cur = self.cur
        first = cur.peek_line()
        if first is not None and first.startswith("EX Version"):
            m = re.fullmatch(r"EX Version\s*:\s*(\d+)\s*", cur.rest("EX Version"))
            if not m or int(m.group(1)) not in (2, 3):
                raise cur.error(f"unsupported EX Version line {first!r}; expected 2 or 3", cur.lineno - 1)
            self.version = int(m.group(1))
        while True:
            line = cur.peek_line()
            if line is None:
                break
            ln = cur.lineno
            if line.startswith("!"):
                self._directive(cur.rest("directive"), ln)
            elif line.startswith("Region"):
                self._region_line(cur.rest("Region"), ln)
            elif line.startswith("Group name"):
                self._group_line(cur.rest("Group name"), ln)
            elif line.startswith("Define node template"):
                self._define_node_template(cur.rest("Define node template"), ln)
            elif line.startswith("Define element template"):
                self._define_element_template(cur.rest("Define element template"), ln)
            elif line.startswith("Node template"):
                self._select_template(cur.rest("Node template"), ln, self.node_templates, "node")
            elif line.startswith("Element template"):
                self._select_template(cur.rest("Element template"), ln, self.element_templates, "element")
            elif line.startswith("Node group"):
                cur.rest("Node group")
                self._group_list(ln, nodes=True)
            elif line.startswith("Element group"):
                cur.rest("Element group")
                self._group_list(ln, nodes=False)
            elif line.startswith("Node:"):
                self._node(ln)
            elif line.startswith("Element:"):
                self._element(ln)
            elif line.startswith("Shape") and self.version < 3:
                self._legacy_shape(cur.rest("Shape"), ln)
            elif line.startswith("#Fields") and self.version < 3:
                self._ensure_region(ln)
                self.mesh_dim = None
                self.node_template = self._node_fields()
            elif line.startswith("Values") or line.startswith("Time sequence"):
                feature = line.split(":")[0]
                raise cur.error(f"unsupported EX feature {feature!r} (constant/indexed fields or time sequences)")
            else:
                last = cur.i == len(cur.lines) - 1 and not cur.text.endswith("\n")
                raise cur.error(f"unexpected text {line[:60]!r}" + (" on the last line, which has no newline: the file "
                                                                    "is cut short (truncated?)" if last else ""))
        return self.regions

    def _ensure_region(self, ln: int) -> _Region:
        if self.region is None:
            if self.version >= 3:
                raise self.cur.error("a Region: line is required before nodes and elements in EX Version 3", ln)
            self.region = self.regions.setdefault("/", _Region("/"))
        return self.region

    # ------------------------------------------------------------------ directives, regions, groups
    def _directive(self, text: str, ln: int) -> None:
        m = re.match(r"!#\s*(nodeset|mesh)\s+([^,\s]+)\s*(.*)$", text)
        if not m:
            return  # a comment
        kv = _key_values(m.group(3), self.cur, ln)
        if m.group(1) == "nodeset":
            name = m.group(2)
            if name not in ("nodes", "datapoints"):
                raise self.cur.error(f"unsupported nodeset {name!r}; expected nodes or datapoints", ln)
            self.nodeset, self.mesh_dim = name, None
        else:
            try:
                self.mesh_dim = int(kv["dimension"])
            except (KeyError, ValueError):
                raise self.cur.error("mesh directive needs dimension=N", ln)
            if not 1 <= self.mesh_dim <= 3:
                raise self.cur.error(f"invalid mesh dimension {self.mesh_dim}", ln)
            self.nodeset = "nodes"
        self.node_template = self.element_template = None

    def _region_line(self, text: str, ln: int) -> None:
        m = re.fullmatch(r"Region\s*:\s*(\S.*?)\s*", text)
        if not m or not m.group(1).startswith("/"):
            raise self.cur.error(f"invalid region line {text!r}: the path must start with '/'", ln)
        path = m.group(1).rstrip("/") or "/"
        self.region = self.regions.setdefault(path, _Region(path))
        self.group = None
        self.node_templates, self.element_templates = {}, {}
        self.node_template = self.element_template = None

    def _group_line(self, text: str, ln: int) -> None:
        m = re.fullmatch(r"Group name\s*:\s*(.*?)\s*", text)
        if not m or not m.group(1):
            raise self.cur.error("missing group name", ln)
        region = self._ensure_region(ln)
        self.group = region.groups.setdefault(m.group(1), _Group(m.group(1), ln, self.cur.path))
        if self.version >= 3:
            self.node_template = self.element_template = None

    def _group_list(self, ln: int, nodes: bool) -> None:
        if self.group is None:
            raise self.cur.error(f"{'Node' if nodes else 'Element'} group: outside a Group name: block", ln)
        if not nodes and self.mesh_dim is None:
            raise self.cur.error("Element group: needs a !#mesh directive before it", ln)
        text = self.cur.rest("group identifiers")
        while text.rstrip().endswith(","):
            text += " " + self.cur.rest("group identifiers")
        ids: list[int] = []
        for part in text.split(","):
            part = part.strip()
            m = re.fullmatch(r"(\d+)(?:\s*\.\.\s*(\d+))?", part)
            if not m:
                raise self.cur.error(f"malformed identifier range {part!r} in group {self.group.name!r}", ln)
            a = int(m.group(1))
            b = int(m.group(2)) if m.group(2) else a
            if b < a:
                raise self.cur.error(f"decreasing range {part!r} in group {self.group.name!r}", ln)
            ids.extend(range(a, b + 1))
        region = self.region
        if nodes:
            known = region.nodesets.get(self.nodeset, {})
            missing = [i for i in ids if i not in known]
            if missing:
                raise self.cur.error(
                    f"group {self.group.name!r} names {self.nodeset} {missing[:5]} that are not defined", ln
                )
            self.group.nodes.setdefault(self.nodeset, []).extend(ids)
        else:
            known = region.meshes.get(self.mesh_dim, {})
            missing = [i for i in ids if i not in known]
            if missing:
                raise self.cur.error(
                    f"group {self.group.name!r} names {self.mesh_dim}-D elements {missing[:5]} that are not defined", ln
                )
            self.group.elements.setdefault(self.mesh_dim, []).extend(ids)

    def _select_template(self, text: str, ln: int, table: dict, kind: str) -> None:
        m = re.fullmatch(r"\w+ template\s*:\s*(\S+)\s*", text)
        if not m or m.group(1) not in table:
            raise self.cur.error(f"{kind} template {text.split(':', 1)[-1].strip()!r} is not defined", ln)
        if kind == "node":
            self.node_template = table[m.group(1)]
        else:
            self.element_template = table[m.group(1)]

    # ------------------------------------------------------------------ node templates
    def _define_node_template(self, text: str, ln: int) -> None:
        m = re.fullmatch(r"Define node template\s*:\s*(\S+)\s*", text)
        if not m:
            raise self.cur.error("missing node template name", ln)
        if self.mesh_dim is not None:
            raise self.cur.error("node template inside a !#mesh block", ln)
        self._ensure_region(ln)
        self.cur.expect(r"Shape\.\s*Dimension\s*=\s*0\s*", "'Shape. Dimension=0' in a node template")
        self.node_templates[m.group(1)] = self._node_fields()
        self.node_template = None

    def _node_fields(self) -> list[_NodeField]:
        m, _ = self.cur.expect(r"#Fields\s*=\s*(\d+)\s*", "'#Fields=N'")
        return [self._node_field() for _ in range(int(m.group(1)))]

    def _field_header(self, what: str) -> tuple[str, str, str | None, int, dict[str, str], bool, int]:
        """``1) name, coordinate, rectangular cartesian, real, #Components=3[, key=value...]``."""
        ln = self.cur.lineno
        text = self.cur.rest(what)
        m = re.fullmatch(r"\d+\)\s*(.*)", text)
        if not m:
            raise self.cur.error(f"expected a field header 'N) name, ...', got {text!r}", ln)
        parts = [p.strip() for p in m.group(1).split(",")]
        if len(parts) < 3 or not parts[0]:
            raise self.cur.error(f"malformed field header {text!r}", ln)
        name, rest = parts[0], parts[2:]
        value_type, cs, n_comp, kv, constant = None, None, None, {}, False
        for p in rest:
            if p.startswith("#Components"):
                mm = re.fullmatch(r"#Components\s*=\s*(\d+)", p)
                if not mm or int(mm.group(1)) < 1:
                    raise self.cur.error(f"invalid {p!r} in field {name!r}", ln)
                n_comp = int(mm.group(1))
            elif p in ("constant", "indexed"):
                constant = True
            elif p.startswith("Index_field"):
                raise self.cur.error(f"indexed field {name!r} is not supported", ln)
            elif "=" in p:
                k, v = p.split("=", 1)
                if k.strip() == "focus" and cs:
                    continue
                kv[k.strip()] = v.strip()
            elif p in _COORDINATE_SYSTEMS or p.split()[0] in ("prolate", "oblate"):
                cs = p.split(" focus")[0].strip()
            elif p in _VALUE_TYPES:
                value_type = p
            else:
                raise self.cur.error(f"unknown field attribute {p!r} in field {name!r}", ln)
        if n_comp is None:
            raise self.cur.error(f"field {name!r} is missing #Components=N", ln)
        if "time sequence" in kv:
            raise self.cur.error(f"field {name!r}: time sequences are not supported", ln)
        return name, value_type or "real", cs, n_comp, kv, constant, ln

    def _node_field(self) -> _NodeField:
        name, value_type, cs, n_comp, kv, constant, ln = self._field_header("node field header")
        if constant:
            raise self.cur.error(f"constant/indexed field {name!r} is not supported", ln)
        host_dim = None
        if value_type == "element_xi":
            key = "host mesh dimension" if self.version >= 2 else "mesh dimension"
            if key in kv:
                try:
                    host_dim = int(kv[key])
                except ValueError:
                    raise self.cur.error(f"invalid {key} in field {name!r}", ln)
        layouts = []
        for c in range(n_comp):
            cln = self.cur.lineno
            text = self.cur.rest(f"component {c + 1} of field {name!r}")
            layouts.append(self._component_layout(text, name, cln))
        return _NodeField(name, value_type, cs, layouts, host_dim, ln)

    def _component_layout(self, text: str, name: str, ln: int) -> list[tuple[int, int]]:
        if self.version >= 2:
            m = re.fullmatch(r"([^.]+)\.\s*#Values\s*=\s*(\d+)\s*\((.*)\)\s*(.*?)", text)
            if not m:
                raise self.cur.error(f"expected 'NAME. #Values=N (labels)' for field {name!r}, got {text!r}", ln)
            n = int(m.group(2))
            layout: list[tuple[int, int]] = []
            seen = set()
            for tok in [t for t in m.group(3).split(",") if t.strip()]:
                k, nv = _split_label(tok, self.cur)
                if k in seen:
                    raise self.cur.error(f"label {hermite.LABEL_NAMES[k]} repeated in field {name!r}", ln)
                seen.add(k)
                layout.extend((k, v) for v in range(1, nv + 1))
            if len(layout) != n:
                raise self.cur.error(
                    f"field {name!r}: #Values={n} but the labels list {len(layout)} values (wrong value count)", ln
                )
            return layout
        m = re.fullmatch(
            r"([^.]+)\.\s*Value index\s*=\s*\d+\s*,\s*#Derivatives\s*=\s*(\d+)\s*(\(([^)]*)\))?"
            r"\s*(,\s*#Versions\s*=\s*(\d+))?\s*",
            text,
        )
        if not m:
            raise self.cur.error(
                f"expected 'NAME. Value index=N, #Derivatives=N (...)' for field {name!r}, got {text!r}", ln
            )
        nd = int(m.group(2))
        labels = [0]
        if nd:
            if not m.group(4):
                raise self.cur.error(f"field {name!r}: #Derivatives={nd} needs a list of derivative names", ln)
            for tok in m.group(4).split(","):
                k, v = _split_label(tok, self.cur)
                if v != 1:
                    raise self.cur.error("per-derivative versions need EX Version 2", ln)
                labels.append(k)
            if len(labels) != nd + 1:
                raise self.cur.error(f"field {name!r}: #Derivatives={nd} but {len(labels) - 1} are named", ln)
        nv = int(m.group(6)) if m.group(6) else 1
        return [(k, v) for v in range(1, nv + 1) for k in labels]

    # ------------------------------------------------------------------ nodes
    def _node(self, ln: int) -> None:
        cur = self.cur
        region = self._ensure_region(ln)
        if self.mesh_dim is not None:
            raise cur.error("Node: inside a !#mesh block", ln)
        text = cur.rest("Node")
        m = re.fullmatch(r"Node\s*:\s*(\d+)\s*", text)
        if not m:
            raise cur.error(f"expected 'Node: N', got {text!r}", ln)
        nid = int(m.group(1))
        nodes = region.nodesets.setdefault(self.nodeset, {})
        node = nodes.get(nid)
        if self.group is not None and self.version >= 3:
            raise cur.error("Node: is not allowed in a group definition in EX Version 3; use Node group:", ln)
        if self.node_template is None:
            if node is None:
                raise cur.error(f"node {nid} has no node template (define one before it)", ln)
        else:
            if node is None:
                node = nodes[nid] = _Node(nid, ln, cur.path)
            for f in self.node_template:
                what = f"node {nid} field {f.name!r}"
                if f.value_type == "string":
                    vals: list = [cur.string(what) for _ in f.layouts]
                elif f.value_type == "element_xi":
                    vals = [self._element_xi(f, what) for _ in f.layouts]
                else:  # real and integer values
                    vals = [cur.floats(len(lay), what) for lay in f.layouts]
                node.fields[f.name] = (f.layouts, vals)
            cur.expect_no_more_numbers(f"node {nid}")
        if self.group is not None and node is not None:
            self.group.nodes.setdefault(self.nodeset, []).append(nid)

    def _element_xi(self, f: _NodeField, what: str) -> tuple[int, np.ndarray]:
        """``ELEMENT xi1 .. xiD`` (EX 2+) or legacy ``[REGION] E<lement>|F<ace>|L<ine> ELEMENT DIM xi1 .. xiD``."""
        cur = self.cur
        tok = cur.token(what)
        if not _INT.match(tok):
            if self.version >= 2:
                raise cur.error(f"{what}: expected an element identifier, got {tok!r}")
            tok = cur.token(what)
            if not _INT.match(tok):  # the first word was a region path; this one is the element type
                tok = cur.token(what)
            if not _INT.match(tok):
                raise cur.error(f"{what}: expected an element identifier, got {tok!r}")
            d = cur.ints(1, what)[0]
            f.host_dim = f.host_dim or d
        if f.host_dim is None or not 1 <= f.host_dim <= 3:
            raise cur.error(f"{what}: element_xi field without a valid host mesh dimension")
        return int(tok), cur.floats(f.host_dim, what)

    # ------------------------------------------------------------------ element templates
    def _define_element_template(self, text: str, ln: int) -> None:
        m = re.fullmatch(r"Define element template\s*:\s*(\S+)\s*", text)
        if not m:
            raise self.cur.error("missing element template name", ln)
        if self.mesh_dim is None:
            raise self.cur.error("element template needs a !#mesh directive before it", ln)
        self._ensure_region(ln)
        sln = self.cur.lineno
        dim, shape = self._shape(self.cur.rest("element Shape"), sln)
        if dim != self.mesh_dim:
            raise self.cur.error(f"shape dimension {dim} does not match the mesh dimension {self.mesh_dim}", sln)
        self.element_templates[m.group(1)] = self._element_header(dim, shape, ln)
        self.element_template = None

    def _shape(self, text: str, ln: int) -> tuple[int, str]:
        m = re.fullmatch(r"Shape\.\s*Dimension\s*=\s*(\d+)\s*(?:,\s*(.*?))?\s*", text)
        if not m:
            raise self.cur.error(f"expected 'Shape. Dimension=N[, shape]', got {text!r}", ln)
        dim = int(m.group(1))
        if dim > 3:
            raise self.cur.error(f"invalid dimension {dim}", ln)
        shape = m.group(2) or "*".join(["line"] * dim)
        return dim, shape.replace(" ", "")

    def _legacy_shape(self, text: str, ln: int) -> None:
        """EX < 3: ``Shape.`` starts a new node (dimension 0) or element header."""
        self._ensure_region(ln)
        dim, shape = self._shape(text, ln)
        if dim == 0:
            self.mesh_dim = None
            return
        self.mesh_dim = dim
        self.element_template = self._element_header(dim, shape, ln)

    def _element_header(self, dim: int, shape: str, ln: int) -> _ElementTemplate:
        cur = self.cur
        m, _ = cur.expect(r"#Scale factor sets\s*=\s*(\d+)\s*", "'#Scale factor sets=N'")
        sets: dict[str, tuple[int, int]] = {}  # name -> (offset, count)
        total = 0
        for _ in range(int(m.group(1))):
            mm, _ = cur.expect(
                r"(.+?)\s*,\s*#Scale factors\s*=\s*(\d+)\s*(?:,\s*identifiers\s*=\s*\"[^\"]*\")?\s*",
                "a scale factor set 'NAME, #Scale factors=N[, identifiers=\"...\"]'",
            )
            sets[mm.group(1).strip()] = (total, int(mm.group(2)))
            total += int(mm.group(2))
        m, _ = cur.expect(r"#Nodes\s*=\s*(\d+)\s*", "'#Nodes=N'")
        n_nodes = int(m.group(1))
        m, _ = cur.expect(r"#Fields\s*=\s*(\d+)\s*", "'#Fields=N'")
        fields = [self._element_field(dim, sets, n_nodes) for _ in range(int(m.group(1)))]
        return _ElementTemplate(dim, shape, total, n_nodes, fields, ln, cur.path)

    def _element_field(self, dim: int, sets: dict[str, tuple[int, int]], n_nodes: int) -> _ElementField:
        name, value_type, cs, n_comp, kv, constant, ln = self._field_header("element field header")
        comps = []
        for _ in range(n_comp):
            comps.append(self._element_component(name, dim, sets, n_nodes, constant))
        return _ElementField(name, value_type, cs, comps, ln)

    def _element_component(
        self, fname: str, dim: int, sets: dict[str, tuple[int, int]], n_nodes: int, constant: bool
    ) -> _ElementComponent:
        cur = self.cur
        ln = cur.lineno
        text = cur.rest(f"component of element field {fname!r}")
        if constant:
            m = re.fullmatch(r"([^.]+)\..*", text)
            return _ElementComponent(m.group(1).strip() if m else "?", "", "field", [], 0, ln)
        m = re.fullmatch(r"([^.]+)\.\s*([^,]+?)\s*,\s*([^,]+?)\s*,\s*([^.]+?)\s*\.\s*(.*)", text)
        if not m:
            raise cur.error(f"expected 'NAME. BASIS, MODIFY, MAPPING.' for field {fname!r}, got {text!r}", ln)
        cname, basis, modify, mapping, extra = (g.strip() for g in m.groups())
        if modify != "no modify":
            raise cur.error(f"field {fname!r}: basis modify {modify!r} is not supported (only 'no modify')", ln)
        factors = basis.split("*")
        kinds = [_BASIS_KIND.get(b) for b in factors]
        known = all(k is not None or b in _OTHER_BASES for k, b in zip(kinds, factors))
        if not known or len(factors) != dim:
            raise cur.error(
                f"field {fname!r}: unknown or unsupported basis {basis!r} for a {dim}-D element "
                "(facemorph reads products of c.Hermite and l.Lagrange)",
                ln,
            )
        n_funcs = 1
        for k, b in zip(kinds, factors):
            n_funcs *= 4 if k == "hermite" else 2 if k == "linear" else _OTHER_BASES[b]
        kv = _key_values(extra, cur, ln) if extra else {}
        if mapping == "grid based":
            gl = cur.lineno
            gkv = _key_values(cur.rest("grid based #xi"), cur, gl)
            try:
                counts = [int(gkv[f"#xi{d + 1}"]) for d in range(dim)]
            except (KeyError, ValueError):
                raise cur.error(f"field {fname!r}: grid based component needs #xi1..#xi{dim}", gl)
            return _ElementComponent(cname, basis, "grid", [], int(np.prod([n + 1 for n in counts])), ln)
        if mapping == "element based":
            return _ElementComponent(cname, basis, "element", [], n_funcs, ln)
        if mapping == "field based":
            return _ElementComponent(cname, basis, "field", [], 0, ln)
        if mapping not in ("standard node based", "general node based"):
            raise cur.error(f"field {fname!r}: unknown parameter mapping {mapping!r}", ln)
        if self.version >= 2:
            sf_set = kv.get("scale factor set")
            if sf_set is not None and sf_set not in sets:
                raise cur.error(f"field {fname!r}: scale factor set {sf_set!r} is not defined", ln)
        else:
            sf_set = basis if basis in sets else None
        offset, count = sets[sf_set] if sf_set is not None else (0, 0)
        cur.expect(r"#Nodes\s*=\s*(\d+)\s*", "'#Nodes=N'")
        functions: list[tuple[_Term, ...]] = []
        while len(functions) < n_funcs:
            mm, gl = cur.expect(
                r"([0-9+\s]+)\.\s*#Values\s*=\s*(\d+)\s*",
                f"'NODES. #Values=N' for basis function {len(functions) + 1} of {n_funcs} "
                f"(field {fname!r} component {cname})",
            )
            local = [int(t) for t in mm.group(1).replace(" ", "").split("+")]
            nv = int(mm.group(2))
            if nv < 1 or len(functions) + nv > n_funcs:
                raise cur.error(f"#Values={nv} exceeds the {n_funcs} basis functions of {basis}", gl)
            if any(n < 0 or n > n_nodes for n in local) or (0 in local and len(local) > 1):
                raise cur.error(f"local node index {mm.group(1).strip()!r} out of range 1..{n_nodes}", gl)
            n_terms = 0 if local == [0] else len(local)
            mv, vl = cur.expect(r"Value (labels|indices)\s*:\s*(.*)", "'Value labels:' or 'Value indices:'")
            toks = mv.group(2).split()
            if len(toks) != nv:
                raise cur.error(f"#Values={nv} but {len(toks)} value labels/indices are given (wrong value count)", vl)
            terms: list[list[tuple[int, int, int]]] = []  # per function: (label, version, value_index)
            for tok in toks:
                if mv.group(1) == "indices":
                    if self.version >= 2:
                        raise cur.error("'Value indices:' is only allowed in legacy (EX Version 1) files", vl)
                    if not _INT.match(tok) or int(tok) < 0:
                        raise cur.error(f"invalid value index {tok!r}", vl)
                    terms.append([] if int(tok) == 0 or n_terms == 0 else [(-1, 1, int(tok))])
                elif tok == "zero":
                    terms.append([])
                else:
                    parts = re.findall(r"[^+()]+(?:\(\d+\))?", tok)
                    if "+".join(parts) != tok:
                        raise cur.error(f"malformed value label expression {tok!r}", vl)
                    if n_terms == 0 or len(parts) != n_terms:
                        raise cur.error(
                            f"value label expression {tok!r} has {len(parts)} terms but the local nodes "
                            f"{mm.group(1).strip()!r} give {n_terms}",
                            vl,
                        )
                    terms.append([(*_split_label(p, cur), 0) for p in parts])
            scales: list[list[tuple[int, ...]]] = [[()] * len(t) for t in terms]
            if count > 0 or self.version < 2:
                ms, sl = cur.expect(r"Scale factor indices\s*:\s*(.*)", "'Scale factor indices:'")
                stoks = ms.group(1).split()
                if len(stoks) != nv:
                    raise cur.error(f"#Values={nv} but {len(stoks)} scale factor index expressions are given", sl)
                for f, stok in enumerate(stoks):
                    per_term = stok.split("+")
                    if len(per_term) != max(len(terms[f]), 1) and not (self.version < 2 and not terms[f]):
                        raise cur.error(f"scale factor expression {stok!r} does not match the number of terms", sl)
                    for t, expr in enumerate(per_term[: len(terms[f])]):
                        idx = tuple(int(s) for s in expr.split("*")) if re.fullmatch(r"\d+(\*\d+)*", expr) else None
                        if idx is None:
                            raise cur.error(f"malformed scale factor index expression {stok!r}", sl)
                        if idx == (0,):
                            idx = ()
                        elif any(not (offset < i <= offset + count) for i in idx):
                            raise cur.error(
                                f"scale factor index in {stok!r} outside its set ({offset + 1}..{offset + count})", sl
                            )
                        scales[f][t] = idx
            for f in range(nv):
                functions.append(
                    tuple(
                        _Term(local[t], lab, ver, vi, scales[f][t]) for t, (lab, ver, vi) in enumerate(terms[f])
                    )
                )
        return _ElementComponent(cname, basis, "node", functions, 0, ln)

    # ------------------------------------------------------------------ elements
    def _element(self, ln: int) -> None:
        cur = self.cur
        region = self._ensure_region(ln)
        if self.mesh_dim is None:
            raise cur.error("Element: outside a !#mesh block (or legacy Shape header)", ln)
        if self.group is not None and self.version >= 3:
            raise cur.error("Element: is not allowed in a group definition in EX Version 3; use Element group:", ln)
        text = cur.rest("Element")
        if self.version >= 2:
            m = re.fullmatch(r"Element\s*:\s*(\d+)\s*", text)
            eid = int(m.group(1)) if m else None
        else:
            m = re.fullmatch(r"Element\s*:\s*(\d+)\s+(\d+)\s+(\d+)\s*", text)
            eid = next((int(g) for g in m.groups() if int(g)), 0) if m else None
        if eid is None:
            raise cur.error(f"expected 'Element: N', got {text!r}", ln)
        mesh = region.meshes.setdefault(self.mesh_dim, {})
        el = mesh.get(eid)
        tmpl = self.element_template
        if tmpl is None and el is None:
            raise cur.error(f"element {eid} has no element template (define one before it)", ln)
        if el is None:
            el = mesh[eid] = _Element(eid, self.mesh_dim, ln, cur.path)
        if tmpl is not None:
            n_faces = 2 * self.mesh_dim if self.mesh_dim > 1 else 0
            if (cur.peek_line() or "").startswith("Faces"):
                cur.rest("Faces")
                if self.version >= 2:  # -1: no face
                    el.faces = [max(f, -1) for f in cur.ints(n_faces, f"element {eid} faces")]
                else:  # legacy ELEMENT FACE LINE triples; all zero: no face
                    trip = cur.ints(3 * n_faces, f"element {eid} faces")
                    el.faces = [next((t for t in trip[3 * i : 3 * i + 3] if t), -1) for i in range(n_faces)]
                # Zinc creates the face elements a Faces list names when they are not defined yet.
                faces_mesh = region.meshes.setdefault(self.mesh_dim - 1, {})
                for fid in el.faces:
                    if fid >= 0 and fid not in faces_mesh:
                        faces_mesh[fid] = _Element(fid, self.mesh_dim - 1, ln, cur.path)
            values_needed = sum(c.n_values for f in tmpl.fields for c in f.components if c.mode in ("grid", "element"))
            if values_needed:
                vl = cur.lineno
                if not cur.rest("element Values").startswith("Values"):
                    raise cur.error(f"element {eid}: expected 'Values:'", vl)
                cur.floats(values_needed, f"element {eid} values")
            nodes = np.zeros(0, dtype=np.int64)
            if tmpl.n_nodes:
                nl = cur.lineno
                if not cur.rest("element Nodes").startswith("Nodes"):
                    raise cur.error(f"element {eid}: expected 'Nodes:'", nl)
                nodes = np.asarray(cur.ints(tmpl.n_nodes, f"element {eid} nodes"), dtype=np.int64)
                el.nodes = nodes
            sf = np.zeros(0)
            if tmpl.n_scale_factors:
                sl = cur.lineno
                if not cur.rest("element Scale factors").startswith("Scale factors"):
                    raise cur.error(f"element {eid}: expected 'Scale factors:'", sl)
                sf = cur.floats(tmpl.n_scale_factors, f"element {eid} scale factors")
            cur.expect_no_more_numbers(f"element {eid}")
            for f in tmpl.fields:
                el.fields[f.name] = (tmpl, nodes, sf)
        if self.group is not None:
            self.group.elements.setdefault(self.mesh_dim, []).append(eid)


def _key_values(text: str, cur: _Cursor, ln: int) -> dict[str, str]:
    """``, key=value, key=value`` (leading comma optional) → dict."""
    out = {}
    for part in [p for p in text.strip().strip(",").split(",") if p.strip()]:
        if "=" not in part:
            raise cur.error(f"expected key=value, got {part.strip()!r}", ln)
        k, v = part.split("=", 1)
        out[k.strip()] = v.strip().strip('"')
    return out


# ====================================================================== building the mesh
def _pick_region(regions: dict[str, _Region], field: str) -> _Region:
    for r in regions.values():
        for dim in sorted(r.meshes, reverse=True):
            if any(field in e.fields for e in r.meshes[dim].values()):
                return r
    return next(iter(regions.values())) if regions else _Region("/")


def _build(regions: dict[str, _Region], field: str, path: str) -> HermiteMesh:
    region = _pick_region(regions, field)
    _check_all_element_fields(region)
    dims = [d for d in sorted(region.meshes, reverse=True) if any(field in e.fields for e in region.meshes[d].values())]
    if not dims:
        names = sorted({n for r in regions.values() for m in r.meshes.values() for e in m.values() for n in e.fields})
        raise FileFormatError(path, None, f"no elements define field {field!r}; element fields are {names}")
    dim = dims[0]
    elements = [e for e in region.meshes[dim].values() if field in e.fields]

    # ---------------------------------------------------------------- element templates of the field
    by_field: dict[int, tuple[_ElementField, list[int]]] = {}  # one entry per element field template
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
        kinds = tuple(_BASIS_KIND.get(b) for b in c0.basis.split("*"))
        if None in kinds:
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
    nl = len(hermite.label_multi_indices(basis))
    L = 2**dim * nl

    # ---------------------------------------------------------------- nodes and parameters
    nodeset = region.nodesets.get("nodes", {})
    mesh_nodes = [n for n in nodeset.values() if field in n.fields]
    Nn = len(mesh_nodes)
    rows_node, rows_label, rows_version, values = [], [], [], []
    max_values = max((len(n.fields[field][0][0]) for n in mesh_nodes if n.fields[field][0]), default=1)
    lay_label = np.zeros((Nn, max_values), np.int64)  # legacy value index -> label / version (component 1)
    lay_version = np.zeros((Nn, max_values), np.int64)
    n_values = np.zeros(Nn, np.int64)
    same_layout = np.ones(Nn, bool)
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
        n_values[i] = len(lay[0])
        if lay[0]:
            lay_label[i, : len(lay[0])], lay_version[i, : len(lay[0])] = np.asarray(lay[0]).T
        same_layout[i] = lay[0] == lay[1] == lay[2]
    params = np.asarray(values, dtype=np.float64).reshape(-1, 3)
    rows_node_a, rows_label_a, rows_version_a = (np.asarray(a, np.int64) for a in (rows_node, rows_label, rows_version))
    max_version = int(rows_version_a.max()) if len(rows_version_a) else 1
    row_table = np.full((max(Nn, 1), 8, max_version), -1, np.int64)  # (node, label, version - 1) -> row
    row_table[rows_node_a, rows_label_a, rows_version_a - 1] = np.arange(len(rows_node_a))
    node_ids = np.array([n.id for n in mesh_nodes], dtype=np.int64)
    id_order = np.argsort(node_ids)

    def node_index(ids: np.ndarray) -> np.ndarray:
        """Mesh node indices of node identifiers; -1 where a node is missing or lacks the field."""
        if not Nn:
            return np.full(ids.shape, -1, np.int64)
        pos = np.searchsorted(node_ids, ids, sorter=id_order).clip(0, Nn - 1)
        idx = id_order[pos]
        return np.where(node_ids[idx] == ids, idx, -1)

    # ---------------------------------------------------------------- element DOF map, one template at a time
    E = len(elements)
    J = max(max((len(t) for t in ef.components[0].functions), default=1) for ef, _ in by_field.values())
    dof_index = np.zeros((E, L, max(J, 1)), dtype=np.int64)
    dof_coef = np.zeros((E, L, max(J, 1)), dtype=np.float64)
    element_nodes = np.zeros((E, 2**dim), dtype=np.int64)
    for ef, members in by_field.values():
        funcs = ef.components[0].functions
        Jt = max(max((len(t) for t in funcs), default=1), 1)
        S = max(max((len(t.sf) for terms in funcs for t in terms), default=0), 1)
        t_node = np.full((L, Jt), -1, np.int64)  # 0-based index into the element's node list
        t_label, t_version, t_vindex = (np.zeros((L, Jt), np.int64) for _ in range(3))
        t_sf = np.zeros((L, Jt, S), np.int64)  # indices into [1, scale factors...]: 0 is unscaled
        for l, terms in enumerate(funcs):
            for j, t in enumerate(terms):
                t_node[l, j], t_label[l, j], t_version[l, j], t_vindex[l, j] = t.node - 1, t.label, t.version, t.value_index
                t_sf[l, j, : len(t.sf)] = t.sf
        members_a = np.asarray(members)
        enodes = np.stack([elements[i].fields[field][1] for i in members])  # (Eg, n_nodes) identifiers
        sfv = np.stack([np.concatenate([[1.0], elements[i].fields[field][2]]) for i in members])
        has = t_node >= 0
        nid = enodes[:, np.where(has, t_node, 0)]  # (Eg, L, Jt)
        ni = node_index(nid)
        bad = has & (ni < 0)
        if bad.any():
            g = int(np.nonzero(bad.any((1, 2)))[0][0])
            n_bad = int(nid[g][bad[g]][0])
            why = "is not defined" if n_bad not in nodeset else f"does not define field {field!r}"
            e = elements[members[g]]
            raise FileFormatError(e.file, e.line, f"element {e.id} refers to node {n_bad}, which {why}")
        label = np.broadcast_to(t_label, ni.shape).copy()
        version = np.broadcast_to(t_version, ni.shape).copy()
        legacy = has & (t_vindex > 0)
        if legacy.any():  # legacy value indices: look the label and version up in each node's values
            vi = np.broadcast_to(t_vindex, ni.shape)
            nsafe = ni.clip(0)
            bad = legacy & ((vi > n_values[nsafe]) | ~same_layout[nsafe])
            if bad.any():
                g = int(np.nonzero(bad.any((1, 2)))[0][0])
                e = elements[members[g]]
                raise FileFormatError(
                    e.file, e.line, f"element {e.id}: a value index beyond node {int(nid[g][bad[g]][0])}'s values, or "
                    "a node whose components store different values (unsupported)"
                )
            vsafe = (vi - 1).clip(0, max_values - 1)
            label = np.where(legacy, lay_label[nsafe, vsafe], label)
            version = np.where(legacy, lay_version[nsafe, vsafe], version)
        ok_version = (version >= 1) & (version <= max_version)
        rows = np.where(has & ok_version, row_table[ni.clip(0), label, (version - 1).clip(0, max_version - 1)], -1)
        bad = has & (rows < 0)
        if bad.any():
            g = int(np.nonzero(bad.any((1, 2)))[0][0])
            e = elements[members[g]]
            k, v = int(label[g][bad[g]][0]), int(version[g][bad[g]][0])
            raise FileFormatError(
                e.file, e.line, f"element {e.id}: node {int(nid[g][bad[g]][0])} has no {hermite.LABEL_NAMES[k]}"
                f"{f' version {v}' if v > 1 else ''} for field {field!r}"
            )
        coef = np.where(has, sfv[np.arange(len(members))[:, None, None, None], t_sf[None]].prod(-1), 0.0)
        dof_index[members_a, :, :Jt] = np.where(has, rows, 0)
        dof_coef[members_a, :, :Jt] = coef
        # The node of each basis node: its value function's first term, else any term of its functions.
        for b in range(2**dim):
            block = [l for l in range(b * nl, (b + 1) * nl) if t_node[l, 0] >= 0]
            if block:
                element_nodes[members_a, b] = ni[:, block[0], 0]
            elif enodes.shape[1]:  # only zero functions: fall back on the element's node list
                element_nodes[members_a, b] = node_index(enodes[:, min(b, enodes.shape[1] - 1)]).clip(0)
    _check_complete(region, elements, mesh_nodes, field, dim, path)
    # A term scaled by 0 is no term: drop it (terms keep their order), so the map is canonical, as written.
    nonzero = dof_coef != 0
    order = np.argsort(~nonzero, axis=-1, kind="stable")
    dof_index = np.where(nonzero, dof_index, 0)
    dof_index = np.take_along_axis(dof_index, order, -1)
    dof_coef = np.take_along_axis(dof_coef, order, -1)
    used = max(int(nonzero.sum(-1).max()) if E else 1, 1)
    dof_index, dof_coef = dof_index[..., :used], dof_coef[..., :used]
    element_ids = np.array([e.id for e in elements], dtype=np.int64)

    # ---------------------------------------------------------------- data points
    datapoints = datapoint_ids = None
    dps = [n for n in region.nodesets.get("datapoints", {}).values() if field in n.fields]
    if dps:
        pts = []
        for n in dps:
            lay, vals = n.fields[field]
            if len(vals) != 3 or not all(isinstance(v, np.ndarray) for v in vals):
                raise FileFormatError(n.file, n.line, f"data point {n.id}: field {field!r} must be real with 3 components")
            pts.append([float(v[lay[c].index((0, 1))]) if (0, 1) in lay[c] else 0.0 for c, v in enumerate(vals)])
        datapoints = np.asarray(pts, dtype=np.float64)
        datapoint_ids = np.array([n.id for n in dps], dtype=np.int64)

    try:
        mesh = HermiteMesh(
            torch.as_tensor(params, dtype=torch.float64),
            basis,
            dof_index,
            torch.as_tensor(dof_coef, dtype=torch.float64),
            element_nodes,
            node_ids=node_ids,
            param_node=rows_node_a,
            param_label=rows_label_a,
            param_version=rows_version_a,
            element_ids=element_ids,
            datapoints=datapoints,
            datapoint_ids=datapoint_ids,
        )
    except MeshError as exc:  # pragma: no cover - the checks above should make this unreachable
        raise FileFormatError(path, None, f"inconsistent mesh: {exc}") from exc
    mesh.groups = _mesh_groups(region, elements, mesh)
    mesh.markers = _markers(region, mesh)
    return mesh


def _check_complete(region: _Region, elements: list[_Element], mesh_nodes: list[_Node], field: str, dim: int,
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
    what = (f"{len(unused)} node(s) with field {field!r} (identifiers {_ranges(unused[:20])}) that no element uses"
            if unused else f"{len(orphan)} face element(s) (identifiers {_ranges(orphan[:20])}) that no element lists")
    raise FileFormatError(path, last.line, f"{what}: the file looks cut short after element {last.id} ({len(elements)} "
                                           f"{dim}-D elements read); a complete mesh uses every node and face it defines")


def _mesh_groups(region: _Region, elements: list[_Element], mesh: HermiteMesh) -> dict[str, MeshGroup]:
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
        groups[g.name] = MeshGroup(elements=els, faces=np.array(faces, np.int64).reshape(-1, 2), nodes=nds)
    return groups


def _markers(region: _Region, mesh: HermiteMesh) -> list[Marker]:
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


def _check_all_element_fields(region: _Region) -> None:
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
    region: _Region, elements: list[_Element], mesh: HermiteMesh, node_pos: dict[int, int]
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
        by_corners = _face_corner_keys(mesh)
        for fe in unplaced:
            key = tuple(sorted({node_pos.get(int(n), -1) for n in fe.nodes}))
            if key in by_corners:
                out[fe.id] = by_corners[key]
    return out


def _face_corner_keys(mesh: HermiteMesh) -> dict[tuple[int, ...], list[tuple[int, int]]]:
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


# ====================================================================== public reader
def _legacy_pair(p: Path, elem_path) -> list[Path]:
    suffix = p.suffix.lower()
    if elem_path is not None:
        return [p, Path(elem_path)]
    if suffix in (".exnode", ".exelem"):
        twin = p.with_suffix(".exelem" if suffix == ".exnode" else ".exnode")
        if not twin.exists():
            alt = [q for q in p.parent.glob(p.stem + ".*") if q.suffix.lower() == twin.suffix]
            if not alt:
                raise FileFormatError(p, None, f"legacy EX file without its twin {twin.name} (pass elem_path=)")
            twin = alt[0]
        return [p, twin] if suffix == ".exnode" else [twin, p]
    return [p]


def read_ex(path: str | os.PathLike, field: str = "coordinates", elem_path: str | os.PathLike | None = None) -> HermiteMesh:
    """Read a Zinc EX file (or a legacy ``.exnode`` + ``.exelem`` pair) into a :class:`HermiteMesh`.

    Args:
        path: an EX Version 2/3 file (``.exf``, ``.ex2``, ...) or a legacy ``.exnode`` / ``.exelem`` file; the
            legacy twin with the same stem is found next to it.
        field: the coordinate field (3 components, rectangular cartesian) to build the mesh from; other fields
            are parsed and ignored.
        elem_path: the element file of a legacy pair when it is not the twin of ``path``.

    Returns:
        A mesh of the highest-dimensional elements that define ``field`` (cubic Hermite / linear Lagrange
        products), float64 parameters ``(P, 3)`` with one row per (node, value label, version), the element
        DOF map, groups (elements, faces as ``(parent element index, face number)``: every parent side of an
        interior face; nodes), markers (``marker_location`` + ``marker_name``) and data points.

    Raises:
        FileNotFoundError: a file does not exist.
        FileFormatError: malformed or unsupported content, naming the file, line and reason.

    Example:
        >>> mesh = read_ex("heart.exf")  # doctest: +SKIP
    """
    p = Path(path)
    files = _legacy_pair(p, elem_path)
    regions: dict[str, _Region] = {}
    no_newline: list[Path] = []
    for f in files:
        try:
            text = f.read_text(encoding="utf-8", errors="replace")
        except FileNotFoundError:
            raise
        except OSError as exc:
            raise FileFormatError(f, None, f"cannot read: {exc}") from exc
        if not text.strip():
            raise FileFormatError(f, 1, "empty file (truncated?)")
        _Parser(str(f), text, regions).parse()
        if not text.endswith("\n"):  # Zinc ends every line: the last number may have lost its end
            no_newline.append(f)
    mesh = _build(regions, field, str(files[-1] if len(files) > 1 else p))
    for f in no_newline:  # only for a file that reads: a malformed one's error says it all, in one line
        log.warning("%s: the file does not end with a newline: it may be truncated (its last line is read as it is)", f)
    return mesh


class DataPoints(NamedTuple):
    """An EX data-point file (scaffoldfitter's input): the points, their named markers and groups."""

    points: np.ndarray  # (N, 3) the data points that are not markers (mm)
    ids: np.ndarray  # (N,) their identifiers
    markers: dict  # {marker_name: (3,)} the named marker points
    groups: dict  # {group name: indices into points} (the marker group left out)
    field: str  # the coordinate field read


#: Coordinate fields of data points, in the order tried when none is named.
DATA_FIELDS = ("data_coordinates", "marker_data_coordinates", "coordinates")


def _real3(n: _Node, field: str) -> list[float] | None:
    if field not in n.fields:
        return None
    lay, vals = n.fields[field]
    if len(vals) != 3 or not all(isinstance(v, np.ndarray) for v in vals):
        raise FileFormatError(n.file, n.line, f"data point {n.id}: field {field!r} must be real with 3 components")
    return [float(v[lay[c].index((0, 1))]) if (0, 1) in lay[c] else 0.0 for c, v in enumerate(vals)]


def read_datapoints(path: str | os.PathLike, field: str | None = None) -> DataPoints:
    """Read the ``datapoints`` of a Zinc EX file: scaffoldfitter's data files (``Fitter(model.exf, data.exf)``),
    whose coordinate field is ``data_coordinates`` (or ``marker_data_coordinates`` for markers), whose named
    markers carry a string field ``marker_name`` (in a ``marker`` group), and whose other groups name data
    subsets. ``field`` names the coordinate field (default: the first of :data:`DATA_FIELDS` present).

    Raises:
        FileFormatError: no data points with 3-component coordinates, two markers of one name, or malformed
            content (file and line named).
    """
    p = Path(path)
    regions: dict[str, _Region] = {}
    text = p.read_text(encoding="utf-8", errors="replace")
    if not text.strip():
        raise FileFormatError(p, 1, "empty file (truncated?)")
    _Parser(str(p), text, regions).parse()
    nodes = [n for reg in regions.values() for n in reg.nodesets.get("datapoints", {}).values()]
    if not nodes:
        raise FileFormatError(p, None, "no data points (no '!#nodeset datapoints' section with nodes)")
    present = {f for n in nodes for f in n.fields}
    fields = [field] if field else [f for f in DATA_FIELDS if f in present]
    if not fields:
        raise FileFormatError(p, None, f"data points without a coordinate field: expected one of {', '.join(DATA_FIELDS)}, "
                                       f"found {', '.join(sorted(present)) or 'none'}")
    pts, ids, markers, where = [], [], {}, {}
    for n in nodes:
        xyz = next((v for v in (_real3(n, f) for f in fields + [f for f in DATA_FIELDS if f in n.fields]) if v is not None), None)
        if xyz is None:
            raise FileFormatError(n.file, n.line, f"data point {n.id} has none of the coordinate fields {', '.join(fields)}")
        if "marker_name" in n.fields:
            name = str(n.fields["marker_name"][1][0]).strip()
            if name in markers:
                raise FileFormatError(n.file, n.line, f"two markers named {name!r} (data points {where[name]} and {n.id})")
            markers[name], where[name] = np.asarray(xyz, dtype=np.float64), n.id
        else:
            pts.append(xyz)
            ids.append(n.id)
    pos = {i: k for k, i in enumerate(ids)}
    groups = {}
    for reg in regions.values():
        for g in reg.groups.values():
            members = [pos[i] for i in g.nodes.get("datapoints", []) if i in pos]
            if members and g.name != "marker":
                groups[g.name] = np.asarray(sorted(set(members)), dtype=np.int64)
    P = np.asarray(pts, dtype=np.float64).reshape(-1, 3)
    if not np.isfinite(P).all() or not all(np.isfinite(v).all() for v in markers.values()):
        raise FileFormatError(p, None, "data point coordinates must be finite (NaN or inf found)")
    return DataPoints(P, np.asarray(ids, dtype=np.int64), markers, groups, fields[0])


# ====================================================================== writer
def _fmt(values: Iterable[float]) -> str:
    """Shortest round-trip decimal forms (``repr``), so reading back is exact."""
    return " ".join(repr(float(v)) for v in values)


def _ranges(ids: Sequence[int]) -> str:
    ids = sorted(set(int(i) for i in ids))
    out, s = [], 0
    while s < len(ids):
        t = s
        while t + 1 < len(ids) and ids[t + 1] == ids[t] + 1:
            t += 1
        out.append(str(ids[s]) if s == t else f"{ids[s]}..{ids[t]}")
        s = t + 1
    return ",".join(out)


def _label_text(k: int, v: int) -> str:
    return hermite.LABEL_NAMES[k] + (f"({v})" if v > 1 else "")


def _quote(s: str) -> str:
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
    params = mesh.params.detach()
    if params.dim() > 2:
        if int(np.prod(params.shape[:-2])) != 1:
            raise MeshError(f"write_ex writes one subject; params have batch shape {tuple(params.shape[:-2])}")
        params = params.reshape(mesh.n_params, 3)
    u = params.to("cpu", torch.float64).numpy()
    if not np.isfinite(u).all():
        raise MeshError("parameters contain NaN or infinity")
    idx = mesh.dof_index.cpu().numpy()
    coef = mesh.dof_coef.detach().cpu().to(torch.float64).numpy()
    E, L, J = idx.shape
    dim, nl = mesh.dim, mesh.n_labels
    region_path = "/" if not region else ("/" + region.strip("/"))
    lines: list[str] = ["EX Version: 3", f"Region: {region_path}", "!#nodeset nodes"]

    # ---------------------------------------------------------------- nodes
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
            labs = ",".join(_label_text(k, v) for k, v in layout)  # v: the number of versions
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
            lines += [" " + _fmt(vals[:, c]) for c in range(3)]

    # ---------------------------------------------------------------- markers
    marker_ids: list[int] = []
    if mesh.markers:
        base = int(mesh.node_ids.max()) if mesh.n_nodes else 0
        lines += [
            f"Define node template: node{len(node_templates) + 1}",
            "Shape. Dimension=0",
            "#Fields=2",
            f"1) marker_location, field, element_xi, #Components=1, host mesh=mesh{dim}d, host mesh dimension={dim}",
            " 1. #Values=1 (value)",
            "2) marker_name, field, string, #Components=1",
            " 1. #Values=1 (value)",
            f"Node template: node{len(node_templates) + 1}",
        ]
        for i, mk in enumerate(mesh.markers):
            nid = base + 1 + i
            marker_ids.append(nid)
            xi = np.asarray(mk.xi, dtype=np.float64).reshape(-1)
            if len(xi) != dim or not 0 <= int(mk.element) < E:
                raise MeshError(f"marker {mk.name!r}: element {mk.element} / xi {xi.tolist()} do not fit the mesh")
            lines += [f"Node: {nid}", f" {int(mesh.element_ids[mk.element])} {_fmt(xi)}", f" {_quote(mk.name)}"]

    # ---------------------------------------------------------------- faces (only when a group has faces)
    face_groups = dim == 3 and any(len(g.faces) for g in mesh.groups.values())
    face_ids = np.full((E, 6), -1, dtype=np.int64)
    n_face_elements = 0
    if face_groups:
        for fid, rows in enumerate(_face_corner_keys(mesh).values(), start=1):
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

    # ---------------------------------------------------------------- elements
    face_mesh = f", face mesh=mesh{dim - 1}d" if face_groups else ""
    lines.append(f"!#mesh mesh{dim}d, dimension={dim}{face_mesh}, nodeset=nodes")
    basis_name = mesh.basis_name()
    templates: dict[tuple, str] = {}
    current = None
    n_templates = 1 if face_groups else 0
    nonzero = coef != 0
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
        if face_groups:
            lines += [" Faces:", " " + " ".join(map(str, face_ids[e].tolist()))]
        if len(local_nodes):
            lines += [" Nodes:", " " + " ".join(map(str, mesh.node_ids[local_nodes].tolist()))]
        if scaled[e].any():
            lines += [" Scale factors:", " " + _fmt(coef[e][scaled[e]])]

    # ---------------------------------------------------------------- data points
    if mesh.datapoints is not None and len(mesh.datapoints):
        dp = np.asarray(mesh.datapoints, dtype=np.float64).reshape(-1, 3)
        if not np.isfinite(dp).all():
            raise MeshError("data points contain NaN or infinity")
        ids = mesh.datapoint_ids if mesh.datapoint_ids is not None else np.arange(1, len(dp) + 1)
        lines += [
            "!#nodeset datapoints",
            f"Define node template: node{len(node_templates) + 2}",
            "Shape. Dimension=0",
            "#Fields=1",
            f"1) {field}, coordinate, rectangular cartesian, real, #Components=3",
        ]
        lines += [f" {c}. #Values=1 (value)" for c in "xyz"]
        lines.append(f"Node template: node{len(node_templates) + 2}")
        for i, p in zip(ids, dp):
            lines += [f"Node: {int(i)}", " " + _fmt(p)]

    # ---------------------------------------------------------------- groups
    groups = dict(mesh.groups)
    if marker_ids:
        groups.setdefault("marker", MeshGroup())
    for name, g in groups.items():
        if "\n" in name or not name.strip():
            raise MeshError(f"group name {name!r} cannot be written to EX")
        lines.append(f"Group name: {name}")
        node_list = [int(mesh.node_ids[n]) for n in g.nodes] + (marker_ids if name == "marker" else [])
        if node_list:
            lines += ["!#nodeset nodes", "Node group:", _ranges(node_list)]
        if len(g.faces) and dim == 3:
            lines += ["!#mesh mesh2d, dimension=2, nodeset=nodes", "Element group:",
                      _ranges(face_ids[g.faces[:, 0], g.faces[:, 1] - 1])]
        els = g.elements.tolist() + (g.faces[:, 0].tolist() if dim == 2 and len(g.faces) else [])
        if els:
            lines += [f"!#mesh mesh{dim}d, dimension={dim}{face_mesh}, nodeset=nodes", "Element group:",
                      _ranges(mesh.element_ids[np.asarray(els, np.int64)])]

    atomic_write_text(path, "\n".join(lines) + "\n")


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
        lines += [f"Node: {i}", " " + _fmt(p)]
    marker_ids = []
    if mk:
        lines += ["Define node template: marker", "Shape. Dimension=0", "#Fields=2",
                  f"1) {field}, coordinate, rectangular cartesian, real, #Components=3"]
        lines += [f" {c}. #Values=1 (value)" for c in "xyz"]
        lines += ["2) marker_name, field, string, #Components=1", " 1. #Values=1 (value)", "Node template: marker"]
        for j, (name, v) in enumerate(mk.items()):
            nid = len(P) + 1 + j
            marker_ids.append(nid)
            lines += [f"Node: {nid}", " " + _fmt(v), f" {_quote(name)}"]
    for name, idx in dict(groups or {}).items():
        idx = np.asarray(idx, dtype=np.int64).reshape(-1)
        if len(idx):
            lines += [f"Group name: {name}", "!#nodeset datapoints", "Node group:", _ranges((idx + 1).tolist())]
    if marker_ids:
        lines += ["Group name: marker", "!#nodeset datapoints", "Node group:", _ranges(marker_ids)]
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
        body.append("   Value labels: " + " ".join("+".join(_label_text(t[1], t[2]) for t in f) or "zero" for f in run))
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


