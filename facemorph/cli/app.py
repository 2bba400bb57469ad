"""Running the command line: parse, set up logging, run the command, and turn what it raises into an exit code
and one line on stderr."""

from __future__ import annotations

import logging
import sys
import traceback
from collections.abc import Sequence

from ..errors import FacemorphError
from .parser import build_parser

#: Input- or environment-caused errors: exit code 2 with a one-line message (any OSError: a missing file, a
#: folder in the way, no permission, a full disk).
_USER_ERRORS = (FacemorphError, OSError)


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


def _parse(parser, argv: Sequence[str] | None):
    """The parsed arguments; raises SystemExit on --help, --version (0) and usage errors (2)."""
    # key=value overrides may come after options too (argparse stops collecting a positional list at the
    # first option): collect the leftovers here for commands that take overrides.
    args, extra = parser.parse_known_args(argv)
    if extra:
        if hasattr(args, "overrides") and all("=" in e and not e.startswith("-") for e in extra):
            args.overrides = list(args.overrides) + extra
        else:
            parser.error(f"unrecognized arguments: {' '.join(extra)}")
    return args


def _setup_logging(verbose: bool) -> None:
    logging.basicConfig(level=logging.INFO if verbose else logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    for h in logging.getLogger().handlers:  # the terminal's handler: an error is printed once, by main below
        if type(h) is logging.StreamHandler and h.stream in (sys.stderr, sys.__stderr__) and _NOT_RAISED not in h.filters:
            h.addFilter(_NOT_RAISED)
    if not verbose:  # Dask's INFO lines (cluster start, workers) only with -v
        for name in ("distributed", "dask"):
            logging.getLogger(name).setLevel(logging.WARNING)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line with ``argv`` (default ``sys.argv[1:]``); returns the exit code."""
    try:
        args = _parse(build_parser(), argv)
    except SystemExit as exc:  # --help, --version (0) and usage errors (2)
        return exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 2)
    verbose = bool(getattr(args, "verbose", False))
    _setup_logging(verbose)
    from ..fit import FitError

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
