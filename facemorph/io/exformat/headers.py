"""The parser's state and the header grammar: field headers, node templates and element templates (with
their basis functions, value labels and scale factor indices). :class:`.parse.Parser` adds the records."""

from __future__ import annotations

import re

import numpy as np

from ...mesh import hermite
from .cursor import INT, Cursor, key_values
from .records import (
    BASIS_KIND,
    COORDINATE_SYSTEMS,
    LABEL_INDEX,
    OTHER_BASES,
    VALUE_TYPES,
    ElementComponent,
    ElementField,
    ElementTemplate,
    Group,
    NodeField,
    Region,
    Term,
)


def _split_label(tok: str, cur: Cursor) -> tuple[int, int]:
    """``d/ds1(2)`` → (label index, version)."""
    m = re.fullmatch(r"\s*([^()\s]+)\s*(?:\((\d+)\))?\s*", tok)
    if not m or m.group(1) not in LABEL_INDEX:
        raise cur.error(f"unknown node value label {tok.strip()!r}; expected one of {', '.join(hermite.LABEL_NAMES)}")
    v = int(m.group(2)) if m.group(2) else 1
    if v < 1:
        raise cur.error(f"invalid version in {tok!r}")
    return LABEL_INDEX[m.group(1)], v


class HeaderParser:
    """The state of one file's parse, and its template headers; :class:`.parse.Parser` reads the records."""

    def __init__(self, path: str, text: str, regions: dict[str, Region] | None = None) -> None:
        self.cur = Cursor(path, text)
        self.regions: dict[str, Region] = {} if regions is None else regions
        self.version = 1
        self.region: Region | None = None
        self.group: Group | None = None
        self.nodeset: str = "nodes"
        self.mesh_dim: int | None = None
        self.node_templates: dict[str, list[NodeField]] = {}
        self.element_templates: dict[str, ElementTemplate] = {}
        self.node_template: list[NodeField] | None = None
        self.element_template: ElementTemplate | None = None

    def _ensure_region(self, ln: int) -> Region:
        if self.region is None:
            if self.version >= 3:
                raise self.cur.error("a Region: line is required before nodes and elements in EX Version 3", ln)
            self.region = self.regions.setdefault("/", Region("/"))
        return self.region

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

    def _node_fields(self) -> list[NodeField]:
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
            elif p in COORDINATE_SYSTEMS or p.split()[0] in ("prolate", "oblate"):
                cs = p.split(" focus")[0].strip()
            elif p in VALUE_TYPES:
                value_type = p
            else:
                raise self.cur.error(f"unknown field attribute {p!r} in field {name!r}", ln)
        if n_comp is None:
            raise self.cur.error(f"field {name!r} is missing #Components=N", ln)
        if "time sequence" in kv:
            raise self.cur.error(f"field {name!r}: time sequences are not supported", ln)
        return name, value_type or "real", cs, n_comp, kv, constant, ln

    def _node_field(self) -> NodeField:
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
        return NodeField(name, value_type, cs, layouts, host_dim, ln)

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

    def _element_header(self, dim: int, shape: str, ln: int) -> ElementTemplate:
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
        return ElementTemplate(dim, shape, total, n_nodes, fields, ln, cur.path)

    def _element_field(self, dim: int, sets: dict[str, tuple[int, int]], n_nodes: int) -> ElementField:
        name, value_type, cs, n_comp, _kv, constant, ln = self._field_header("element field header")
        comps = []
        for _ in range(n_comp):
            comps.append(self._element_component(name, dim, sets, n_nodes, constant))
        return ElementField(name, value_type, cs, comps, ln)

    def _element_component(
        self, fname: str, dim: int, sets: dict[str, tuple[int, int]], n_nodes: int, constant: bool
    ) -> ElementComponent:
        """``NAME. BASIS, no modify, MAPPING.[ key=value]`` and, node based, its basis functions' runs."""
        cur = self.cur
        ln = cur.lineno
        text = cur.rest(f"component of element field {fname!r}")
        if constant:
            m = re.fullmatch(r"([^.]+)\..*", text)
            return ElementComponent(m.group(1).strip() if m else "?", "", "field", [], 0, ln)
        m = re.fullmatch(r"([^.]+)\.\s*([^,]+?)\s*,\s*([^,]+?)\s*,\s*([^.]+?)\s*\.\s*(.*)", text)
        if not m:
            raise cur.error(f"expected 'NAME. BASIS, MODIFY, MAPPING.' for field {fname!r}, got {text!r}", ln)
        cname, basis, modify, mapping, extra = (g.strip() for g in m.groups())
        if modify != "no modify":
            raise cur.error(f"field {fname!r}: basis modify {modify!r} is not supported (only 'no modify')", ln)
        n_funcs = self._basis_functions(fname, basis, dim, ln)
        kv = key_values(extra, cur, ln) if extra else {}
        if mapping == "grid based":
            gl = cur.lineno
            gkv = key_values(cur.rest("grid based #xi"), cur, gl)
            try:
                counts = [int(gkv[f"#xi{d + 1}"]) for d in range(dim)]
            except (KeyError, ValueError):
                raise cur.error(f"field {fname!r}: grid based component needs #xi1..#xi{dim}", gl)
            return ElementComponent(cname, basis, "grid", [], int(np.prod([n + 1 for n in counts])), ln)
        if mapping == "element based":
            return ElementComponent(cname, basis, "element", [], n_funcs, ln)
        if mapping == "field based":
            return ElementComponent(cname, basis, "field", [], 0, ln)
        if mapping not in ("standard node based", "general node based"):
            raise cur.error(f"field {fname!r}: unknown parameter mapping {mapping!r}", ln)
        sf_range = self._scale_factor_set(fname, basis, kv, sets, ln)
        cur.expect(r"#Nodes\s*=\s*(\d+)\s*", "'#Nodes=N'")
        functions: list[tuple[Term, ...]] = []
        while len(functions) < n_funcs:
            functions += self._function_run(fname, cname, basis, (len(functions), n_funcs), n_nodes, sf_range)
        return ElementComponent(cname, basis, "node", functions, 0, ln)

    def _basis_functions(self, fname: str, basis: str, dim: int, ln: int) -> int:
        """The number of basis functions of a product basis such as ``c.Hermite*c.Hermite*l.Lagrange``."""
        factors = basis.split("*")
        kinds = [BASIS_KIND.get(b) for b in factors]
        known = all(k is not None or b in OTHER_BASES for k, b in zip(kinds, factors))
        if not known or len(factors) != dim:
            raise self.cur.error(
                f"field {fname!r}: unknown or unsupported basis {basis!r} for a {dim}-D element "
                "(facemorph reads products of c.Hermite and l.Lagrange)",
                ln,
            )
        n_funcs = 1
        for k, b in zip(kinds, factors):
            n_funcs *= 4 if k == "hermite" else 2 if k == "linear" else OTHER_BASES[b]
        return n_funcs

    def _scale_factor_set(
        self, fname: str, basis: str, kv: dict[str, str], sets: dict[str, tuple[int, int]], ln: int
    ) -> tuple[int, int]:
        """The component's scale factor set as (offset, count) into the element's scale factors; (0, 0): none.
        EX 2+ names it (``scale factor set=NAME``); legacy files name sets after the basis."""
        if self.version >= 2:
            sf_set = kv.get("scale factor set")
            if sf_set is not None and sf_set not in sets:
                raise self.cur.error(f"field {fname!r}: scale factor set {sf_set!r} is not defined", ln)
        else:
            sf_set = basis if basis in sets else None
        return sets[sf_set] if sf_set is not None else (0, 0)

    def _function_run(
        self, fname: str, cname: str, basis: str, done_of: tuple[int, int], n_nodes: int, sf_range: tuple[int, int]
    ) -> list[tuple[Term, ...]]:
        """One run ``LOCAL_NODES. #Values=N``, its ``Value labels:`` (or legacy ``Value indices:``) and
        ``Scale factor indices:``: the terms of its N basis functions (``done_of``: functions read, of all)."""
        cur = self.cur
        done, n_funcs = done_of
        mm, gl = cur.expect(
            r"([0-9+\s]+)\.\s*#Values\s*=\s*(\d+)\s*",
            f"'NODES. #Values=N' for basis function {done + 1} of {n_funcs} "
            f"(field {fname!r} component {cname})",
        )
        local = [int(t) for t in mm.group(1).replace(" ", "").split("+")]
        nv = int(mm.group(2))
        if nv < 1 or done + nv > n_funcs:
            raise cur.error(f"#Values={nv} exceeds the {n_funcs} basis functions of {basis}", gl)
        if any(n < 0 or n > n_nodes for n in local) or (0 in local and len(local) > 1):
            raise cur.error(f"local node index {mm.group(1).strip()!r} out of range 1..{n_nodes}", gl)
        n_terms = 0 if local == [0] else len(local)
        mv, vl = cur.expect(r"Value (labels|indices)\s*:\s*(.*)", "'Value labels:' or 'Value indices:'")
        toks = mv.group(2).split()
        if len(toks) != nv:
            raise cur.error(f"#Values={nv} but {len(toks)} value labels/indices are given (wrong value count)", vl)
        # per function: (label, version, value_index) of each term
        terms = [self._value_terms(tok, mv.group(1), n_terms, mm.group(1).strip(), vl) for tok in toks]
        scales = self._scale_indices(nv, terms, sf_range)
        return [
            tuple(Term(local[t], lab, ver, vi, scales[f][t]) for t, (lab, ver, vi) in enumerate(terms[f]))
            for f in range(nv)
        ]

    def _value_terms(self, tok: str, kind: str, n_terms: int, local_text: str, vl: int) -> list[tuple[int, int, int]]:
        """One basis function's value label expression (``zero``, ``d/ds1+d/ds2(2)``) or legacy value index:
        (label, version, value index) per term."""
        cur = self.cur
        if kind == "indices":
            if self.version >= 2:
                raise cur.error("'Value indices:' is only allowed in legacy (EX Version 1) files", vl)
            if not INT.match(tok) or int(tok) < 0:
                raise cur.error(f"invalid value index {tok!r}", vl)
            return [] if int(tok) == 0 or n_terms == 0 else [(-1, 1, int(tok))]
        if tok == "zero":
            return []
        parts = re.findall(r"[^+()]+(?:\(\d+\))?", tok)
        if "+".join(parts) != tok:
            raise cur.error(f"malformed value label expression {tok!r}", vl)
        if n_terms == 0 or len(parts) != n_terms:
            raise cur.error(
                f"value label expression {tok!r} has {len(parts)} terms but the local nodes "
                f"{local_text!r} give {n_terms}",
                vl,
            )
        return [(*_split_label(p, cur), 0) for p in parts]

    def _scale_indices(
        self, nv: int, terms: list[list[tuple[int, int, int]]], sf_range: tuple[int, int]
    ) -> list[list[tuple[int, ...]]]:
        """A run's ``Scale factor indices:`` (one expression per function, ``+`` between terms, ``*`` between
        factors, ``0`` unscaled), each index inside the component's set; all unscaled without a set (EX 2+)."""
        cur = self.cur
        offset, count = sf_range
        scales: list[list[tuple[int, ...]]] = [[()] * len(t) for t in terms]
        if not (count > 0 or self.version < 2):
            return scales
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
        return scales
