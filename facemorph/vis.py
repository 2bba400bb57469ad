"""Figures of a customization, rendered off-screen (pyvista; matplotlib for curves), and surfaces with data.

:func:`skin_error_figure` (the paper's Fig. 3), :func:`muscle_figure`, :func:`convergence_figure`, and
:func:`save_surface` / :func:`surface_polydata` (a face group as VTK PolyData with point data). pyvista, scipy
and matplotlib are imported inside the functions that need them. What each figure shows and how the
per-vertex errors are formed: ``docs/run.md#figures-facemorphvis``.
"""

from __future__ import annotations

import functools
import os
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from .errors import ConfigError, MeshError, require
from .io.atomic import atomic_write
from .mesh import HermiteMesh

__all__ = [
    "surface_polydata",
    "save_surface",
    "surface_error_field",
    "skin_error_values",
    "skin_error_figure",
    "muscle_figure",
    "convergence_figure",
    "view_direction",
]

PointField = Callable[[Tensor, Tensor], object] | np.ndarray | Tensor


def _np(x) -> np.ndarray:
    if isinstance(x, Tensor):
        return x.detach().cpu().double().numpy()
    return np.asarray(x, dtype=np.float64)


def surface_polydata(mesh: HermiteMesh, group: str | None = None, resolution: int = 4,
                     point_data: Mapping[str, PointField] | None = None):
    """A triangulated :class:`pyvista.PolyData` of a face group (or the external faces) with point data.

    Args:
        point_data: arrays by name: a callable ``f(elements (V,), xi (V, dim)) -> (V, ...)`` evaluated at the
            vertices' material points, or an array ``(V, ...)``.

    Point data always holds ``element_id``, ``face`` and ``xi`` (:func:`facemorph.io.meshes.surface_arrays`).
    """
    from .io.meshes import to_pyvista_surface

    poly = to_pyvista_surface(mesh, group, resolution)
    if point_data:
        el = torch.as_tensor(mesh.element_index(poly.point_data["element_id"]), device=mesh.device)
        xi = torch.as_tensor(np.asarray(poly.point_data["xi"]), dtype=mesh.dtype, device=mesh.device)
    for name, value in (point_data or {}).items():
        with torch.no_grad():
            arr = _np(value(el, xi) if callable(value) else value)
        if arr.shape[:1] != (poly.n_points,):
            raise MeshError(f"point_data[{name!r}] has leading size {arr.shape[:1]}; expected {poly.n_points} vertices")
        poly.point_data[name] = arr
    return poly


def save_surface(mesh: HermiteMesh, path: str | os.PathLike, group: str | None = None, resolution: int = 4,
                 point_data: Mapping[str, PointField] | None = None) -> Path:
    """Write :func:`surface_polydata` to ``path`` (``.vtp``, atomically)."""
    poly = surface_polydata(mesh, group, resolution, point_data)
    return atomic_write(path, lambda tmp: poly.save(tmp, binary=True))


def surface_error_field(mesh: HermiteMesh, points, group: str | None = "skin", k: int = 8,
                        exclude_boundary: bool = True) -> Callable[[Tensor, Tensor], np.ndarray]:
    """Projection error of ``points`` ``(N, 3)`` onto ``mesh``'s face group as a field on the surface.

    Returns ``f(elements, xi) -> (V,)``: at each surface point, the inverse-distance mean of the distances of
    the ``k`` scan points whose projections lie nearest (NaN where none lies within three mean spacings).
    Points that project onto the group's boundary (beyond the surface) are left out when ``exclude_boundary``.
    """
    from scipy.spatial import cKDTree

    from .fit.projection import project_to_faces

    pts = torch.as_tensor(points, dtype=mesh.dtype, device=mesh.device)
    with torch.no_grad():
        proj = project_to_faces(mesh, pts, group=group)
    keep = ~proj.on_boundary if exclude_boundary else torch.ones_like(proj.distance, dtype=torch.bool)
    q, d = _np(proj.points_on_surface[keep]), _np(proj.distance[keep])
    if len(q) == 0:
        return lambda el, xi: np.full(len(el), np.nan)
    tess = mesh.tessellate(group, 4)
    V = _np(tess.vertices)
    tri = tess.triangles
    area = 0.5 * np.linalg.norm(np.cross(V[tri[:, 1]] - V[tri[:, 0]], V[tri[:, 2]] - V[tri[:, 0]]), axis=1).sum()
    h = float(np.sqrt(area / len(q)))
    tree = cKDTree(q)
    kk = min(k, len(q))

    def field(el: Tensor, xi: Tensor) -> np.ndarray:
        with torch.no_grad():
            x = _np(mesh.evaluate(el, xi))
        dist, idx = tree.query(x, k=kk)
        dist, idx = dist.reshape(len(x), kk), idx.reshape(len(x), kk)
        w = 1.0 / (dist + 0.25 * h)
        val = (w * d[idx]).sum(1) / w.sum(1)
        val[dist[:, 0] > 3 * h] = np.nan
        return val

    return field


#: Alias used by :mod:`facemorph.runs` for the fitted surface's ``projection_error`` point data.
skin_error_values = surface_error_field


def view_direction(mesh: HermiteMesh, group: str | None = None) -> np.ndarray:
    """Unit area-weighted mean outward normal of a face group (or the external faces): the camera's axis."""
    from .io.meshes import surface_arrays

    s = surface_arrays(mesh, group, 2)
    V, T = s.vertices, s.triangles
    n = np.cross(V[T[:, 1]] - V[T[:, 0]], V[T[:, 2]] - V[T[:, 0]]).sum(0)
    norm = np.linalg.norm(n)
    return n / norm if norm > 0 else np.array([0.0, 1.0, 0.0])


def _quiet_vtk(fn):
    """Run a figure function with VTK's logger at ``error``: off-screen rendering without a display makes VTK
    warn about the X server on every window, which is noise here."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        pv = require("pyvista", "vis", "facemorph.vis figures")
        if not hasattr(pv, "vtk_verbosity"):  # pyvista < 0.45
            return fn(*args, **kwargs)
        with pv.vtk_verbosity("error"):
            return fn(*args, **kwargs)

    return wrapper


def _plotter(window_size: Sequence[int], shape=(1, 1)):
    pv = require("pyvista", "vis", "facemorph.vis figures")
    pv.OFF_SCREEN = True
    pl = pv.Plotter(off_screen=True, window_size=[int(window_size[0]), int(window_size[1])], shape=shape, border=False)
    pl.set_background("white")
    return pv, pl


def _camera(pl, bounds_poly, direction: np.ndarray, zoom: float = 1.15) -> None:
    c = np.asarray(bounds_poly.center, dtype=np.float64)
    up = np.array([0.0, 0.0, 1.0])
    if abs(float(up @ direction)) > 0.95:
        up = np.array([0.0, 1.0, 0.0])
    up = up - (up @ direction) * direction
    diag = float(np.linalg.norm(np.subtract(bounds_poly.bounds[1::2], bounds_poly.bounds[0::2])))
    pl.camera_position = [tuple(c + 3 * diag * direction), tuple(c), tuple(up / np.linalg.norm(up))]
    pl.reset_camera(bounds=bounds_poly.bounds)
    pl.camera.zoom(zoom)


def _screenshot(pl, path) -> Path:
    try:
        return atomic_write(path, lambda tmp: pl.screenshot(tmp))
    finally:
        pl.close()


def _bar(title: str) -> dict:
    return {"title": title, "color": "black", "vertical": False, "position_x": 0.2, "position_y": 0.04,
            "height": 0.07, "width": 0.6, "title_font_size": 16, "label_font_size": 13, "n_labels": 5, "fmt": "%.2g"}


def _oblique(direction: np.ndarray, azimuth: float = 35.0, elevation: float = 20.0) -> np.ndarray:
    """``direction`` turned by ``azimuth`` degrees about +z and raised by ``elevation`` degrees."""
    a, e = np.radians(azimuth), np.radians(elevation)
    Rz = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
    d = Rz @ (direction / np.linalg.norm(direction)) + np.tan(e) * np.array([0.0, 0.0, 1.0])
    return d / np.linalg.norm(d)


@_quiet_vtk
def skin_error_figure(
    panels: Mapping[str, HermiteMesh],
    points,
    path: str | os.PathLike,
    group: str = "skin",
    resolution: int = 4,
    window_size: Sequence[int] = (1200, 900),
    k: int = 12,
    cmap: str = "viridis",
    landmarks=None,
) -> Path:
    """One panel per mesh (``{"initial": ref, "customized": fitted}``): its face group coloured by the
    projection error of ``points`` (mm) on one colour scale shared by the panels (so before and after compare
    by eye), the RMS in each title. With ``landmarks`` (:class:`facemorph.fit.Landmarks`) the scan's
    landmarks are drawn as red spheres and the model's, on each panel's mesh, as white ones."""
    names = list(panels)
    w, h = int(window_size[0]), int(window_size[1])
    pv, pl = _plotter((w if len(names) == 1 else int(0.8 * w * len(names)), h), shape=(1, len(names)))
    pts = torch.as_tensor(points)
    direction = view_direction(panels[names[0]], group)
    from .fit.projection import project_to_faces

    polys, rmss = [], []
    for name in names:
        mesh = panels[name]
        field = surface_error_field(mesh, pts, group, k)
        polys.append(surface_polydata(mesh, group, resolution, {"projection_error": field}))
        with torch.no_grad():
            pr = project_to_faces(mesh, pts.to(mesh.params), group=group)
        d = pr.distance[~pr.on_boundary]
        rmss.append(float(d.pow(2).mean().sqrt()) if d.numel() else float("nan"))
    vals = np.concatenate([np.asarray(p.point_data["projection_error"]) for p in polys])
    vals = vals[np.isfinite(vals)]
    clim = (0.0, float(np.percentile(vals, 98)) if len(vals) else 1.0)
    size = 0.01 * float(np.linalg.norm(np.ptp(np.asarray(polys[0].points), axis=0)))
    for i, name in enumerate(names):
        pl.subplot(0, i)
        pl.add_mesh(polys[i], scalars="projection_error", cmap=cmap, clim=clim, nan_color="lightgrey",
                    smooth_shading=True, scalar_bar_args=_bar("projection error (mm)"))
        if landmarks is not None and len(landmarks):
            scan_lm = _np(landmarks.targets)
            model_lm = np.stack([np.asarray(v) for v in _model_landmarks(landmarks, panels[name])])
            pl.add_mesh(pv.PolyData(scan_lm).glyph(geom=pv.Sphere(radius=size), scale=False, orient=False), color="red")
            pl.add_mesh(pv.PolyData(model_lm).glyph(geom=pv.Sphere(radius=size), scale=False, orient=False), color="white")
        pl.add_text(f"{name}: RMS {rmss[i]:.3g} mm" + ("  (red: scan landmarks, white: model's)" if landmarks is not None
                    and i == 0 else ""), font_size=12, color="black", position="upper_left")
        _camera(pl, polys[i], direction)
    return _screenshot(pl, path)


def _model_landmarks(landmarks, mesh: HermiteMesh) -> list[np.ndarray]:
    with torch.no_grad():
        x = mesh.evaluate(landmarks.elements.to(mesh.device), landmarks.xi.to(mesh.device, mesh.dtype))
    return list(_np(x))


@_quiet_vtk
def muscle_figure(
    host: HermiteMesh,
    muscles_reference: Mapping[str, HermiteMesh],
    muscles: Mapping[str, HermiteMesh],
    values: Mapping[str, Callable[[Tensor, Tensor], object]],
    path: str | os.PathLike,
    label: str = "displacement (mm)",
    group: str | None = "skin",
    focus: str | None = None,
    resolution: int = 4,
    window_size: Sequence[int] = (1200, 900),
    cmap: str = "plasma",
    views: Sequence[str] | None = None,
) -> Path:
    """The customized muscles coloured by ``values[name](elements, xi)`` (one colour scale for all), the
    reference muscles as grey wireframes, inside the host's translucent ``group`` surface.

    ``views`` are panels side by side: ``"front"`` (along the group's mean outward normal), ``"side"`` (from
    the subject's left: 90° about the vertical), ``"oblique"`` (35° round, 20° up: muscles move mostly along
    a frontal view's axis, so this shows them against their reference wireframes). Default: front and side
    for all muscles, oblique for one. With ``focus``, only that muscle is drawn and framed."""
    names = [focus] if focus is not None else list(muscles)
    for n in names:
        if n not in muscles:
            raise MeshError(f"no muscle {n!r}; muscles are {sorted(muscles)}")
    views = list(views) if views is not None else (["oblique"] if focus is not None else ["front", "side"])
    front = view_direction(host, group)
    up = np.array([0.0, 0.0, 1.0]) if abs(float(front[2])) < 0.95 else np.array([0.0, 1.0, 0.0])
    side = np.cross(up, front)
    side = side / np.linalg.norm(side) if np.linalg.norm(side) > 0 else np.array([1.0, 0.0, 0.0])
    dirs = {"front": front, "side": side, "oblique": _oblique(front)}
    bad = [v for v in views if v not in dirs]
    if bad or not views:
        raise ConfigError(f"views must be some of {sorted(dirs)}, got {views}")
    pv, pl = _plotter(window_size, shape=(1, len(views)))
    skin = surface_polydata(host, group, resolution)
    polys = {n: surface_polydata(muscles[n], None, resolution, {"value": values[n]}) for n in names}
    refs = {n: surface_polydata(muscles_reference[n], None, max(2, resolution // 2)) for n in names}
    hi = max(float(np.nanmax(p.point_data["value"])) if len(p.point_data["value"]) else 0.0 for p in polys.values())
    clim = [0.0, hi if hi > 0 else 1.0]
    for k, view in enumerate(views):
        pl.subplot(0, k)
        direction = dirs[view]
        pl.add_mesh(skin, color="wheat", opacity=0.12 if focus is None else 0.06, smooth_shading=True)
        for i, n in enumerate(names):
            pl.add_mesh(refs[n], style="wireframe", color="black", opacity=0.35, line_width=1)
            pl.add_mesh(polys[n].copy(), scalars="value", cmap=cmap, clim=clim, smooth_shading=True,
                        scalar_bar_args=_bar(label), show_scalar_bar=(i == 0 and k == 0))
            if view != "side":  # the side view's labels would pile up on one another
                pl.add_point_labels(np.asarray(polys[n].center)[None] + 2.0 * direction[None], [n], font_size=12,
                                    text_color="black", shape_opacity=0.0, show_points=False, always_visible=True)
        title = f"{focus}: {label}" if focus is not None else f"muscles: {label}"
        pl.add_text(f"{title} ({view})" if k == 0 else view, font_size=11, color="black", position="upper_left")
        frame = polys[focus] if focus is not None else skin
        _camera(pl, frame, direction, zoom=1.15 if focus is None else 0.9)
    return _screenshot(pl, path)


def _series(history: Sequence[Mapping], key: str) -> np.ndarray:
    return np.array([np.nan if h.get(key) is None else float(h[key]) for h in history], dtype=np.float64)


def convergence_figure(history: Sequence[Mapping], path: str | os.PathLike, size: Sequence[float] = (11.0, 7.5)) -> Path:
    """Convergence curves per ICP round: data RMS (and the RMS of the round's start, round 0 = the initial
    model), material-point RMS against the truth when recorded, volume change, the objective's terms, and
    L-BFGS evaluations. matplotlib when installed (no pyplot state is touched), else a pyvista chart."""
    if not history:
        raise ConfigError("convergence_figure needs at least one round")
    rounds = np.array([int(h.get("round", h.get("iteration", i + 1))) for i, h in enumerate(history)])
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError:
        return _convergence_pyvista(history, rounds, path)
    width, height = size
    fig = Figure(figsize=(width, height), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.subplots(2, 2)
    r0 = np.concatenate([[0], rounds])
    def start(key):
        v = history[0].get(key)
        return np.nan if v is None else float(v)

    a = ax[0, 0]
    a.plot(r0, np.concatenate([[start("rms_initial")], _series(history, "rms")]), "o-", label="data RMS")
    if any(h.get("material_rms") is not None for h in history):
        a.plot(r0, np.concatenate([[start("material_rms_initial")], _series(history, "material_rms")]), "s--",
               label="material-point RMS (truth)")
    a.set_xlabel("ICP round")
    a.set_ylabel("mm")
    a.set_title("projection error")
    a.grid(alpha=0.3)
    a.legend()
    a = ax[0, 1]
    a.plot(r0, np.concatenate([[0.0], _series(history, "volume_change_percent")]), "o-", color="tab:red")
    a.axhline(0.0, color="grey", lw=0.8)
    a.set_xlabel("ICP round")
    a.set_ylabel("%")
    a.set_title("volume change against the model")
    a.grid(alpha=0.3)
    a = ax[1, 0]
    for key in ("objective", "data", "smoothing", "volume_local", "volume_global", "attachment"):
        y = _series(history, key)
        if np.isfinite(y).any() and np.nanmax(np.abs(y)) > 0:
            a.semilogy(rounds, np.where(y > 0, y, np.nan), "o-", label=key, lw=2.0 if key == "objective" else 1.2)
    a.set_xlabel("ICP round")
    a.set_title("objective terms at the end of each round")
    a.grid(alpha=0.3, which="both")
    a.legend(fontsize=8)
    a = ax[1, 1]
    a.bar(rounds, _series(history, "evaluations"), color="tab:green", alpha=0.7)
    a.set_xlabel("ICP round")
    a.set_ylabel("objective evaluations")
    a.set_title("L-BFGS work per round")
    a.grid(alpha=0.3, axis="y")
    t = _series(history, "time_s")
    if np.isfinite(t).any():
        b = a.twinx()
        b.plot(rounds, t, "k.-")
        b.set_ylabel("s")
    for a in ax.reshape(-1):
        a.set_xticks(r0 if len(r0) <= 16 else np.linspace(0, r0[-1], 9).round())
    fig.tight_layout()
    return atomic_write(path, lambda tmp: fig.savefig(tmp, format="png"))


@_quiet_vtk
def _convergence_pyvista(history, rounds: np.ndarray, path) -> Path:
    """The fallback without matplotlib: data RMS (and material RMS) per round as a pyvista chart."""
    pv, pl = _plotter((1000, 700))
    chart = pv.Chart2D(x_label="ICP round", y_label="mm")
    chart.title = "projection error per ICP round"
    chart.line(rounds.astype(float), _series(history, "rms"), color="tab:blue", width=3.0, label="data RMS")
    chart.scatter(rounds.astype(float), _series(history, "rms"), color="tab:blue", size=10)
    if any(h.get("material_rms") is not None for h in history):
        chart.line(rounds.astype(float), _series(history, "material_rms"), color="tab:orange", width=3.0,
                   style="--", label="material-point RMS")
    pl.add_chart(chart)
    return _screenshot(pl, path)
