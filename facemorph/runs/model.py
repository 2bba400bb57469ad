"""The model a run customizes: the builtin shell and fsaverage face models, a face-model folder, or EX
files, read and checked (an inverted mesh is refused naming its file)."""

from __future__ import annotations

import dataclasses
import hashlib
import importlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ..config import ConfigError
from ..mesh import HermiteMesh
from .config import RunConfig


def shell_face_model(shape: Sequence[int] = (8, 6, 1)) -> tuple[HermiteMesh, dict[str, HermiteMesh]]:
    """The builtin model: :func:`~facemorph.mesh.builders.shell_mesh` (groups ``skin``, ``deep``) as the host and
    two tricubic Hermite muscles embedded in it, built over sub-boxes of the shell's grid coordinates:

    - ``zygomaticus``: an oblique strip from the mouth corner up to the cheekbone (4 × 1 × 1 elements);
    - ``orbicularis_oris``: a band across the mouth (3 × 1 × 1 elements).

    Both lie in the middle of the shell's thickness (grid ξ₃ 0.35–0.65), well inside the host.
    """
    from ..mesh.builders import shell_map, shell_mesh, structured_mesh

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
class Model:
    """A run's model: the host, its muscles, a face model's landmarks and landmark names, where it came from."""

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
        return importlib.import_module("..template", __package__)
    except ImportError as exc:
        raise ConfigError(f"{what} needs facemorph.template (the face model built from fsaverage), which is not "
                          f"available in this installation ({exc})") from None


#: Builtin models built in this process, by (builtin, shape): a batch worker builds the fsaverage model once.
_BUILTIN_CACHE: dict[tuple, Model] = {}


def _digest_or_none(path: str | None) -> str | None:
    """The sha256 of a file (a builtin model built from it is rebuilt when it changes), or None."""
    if not path:
        return None
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def load_model(cfg: RunConfig) -> Model:
    m = cfg.model
    if m.builtin:
        key = (m.builtin, tuple(m.shape), _digest_or_none(m.landmarks))
        if key not in _BUILTIN_CACHE:
            _BUILTIN_CACHE[key] = _build_model(cfg)
        c = _BUILTIN_CACHE[key]
        return dataclasses.replace(c, host=c.host.with_params(c.host.params.detach().clone()),
                                   muscles={k: v.with_params(v.params.detach().clone()) for k, v in c.muscles.items()})
    return _build_model(cfg)


def _build_model(cfg: RunConfig) -> Model:

    m = cfg.model
    if m.builtin == "shell":
        host, muscles = shell_face_model(m.shape)
        return Model(host, muscles, None, f"builtin shell {list(m.shape)}")
    if m.builtin == "fsaverage" or m.folder:
        what = "model.builtin: fsaverage" if m.builtin else "model.folder"
        tpl = _template(what)
        if m.builtin:
            from ..io.landmarks import read_landmarks

            given = read_landmarks(m.landmarks) if m.landmarks else None
            fm = tpl.fsaverage_face_model(landmarks=given)
        else:
            fm = tpl.FaceModel.read(m.folder)
        source = m.builtin or m.folder
        assert source is not None  # this branch has one of them
        return Model(fm.host, dict(fm.muscles), _face_model_landmarks(fm), source,
                      getattr(tpl, "canonical_landmarks", None))
    assert m.host is not None  # the config names exactly one of builtin, host, folder (_validate)
    host = _read_checked(m.host, m.field, "model.host")
    muscles = {}  # dict[str, HermiteMesh], as shell_face_model's above
    for p in m.muscles:
        path = Path(p)
        files = sorted(path.glob("*.exf")) if path.is_dir() else [path]
        for f in files:
            if f.stem in muscles:
                raise ConfigError(f"{cfg.where('model.muscles')}: model.muscles: two muscles named {f.stem!r} ({f})")
            muscles[f.stem] = _read_checked(f, m.field, "model.muscles")
    return Model(host, muscles, None, m.host)


def _read_checked(path, field: str, key: str) -> HermiteMesh:
    """A model mesh read from ``path``; an inverted one is refused here, naming the file (before any run
    directory is made), not by the fit later."""
    from ..errors import InvertedElementError
    from ..io import read_mesh

    mesh = read_mesh(path, field=field)
    try:
        mesh.check_inverted()
    except InvertedElementError as exc:
        raise InvertedElementError(f"{key} {path}: {exc} (a model mesh must not be inverted)", exc.elements) from None
    return mesh
