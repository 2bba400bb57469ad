"""``facemorph fit``'s printing part moved to :mod:`facemorph.cli.fit`; these names stay importable here."""

from __future__ import annotations

from ..cli.fit import cli_fit, round_line

__all__ = ["cli_fit", "round_line"]
