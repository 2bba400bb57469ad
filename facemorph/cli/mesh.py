"""``facemorph info``, ``convert``, ``example`` and ``synthetic``: one mesh in, a summary or a file out."""

from __future__ import annotations

import json
import logging
import math

from ..io.atomic import json_safe
from . import files
from .options import COUNT, LENGTH, number

log = logging.getLogger("facemorph")


def _fmt(x: float) -> str:
    return "n/a" if x is None or (isinstance(x, float) and not math.isfinite(x)) else f"{x:.6g}"


def format_info(d: dict, path: str | None = None, field: str | None = None) -> str:
    """The text of ``facemorph info`` from :meth:`HermiteMesh.describe`'s dictionary."""
    unit = "mm³" if d.get("measure", "volume") == "volume" else "mm²"
    lo, hi = d["bbox"]
    lines = []
    if path is not None:
        lines.append(f"{path}" + (f" (field {field})" if field else ""))
    lines += [
        f"  elements     {d['elements']}  ({d['basis']}, {d['dimension']}-D)",
        f"  nodes        {d['nodes']}",
        f"  parameters   {d['parameters']}",
        f"  {d.get('measure', 'volume'):<12} {_fmt(d['volume'])} {unit}",
        f"  min det J    {_fmt(d['min_jacobian'])}",
        "  bbox         [" + ", ".join(_fmt(v) for v in lo) + "] .. [" + ", ".join(_fmt(v) for v in hi) + "] mm",
        f"  markers      {d.get('markers', 0)}",
        f"  datapoints   {d.get('datapoints', 0)}",
        f"  groups       {len(d['groups'])}",
    ]
    if d["groups"]:
        w = max(len(k) for k in d["groups"])
        for name, s in d["groups"].items():
            lines.append(f"    {name:<{w}}  elements {s['elements']:>6}  faces {s['faces']:>6}  nodes {s['nodes']:>6}")
    return "\n".join(lines)


def _cmd_info(args) -> int:
    mesh = files.read(args.mesh, args.field)
    d = mesh.describe()
    if args.json:
        out = {"file": str(args.mesh), "field": args.field, **d}
        print(json.dumps(json_safe(out), indent=None, sort_keys=False, allow_nan=False))
    else:
        print(format_info(d, args.mesh, args.field))
    return 0


def _cmd_convert(args) -> int:
    files.check_output(args.output, what="OUT")
    mesh = files.read(args.input, args.field)
    out = files.write(mesh, args.output, args.field, args.group, args.resolution)
    log.info("wrote %s", out)
    print(f"wrote {out}")
    return 0


def _cmd_example(args) -> int:
    from ..mesh import builders
    from ..resources import check_memory, mesh_memory

    files.check_output(args.output)
    shape = tuple(args.shape) if args.shape else ((8, 6, 1) if args.kind == "shell" else (2, 2, 2))
    n = math.prod(shape)
    check_memory(mesh_memory(n), f"example {args.kind} --shape {' '.join(map(str, shape))} ({n:.4g} elements)",
                 "give a smaller --shape")
    if args.kind == "shell":
        mesh = builders.shell_mesh(shape)
    else:
        mesh = builders.box_mesh(shape, size=tuple(args.size))
    out = files.write(mesh, args.output, args.field)
    print(f"wrote {out} ({mesh.n_elements} elements, {mesh.n_nodes} nodes)")
    return 0


def _cmd_synthetic(args) -> int:
    """``facemorph synthetic``: a noisy skin scan of a known, exactly volume-preserving deformation."""
    from ..io.points import write_points
    from ..mesh.synthetic import make_case

    files.check_output(args.output, (".npy", ".csv"))
    mesh = files.read(args.mesh, args.field)
    case = make_case(args.case, mesh=mesh, n_points=args.points, noise=args.noise, seed=args.seed, skin=args.group)
    out = write_points(case.points.numpy(), args.output)
    print(f"wrote {out}: {args.points} points of the '{args.case}' deformation of group '{args.group}', "
          f"noise {args.noise} mm")
    return 0


def add_info(sub, common) -> None:
    q = sub.add_parser("info", parents=[common], help="summarise a mesh file", description="Summarise a mesh file: "
                       "elements, nodes, parameters, basis, groups, volume, minimum det J, bounding box.")
    q.add_argument("mesh", help="mesh file (.exf, .ex, legacy .exnode/.exelem)")
    q.add_argument("--field", default="coordinates", help="coordinate field (default: coordinates)")
    q.add_argument("--json", action="store_true", help="print one JSON object")
    q.set_defaults(func=_cmd_info)


def add_convert(sub, common) -> None:
    q = sub.add_parser("convert", parents=[common], help="convert a mesh file", description="Convert a mesh: "
                       "EX -> EX (.exf), legacy .exnode/.exelem -> .exf, EX -> .vtu (volume) or .vtp/.ply/.obj/.stl "
                       "(surface of --group, or the external faces).")
    q.add_argument("input", help="input mesh file")
    q.add_argument("output", help="output file; the format follows the suffix")
    q.add_argument("--field", default="coordinates", help="coordinate field (default: coordinates)")
    q.add_argument("--group", default=None, help="face group for surfaces, element group for .vtu")
    q.add_argument("--resolution", type=COUNT, default=None,
                   help="subdivisions per element side (default: 2 for .vtu, 4 for surfaces)")
    q.set_defaults(func=_cmd_convert)


def add_example(sub, common) -> None:
    q = sub.add_parser("example", parents=[common], help="write an example mesh",
                       description="Write an example tricubic Hermite mesh built in code.")
    q.add_argument("kind", choices=["shell", "box"], help="shell: a face-like thick spherical patch; box: a box")
    q.add_argument("-o", "--output", required=True, help="output file (.exf, or any convert output format)")
    q.add_argument("--shape", type=COUNT, nargs=3, metavar="N", help="elements per direction")
    q.add_argument("--size", type=LENGTH, nargs=3, metavar="MM", default=(1.0, 1.0, 1.0), help="box size in mm")
    q.add_argument("--field", default="coordinates", help="coordinate field name (default: coordinates)")
    q.set_defaults(func=_cmd_example)


def add_synthetic(sub, common) -> None:
    q = sub.add_parser("synthetic", parents=[common], help="make a synthetic skin scan of a known deformation",
                       description="Sample a face group of MESH area-uniformly after a known, exactly volume-"
                       "preserving deformation (sag: prone-gravity-like; cheek: a puffing cheek), with Gaussian noise.")
    q.add_argument("case", choices=["sag", "cheek"], help="the deformation")
    q.add_argument("mesh", help="reference mesh (.exf) with the face group and a 'deep' group")
    q.add_argument("-o", "--output", required=True, help="points (.npy or .csv)")
    q.add_argument("--group", default="skin", help="face group to sample (default: skin)")
    q.add_argument("--points", type=COUNT, default=5000, help="number of points (default 5000)")
    q.add_argument("--noise", type=number(float, 0.0), default=0.2, help="Gaussian noise in mm (default 0.2)")
    q.add_argument("--seed", type=int, default=0, help="random seed")
    q.add_argument("--field", default="coordinates", help="coordinate field (default: coordinates)")
    q.set_defaults(func=_cmd_synthetic)
