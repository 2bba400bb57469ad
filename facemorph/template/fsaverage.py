"""The face model on MNE's fsaverage head (``python -m facemorph.template``, :mod:`facemorph.cli.template`,
writes it)."""

from __future__ import annotations

import logging

from ..errors import FacemorphError
from .build import build_face_model
from .landmarks import canonical_landmarks
from .model import FaceModel

__all__ = ["fsaverage_face_model"]

log = logging.getLogger(__package__)  # one logger for the package, named as the module was


def fsaverage_face_model(atlas: bool = True, **kw) -> FaceModel:
    """:func:`build_face_model` on MNE's fsaverage head (``mne`` wheel, fetched once into the cache; the
    MRI-derived average scalp, 2,033 vertices, in mm) with its fiducials (nasion, lpa, rpa) as landmarks.

    With ``atlas`` (the default) the other facial landmarks come from a real face registered onto it
    (:func:`facemorph.io.data.fsaverage_atlas_landmarks`: menpo3d's mean face), not from proportions; their
    ``landmark_sources`` say ``"atlas"``. Keyword arguments go to :func:`build_face_model`; ``landmarks``
    given there win over both.
    """
    from ..io.data import fsaverage_atlas_landmarks, fsaverage_head

    head = fsaverage_head()
    lms = dict(head.fiducials)
    placed: set[str] = set()
    if atlas:
        try:
            a = fsaverage_atlas_landmarks(kw.get("shape", (10, 8, 2)), kw.get("thickness", 12.0))
        except (FacemorphError, OSError) as exc:  # the mean face could not be fetched: proportions, said once
            log.warning("fsaverage's landmarks from proportions (the mean face that places them is unavailable: "
                        "%s)", exc)
            a = {}
        placed = {k for k in a if k not in lms}
        lms.update({k: v for k, v in a.items() if k in placed})
    user = canonical_landmarks(kw.pop("landmarks", None) or {})
    lms.update(user)
    model = build_face_model(head.vertices, head.triangles, landmarks=lms, **kw)
    src = model.info.get("landmark_sources", {})
    for k in placed - set(user):
        if src.get(k) == "given":
            src[k] = "atlas"
    model.info["source"] = "mne fsaverage-head.fif"
    return model
