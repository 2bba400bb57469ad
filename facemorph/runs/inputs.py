"""What a run fits, read and checked before any run directory is made (:func:`prepare`): the model, the
scan (synthetic or real, registered), its landmarks, segmented muscle data, the muscles' embedding."""

from __future__ import annotations

import dataclasses
import hashlib
import logging
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

from ..config import ConfigError
from ..errors import MeshError
from ..mesh import HermiteMesh
from .config import RunConfig, check_inputs
from .model import Model, load_model

log = logging.getLogger(__package__)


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
    transform: Any | None  # facemorph.scan.registration.Transform (scan -> model) or None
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
    from ..mesh.synthetic import make_case

    s = cfg.scan.synthetic
    assert s is not None  # called for a synthetic scan only (prepare)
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


def _model_landmarks(cfg: RunConfig, model: Model) -> dict[str, np.ndarray]:
    from ..io.landmarks import read_model_landmarks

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


def _real_scan(cfg: RunConfig, model: Model):
    from ..io.landmarks import read_landmarks, read_name_map
    from ..io.scans import read_scan

    s, r = cfg.scan, cfg.registration
    if s.dataset:
        from ..io import data

        loaders = {"james": data.james, "mean_face": lambda: data.mean_face(units=s.units),
                   "afm_template": data.afm_template, "mediapipe_face": data.mediapipe_face}
        scan, lms = loaders[s.dataset]()
        desc = f"dataset {s.dataset}"
    else:
        assert s.path is not None  # the config names exactly one of path, dataset, synthetic (_validate)
        scan, lms = read_scan(s.path, units=s.units), None
        desc = f"scan {s.path}"
    if s.landmarks:
        lms = read_landmarks(s.landmarks, scale=scan.scale)
    if lms and model.canonical is not None and not r.map:  # iBUG-68 / alias names -> the face model's names
        lms = model.canonical(lms)
    transform = None
    if r.transform:
        from ..scan.registration import Transform

        transform = Transform.from_json(r.transform)
    elif r.enabled and lms:
        from ..scan.registration import register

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


def _landmarks(cfg: RunConfig, model: Model, scan_lms: dict, transform):
    """The landmark term of a run (``registration.attach``, on by default): every landmark the model and
    the scan share, less those the registration rejected, becomes the skin material point closest to the
    model's landmark, pulled to the scan's landmark in the model frame (:class:`facemorph.fit.Landmarks`)."""
    from ..fit import Landmarks
    from ..fit.projection import project_to_faces
    from ..io.landmarks import read_name_map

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
    from ..hostmesh import embed_many
    from ..io.points import read_points

    check_inputs(cfg)
    device = _device(cfg)
    dtype = torch.float64 if cfg.dtype == "float64" else torch.float32
    torch.manual_seed(cfg.seed)
    model = load_model(cfg)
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
