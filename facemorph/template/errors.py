"""The face model's error (defined in :mod:`facemorph.errors`, re-exported here where it lived)."""

from __future__ import annotations

from ..errors import TemplateError

__all__ = ["TemplateError"]
