"""The face model: a tricubic Hermite soft-tissue continuum built on a head or face surface, with muscles of
facial expression embedded in it and landmarks as material points (docs/design.md, "The face model").

:func:`build_face_model` builds one on any surface (mm), :func:`fsaverage_face_model` on MNE's fsaverage head
(``python -m facemorph.template OUTDIR``); :mod:`.landmark_names` is the landmark vocabulary the stages share.
Torch and numpy at the top; scipy (already a dependency) inside functions.
"""

from __future__ import annotations

from .build import build_face_model
from .chart import FaceChart
from .errors import TemplateError
from .fsaverage import fsaverage_face_model
from .landmark_names import IBUG68_NAMES, LANDMARK_ALIASES, MODEL_LANDMARKS
from .landmarks import canonical_landmarks
from .model import FaceModel
from .muscles import MUSCLE_NAMES, RingSpec, StrapSpec, muscle_map, muscle_specs

__all__ = [
    "IBUG68_NAMES",
    "LANDMARK_ALIASES",
    "MUSCLE_NAMES",
    "FaceChart",
    "FaceModel",
    "RingSpec",
    "StrapSpec",
    "TemplateError",
    "build_face_model",
    "canonical_landmarks",
    "fsaverage_face_model",
]

# The names this package had as one module, for the callers (tests) that use them.
_CANONICAL = MODEL_LANDMARKS
_muscle_map = muscle_map
_muscle_specs = muscle_specs
