"""What each prior does to the material-point error, on cases with a known truth.

Prints ONE JSON line: for every case (the flat scaffoldmaker box, the curved sphere-shell patch with cross
derivatives and tangential motion, the builtin shell's sag and cheek) and every prior setting (facemorph's
defaults, then one option changed at a time), the data RMS against the noise floor, the material-point RMS,
the volume change, rounds and time, at 1 thread. This is how the defaults of ``FitOptions`` were chosen
(``docs/validation.md`` keeps the table).

    python bench/priors.py [--cases box,shell,sag,cheek] [--seeds 0]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

VARIANTS = {
    "defaults": {},
    "no volume term": {"volume_local": 0.0},
    "volume_local 5": {"volume_local": 5.0},
    "volume_smoothing 0": {"volume_smoothing": 0.0},
    "volume_smoothing 1e-3": {"volume_smoothing": 1e-3},
    "through_thickness 1e-2": {"through_thickness": 1e-2},
    "through_thickness 1e-1": {"through_thickness": 1e-1},
    "displacement 1e-3": {"displacement": 1e-3},
    "alpha = beta = 1e-3": {"alpha": (1e-3, 1e-3), "beta": (1e-3, 1e-3, 1e-3)},
    "alpha = beta = 1e-1": {"alpha": (1e-1, 1e-1), "beta": (1e-1, 1e-1, 1e-1)},
}


def _case(name: str, seed: int, tmp: str):
    """(mesh, points, attachments, material-RMS function, noise floor, group) of a case."""
    import torch

    if name in ("sag", "cheek"):
        from facemorph.mesh.synthetic import make_case

        c = make_case(name, n_points=4000, seed=seed + 1)
        truth = c.material_truth()
        return (c.mesh, c.points, c.attachments,
                lambda m: float(((m.evaluate(*c.material) - truth) ** 2).sum(-1).mean().sqrt()), c.noise, "skin")
    if name == "shell":
        from cases import shell_case, sphere_shell_mesh

        mesh = sphere_shell_mesh()
        c = shell_case(mesh, 3000, 0.2, seed=seed)
        return mesh, c.points, None, lambda m: c.material_rms(m)["material_rms"], c.noise_floor, "skin"
    import peer_scaffoldfitter as ps

    prob = ps.Problem(os.path.join(tmp, f"box{seed}"), (6, 4, 1), 5000, 5.0, 0.2, seed)
    from facemorph.io.exformat import read_ex

    mesh = read_ex(prob.model_path)
    return (mesh, torch.as_tensor(prob.points), None, lambda m: prob.measure(m)["material_rms"], prob.truth_data_rms,
            "top")


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", default="box,shell,sag,cheek")
    ap.add_argument("--seeds", default="0")
    args = ap.parse_args(argv)
    import torch

    from facemorph.fit import FitOptions, fit_surface

    torch.set_num_threads(1)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.cases.split(","):
            for seed in (int(s) for s in args.seeds.split(",")):
                mesh, pts, att, mat, floor, group = _case(name, seed, tmp)
                fit_surface(mesh, pts[:200], FitOptions(group=group, max_outer=1, max_inner=2))
                for label, kw in VARIANTS.items():
                    t = time.perf_counter()
                    try:
                        r = fit_surface(mesh, pts, FitOptions(group=group, **kw), attachments=att)
                    except Exception as exc:  # noqa: BLE001 - a failing setting is a result
                        rows.append({"case": name, "seed": seed, "variant": label, "error": str(exc)[:200]})
                        continue
                    m = r.metrics
                    rows.append({"case": name, "seed": seed, "variant": label, "time_s": time.perf_counter() - t,
                                 "rounds": m["rounds"], "converged": m["converged"],
                                 "rms_over_floor": m["rms_final"] / floor, "material_rms": mat(r.mesh),
                                 "volume_change_percent": m["volume_change_percent"]})
    out = {"bench": "priors", "rows": rows}
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
