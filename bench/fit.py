"""Full-fit time against mesh size and point count, on the synthetic cheek case.

Prints ONE JSON line: for each (elements, points) the wall time of ``fit_surface`` (ICP rounds × L-BFGS),
its split into projection/assembly and inner solves, the number of objective evaluations, and the data
RMS / volume change reached; plus the fitted growth exponents (time ∝ size^p) of each sweep.

    python bench/fit.py [--quick] [--threads N]
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import time

import torch

from facemorph.builders import shell_mesh
from facemorph.fit import FitOptions, fit_surface
from facemorph.synthetic import make_case

MESHES = [(5, 5, 2), (10, 8, 2), (16, 12, 2), (25, 20, 2)]  # 50, 160, 384, 1000 elements
POINTS = [1_000, 10_000, 100_000]


def run(shape, n_points, opts):
    case = make_case("cheek", mesh=shell_mesh(shape), n_points=n_points, seed=0)
    t = time.perf_counter()
    r = fit_surface(case.mesh, case.points, opts, attachments=case.attachments)
    wall = time.perf_counter() - t
    inner = sum(h["time_s"] for h in r.history)
    return {
        "elements": case.mesh.n_elements,
        "parameters": case.mesh.n_params,
        "points": n_points,
        "time_s": wall,
        "rounds": r.metrics["iterations"],
        "evaluations": r.metrics["evaluations"],
        "ms_per_evaluation": 1e3 * inner / max(r.metrics["evaluations"], 1),
        "rms_final": r.metrics["rms_final"],
        "volume_change_percent": r.metrics["volume_change_percent"],
    }


def exponent(rows, key):
    xs = [math.log(r[key]) for r in rows]
    ys = [math.log(r["time_s"]) for r in rows]
    n = len(xs)
    mx, my = sum(xs) / n, sum(ys) / n
    return sum((x - mx) * (y - my) for x, y in zip(xs, ys)) / max(sum((x - mx) ** 2 for x in xs), 1e-300)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small sweep (CI smoke)")
    ap.add_argument("--threads", type=int, default=None)
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    opts = FitOptions(max_outer=3, max_inner=100)
    meshes = MESHES[:2] if args.quick else MESHES
    points = POINTS[:2] if args.quick else POINTS
    by_mesh = [run(s, 10_000 if not args.quick else 1_000, opts) for s in meshes]
    by_points = [run((10, 8, 2), n, opts) for n in points]
    print(json.dumps({
        "bench": "fit",
        "machine": f"{platform.machine()} {platform.processor() or ''} {torch.get_num_threads()} threads".strip(),
        "torch": torch.__version__,
        "options": {"max_outer": opts.max_outer, "max_inner": opts.max_inner},
        "by_mesh": by_mesh,
        "by_points": by_points,
        "time_exponent_elements": exponent(by_mesh, "elements"),
        "time_exponent_points": exponent(by_points, "points"),
    }))


if __name__ == "__main__":
    main()
