"""``facemorph register``: a scan and its landmarks -> the scan -> model similarity as JSON (and the moved scan)."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from ..errors import FileFormatError
from . import files
from .options import LENGTH

log = logging.getLogger("facemorph")


def _read_model(args):
    """The model of ``--model`` and its landmarks (``--model-landmarks``; an EX model's markers by default)."""
    from ..io import EX_SUFFIXES, read_mesh
    from ..io.landmarks import read_model_landmarks
    from ..io.scans import read_scan

    if Path(args.model).suffix.lower() in EX_SUFFIXES:
        model = read_mesh(args.model)
        return model, read_model_landmarks(args.model_landmarks or "markers", mesh=model)
    if not args.model_landmarks:
        raise FileFormatError(args.model, None, "a surface model needs --model-landmarks")
    model = read_scan(args.model, units=args.model_units)
    model_lms = read_model_landmarks(args.model_landmarks)
    return model, {k: v * model.scale for k, v in model_lms.items()}


def _options(args):
    from ..scan.registration import RegistrationOptions

    return RegistrationOptions(
        scale=args.scale, robust=args.robust, threshold=args.threshold, icp=args.icp,
        icp_max_distance=args.icp_distance, icp_kernel=args.icp_kernel, icp_region=tuple(args.icp_region or ()),
        icp_region_radius=args.icp_radius, surface_group=args.group,
    )


def _cmd_register(args) -> int:
    """``facemorph register``: scan + landmarks -> a scan -> model similarity in JSON (and the moved scan)."""
    from ..io.landmarks import read_landmarks, read_name_map
    from ..io.scans import SCAN_SUFFIXES, read_scan, write_scan
    from ..scan.registration import register

    files.check_output(args.output, (".json",))
    if args.apply:
        files.check_output(args.apply, SCAN_SUFFIXES, what="--apply")
    scan = read_scan(args.scan, units=args.units)
    scan_lms = read_landmarks(args.scan_landmarks, scale=scan.scale)  # in the scan file's units
    model, model_lms = _read_model(args)
    options = _options(args)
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


def add_register(sub, common) -> None:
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
    q.add_argument("--threshold", type=LENGTH, default=None, help="landmark rejection threshold in mm (default: 2.5 sigma)")
    q.add_argument("--map", default=None, help="CSV of scan_name,model_name pairs")
    q.add_argument("--units", default="auto", choices=["auto", "mm", "m", "cm", "um"], help="scan units (default: auto)")
    q.add_argument("--model-units", default="auto", choices=["auto", "mm", "m", "cm", "um"], help="surface model units")
    q.add_argument("--icp-distance", type=LENGTH, default=5.0, help="ICP correspondence cut-off in mm (default 5)")
    q.add_argument("--icp-kernel", default="tukey", choices=["tukey", "huber", "none"], help="ICP robust kernel")
    q.add_argument("--icp-region", nargs="+", metavar="NAME", default=None,
                   help="model landmarks whose neighbourhoods are the rigid region ICP uses")
    q.add_argument("--icp-radius", type=LENGTH, default=30.0, help="radius of the ICP region in mm (default 30)")
    q.add_argument("--group", default=None, help="face group of a Hermite model for ICP (default: skin, if any)")
    q.set_defaults(func=_cmd_register)
