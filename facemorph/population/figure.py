"""``overview.png``: the mean skin by spread, the modes' explained variance, the per-subject fit."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from .stats import PCAResult


def _skin_image(mesh, field, group, resolution: int, size=(900, 900)):
    """The mean skin coloured by spread, rendered off-screen (pyvista) to an RGB array; None without pyvista."""
    try:
        from .. import vis

        vis.require("pyvista", "vis", "the population overview")
    except ImportError:  # MissingDependencyError too  # pragma: no cover - depends on the environment
        return None
    poly = vis.surface_polydata(mesh, group, resolution, {"spread": field})
    direction = vis.view_direction(mesh, group)

    @vis._quiet_vtk
    def render():
        _, pl = vis._plotter(size)
        try:
            pl.add_mesh(poly, scalars="spread", cmap="magma", smooth_shading=True,
                        scalar_bar_args=vis._bar("spread: RMS distance from the mean (mm)"))
            vis._camera(pl, poly, direction)
            return pl.screenshot(return_img=True)
        finally:
            pl.close()

    return render()


def overview_figure(mean_host, spread_field, group, pca: PCAResult, subjects: Mapping[str, dict],
                    failed: Mapping[str, dict], path, resolution: int = 4, size=(16.0, 5.6),
                    node_rms: Sequence[float] | None = None, pca_space: str = "parameters") -> Path:
    """``overview.png``: (a) the mean skin coloured by the spread, (b) the explained variance of each mode
    (bars) and its cumulative sum, (c) per subject the fit's final RMS (bars; initial RMS as markers) and the
    host's volume change (right axis); failed subjects are listed. matplotlib (Agg, no pyplot state)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from ..io.atomic import atomic_write

    fig = Figure(figsize=tuple(size), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.subplots(1, 3, gridspec_kw={"width_ratios": [1.1, 1.0, 1.3]})
    _skin_panel(fig, ax[0], mean_host, spread_field, group, resolution, len(subjects))
    _modes_panel(ax[1], pca, node_rms, pca_space)
    _subjects_panel(ax[2], subjects, failed)
    fig.tight_layout()
    return atomic_write(path, lambda tmp: fig.savefig(tmp, format="png"))


def _skin_panel(fig, a, mean_host, spread_field, group, resolution: int, n_subjects: int) -> None:
    """(a) the mean skin coloured by the spread (a flat projection without pyvista)."""
    img = _skin_image(mean_host, spread_field, group, resolution)
    if img is not None:
        a.imshow(img)
        a.set_axis_off()
    else:  # pragma: no cover - pyvista missing: a flat projection
        import torch

        from ..io.meshes import surface_arrays

        s = surface_arrays(mean_host, group, resolution)
        val = np.asarray(spread_field(torch.as_tensor(s.elements), torch.as_tensor(s.xi)))
        V = s.vertices - s.vertices.mean(0)
        _, _, vt = np.linalg.svd(V, full_matrices=False)
        xy = V @ vt[:2].T
        tp = a.tripcolor(xy[:, 0], xy[:, 1], s.triangles, val, cmap="magma", shading="gouraud")
        fig.colorbar(tp, ax=a, label="spread (mm)")
        a.set_aspect("equal")
    a.set_title(f"mean model ({n_subjects} subjects): skin by spread")


def _modes_panel(a, pca: PCAResult, node_rms: Sequence[float] | None, pca_space: str) -> None:
    """(b) the explained variance of each mode (bars, labelled with the node RMS at 1σ) and its cumulative sum."""
    if pca.n_modes:
        k = np.arange(1, pca.n_modes + 1)
        a.bar(k, 100 * pca.explained_variance_ratio, color="tab:blue", alpha=0.8, label="mode")
        a.plot(k, 100 * np.cumsum(pca.explained_variance_ratio), "o-", color="black", label="cumulative")
        if node_rms is not None:  # how far the nodes move at 1 sigma (RMS over nodes)
            for i in range(pca.n_modes):
                a.annotate(f"{node_rms[i]:.2g} mm", (k[i], 100 * pca.explained_variance_ratio[i]), ha="center",
                           va="bottom", fontsize=8)
        a.set_xticks(k)
        a.set_ylim(0, 105)
        a.legend(fontsize=8, loc="center right")
    else:
        a.text(0.5, 0.5, "no modes\n(fewer than two distinct subjects)", ha="center", va="center",
               transform=a.transAxes)
    a.set_xlabel("mode")
    a.set_ylabel("explained variance (%)")
    title = ("principal modes of the host's parameters" if pca_space == "parameters" else
             "principal modes of the host's node positions")
    if node_rms is not None and pca.n_modes:
        title += "\n(labels: node RMS at 1σ)"
    a.set_title(title, fontsize=11)
    a.grid(alpha=0.3, axis="y")


def _subjects_panel(a, subjects: Mapping[str, dict], failed: Mapping[str, dict]) -> None:
    """(c) per subject the fit's final RMS (bars; initial RMS as markers) and the host's volume change (right
    axis); the failed subjects in the title."""
    names = list(subjects)
    x = np.arange(len(names))
    rms = np.array([subjects[n].get("rms_final_mm", np.nan) for n in names], dtype=np.float64)
    rms0 = np.array([subjects[n].get("rms_initial_mm", np.nan) for n in names], dtype=np.float64)
    dv = np.array([subjects[n].get("volume_change_percent", np.nan) for n in names], dtype=np.float64)
    a.bar(x - 0.2, np.nan_to_num(rms), width=0.4, color="tab:green", label="final RMS (mm)")
    if np.isfinite(rms0).any():
        a.plot(x - 0.2, rms0, "v", color="tab:green", markerfacecolor="none", label="initial RMS (mm)")
    a.set_ylabel("data RMS (mm)")
    a.set_xticks(x)
    a.set_xticklabels(names, rotation=45 if len(names) > 8 else 0, fontsize=8)
    b = a.twinx()
    b.bar(x + 0.2, np.nan_to_num(dv), width=0.4, color="tab:red", alpha=0.7, label="volume change (%)")
    b.axhline(0.0, color="grey", lw=0.8)
    b.set_ylabel("host volume change (%)")
    h1, l1 = a.get_legend_handles_labels()
    h2, l2 = b.get_legend_handles_labels()
    a.legend(h1 + h2, l1 + l2, fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.1), ncol=3, frameon=False)
    title = "per subject"
    if failed:
        shown = ", ".join(sorted(failed)[:6]) + (" ..." if len(failed) > 6 else "")
        title += f" (failed: {shown})"
    a.set_title(title)
    a.grid(alpha=0.3, axis="y")
