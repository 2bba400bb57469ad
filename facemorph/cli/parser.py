"""The ``facemorph`` argument parser: the top level and its commands, each added by its command group's module."""

from __future__ import annotations

import argparse

from .. import __version__
from .batch import add_batch
from .embed import add_embed
from .fit import add_fit
from .fit_surface import add_fit_surface
from .mesh import add_convert, add_example, add_info, add_synthetic
from .options import Parser
from .population import add_population
from .register import add_register

#: The commands in the order ``facemorph --help`` lists them.
_COMMANDS = (add_info, add_convert, add_example, add_register, add_fit_surface, add_fit, add_batch, add_embed,
             add_synthetic, add_population)


def build_parser() -> argparse.ArgumentParser:
    """The argument parser (exposed for documentation and tests)."""
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument(
        "-v", "--verbose", action="store_true", default=argparse.SUPPRESS, help="log progress; show tracebacks"
    )
    p = Parser(
        prog="facemorph",
        description="Volume-preserving customization of cubic Hermite face models to skin scans.",
        parents=[common],
    )
    p.add_argument("--version", action="version", version=f"facemorph {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for add in _COMMANDS:
        add(sub, common)
    return p
