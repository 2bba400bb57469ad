"""The ``facemorph`` command line.

    facemorph info MESH [--field NAME] [--json]
    facemorph convert IN OUT [--field NAME] [--group NAME] [--resolution N]
    facemorph example {shell,box} -o OUT [--shape N N N]
    facemorph fit-surface MESH POINTS --group NAME -o OUT.exf [--json] [key=value ...]
    facemorph synthetic {sag,cheek} MESH -o POINTS.npy [--points N] [--noise MM]
    facemorph embed --host-ref A.exf --host-deformed B.exf SLAVE... -o OUTDIR
    facemorph register --scan S --scan-landmarks L --model M --model-landmarks LM -o T.json
    facemorph batch CONFIG [key=value ...] [--dry-run] [-q | -v]
    facemorph population make OUT [--subjects N] [--seed S] [--max-points M] [--corrupt ID ...]
    facemorph population summarize BATCH_OUTPUT_DIR [-o DIR] [--modes K] [--no-figure]

Exit codes: 0 success; 3 a fit that failed (diverged, inverted elements); 2 a usage error or bad input (a missing or malformed file, an inconsistent mesh,
an unknown group: one line on stderr, the traceback only with ``--verbose``); 1 an internal failure.

``facemorph batch`` (one run per subject of a manifest, :mod:`facemorph.batch`) exits with 0 when every subject
is done; 4 partial (some done, some failed); 5 none done; 2 a bad batch config or manifest (nothing is run);
130 interrupted by Ctrl-C or SIGTERM (the running subjects are marked interrupted; a rerun completes them).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import sys
import traceback
from pathlib import Path
from typing import Sequence

from . import __version__
from .errors import FacemorphError, FileFormatError, InvertedElementError
from .io.atomic import json_safe

__all__ = ["main", "build_parser"]

log = logging.getLogger("facemorph")

#: Input- or environment-caused errors: exit code 2 with a one-line message (any OSError: a missing file, a
#: folder in the way, no permission, a full disk).
_USER_ERRORS = (FacemorphError, OSError)

_EX_OUT = (".exf", ".ex")


def _read(path: str, field: str):
    from .io import read_mesh

    return read_mesh(path, field=field)


def _write(mesh, out: str, field: str, group: str | None = None, resolution: int | None = None) -> Path:
    """Write ``mesh`` to ``out`` by suffix: EX (``.exf``, ``.ex``) or an export format (``.vtu``, ...)."""
    from .io.meshes import EXPORT_FORMATS, export

    p = Path(out)
    suffix = p.suffix.lower()
    if suffix in _EX_OUT:
        if group is not None or resolution is not None:
            raise FileFormatError(p, None, "--group and --resolution apply to .vtu/.vtp/.ply/.obj/.stl output, not EX")
        from .io.exformat import write_ex

        write_ex(mesh, p, field=field)  # atomic itself (temp file + os.replace)
        return p
    if suffix in EXPORT_FORMATS:
        return export(mesh, p, group=group, resolution=resolution)
    raise FileFormatError(
        p, None, f"unsupported output format {suffix!r}; use one of {', '.join(_EX_OUT + EXPORT_FORMATS)}"
    )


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
    mesh = _read(args.mesh, args.field)
    d = mesh.describe()
    if args.json:
        out = {"file": str(args.mesh), "field": args.field, **d}
        print(json.dumps(json_safe(out), indent=None, sort_keys=False, allow_nan=False))
    else:
        print(format_info(d, args.mesh, args.field))
    return 0


def _cmd_convert(args) -> int:
    _check_output(args.output, what="OUT")
    mesh = _read(args.input, args.field)
    out = _write(mesh, args.output, args.field, args.group, args.resolution)
    log.info("wrote %s", out)
    print(f"wrote {out}")
    return 0


def _cmd_example(args) -> int:
    from . import builders
    from .resources import check_memory, mesh_memory

    _check_output(args.output)
    shape = tuple(args.shape) if args.shape else ((8, 6, 1) if args.kind == "shell" else (2, 2, 2))
    n = math.prod(shape)
    check_memory(mesh_memory(n), f"example {args.kind} --shape {' '.join(map(str, shape))} ({n:.4g} elements)",
                 "give a smaller --shape")
    if args.kind == "shell":
        mesh = builders.shell_mesh(shape)
    else:
        mesh = builders.box_mesh(shape, size=tuple(args.size))
    out = _write(mesh, args.output, args.field)
    print(f"wrote {out} ({mesh.n_elements} elements, {mesh.n_nodes} nodes)")
    return 0


def _cmd_register(args) -> int:
    """``facemorph register``: scan + landmarks -> a scan -> model similarity in JSON (and the moved scan)."""
    from .io import EX_SUFFIXES, read_mesh
    from .io.landmarks import read_landmarks, read_model_landmarks, read_name_map
    from .io.scans import read_scan, write_scan
    from .registration import RegistrationOptions, register

    from .io.scans import SCAN_SUFFIXES

    _check_output(args.output, (".json",))
    if args.apply:
        _check_output(args.apply, SCAN_SUFFIXES, what="--apply")
    scan = read_scan(args.scan, units=args.units)
    scan_lms = read_landmarks(args.scan_landmarks, scale=scan.scale)  # in the scan file's units
    if Path(args.model).suffix.lower() in EX_SUFFIXES:
        model = read_mesh(args.model)
        model_lms = read_model_landmarks(args.model_landmarks or "markers", mesh=model)
    else:
        if not args.model_landmarks:
            raise FileFormatError(args.model, None, "a surface model needs --model-landmarks")
        model = read_scan(args.model, units=args.model_units)
        model_lms = read_model_landmarks(args.model_landmarks)
        model_lms = {k: v * model.scale for k, v in model_lms.items()}
    options = RegistrationOptions(
        scale=args.scale, robust=args.robust, threshold=args.threshold, icp=args.icp,
        icp_max_distance=args.icp_distance, icp_kernel=args.icp_kernel, icp_region=tuple(args.icp_region or ()),
        icp_region_radius=args.icp_radius, surface_group=args.group,
    )
    mapping = read_name_map(args.map) if args.map else None
    T = register(scan, scan_lms, model_lms, model=model, mapping=mapping, options=options)
    T.to_json(args.output)
    log.info("%r", T)
    print(f"wrote {args.output}: scale {T.scale:.6g}, rotation {T.angle_deg:.4g} deg, landmark RMS "
          f"{T.landmark_rms:.4g} mm over {len(T.names) - len(T.rejected)} landmarks"
          + (f", rejected {', '.join(T.rejected)}" if T.rejected else "")
          + (f", ICP fitness {T.icp_fitness:.3g} rmse {T.icp_rmse:.3g} mm" if T.icp_fitness is not None else ""))
    if args.apply:
        out = write_scan(T.apply_scan(scan), args.apply)  # atomic
        print(f"wrote {out}")
    return 0


def _fit_surface_landmarks(args, mesh, group: str, data_markers: dict):
    """The landmarks of ``facemorph fit-surface``: the scan's (``--landmarks`` FILE, else the markers of an EX
    data-point file) matched by name to the model's (``--model-landmarks`` FILE, projected onto the group,
    else the model's EX markers, material points as they are). None when either side has none."""
    import numpy as np
    import torch

    from .fit import Landmarks
    from .io.landmarks import read_landmarks, read_model_landmarks
    from .projection import project_to_faces

    scan = read_landmarks(args.landmarks) if args.landmarks else dict(data_markers)
    if not scan:
        return None
    src = args.landmarks or args.points
    if args.model_landmarks:
        model = read_model_landmarks(args.model_landmarks, mesh=mesh)
        mat = None
    elif mesh.markers:
        model = None
        mat = {m.name: (m.element, np.asarray(m.xi, dtype=np.float64)) for m in mesh.markers}
    else:
        log.warning("%s: %d landmarks, but the model has no markers (and no --model-landmarks): not used", src, len(scan))
        return None
    known = set(model or mat)
    names = [n for n in scan if n in known]
    unmatched = [n for n in scan if n not in known]
    if not names:
        raise FileFormatError(src, None, f"none of its {len(scan)} landmark names ({', '.join(list(scan)[:8])}) match the "
                                         f"model's ({', '.join(sorted(known)[:8])})")
    if unmatched:
        log.warning("%s: landmarks without a model counterpart, left out: %s", src, ", ".join(unmatched))
    targets = torch.as_tensor(np.stack([scan[n] for n in names]), dtype=torch.float64)
    if mat is not None:
        el = torch.as_tensor([mat[n][0] for n in names])
        xi = torch.as_tensor(np.stack([mat[n][1] for n in names]), dtype=torch.float64)
    else:
        pr = project_to_faces(mesh, torch.as_tensor(np.stack([model[n] for n in names]), dtype=torch.float64),
                              group=group)
        el, xi = pr.elements, pr.xi
    return Landmarks(el, xi, targets, tuple(names))


def _read_fit_points(path: str):
    """Points, normals and named markers of a fit-surface data file (an EX data-point file, or any point file)."""
    from .io import EX_SUFFIXES
    from .io.points import read_points

    if Path(path).suffix.lower() in EX_SUFFIXES:
        from .io.exformat import read_datapoints

        d = read_datapoints(path)
        if len(d.points) == 0:
            raise FileFormatError(path, None, "the data file holds markers only, no data points to fit")
        return d.points, None, d.markers
    pts, normals = read_points(path)
    return pts, normals, {}


def _cmd_fit_surface(args) -> int:
    """``facemorph fit-surface``: fit a mesh's face group to points, write the fitted mesh."""
    import torch

    from .config import apply_overrides, parse_overrides
    from .fit import FitError, FitOptions, fit_surface
    from .threads import resolve

    overrides = parse_overrides(args.overrides)
    if args.group is not None:
        overrides["group"] = args.group
    options = apply_overrides(FitOptions(), overrides, where="command line")
    resolve(args.threads)  # a bad --threads is an error before any work
    _check_output(args.output)
    mesh = _read(args.mesh, args.field)
    pts, normals, markers = _read_fit_points(args.points)
    if args.max_points is not None and len(pts) > args.max_points:
        import numpy as np

        keep = np.sort(np.random.default_rng(0).choice(len(pts), args.max_points, replace=False))
        log.warning("%s: %d points, fitting a random subset of %d (--max-points)", args.points, len(pts), len(keep))
        print(f"facemorph: {args.points}: {len(pts)} points; fitting a random subset of {len(keep)} (--max-points)",
              file=sys.stderr)
        pts, normals = pts[keep], None if normals is None else normals[keep]
    _check_fit_memory(args.points, len(pts))
    landmarks = _fit_surface_landmarks(args, mesh, options.group, markers)
    bar = None
    if not args.quiet and sys.stderr.isatty():
        from tqdm import tqdm

        bar = tqdm(total=options.max_outer, desc="fit", unit="round", file=sys.stderr, leave=False)

    def progress(rec: dict) -> None:
        log.info("round %d: data RMS %.4g mm, volume %+.4f %%", rec["iteration"], rec["rms"], rec["volume_change_percent"])
        if bar is not None:
            bar.set_postfix(rms=f"{rec['rms']:.4g}", dV=f"{rec['volume_change_percent']:+.3g}%")
            bar.update(1)

    try:
        result = fit_surface(
            mesh, torch.as_tensor(pts), options, normals=None if normals is None else torch.as_tensor(normals),
            landmarks=landmarks, callback=progress, threads=args.threads,
        )
    except FitError as exc:  # exit 3, naming what was fitted
        raise FitError(f"fitting {args.points} to {args.mesh}: {exc}", exc.history, exc.elements, exc.mesh) from exc
    except FacemorphError as exc:  # the data against the mesh (units, frame, no usable point): name both files
        raise FacemorphError(f"fitting {args.points} to {args.mesh}: {exc}") from exc
    finally:
        if bar is not None:
            bar.close()
    out = _write(result.mesh, args.output, args.field)
    m = result.metrics
    if args.json:
        print(json.dumps(json_safe({"output": str(out), **m}), allow_nan=False))
    else:
        lm = m.get("landmarks")
        print(
            f"wrote {out}: data RMS {m['rms_initial']:.4g} -> {m['rms_final']:.4g} mm (max {m['max_final']:.4g}), "
            f"volume change {m['volume_change_percent']:+.4f} %, min det J {m['min_jacobian']:.4g}, "
            f"{m['iterations']} rounds ({'converged: ' + m['stop_reason'] if m['converged'] else 'not converged'}), "
            f"{m['time_s']:.2f} s"
            + (f"; landmarks {lm['rms_before']:.3g} -> {lm['rms_after']:.3g} mm RMS ({len(lm['names'])})" if lm else "")
        )
    return 0


def _check_fit_memory(points: str, n: int) -> None:
    """A fit of ``n`` points from file ``points`` fits in the memory this machine has (checked before the fit),
    else a :class:`~facemorph.resources.ResourceError` saying how many points --max-points could keep."""
    from .resources import BYTES_PER_POINT, USABLE_SHARE, available_memory, check_memory, fit_memory

    avail = available_memory()
    fits = max(int(USABLE_SHARE * avail / BYTES_PER_POINT), 1) if avail else n
    check_memory(fit_memory(n), f"{points}: a fit of its {n} points",
                 f"fit a random subset with --max-points M (about {fits} points fit)")


def _check_output(path: str, suffixes: Sequence[str] | None = None, what: str = "-o") -> None:
    """An output path facemorph can write (checked before any work): a known suffix, not a directory, no file
    where a folder above it should be."""
    from .io.atomic import check_writable
    from .io.meshes import EXPORT_FORMATS

    p = Path(path)
    if p.is_dir():
        raise FacemorphError(f"{what} {p}: is a directory; give a file name for the output")
    known = tuple(suffixes) if suffixes is not None else _EX_OUT + tuple(EXPORT_FORMATS)
    if p.suffix.lower() not in known:
        raise FacemorphError(f"{what} {p}: unsupported output format {p.suffix or '(none)'!r}; use one of "
                             f"{', '.join(known)}")
    _check_parents(p, f"{what} {p}")
    check_writable(p)


def _check_parents(p: Path, what: str) -> None:
    """No file where a folder above ``p`` should be."""
    for parent in p.parents:
        if parent.exists():
            if not parent.is_dir():
                raise FacemorphError(f"{what}: {parent} is a file, not a folder")
            break


def _cmd_fit(args) -> int:
    """``facemorph fit``: a YAML-configured, resumable fitting run (:mod:`facemorph.run`)."""
    from .run import cli_fit

    return cli_fit(args)


def _cmd_batch(args) -> int:
    """``facemorph batch``: one run per subject of a manifest, restartable (:mod:`facemorph.batch`)."""
    from .batch import cli_batch

    return cli_batch(args)


def _cmd_embed(args) -> int:
    """``facemorph embed``: carry a host's deformation into slave meshes / point sets / triangle meshes."""
    outdir = Path(args.output)
    if outdir.exists() and not outdir.is_dir():
        raise FacemorphError(f"-o {outdir}: is a file; embed writes into a folder")
    _check_parents(outdir, f"-o {outdir}")
    targets = {Path(sp): _embed_target(Path(sp), outdir) for sp in args.slaves}
    by_target: dict[str, list[str]] = {}
    for sp, t in targets.items():
        by_target.setdefault(os.path.normcase(str(t)).casefold(), []).append(str(sp))
    clash = [v for v in by_target.values() if len(v) > 1]
    if clash:  # found before any work: one output would silently replace another
        a = clash[0]
        raise FacemorphError(f"slaves {', '.join(a)} would all be written to {targets[Path(a[0])]}: the outputs take the "
                             "slaves' file names, so rename one (or embed them into separate -o folders)")
    ref = _read(args.host_ref, args.field)
    dfm = _read(args.host_deformed, args.field)
    for mesh, path, what in ((ref, args.host_ref, "--host-ref"), (dfm, args.host_deformed, "--host-deformed")):
        try:
            mesh.check_inverted()
        except InvertedElementError as exc:
            raise InvertedElementError(f"{what} {path}: {exc} (an inverted host cannot carry slaves)",
                                       exc.elements) from None
    ref.check_same_topology(dfm, f"--host-ref {args.host_ref} and --host-deformed {args.host_deformed}")
    outdir.mkdir(parents=True, exist_ok=True)
    from .threads import limited, resolve

    with limited(resolve(args.threads, 3 * ref.n_params)):
        for slave_path, target in targets.items():
            _embed_one(args, ref, dfm, slave_path, target)
    return 0


_SLAVE_MESH = (".ply", ".obj", ".stl", ".off")
_SLAVE_POINTS = (".csv", ".npy", ".xyz")


def _embed_target(sp: Path, outdir: Path) -> Path:
    """Where ``facemorph embed`` writes slave ``sp``: OUTDIR/<its name> (EX meshes as .exf, .xyz points as .csv)."""
    from .io import EX_SUFFIXES

    suffix = sp.suffix.lower()
    target = outdir / sp.name
    if suffix in EX_SUFFIXES or suffix in (".exnode", ".exelem"):
        return target if suffix in _EX_OUT else target.with_suffix(".exf")
    if suffix in _SLAVE_MESH:
        return target
    if suffix in _SLAVE_POINTS:
        return target.with_suffix(".csv") if suffix == ".xyz" else target
    raise FileFormatError(sp, None, "slaves must be EX meshes, .ply/.obj/.stl/.off surfaces or .csv/.npy/.xyz points")


def _embed_one(args, ref, dfm, sp: Path, target: Path) -> None:
    """One slave of ``facemorph embed``: read, embed in ``ref``, carry to ``dfm``, write to ``target``."""
    import numpy as np
    import torch

    from .hostmesh import embed
    from .io import EX_SUFFIXES
    from .io.atomic import atomic_write
    from .io.points import read_points, write_points

    suffix = sp.suffix.lower()
    if suffix in EX_SUFFIXES or suffix in (".exnode", ".exelem"):
        slave = _read(str(sp), args.field)
        moved = embed(ref, slave, outside=args.outside).transfer(dfm)
        _write(moved, str(target), args.field)
    elif suffix in _SLAVE_MESH:
        import trimesh

        try:
            tm = trimesh.load(str(sp), force="mesh", process=False)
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
    else:
        pts, _ = read_points(sp)
        moved = embed(ref, torch.as_tensor(pts), outside=args.outside).transfer(dfm)
        write_points(moved.detach().numpy(), target)
    print(f"wrote {target}")


def _cmd_synthetic(args) -> int:
    """``facemorph synthetic``: a noisy skin scan of a known, exactly volume-preserving deformation."""
    from .io.points import write_points
    from .synthetic import make_case

    _check_output(args.output, (".npy", ".csv"))
    mesh = _read(args.mesh, args.field)
    case = make_case(args.case, mesh=mesh, n_points=args.points, noise=args.noise, seed=args.seed, skin=args.group)
    out = write_points(case.points.numpy(), args.output)
    print(f"wrote {out}: {args.points} points of the '{args.case}' deformation of group '{args.group}', "
          f"noise {args.noise} mm")
    return 0


def _cmd_population(args) -> int:
    """``facemorph population make|summarize``: a population of subject scans; a batch's population outputs."""
    from . import population

    if args.population_command == "make":
        manifest = population.make_subjects(args.output, n=args.subjects, seed=args.seed,
                                            max_points=None if args.max_points == 0 else args.max_points,
                                            corrupt=tuple(args.corrupt or ()), progress=not getattr(args, "quiet", False))
        print(f"wrote {manifest} ({args.subjects} subjects; provenance in {manifest.parent / 'subjects.json'})")
        return 0
    s = population.summarize_batch(args.batch_dir, args.output, modes=args.modes, figure=not args.no_figure,
                                   space=args.space)
    ev = ", ".join(f"{100 * r:.1f}" for r in s["explained_variance_ratio"][:5]) or "none"
    print(f"wrote {s['out_dir']}: {s['n']} subjects pooled" + (f", {len(s['failed'])} failed ({', '.join(sorted(s['failed']))})"
          if s["failed"] else "") + f"; mean node spread {s['mean_spread_mm']:.4g} mm (max {s['max_spread_mm']:.4g}); "
          f"{s['n_modes']} mode(s), explained variance % {ev}")
    return 0


class _Parser(argparse.ArgumentParser):
    """argparse with usage errors in one line (the error, then the command's usage)."""

    def error(self, message: str):  # noqa: D401 - argparse's hook
        usage = " ".join(self.format_usage().split())  # names the subcommand: "usage: facemorph synthetic ..."
        self.exit(2, f"facemorph: error: {message} ({usage})\n")


def _number(kind: type, low: float | None = None, strict: bool = False, high: float | None = None):
    """An argparse type: an int or a finite float, at least ``low`` (above it when ``strict``), at most ``high``."""

    def parse(text: str):
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {'an integer' if kind is int else 'a number'}, got {text!r}")
        if not math.isfinite(v):
            raise argparse.ArgumentTypeError(f"must be a finite number, got {text!r}")
        if low is not None and (v < low or (strict and v == low)):
            raise argparse.ArgumentTypeError(f"must be {'>' if strict else '>='} {low:g}, got {text}")
        if high is not None and v > high:
            raise argparse.ArgumentTypeError(f"must be <= {high:g}, got {text}")
        return v

    parse.__name__ = kind.__name__  # argparse names the type in its messages
    return parse


_COUNT = _number(int, 1)
_LENGTH = _number(float, 0.0, strict=True)


def build_parser() -> argparse.ArgumentParser:
    """The argument parser (exposed for documentation and tests)."""
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument(
        "-v", "--verbose", action="store_true", default=argparse.SUPPRESS, help="log progress; show tracebacks"
    )
    p = _Parser(
        prog="facemorph",
        description="Volume-preserving customization of cubic Hermite face models to skin scans.",
        parents=[common],
    )
    p.add_argument("--version", action="version", version=f"facemorph {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

    q = sub.add_parser("info", parents=[common], help="summarise a mesh file", description="Summarise a mesh file: "
                       "elements, nodes, parameters, basis, groups, volume, minimum det J, bounding box.")
    q.add_argument("mesh", help="mesh file (.exf, .ex, legacy .exnode/.exelem)")
    q.add_argument("--field", default="coordinates", help="coordinate field (default: coordinates)")
    q.add_argument("--json", action="store_true", help="print one JSON object")
    q.set_defaults(func=_cmd_info)

    q = sub.add_parser("convert", parents=[common], help="convert a mesh file", description="Convert a mesh: "
                       "EX -> EX (.exf), legacy .exnode/.exelem -> .exf, EX -> .vtu (volume) or .vtp/.ply/.obj/.stl "
                       "(surface of --group, or the external faces).")
    q.add_argument("input", help="input mesh file")
    q.add_argument("output", help="output file; the format follows the suffix")
    q.add_argument("--field", default="coordinates", help="coordinate field (default: coordinates)")
    q.add_argument("--group", default=None, help="face group for surfaces, element group for .vtu")
    q.add_argument("--resolution", type=_COUNT, default=None,
                   help="subdivisions per element side (default: 2 for .vtu, 4 for surfaces)")
    q.set_defaults(func=_cmd_convert)

    q = sub.add_parser("example", parents=[common], help="write an example mesh",
                       description="Write an example tricubic Hermite mesh built in code.")
    q.add_argument("kind", choices=["shell", "box"], help="shell: a face-like thick spherical patch; box: a box")
    q.add_argument("-o", "--output", required=True, help="output file (.exf, or any convert output format)")
    q.add_argument("--shape", type=_COUNT, nargs=3, metavar="N", help="elements per direction")
    q.add_argument("--size", type=_LENGTH, nargs=3, metavar="MM", default=(1.0, 1.0, 1.0), help="box size in mm")
    q.add_argument("--field", default="coordinates", help="coordinate field name (default: coordinates)")
    q.set_defaults(func=_cmd_example)

    q = sub.add_parser("register", parents=[common], help="register a scan to a model on landmarks (+ ICP)",
                       description="Similarity (--scale) or rigid registration of a scan to a model from named "
                       "landmarks, robust to wrong ones, then point-to-plane ICP on the model surface. Writes the "
                       "scan -> model transform as JSON (matrix, scale, residuals, rejected).")
    q.add_argument("--scan", required=True, help="scan (.ply .obj .stl .off .xyz .pcd .pts)")
    q.add_argument("--scan-landmarks", required=True, help="scan landmarks (.csv .json .pp .ljson), in the scan's units")
    q.add_argument("--model", required=True, help="Hermite mesh (.exf) or surface (.ply .obj .stl ...)")
    q.add_argument("--model-landmarks", default=None, help="model landmarks (.csv .json .pp .ljson), a CSV of "
                   "name,element_id,xi1,xi2,xi3 material points, or 'markers' (default for EX models)")
    q.add_argument("-o", "--output", required=True, help="the transform (JSON)")
    q.add_argument("--scale", action="store_true", help="estimate a scale too (similarity; default rigid)")
    q.add_argument("--apply", metavar="OUT", default=None, help="also write the scan moved into the model frame")
    q.add_argument("--icp", action=argparse.BooleanOptionalAction, default=True, help="refine by ICP (default: on)")
    q.add_argument("--robust", action=argparse.BooleanOptionalAction, default=True,
                   help="reject wrong landmarks (least median of squares; default: on)")
    q.add_argument("--threshold", type=_LENGTH, default=None, help="landmark rejection threshold in mm (default: 2.5 sigma)")
    q.add_argument("--map", default=None, help="CSV of scan_name,model_name pairs")
    q.add_argument("--units", default="auto", choices=["auto", "mm", "m", "cm", "um"], help="scan units (default: auto)")
    q.add_argument("--model-units", default="auto", choices=["auto", "mm", "m", "cm", "um"], help="surface model units")
    q.add_argument("--icp-distance", type=_LENGTH, default=5.0, help="ICP correspondence cut-off in mm (default 5)")
    q.add_argument("--icp-kernel", default="tukey", choices=["tukey", "huber", "none"], help="ICP robust kernel")
    q.add_argument("--icp-region", nargs="+", metavar="NAME", default=None,
                   help="model landmarks whose neighbourhoods are the rigid region ICP uses")
    q.add_argument("--icp-radius", type=_LENGTH, default=30.0, help="radius of the ICP region in mm (default 30)")
    q.add_argument("--group", default=None, help="face group of a Hermite model for ICP (default: skin, if any)")
    q.set_defaults(func=_cmd_register)
    q = sub.add_parser("fit-surface", parents=[common], help="fit a mesh's face group to points",
                       description="Volume-preserving ICP x L-BFGS fit of MESH's face group to POINTS (in the mesh's "
                       "frame, mm); writes the fitted mesh with the same element and node ids and groups. Options of "
                       "facemorph.fit.FitOptions as key=value (e.g. volume_local=100 max_outer=10 cutoff=5). "
                       "Exit codes: 0 done, 2 bad input, 3 the fit failed (diverged or inverted elements).")
    q.add_argument("mesh", help="mesh file (.exf)")
    q.add_argument("points", help="data points (.npy, .csv, .ply, .xyz, ..., or a Zinc EX data-point file with markers)")
    q.add_argument("overrides", nargs="*", metavar="key=value", help="FitOptions overrides")
    q.add_argument("--group", default=None, help="face group to fit (default: skin)")
    q.add_argument("-o", "--output", required=True, help="fitted mesh (.exf, or a convert output format)")
    q.add_argument("--field", default="coordinates", help="coordinate field (default: coordinates)")
    q.add_argument("--json", action="store_true", help="print the metrics as one JSON object")
    q.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    q.add_argument("--max-points", type=_COUNT, default=None, metavar="M",
                   help="fit a seeded random subset of M points when there are more (a fit needs about 8 KB a point)")
    q.add_argument("--landmarks", default=None, metavar="FILE",
                   help="the scan's landmarks in the mesh's frame (.csv .json .pp .ljson); default: the markers of an "
                        "EX data-point file")
    q.add_argument("--model-landmarks", default=None, metavar="FILE",
                   help="the model's landmarks (positions, projected onto the group; or element_id,xi rows); "
                        "default: the mesh's EX markers")
    q.add_argument("--threads", default="auto", metavar="N|auto",
                   help="torch and BLAS threads (default auto: 1 unless the problem is large and cores are free)")
    q.set_defaults(func=_cmd_fit_surface)

    q = sub.add_parser("fit", parents=[common], help="run a YAML-configured, resumable fit (model, scan, muscles)",
                       description="Fit a face model (host + embedded muscles) to a scan as CONFIG (YAML, see "
                       "facemorph.runconfig and configs/) describes, with key=value overrides of dotted keys (e.g. "
                       "fit.volume_local=10 scan.synthetic.points=2000). Writes a run directory: resolved config, "
                       "versions, log, per-round metrics.jsonl, checkpoints, the customized meshes (EX, VTK), "
                       "metrics.json (Table 1), figures, and DONE last. Exit codes: 0 done, 2 bad config or input, "
                       "3 the fit failed (diverged or inverted elements).")
    q.add_argument("config", help="run config (.yaml)")
    q.add_argument("overrides", nargs="*", metavar="key=value", help="config overrides (dotted keys, YAML values)")
    q.add_argument("--resume", action="store_true", help="continue a run from its last checkpoint (the run in "
                   "--run-dir or output.dir, else the latest runs/<name>-*)")
    q.add_argument("--run-dir", default=None, metavar="DIR", help="run directory (default: output.dir, else "
                   "runs/<name>-<YYYYmmdd-HHMMSS>)")
    q.add_argument("-q", "--quiet", action="store_true", help="no progress bar or table: print the run directory only")
    q.add_argument("--threads", default=None, metavar="N|auto",
                   help="torch and BLAS threads (the config's threads, default auto)")
    q.set_defaults(func=_cmd_fit)

    q = sub.add_parser("batch", parents=[common], help="run a population batch: one fit per subject of a manifest",
                       formatter_class=argparse.RawDescriptionHelpFormatter,
                       description="Fit the run config of CONFIG (a batch config, YAML: subjects, run, executor, workers,\n"
                       "threads, scheduler, output, batched, population; see facemorph.batch) once per subject of its\n"
                       "manifest (CSV id,scan[,landmarks][,run keys...], or YAML), on a local process pool or a Dask\n"
                       "cluster. Overrides: batch keys (executor=dask workers=4 scheduler=tcp://HOST:PORT) and\n"
                       "run.<dotted run key>=value for every subject (run.fit.max_outer=2).\n\n"
                       "Writes OUTPUT/batch.json (the state: per subject status, input and output sha256, errors),\n"
                       "batch.log, subjects/<id>/ (run directories; ERROR.json for a failure), summary.csv/.json and\n"
                       "population/. A rerun skips the subjects that are done and intact and redoes the rest\n"
                       "(failed, interrupted, changed inputs, tampered outputs); --dry-run says which and why.",
                       epilog="exit codes:\n  0    every subject done\n  4    partial: some subjects done, some "
                       "failed\n  5    no subject done\n  2    a bad batch config or manifest (nothing is run)\n"
                       "  130  interrupted (Ctrl-C, SIGTERM): running subjects are marked interrupted; rerun to "
                       "complete")
    q.add_argument("config", help="batch config (.yaml)")
    q.add_argument("overrides", nargs="*", metavar="key=value",
                   help="batch keys (executor, workers, threads, scheduler, output, ...) and run.<dotted key> overrides")
    q.add_argument("--dry-run", action="store_true",
                   help="check everything and list which subjects would run, resume or be skipped, and why")
    q.add_argument("-q", "--quiet", action="store_true", help="no progress bar or report: print the batch directory only")
    q.add_argument("--threads", default=None, metavar="N", type=_COUNT, help="torch and BLAS threads per worker (the "
                   "batch config's threads, default 1)")
    q.set_defaults(func=_cmd_batch)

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
    q = sub.add_parser("synthetic", parents=[common], help="make a synthetic skin scan of a known deformation",
                       description="Sample a face group of MESH area-uniformly after a known, exactly volume-"
                       "preserving deformation (sag: prone-gravity-like; cheek: a puffing cheek), with Gaussian noise.")
    q.add_argument("case", choices=["sag", "cheek"], help="the deformation")
    q.add_argument("mesh", help="reference mesh (.exf) with the face group and a 'deep' group")
    q.add_argument("-o", "--output", required=True, help="points (.npy or .csv)")
    q.add_argument("--group", default="skin", help="face group to sample (default: skin)")
    q.add_argument("--points", type=_COUNT, default=5000, help="number of points (default 5000)")
    q.add_argument("--noise", type=_number(float, 0.0), default=0.2, help="Gaussian noise in mm (default 0.2)")
    q.add_argument("--seed", type=int, default=0, help="random seed")
    q.add_argument("--field", default="coordinates", help="coordinate field (default: coordinates)")
    q.set_defaults(func=_cmd_synthetic)

    q = sub.add_parser("population", parents=[common], help="population of subject scans; population outputs of a batch",
                       description="make: write a population of subject scans (real face geometry from menpo3d and "
                       "MNE under known, documented deformations) with landmarks, subjects.json (provenance) and the "
                       "manifest subjects.csv. summarize: recompute the population outputs (mean model, per-node "
                       "spread, principal modes, overview figure) of a batch output folder from its subjects/*/ run "
                       "directories that have a DONE file.")
    pop = q.add_subparsers(dest="population_command", metavar="ACTION")
    pop.required = True
    r = pop.add_parser("make", parents=[common], help="write a population of subject scans and its manifest")
    r.add_argument("output", metavar="OUT", help="output folder (sNN.ply, sNN.csv, subjects.json, subjects.csv)")
    r.add_argument("--subjects", type=_COUNT, default=6, metavar="N", help="number of subjects (default 6)")
    r.add_argument("--seed", type=int, default=0, help="random seed of the deformation parameters (default 0)")
    r.add_argument("-q", "--quiet", action="store_true",
                   help="no progress (a bar on a terminal, else a line a subject on stderr)")
    r.add_argument("--max-points", type=_number(int, 0), default=20000, metavar="M",
                   help="scans with more vertices become point clouds of M vertices (default 20000; 0: keep all)")
    r.add_argument("--corrupt", nargs="+", metavar="ID", default=None,
                   help="write these subjects' scans damaged (truncated PLY), for fault-tolerance tests")
    r.set_defaults(func=_cmd_population)
    r = pop.add_parser("summarize", parents=[common], help="population outputs of a batch output folder")
    r.add_argument("batch_dir", metavar="BATCH_OUTPUT_DIR", help="a facemorph batch output folder (with subjects/)")
    r.add_argument("-o", "--output", default=None, metavar="DIR",
                   help="where to write (default: BATCH_OUTPUT_DIR/population)")
    r.add_argument("--modes", type=_number(int, 0), default=3, help="modes written as meshes at mean +- 2 sigma (default 3)")
    r.add_argument("--space", default="nodes", choices=["parameters", "nodes"],
                   help="PCA of the node positions (default) or of every nodal parameter")
    r.add_argument("--no-figure", action="store_true", help="skip overview.png")
    r.set_defaults(func=_cmd_population)
    return p


class _NotRaised(logging.Filter):
    """Drops log records of an error that is also raised (``extra={"facemorph_raised": True}``: a fit's failure,
    logged for run.log): the CLI prints the raised error as its one line, so stderr does not show it twice."""

    def filter(self, record: logging.LogRecord) -> bool:
        return not getattr(record, "facemorph_raised", False)


_NOT_RAISED = _NotRaised()


#: The longest error line the CLI prints (the rest with --verbose).
MAX_ERROR_LINE = 500


def _one_line(exc: BaseException, full: bool = False) -> str:
    """The error as one line, at most :data:`MAX_ERROR_LINE` characters unless ``full``."""
    if isinstance(exc, OSError) and exc.filename is not None:
        msg = f"{exc.strerror or type(exc).__name__}: {exc.filename}"
    else:
        msg = str(exc) or type(exc).__name__
    msg = " ".join(msg.split())
    if not full and len(msg) > MAX_ERROR_LINE:
        msg = f"{msg[:MAX_ERROR_LINE]}... ({len(msg) - MAX_ERROR_LINE} more characters with --verbose)"
    return msg


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line with ``argv`` (default ``sys.argv[1:]``); returns the exit code."""
    parser = build_parser()
    try:
        # key=value overrides may come after options too (argparse stops collecting a positional list at the
        # first option): collect the leftovers here for commands that take overrides.
        args, extra = parser.parse_known_args(argv)
        if extra:
            if hasattr(args, "overrides") and all("=" in e and not e.startswith("-") for e in extra):
                args.overrides = list(args.overrides) + extra
            else:
                parser.error(f"unrecognized arguments: {' '.join(extra)}")
    except SystemExit as exc:  # --help, --version (0) and usage errors (2)
        return exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 2)
    verbose = bool(getattr(args, "verbose", False))
    logging.basicConfig(level=logging.INFO if verbose else logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    for h in logging.getLogger().handlers:  # the terminal's handler: an error is printed once, by main below
        if type(h) is logging.StreamHandler and h.stream in (sys.stderr, sys.__stderr__) and _NOT_RAISED not in h.filters:
            h.addFilter(_NOT_RAISED)
    if not verbose:  # Dask's INFO lines (cluster start, workers) only with -v
        for name in ("distributed", "dask"):
            logging.getLogger(name).setLevel(logging.WARNING)
    from .fit import FitError

    try:
        return int(args.func(args) or 0)
    except FitError as exc:
        if verbose:
            traceback.print_exc()
        print(f"facemorph: fit failed: {_one_line(exc, verbose)}", file=sys.stderr)
        return 3
    except BrokenPipeError:  # e.g. `facemorph info x | head`
        return 0
    except _USER_ERRORS as exc:
        if verbose:
            traceback.print_exc()
        print(f"facemorph: error: {_one_line(exc, verbose)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("facemorph: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # noqa: BLE001 - the CLI's last line of defence
        if verbose:
            traceback.print_exc()
        print(
            f"facemorph: internal error: {type(exc).__name__}: {_one_line(exc, verbose)} (run with --verbose for the "
            "traceback)",
            file=sys.stderr,
        )
        return 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
