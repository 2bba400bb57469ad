"""Throughput of mesh evaluation and volume, with gradients, against a precomputed-basis-matrix bound.

Prints ONE JSON line. For each point count: points/s for x (value) and for x with its three first
ξ-derivatives, forward + backward w.r.t. the parameters, through ``HermiteMesh.evaluate`` (basis rebuilt
every call, element DOF gather, batched matmul); and the bound: the same contraction done with a
precomputed sparse basis matrix ``A`` (``A @ u`` forward, ``Aᵀ @ g`` backward, built once outside the
timing). Also volume + gradient of the whole mesh (elements/s).

    python bench/eval.py [--points 100000 1000000] [--shape 16 12 2] [--device cpu] [--repeat 3]
"""

from __future__ import annotations

import argparse
import json
import platform

import torch
from _common import best_time

from facemorph.mesh.builders import shell_mesh


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, nargs="+", default=[100_000, 1_000_000])
    ap.add_argument("--shape", type=int, nargs=3, default=[16, 12, 2])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--dtype", default="float64", choices=["float64", "float32"])
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    dtype = getattr(torch, args.dtype)
    dev = torch.device(args.device)
    mesh = shell_mesh(tuple(args.shape), dtype=dtype, device=dev)
    u = mesh.params.clone().requires_grad_(True)
    first = [(0, 0, 0), (1, 0, 0), (0, 1, 0), (0, 0, 1)]
    out = {
        "bench": "eval",
        "device": str(dev) if dev.type == "cpu" else torch.cuda.get_device_name(dev),
        "machine": f"{platform.machine()} {torch.get_num_threads()} threads",
        "torch": torch.__version__,
        "dtype": args.dtype,
        "elements": mesh.n_elements,
        "parameters": mesh.n_params,
        "results": [],
    }
    g = torch.Generator(device=dev).manual_seed(0)
    for n in args.points:
        el = torch.randint(0, mesh.n_elements, (n,), generator=g, device=dev)
        xi = torch.rand(n, 3, generator=g, dtype=dtype, device=dev)
        row = {"points": n}
        for name, derivs in (("x", None), ("x_dx", first)):
            def run(derivs=derivs):
                u.grad = None
                y = mesh.evaluate(el, xi, derivs, params=u)
                y.sum().backward()

            row[f"{name}_points_per_s"] = n / best_time(run, args.repeat)
            # The bound, built in blocks of 1e5 points (a 1e6-point matrix with derivatives would need more
            # memory than this machine has); its time is the sum over the blocks.
            p = mesh.params.detach()
            t_bound = 0.0
            for s in range(0, n, 100_000):
                A = mesh.basis_matrix(el[s : s + 100_000], xi[s : s + 100_000], derivs)
                At = A.to_sparse_coo().t().coalesce().to_sparse_csr()
                ones = torch.ones(A.shape[0], 3, dtype=dtype, device=dev)

                def bound(A=A, At=At, ones=ones):
                    return A @ p, At @ ones

                t_bound += best_time(bound, args.repeat)
                del A, At, ones
            row[f"{name}_bound_points_per_s"] = n / t_bound
            row[f"{name}_ratio_to_bound"] = row[f"{name}_points_per_s"] / row[f"{name}_bound_points_per_s"]
        out["results"].append(row)

    def vol():
        u.grad = None
        mesh.volume(params=u).backward()

    t = best_time(vol, args.repeat)
    out["volume_grad_elements_per_s"] = mesh.n_elements / t
    out["volume_grad_s"] = t
    print(json.dumps(out))


if __name__ == "__main__":
    main()
