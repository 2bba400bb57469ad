"""The ``facemorph`` command line: every argparse parser and every print of the command line.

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

One module a command group: :mod:`.mesh` (info, convert, example, synthetic), :mod:`.fit_surface`,
:mod:`.register`, :mod:`.embed`, :mod:`.fit`, :mod:`.batch`, :mod:`.population`; :mod:`.files` reads, writes
and checks the files they name, :mod:`.options` holds the argument types, :mod:`.parser` builds the parser
and :mod:`.app` runs it (exit codes, the one-line errors).
"""

from __future__ import annotations

from . import files as files
from .app import _NOT_RAISED as _NOT_RAISED
from .app import MAX_ERROR_LINE as MAX_ERROR_LINE
from .app import main
from .mesh import format_info as format_info
from .parser import build_parser

__all__ = ["build_parser", "main"]
