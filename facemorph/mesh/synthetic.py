"""Synthetic validation cases with exactly known, exactly volume-preserving deformations.

A shear map ``y′ = y + f(x, z)`` has ∇φ = I + (∂f/∂x) e_y e_xᵀ + (∂f/∂z) e_y e_zᵀ, so det ∇φ = 1 exactly;
compositions of shears keep det = 1. Two cases on a curved thick-shell face patch (looking along +y):

- ``sag``: the paper's prone-gravity case: the tissue pulled forward off the skull by a broad bump
  (a y-shear) and drooping (a z-shear that grows with distance from the skull);
- ``cheek``: the paper's puffing-cheek case: a large, local forward bulge over one cheek.

Skin points are sampled area-uniformly on the *deformed* skin, with isotropic Gaussian noise. This module
imports torch and numpy only.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from ..errors import ConfigError
from .hermite_mesh import HermiteMesh

__all__ = ["shear_y", "shear_z", "compose", "sag_map", "cheek_map", "twist_map", "radial_bulge_map", "twist_bulge_map", "SyntheticCase", "make_case", "sample_surface"]

Map = Callable[[Tensor], Tensor]


def shear_y(f: Callable[[Tensor, Tensor], Tensor]) -> Map:
    """``(x, y, z) → (x, y + f(x, z), z)``: det ∇φ = 1."""
    return lambda p: torch.stack([p[..., 0], p[..., 1] + f(p[..., 0], p[..., 2]), p[..., 2]], -1)


def shear_z(f: Callable[[Tensor, Tensor], Tensor]) -> Map:
    """``(x, y, z) → (x, y, z + f(x, y))``: det ∇φ = 1."""
    return lambda p: torch.stack([p[..., 0], p[..., 1], p[..., 2] + f(p[..., 0], p[..., 1])], -1)


def compose(*maps: Map) -> Map:
    """``compose(a, b)(p) = b(a(p))``: apply the maps in order."""

    def phi(p: Tensor) -> Tensor:
        for m in maps:
            p = m(p)
        return p

    return phi


def sag_map(amplitude: float = 3.0, droop: float = 1.5, width: float = 60.0, y0: float = 85.0, ty: float = 10.0) -> Map:
    """Prone-gravity-like sag: forward pull ``amplitude`` mm (broad bump of ``width`` mm), then a droop of up to
    ``droop`` mm that grows with ``y`` (distance from the skull) around ``y0``."""
    forward = shear_y(lambda x, z: amplitude * torch.exp(-(x**2 + (z + 10) ** 2) / (2 * width**2)))
    down = shear_z(lambda x, y: -droop * 0.5 * (1 + torch.tanh((y - y0) / ty)) * torch.exp(-(x**2) / (2 * width**2)))
    return compose(forward, down)


def cheek_map(amplitude: float = 10.0, center: tuple[float, float] = (35.0, -15.0), sigma: float = 22.0) -> Map:
    """Puffing cheek: a local forward bulge of ``amplitude`` mm centred at ``(x, z) = center``."""
    cx, cz = center
    return shear_y(lambda x, z: amplitude * torch.exp(-((x - cx) ** 2 + (z - cz) ** 2) / (2 * sigma**2)))


def sample_surface(
    mesh: HermiteMesh, group: str | None, n: int, phi: Map | None = None, resolution: int = 16, generator=None
) -> tuple[Tensor, Tensor, Tensor]:
    """Area-uniform samples on a face group (None: the external faces, as :meth:`HermiteMesh.tessellate`; after
    ``phi`` if given): points ``(n, 3)``, elements, ξ.

    Samples the triangles of a fine tessellation by (deformed) area, then barycentric coordinates; returns the
    material coordinates too so that truths can be evaluated at them.
    """
    t = mesh.tessellate(group, resolution)
    V = t.vertices.detach()
    Vd = phi(V) if phi is not None else V
    tri = torch.as_tensor(t.triangles)
    a = torch.linalg.cross(Vd[tri[:, 1]] - Vd[tri[:, 0]], Vd[tri[:, 2]] - Vd[tri[:, 0]]).norm(dim=-1)
    pick = torch.multinomial(a / a.sum(), n, replacement=True, generator=generator)
    r = torch.rand(n, 2, dtype=V.dtype, generator=generator)
    flip = r.sum(-1) > 1
    r[flip] = 1 - r[flip]
    bary = torch.stack([1 - r[:, 0] - r[:, 1], r[:, 0], r[:, 1]], -1)
    vid = tri[pick]  # (n, 3)
    xi = (t.xi[vid] * bary[..., None]).sum(1)  # ξ is affine on each tessellation triangle within a face
    el = t.elements[vid[:, 0]]
    X = mesh.evaluate(el, xi).detach()
    return (phi(X) if phi is not None else X), el, xi


@dataclass
class SyntheticCase:
    """A reference mesh, a noisy scan of its known deformation, attachments and the truth."""

    name: str
    mesh: HermiteMesh
    phi: Map
    points: Tensor  # (N, 3) noisy skin points
    attachments: tuple[Tensor, Tensor, Tensor]  # (elements, xi, targets)
    material: tuple[Tensor, Tensor]  # (elements, xi) sample material points in the volume for truth errors
    noise: float

    def truth(self, elements: Tensor, xi: Tensor) -> Tensor:
        """True deformed positions of material points."""
        return self.phi(self.mesh.evaluate(elements, xi).detach())

    def material_truth(self) -> Tensor:
        return self.truth(*self.material)


def make_case(
    name: str,
    mesh: HermiteMesh | None = None,
    n_points: int = 5000,
    noise: float = 0.2,
    n_attachments: int = 40,
    n_material: int = 2000,
    seed: int = 0,
    skin: str = "skin",
    deep: str = "deep",
) -> SyntheticCase:
    """Build the ``"sag"`` or ``"cheek"`` case on ``mesh`` (default: a 10 × 8 × 2 shell face patch).

    Attachment sites are material points on the deep surface (the paper's artificial data at muscle
    attachment sites, where tissue is anchored to bone) with their true positions as targets.
    """
    from .builders import shell_mesh

    maps: dict[str, Callable[[], Map]] = {"sag": sag_map, "cheek": cheek_map}
    if name not in maps:
        raise ConfigError(f"unknown synthetic case {name!r}; expected one of {sorted(maps)}")
    mesh = shell_mesh((10, 8, 2)) if mesh is None else mesh
    phi = maps[name]()
    g = torch.Generator().manual_seed(seed)
    pts, _, _ = sample_surface(mesh, skin, n_points, phi, generator=g)
    pts = pts + noise * torch.randn(pts.shape, dtype=pts.dtype, generator=g)
    _, ae, axi = sample_surface(mesh, deep, n_attachments, None, generator=g)
    targets = phi(mesh.evaluate(ae, axi).detach())
    me = torch.randint(0, mesh.n_elements, (n_material,), generator=g)
    mxi = torch.rand(n_material, 3, dtype=mesh.dtype, generator=g)
    return SyntheticCase(name, mesh, phi, pts, (ae, axi, targets), (me, mxi), noise)


def twist_map(rate: Callable[[Tensor], Tensor], axis: int = 0, center: Sequence[float] = (0.0, 0.0, 0.0)) -> Map:
    """A twist about the coordinate axis ``axis`` through ``center``: every slice ``x_axis = const`` turns rigidly
    in its own plane by the angle ``rate(x_axis)`` (radians). det ∇φ = 1 (each slice is rotated, and the slices
    do not move along the axis)."""
    a, b = [i for i in range(3) if i != axis]
    c = torch.as_tensor(center, dtype=torch.float64)

    def phi(p: Tensor) -> Tensor:
        q = p - c.to(p)
        t = rate(q[..., axis])
        ct, st = torch.cos(t), torch.sin(t)
        out = q.clone()
        out[..., a] = ct * q[..., a] - st * q[..., b]
        out[..., b] = st * q[..., a] + ct * q[..., b]
        return out + c.to(p)

    return phi


def radial_bulge_map(amplitude: float, direction: Sequence[float], sigma: float, radius: float,
                     center: Sequence[float] = (0.0, 0.0, 0.0)) -> Map:
    """A radial bulge about ``center``: ``r′³ = r³ + 3 R² b(d)`` along every ray ``d``, with ``b`` a Gaussian
    bump of ``amplitude`` mm (at radius ``R``: ``r′ ≈ R + b``) and width ``sigma`` mm (on the sphere of
    radius ``R``) around ``direction``. det ∇φ = 1 exactly: ``r′² dr′ = r² dr`` on every ray."""
    c = torch.as_tensor(center, dtype=torch.float64)
    d0 = torch.as_tensor(direction, dtype=torch.float64)
    d0 = d0 / d0.norm()

    def phi(p: Tensor) -> Tensor:
        q = p - c.to(p)
        r = q.norm(dim=-1)
        d = q / r[..., None]
        b = amplitude * torch.exp(-((d - d0.to(p)).pow(2).sum(-1)) * radius**2 / (2 * sigma**2))
        r2 = (r**3 + 3 * radius**2 * b).pow(1.0 / 3.0)
        return c.to(p) + d * r2[..., None]

    return phi


def twist_bulge_map(radius: float = 100.0, twist: float = 0.05, bulge: float = 5.0, sigma: float = 30.0,
                    direction: Sequence[float] = (0.25, 1.0, 0.15), width: float = 80.0,
                    center: Sequence[float] = (0.0, 0.0, 0.0)) -> Map:
    """An isochoric deformation of a spherical shell patch facing +y (the scaffoldmaker sphere-shell case):
    a non-uniform twist about the x axis (``twist`` radians at x = 0, varying by ±60 % over ``width`` mm; the
    skin moves tangentially by about ``radius · twist``) followed by a radial bulge of ``bulge`` mm (normal
    motion). det ∇φ = 1."""
    rate = lambda x: twist * (1 + 0.6 * x / width)  # noqa: E731
    return compose(twist_map(rate, 0, center), radial_bulge_map(bulge, direction, sigma, radius, center))
