"""Population-batch throughput: subjects per minute of ``facemorph batch`` against workers and batching.

Prints ONE JSON line. A workspace of ``--subjects`` S subjects is written as real files: the builtin shell
model (:func:`facemorph.runs.shell_face_model`, ``--shape``) as EX files, each subject a PLY scan of a
synthetic sag (even k) or cheek (odd k) case of that shell (seed k, scaled by 1 + 0.005 k, 0.1 mm noise,
``--points`` points), a ``subjects.csv`` manifest and a ``batch.yaml`` (registration off, no figures, EX
outputs, ``fit.max_outer`` = ``--rounds``). Two parts, each measured against its reference in the same run:

- ``cli``: the batch end to end through :func:`facemorph.batch.run_batch` (what ``facemorph batch`` runs:
  plan, spawn the pool, read model and scans, fit, transfer the muscles, write every output, summary), once
  per configuration, each into its own output directory: the local process pool with ``workers=1`` (the
  reference) and ``workers=2`` (1 thread each), and ``batched=S/2`` and ``batched=S`` with ``workers=1``
  (one process; B subjects fitted as one batched problem, :func:`facemorph.runs.run_many`). Reported per
  configuration: wall time, CPU time (this process and its reaped worker processes), subjects per minute,
  and the largest difference of any subject's fitted parameters (``checkpoint.pt``) from the reference;
  also the largest difference between the reference and an in-process :func:`facemorph.fit.fit_surface`
  of the same scan (read back from its PLY) with the batch's own fit options.
- ``fit``: :func:`facemorph.fit.fit_surfaces` on B subjects as one batched problem against a loop of
  :func:`facemorph.fit.fit_surface` over the same B subjects (B = 1, 2, 4, 8, at most S), in this process,
  on ``--device``: subjects per minute of each, the speedup, the objective calls (one batched call
  evaluates all B subjects) and the largest parameter difference. The loop's time for B subjects is the
  sum of the first B single-subject fits (each subject is fitted once on its own, after one untimed
  warm-up fit).

    python bench/batch.py [--subjects 8] [--points 1000] [--shape 6 4 1] [--rounds 3] [--max-inner 100]
                          [--device cpu] [--threads 1] [--workdir DIR] [--quick]

``--device cuda`` puts both parts on the GPU (the batch's run config gets ``device: cuda``). On a small
shared CPU machine compare figures only within one run (the JSON records the load average at the start
and the end).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

import torch
import yaml

from facemorph.batch import load_batch_config, load_run_config, run_batch
from facemorph.fit import fit_surface, fit_surfaces
from facemorph.io.exformat import read_ex, write_ex
from facemorph.io.scans import Scan, read_scan, write_scan
from facemorph.mesh.synthetic import make_case
from facemorph.runs import shell_face_model

QUICK = {"subjects": 2, "points": 200, "shape": [4, 3, 1], "rounds": 2, "max_inner": 20}
BATCH_SIZES = (1, 2, 4, 8)


# ------------------------------------------------------------------------------------------------ workspace
def write_model(root: Path, shape) -> None:
    """The builtin shell model as EX files: ``model/host.exf`` and ``model/muscles/<name>.exf``."""
    host, muscles = shell_face_model(tuple(shape))
    write_ex(host, root / "model" / "host.exf")
    for name, m in muscles.items():
        write_ex(m, root / "model" / "muscles" / f"{name}.exf")


def write_subject_scan(path: Path, host, k: int, points: int) -> None:
    """Subject k: a sag (even k) or cheek (odd k) scan of ``host``, seed k, scaled by 1 + 0.005 k about its
    bounding-box centre (as tests/test_batch.py makes them)."""
    case = make_case("sag" if k % 2 == 0 else "cheek", mesh=host, n_points=points, noise=0.1, seed=k)
    pts = case.points.numpy()
    c = 0.5 * (pts.min(0) + pts.max(0))
    write_scan(Scan(c + (pts - c) * (1 + 0.005 * k)), path)


def make_workspace(root: Path, n: int, shape, points: int, rounds: int, max_inner: int, device: str) -> Path:
    """Scans sNN.ply, subjects.csv, the model as EX files and batch.yaml under ``root``; returns batch.yaml."""
    root.mkdir(parents=True, exist_ok=True)
    write_model(root, shape)
    host = read_ex(root / "model" / "host.exf")
    rows = ["id,scan"]
    for k in range(n):
        sid = f"s{k + 1:02d}"
        write_subject_scan(root / f"{sid}.ply", host, k, points)
        rows.append(f"{sid},{sid}.ply")
    (root / "subjects.csv").write_text("# bench/batch.py: synthetic shell subjects\n" + "\n".join(rows) + "\n")
    run = {
        "model": {"host": "model/host.exf", "muscles": ["model/muscles"]},
        "scan": {"units": "mm"},
        "registration": {"enabled": False},
        "fit": {"max_outer": rounds, "max_inner": max_inner},
        "output": {"figures": False, "formats": ["exf"]},
        "device": device,
    }
    cfg = {"subjects": "subjects.csv", "run": run, "executor": "local", "workers": 1, "threads": 1,
           "population": False}
    (root / "batch.yaml").write_text(yaml.safe_dump(cfg, sort_keys=False))
    return root / "batch.yaml"


# ------------------------------------------------------------------------------------------------ timing
def _cpu() -> float:
    """CPU seconds (user + system) of this process and of its terminated, reaped children."""
    s, c = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return s.ru_utime + s.ru_stime + c.ru_utime + c.ru_stime


def _sync(dev: torch.device) -> None:
    if dev.type == "cuda":
        torch.cuda.synchronize(dev)


def _params(out: Path, sid: str) -> torch.Tensor:
    return torch.load(out / "subjects" / sid / "checkpoint.pt", weights_only=True)["params"].double()


def time_batch(cfg: Path, out: Path, name: str, overrides: list[str]) -> dict:
    """One ``facemorph batch`` invocation end to end (the batch's Python API), timed."""
    c0, t0 = _cpu(), time.perf_counter()
    res = run_batch(cfg, [f"output={out}", *overrides], progress=False)
    wall, cpu = time.perf_counter() - t0, _cpu() - c0
    subs = res.state["subjects"]
    done = sum(v["status"] == "done" for v in subs.values())
    batched_rounds = 0
    for sid in subs:
        p = out / "subjects" / sid / "metrics.jsonl"
        if p.is_file():
            batched_rounds += sum(json.loads(ln).get("batch_size", 1) > 1 for ln in p.read_text().splitlines() if ln)
    return {
        "name": name,
        "overrides": overrides,
        "exit_code": res.exit_code,
        "done": done,
        "wall_s": wall,
        "cpu_s": cpu,
        "cpu_per_wall": cpu / wall,
        "subjects_per_min": 60.0 * done / wall,
        "subject_rounds_in_batched_fits": batched_rounds,
        "mean_subject_time_s": sum(v.get("time_s", 0.0) for v in subs.values()) / max(len(subs), 1),
    }


def cli_part(cfg: Path, root: Path, S: int, fitted: list[torch.Tensor]) -> dict:
    """Every batch configuration; ``fitted``: each subject's parameters from ``fit_surface`` in this process."""
    configs = [("local workers=1", ["workers=1", "threads=1", "batched=0"]),
               ("local workers=2", ["workers=2", "threads=1", "batched=0"])]
    for B in sorted({S // 2, S}):
        if B > 1:
            configs.append((f"batched={B} workers=1", ["workers=1", "threads=1", f"batched={B}"]))
    rows, outs = [], []
    for i, (name, ov) in enumerate(configs):
        out = root / f"out{i}"
        if out.exists():  # a kept workdir: an old batch directory would make the batch skip its subjects
            shutil.rmtree(out)
        rows.append(time_batch(cfg, out, name, ov))
        outs.append(out)
    sids = [f"s{k + 1:02d}" for k in range(S)]
    ref = {sid: _params(outs[0], sid) for sid in sids}
    for row, out in zip(rows, outs):
        row["max_abs_param_diff_mm"] = max(float((_params(out, sid) - ref[sid]).abs().max()) for sid in sids)
    # The reference against fit_surface in this process on the same scans with the batch's fit options.
    d = max(float((p - ref[sid]).abs().max()) for sid, p in zip(sids, fitted))
    return {
        "configs": rows,
        "max_abs_param_diff_mm": max(r["max_abs_param_diff_mm"] for r in rows),
        "reference_vs_fit_surface_max_abs_diff_mm": d,
    }


def fit_part(host, points: list[torch.Tensor], fit_opts, dev: torch.device) -> tuple[list[torch.Tensor], dict]:
    S = len(points)
    pts = [p.to(dev) for p in points]
    fit_surface(host, pts[0], fit_opts, device=dev)  # warm-up (first-call costs, CUDA context, caches)
    singles, times = [], []
    for p in pts:
        _sync(dev)
        t = time.perf_counter()
        r = fit_surface(host, p, fit_opts, device=dev)
        _sync(dev)
        times.append(time.perf_counter() - t)
        singles.append(r)
    rows = []
    for B in [b for b in BATCH_SIZES if b <= S]:
        _sync(dev)
        t = time.perf_counter()
        res = fit_surfaces(host, pts[:B], fit_opts, device=dev)
        _sync(dev)
        tb = time.perf_counter() - t
        bad = [str(r) for r in res if isinstance(r, BaseException)]
        if bad:
            raise RuntimeError(f"batched fit of {B} subjects failed: {bad}")
        tl = sum(times[:B])
        diff = max(float((a.mesh.params - b.mesh.params).abs().max()) for a, b in zip(res, singles[:B]))
        rows.append({
            "B": B,
            "batched_s": tb,
            "loop_s": tl,
            "batched_subjects_per_min": 60.0 * B / tb,
            "loop_subjects_per_min": 60.0 * B / tl,
            "speedup": tl / tb,
            "rounds_batched": [r.metrics["iterations"] for r in res],
            "rounds_loop": [r.metrics["iterations"] for r in singles[:B]],
            "objective_calls_batched": max(r.metrics["evaluations"] for r in res),  # one call serves all B
            "objective_calls_loop": sum(r.metrics["evaluations"] for r in singles[:B]),
            "max_abs_param_diff_mm": diff,
        })
    fitted = [r.mesh.params.detach().cpu().double() for r in singles]
    worst = max(r["max_abs_param_diff_mm"] for r in rows)
    return fitted, {"single_fit_s": times, "rows": rows, "max_abs_param_diff_mm": worst}


def code_version() -> dict:
    """The commit of the imported facemorph and whether its tree had uncommitted changes (None outside git)."""
    import facemorph

    where = Path(facemorph.__file__).resolve().parent

    def git(*a):
        try:
            return subprocess.run(["git", *a], cwd=where, capture_output=True, text=True, timeout=10, check=True).stdout
        except (OSError, subprocess.SubprocessError):
            return None

    commit = git("rev-parse", "--short", "HEAD")
    dirty = git("status", "--porcelain", "--untracked-files=no", "--", ".")
    return {"facemorph": str(where), "commit": commit.strip() if commit else None,
            "dirty": None if dirty is None else bool(dirty.strip())}


def machine(dev: torch.device, load_start: float) -> dict:
    return {
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpus": os.cpu_count(),
        "load_1min_start": load_start,
        "load_1min_end": os.getloadavg()[0],
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "device": str(dev) if dev.type == "cpu" else torch.cuda.get_device_name(dev),
    }


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--subjects", type=int, default=8)
    ap.add_argument("--points", type=int, default=1000, help="scan points per subject")
    ap.add_argument("--shape", type=int, nargs=3, default=[6, 4, 1], help="shell elements per direction")
    ap.add_argument("--rounds", type=int, default=3, help="fit.max_outer (ICP rounds)")
    ap.add_argument("--max-inner", type=int, default=100, help="fit.max_inner (L-BFGS iterations per round)")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=1, help="torch threads of this process (the fit part)")
    ap.add_argument("--workdir", default=None, help="write the workspace here (default: a temporary folder)")
    ap.add_argument("--quick", action="store_true", help="tiny settings (the test): " + json.dumps(QUICK))
    args = ap.parse_args(argv)
    if args.quick:
        for k, v in QUICK.items():
            setattr(args, k, v)
    if args.subjects < 2:
        ap.error("--subjects must be >= 2")
    load_start = os.getloadavg()[0]
    torch.set_num_threads(args.threads)
    dev = torch.device(args.device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        ap.error("--device cuda: CUDA is not available here")
    with tempfile.TemporaryDirectory(prefix="bench-batch-") as tmp:
        root = Path(args.workdir) if args.workdir else Path(tmp)
        cfg = make_workspace(root / "ws", args.subjects, args.shape, args.points, args.rounds, args.max_inner,
                             args.device)
        fit_opts = load_run_config(load_batch_config(cfg)).fit  # exactly the batch's fit options
        host = read_ex(root / "ws" / "model" / "host.exf")
        scans = [root / "ws" / f"s{k + 1:02d}.ply" for k in range(args.subjects)]
        points = [torch.as_tensor(read_scan(p, units="mm").points, dtype=torch.float64) for p in scans]
        fitted, fit = fit_part(host, points, fit_opts, dev)
        cli = cli_part(cfg, root, args.subjects, fitted)
    out = {
        "bench": "batch",
        "machine": machine(dev, load_start),
        "code": code_version(),
        "settings": {"subjects": args.subjects, "points": args.points, "shape": list(args.shape),
                     "elements": host.n_elements, "parameters": host.n_params, "rounds": args.rounds,
                     "max_inner": args.max_inner, "tol": fit_opts.tol, "device": args.device, "dtype": "float64",
                     "batch_threads_per_worker": 1},
        "cli": cli,
        "fit": fit,
    }
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
