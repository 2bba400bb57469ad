"""The fit's defaults on a family of cases: curved cross-derivative shells (seeds) and three real faces.

Prints ONE JSON line: for every case the rounds, evaluations, whether it converged (and why it stopped),
CPU seconds of the fit at 1 thread, and its quality against the case's own bound: data RMS over the noise
floor and material RMS for the shells (scaffoldmaker's sphere-shell patch, ``bench/cases.py``), skin and
landmark RMS for the faces (``configs/real_scan.yaml``, ``real_afm.yaml``, ``real_mediapipe.yaml``: the
fsaverage face model on james.obj, the AFM template and the MediaPipe canonical face, fetched at run time).
``key=value`` arguments override FitOptions for every case (e.g. ``max_inner=10``): a default is changed
only where the whole family agrees.

    python bench/family.py [--cases shell0,shell1,shell2,james,afm,mediapipe] [key=value ...]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

FACES = {"james": "real_scan", "afm": "real_afm", "mediapipe": "real_mediapipe"}


def _shell(seed: int, over: dict) -> dict:
    from cases import shell_case, sphere_shell_mesh

    from facemorph.config import apply_overrides
    from facemorph.fit import FitOptions, fit_surface

    mesh = sphere_shell_mesh()
    case = shell_case(mesh, 3000, 0.2, seed=seed)
    opts = apply_overrides(FitOptions(), over, "fit option")
    fit_surface(mesh, case.points[:200], opts, threads=1)  # warm-up
    t = time.process_time()
    r = fit_surface(mesh, case.points, opts, truth=lambda m: case.material_rms(m)["material_rms"], threads=1)
    t = time.process_time() - t
    m = r.metrics
    return {"cpu_s": round(t, 3), "rounds": m["rounds"], "evaluations": m["evaluations"], "converged": m["converged"],
            "stop_reason": m["stop_reason"], "rms_over_floor": round(m["rms_final"] / case.noise_floor, 4),
            "material_rms_mm": round(m["material_rms_final"], 3), "volume_change_percent": round(m["volume_change_percent"], 4)}


def _face(name: str, over: dict) -> dict:
    from facemorph.config import apply_overrides
    from facemorph.fit import fit_surface, landmark_report
    from facemorph.runs import prepare
    from facemorph.runs.config import load_config

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    cfg = load_config(os.path.join(root, "configs", FACES[name] + ".yaml"))
    inp = prepare(cfg)
    opts = apply_overrides(cfg.fit, over, "fit option")
    t = time.process_time()
    r = fit_surface(inp.host, inp.points, opts, attachments=inp.attachments, landmarks=inp.landmarks, threads=1)
    t = time.process_time() - t
    m = r.metrics
    lm = landmark_report(inp.landmarks, inp.host, r.mesh) if inp.landmarks is not None else None
    return {"cpu_s": round(t, 3), "rounds": m["rounds"], "evaluations": m["evaluations"], "converged": m["converged"],
            "stop_reason": m["stop_reason"], "skin_rms_mm": round(m["rms_final"], 4),
            "landmark_rms_mm": None if lm is None else round(lm["rms_after"], 3),
            "volume_change_percent": round(m["volume_change_percent"], 4)}


def main(argv=None) -> dict:
    import torch

    from facemorph.config import parse_overrides

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", default="shell0,shell1,shell2,james,afm,mediapipe",
                    help="comma-separated: shellN (seed N), james, afm, mediapipe")
    ap.add_argument("overrides", nargs="*", help="FitOptions key=value for every case")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    over = parse_overrides(args.overrides)
    out = {"bench": "family", "machine": f"{platform.machine()} {os.cpu_count()} cores, 1 thread",
           "load": round(os.getloadavg()[0], 2), "overrides": {k: str(v) for k, v in over.items()},
           "targets": {"shell": "<= 3 rounds, rms within 1 % of the noise floor, <= 1 s", "faces": "converged"}}
    for c in args.cases.split(","):
        out[c] = _shell(int(c[5:]), over) if c.startswith("shell") else _face(c, over)
        print(c, out[c], file=sys.stderr, flush=True)
    out["load_after"] = round(os.getloadavg()[0], 2)
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
