"""Full-fit time, rounds and accuracy over the class of problems: mesh size, point count, a curved shell with
cross derivatives, and the fsaverage face model on a real scan.

Prints ONE JSON line. Every configuration runs in its own process (so its peak memory, ``max_rss_mb``, is its
own) at ``--threads`` torch/BLAS threads (default 1), with facemorph's default options unless stated:

- ``by_mesh``: the synthetic puffing-cheek case (10 mm bulge, 0.2 mm noise, 40 deep attachments) on shells
  of 50 … 2,000 elements, 10⁴ points;
- ``by_points``: the same case on 160 elements with 10³ … 10⁵ points;
- ``curved_shell``: scaffoldmaker's sphere-shell patch (cross derivatives, 840 parameters; ``bench/cases.py``)
  under the isochoric twist-and-bulge, 3,000 points, seeds 0–2 (needs cmlibs-zinc and scaffoldmaker);
- ``real_scan``: the fsaverage face model on james.obj, as ``configs/real_scan.yaml`` prepares it (fetched
  from PyPI on first use);
- ``threads``: the 160- and 1,000-element fits at 1 and 2 threads (what ``threads: auto`` decides on).

Each row records rounds, evaluations, whether and why it stopped, fit time, data RMS against the noise floor
(the RMS distance of the points to the true surface), material-point RMS and volume change; each sweep its
growth exponent (time ∝ size^p).

    python bench/fit.py [--quick] [--threads N] [--skip real_scan,curved_shell,threads] [--device cuda]

``--device cuda`` fits on the GPU (the threads sweep is CPU-only and skipped there); compare its times only
with a CPU run of the same machine.
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing as mp
import os
import platform
import resource
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

MESHES = [(5, 5, 2), (10, 8, 2), (16, 12, 2), (25, 20, 2), (36, 28, 2)]  # 50, 160, 384, 1000, 2016 elements
POINTS = [1_000, 10_000, 100_000]


def _material(case):
    truth = case.material_truth()
    return lambda mesh: float(((mesh.evaluate(*case.material) - truth) ** 2).sum(-1).mean().sqrt())


def _row(r, t, floor=None, extra=None) -> dict:
    m = r.metrics
    row = {
        "time_s": t, "rounds": m["rounds"], "converged": m["converged"], "stop_reason": m["stop_reason"],
        "evaluations": m["evaluations"], "rms_final": m["rms_final"], "volume_change_percent": m["volume_change_percent"],
        "material_rms": m.get("material_rms_final"), "preconditioner": m["preconditioner"],
        "ms_per_evaluation": 1e3 * t / max(m["evaluations"], 1),
    }
    if floor:
        row["noise_floor"] = floor
        row["rms_over_floor"] = m["rms_final"] / floor
    row.update(extra or {})
    return row


def _sync(device) -> None:
    import torch

    if device is not None and torch.device(device).type == "cuda":
        torch.cuda.synchronize()


def _cheek(shape, n_points, threads, device=None):
    import torch

    from facemorph.fit import fit_surface
    from facemorph.mesh.builders import shell_mesh
    from facemorph.mesh.synthetic import make_case

    torch.set_num_threads(threads)
    case = make_case("cheek", mesh=shell_mesh(tuple(shape)), n_points=n_points, seed=0)
    fit_surface(case.mesh, case.points[:200], threads=threads, device=device)  # warm-up (lazy imports, CUDA)
    _sync(device)
    t = time.perf_counter()
    r = fit_surface(case.mesh, case.points, attachments=case.attachments, truth=_material(case), threads=threads,
                    device=device)
    _sync(device)
    t = time.perf_counter() - t
    return _row(r, t, None, {"elements": case.mesh.n_elements, "parameters": case.mesh.n_params,
                             "unknowns": 3 * case.mesh.n_params, "points": n_points})


def _shell(seed, threads, device=None):
    import torch
    from cases import shell_case, sphere_shell_mesh

    from facemorph.fit import fit_surface

    torch.set_num_threads(threads)
    mesh = sphere_shell_mesh()
    case = shell_case(mesh, 3000, 0.2, seed=seed)
    fit_surface(mesh, case.points[:200], threads=threads, device=device)
    _sync(device)
    t = time.perf_counter()
    r = fit_surface(mesh, case.points, truth=lambda m: case.material_rms(m)["material_rms"], threads=threads,
                    device=device)
    _sync(device)
    t = time.perf_counter() - t
    return _row(r, t, case.noise_floor, {"seed": seed, "parameters": mesh.n_params, "points": 3000,
                                         "material_rms_initial": r.metrics["material_rms_initial"]})


def _real(threads, device=None):
    import torch

    from facemorph.fit import fit_surface
    from facemorph.runs import prepare
    from facemorph.runs.config import load_config

    torch.set_num_threads(threads)
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    cfg = load_config(os.path.join(root, "configs", "real_scan.yaml"))
    inp = prepare(cfg)
    import dataclasses

    # warm-up (lazy imports, CUDA): one round on a third of the points with the landmarks (200 points alone
    # leave a 160-element face model free to fold, which the fit rightly refuses)
    fit_surface(inp.host, inp.points[::3], dataclasses.replace(cfg.fit, max_outer=1), landmarks=inp.landmarks,
                threads=threads, device=device)
    _sync(device)
    t = time.perf_counter()
    r = fit_surface(inp.host, inp.points, cfg.fit, attachments=inp.attachments, landmarks=inp.landmarks,
                    threads=threads, device=device)
    _sync(device)
    t = time.perf_counter() - t
    return _row(r, t, None, {"parameters": inp.host.n_params, "points": len(inp.points),
                             "points_used": r.metrics["points_used"]})


def _child(fn, args, q):
    try:
        out = fn(*args)
        out["max_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        q.put(out)
    except Exception as exc:  # noqa: BLE001 - a failing configuration is a result
        q.put({"error": f"{type(exc).__name__}: {exc}"})


def isolated(fn, *args) -> dict:
    """``fn(*args)`` in a fresh process ('spawn'), with its peak resident memory."""
    import queue

    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    p = ctx.Process(target=_child, args=(fn, args, q))
    p.start()
    while True:  # a child killed (out of memory) sends nothing: its exit code is the result
        try:
            out = q.get(timeout=5)
            break
        except queue.Empty:
            if not p.is_alive():
                out = {"error": f"the process died (exit code {p.exitcode}: killed, e.g. out of memory)"}
                break
    p.join()
    return out


def exponent(rows, key):
    rows = [r for r in rows if "time_s" in r]
    if len(rows) < 2:
        return None
    xs = [math.log(r[key]) for r in rows]
    ys = [math.log(r["time_s"]) for r in rows]
    n = len(xs)
    mx, my = sum(xs) / n, sum(ys) / n
    return sum((x - mx) * (y - my) for x, y in zip(xs, ys)) / max(sum((x - mx) ** 2 for x in xs), 1e-300)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small sweep (CI smoke)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--skip", default="", help="comma-separated parts to skip: real_scan, curved_shell, threads")
    ap.add_argument("--device", default="cpu", help="where to fit: cpu (default), cuda, cuda:N")
    args = ap.parse_args(argv)
    dev = args.device
    skip = set(filter(None, args.skip.split(",")))
    meshes = MESHES[:2] if args.quick else MESHES
    points = POINTS[:2] if args.quick else POINTS
    n_mesh_points = 1_000 if args.quick else 10_000
    out: dict = {"bench": "fit", "threads": args.threads, "device": dev}
    out["by_mesh"] = [isolated(_cheek, s, n_mesh_points, args.threads, dev) for s in meshes]
    out["by_points"] = [isolated(_cheek, (10, 8, 2), n, args.threads, dev) for n in points]
    if "curved_shell" not in skip:
        out["curved_shell"] = [isolated(_shell, seed, args.threads, dev) for seed in ((0,) if args.quick else (0, 1, 2))]
    if "real_scan" not in skip and not args.quick:
        out["real_scan"] = isolated(_real, args.threads, dev)
    if "threads" not in skip and not args.quick and dev == "cpu":
        out["threads"] = [dict(isolated(_cheek, s, 10_000, n), threads=n) for s in ((10, 8, 2), (25, 20, 2)) for n in (1, 2)]
    out["time_exponent_elements"] = exponent(out["by_mesh"], "elements")
    out["time_exponent_points"] = exponent(out["by_points"], "points")
    import torch

    out["machine"] = (f"{platform.machine()} {platform.processor() or ''}, {os.cpu_count()} cpus, "
                      f"load {os.getloadavg()[0]:.1f}, torch {torch.__version__}")
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
