"""YAML-configured, resumable fitting runs: ``facemorph fit CONFIG [key=value ...] [--resume]``.

:func:`run` takes a :class:`~facemorph.runconfig.RunConfig` (or a config file) through the whole pipeline,
model → scan (→ registration) → surface fit → host-mesh transfer → outputs, and records it in a run
directory (default ``runs/<name>-<YYYYmmdd-HHMMSS>``)::

    config.resolved.yaml   the config with every default and absolute paths (loads back to the same config)
    versions.json          python, torch, numpy, facemorph (and its git commit), scipy, pyvista, vtk, zinc, ...
    run.log                the log (INFO and up), appended to by a resumed run
    metrics.jsonl          one JSON line per ICP round (the fit's history record, plus run-level fields)
    checkpoint.pt          after every round (atomic): host parameters, round, history, convergence
    scan_points.npy        the data points in the model's frame (after registration); transform.json if any
    scan_registered.exf    the same as a Zinc data-point file (points in the fitted group, landmarks as named
                           markers), scan_registered.ply and .vtp (and scan_landmarks.vtp, named): to overlay
                           scan and fit in cmgui/Zinc or ParaView
    reference/             the reference host and muscles (EX)
    host.exf .vtu          the customized host (the .vtu with point data ``displacement``)
    host_<group>.vtp       its fitted surface, point data ``projection_error`` and ``displacement``
    muscles/<name>.*       the customized muscles (.exf .vtu .vtp; point data ``displacement``, ``error``)
    subject/               host.exf and muscles/<name>.exf in the scan's own frame and units (registered runs)
    figures/*.png          skin_error, muscles, muscle_<name>, convergence (facemorph.vis)
    metrics.json           the paper's Table 1 (per structure) and the fit's metrics; metrics.md, the table
    DONE                   written last; a run without it (and without metrics.json) is incomplete.
                           FAILED holds the reason of a failed fit (exit code 3)

Missing or malformed inputs (config keys, files, groups, muscles outside the host) are found before the run
directory is made.

**Rounds and resuming.** A run is one :func:`facemorph.fit.fit_surface` of ``fit.max_outer`` ICP rounds
whose ``on_round`` hook checkpoints every round (its parameters exactly, its record) before the round is
reported. A run that is killed and resumed (``--resume``, or :func:`run` with ``resume=True``) continues with
``fit_surface(initial=<checkpoint>)`` while the original model stays the reference of the volume and
smoothing terms: the same objective from the same numbers. What one call keeps between rounds (the
Gauss–Newton factor, reused while the mesh barely moves; the projections' seeds) the resumed call rebuilds,
so it ends where an uninterrupted run does to the inner solver's tolerance (``tests/test_run.py``), and a
run is deterministic on the same machine and thread count. ``--resume`` with a larger ``fit.max_outer``
continues a finished run as if it had been asked for more rounds from the start, and tighter ``fit.tol`` /
``fit.decrease_tol`` continue one that has converged only under the old ones (its last round's record
decides). Only those, ``name`` and ``output.*`` may change on resume (:data:`RESUMABLE_KEYS`); any other
difference is an error. The ICP stopping rule is
fit_surface's (:data:`facemorph.fit.STOP_REASONS`: the predicted remaining decrease, the data RMS change or
the noise level; ``stop_reason`` in ``metrics.jsonl`` and ``metrics.json`` says which).

**Several subjects.** :func:`run_many` prepares, records and finishes each run exactly as :func:`run` does,
but computes the rounds of the runs that share a template and a ``fit`` section together, as one batched
problem (:func:`facemorph.fit.fit_surfaces`: one projection and one objective evaluation for all, each
subject with its own line search); ``facemorph batch ... batched=B`` uses it.
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib
import json
import logging
import logging.handlers
import math
import os
import platform
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np
import torch
from torch import Tensor

from .config import ConfigError
from .errors import FacemorphError, MeshError
from .fit import FitError, FitOptions, fit_surfaces
from .io.atomic import json_safe
from .mesh import HermiteMesh
from .runconfig import (
    RESUMABLE_KEYS,
    RunConfig,
    check_inputs,
    config_to_dict,
    dump_config,
    load_config,
    with_overrides,
)

__all__ = ["run", "run_many", "prepare", "RunResult", "Inputs", "Truth", "shell_face_model", "package_versions", "table_markdown",
           "cli_fit", "CHECKPOINT_VERSION"]

log = logging.getLogger(__name__)

CHECKPOINT_VERSION = 1
_RUNS_ROOT = "runs"


# ------------------------------------------------------------------------------------------------ model
def shell_face_model(shape: Sequence[int] = (8, 6, 1)) -> tuple[HermiteMesh, dict[str, HermiteMesh]]:
    """The builtin model: :func:`~facemorph.builders.shell_mesh` (groups ``skin``, ``deep``) as the host and
    two tricubic Hermite muscles embedded in it, built over sub-boxes of the shell's grid coordinates:

    - ``zygomaticus``: an oblique strip from the mouth corner up to the cheekbone (4 × 1 × 1 elements);
    - ``orbicularis_oris``: a band across the mouth (3 × 1 × 1 elements).

    Both lie in the middle of the shell's thickness (grid ξ₃ 0.35–0.65), well inside the host.
    """
    from .builders import shell_map, shell_mesh, structured_mesh

    host = shell_mesh(tuple(shape))
    phi = shell_map()

    def box(origin, a, b, c):
        o = torch.tensor(origin, dtype=torch.float64)
        A = torch.tensor([a, b, c], dtype=torch.float64)  # rows: grid vectors of the muscle's s1, s2, s3
        return lambda s: phi(o.to(s) + s @ A.to(s))

    muscles = {
        "zygomaticus": structured_mesh(box((0.45, 0.30, 0.35), (-0.20, 0.30, 0.0), (-0.06, -0.04, 0.0), (0.0, 0.0, 0.30)),
                                       (4, 1, 1)),
        "orbicularis_oris": structured_mesh(box((0.38, 0.14, 0.35), (0.24, 0.0, 0.0), (0.0, 0.12, 0.0), (0.0, 0.0, 0.30)),
                                            (3, 1, 1)),
    }
    return host, muscles


@dataclass
class _Model:
    host: HermiteMesh
    muscles: dict[str, HermiteMesh]
    landmarks: dict[str, np.ndarray] | None  # model landmarks (mm) from a face model, if any
    source: str
    canonical: Callable | None = None  # renames scan landmarks to the face model's names (template)


def _face_model_landmarks(model) -> dict[str, np.ndarray] | None:
    """A FaceModel's landmarks as positions ``{name: (3,)}`` (mm) on its host, or None."""
    if hasattr(model, "landmark_positions"):
        return dict(model.landmark_positions()) or None
    lms = getattr(model, "landmarks", None)
    return {k: np.asarray(v, dtype=np.float64).reshape(3) for k, v in dict(lms).items()} if lms else None


def _template(what: str):
    # importlib (not `from . import template`) so that the import system is asked every time: a package
    # attribute left by an earlier import would otherwise hide a module that is unavailable.
    try:
        return importlib.import_module(f"{__package__}.template")
    except ImportError as exc:
        raise ConfigError(f"{what} needs facemorph.template (the face model built from fsaverage), which is not "
                          f"available in this installation ({exc})") from None


#: Builtin models built in this process, by (builtin, shape): a batch worker builds the fsaverage model once.
_BUILTIN_CACHE: dict[tuple, _Model] = {}


def _digest_or_none(path: str | None) -> str | None:
    """The sha256 of a file (a builtin model built from it is rebuilt when it changes), or None."""
    if not path:
        return None
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _load_model(cfg: RunConfig) -> _Model:
    m = cfg.model
    if m.builtin:
        key = (m.builtin, tuple(m.shape), _digest_or_none(m.landmarks))
        if key not in _BUILTIN_CACHE:
            _BUILTIN_CACHE[key] = _build_model(cfg)
        c = _BUILTIN_CACHE[key]
        return dataclasses.replace(c, host=c.host.with_params(c.host.params.detach().clone()),
                                   muscles={k: v.with_params(v.params.detach().clone()) for k, v in c.muscles.items()})
    return _build_model(cfg)


def _build_model(cfg: RunConfig) -> _Model:
    from .io import read_mesh

    m = cfg.model
    if m.builtin == "shell":
        host, muscles = shell_face_model(m.shape)
        return _Model(host, muscles, None, f"builtin shell {list(m.shape)}")
    if m.builtin == "fsaverage" or m.folder:
        what = "model.builtin: fsaverage" if m.builtin else "model.folder"
        tpl = _template(what)
        if m.builtin:
            from .io.landmarks import read_landmarks

            given = read_landmarks(m.landmarks) if m.landmarks else None
            fm = tpl.fsaverage_face_model(landmarks=given)
        else:
            fm = tpl.FaceModel.read(m.folder)
        return _Model(fm.host, dict(fm.muscles), _face_model_landmarks(fm), m.builtin or m.folder,
                      getattr(tpl, "canonical_landmarks", None))
    host = _read_checked(m.host, m.field, "model.host")
    muscles: dict[str, HermiteMesh] = {}
    for p in m.muscles:
        path = Path(p)
        files = sorted(path.glob("*.exf")) if path.is_dir() else [path]
        for f in files:
            if f.stem in muscles:
                raise ConfigError(f"{cfg.where('model.muscles')}: model.muscles: two muscles named {f.stem!r} ({f})")
            muscles[f.stem] = _read_checked(f, m.field, "model.muscles")
    return _Model(host, muscles, None, m.host)


def _read_checked(path, field: str, key: str) -> HermiteMesh:
    """A model mesh read from ``path``; an inverted one is refused here, naming the file (before any run
    directory is made), not by the fit later."""
    from .errors import InvertedElementError
    from .io import read_mesh

    mesh = read_mesh(path, field=field)
    try:
        mesh.check_inverted()
    except InvertedElementError as exc:
        raise InvertedElementError(f"{key} {path}: {exc} (a model mesh must not be inverted)", exc.elements) from None
    return mesh


# ------------------------------------------------------------------------------------------------ scan
@dataclass
class Truth:
    """A known deformation (synthetic scans): ``phi`` maps reference positions (mm) to true positions.

    ``material`` holds host material points ``(elements (M,), xi (M, 3))`` for the material-point RMS.
    """

    phi: Callable[[Tensor], Tensor]
    material: tuple[Tensor, Tensor]
    name: str

    def positions(self, reference: HermiteMesh, elements: Tensor, xi: Tensor) -> Tensor:
        """True deformed positions ``(N, 3)`` of material points of ``reference``."""
        with torch.no_grad():
            return self.phi(reference.evaluate(elements, xi).detach())

    def rms(self, reference: HermiteMesh, mesh: HermiteMesh, elements: Tensor, xi: Tensor, target=None) -> float:
        """RMS distance (mm) between ``mesh`` and the truth at material points of ``reference``."""
        target = self.positions(reference, elements, xi) if target is None else target
        with torch.no_grad():
            x = mesh.evaluate(elements.to(mesh.device), xi.to(mesh.device, mesh.dtype))
            return float((x - target.to(x)).pow(2).sum(-1).mean().sqrt())


@dataclass
class Inputs:
    """What a run fits, read and checked before any run directory is made (:func:`prepare`)."""

    host: HermiteMesh
    muscles: dict[str, HermiteMesh]
    points: Tensor  # (N, 3) float64 mm, in the model's frame
    normals: Tensor | None
    attachments: tuple[Tensor, Tensor, Tensor] | None
    landmarks: Any | None  # facemorph.fit.Landmarks: the model's landmarks pulled to the scan's, or None
    truth: Truth | None
    transform: Any | None  # facemorph.registration.Transform (scan -> model) or None
    muscle_data: dict[str, np.ndarray]  # {muscle: (K, 3)} segmented muscle data in the model's frame
    embedded: Any | None  # facemorph.hostmesh.EmbeddedSet of the muscles in the reference host
    device: torch.device
    dtype: torch.dtype
    scan_source: str
    model_source: str
    scan_scale: float = 1.0  # the scan file's units in mm (Scan.scale): the subject frame's outputs use them

    @property
    def digest(self) -> str:
        """SHA-256 of the data points (float64 bytes): a resumed run must fit the same data."""
        return hashlib.sha256(self.points.detach().cpu().double().contiguous().numpy().tobytes()).hexdigest()


def _centre(mesh: HermiteMesh) -> Tensor:
    pos = mesh.params.detach()[torch.as_tensor(mesh.param_label == 0)]
    return 0.5 * (pos.min(0).values + pos.max(0).values)


def _synthetic(cfg: RunConfig, host: HermiteMesh):
    from .synthetic import make_case

    s = cfg.scan.synthetic
    group = cfg.fit.group
    for g in (group, "deep"):
        if g not in host.groups:
            raise ConfigError(f"{cfg.where('scan.synthetic')}: scan.synthetic needs the host's face groups "
                              f"{group!r} (fit.group) and 'deep'; the host has {sorted(host.groups)}")
    seed = cfg.seed if s.seed is None else s.seed
    case = make_case(s.case, mesh=host, n_points=s.points, noise=s.noise, n_attachments=max(s.attachments, 1),
                     n_material=max(s.material_points, 1), seed=seed, skin=group, deep="deep")
    phi = case.phi
    points = case.points
    ae, axi, at = case.attachments
    if tuple(s.scale) != (1.0, 1.0, 1.0):  # another subject: scale about the host's centre after the deformation
        S = torch.tensor(s.scale, dtype=points.dtype)
        c = _centre(host).to(points.dtype)

        def scaled(x: Tensor, _phi=phi) -> Tensor:
            return c.to(x) + (_phi(x) - c.to(x)) * S.to(x)

        phi = scaled
        points = c + (points - c) * S
        at = c + (at - c) * S
    attachments = (ae, axi, at) if s.attachments > 0 else None
    truth = Truth(phi, case.material, s.case)
    desc = f"synthetic {s.case} ({s.points} points, noise {s.noise} mm, seed {seed}" + (
        f", scale {list(s.scale)})" if tuple(s.scale) != (1.0, 1.0, 1.0) else ")")
    return points, None, attachments, truth, desc


def _model_landmarks(cfg: RunConfig, model: _Model) -> dict[str, np.ndarray]:
    from .io.landmarks import read_model_landmarks

    src = cfg.registration.model_landmarks
    if src == "model" or (src == "auto" and model.landmarks):
        if not model.landmarks:
            raise ConfigError(f"{cfg.where('registration.model_landmarks')}: registration.model_landmarks: model: "
                              "this model has no landmarks")
        return model.landmarks
    if src in ("auto", "markers"):
        if not model.host.markers:
            raise ConfigError(
                f"{cfg.where('registration')}: registration needs model landmarks: the host has no EX markers; set "
                "registration.model_landmarks to a landmark file, or registration.enabled=false"
            )
        return read_model_landmarks("markers", mesh=model.host)
    return read_model_landmarks(src, mesh=model.host)


def _real_scan(cfg: RunConfig, model: _Model):
    from .io.landmarks import read_landmarks, read_name_map
    from .io.scans import read_scan

    s, r = cfg.scan, cfg.registration
    if s.dataset:
        from . import data

        loaders = {"james": data.james, "mean_face": lambda: data.mean_face(units=s.units),
                   "afm_template": data.afm_template, "mediapipe_face": data.mediapipe_face}
        scan, lms = loaders[s.dataset]()
        desc = f"dataset {s.dataset}"
    else:
        scan, lms = read_scan(s.path, units=s.units), None
        desc = f"scan {s.path}"
    if s.landmarks:
        lms = read_landmarks(s.landmarks, scale=scan.scale)
    if lms and model.canonical is not None and not r.map:  # iBUG-68 / alias names -> the face model's names
        lms = model.canonical(lms)
    transform = None
    if r.transform:
        from .registration import Transform

        transform = Transform.from_json(r.transform)
    elif r.enabled and lms:
        from .registration import register

        opts = r.options
        if opts.surface_group is None and cfg.fit.group in model.host.groups:
            opts = dataclasses.replace(opts, surface_group=cfg.fit.group)
        transform = register(scan, lms, _model_landmarks(cfg, model), model=model.host,
                             mapping=read_name_map(r.map) if r.map else None, options=opts)
        log.info("registered the scan: %r", transform)
    elif r.enabled:
        log.info("no scan landmarks and no transform: the scan is taken to be in the model's frame")
    landmarks = _landmarks(cfg, model, lms, transform) if (r.attach and lms) else None
    if transform is not None:
        scan = transform.apply_scan(scan)
    pts, nrm = scan.points, (scan.normals if s.normals else None)
    if s.max_points is not None and len(pts) > s.max_points:
        keep = np.sort(np.random.default_rng(cfg.seed).choice(len(pts), s.max_points, replace=False))
        pts, nrm = pts[keep], (None if nrm is None else nrm[keep])
    points = torch.as_tensor(np.ascontiguousarray(pts), dtype=torch.float64)
    normals = None if nrm is None else torch.as_tensor(np.ascontiguousarray(nrm), dtype=torch.float64)
    return points, normals, landmarks, None, desc, transform, float(getattr(scan, "scale", 1.0) or 1.0)


def _landmarks(cfg: RunConfig, model: _Model, scan_lms: dict, transform):
    """The landmark term of a run (``registration.attach``, on by default): every landmark the model and
    the scan share, less those the registration rejected, becomes the skin material point closest to the
    model's landmark, pulled to the scan's landmark in the model frame (:class:`facemorph.fit.Landmarks`)."""
    from .fit import Landmarks
    from .io.landmarks import read_name_map
    from .projection import project_to_faces

    mapping = read_name_map(cfg.registration.map) if cfg.registration.map else {}
    scan_by_model = {mapping.get(k, k): np.asarray(v, dtype=np.float64) for k, v in scan_lms.items()}
    if cfg.registration.model_landmarks == "auto" and not model.landmarks and not model.host.markers:
        log.info("the scan has landmarks but the model has none: the fit uses none")
        return None
    model_lms = _model_landmarks(cfg, model)
    rejected = set(getattr(transform, "rejected", ()) or ())
    shared = [n for n in model_lms if n in scan_by_model and np.isfinite(scan_by_model[n]).all()]
    names = [n for n in shared if n not in rejected]
    if not shared:
        raise ConfigError(f"{cfg.where('registration.attach')}: registration.attach: the scan and the model share no "
                          f"landmark name (model: {sorted(model_lms)[:8]}..., scan: {sorted(scan_by_model)[:8]}...)")
    if not names:
        log.warning("every shared landmark was rejected by the registration: the fit uses none")
        return None
    at = np.stack([scan_by_model[n] for n in names])
    if transform is not None:
        at = np.asarray(transform.apply(at), dtype=np.float64)
    mp = torch.as_tensor(np.stack([model_lms[n] for n in names]), dtype=torch.float64)
    proj = project_to_faces(model.host, mp, group=cfg.fit.group)
    log.info("landmarks in the fit (%d): %s%s", len(names), ", ".join(names),
             f"; rejected by the registration: {', '.join(sorted(rejected & set(shared)))}" if rejected & set(shared) else "")
    return Landmarks(proj.elements, proj.xi, torch.as_tensor(at, dtype=torch.float64), tuple(names))


def _device(cfg: RunConfig) -> torch.device:
    if cfg.device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    dev = torch.device(cfg.device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"{cfg.where('device')}: device {cfg.device!r}: CUDA is not available here (use cpu or auto)")
    return dev


def prepare(cfg: RunConfig) -> Inputs:
    """Read and check everything a run needs (no files are written).

    Raises:
        ConfigError: missing input files (all listed), an unusable model or scan option.
        FileFormatError, MeshError, OutsideHostError: malformed files, a missing group, muscles outside the host.
    """
    from .hostmesh import embed_many
    from .io.points import read_points

    check_inputs(cfg)
    device = _device(cfg)
    dtype = torch.float64 if cfg.dtype == "float64" else torch.float32
    torch.manual_seed(cfg.seed)
    model = _load_model(cfg)
    host = model.host
    if len(host.batch_shape):
        raise MeshError("the host must be one mesh, not a batch")
    if cfg.fit.group not in host.groups:
        raise ConfigError(f"{cfg.where('fit.group')}: fit.group: the host has no group {cfg.fit.group!r}; groups are "
                          f"{sorted(host.groups)}")
    host.faces_of(cfg.fit.group)  # a group without faces fails here
    for name in cfg.fit.fixed:
        if name not in host.groups:
            raise ConfigError(f"{cfg.where('fit.fixed')}: fit.fixed: the host has no group {name!r}; groups are "
                              f"{sorted(host.groups)}")
    transform = None
    landmarks = None
    scan_scale = 1.0
    if cfg.scan.synthetic is not None:
        points, normals, attachments, truth, desc = _synthetic(cfg, host)
    else:
        points, normals, landmarks, truth, desc, transform, scan_scale = _real_scan(cfg, model)
        attachments = None
    unknown = sorted(set(cfg.scan.muscle_data) - set(model.muscles))
    if unknown:
        raise ConfigError(f"{cfg.where('scan.muscle_data')}: scan.muscle_data names muscles the model lacks: "
                          f"{', '.join(unknown)}; muscles are {', '.join(model.muscles) or 'none'}")
    muscle_data = {}
    for k, p in cfg.scan.muscle_data.items():
        pts, _ = read_points(p)
        muscle_data[k] = transform.apply_points(pts) if transform is not None else pts
    embedded = embed_many(host, model.muscles, outside=cfg.transfer.outside) if model.muscles else None
    return Inputs(host, model.muscles, points, normals, attachments, landmarks, truth, transform, muscle_data, embedded,
                  device, dtype, desc, model.source, scan_scale)


# ------------------------------------------------------------------------------------------------ results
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

    from . import __version__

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
    root = Path(__file__).resolve().parent.parent
    if (root / ".git").exists():
        import subprocess

        try:
            head = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10)
            dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                                   capture_output=True, text=True, timeout=10)
            if head.returncode == 0:
                out["facemorph_git"] = {"commit": head.stdout.strip(), "dirty": bool(dirty.stdout.strip())}
        except (OSError, subprocess.SubprocessError):
            pass
    return out


def _json(obj) -> str:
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


# ------------------------------------------------------------------------------------------------ run dir
def _timestamped(name: str) -> Path:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    base = Path(_RUNS_ROOT) / f"{name}-{stamp}"
    p, k = base, 2
    while p.exists():
        p, k = Path(f"{base}-{k}"), k + 1
    return p


def _latest_run(name: str) -> Path | None:
    root = Path(_RUNS_ROOT)
    if not root.is_dir():
        return None
    cands = [p for p in root.glob(f"{name}-*") if (p / "config.resolved.yaml").exists()]
    return max(cands, key=lambda p: (p.stat().st_mtime, p.name)) if cands else None


def _choose_run_dir(cfg: RunConfig, run_dir, resume: bool) -> Path:
    """The run directory, checked (nothing is written): one to resume must hold a run; a fresh run's must be
    missing, empty, or (``output.overwrite``) facemorph's own (:mod:`facemorph.rundir`)."""
    from .rundir import check_dir, check_resumable

    if run_dir is not None:
        d = Path(run_dir)
    elif cfg.output.dir:
        d = Path(cfg.output.dir)
    elif resume:
        d = _latest_run(cfg.name)
        if d is None:
            raise ConfigError(f"--resume: no earlier run of {cfg.name!r} under {_RUNS_ROOT}/; give --run-dir")
    else:
        return _timestamped(cfg.name)
    if resume:
        check_resumable(d)
    else:
        check_dir(d, replace=cfg.output.overwrite, what="run directory")
    return d


def _fingerprint(cfg: RunConfig) -> dict:
    """The config's keys that decide the fit (all but :data:`RESUMABLE_KEYS`), flattened."""

    def flat(d, prefix=""):
        out = {}
        for k, v in d.items():
            key = f"{prefix}{k}"
            if isinstance(v, dict) and v and k != "muscle_data":
                out.update(flat(v, key + "."))
            else:
                out[key] = v
        return out

    return {k: v for k, v in flat(config_to_dict(cfg)).items()
            if not any(k == r or (r.endswith(".") and k.startswith(r)) for r in RESUMABLE_KEYS)}


class _Forward(logging.Handler):
    """Pass records on to the root logger's handlers, from the level that applied before the run."""

    def emit(self, record: logging.LogRecord) -> None:  # pragma: no cover - trivial
        logging.getLogger().handle(record)


class _RunLog:
    """The run's log file: facemorph's INFO records go to ``run.log`` (buffered until the directory exists);
    other handlers keep seeing what they saw before (records from the level in force before the run)."""

    def __init__(self) -> None:
        self.logger = logging.getLogger("facemorph")
        self.saved = (self.logger.level, self.logger.propagate)
        eff = self.logger.getEffectiveLevel()
        self.forward = _Forward(eff)
        self.memory = logging.handlers.MemoryHandler(100000, flushLevel=logging.CRITICAL + 1)
        self.memory.setLevel(logging.INFO)
        self.file: logging.Handler | None = None
        self.logger.setLevel(min(eff, logging.INFO))
        self.logger.propagate = False
        self.logger.addHandler(self.forward)
        self.logger.addHandler(self.memory)

    def open(self, path: Path) -> None:
        self.file = logging.FileHandler(path, mode="a", encoding="utf-8")
        self.file.setLevel(logging.INFO)
        self.file.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
        self.memory.setTarget(self.file)
        self.memory.flush()
        self.logger.removeHandler(self.memory)
        self.memory.close()
        self.logger.addHandler(self.file)

    def close(self) -> None:
        for h in (self.forward, self.memory, self.file):
            if h is not None:
                self.logger.removeHandler(h)
                h.close()
        self.logger.setLevel(self.saved[0])
        self.logger.propagate = self.saved[1]


# ------------------------------------------------------------------------------------------------ the run
def _checkpoint(path: Path, obj: dict) -> None:
    from .io.atomic import atomic_write

    atomic_write(path, lambda tmp: torch.save(obj, tmp))


def _load_checkpoint(path: Path) -> dict:
    try:
        ck = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unreadable checkpoint is bad input
        raise ConfigError(f"{path}: not a readable facemorph checkpoint ({type(exc).__name__}: {exc})") from None
    if not isinstance(ck, dict) or ck.get("version") != CHECKPOINT_VERSION:
        raise ConfigError(f"{path}: not a facemorph checkpoint of version {CHECKPOINT_VERSION}")
    return ck


def _append_jsonl(path: Path, rec: dict) -> None:
    from .io.atomic import append_line

    append_line(path, json.dumps(json_safe(rec), allow_nan=False), sync=True)


@dataclass
class _Run:
    """One subject's run between :func:`_begin` and :func:`_finish`."""

    cfg: RunConfig
    inp: Inputs
    d: Path
    fingerprint: str
    params: Tensor
    history: list[dict]
    converged: bool
    resumed_from: int | None
    t0: float
    lock: Any = None  # the run directory's facemorph.rundir.DirLock, held until the run ends

    @property
    def pending(self) -> bool:
        return not self.converged and len(self.history) < self.cfg.fit.max_outer


def _rounds(runs: Sequence[_Run], callback: Callable[[int, dict], None] | None) -> dict[int, FitError]:
    """ICP rounds of every run from ``len(history)`` to ``fit.max_outer``, each checkpointed before it is
    reported. The runs share one template and one ``fit`` section and are fitted as one batched problem
    (:func:`facemorph.fit.fit_surfaces`); a run that converges drops out, one that fails is returned."""
    errors: dict[int, FitError] = {}
    if not runs:
        return errors
    opts: FitOptions = runs[0].cfg.fit
    ref = runs[0].inp.host
    V0 = float(ref.volume())
    truths = []
    for r in runs:
        fn = None
        if r.inp.truth is not None:
            me, mxi = r.inp.truth.material
            target = r.inp.truth.positions(ref, me, mxi)
            fn = (lambda t, me, mxi, target: (lambda m: t.rms(ref, m, me, mxi, target)))(r.inp.truth, me, mxi, target)
        truths.append(fn)
    act = [i for i, r in enumerate(runs) if r.pending]
    if not act:
        return errors

    def on_round(b: int, rec: dict, u: Tensor) -> bool:
        """Record, checkpoint and report run ``act[b]``'s round; True once it has run all its rounds."""
        i = act[b]
        r = runs[i]
        k = len(r.history) + 1
        r.params = u.detach().to("cpu", torch.float64).clone()
        rec = dict(rec)
        r.converged = bool(rec["converged"])  # the fit's own stopping rule (fit.STOP_REASONS)
        V = float(ref.with_params(r.params).volume())
        rec.update({
            "round": k,
            "iteration": k,
            "rms_initial": rec.pop("rms_round_start"),
            "material_rms_initial": rec.get("material_rms_initial"),
            "volume_change_percent_round": rec.get("volume_change_percent"),
            "volume_change_percent": 100 * (V - V0) / V0,
            "converged": r.converged,
            "stop_reason": rec["stop_reason"] if r.converged else None,
            "length_scale_mm": rec.get("length_scale_mm"),
        })
        if len(act) > 1:
            rec["batch_size"] = len(act)
        r.history = r.history + [rec]
        _checkpoint(r.d / "checkpoint.pt", {
            "version": CHECKPOINT_VERSION, "round": k, "params": r.params, "history": r.history,
            "converged": r.converged, "fingerprint": r.fingerprint, "points_sha256": r.inp.digest,
        })
        _append_jsonl(r.d / "metrics.jsonl", rec)
        msg = (f"round {k}/{opts.max_outer}: data RMS {rec['rms']:.4g} mm (max {rec['max']:.4g}), volume "
               f"{rec['volume_change_percent']:+.5f} %" + (", converged" if r.converged else ""))
        if len(runs) == 1:
            log.info("%s", msg)
        else:  # several runs share this process's log: each round line goes to its own run.log
            _log_line(r.d, msg)
        if callback is not None:
            callback(i, rec)
        return not r.pending

    # The runs' remaining rounds in one call from their checkpointed parameters (the original model stays
    # the reference of the volume and smoothing terms); each round is checkpointed in on_round, which stops a
    # run at its own budget. A resumed run rebuilds what one call keeps between rounds (the preconditioner,
    # the projections' seeds), so it ends where an uninterrupted one does to the inner solver's tolerance.
    budget = max(opts.max_outer - len(runs[i].history) for i in act)
    out = fit_surfaces(
        ref, [runs[i].inp.points for i in act], dataclasses.replace(opts, max_outer=budget),
        normals=[runs[i].inp.normals for i in act], attachments=[runs[i].inp.attachments for i in act],
        landmarks=[runs[i].inp.landmarks for i in act], truth=[truths[i] for i in act], on_round=on_round,
        initial=[runs[i].params for i in act], device=runs[act[0]].inp.device, dtype=runs[act[0]].inp.dtype,
        threads=runs[0].cfg.threads,
    )
    for b, (i, res) in enumerate(zip(act, out)):
        if isinstance(res, FitError):
            res.history = list(runs[i].history)
            errors[i] = res
    return errors


def _log_line(d: Path, msg: str, level: str = "INFO") -> None:
    from .io.atomic import append_line

    append_line(d / "run.log", f"{time.strftime('%Y-%m-%d %H:%M:%S')} {level} facemorph.run: {msg}")


def _muscle_rows(cfg: RunConfig, inp: Inputs, moved: dict[str, HermiteMesh]) -> dict[str, dict]:
    from .projection import project_to_faces
    from .synthetic import sample_surface

    rows = {}
    s = cfg.scan.synthetic
    for i, (name, ref) in enumerate(inp.muscles.items()):
        new = moved[name]
        V0, V = float(ref.volume()), float(new.volume())
        disp = _displacement(ref, new, magnitude=True)(*_nodes_xi(ref))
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
            row["points"] = int(len(data))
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


def _metrics(cfg: RunConfig, inp: Inputs, fitted: HermiteMesh, moved: dict, history: list[dict], converged: bool,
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
        "points": int(len(inp.points)),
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
    from .fit import landmark_report

    out: dict[str, Any] = {"used": [], "rejected": list(getattr(inp.transform, "rejected", ()) or ())}
    if inp.landmarks is not None:
        out.update(landmark_report(inp.landmarks, inp.host, fitted))
        out["used"] = list(inp.landmarks.names)
    return out


def _displacement(ref: HermiteMesh, new: HermiteMesh, magnitude: bool = False) -> Callable[[Tensor, Tensor], Tensor]:
    """``(elements, xi) -> new − ref`` at material points (``(N, 3)``, or ``(N,)`` lengths)."""

    def f(el: Tensor, xi: Tensor) -> Tensor:
        with torch.no_grad():
            d = new.evaluate(el, xi) - ref.evaluate(el, xi)
        return d.norm(dim=-1) if magnitude else d

    return f


def _truth_error(truth: Truth, ref: HermiteMesh, new: HermiteMesh) -> Callable[[Tensor, Tensor], Tensor]:
    """``(elements, xi) -> ‖new − truth‖`` at material points of ``ref`` (mm)."""

    def f(el: Tensor, xi: Tensor) -> Tensor:
        with torch.no_grad():
            return (new.evaluate(el, xi) - truth.positions(ref, el, xi)).norm(dim=-1)

    return f


def _write_outputs(cfg: RunConfig, inp: Inputs, fitted: HermiteMesh, moved: dict, run_dir: Path) -> list[Path]:
    from .io.exformat import write_ex
    from .io.meshes import export
    from .vis import save_surface, skin_error_values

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
        data = {"displacement": _displacement(ref, new)}
        if inp.truth is not None:
            data["error"] = _truth_error(inp.truth, ref, new)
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


def _figures(cfg: RunConfig, inp: Inputs, fitted: HermiteMesh, moved: dict, history: list[dict], run_dir: Path) -> list[Path]:
    from . import vis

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
            values = {n: _truth_error(inp.truth, inp.muscles[n], moved[n]) for n in inp.muscles}
        else:
            label = "displacement (mm)"
            values = {n: _displacement(inp.muscles[n], moved[n], magnitude=True) for n in inp.muscles}
        files.append(vis.muscle_figure(fitted, inp.muscles, moved, values, figdir / "muscles.png", label=label,
                                       group=cfg.fit.group, **kw))
        for n in inp.muscles:
            files.append(vis.muscle_figure(fitted, inp.muscles, moved, values, figdir / f"muscle_{n}.png", label=label,
                                           group=cfg.fit.group, focus=n, **kw))
    files.append(vis.convergence_figure(history, figdir / "convergence.png"))
    return files


def run(
    config: RunConfig | str | os.PathLike,
    overrides: Sequence[str] | Mapping[str, Any] = (),
    *,
    run_dir: str | os.PathLike | None = None,
    resume: bool = False,
    callback: Callable[[dict], None] | None = None,
) -> RunResult:
    """Run a configured fit end to end and record it in a run directory (see the module notes).

    Args:
        config: a :class:`RunConfig` or a YAML config file.
        overrides: ``key=value`` strings (or a mapping) with dotted keys, applied on top.
        run_dir: the run directory (default ``output.dir``, else ``runs/<name>-<YYYYmmdd-HHMMSS>``; with
            ``resume``, the latest ``runs/<name>-*``).
        resume: continue the run in ``run_dir`` from its last checkpoint.
        callback: called with each round's record after its checkpoint is written (a progress bar; a test
            may raise from it to simulate a kill).

    Returns:
        :class:`RunResult`.

    Raises:
        ConfigError, FileFormatError, MeshError, FileNotFoundError: bad config or input (before the run
            directory is made), or a checkpoint that does not match the config on resume.
        FitError: the fit diverged or inverted an element (the run directory then holds ``FAILED``).
    """
    t0 = time.perf_counter()
    cfg = load_config(config, overrides) if not isinstance(config, RunConfig) else with_overrides(config, overrides)
    runlog = _RunLog()
    r: _Run | None = None
    try:
        r = _begin(cfg, run_dir, resume, runlog, t0)
        errors = _rounds([r], None if callback is None else (lambda i, rec: callback(rec)))
        if errors:
            _failed(r, errors[0])
            raise errors[0]
        return _finish(r)
    except KeyboardInterrupt:
        if r is not None:
            log.warning("interrupted after round %d; continue with --resume", _checkpoint_round(r.d))
        raise
    finally:
        runlog.close()
        if r is not None:
            r.lock.release()


def _begin(cfg: RunConfig, run_dir, resume: bool, runlog: "_RunLog", t0: float) -> _Run:
    """Everything before the rounds: inputs checked, the run directory chosen and started (or resumed)."""
    from .rundir import RUN_LOCK, DirLock

    inp = prepare(cfg)
    d = _choose_run_dir(cfg, run_dir, resume)
    d.mkdir(parents=True, exist_ok=True)
    lock = DirLock(d / RUN_LOCK, "run")  # a second run of this directory stops here (exit code 2)
    try:
        return _start(cfg, inp, d, lock, resume, runlog, t0)
    except BaseException:
        lock.release()
        raise


def _start(cfg: RunConfig, inp: Inputs, d: Path, lock, resume: bool, runlog: "_RunLog", t0: float) -> _Run:
    from .rundir import mark, prepare_dir

    fingerprint = json.dumps(json_safe(_fingerprint(cfg)), sort_keys=True)
    params, history, converged, resumed_from = inp.host.params.detach().to("cpu", torch.float64).clone(), [], False, None
    if resume and (d / "checkpoint.pt").exists():
        ck = _load_checkpoint(d / "checkpoint.pt")
        old, now = json.loads(ck["fingerprint"]), json.loads(fingerprint)
        diff = sorted(k for k in set(old) | set(now) if old.get(k) != now.get(k))
        if diff:
            shown = "; ".join(f"{k}: {old.get(k)!r} in the run, {now.get(k)!r} now" for k in diff[:6])
            raise ConfigError(f"--resume {d}: the config differs from the checkpointed run ({shown}); only "
                              "fit.max_outer, fit.tol, fit.decrease_tol, name and output.* may change")
        if ck["points_sha256"] != inp.digest:
            raise ConfigError(f"--resume {d}: the data points differ from the checkpointed run's (scan file changed?)")
        if ck["round"] > cfg.fit.max_outer:
            raise ConfigError(f"--resume {d}: the checkpoint is at round {ck['round']}, beyond fit.max_outer="
                              f"{cfg.fit.max_outer}")
        params = ck["params"].to(torch.float64)
        if params.shape != inp.host.params.shape:
            raise ConfigError(f"--resume {d}: checkpoint parameters {tuple(params.shape)} do not fit the host "
                              f"{tuple(inp.host.params.shape)}")
        history, converged, resumed_from = list(ck["history"]), bool(ck["converged"]), int(ck["round"])
        if history:  # the stopping tolerances may have changed: converged as the last round says under them
            converged = _converged_under(history[-1], cfg.fit, converged)
    if resume:
        mark(d)  # a run from before markers becomes marked
        kept = []
    else:  # only facemorph's outputs of an earlier run go (output.overwrite); anything else stays
        kept = prepare_dir(d, replace=cfg.output.overwrite, what="run directory")
    for stale in ("DONE", "FAILED", "metrics.json", "metrics.md"):
        (d / stale).unlink(missing_ok=True)
    runlog.open(d / "run.log")
    from .io.atomic import atomic_write_text

    log.info("%s run %s in %s (config %s)", "resuming" if resume else "starting", cfg.name, d, cfg.source)
    if kept:
        log.info("kept %d file(s) facemorph did not write: %s", len(kept), ", ".join(kept[:10]))
    if resumed_from is not None:
        log.info("resuming after round %d%s", resumed_from, " (converged)" if converged else "")
    atomic_write_text(d / "config.resolved.yaml", dump_config(cfg))
    atomic_write_text(d / "versions.json", _json(package_versions()))
    atomic_write_text(d / "metrics.jsonl", "".join(json.dumps(json_safe(h), allow_nan=False) + "\n" for h in history))
    from .io.points import write_points

    write_points(inp.points.numpy(), d / "scan_points.npy")  # atomic: a full disk leaves no partial file
    _write_registered_scan(cfg, inp, d)
    if inp.transform is not None:
        inp.transform.to_json(d / "transform.json")
    log.info("model %s: %r; %d muscles %s", inp.model_source, inp.host, len(inp.muscles), list(inp.muscles))
    log.info("data: %s, %d points", inp.scan_source, len(inp.points))
    return _Run(cfg, inp, d, fingerprint, params, history, converged, resumed_from, t0, lock)


def _converged_under(rec: Mapping, opts: FitOptions, stored: bool) -> bool:
    """Whether a round's record meets the stopping rule of ``opts`` (fit.STOP_REASONS: the predicted
    remaining decrease, the noise level, the RMS change); ``stored`` where the record lacks the values."""
    if rec.get("predicted_decrease") is None or rec.get("rms_change") is None:
        return stored
    if stored and rec.get("stop_reason") not in (None, "decrease", "rms_change", "noise"):
        return stored
    return bool(rec["predicted_decrease"] <= opts.decrease_tol
                or (opts.noise is not None and rec["rms"] <= opts.noise)
                or rec["rms_change"] <= opts.tol)


def _write_registered_scan(cfg: RunConfig, inp: Inputs, d: Path) -> None:
    """The scan as the fit sees it (the model's frame, mm), to overlay on the fit: ``scan_registered.exf`` (a
    Zinc data-point file: the points in a group named as the fitted face group, the landmarks as named
    markers; cmgui/Zinc and scaffoldfitter read it), ``scan_registered.ply`` (MeshLab, ParaView) and
    ``scan_registered.vtp`` (ParaView: the points as vertices, and the landmarks as a second file
    ``scan_landmarks.vtp`` with their names in a ``name`` array)."""
    from .io.atomic import atomic_write
    from .io.exformat import write_datapoints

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


def _subject_frame(cfg: RunConfig, inp: Inputs, fitted: HermiteMesh, moved: dict, d: Path) -> list[Path]:
    """The customized host and muscles in the scan's own frame and units (the inverse of the registration,
    then mm → the scan file's units): ``subject/host.exf``, ``subject/muscles/<name>.exf``, so that a
    subject's model lies where the subject's scan is."""
    if inp.transform is None and inp.scan_scale == 1.0:
        return []
    from .io.exformat import write_ex
    from .registration import Transform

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


def _failed(r: _Run, exc: FitError) -> None:
    from .io.atomic import atomic_write_text

    atomic_write_text(r.d / "FAILED", f"{exc}\n")
    log.error("fit failed: %s", exc, extra={"facemorph_raised": True})  # for run.log; the CLI prints it once


def _finish(r: _Run) -> RunResult:
    """Everything after the rounds: transfer, outputs, figures, metrics and DONE (written last)."""
    from .io.atomic import atomic_write_text

    cfg, inp, d, params, history, converged = r.cfg, r.inp, r.d, r.params, r.history, r.converged
    fitted = inp.host.with_params(params)
    if inp.embedded is None:
        moved = {}
    elif cfg.transfer.method == "first_order":
        moved = inp.embedded.transfer_first_order(fitted)
    else:
        moved = inp.embedded.transfer(fitted)
    moved = {k: v.with_params(v.params.detach()) for k, v in moved.items()}
    files = _write_outputs(cfg, inp, fitted, moved, d)
    files += _subject_frame(cfg, inp, fitted, moved, d)
    if cfg.output.figures:
        files += _figures(cfg, inp, fitted, moved, history, d)
    metrics = _metrics(cfg, inp, fitted, moved, history, converged, r.resumed_from, time.perf_counter() - r.t0)
    atomic_write_text(d / "metrics.md", table_markdown(metrics) + ("\n" + landmark_markdown(metrics)
                                                                     if metrics.get("landmarks") else ""))
    atomic_write_text(d / "metrics.json", _json(metrics))
    atomic_write_text(d / "DONE", time.strftime("%Y-%m-%dT%H:%M:%S%z") + "\n")
    log.info("done: %d rounds%s, data RMS %.4g -> %.4g mm, volume %+.5f %%, %.1f s", len(history),
             " (converged)" if converged else "", metrics["fit"]["rms_initial"], metrics["fit"]["rms_final"],
             metrics["fit"]["volume_change_percent"], metrics["time_s"])
    files += [d / n for n in ("config.resolved.yaml", "versions.json", "run.log", "metrics.jsonl", "checkpoint.pt",
                              "metrics.json", "metrics.md", "DONE")]
    return RunResult(d, cfg, inp.host, fitted, inp.muscles, moved, metrics, history, converged, r.resumed_from, files)


def _batch_key(r: _Run) -> tuple:
    """Runs that can share one batched fit: the same template, fit settings, device and precision."""
    h = r.inp.host
    digest = hashlib.sha256(h.params.detach().cpu().double().contiguous().numpy().tobytes()
                            + h.dof_index.cpu().numpy().tobytes()).hexdigest()
    return (digest, json.dumps(json_safe(dataclasses.asdict(r.cfg.fit)), sort_keys=True), str(r.inp.device),
            str(r.inp.dtype))


def run_many(
    configs: Sequence[RunConfig | str | os.PathLike],
    run_dirs: Sequence[str | os.PathLike],
    *,
    resume: bool | Sequence[bool] = False,
    callback: Callable[[int, dict], None] | None = None,
) -> list[RunResult | BaseException]:
    """Several runs of one template, fitted as one batched problem (:func:`facemorph.fit.fit_surfaces`).

    Each run is prepared, recorded and finished exactly as :func:`run` does it (its own run directory,
    checkpoints after every round, metrics, DONE), but the ICP rounds of runs that share the template and
    the ``fit`` section are computed together. A run whose inputs are bad, or whose fit fails, gets its
    exception in its place (a failed fit also writes FAILED) and the others go on.

    Args:
        configs: one config per run (typically one template config with per-subject overrides).
        run_dirs: the run directory of each.
        resume: continue each run from its checkpoint (one flag for all, or one per run).
        callback: ``callback(i, record)`` after run ``i``'s round is checkpointed.

    Returns:
        one :class:`RunResult` or exception per run, in order.
    """
    n = len(configs)
    if len(run_dirs) != n:
        raise ValueError(f"{len(run_dirs)} run directories for {n} configs")
    flags = [resume] * n if isinstance(resume, bool) else list(resume)
    results: list[RunResult | BaseException | None] = [None] * n
    runs: dict[int, _Run] = {}
    try:
        for i, (c, d) in enumerate(zip(configs, run_dirs)):
            t0 = time.perf_counter()
            runlog = _RunLog()
            try:
                cfg = c if isinstance(c, RunConfig) else load_config(c)
                runs[i] = _begin(cfg, d, flags[i], runlog, t0)
            except Exception as exc:  # noqa: BLE001 - one subject's failure is its result, not the batch's
                results[i] = exc
            finally:
                runlog.close()
        groups: dict[tuple, list[int]] = {}
        for i, r in runs.items():
            groups.setdefault(_batch_key(r), []).append(i)
        for members in groups.values():
            cb = None if callback is None else (lambda j, rec, members=members: callback(members[j], rec))
            errors = _rounds([runs[i] for i in members], cb)
            for j, exc in errors.items():
                i = members[j]
                runlog = _RunLog()
                try:
                    runlog.open(runs[i].d / "run.log")
                    _failed(runs[i], exc)
                finally:
                    runlog.close()
                results[i] = exc
        for i, r in runs.items():
            if results[i] is not None:
                continue
            runlog = _RunLog()
            try:
                runlog.open(r.d / "run.log")
                results[i] = _finish(r)
            except Exception as exc:  # noqa: BLE001 - as above
                results[i] = exc
            finally:
                runlog.close()
    finally:
        for r in runs.values():
            r.lock.release()
    return results  # type: ignore[return-value]


def _checkpoint_round(d: Path) -> int:
    try:
        return int(_load_checkpoint(d / "checkpoint.pt")["round"]) if (d / "checkpoint.pt").exists() else 0
    except FacemorphError:
        return 0


# ------------------------------------------------------------------------------------------------ CLI
def round_line(rec: Mapping, max_outer: int | None = None) -> str:
    """One progress line for a round's record (what runs print when there is no terminal)."""
    lm = rec.get("landmarks")
    return (f"round {rec.get('round', rec.get('iteration'))}{'/' + str(max_outer) if max_outer else ''}: data RMS "
            f"{rec['rms']:.4g} mm (max {rec['max']:.4g}), volume {rec['volume_change_percent']:+.4g} %, "
            f"{rec['evaluations']} evaluations, {rec['time_s']:.1f} s"
            + (f", landmark term {lm:.3g}" if isinstance(lm, float) else "")
            + (f", converged ({rec.get('stop_reason')})" if rec.get("converged") else ""))


def cli_fit(args) -> int:
    """``facemorph fit CONFIG [key=value ...] [--resume] [--run-dir DIR] [-q | -v]`` (see :mod:`facemorph.cli`)."""
    from tqdm import tqdm

    overrides = list(args.overrides or ())
    if getattr(args, "threads", None) is not None:
        overrides.append(f"threads={args.threads}")
    cfg = load_config(args.config, overrides)
    quiet = bool(getattr(args, "quiet", False))
    tty = sys.stderr.isatty()
    bar = None if quiet or not tty else tqdm(total=cfg.fit.max_outer, desc="fit", unit="round", file=sys.stderr,
                                             leave=False, dynamic_ncols=True)

    def progress(rec: dict) -> None:
        if bar is not None:
            bar.n = rec["round"]
            bar.set_postfix(rms=f"{rec['rms']:.4g}", dV=f"{rec['volume_change_percent']:+.3g}%", refresh=False)
            bar.refresh()
        elif not quiet:  # no terminal (nohup, SLURM, a notebook's !facemorph): one line a round
            print(round_line(rec, cfg.fit.max_outer), file=sys.stderr, flush=True)

    try:
        result = run(cfg, run_dir=args.run_dir, resume=bool(args.resume), callback=progress)
    finally:
        if bar is not None:
            bar.close()
    if quiet:
        print(result.run_dir)
        return 0
    f = result.metrics["fit"]
    print(f"{result.run_dir}: {f['rounds']} round(s){' (converged)' if f['converged'] else ''}"
          + (f", resumed after round {result.resumed_from}" if result.resumed_from is not None else "")
          + f", data RMS {f['rms_initial']:.4g} -> {f['rms_final']:.4g} mm, volume change "
          f"{f['volume_change_percent']:+.2g} %, {result.metrics['time_s']:.1f} s")
    print(result.table(), end="")
    lm = landmark_markdown(result.metrics)
    if lm:
        print("\n" + lm, end="")
    return 0
