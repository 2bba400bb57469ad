"""The ``facemorph`` command line.

    facemorph info MESH [--field NAME] [--json]
    facemorph convert IN OUT [--field NAME] [--group NAME] [--resolution N]
    facemorph example {shell,box} -o OUT [--shape N N N]

Exit codes: 0 success; 2 a usage error or bad input (a missing or malformed file, an inconsistent mesh,
an unknown group: one line on stderr, the traceback only with ``--verbose``); 1 an internal failure.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import traceback
from pathlib import Path
from typing import Sequence

from . import __version__
from .errors import FacemorphError, FileFormatError

__all__ = ["main", "build_parser"]

log = logging.getLogger("facemorph")

#: Input-caused errors: exit code 2 with a one-line message.
_USER_ERRORS = (FacemorphError, FileNotFoundError, IsADirectoryError, NotADirectoryError, PermissionError)

_EX_OUT = (".exf", ".ex")


def _finite(x):
    """JSON has no NaN/Infinity: map them to null (recursively)."""
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_finite(v) for v in x]
    return x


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
        print(json.dumps(_finite(out), indent=None, sort_keys=False, allow_nan=False))
    else:
        print(format_info(d, args.mesh, args.field))
    return 0


def _cmd_convert(args) -> int:
    if args.resolution is not None and args.resolution < 1:
        raise FileFormatError(args.output, None, f"--resolution must be >= 1, got {args.resolution}")
    mesh = _read(args.input, args.field)
    out = _write(mesh, args.output, args.field, args.group, args.resolution)
    log.info("wrote %s", out)
    print(f"wrote {out}")
    return 0


def _cmd_example(args) -> int:
    from . import builders

    if args.kind == "shell":
        shape = tuple(args.shape) if args.shape else (8, 6, 1)
        mesh = builders.shell_mesh(shape)
    else:
        shape = tuple(args.shape) if args.shape else (2, 2, 2)
        mesh = builders.box_mesh(shape, size=tuple(args.size))
    out = _write(mesh, args.output, args.field)
    print(f"wrote {out} ({mesh.n_elements} elements, {mesh.n_nodes} nodes)")
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The argument parser (exposed for documentation and tests)."""
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument(
        "-v", "--verbose", action="store_true", default=argparse.SUPPRESS, help="log progress; show tracebacks"
    )
    p = argparse.ArgumentParser(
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
    q.add_argument("--resolution", type=int, default=None,
                   help="subdivisions per element side (default: 2 for .vtu, 4 for surfaces)")
    q.set_defaults(func=_cmd_convert)

    q = sub.add_parser("example", parents=[common], help="write an example mesh",
                       description="Write an example tricubic Hermite mesh built in code.")
    q.add_argument("kind", choices=["shell", "box"], help="shell: a face-like thick spherical patch; box: a box")
    q.add_argument("-o", "--output", required=True, help="output file (.exf, or any convert output format)")
    q.add_argument("--shape", type=int, nargs=3, metavar="N", help="elements per direction")
    q.add_argument("--size", type=float, nargs=3, metavar="MM", default=(1.0, 1.0, 1.0), help="box size in mm")
    q.add_argument("--field", default="coordinates", help="coordinate field name (default: coordinates)")
    q.set_defaults(func=_cmd_example)
    return p


def _one_line(exc: BaseException) -> str:
    if isinstance(exc, OSError) and exc.filename is not None:
        msg = f"{exc.strerror or type(exc).__name__}: {exc.filename}"
    else:
        msg = str(exc) or type(exc).__name__
    return " ".join(msg.splitlines())


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line with ``argv`` (default ``sys.argv[1:]``); returns the exit code."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help, --version (0) and usage errors (2)
        return exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 2)
    verbose = bool(getattr(args, "verbose", False))
    logging.basicConfig(level=logging.INFO if verbose else logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    try:
        return int(args.func(args) or 0)
    except _USER_ERRORS as exc:
        if verbose:
            traceback.print_exc()
        print(f"facemorph: error: {_one_line(exc)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("facemorph: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # e.g. `facemorph info x | head`
        return 0
    except Exception as exc:  # noqa: BLE001 - the CLI's last line of defence
        if verbose:
            traceback.print_exc()
        print(
            f"facemorph: internal error: {type(exc).__name__}: {_one_line(exc)} (run with --verbose for the traceback)",
            file=sys.stderr,
        )
        return 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
