"""The muscles of a face model: their specs, their placement in the chart, and their meshes in the host."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from ..mesh import HermiteMesh, MeshGroup
from ..mesh.builders import structured_mesh
from .chart import FaceChart
from .errors import TemplateError

__all__ = ["MUSCLE_NAMES", "RingSpec", "StrapSpec", "muscle_map", "muscle_mesh", "muscle_specs"]

#: The muscles :func:`build_face_model` makes.
MUSCLE_NAMES = (
    "zygomaticus_major_left",
    "zygomaticus_major_right",
    "orbicularis_oris",
    "depressor_labii_inferioris_left",
    "depressor_labii_inferioris_right",
    "buccinator_left",
    "buccinator_right",
)


@dataclass(frozen=True)
class StrapSpec:
    """A strap muscle: a band from chart point ``start`` (origin) to ``end`` (insertion), ``width`` mm
    across, between grid depths ``depth_start`` = (s₃ low, s₃ high) at the origin and ``depth_end`` at the
    insertion (linear in between). ``shape`` = elements along, across, through."""

    name: str
    start: tuple[float, float]
    end: tuple[float, float]
    width: float
    depth_start: tuple[float, float]
    depth_end: tuple[float, float]
    shape: tuple[int, int, int] = (4, 1, 1)


@dataclass(frozen=True)
class RingSpec:
    """A closed elliptic band around chart point ``centre``: semi-axes (horizontal, vertical) in mm of its
    inner and outer edges, between grid depths ``depth``. ``shape`` = elements around, across, through."""

    name: str
    centre: tuple[float, float]
    inner: tuple[float, float]
    outer: tuple[float, float]
    depth: tuple[float, float]
    shape: tuple[int, int, int] = (12, 1, 1)


def _strap_grid(chart: FaceChart, spec: StrapSpec) -> Callable[[Tensor], Tensor]:
    """t ∈ [0, 1]³ -> the host grid coordinates s of a strap muscle."""
    A, B = spec.start, spec.end
    kt, ke = chart.mm_per_radian((0.5 * (A[0] + B[0]), 0.5 * (A[1] + B[1])))
    mx, my = (B[0] - A[0]) * kt, (B[1] - A[1]) * ke
    L = math.hypot(mx, my)
    if L < 1e-6:
        raise TemplateError(f"muscle {spec.name!r}: origin and insertion coincide")
    # Across the strap: the in-plane normal turned counter-clockwise (keeps (t1, t2, t3) right-handed).
    nt, ne = -my / L * spec.width / kt, mx / L * spec.width / ke

    def g(t: Tensor) -> Tensor:
        t1, t2, t3 = t[..., 0], t[..., 1], t[..., 2]
        th = A[0] + t1 * (B[0] - A[0]) + (t2 - 0.5) * nt
        el = A[1] + t1 * (B[1] - A[1]) + (t2 - 0.5) * ne
        lo = spec.depth_start[0] + t1 * (spec.depth_end[0] - spec.depth_start[0])
        hi = spec.depth_start[1] + t1 * (spec.depth_end[1] - spec.depth_start[1])
        s1, s2 = chart.s_of_angles(th, el)
        return torch.stack([s1, s2, lo + t3 * (hi - lo)], -1)

    return g


def _ring_grid(chart: FaceChart, spec: RingSpec) -> Callable[[Tensor], Tensor]:
    """t ∈ [0, 1]³ -> the host grid coordinates s of a ring muscle (t₁ around, t₂ outwards, t₃ up in depth)."""
    C = spec.centre
    kt, ke = chart.mm_per_radian(C)

    def g(t: Tensor) -> Tensor:
        t1, t2, t3 = t[..., 0], t[..., 1], t[..., 2]
        # Clockwise in (θ, e) with t2 outwards: right-handed with t3 (depth) outwards.
        al = -2 * math.pi * t1
        a = spec.inner[0] + t2 * (spec.outer[0] - spec.inner[0])
        b = spec.inner[1] + t2 * (spec.outer[1] - spec.inner[1])
        s1, s2 = chart.s_of_angles(C[0] + a * torch.cos(al) / kt, C[1] + b * torch.sin(al) / ke)
        s3 = spec.depth[0] + t3 * (spec.depth[1] - spec.depth[0])
        return torch.stack([s1, s2, s3], -1)

    return g


def _muscle_grid(chart: FaceChart, spec) -> Callable[[Tensor], Tensor]:
    return _strap_grid(chart, spec) if isinstance(spec, StrapSpec) else _ring_grid(chart, spec)


def _grid_point_map(host: HermiteMesh, shape: Sequence[int]) -> Callable[[Tensor], Tensor]:
    """s ∈ [0, 1]³ (grid coordinates of a structured host of ``shape``) -> the host's point there ``(N, 3)``.

    Piecewise tricubic and C¹ (one-sided second derivatives on element boundaries); in plain torch, so
    forward-mode AD differentiates it."""
    n = [int(v) for v in shape]

    def x(s: Tensor) -> Tensor:
        nn = torch.tensor(n, dtype=s.dtype, device=s.device)
        g = s * nn
        i = torch.minimum(torch.floor(g).clamp(min=0), nn - 1)
        il = i.long()
        e = il[:, 0] + n[0] * (il[:, 1] + n[1] * il[:, 2])
        return host.evaluate(e, g - i)

    return x


def muscle_map(chart: FaceChart, spec, host: HermiteMesh, shape: Sequence[int]) -> Callable[[Tensor], Tensor]:
    """t ∈ [0, 1]³ -> positions (mm) of a muscle: the host's points at its grid coordinates, so that every
    muscle point is a host material point (inside the continuum by construction, not only up to the
    Hermite interpolation of φ)."""
    g = _muscle_grid(chart, spec)
    x = _grid_point_map(host, shape)
    return lambda t: x(g(t))


def _close_ring(m: HermiteMesh) -> HermiteMesh:
    """Join a structured mesh's last node layer in direction 1 to its first (a closed ring)."""
    nodes = m.n_nodes
    # Structured meshes number nodes i1 + N1 i2 + N1 N2 i3: N1 is the node stride of direction 2.
    N1 = int(m.element_nodes[0, 2] - m.element_nodes[0, 0])
    i1 = np.arange(nodes) % N1
    rest = np.arange(nodes) // N1
    new_of_old = np.where(i1 == N1 - 1, 0, i1) + (N1 - 1) * rest
    keep = i1 < N1 - 1
    nl = m.n_labels
    kept_nodes = np.nonzero(keep)[0]
    rows = (kept_nodes[:, None] * nl + np.arange(nl)[None]).reshape(-1)
    params = m.params[torch.as_tensor(rows, device=m.device)]
    enodes = new_of_old[m.element_nodes]
    dof_index = (enodes[:, :, None] * nl + np.arange(nl)[None, None]).reshape(m.n_elements, -1)
    groups = {}
    for name, g in m.groups.items():
        if name.startswith("xi1_"):
            continue
        groups[name] = MeshGroup(elements=g.elements, faces=g.faces, nodes=np.unique(new_of_old[g.nodes]))
    return HermiteMesh(
        params, m.basis, dof_index, torch.ones(dof_index.shape, dtype=m.dtype, device=m.device), enodes,
        param_node=np.repeat(np.arange(len(kept_nodes)), nl), param_label=np.tile(m.param_label[:nl], len(kept_nodes)),
        groups=groups,
    )


def muscle_mesh(chart: FaceChart, spec, host: HermiteMesh, shape: Sequence[int], dtype, device
                ) -> tuple[HermiteMesh, float]:
    """The muscle's mesh and the length (mm) of its mid-line t = (t₁, ½, ½)."""
    # The muscle must lie inside the region (s ∈ [0, 1]³, with a margin): sample its boundary in t.
    g = _muscle_grid(chart, spec)
    a = torch.linspace(0, 1, 33, dtype=torch.float64)
    tg = torch.stack(torch.meshgrid(a, torch.tensor([0.0, 1.0], dtype=torch.float64), torch.tensor([0.0, 1.0], dtype=torch.float64),
                                    indexing="ij"), -1).reshape(-1, 3)
    with torch.no_grad():
        s = g(tg)
    lo, hi = s.amin(0), s.amax(0)
    if bool((lo < 0.005).any() or (hi > 0.995).any()):
        raise TemplateError(
            f"muscle {spec.name!r} does not fit in the face region (its grid coordinates span "
            f"{[round(float(v), 3) for v in lo]}..{[round(float(v), 3) for v in hi]}; the region is [0, 1]³): the "
            "landmarks place it at the region's border; give landmarks (mouth and eye corners) or a wider region"
        )
    mp = muscle_map(chart, spec, host, shape)
    t = torch.linspace(0, 1, 129, dtype=host.dtype, device=host.device)
    with torch.no_grad():
        x = mp(torch.stack([t, torch.full_like(t, 0.5), torch.full_like(t, 0.5)], -1))
    length = float((x[1:] - x[:-1]).norm(dim=-1).sum())
    m = structured_mesh(mp, spec.shape, dtype=dtype, device=device)
    if isinstance(spec, StrapSpec):
        m.groups["origin"] = m.groups["xi1_0"]
        m.groups["insertion"] = m.groups["xi1_1"]
        return m, length
    return _close_ring(m), length


def muscle_specs(chart: FaceChart) -> list:
    """Anatomical placement of the muscles in the chart, from the key points (``docs/design.md``, the face
    model)."""
    kp, k = chart.keypoints, chart.scale
    specs: list = []
    for side, sgn in (("left", 1.0), ("right", -1.0)):
        ex = kp[f"exocanthion_{side}"]
        ch = kp[f"cheilion_{side}"]
        # Zygomaticus major: zygomatic body (below and lateral to the outer eye corner) -> modiolus (lateral to
        # the mouth corner); deep at the bone, superficial at the modiolus.
        zyg_o = chart.offset(ex, sgn * 24.0 * k, -14.0 * k)
        modiolus = chart.offset(ch, sgn * 10.0 * k, 3.0 * k)
        specs.append(StrapSpec(f"zygomaticus_major_{side}", zyg_o, modiolus, 10.0 * k, (0.12, 0.4), (0.4, 0.7)))
        # Depressor labii inferioris: mandible's oblique line (lateral, near the chin) -> lower lip.
        me, st = kp["menton"], kp["stomion"]
        dli_o = chart.offset((st[0], me[1]), sgn * 22.0 * k, 14.0 * k)
        dli_i = chart.offset((st[0], st[1]), sgn * 9.0 * k, -8.0 * k)
        specs.append(StrapSpec(f"depressor_labii_inferioris_{side}", dli_o, dli_i, 12.0 * k, (0.12, 0.38),
                               (0.45, 0.72), (3, 1, 1)))
        # Buccinator: deep cheek sheet from the modiolus back towards the pterygomandibular raphe.
        bu_a = chart.offset(ch, sgn * 6.0 * k, 0.0)
        bu_b = chart.offset(ch, sgn * 55.0 * k, 2.0 * k)
        specs.append(StrapSpec(f"buccinator_{side}", bu_b, bu_a, 24.0 * k, (0.05, 0.2), (0.05, 0.2), (3, 2, 1)))
    st = kp["stomion"]
    hw = 0.5 * abs(kp["cheilion_left"][0] - kp["cheilion_right"][0]) * chart.mm_per_radian(st)[0]
    specs.append(RingSpec("orbicularis_oris", st, (0.6 * hw, 5.0 * k), (hw + 8.0 * k, 18.0 * k), (0.35, 0.8)))
    order = {n: i for i, n in enumerate(MUSCLE_NAMES)}
    return sorted(specs, key=lambda s: order.get(s.name, len(order)))
