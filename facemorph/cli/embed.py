"""``facemorph embed``: carry a host's deformation into slave meshes, point sets and triangle meshes."""

from __future__ import annotations

import os
from pathlib import Path

from ..errors import FacemorphError, FileFormatError, InvertedElementError
from . import files

_SLAVE_MESH = (".ply", ".obj", ".stl", ".off")
_SLAVE_POINTS = (".csv", ".npy", ".xyz")


def _targets(slaves, outdir: Path) -> dict[Path, Path]:
    """Each slave's output file; an error, before any work, when two would be written to the same file."""
    targets = {Path(sp): _embed_target(Path(sp), outdir) for sp in slaves}
    by_target: dict[str, list[str]] = {}
    for sp, t in targets.items():
        by_target.setdefault(os.path.normcase(str(t)).casefold(), []).append(str(sp))
    clash = [v for v in by_target.values() if len(v) > 1]
    if clash:  # found before any work: one output would silently replace another
        a = clash[0]
        raise FacemorphError(f"slaves {', '.join(a)} would all be written to {targets[Path(a[0])]}: the outputs take the "
                             "slaves' file names, so rename one (or embed them into separate -o folders)")
    return targets


def _cmd_embed(args) -> int:
    """``facemorph embed``: carry a host's deformation into slave meshes / point sets / triangle meshes."""
    outdir = Path(args.output)
    if outdir.exists() and not outdir.is_dir():
        raise FacemorphError(f"-o {outdir}: is a file; embed writes into a folder")
    files.check_parents(outdir, f"-o {outdir}")
    targets = _targets(args.slaves, outdir)
    ref = files.read(args.host_ref, args.field)
    dfm = files.read(args.host_deformed, args.field)
    for mesh, path, what in ((ref, args.host_ref, "--host-ref"), (dfm, args.host_deformed, "--host-deformed")):
        try:
            mesh.check_inverted()
        except InvertedElementError as exc:
            raise InvertedElementError(f"{what} {path}: {exc} (an inverted host cannot carry slaves)",
                                       exc.elements) from None
    ref.check_same_topology(dfm, f"--host-ref {args.host_ref} and --host-deformed {args.host_deformed}")
    outdir.mkdir(parents=True, exist_ok=True)
    from ..threads import limited, resolve

    with limited(resolve(args.threads, 3 * ref.n_params)):
        for slave_path, target in targets.items():
            _embed_one(args, ref, dfm, slave_path, target)
    return 0


def _embed_target(sp: Path, outdir: Path) -> Path:
    """Where ``facemorph embed`` writes slave ``sp``: OUTDIR/<its name> (EX meshes as .exf, .xyz points as .csv)."""
    from ..io import EX_SUFFIXES

    suffix = sp.suffix.lower()
    target = outdir / sp.name
    if suffix in EX_SUFFIXES or suffix in (".exnode", ".exelem"):
        return target if suffix in files.EX_OUT else target.with_suffix(".exf")
    if suffix in _SLAVE_MESH:
        return target
    if suffix in _SLAVE_POINTS:
        return target.with_suffix(".csv") if suffix == ".xyz" else target
    raise FileFormatError(sp, None, "slaves must be EX meshes, .ply/.obj/.stl/.off surfaces or .csv/.npy/.xyz points")


def _embed_surface(args, ref, dfm, sp: Path, target: Path) -> None:
    """A triangle-mesh slave (.ply/.obj/.stl/.off): its vertices are carried, its faces kept."""
    import numpy as np
    import torch
    import trimesh

    from ..hostmesh import embed
    from ..io.atomic import atomic_write

    suffix = sp.suffix.lower()
    try:
        tm = trimesh.load(str(sp), force="mesh", process=False)
        assert isinstance(tm, trimesh.Trimesh)  # force="mesh" gives one (a failure is reported as unreadable below)
        verts = torch.as_tensor(np.asarray(tm.vertices, dtype=np.float64).reshape(-1, 3))
        faces = np.asarray(tm.faces, dtype=np.int64).reshape(-1, 3)
    except Exception as exc:  # noqa: BLE001 - trimesh raises anything on a malformed file
        raise FileFormatError(sp, None, f"not a readable {suffix[1:].upper()} surface ({type(exc).__name__}: "
                                        f"{exc})") from None
    if len(verts) == 0 or len(faces) == 0:
        raise FileFormatError(sp, None, "no triangles: a surface slave needs vertices and faces")
    if not bool(torch.isfinite(verts).all()):
        raise FileFormatError(sp, None, "vertices with NaN or infinite coordinates")
    moved = embed(ref, (verts, faces), outside=args.outside).transfer(dfm)
    out_tm = trimesh.Trimesh(moved.vertices.detach().numpy(), faces, process=False)
    atomic_write(target, lambda tmp: out_tm.export(tmp, file_type=suffix[1:]))


def _embed_one(args, ref, dfm, sp: Path, target: Path) -> None:
    """One slave of ``facemorph embed``: read, embed in ``ref``, carry to ``dfm``, write to ``target``."""
    import torch

    from ..hostmesh import embed
    from ..io import EX_SUFFIXES
    from ..io.points import read_points, write_points

    suffix = sp.suffix.lower()
    if suffix in EX_SUFFIXES or suffix in (".exnode", ".exelem"):
        slave = files.read(str(sp), args.field)
        moved = embed(ref, slave, outside=args.outside).transfer(dfm)
        files.write(moved, str(target), args.field)
    elif suffix in _SLAVE_MESH:
        _embed_surface(args, ref, dfm, sp, target)
    else:
        pts, _ = read_points(sp)
        moved = embed(ref, torch.as_tensor(pts), outside=args.outside).transfer(dfm)
        write_points(moved.detach().numpy(), target)
    print(f"wrote {target}")


def add_embed(sub, common) -> None:
    q = sub.add_parser("embed", parents=[common], help="carry a host's deformation into embedded meshes/points",
                       description="Embed each SLAVE in the reference host (material coordinates found once) and "
                       "transfer it to the deformed host: EX meshes (positions and all nodal derivatives), "
                       ".ply/.obj/.stl surfaces and .csv/.npy points. Outputs go to OUTDIR with the slaves' names.")
    q.add_argument("slaves", nargs="+", metavar="SLAVE", help="slave files")
    q.add_argument("--host-ref", required=True, help="reference host mesh (.exf)")
    q.add_argument("--host-deformed", required=True, help="deformed host mesh, same topology (.exf)")
    q.add_argument("-o", "--output", required=True, metavar="OUTDIR", help="output folder")
    q.add_argument("--outside", default="error", choices=["error", "nearest", "extrapolate"],
                   help="slave points outside the host: error (default), nearest boundary point, or extrapolate")
    q.add_argument("--field", default="coordinates", help="coordinate field (default: coordinates)")
    q.add_argument("--threads", default="auto", metavar="N|auto", help="torch and BLAS threads (default auto)")
    q.set_defaults(func=_cmd_embed)
