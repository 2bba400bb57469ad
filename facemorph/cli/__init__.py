"""The ``facemorph`` command line: every argparse parser and every print of the command line.

One module a command group (:mod:`.mesh`, :mod:`.fit_surface`, :mod:`.register`, :mod:`.embed`, :mod:`.fit`,
:mod:`.batch`, :mod:`.population`); :mod:`.files`, :mod:`.options`, :mod:`.parser` and :mod:`.app` (exit codes,
the one-line errors) serve them. The commands, their exit codes and the module layout: ``docs/cli.md``.
"""

from __future__ import annotations

from . import files as files
from .app import _NOT_RAISED as _NOT_RAISED
from .app import MAX_ERROR_LINE as MAX_ERROR_LINE
from .app import main
from .mesh import format_info as format_info
from .parser import build_parser

__all__ = ["build_parser", "main"]
