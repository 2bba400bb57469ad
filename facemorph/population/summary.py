"""``summarize``: a batch's population outputs (mean model, spread, modes, figure) from its run directories."""

from __future__ import annotations

import csv
import io
import json
import logging
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from ..errors import FileFormatError
from ..io.atomic import atomic_write, atomic_write_text, json_safe
from ..io.exformat import write_ex
from .figure import overview_figure
from .rundirs import check_correspondence, done_run_dirs, read_run_models
from .stats import (
    PCAResult,
    PopulationError,
    mode_displacements,
    node_positions,
    node_spread,
    parameter_matrix,
    pca_modes,
    population_mean,
)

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


@dataclass
class _Pool:
    """The successful subjects' models, stacked: ``Xh`` ``(N, 3P)`` the hosts' parameter vectors, ``Xm`` the
    same per muscle; ``files`` what has been written into ``out``, in order."""

    out: Path
    ids: list[str]
    models: dict[str, tuple]
    Xh: np.ndarray
    Xm: dict[str, np.ndarray]
    files: list[Path] = field(default_factory=list)

    @property
    def host(self):
        return self.models[self.ids[0]][0]

    @property
    def muscles(self) -> dict:
        return self.models[self.ids[0]][1]

    @property
    def n(self) -> int:
        return len(self.ids)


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
    ``host.exf`` and ``muscles/*.exf``) into ``out_dir``: the mean model (``mean/``), the per-node spread
    (``spread.npy``, ``.csv``, ``.vtp``), the principal modes (``modes.json``, ``modes/``), ``overview.png``
    (``figure``) and ``population.json`` (the returned summary, written last); each file is described in
    docs/population.md. With one subject there are no modes (modes.json says so) and the spread is 0; with
    N subjects at most N − 1 modes exist.

    Args:
        failed: ``{id: {"reason": ...}}`` of subjects that did not finish (recorded and drawn, not pooled).
        modes: how many modes to write as meshes (all are in modes.json).
        space: what the PCA is of: ``"nodes"`` (node positions only, in mm: the default, because the
            derivatives, which a fit leaves freer, would otherwise steer the modes) or ``"parameters"``
            (every nodal parameter of the host, positions and derivatives). Either way the mode meshes carry
            every parameter, by regression on the modes' scores (:func:`mode_displacements`), so they are
            valid meshes of the same topology.

    Returns:
        ``{"n", "subjects", "failed", "mean_spread_mm", "max_spread_mm", "n_modes", "explained_variance_ratio",
        "mode_std_mm", "files", ...}``.

    Raises:
        PopulationError: no subjects, or a subject not in correspondence (named).
        FileNotFoundError, FileFormatError: a run directory without host.exf, a malformed EX file.
    """
    out = Path(out_dir)
    failed = {str(k): dict(v) for k, v in (failed or {}).items()}
    pool = _pool(run_dirs, out, failed)
    mean_host = _write_mean(pool)
    pos, spread, muscle_spread = _write_spread(pool)
    spread_field = _spread_field(pool)
    surf_group = group if group in pool.host.groups else None
    _write_spread_vtp(pool, mean_host, spread_field, surf_group, resolution)
    pca, node_rms = _write_modes(pool, pos, space, modes)
    subjects = _subject_records(pool, run_dirs)
    summary = _summary_doc(pool, mean_host, subjects, failed, spread, muscle_spread, pca, space, node_rms)
    if figure:
        try:
            pool.files.append(overview_figure(mean_host, spread_field, surf_group, pca, subjects, failed,
                                              out / "overview.png", resolution=resolution, node_rms=node_rms,
                                              pca_space=space))
        except ImportError as exc:
            log.warning("overview.png not written: %s", exc)
    _remove_stale(out, pool.files)
    summary["files"] = [str(Path(f).relative_to(out)) for f in pool.files] + ["population.json"]
    atomic_write_text(out / "population.json", json.dumps(json_safe(summary), indent=1, allow_nan=False) + "\n")
    summary["out_dir"] = str(out)
    return summary


def _pool(run_dirs: Mapping[str, Path], out: Path, failed: Mapping[str, dict]) -> _Pool:
    """The subjects' models, read and checked to be in correspondence, with their parameter matrices."""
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
    ref_muscles = models[ids[0]][1]
    return _Pool(out, ids, models, parameter_matrix([models[s][0] for s in ids]),
                 {name: parameter_matrix([models[s][1][name] for s in ids]) for name in ref_muscles})


def _write_mean(pool: _Pool):
    """``mean/host.exf`` and ``mean/muscles/<name>.exf``: the mean of the nodal parameters; the mean host."""
    P = pool.host.n_params
    mean_host = pool.host.with_params(torch.as_tensor(population_mean(pool.Xh).reshape(P, 3)))
    write_ex(mean_host, pool.out / "mean" / "host.exf")
    pool.files.append(pool.out / "mean" / "host.exf")
    for name, m in pool.muscles.items():
        mean_muscle = m.with_params(torch.as_tensor(population_mean(pool.Xm[name]).reshape(m.n_params, 3)))
        write_ex(mean_muscle, pool.out / "mean" / "muscles" / f"{name}.exf")
        pool.files.append(pool.out / "mean" / "muscles" / f"{name}.exf")
    return mean_host


def _write_spread(pool: _Pool) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    """``spread.npy`` (host nodes) and ``spread.csv`` (host and muscle nodes at their mean positions); the
    host's node positions ``(N, Nn, 3)``, its spread and each muscle's."""
    N, P = pool.n, pool.host.n_params
    pos = node_positions(pool.host, pool.Xh.reshape(N, P, 3))
    spread = node_spread(pos)
    mean_pos = pos.mean(0)

    def save_npy(tmp: str) -> None:
        with open(tmp, "wb") as fh:
            np.save(fh, spread)

    pool.files.append(atomic_write(pool.out / "spread.npy", save_npy))
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["structure", "node_id", "x", "y", "z", "spread_mm"])
    for i, nid in enumerate(pool.host.node_ids):
        w.writerow(["host", int(nid), *(repr(float(c)) for c in mean_pos[i]), repr(float(spread[i]))])
    muscle_spread = {}
    for name, m in pool.muscles.items():
        mp = node_positions(m, pool.Xm[name].reshape(N, m.n_params, 3))
        sp = node_spread(mp)
        muscle_spread[name] = sp
        for i, nid in enumerate(m.node_ids):
            w.writerow([name, int(nid), *(repr(float(c)) for c in mp.mean(0)[i]), repr(float(sp[i]))])
    pool.files.append(atomic_write_text(pool.out / "spread.csv", buf.getvalue()))
    return pos, spread, muscle_spread


def _spread_field(pool: _Pool):
    """``field(elements, xi)``: the RMS over subjects of the distance from the mean at those material points."""
    batch = pool.host.with_params(torch.as_tensor(pool.Xh.reshape(pool.n, pool.host.n_params, 3)))

    def spread_field(el, xi):
        with torch.no_grad():
            x = batch.evaluate(el, xi)  # (N, V, 3)
            return (x - x.mean(0, keepdim=True)).pow(2).sum(-1).mean(0).sqrt()

    return spread_field


def _write_spread_vtp(pool: _Pool, mean_host, spread_field, surf_group, resolution: int) -> None:
    """``spread.vtp``: the mean skin with point data ``spread`` (left out, with a warning, without pyvista)."""
    try:
        from ..vis import save_surface

        spread_vtp = save_surface(mean_host, pool.out / "spread.vtp", group=surf_group, resolution=resolution,
                                  point_data={"spread": spread_field})
        pool.files.append(spread_vtp)
    except ImportError as exc:  # pyvista missing: the rest stands
        log.warning("spread.vtp not written: %s", exc)


def _write_modes(pool: _Pool, pos: np.ndarray, space: str, modes: int) -> tuple[PCAResult, list[float]]:
    """``modes.json`` and the meshes of the first ``modes`` modes; the PCA and each mode's node RMS at 1σ."""
    if space not in ("parameters", "nodes"):
        raise PopulationError(f"summarize: space must be 'parameters' or 'nodes', got {space!r}")
    N = pool.n
    pca = pca_modes(pool.Xh if space == "parameters" else pos.reshape(N, -1))
    K = min(int(modes), pca.n_modes)
    host_disp = mode_displacements(pool.Xh, pca)
    disp = {name: mode_displacements(pool.Xm[name], pca) for name in pool.muscles}
    mode_rows = []
    for k in range(pca.n_modes):
        row = _mode_row(pool, pca, k, host_disp[k])
        if k < K:
            _write_mode_meshes(pool, k, host_disp[k], {name: d[k] for name, d in disp.items()}, row)
        mode_rows.append(row)
    node_rms = [r["node_rms_mm_at_1sigma"] for r in mode_rows]
    modes_doc = {
        "subjects": pool.ids,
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
    pool.files.append(atomic_write_text(pool.out / "modes.json",
                                        json.dumps(json_safe(modes_doc), indent=1, allow_nan=False) + "\n"))
    return pca, node_rms


def _mode_row(pool: _Pool, pca: PCAResult, k: int, host_disp_k: np.ndarray) -> dict:
    """Mode k's entry of ``modes.json`` (k from 0): σ, variance, how far the nodes move at 1σ, the scores."""
    node_d = node_positions(pool.host, host_disp_k.reshape(pool.host.n_params, 3))  # the 1-sigma change of each node
    node_len = np.linalg.norm(node_d, axis=1)
    return {"mode": k + 1, "std_mm": float(pca.std[k]), "variance_mm2": float(pca.variance[k]),
            "node_rms_mm_at_1sigma": float(np.sqrt((node_len**2).mean())),
            "node_max_mm_at_1sigma": float(node_len.max()),
            "explained_variance_ratio": float(pca.explained_variance_ratio[k]),
            "cumulative_ratio": float(pca.explained_variance_ratio[: k + 1].sum()),
            "scores": {sid: float(pca.scores[i, k] / pca.std[k]) if pca.std[k] > 0 else 0.0
                       for i, sid in enumerate(pool.ids)}}


def _write_mode_meshes(pool: _Pool, k: int, host_disp_k: np.ndarray, muscle_disp_k: Mapping[str, np.ndarray],
                       row: dict) -> None:
    """The host and muscles at the mean ± 2σ along mode k (k from 0); their paths and the hosts' smallest
    Jacobians go into ``row``."""
    P, out = pool.host.n_params, pool.out
    row["meshes"] = {}
    for c, tag in ((2.0, "plus"), (-2.0, "minus")):
        hp = pool.Xh.mean(axis=0) + c * host_disp_k
        hm = pool.host.with_params(torch.as_tensor(hp.reshape(P, 3)))
        path = out / "modes" / f"mode{k + 1}_{tag}.exf"
        write_ex(hm, path)
        pool.files.append(path)
        with torch.no_grad():
            row[f"min_jacobian_{tag}"] = float(hm.min_jacobians(n=4).min())
        row["meshes"][tag] = str(path.relative_to(out))
        for name, m in pool.muscles.items():
            mp = pool.Xm[name].mean(0) + c * muscle_disp_k[name]
            mpath = out / "modes" / f"mode{k + 1}_{tag}_muscles" / f"{name}.exf"
            write_ex(m.with_params(torch.as_tensor(mp.reshape(m.n_params, 3))), mpath)
            pool.files.append(mpath)


def _subject_records(pool: _Pool, run_dirs: Mapping[str, Path]) -> dict[str, dict]:
    """Per subject: its run directory, its host's volume and its run's metrics."""
    subjects = {}
    for sid in pool.ids:
        host = pool.models[sid][0]
        with torch.no_grad():
            vol = float(host.volume())
        subjects[sid] = {"run_dir": str(run_dirs[sid]), "volume_mm3": vol, **_run_metrics(Path(run_dirs[sid]))}
    return subjects


def _summary_doc(pool: _Pool, mean_host, subjects: dict, failed: dict, spread: np.ndarray,
                 muscle_spread: Mapping[str, np.ndarray], pca: PCAResult, space: str, node_rms: list) -> dict:
    """``population.json`` but for its ``files``."""
    with torch.no_grad():
        mean_volume = float(mean_host.volume())
        mean_min_j = float(mean_host.min_jacobians(n=4).min())
    return {
        "format": "facemorph-population",
        "version": 1,
        "n": pool.n,
        "subjects": subjects,
        "failed": failed,
        "mean": {"host": "mean/host.exf", "muscles": {n: f"mean/muscles/{n}.exf" for n in pool.muscles},
                 # volume is cubic in the parameters: the mean model's volume is not the subjects' mean volume
                 "volume_mm3": mean_volume,
                 "subjects_mean_volume_mm3": float(np.mean([subjects[s]["volume_mm3"] for s in pool.ids])),
                 "min_jacobian": mean_min_j},
        "mean_spread_mm": float(spread.mean()),
        "rms_spread_mm": float(np.sqrt((spread**2).mean())),
        "max_spread_mm": float(spread.max()),
        "max_spread_node": int(pool.host.node_ids[int(spread.argmax())]),
        "muscle_mean_spread_mm": {n: float(s.mean()) for n, s in muscle_spread.items()},
        "n_modes": pca.n_modes,
        "pca_space": space,
        "explained_variance_ratio": [float(x) for x in pca.explained_variance_ratio],
        "mode_std_mm": [float(x) for x in pca.std],
        "mode_node_rms_mm": node_rms,
    }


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

