"""``summarize``: a batch's population outputs (mean model, spread, modes, figure) from its run directories."""

from __future__ import annotations

import csv
import io
import json
import logging
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from ..errors import FileFormatError
from .figure import overview_figure
from .rundirs import check_correspondence, done_run_dirs, read_run_models
from .stats import PopulationError, mode_displacements, node_positions, node_spread, parameter_matrix, pca_modes, population_mean

log = logging.getLogger(__package__)  # facemorph.population, as before the split


def _run_metrics(run_dir: Path) -> dict:
    p = run_dir / "metrics.json"
    if not p.exists():
        return {}
    try:
        m = json.loads(p.read_text(encoding="utf-8"))
    except ValueError:
        log.warning("%s: not JSON; its metrics are left out", p)
        return {}
    fit = m.get("fit") or {}
    reg = m.get("registration") or {}
    return {k: v for k, v in {
        "rms_initial_mm": fit.get("rms_initial"),
        "rms_final_mm": fit.get("rms_final"),
        "volume_change_percent": fit.get("volume_change_percent"),
        "rounds": fit.get("rounds"),
        "registration_landmark_rms_mm": reg.get("landmark_rms"),
        "registration_scale": reg.get("scale"),
    }.items() if v is not None}



def summarize(
    run_dirs: Mapping[str, Path],
    out_dir,
    failed: Mapping[str, dict] | None = None,
    *,
    modes: int = 3,
    figure: bool = True,
    group: str | None = "skin",
    resolution: int = 4,
    space: str = "nodes",
) -> dict:
    """Population outputs from the successful subjects' run directories (``{id: run_dir}``, each with
    ``host.exf`` and ``muscles/*.exf``) into ``out_dir``::

        mean/host.exf, mean/muscles/<name>.exf   the mean model: the mean of the nodal parameters (positions
                                                 and derivatives), same topology, markers and groups
        spread.npy                               (Nn,) RMS distance of each host node from the mean (mm)
        spread.csv                               structure,node_id,x,y,z,spread_mm: host and muscle nodes
                                                 (x, y, z: the mean position)
        spread.vtp                               the mean skin (``group``) with point data ``spread``: the RMS
                                                 distance from the mean at each surface point (at nodes the
                                                 nodal spread), plus element_id, face, xi
        modes.json                               PCA of the host's parameter vectors: per mode σ (mm), variance,
                                                 explained variance ratio, each subject's score
        modes/mode<k>_plus.exf, _minus.exf       the host at mean ± 2σ_k along mode k (k ≤ ``modes``), and
        modes/mode<k>_plus_muscles/<name>.exf    the muscles moved along with it (:func:`mode_displacements`)
        overview.png                             mean skin coloured by spread, explained variance, per-subject
                                                 fit RMS and volume change (``figure``)
        population.json                          the returned summary (written last)

    With one subject there are no modes (modes.json says so) and the spread is 0; with N subjects at most
    N − 1 modes exist.

    Args:
        failed: ``{id: {"reason": ...}}`` of subjects that did not finish (recorded and drawn, not pooled).
        modes: how many modes to write as meshes (all are in modes.json).
        space: what the PCA is of: ``"nodes"`` (node positions only, in mm: the default, because the
            derivatives, which a fit leaves freer, would otherwise steer the modes) or ``"parameters"``
            (every nodal parameter of the host, positions and derivatives). Either way the mode meshes carry every parameter, by regression
            on the modes' scores (:func:`mode_displacements`), so they are valid meshes of the same topology.

    Returns:
        ``{"n", "subjects", "failed", "mean_spread_mm", "max_spread_mm", "n_modes", "explained_variance_ratio",
        "mode_std_mm", "files", ...}``.

    Raises:
        PopulationError: no subjects, or a subject not in correspondence (named).
        FileNotFoundError, FileFormatError: a run directory without host.exf, a malformed EX file.
    """
    import torch

    from ..io.atomic import atomic_write_text, json_safe
    from ..io.exformat import write_ex

    out = Path(out_dir)
    failed = {str(k): dict(v) for k, v in (failed or {}).items()}
    ids = [str(k) for k in run_dirs]
    if not ids:
        raise PopulationError("summarize: no successful subjects to pool"
                              + (f" ({len(failed)} failed: {', '.join(sorted(failed))})" if failed else ""))
    models = {}
    for sid in ids:
        try:
            models[sid] = read_run_models(run_dirs[sid])
        except FileFormatError as exc:
            raise FileFormatError(exc.path, exc.line, f"subject {sid}: {exc.reason}") from exc
    check_correspondence(models)
    N = len(ids)
    ref_host, ref_muscles = models[ids[0]]
    files: list[Path] = []

    # ---- mean model
    Xh = parameter_matrix([models[s][0] for s in ids])
    P = ref_host.n_params
    mean_host = ref_host.with_params(torch.as_tensor(population_mean(Xh).reshape(P, 3)))
    write_ex(mean_host, out / "mean" / "host.exf")
    files.append(out / "mean" / "host.exf")
    Xm, mean_muscles = {}, {}
    for name, m in ref_muscles.items():
        Xm[name] = parameter_matrix([models[s][1][name] for s in ids])
        mean_muscles[name] = m.with_params(torch.as_tensor(population_mean(Xm[name]).reshape(m.n_params, 3)))
        write_ex(mean_muscles[name], out / "mean" / "muscles" / f"{name}.exf")
        files.append(out / "mean" / "muscles" / f"{name}.exf")

    # ---- spread
    pos = node_positions(ref_host, Xh.reshape(N, P, 3))
    spread = node_spread(pos)
    mean_pos = pos.mean(0)

    def save_npy(tmp: str) -> None:
        with open(tmp, "wb") as fh:
            np.save(fh, spread)

    from ..io.atomic import atomic_write

    files.append(atomic_write(out / "spread.npy", save_npy))
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["structure", "node_id", "x", "y", "z", "spread_mm"])
    for i, nid in enumerate(ref_host.node_ids):
        w.writerow(["host", int(nid), *(repr(float(c)) for c in mean_pos[i]), repr(float(spread[i]))])
    muscle_spread = {}
    for name, m in ref_muscles.items():
        mp = node_positions(m, Xm[name].reshape(N, m.n_params, 3))
        sp = node_spread(mp)
        muscle_spread[name] = sp
        for i, nid in enumerate(m.node_ids):
            w.writerow([name, int(nid), *(repr(float(c)) for c in mp.mean(0)[i]), repr(float(sp[i]))])
    files.append(atomic_write_text(out / "spread.csv", buf.getvalue()))
    batch = ref_host.with_params(torch.as_tensor(Xh.reshape(N, P, 3)))
    surf_group = group if group in ref_host.groups else None

    def spread_field(el, xi):
        with torch.no_grad():
            x = batch.evaluate(el, xi)  # (N, V, 3)
            return (x - x.mean(0, keepdim=True)).pow(2).sum(-1).mean(0).sqrt()

    spread_vtp = None
    try:
        from ..vis import save_surface

        spread_vtp = save_surface(mean_host, out / "spread.vtp", group=surf_group, resolution=resolution,
                                  point_data={"spread": spread_field})
        files.append(spread_vtp)
    except ImportError as exc:  # pyvista missing: the rest stands
        log.warning("spread.vtp not written: %s", exc)

    # ---- modes
    if space not in ("parameters", "nodes"):
        raise PopulationError(f"summarize: space must be 'parameters' or 'nodes', got {space!r}")
    pca = pca_modes(Xh if space == "parameters" else pos.reshape(N, -1))
    K = min(int(modes), pca.n_modes)
    disp = {name: mode_displacements(Xm[name], pca) for name in ref_muscles}
    host_disp = mode_displacements(Xh, pca)
    mode_rows = []
    for k in range(pca.n_modes):
        node_d = node_positions(ref_host, host_disp[k].reshape(P, 3))  # the 1-sigma change of each node
        node_len = np.linalg.norm(node_d, axis=1)
        row = {"mode": k + 1, "std_mm": float(pca.std[k]), "variance_mm2": float(pca.variance[k]),
               "node_rms_mm_at_1sigma": float(np.sqrt((node_len**2).mean())),
               "node_max_mm_at_1sigma": float(node_len.max()),
               "explained_variance_ratio": float(pca.explained_variance_ratio[k]),
               "cumulative_ratio": float(pca.explained_variance_ratio[: k + 1].sum()),
               "scores": {sid: float(pca.scores[i, k] / pca.std[k]) if pca.std[k] > 0 else 0.0
                          for i, sid in enumerate(ids)}}
        if k < K:
            row["meshes"] = {}
            for c, tag in ((2.0, "plus"), (-2.0, "minus")):
                hp = Xh.mean(axis=0) + c * host_disp[k]
                hm = ref_host.with_params(torch.as_tensor(hp.reshape(P, 3)))
                path = out / "modes" / f"mode{k + 1}_{tag}.exf"
                write_ex(hm, path)
                files.append(path)
                with torch.no_grad():
                    row[f"min_jacobian_{tag}"] = float(hm.min_jacobians(n=4).min())
                row["meshes"][tag] = str(path.relative_to(out))
                for name, m in ref_muscles.items():
                    mp = Xm[name].mean(0) + c * disp[name][k]
                    mpath = out / "modes" / f"mode{k + 1}_{tag}_muscles" / f"{name}.exf"
                    write_ex(m.with_params(torch.as_tensor(mp.reshape(m.n_params, 3))), mpath)
                    files.append(mpath)
        mode_rows.append(row)
    node_rms = [r["node_rms_mm_at_1sigma"] for r in mode_rows]
    modes_doc = {
        "subjects": ids,
        "n": N,
        "space": space,
        "parameters": ("all nodal parameters of the host (positions and derivatives)" if space == "parameters"
                       else "the host's node positions") + ", mm; PCA by SVD of the "
                      "centred vectors; std_mm: sigma of a mode in that space (the norm of the 1-sigma "
                      "change of the whole vector); node_rms_mm_at_1sigma: the RMS over nodes of the "
                      "nodes' displacement at 1 sigma; scores in units of each mode's sigma",
        "n_modes": pca.n_modes,
        "total_variance_mm2": float(pca.total_variance),
        "explained_variance_ratio": [float(x) for x in pca.explained_variance_ratio],
        "std_mm": [float(x) for x in pca.std],
        "node_rms_mm_at_1sigma": node_rms,
        "modes": mode_rows,
        "note": None if pca.n_modes else ("one subject: no variation to analyse" if N == 1
                                          else "the subjects' hosts are identical: no variation"),
    }
    files.append(atomic_write_text(out / "modes.json",
                                   json.dumps(json_safe(modes_doc), indent=1, allow_nan=False) + "\n"))

    # ---- per subject
    subjects = {}
    for sid in ids:
        host = models[sid][0]
        with torch.no_grad():
            vol = float(host.volume())
        subjects[sid] = {"run_dir": str(run_dirs[sid]), "volume_mm3": vol, **_run_metrics(Path(run_dirs[sid]))}
    with torch.no_grad():
        mean_volume = float(mean_host.volume())
        mean_min_j = float(mean_host.min_jacobians(n=4).min())

    summary = {
        "format": "facemorph-population",
        "version": 1,
        "n": N,
        "subjects": subjects,
        "failed": failed,
        "mean": {"host": "mean/host.exf", "muscles": {n: f"mean/muscles/{n}.exf" for n in ref_muscles},
                 # volume is cubic in the parameters: the mean model's volume is not the subjects' mean volume
                 "volume_mm3": mean_volume,
                 "subjects_mean_volume_mm3": float(np.mean([subjects[s]["volume_mm3"] for s in ids])),
                 "min_jacobian": mean_min_j},
        "mean_spread_mm": float(spread.mean()),
        "rms_spread_mm": float(np.sqrt((spread**2).mean())),
        "max_spread_mm": float(spread.max()),
        "max_spread_node": int(ref_host.node_ids[int(spread.argmax())]),
        "muscle_mean_spread_mm": {n: float(s.mean()) for n, s in muscle_spread.items()},
        "n_modes": pca.n_modes,
        "pca_space": space,
        "explained_variance_ratio": [float(x) for x in pca.explained_variance_ratio],
        "mode_std_mm": [float(x) for x in pca.std],
        "mode_node_rms_mm": node_rms,
    }
    if figure:
        try:
            files.append(overview_figure(mean_host, spread_field, surf_group, pca, subjects, failed,
                                         out / "overview.png", resolution=resolution, node_rms=node_rms,
                                         pca_space=space))
        except ImportError as exc:
            log.warning("overview.png not written: %s", exc)
    _remove_stale(out, files)
    summary["files"] = [str(Path(f).relative_to(out)) for f in files] + ["population.json"]
    atomic_write_text(out / "population.json", json.dumps(json_safe(summary), indent=1, allow_nan=False) + "\n")
    summary["out_dir"] = str(out)
    return summary


def _remove_stale(out: Path, written: Sequence[Path]) -> None:
    """Remove the mean and mode meshes of an earlier summary that this one did not write (fewer modes or other
    muscles), so the folder holds one population's outputs only. Nothing outside mean/ and modes/ is touched."""
    keep = {Path(f).resolve() for f in written}
    for sub in ("mean", "modes"):
        d = out / sub
        if not d.is_dir():
            continue
        for f in sorted(d.rglob("*.exf")):
            if f.resolve() not in keep:
                f.unlink()
        for dd in sorted((x for x in d.rglob("*") if x.is_dir()), key=lambda x: -len(x.parts)):
            if not any(dd.iterdir()):
                dd.rmdir()


def summarize_batch(batch_dir, out_dir=None, **kw) -> dict:
    """:func:`summarize` of a batch output folder's finished subjects (:func:`done_run_dirs`) into ``out_dir``
    (default ``<batch_dir>/population``)."""
    done, failed = done_run_dirs(batch_dir)
    return summarize(done, Path(out_dir) if out_dir is not None else Path(batch_dir) / "population", failed, **kw)

