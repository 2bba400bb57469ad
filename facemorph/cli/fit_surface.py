"""``facemorph fit-surface``: fit a mesh's face group to points (and landmarks), write the fitted mesh."""

from __future__ import annotations

import json
import logging
import sys
from pathlib import Path

from ..errors import FacemorphError, FileFormatError
from ..io.atomic import json_safe
from . import files
from .options import COUNT

log = logging.getLogger("facemorph")


def _model_landmarks(args, mesh, src: str, n_scan: int):
    """The model's side of the landmarks: ``(positions by name, None)`` from ``--model-landmarks``, ``(None,
    material points by name)`` from the mesh's EX markers, or None when the model has neither."""
    import numpy as np

    from ..io.landmarks import read_model_landmarks

    if args.model_landmarks:
        return read_model_landmarks(args.model_landmarks, mesh=mesh), None
    if mesh.markers:
        return None, {m.name: (m.element, np.asarray(m.xi, dtype=np.float64)) for m in mesh.markers}
    log.warning("%s: %d landmarks, but the model has no markers (and no --model-landmarks): not used", src, n_scan)
    return None


def _fit_surface_landmarks(args, mesh, group: str, data_markers: dict):
    """The landmarks of ``facemorph fit-surface``: the scan's (``--landmarks`` FILE, else the markers of an EX
    data-point file) matched by name to the model's (``--model-landmarks`` FILE, projected onto the group,
    else the model's EX markers, material points as they are). None when either side has none."""
    import numpy as np
    import torch

    from ..fit import Landmarks
    from ..fit.projection import project_to_faces
    from ..io.landmarks import read_landmarks

    scan = read_landmarks(args.landmarks) if args.landmarks else dict(data_markers)
    if not scan:
        return None
    src = args.landmarks or args.points
    sides = _model_landmarks(args, mesh, src, len(scan))
    if sides is None:
        return None
    model, mat = sides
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
    from ..io import EX_SUFFIXES
    from ..io.points import read_points

    if Path(path).suffix.lower() in EX_SUFFIXES:
        from ..io.exformat import read_datapoints

        d = read_datapoints(path)
        if len(d.points) == 0:
            raise FileFormatError(path, None, "the data file holds markers only, no data points to fit")
        return d.points, None, d.markers
    pts, normals = read_points(path)
    return pts, normals, {}


def _subset(args, pts, normals):
    """``--max-points``: a seeded random subset of the points (and normals) when there are more."""
    if args.max_points is None or len(pts) <= args.max_points:
        return pts, normals
    import numpy as np

    keep = np.sort(np.random.default_rng(0).choice(len(pts), args.max_points, replace=False))
    log.warning("%s: %d points, fitting a random subset of %d (--max-points)", args.points, len(pts), len(keep))
    print(f"facemorph: {args.points}: {len(pts)} points; fitting a random subset of {len(keep)} (--max-points)",
          file=sys.stderr)
    return pts[keep], None if normals is None else normals[keep]


def _check_fit_memory(points: str, n: int) -> None:
    """A fit of ``n`` points from file ``points`` fits in the memory this machine has (checked before the fit),
    else a :class:`~facemorph.resources.ResourceError` saying how many points --max-points could keep."""
    from ..resources import (
        BYTES_PER_POINT,
        USABLE_SHARE,
        available_memory,
        check_memory,
        fit_memory,
    )

    avail = available_memory()
    fits = max(int(USABLE_SHARE * avail / BYTES_PER_POINT), 1) if avail else n
    check_memory(fit_memory(n), f"{points}: a fit of its {n} points",
                 f"fit a random subset with --max-points M (about {fits} points fit)")


def _fit(args, mesh, pts, normals, options, landmarks):
    """The fit, with a progress bar on a terminal; its errors name the data and the mesh files."""
    import torch

    from ..fit import FitError, fit_surface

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
        return fit_surface(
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


def _report(out, m: dict, as_json: bool) -> None:
    if as_json:
        print(json.dumps(json_safe({"output": str(out), **m}), allow_nan=False))
        return
    lm = m.get("landmarks")
    print(
        f"wrote {out}: data RMS {m['rms_initial']:.4g} -> {m['rms_final']:.4g} mm (max {m['max_final']:.4g}), "
        f"volume change {m['volume_change_percent']:+.4f} %, min det J {m['min_jacobian']:.4g}, "
        f"{m['iterations']} rounds ({'converged: ' + m['stop_reason'] if m['converged'] else 'not converged'}), "
        f"{m['time_s']:.2f} s"
        + (f"; landmarks {lm['rms_before']:.3g} -> {lm['rms_after']:.3g} mm RMS ({len(lm['names'])})" if lm else "")
    )


def _cmd_fit_surface(args) -> int:
    """``facemorph fit-surface``: fit a mesh's face group to points, write the fitted mesh."""
    from ..config import apply_overrides, parse_overrides
    from ..fit import FitOptions
    from ..threads import resolve

    overrides = parse_overrides(args.overrides)
    if args.group is not None:
        overrides["group"] = args.group
    options = apply_overrides(FitOptions(), overrides, where="command line")
    resolve(args.threads)  # a bad --threads is an error before any work
    files.check_output(args.output)
    mesh = files.read(args.mesh, args.field)
    pts, normals, markers = _read_fit_points(args.points)
    pts, normals = _subset(args, pts, normals)
    _check_fit_memory(args.points, len(pts))
    landmarks = _fit_surface_landmarks(args, mesh, options.group, markers)
    result = _fit(args, mesh, pts, normals, options, landmarks)
    out = files.write(result.mesh, args.output, args.field)
    _report(out, result.metrics, args.json)
    return 0


def add_fit_surface(sub, common) -> None:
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
    q.add_argument("--max-points", type=COUNT, default=None, metavar="M",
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
