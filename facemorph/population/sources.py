"""The real face geometry subjects are made of: menpo3d's james and mean face, MNE's fsaverage head."""

from __future__ import annotations

import functools
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from ..errors import FacemorphError
from ..template.landmark_names import MODEL_LANDMARKS
from .frames import face_frame

#: The sources of :func:`make_subjects`.
SOURCES = ("james", "mean_face", "fsaverage")


FACE_MODEL_NAMES = MODEL_LANDMARKS  # the face model's own landmarks

@dataclass(frozen=True)
class _Source:
    vertices: np.ndarray
    faces: np.ndarray
    colors: np.ndarray | None
    landmarks: dict
    description: str


def _readonly(a):
    if a is None:
        return None
    a = np.ascontiguousarray(a)
    a.setflags(write=False)
    return a


def _landmark_names(lms: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """iBUG names renamed to the face model's where they have one (and ``stomion``, which iBUG-68 lacks, as
    the midpoint of the inner-lip centres lm62 and lm66); NaN points dropped."""
    from ..template import canonical_landmarks

    out = canonical_landmarks(lms)
    if "stomion" not in out and "lm62" in out and "lm66" in out:  # the mouth's centre: inner-lip midpoints
        out["stomion"] = 0.5 * (out["lm62"] + out["lm66"])
    return out


@functools.cache
def source_geometry(name: str) -> _Source:
    """The (cached, read-only) triangle mesh ``vertices (V, 3)`` mm, ``faces (F, 3)``, ``colors`` or None,
    ``landmarks`` (face-model names where shared) and a description of a source (:data:`SOURCES`).

    Raises:
        FacemorphError: an unknown source; MissingDependencyError: ``fsaverage`` without ``mne``.
    """
    from ..io import data

    if name == "james":
        scan, lms = data.james()
        assert scan.faces is not None, "james.obj is a triangle mesh"
        src = _Source(scan.points, scan.faces, scan.colors, _landmark_names(lms),
                      f"menpo3d {data.MENPO3D_VERSION} james.obj (textured face scan, mm) + james.ljson (68 iBUG)")
    elif name == "mean_face":
        scan, lms = data.mean_face(units="um")
        assert scan.faces is not None, "the mean face's template.ply is a triangle mesh"
        src = _Source(scan.points, scan.faces, scan.colors, _landmark_names(lms),
                      f"menpo3d {data.MENPO3D_VERSION} template.ply (dense mean face, um -> mm) + template.ljson "
                      "(68 iBUG)")
    elif name == "fsaverage":
        src = _fsaverage_face()
    else:
        raise FacemorphError(f"unknown source {name!r}; expected one of {', '.join(SOURCES)}")
    return _Source(_readonly(src.vertices), _readonly(src.faces), _readonly(src.colors),
                   {k: _readonly(np.asarray(v, dtype=np.float64)) for k, v in src.landmarks.items()}, src.description)


def _fsaverage_face() -> _Source:
    import trimesh

    from ..io import data
    from ..template import fsaverage_face_model

    head = data.fsaverage_head()
    model = fsaverage_face_model()
    lms = {k: v for k, v in model.landmark_positions().items() if k in FACE_MODEL_NAMES}
    fr = face_frame(lms)
    q = (head.vertices - fr["origin"]) @ fr["axes"].T
    keep_v = (q[:, 2] > -100.0) & (q[:, 1] > -100.0) & (q[:, 1] < 120.0)
    tris = head.triangles[keep_v[head.triangles].all(axis=1)]
    used = np.unique(tris)
    remap = np.full(len(head.vertices), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    V, F = head.vertices[used], remap[tris]
    for _ in range(2):
        V, F = trimesh.remesh.subdivide(V, F)
    return _Source(np.asarray(V, dtype=np.float64), np.asarray(F, dtype=np.int64), None, lms,
                   f"mne {data.MNE_VERSION} fsaverage-head.fif (MRI average scalp, m -> mm), cropped to the face "
                   "(w > -100 mm, -100 < v < 120 mm in the face frame) and subdivided twice; landmarks: the "
                   "fsaverage face model's (facemorph.template)")

