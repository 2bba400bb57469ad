"""How far the face model's estimated landmarks are from real ones.

:func:`facemorph.template.build_face_model` takes the landmarks it is given and estimates the rest: the
pronasale from the midline profile's largest protrusion, the nasion from its deepest point above it, the
menton where the profile below the nose turns to face down, and the subnasale, stomion, mouth and eye corners
from facial proportions scaled by the nasion–menton distance. This script measures those estimates on the two
real faces with 68 hand-placed landmarks (menpo3d's ``james.obj`` scan and ``template.ply`` mean face,
fetched from PyPI): the model is built from the frame landmarks only (nasion and the jaw's ends, as
fsaverage gives nasion and the preauricular points), then again with the midline's pronasale and menton
given, and every estimate is compared with its landmark (mm).

Prints ONE JSON line ``{"case": {"rms": .., "landmark": error_mm, ...}, ...}``; ``--figure PNG`` also draws
the midline profiles of fsaverage, james and the mean face with their landmarks (fsaverage's scalp is an
MRI average: no nose tip or lips to find, which is why its landmarks are estimated).

    python bench/landmarks.py [--figure docs/img/landmark_profiles.png]
"""

from __future__ import annotations

import argparse
import json
import os
import warnings

import numpy as np

GIVEN = {"frame": ("nasion", "jaw_left", "jaw_right"), "frame+midline": ("nasion", "jaw_left", "jaw_right",
                                                                         "pronasale", "menton")}
_DEG = np.pi / 180


def _faces():
    from facemorph.io import data
    from facemorph.template import canonical_landmarks

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for name, fn in (("james", data.james), ("mean_face", data.mean_face)):
            scan, lms = fn()
            yield name, np.asarray(scan.points, dtype=np.float64), np.asarray(scan.faces), canonical_landmarks(lms)


def accuracy() -> dict:
    from facemorph.template import build_face_model

    out = {}
    for name, V, F, truth in _faces():
        for label, given in GIVEN.items():
            model = build_face_model(V, F, landmarks={k: truth[k] for k in given}, muscles=False)
            pos = model.landmark_positions()
            err = {k: float(np.linalg.norm(pos[k] - truth[k])) for k in sorted(pos) if k in truth and k not in given}
            out[f"{name}, {label} given"] = {"rms": round(float(np.sqrt(np.mean(np.square(list(err.values()))))), 2),
                                             **{k: round(v, 1) for k, v in err.items()}}
    return out


def figure(path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from facemorph import template as T
    from facemorph.io import data
    from facemorph.template.frame import choose_frame, point_angles
    from facemorph.template.landmark_names import MODEL_LANDMARKS
    from facemorph.template.surface import Surface, cast_rays, check_surface, directions

    head = data.fsaverage_head()
    cases = [("fsaverage (MRI average scalp)", head.vertices, head.triangles, T.canonical_landmarks(head.fiducials),
              ("nasion", "lpa", "rpa"))]
    cases += [(n, V, F, t, GIVEN["frame"]) for n, V, F, t in _faces()]
    fig, axs = plt.subplots(1, 3, figsize=(13, 6))
    for ax, (name, V, F, lms, given) in zip(axs, cases):
        V, F = check_surface(V, F)
        surf = Surface(V, F)
        centre, frame, _ = choose_frame(surf, {k: lms[k] for k in given}, None, None)
        th0 = point_angles(centre, frame, lms["nasion"])[0][0]
        e = np.arange(-80, 80.01, 0.25) * _DEG
        r, _ = cast_rays(surf, centre, frame, th0 + np.array([-1.0, 0.0, 1.0]) * _DEG, e)
        P = (r[1][:, None] * directions(np.full(len(e), th0), e, frame)) @ frame.T
        ax.plot(P[:, 0], P[:, 2], "-k", lw=1.5)
        for k, p in lms.items():
            q = (p - centre) @ frame.T
            if abs(q[1]) < 8 and k in MODEL_LANDMARKS:
                ax.plot(q[0], q[2], "o", ms=5)
                ax.annotate(k, (q[0], q[2]), xytext=(4, 0), textcoords="offset points", fontsize=8)
        ax.set_aspect("equal")
        ax.set_title(name)
        ax.set_xlabel("forward (mm)")
        ax.set_ylabel("up (mm)")
    fig.suptitle("Midline profiles and the landmarks on them")
    fig.tight_layout()
    tmp = f"{path}.tmp.png"
    fig.savefig(tmp, dpi=90)
    os.replace(tmp, path)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--figure", default=None, help="also write the profile figure here (PNG)")
    args = p.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    res = accuracy()
    if args.figure:
        figure(args.figure)
    print(json.dumps(res))


if __name__ == "__main__":
    main()
