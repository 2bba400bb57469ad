"""The face model on MNE's fsaverage head, and ``python -m facemorph.template``."""

from __future__ import annotations

import json
import logging
from collections.abc import Sequence

from ..errors import FacemorphError
from .build import build_face_model
from .landmarks import canonical_landmarks
from .model import FaceModel, jsonable

__all__ = ["fsaverage_face_model", "main"]

log = logging.getLogger(__package__)  # one logger for the package, named as the module was


def fsaverage_face_model(atlas: bool = True, **kw) -> FaceModel:
    """:func:`build_face_model` on MNE's fsaverage head (``mne`` wheel, fetched once into the cache; the
    MRI-derived average scalp, 2,033 vertices, in mm) with its fiducials (nasion, lpa, rpa) as landmarks.

    With ``atlas`` (the default) the other facial landmarks come from a real face registered onto it
    (:func:`facemorph.data.fsaverage_atlas_landmarks`: menpo3d's mean face), not from proportions; their
    ``landmark_sources`` say ``"atlas"``. Keyword arguments go to :func:`build_face_model`; ``landmarks``
    given there win over both.
    """
    from ..data import fsaverage_atlas_landmarks, fsaverage_head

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


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m facemorph.template OUTDIR``: write the fsaverage face model into OUTDIR."""
    import argparse

    p = argparse.ArgumentParser(prog="python -m facemorph.template", description="Write the fsaverage face model.")
    p.add_argument("outdir", help="output folder (host.exf, muscles/, landmarks.csv, model.json)")
    p.add_argument("--shape", type=int, nargs=3, default=(10, 8, 2), metavar=("N1", "N2", "N3"))
    p.add_argument("--thickness", type=float, default=12.0, help="nominal soft-tissue depth in mm")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        model = fsaverage_face_model(shape=tuple(args.shape), thickness=args.thickness)
    except FacemorphError as exc:
        print(f"error: {exc}")
        return 1
    model.write(args.outdir)
    print(json.dumps(jsonable(model.summary()), indent=1))
    return 0
