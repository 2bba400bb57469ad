"""``facemorph batch``'s command moved to :mod:`facemorph.cli.batch`; the name stays importable here."""

from __future__ import annotations

from ..cli.batch import cli_batch

__all__ = ["cli_batch"]
