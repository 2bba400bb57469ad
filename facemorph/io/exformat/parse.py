"""Reads one EX file into :class:`~.records.Region` structures (no mesh building here): the driver, directives,
regions, groups, nodes and elements; the headers are :class:`.headers.HeaderParser`'s."""

from __future__ import annotations

import re
from collections.abc import Mapping

import numpy as np

from .cursor import INT, key_values
from .headers import HeaderParser
from .records import Element, Group, Node, NodeField, Region


class Parser(HeaderParser):
    """Reads one EX file into :class:`Region` structures (no mesh building here)."""

    # ------------------------------------------------------------------ driver
    def parse(self) -> dict[str, Region]:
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
            elif line.startswith(("Values", "Time sequence")):
                feature = line.split(":")[0]
                raise cur.error(f"unsupported EX feature {feature!r} (constant/indexed fields or time sequences)")
            else:
                last = cur.i == len(cur.lines) - 1 and not cur.text.endswith("\n")
                raise cur.error(f"unexpected text {line[:60]!r}" + (" on the last line, which has no newline: the file "
                                                                    "is cut short (truncated?)" if last else ""))
        return self.regions
    # ------------------------------------------------------------------ directives, regions, groups
    def _directive(self, text: str, ln: int) -> None:
        m = re.match(r"!#\s*(nodeset|mesh)\s+([^,\s]+)\s*(.*)$", text)
        if not m:
            return  # a comment
        kv = key_values(m.group(3), self.cur, ln)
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
        self.region = self.regions.setdefault(path, Region(path))
        self.group = None
        self.node_templates, self.element_templates = {}, {}
        self.node_template = self.element_template = None

    def _group_line(self, text: str, ln: int) -> None:
        m = re.fullmatch(r"Group name\s*:\s*(.*?)\s*", text)
        if not m or not m.group(1):
            raise self.cur.error("missing group name", ln)
        region = self._ensure_region(ln)
        self.group = region.groups.setdefault(m.group(1), Group(m.group(1), ln, self.cur.path))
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
        region, mesh_dim = self.region, self.mesh_dim
        assert region is not None  # a group is only started inside a region (_group_line)
        known: Mapping[int, object]  # what the group may name
        if nodes:  # ... and what those are called
            known, what = region.nodesets.get(self.nodeset, {}), self.nodeset
        else:
            assert mesh_dim is not None  # checked above
            known, what = region.meshes.get(mesh_dim, {}), f"{mesh_dim}-D elements"
        missing = [i for i in ids if i not in known]
        if missing:
            raise self.cur.error(f"group {self.group.name!r} names {what} {missing[:5]} that are not defined", ln)
        if nodes:  # where the group keeps them
            self.group.nodes.setdefault(self.nodeset, []).extend(ids)
        else:
            assert mesh_dim is not None
            self.group.elements.setdefault(mesh_dim, []).extend(ids)

    def _select_template(self, text: str, ln: int, table: dict, kind: str) -> None:
        m = re.fullmatch(r"\w+ template\s*:\s*(\S+)\s*", text)
        if not m or m.group(1) not in table:
            raise self.cur.error(f"{kind} template {text.split(':', 1)[-1].strip()!r} is not defined", ln)
        if kind == "node":
            self.node_template = table[m.group(1)]
        else:
            self.element_template = table[m.group(1)]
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
                node = nodes[nid] = Node(nid, ln, cur.path)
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

    def _element_xi(self, f: NodeField, what: str) -> tuple[int, np.ndarray]:
        """``ELEMENT xi1 .. xiD`` (EX 2+) or legacy ``[REGION] E<lement>|F<ace>|L<ine> ELEMENT DIM xi1 .. xiD``."""
        cur = self.cur
        tok = cur.token(what)
        if not INT.match(tok):
            if self.version >= 2:
                raise cur.error(f"{what}: expected an element identifier, got {tok!r}")
            tok = cur.token(what)
            if not INT.match(tok):  # the first word was a region path; this one is the element type
                tok = cur.token(what)
            if not INT.match(tok):
                raise cur.error(f"{what}: expected an element identifier, got {tok!r}")
            d = cur.ints(1, what)[0]
            f.host_dim = f.host_dim or d
        if f.host_dim is None or not 1 <= f.host_dim <= 3:
            raise cur.error(f"{what}: element_xi field without a valid host mesh dimension")
        return int(tok), cur.floats(f.host_dim, what)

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
            el = mesh[eid] = Element(eid, self.mesh_dim, ln, cur.path)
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
                        faces_mesh[fid] = Element(fid, self.mesh_dim - 1, ln, cur.path)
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
