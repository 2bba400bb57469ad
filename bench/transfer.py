"""Throughput of host-mesh transfer: embedding slave nodes once, then carrying them into deformed hosts.

Prints ONE JSON line. The host is a face-like thick shell (``shell_mesh``); the slave is a tricubic
"muscle" inside it (a structured mesh of a thinner shell patch, ``--slave`` elements per direction, 8 value
labels per node). Reported, in slave nodes per second:

- ``embed``: :func:`facemorph.hostmesh.embed` end to end: the search for (e, ξ) of every slave node
  (``facemorph.fit.projection.embed_points``) plus building the transfer matrix (also timed on its own with
  known coordinates: ``build``);
- ``transfer_direct``: the non-matrix path (host ξ-derivatives to third order at the nodes, ∇φ, ∇²φ, ∇³φ,
  X-space chain rule);
- ``transfer_matrix``: the precomputed sparse matrix, ``slave_params = T @ host_params``, forward only and
  forward + backward w.r.t. the host parameters, and for a batch of ``--batch`` subjects.

    python bench/transfer.py [--slave 21 21 21] [--host 8 6 1] [--batch 8] [--repeat 3] [--device cpu]
"""

from __future__ import annotations

import argparse
import json
import platform

import torch
from _common import best_time

from facemorph.hostmesh import embed
from facemorph.mesh.builders import shell_map, shell_mesh, structured_mesh


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--slave", type=int, nargs=3, default=[21, 21, 21], help="slave elements per direction")
    ap.add_argument("--host", type=int, nargs=3, default=[8, 6, 1], help="host elements per direction")
    ap.add_argument("--batch", type=int, default=8, help="subjects in the batched transfer")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--device", default="cpu")
    args = ap.parse_args()
    dev = torch.device(args.device)
    dt = torch.float64
    host = shell_mesh(tuple(args.host), dtype=dt, device=dev)
    # A muscle-like slave well inside the shell (radii 88..97 mm of the host's 85..100 mm).
    slave = structured_mesh(
        shell_map(radius=97.0, thickness=9.0, azimuth=(-0.8, 0.8), elevation=(-0.5, 0.5)), tuple(args.slave), dtype=dt, device=dev
    )
    n_nodes = slave.n_nodes
    # A deformed host: smooth bulge of the host's own nodal parameters (any params of the same topology do).
    g = torch.Generator(device=dev).manual_seed(0)
    moved = host.with_params(host.params * (1 + 0.02 * torch.rand(host.params.shape, generator=g, dtype=dt, device=dev)))

    holder = {}

    def do_embed():
        holder["emb"] = embed(host, slave)

    t_embed = best_time(do_embed, 1)
    emb = holder["emb"]
    t_build = best_time(lambda: embed(host, slave, elements=emb.elements, xi=emb.xi), args.repeat)
    t_direct = best_time(lambda: emb.transfer_params(moved, "direct"), args.repeat)
    t_matrix = best_time(lambda: emb.transfer_params(moved), args.repeat)
    u = moved.params.clone().requires_grad_(True)

    def fwd_bwd():
        u.grad = None
        emb.transfer_params(u).square().sum().backward()

    t_matrix_grad = best_time(fwd_bwd, args.repeat)
    ub = moved.params.expand(args.batch, *moved.params.shape).contiguous()
    t_batch = best_time(lambda: emb.transfer_params(ub), args.repeat)
    err = float((emb.transfer_params(moved) - emb.transfer_params(moved, "direct")).abs().max())
    out = {
        "bench": "transfer",
        "device": str(dev) if dev.type == "cpu" else torch.cuda.get_device_name(dev),
        "machine": f"{platform.machine()} {torch.get_num_threads()} threads",
        "torch": torch.__version__,
        "dtype": "float64",
        "host_elements": host.n_elements,
        "host_params": host.n_params,
        "slave_nodes": n_nodes,
        "slave_params": slave.n_params,
        "matrix_nnz": int(emb.matrix._nnz()),
        "embed_nodes_per_s": n_nodes / t_embed,
        "embed_s": t_embed,
        "build_nodes_per_s": n_nodes / t_build,
        "transfer_direct_nodes_per_s": n_nodes / t_direct,
        "transfer_matrix_nodes_per_s": n_nodes / t_matrix,
        "transfer_matrix_grad_nodes_per_s": n_nodes / t_matrix_grad,
        "transfer_matrix_batch": args.batch,
        "transfer_matrix_batch_nodes_per_s": args.batch * n_nodes / t_batch,
        "matrix_vs_direct_max_abs_diff_mm": err,
    }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
