"""A run's results: :class:`RunResult`, the metrics (the paper's Table 1 per structure, the fit's, the
landmarks'), their Markdown tables, and the package versions recorded with a run."""

from __future__ import annotations

import json
import math
import platform
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from ..io.atomic import json_safe
from ..mesh import HermiteMesh
from .config import RunConfig
from .inputs import Inputs, Truth


@dataclass
class RunResult:
    """A finished run: where it is, the customized model, its metrics and its history."""

    run_dir: Path
    config: RunConfig
    reference: HermiteMesh
    host: HermiteMesh
    muscles_reference: dict[str, HermiteMesh]
    muscles: dict[str, HermiteMesh]
    metrics: dict
    history: list[dict]
    converged: bool
    resumed_from: int | None = None
    files: list[Path] = field(default_factory=list)

    @property
    def rounds(self) -> int:
        return len(self.history)

    def table(self) -> str:
        """The Table 1 rows as Markdown."""
        return table_markdown(self.metrics)


def package_versions() -> dict:
    """Versions of python, torch, numpy, facemorph (with its git commit when run from a checkout) and of the
    optional packages that are installed (scipy, pyvista, vtk, matplotlib, trimesh, open3d, cmlibs.zinc, ...)."""
    from importlib import metadata

    from .. import __version__

    out: dict[str, Any] = {
        "python": platform.python_version(),
        "platform": platform.platform(),
        "torch": torch.__version__,
        "numpy": np.__version__,
        "facemorph": __version__,
        "torch_threads": torch.get_num_threads(),
    }
    for dist in ("scipy", "pyvista", "vtk", "matplotlib", "trimesh", "PyYAML", "tqdm", "open3d", "open3d-cpu",
                 "kornia", "cmlibs.zinc", "scaffoldmaker"):
        try:
            out[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            pass
    out["zinc"] = out.get("cmlibs.zinc")
    root = Path(__file__).resolve().parents[2]  # the checkout holding facemorph/runs/
    if (root / ".git").exists():
        import subprocess

        try:
            head = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True,
                                  timeout=10, check=False)
            dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                                   capture_output=True, text=True, timeout=10, check=False)
            if head.returncode == 0:
                out["facemorph_git"] = {"commit": head.stdout.strip(), "dirty": bool(dirty.stdout.strip())}
        except (OSError, subprocess.SubprocessError):
            pass
    return out


def json_text(obj) -> str:
    return json.dumps(json_safe(obj), allow_nan=False, indent=1) + "\n"


def _fmt(x, digits: int = 3) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "—"
    return f"{x:.{digits}g}"


def landmark_markdown(metrics: Mapping) -> str:
    """The correspondence table: every landmark's distance (mm) from the scan's before and after the fit."""
    lm = metrics.get("landmarks") or {}
    per = lm.get("per_landmark") or {}
    if not per:
        return ""
    lines = ["| landmark | after registration (mm) | after the fit (mm) |", "|---|---|---|"]
    for name, r in per.items():
        lines.append(f"| {name} | {_fmt(r.get('before'))} | {_fmt(r.get('after'))} |")
    lines.append(f"| **RMS** | {_fmt(lm.get('rms_before'))} | {_fmt(lm.get('rms_after'))} |")
    extra = []
    if lm.get("rejected"):
        extra.append(f"rejected by the registration (not in the fit): {', '.join(lm['rejected'])}")
    if lm.get("down_weighted"):
        extra.append(f"turned down by the robust loss: {', '.join(lm['down_weighted'])}")
    return "\n".join(lines) + "\n" + "".join(f"\n{e}\n" for e in extra)


def table_markdown(metrics: Mapping) -> str:
    """The paper's Table 1 (per structure: initial and customized RMS projection error, absolute volume change;
    material-point RMS against the truth for synthetic cases) as a Markdown table."""
    rows = metrics.get("structures", {})
    truth = any(r.get("material_rms_mm") is not None for r in rows.values())
    head = ["structure", "initial RMS (mm)", "customized RMS (mm)", "abs. volume change (%)"]
    if truth:
        head += ["material RMS initial (mm)", "material RMS (mm)"]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
    for name, r in rows.items():
        cells = [name, _fmt(r.get("initial_rms_mm")), _fmt(r.get("customized_rms_mm")),
                 _fmt(r.get("abs_volume_change_percent"), 2)]
        if truth:
            cells += [_fmt(r.get("material_rms_initial_mm")), _fmt(r.get("material_rms_mm"))]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _muscle_rows(cfg: RunConfig, inp: Inputs, moved: dict[str, HermiteMesh]) -> dict[str, dict]:
    from ..fit.projection import project_to_faces
    from ..mesh.synthetic import sample_surface

    rows = {}
    s = cfg.scan.synthetic
    for i, (name, ref) in enumerate(inp.muscles.items()):
        new = moved[name]
        V0, V = float(ref.volume()), float(new.volume())
        disp = displacement(ref, new, magnitude=True)(*_nodes_xi(ref))
        row: dict[str, Any] = {
            "kind": "muscle",
            "initial_rms_mm": None,
            "customized_rms_mm": None,
            "abs_volume_change_percent": abs(100 * (V - V0) / V0),
            "max_displacement_mm": float(disp.max()),
            "mean_displacement_mm": float(disp.mean()),
        }
        data = None
        if name in inp.muscle_data:
            data = torch.as_tensor(inp.muscle_data[name], dtype=torch.float64)
            row["data"] = f"{len(data)} points from {cfg.scan.muscle_data[name]}"
        elif inp.truth is not None and s is not None and s.muscle_points > 0:
            g = torch.Generator().manual_seed((cfg.seed if s.seed is None else s.seed) + 1000 + i)
            data, _, _ = sample_surface(ref, None, s.muscle_points, inp.truth.phi, generator=g)
            row["data"] = f"{s.muscle_points} points on the true deformed surface"
        if data is not None:
            with torch.no_grad():
                row["initial_rms_mm"] = float(project_to_faces(ref, data).distance.pow(2).mean().sqrt())
                row["customized_rms_mm"] = float(project_to_faces(new, data).distance.pow(2).mean().sqrt())
            row["points"] = len(data)
        if inp.truth is not None:
            g = torch.Generator().manual_seed(cfg.seed + 2000 + i)
            n = max(s.material_points if s is not None else 1000, 1)
            el = torch.randint(0, ref.n_elements, (n,), generator=g)
            xi = torch.rand(n, ref.dim, dtype=torch.float64, generator=g)
            row["material_rms_initial_mm"] = inp.truth.rms(ref, ref, el, xi)
            row["material_rms_mm"] = inp.truth.rms(ref, new, el, xi)
        rows[name] = row
    return rows


def _nodes_xi(mesh: HermiteMesh) -> tuple[Tensor, Tensor]:
    """Material points at every element corner (for nodal displacement statistics)."""
    corners = torch.tensor([[(n >> d) & 1 for d in range(mesh.dim)] for n in range(2**mesh.dim)], dtype=mesh.dtype)
    el = torch.arange(mesh.n_elements).repeat_interleave(len(corners))
    return el, corners.repeat(mesh.n_elements, 1)


def run_metrics(cfg: RunConfig, inp: Inputs, fitted: HermiteMesh, moved: dict, history: list[dict], converged: bool,
             resumed_from: int | None, t_run: float) -> dict:
    first, last = history[0], history[-1]
    host_row: dict[str, Any] = {
        "kind": "host",
        "group": cfg.fit.group,
        "initial_rms_mm": first["rms_initial"],
        "customized_rms_mm": last["rms"],
        "abs_volume_change_percent": abs(last["volume_change_percent"]),
        "volume_change_percent": last["volume_change_percent"],
        "max_error_mm": last["max"],
        "points": len(inp.points),
        "points_used": last["points_used"],
    }
    if inp.truth is not None:
        me, mxi = inp.truth.material
        host_row["material_rms_initial_mm"] = inp.truth.rms(inp.host, inp.host, me, mxi)
        host_row["material_rms_mm"] = inp.truth.rms(inp.host, fitted, me, mxi)
    structures = {"host": host_row, **_muscle_rows(cfg, inp, moved)}
    return {
        "name": cfg.name,
        "config": cfg.source,
        "model": inp.model_source,
        "scan": inp.scan_source,
        "structures": structures,
        "fit": {
            "rounds": len(history),
            "max_rounds": cfg.fit.max_outer,
            "converged": converged,
            "stop_reason": last.get("stop_reason") or ("max_outer" if not converged else None),
            "points_edge_kept": last.get("points_edge_kept"),
            "points_edge_excluded": last.get("points_edge_excluded"),
            "length_scale_mm": last.get("length_scale_mm"),
            "rms_initial": first["rms_initial"],
            "rms_final": last["rms"],
            "max_final": last["max"],
            "volume_change_percent": last["volume_change_percent"],
            "min_jacobian": last["min_jacobian"],
            "evaluations": int(sum(h["evaluations"] for h in history)),
            "fit_time_s": float(sum(h["time_s"] for h in history)),
        },
        "registration": None if inp.transform is None else {
            "scale": inp.transform.scale, "angle_deg": inp.transform.angle_deg,
            "landmark_rms": inp.transform.landmark_rms, "rejected": list(inp.transform.rejected),
        },
        "landmarks": _landmark_metrics(inp, fitted),
        "transfer": {"method": cfg.transfer.method, "outside": cfg.transfer.outside},
        "resumed_from_round": resumed_from,
        "time_s": t_run,
    }


def _landmark_metrics(inp: Inputs, fitted: HermiteMesh) -> dict | None:
    """Correspondence: the model's landmarks on the reference host (after registration) and on the customized
    one, against the scan's landmarks in the model frame; which were used and which the registration
    rejected (the rejected ones are measured too, and left out of ``rms_*``)."""
    if inp.landmarks is None and inp.transform is None:
        return None
    from ..fit import landmark_report

    out: dict[str, Any] = {"used": [], "rejected": list(getattr(inp.transform, "rejected", ()) or ())}
    if inp.landmarks is not None:
        out.update(landmark_report(inp.landmarks, inp.host, fitted))
        out["used"] = list(inp.landmarks.names)
    return out


def displacement(ref: HermiteMesh, new: HermiteMesh, magnitude: bool = False) -> Callable[[Tensor, Tensor], Tensor]:
    """``(elements, xi) -> new − ref`` at material points (``(N, 3)``, or ``(N,)`` lengths)."""

    def f(el: Tensor, xi: Tensor) -> Tensor:
        with torch.no_grad():
            d = new.evaluate(el, xi) - ref.evaluate(el, xi)
        return d.norm(dim=-1) if magnitude else d

    return f


def truth_error(truth: Truth, ref: HermiteMesh, new: HermiteMesh) -> Callable[[Tensor, Tensor], Tensor]:
    """``(elements, xi) -> ‖new − truth‖`` at material points of ``ref`` (mm)."""

    def f(el: Tensor, xi: Tensor) -> Tensor:
        with torch.no_grad():
            return (new.evaluate(el, xi) - truth.positions(ref, el, xi)).norm(dim=-1)

    return f
