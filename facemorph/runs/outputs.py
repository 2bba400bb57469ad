"""What a finished run writes: the reference and customized meshes in every format, the subject-frame
copies, the registered scan, and the figures."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from ..mesh import HermiteMesh
from .config import RunConfig
from .inputs import Inputs
from .metrics import displacement, truth_error


def write_outputs(cfg: RunConfig, inp: Inputs, fitted: HermiteMesh, moved: dict, run_dir: Path) -> list[Path]:
    from ..io.exformat import write_ex
    from ..io.meshes import export
    from ..vis import save_surface, skin_error_values

    field_name = cfg.model.field
    files = []
    res = cfg.output.resolution
    fmts = cfg.output.formats
    group = cfg.fit.group
    (run_dir / "reference" / "muscles").mkdir(parents=True, exist_ok=True)
    write_ex(inp.host, run_dir / "reference" / "host.exf", field=field_name)
    files.append(run_dir / "reference" / "host.exf")
    for name, m in inp.muscles.items():
        write_ex(m, run_dir / "reference" / "muscles" / f"{name}.exf", field=field_name)
        files.append(run_dir / "reference" / "muscles" / f"{name}.exf")

    def write(ref, new, stem: Path, surface_group, extra=None):
        out = []
        stem.parent.mkdir(parents=True, exist_ok=True)
        data = {"displacement": displacement(ref, new)}
        if inp.truth is not None:
            data["error"] = truth_error(inp.truth, ref, new)
        for fmt in fmts:
            if fmt == "exf":
                write_ex(new, stem.with_suffix(".exf"), field=field_name)
                out.append(stem.with_suffix(".exf"))
            elif fmt == "vtu":
                out.append(export(new, stem.with_suffix(".vtu"), point_data=data))
            elif fmt == "vtp":
                p = stem.parent / (stem.name + (f"_{surface_group}" if surface_group else "") + ".vtp")
                out.append(save_surface(new, p, group=surface_group, resolution=res, point_data={**data, **(extra or {})}))
            else:
                p = stem.parent / (stem.name + (f"_{surface_group}" if surface_group else "") + f".{fmt}")
                out.append(export(new, p, group=surface_group, resolution=res))
        return out

    skin_err = skin_error_values(fitted, inp.points, group)
    files += write(inp.host, fitted, run_dir / "host", group, {"projection_error": skin_err})
    for name in inp.muscles:
        files += write(inp.muscles[name], moved[name], run_dir / "muscles" / name, None)
    return files


def write_figures(cfg: RunConfig, inp: Inputs, fitted: HermiteMesh, moved: dict, history: list[dict], run_dir: Path) -> list[Path]:
    from .. import vis

    figdir = run_dir / "figures"
    figdir.mkdir(exist_ok=True)
    o = cfg.output
    kw = {"resolution": o.resolution, "window_size": o.window_size}
    files = [vis.skin_error_figure({"initial": inp.host, "customized": fitted}, inp.points, figdir / "skin_error.png",
                                   group=cfg.fit.group, resolution=2 * o.resolution, window_size=o.window_size,
                                   landmarks=inp.landmarks)]
    if inp.muscles:
        if inp.truth is not None:
            label = "error vs truth (mm)"
            values = {n: truth_error(inp.truth, inp.muscles[n], moved[n]) for n in inp.muscles}
        else:
            label = "displacement (mm)"
            values = {n: displacement(inp.muscles[n], moved[n], magnitude=True) for n in inp.muscles}
        files.append(vis.muscle_figure(fitted, inp.muscles, moved, values, figdir / "muscles.png", label=label,
                                       group=cfg.fit.group, **kw))
        for n in inp.muscles:
            files.append(vis.muscle_figure(fitted, inp.muscles, moved, values, figdir / f"muscle_{n}.png", label=label,
                                           group=cfg.fit.group, focus=n, **kw))
    files.append(vis.convergence_figure(history, figdir / "convergence.png"))
    return files


def write_registered_scan(cfg: RunConfig, inp: Inputs, d: Path) -> None:
    """The scan as the fit sees it (the model's frame, mm), to overlay on the fit: ``scan_registered.exf`` (a
    Zinc data-point file: the points in a group named as the fitted face group, the landmarks as named
    markers; cmgui/Zinc and scaffoldfitter read it), ``scan_registered.ply`` (MeshLab, ParaView) and
    ``scan_registered.vtp`` (ParaView: the points as vertices, and the landmarks as a second file
    ``scan_landmarks.vtp`` with their names in a ``name`` array)."""
    from ..io.atomic import atomic_write
    from ..io.exformat import write_datapoints

    pts = inp.points.detach().cpu().double().numpy()
    markers = {} if inp.landmarks is None else dict(zip(inp.landmarks.names, inp.landmarks.targets.numpy()))
    write_datapoints(d / "scan_registered.exf", pts, markers, {cfg.fit.group: np.arange(len(pts))})
    try:
        import trimesh

        cloud = trimesh.PointCloud(pts)
        atomic_write(d / "scan_registered.ply", lambda tmp: cloud.export(tmp, file_type="ply"))
    except ImportError:  # pragma: no cover - trimesh is a dependency
        pass
    try:
        import pyvista as pv
    except ImportError:  # pyvista is the 'vis' extra: without it, no .vtp
        return
    poly = pv.PolyData(pts)  # one vertex cell a point: ParaView shows them as points
    atomic_write(d / "scan_registered.vtp", lambda tmp: poly.save(tmp, binary=True))
    if markers:
        lm = pv.PolyData(np.stack([np.asarray(v, dtype=np.float64) for v in markers.values()]))
        lm.point_data["name"] = np.array(list(markers), dtype=str)
        atomic_write(d / "scan_landmarks.vtp", lambda tmp: lm.save(tmp, binary=True))


def write_subject_frame(cfg: RunConfig, inp: Inputs, fitted: HermiteMesh, moved: dict, d: Path) -> list[Path]:
    """The customized host and muscles in the scan's own frame and units (the inverse of the registration,
    then mm → the scan file's units): ``subject/host.exf``, ``subject/muscles/<name>.exf``, so that a
    subject's model lies where the subject's scan is."""
    if inp.transform is None and inp.scan_scale == 1.0:
        return []
    from ..io.exformat import write_ex
    from ..scan.registration import Transform

    inv = (inp.transform or Transform.identity()).inverse()

    def to_subject(m: HermiteMesh) -> HermiteMesh:
        with torch.no_grad():
            s = inv.apply_mesh(m.with_params(m.params.detach().to(torch.float64)))
            return s.with_params(s.params / inp.scan_scale)

    out = []
    (d / "subject" / "muscles").mkdir(parents=True, exist_ok=True)
    write_ex(to_subject(fitted), d / "subject" / "host.exf", field=cfg.model.field)
    out.append(d / "subject" / "host.exf")
    for name, m in moved.items():
        write_ex(to_subject(m), d / "subject" / "muscles" / f"{name}.exf", field=cfg.model.field)
        out.append(d / "subject" / "muscles" / f"{name}.exf")
    return out
