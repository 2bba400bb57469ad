"""Exceptions raised by facemorph. Every error a user can cause derives from :class:`FacemorphError`."""

from __future__ import annotations

__all__ = [
    "FacemorphError",
    "MeshError",
    "InvertedElementError",
    "FileFormatError",
    "MissingDependencyError",
    "OutsideHostError",
    "WriteError",
]


class FacemorphError(Exception):
    """Base class of facemorph's errors."""


class MeshError(FacemorphError, ValueError):
    """An inconsistent mesh, or an operation that does not apply to it."""


class InvertedElementError(MeshError):
    """One or more elements have det J <= 0; ``elements`` holds their EX identifiers."""

    def __init__(self, message: str, elements=()):
        super().__init__(message)
        self.elements = list(elements)


class OutsideHostError(MeshError):
    """Points that lie outside every element of a host mesh; ``indices`` holds their positions.

    ``indices`` is ``(K,)`` for points ``(N, 3)``, or ``(K, nbatch + 1)`` multi-indices into ``(..., N)``.
    """

    def __init__(self, message: str, indices=()):
        super().__init__(message)
        self.indices = indices


class FileFormatError(FacemorphError, ValueError):
    """A malformed or unsupported file. The message names the file, the line (when known) and the reason."""

    def __init__(self, path, line: int | None, reason: str):
        self.path = str(path)
        self.line = line
        self.reason = reason
        where = f"{self.path}:{line}" if line is not None else self.path
        super().__init__(f"{where}: {reason}")


class WriteError(FacemorphError, OSError):
    """A file could not be written (disk full, a file size limit, a folder that is a file, no permission): the
    message names the file that was to be written, never a temporary one; nothing partial is left there."""

    def __init__(self, path, reason: str):
        self.path = str(path)
        self.reason = reason
        super().__init__(f"cannot write {self.path}: {reason}")

    def __str__(self) -> str:  # OSError's own __str__ would show the errno form
        return f"cannot write {self.path}: {self.reason}"


class MissingDependencyError(FacemorphError, ImportError):
    """An optional dependency is needed by the feature in use; the message says what to install."""


def require(module: str, extra: str, feature: str):
    """Import an optional dependency or raise :class:`MissingDependencyError` saying how to install it."""
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise MissingDependencyError(
            f"{feature} needs the optional dependency {module!r}: pip install 'facemorph[{extra}]'"
        ) from exc
