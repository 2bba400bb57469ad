"""The face chart: the map φ from host grid coordinates to space, and the bicubic Hermite fields in it."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from ..mesh import hermite

__all__ = ["FaceChart", "field_design", "fit_field"]


def _hermite_field(D: Tensor, n1: int, n2: int, s1: Tensor, s2: Tensor) -> Tensor:
    """A bicubic Hermite field on an ``n1 × n2`` grid over [0, 1]²: values ``(N, *C)`` at ``s1``, ``s2`` ``(N,)``.

    ``D`` ``((n1 + 1) (n2 + 1), 4, *C)`` holds per node (direction 1 fastest) value, ∂/∂ξ₁, ∂/∂ξ₂, ∂²/∂ξ₁∂ξ₂
    (per element ξ, as nodal derivatives are stored). Written in plain torch so that forward-mode AD
    (``structured_mesh``) differentiates it; across element boundaries the field is C¹.
    """
    x1, x2 = s1 * n1, s2 * n2
    i = torch.floor(x1).clamp(0, n1 - 1)
    j = torch.floor(x2).clamp(0, n2 - 1)
    H1 = hermite.hermite_1d(x1 - i)  # (N, 2, 2) [node a, label k]
    H2 = hermite.hermite_1d(x2 - j)
    base = i.long() + (n1 + 1) * j.long()
    offs = torch.tensor([0, 1, n1 + 1, n1 + 2], device=base.device)  # local nodes (a, b), a fastest
    Dn = D[base[:, None] + offs].reshape(-1, 2, 2, 2, 2, *D.shape[2:])  # [n, b, a, k2, k1, channels]
    return torch.einsum("nak,nbl,nbalk...->n...", H1, H2, Dn)


def field_design(n1: int, n2: int, s1: np.ndarray, s2: np.ndarray, d1: int = 0, d2: int = 0):
    """Sparse design matrix ``(N, 4 (n1 + 1)(n2 + 1))`` of :func:`_hermite_field` (or its ξ-derivatives)."""
    import scipy.sparse as sp

    x1, x2 = s1 * n1, s2 * n2
    i = np.clip(np.floor(x1), 0, n1 - 1)
    j = np.clip(np.floor(x2), 0, n2 - 1)
    H1 = hermite.hermite_1d(torch.as_tensor(x1 - i), d1).numpy()
    H2 = hermite.hermite_1d(torch.as_tensor(x2 - j), d2).numpy()
    i, j = i.astype(np.int64), j.astype(np.int64)
    rows, cols, vals = [], [], []
    N = len(s1)
    for a in (0, 1):
        for b in (0, 1):
            node = (i + a) + (n1 + 1) * (j + b)
            for k1 in (0, 1):
                for k2 in (0, 1):
                    rows.append(np.arange(N))
                    cols.append(node * 4 + k1 + 2 * k2)
                    vals.append(H1[:, a, k1] * H2[:, b, k2])
    return sp.csr_matrix(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(N, 4 * (n1 + 1) * (n2 + 1))
    )


def fit_field(n1: int, n2: int, s1: np.ndarray, s2: np.ndarray, r: np.ndarray, smoothing: float) -> np.ndarray:
    """Least-squares Hermite field ``((n1+1)(n2+1), 4)`` through samples r(s1, s2), with a thin-plate penalty
    ``smoothing`` × ∫ (ρ,₁₁² + 2ρ,₁₂² + ρ,₂₂²) dξ per element (it fills gaps in the data and nothing else)."""
    A = field_design(n1, n2, s1, s2)
    g_t, w_t = hermite.gauss_legendre(4, torch.float64)
    g, w = g_t.numpy(), w_t.numpy()
    # Gauss points of every element (ξ-units): second derivatives per element ξ.
    gi, gj = np.meshgrid(np.arange(n1), np.arange(n2), indexing="ij")
    ga, gb = np.meshgrid(g, g, indexing="ij")
    S1 = ((gi.reshape(-1, 1) + ga.reshape(1, -1)) / n1).reshape(-1)
    S2 = ((gj.reshape(-1, 1) + gb.reshape(1, -1)) / n2).reshape(-1)
    W = np.tile(np.outer(w, w).reshape(-1), n1 * n2)
    # Points on element edges would pick the neighbour; Gauss points are interior, so no ambiguity.
    B11 = field_design(n1, n2, S1, S2, 2, 0)
    B12 = field_design(n1, n2, S1, S2, 1, 1)
    B22 = field_design(n1, n2, S1, S2, 0, 2)
    Wd = np.sqrt(W)[:, None]
    R = (B11.multiply(Wd)).T @ B11.multiply(Wd) + 2 * (B12.multiply(Wd)).T @ B12.multiply(Wd) + (B22.multiply(Wd)).T @ B22.multiply(Wd)
    N = max(len(r), 1)
    M = (A.T @ A) / N + smoothing * R / (n1 * n2)
    b = A.T @ r / N
    M = M.toarray() if hasattr(M, "toarray") else np.asarray(M)
    sol = np.linalg.solve(M + 1e-12 * np.trace(M) / len(M) * np.eye(len(M)), np.asarray(b).reshape(-1))
    return sol.reshape(-1, 4)


class _FloatPairs(dict):
    """A dict of (θ, e) pairs that stores plain floats."""

    def __init__(self, items=()):
        super().__init__()
        for k, v in dict(items).items():
            self[k] = v

    def __setitem__(self, key, value) -> None:
        super().__setitem__(key, (float(value[0]), float(value[1])))


@dataclass
class FaceChart:
    """The map φ from host grid coordinates to space (``docs/design.md``, the face model), kept so that a
    model can be rebuilt, refined or given more muscles.

    Attributes:
        centre: ``(3,)`` chart centre c (mm). frame: ``(3, 3)`` rows forward, left, up.
        azimuth, elevation: the region ``(θ₀, θ₁)``, ``(e₀, e₁)`` in radians.
        grid: ``(n1, n2)`` elements of the skin radius field (the host's first two directions).
        radius: ``((n1+1)(n2+1), 4)`` Hermite DOFs of the skin radius R (mm).
        thickness: nominal soft-tissue depth (mm); the depth field scales it (see :meth:`depth`).
        keypoints: chart angles ``(θ, e)`` of the landmarks the depth field and the muscles use.
        scale: the face's size relative to a 120 mm nasion–menton distance.
    """

    centre: np.ndarray
    frame: np.ndarray
    azimuth: tuple[float, float]
    elevation: tuple[float, float]
    grid: tuple[int, int]
    radius: np.ndarray
    thickness: float
    keypoints: dict[str, tuple[float, float]]
    scale: float = 1.0
    mean_radius: float = 100.0
    depth_dofs: np.ndarray | None = None

    def __post_init__(self) -> None:
        # Plain floats: numpy scalars times tensors take a slow path under forward-mode AD.
        self.centre = np.asarray(self.centre, dtype=np.float64).reshape(3)
        self.frame = np.asarray(self.frame, dtype=np.float64).reshape(3, 3)
        self.azimuth = (float(self.azimuth[0]), float(self.azimuth[1]))
        self.elevation = (float(self.elevation[0]), float(self.elevation[1]))
        self.grid = (int(self.grid[0]), int(self.grid[1]))
        self.thickness, self.scale, self.mean_radius = float(self.thickness), float(self.scale), float(self.mean_radius)
        self.keypoints = _FloatPairs(self.keypoints)

    # ---------------------------------------------------------------- coordinates
    def angles_of_s(self, s1: Tensor, s2: Tensor) -> tuple[Tensor, Tensor]:
        (t0, t1), (e0, e1) = self.azimuth, self.elevation
        return t0 + (t1 - t0) * s1, e0 + (e1 - e0) * s2

    def s_of_angles(self, theta, elev):
        (t0, t1), (e0, e1) = self.azimuth, self.elevation
        return (theta - t0) / (t1 - t0), (elev - e0) / (e1 - e0)

    def angles(self, points) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Azimuth, elevation (radians) and distance of points ``(N, 3)`` from the centre."""
        P = (np.asarray(points, dtype=np.float64).reshape(-1, 3) - self.centre) @ self.frame.T
        return (
            np.arctan2(P[:, 1], P[:, 0]),
            np.arctan2(P[:, 2], np.hypot(P[:, 0], P[:, 1])),
            np.linalg.norm(P, axis=1),
        )

    def mm_per_radian(self, point: tuple[float, float]) -> tuple[float, float]:
        """Approximate skin mm per radian of azimuth and of elevation at chart point ``point`` (θ, e): the
        skin radius there (clamped into the region) times cos e, and the radius."""
        s1, s2 = self.s_of_angles(point[0], point[1])
        t = torch.tensor([min(max(s1, 0.0), 1.0), min(max(s2, 0.0), 1.0)], dtype=torch.float64)
        with torch.no_grad():
            R = float(self.skin_radius(t[:1], t[1:])[0])
        return R * math.cos(point[1]), R

    def offset(self, point: tuple[float, float], dx: float, dy: float) -> tuple[float, float]:
        """The chart point ``dx`` mm towards the subject's left and ``dy`` mm up from ``point`` (θ, e)."""
        kt, ke = self.mm_per_radian(point)
        return point[0] + dx / kt, point[1] + dy / ke

    # ---------------------------------------------------------------- fields
    def skin_radius(self, s1: Tensor, s2: Tensor) -> Tensor:
        """The skin radius R(s₁, s₂) ``(N,)`` (mm)."""
        D = torch.as_tensor(self.radius, dtype=s1.dtype, device=s1.device)
        return _hermite_field(D, self.grid[0], self.grid[1], s1, s2)

    def depth(self, s1: Tensor, s2: Tensor) -> Tensor:
        """The soft-tissue depth T(s₁, s₂) ``(N,)`` (mm): the Hermite interpolant, on the host's grid, of
        :meth:`depth_profile` (nodal values and derivatives exact)."""
        if self.depth_dofs is None:
            self.depth_dofs = self.depth_nodal()
        D = torch.as_tensor(self.depth_dofs, dtype=s1.dtype, device=s1.device)
        return _hermite_field(D, self.grid[0], self.grid[1], s1, s2)

    def depth_nodal(self) -> np.ndarray:
        """Hermite DOFs ``((n1+1)(n2+1), 4)`` of :meth:`depth_profile` at the grid nodes (per element ξ)."""
        n1, n2 = self.grid
        a1 = torch.linspace(0, 1, n1 + 1, dtype=torch.float64)
        a2 = torch.linspace(0, 1, n2 + 1, dtype=torch.float64)
        g2, g1 = torch.meshgrid(a2, a1, indexing="ij")
        s = torch.stack([g1.reshape(-1), g2.reshape(-1)], -1)  # direction 1 fastest

        # The profile is pointwise, so reverse-mode gradients of its sum are per-node derivatives.
        with torch.enable_grad():
            s = s.requires_grad_(True)
            T = self.depth_profile(*self.angles_of_s(s[:, 0], s[:, 1]))
            (g,) = torch.autograd.grad(T.sum(), s, create_graph=True)
            (g12,) = torch.autograd.grad(g[:, 0].sum(), s)
        vals = [T, g[:, 0] / n1, g[:, 1] / n2, g12[:, 1] / (n1 * n2)]
        return torch.stack(vals, -1).detach().numpy()

    def depth_profile(self, theta: Tensor, elev: Tensor) -> Tensor:
        """Soft-tissue depth (mm) along the ray at (θ, e): ``thickness`` × a smooth profile (0.5 over the
        forehead, about 0.35 over the nasal dorsum, up to 1.25 over the cheeks, 1 elsewhere)."""
        kp, k, R = self.keypoints, self.scale, self.mean_radius

        def mm(p, th, el):  # tangent-plane offsets (mm) of (θ, e) from key point p
            return (th - p[0]) * R * math.cos(p[1]), (el - p[1]) * R

        N, P, S = kp["nasion"], kp["pronasale"], kp["stomion"]
        # Forehead: a smooth step 4 mm above the nasion, 8 mm wide.
        w_fh = torch.sigmoid(((elev - N[1]) * R - 4.0 * k) / (8.0 * k))
        cheek: Tensor | float = 0.0
        for side in (1.0, -1.0):
            c = (S[0] + side * 35.0 * k / (R * math.cos(S[1])), S[1] + 12.0 * k / R)
            x, y = mm(c, theta, elev)
            cheek = cheek + torch.exp(-(x**2 + y**2) / (2 * (18.0 * k) ** 2))
        lower = 1.0 + 0.25 * cheek
        f = lower * (1 - w_fh) + 0.5 * w_fh
        # Nasal dorsum: an elongated Gaussian along nasion -> pronasale.
        mid = ((N[0] + P[0]) / 2, (N[1] + P[1]) / 2)
        ax, ay = (P[0] - N[0]) * R * math.cos(mid[1]), (P[1] - N[1]) * R
        L = max(math.hypot(ax, ay), 1e-6)
        x, y = mm(mid, theta, elev)
        a = (x * ax + y * ay) / L
        b = (-x * ay + y * ax) / L
        nose = torch.exp(-(a**2) / (2 * (0.4 * L) ** 2) - b**2 / (2 * (7.0 * k) ** 2))
        return self.thickness * f * (1 - 0.65 * nose)

    def direction(self, theta: Tensor, elev: Tensor) -> Tensor:
        fr = torch.as_tensor(self.frame, dtype=theta.dtype, device=theta.device)
        ce = torch.cos(elev)
        local = torch.stack([ce * torch.cos(theta), ce * torch.sin(theta), torch.sin(elev)], -1)
        return local @ fr

    def phi(self, s: Tensor) -> Tensor:
        """φ(s): host grid coordinates ``(N, 3)`` in [0, 1]³ -> positions ``(N, 3)`` (mm)."""
        if self.depth_dofs is None:
            self.depth_dofs = self.depth_nodal()
        th, el = self.angles_of_s(s[..., 0], s[..., 1])
        D = torch.as_tensor(np.stack([self.radius, self.depth_dofs], -1), dtype=s.dtype, device=s.device)
        RT = _hermite_field(D, self.grid[0], self.grid[1], s[..., 0], s[..., 1])  # (N, 2): R, T
        rho = RT[..., 0] - RT[..., 1] * (1 - s[..., 2])
        c = torch.as_tensor(self.centre, dtype=s.dtype, device=s.device)
        return c + rho[..., None] * self.direction(th, el)

    # ---------------------------------------------------------------- files
    def to_json(self) -> dict:
        return {
            "centre": self.centre.tolist(),
            "frame": self.frame.tolist(),
            "azimuth": list(self.azimuth),
            "elevation": list(self.elevation),
            "grid": list(self.grid),
            "radius": self.radius.tolist(),
            "thickness": self.thickness,
            "keypoints": {k: list(v) for k, v in self.keypoints.items()},
            "scale": self.scale,
            "mean_radius": self.mean_radius,
            "depth": None if self.depth_dofs is None else self.depth_dofs.tolist(),
        }

    @classmethod
    def from_json(cls, d: Mapping) -> FaceChart:
        return cls(
            np.asarray(d["centre"], dtype=np.float64),
            np.asarray(d["frame"], dtype=np.float64),
            tuple(d["azimuth"]),
            tuple(d["elevation"]),
            (int(d["grid"][0]), int(d["grid"][1])),
            np.asarray(d["radius"], dtype=np.float64).reshape(-1, 4),
            float(d["thickness"]),
            {k: (float(v[0]), float(v[1])) for k, v in d["keypoints"].items()},
            float(d.get("scale", 1.0)),
            float(d.get("mean_radius", 100.0)),
            None if d.get("depth") is None else np.asarray(d["depth"], dtype=np.float64).reshape(-1, 4),
        )
