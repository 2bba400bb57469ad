"""Throughput of closest-point projection onto the shell's skin group and of embedding points in the host.

Prints ONE JSON line: points/s for ``project_to_faces`` with 10⁴ and 10⁵ points within ±5 mm of the skin
of ``shell_mesh()`` (8 × 6 × 1 tricubic elements, 48 skin faces; 5 % of the points lie beyond the patch's
sides), and for ``embed_points`` with 10⁴ points inside ``shell_mesh((8, 6, 2))``. Best of ``--repeat``
timed runs after one warm-up, with that run's process CPU time and the load average, because the CPUs may
be shared (with 2 threads on 2 free cores, CPU time is about twice the wall time).

    python bench/projection.py [--repeat 2] [--device cpu] [--threads 1]

The default is one intra-op thread: the work is many small batched ops, and on shared (oversubscribed)
cores torch's thread pool then spends more time synchronising than computing (measured here: 2 threads on
2 busy cores ran ~10x slower than 1). Pass ``--threads 0`` for torch's default.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import torch

from facemorph.fit.projection import embed_points, project_to_faces
from facemorph.mesh.builders import shell_map, shell_mesh


def _best(fn, repeat: int, device: torch.device) -> tuple[float, float]:
    """Best wall time and the process CPU time of that run (the CPU time is robust to shared cores)."""
    fn()  # warm-up
    ts = []
    for _ in range(repeat):
        if device.type == "cuda":
            torch.cuda.synchronize()
        t, c = time.perf_counter(), time.process_time()
        fn()
        if device.type == "cuda":
            torch.cuda.synchronize()
        ts.append((time.perf_counter() - t, time.process_time() - c))
    return min(ts)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=1, help="intra-op threads (0: torch's default)")
    a = ap.parse_args()
    if a.threads:
        torch.set_num_threads(a.threads)
    dev = torch.device(a.device)
    g = torch.Generator().manual_seed(0)
    skin = shell_mesh(device=dev)
    phi = shell_map()
    out: dict = {
        "bench": "projection",
        "torch": torch.__version__,
        "device": str(dev),
        "threads": torch.get_num_threads(),
        "cpu": platform.processor() or platform.machine(),
        "loadavg_1min": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
        "mesh": {"project": "shell_mesh() skin, 48 faces", "embed": "shell_mesh((8, 6, 2)), 96 elements"},
    }
    for n in (10_000, 100_000):
        s = torch.rand(n, 3, generator=g, dtype=torch.float64) * 1.1 - 0.05
        s[:, 2] = 1 + (torch.rand(n, generator=g, dtype=torch.float64) - 0.5) * (10.0 / 15.0)
        pts = phi(s).to(dev)
        t, c = _best(lambda: project_to_faces(skin, pts, "skin"), a.repeat, dev)
        out[f"project_{n}_points_per_s"] = round(n / t)
        out[f"project_{n}_s"] = round(t, 4)
        out[f"project_{n}_cpu_s"] = round(c, 4)
    host = shell_mesh((8, 6, 2), device=dev)
    n = 10_000
    el = torch.randint(0, host.n_elements, (n,), generator=g).to(dev)
    xi = torch.rand(n, 3, generator=g, dtype=torch.float64).to(dev)
    X = host.evaluate(el, xi)
    t, c = _best(lambda: embed_points(host, X), a.repeat, dev)
    out[f"embed_{n}_points_per_s"] = round(n / t)
    out[f"embed_{n}_s"] = round(t, 4)
    out[f"embed_{n}_cpu_s"] = round(c, 4)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
