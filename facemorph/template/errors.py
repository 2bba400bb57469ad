"""The face model's error."""

from __future__ import annotations

from ..errors import FacemorphError

__all__ = ["TemplateError"]


class TemplateError(FacemorphError, ValueError):
    """A surface or landmarks that a face model cannot be built on; the message says why."""
