"""Exceptions and warnings raised by facemorph, all in one place.

Every error a user can cause derives from :class:`FacemorphError`; those about a bad value (a mesh, an
option, a file, landmarks) also derive from :class:`ValueError`, so ``except ValueError`` keeps working.
Warnings derive from :class:`UserWarning`. The classes are re-exported where they were first defined
(``facemorph.config.ConfigError``, ``facemorph.fit.FitError``, ...); both names are the same object.

This module imports nothing from facemorph (every other module may import it without a cycle).
:func:`check_shape` is the shape check behind the package's "must have shape" errors.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from types import EllipsisType
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # annotations only: importing the mesh here would be a cycle
    from .mesh import HermiteMesh

__all__ = [
    "FacemorphError",
    "MeshError",
    "InvertedElementError",
    "FileFormatError",
    "MissingDependencyError",
    "OutsideHostError",
    "WriteError",
    "ConfigError",
    "ManifestError",
    "FitError",
    "LandmarkError",
    "PopulationError",
    "ResourceError",
    "TemplateError",
    "UnitsWarning",
    "check_shape",
    "require",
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


class ConfigError(FacemorphError, ValueError):
    """A bad option: an unknown key, a wrong type, a value out of range or an unknown choice, a malformed
    ``key=value`` — in a config file, on the command line, in an options dataclass or as a keyword argument."""


class ManifestError(ConfigError, FileFormatError):
    """A subjects manifest with problems: ``problems`` lists every one found, each as ``file:line: reason``.

    Both a :class:`ConfigError` (the manifest is the batch's input) and a :class:`FileFormatError` (it is a file
    with lines); ``line`` is the first problem's line (read from its ``file:line:`` prefix when not given).
    """

    def __init__(self, path, problems: Iterable[str], line: int | None = None):
        self.path = str(path)
        self.problems = list(problems)
        if line is None and self.problems:
            head = self.problems[0]
            at = head[len(self.path) + 1:].split(":", 1)[0] if head.startswith(self.path + ":") else ""
            line = int(at) if at.isdigit() else None
        self.line = line
        n = len(self.problems)
        shown = "; ".join(self.problems[:12]) + (f"; ... ({n - 12} more)" if n > 12 else "")
        self.reason = f"{n} problem{'s' if n != 1 else ''}: {shown}"
        Exception.__init__(self, f"manifest {self.path}: {self.reason}")

    def __reduce__(self):  # picklable (across a process pool) with its fields
        return (type(self), (self.path, self.problems, self.line))


class FitError(FacemorphError, RuntimeError):
    """The fit diverged or produced inverted elements.

    ``history`` holds the iterations done so far, ``elements`` the identifiers of inverted elements, and
    ``mesh`` the rejected state (for diagnosis only; it is never returned as a result).
    """

    def __init__(
        self, message: str, history: list[dict] | None = None, elements: Sequence[int] = (), mesh: HermiteMesh | None = None
    ):
        super().__init__(message)
        self.history = list(history or [])
        self.elements = list(elements)
        self.mesh = mesh


class LandmarkError(FacemorphError, ValueError):
    """Landmarks that cannot be used: too few, unmatched names, collinear, NaN. ``names`` lists the culprits."""

    def __init__(self, message: str, names: Iterable[str] = ()):
        super().__init__(message)
        self.names = list(names)


class PopulationError(MeshError):
    """Customized models that cannot be pooled (no subjects, different topology); ``subject`` names the culprit."""

    def __init__(self, message: str, subject: str | None = None):
        super().__init__(message)
        self.subject = subject


class ResourceError(FacemorphError, MemoryError):
    """The work would need more memory than the machine has; the message gives both and what to do."""


class TemplateError(FacemorphError, ValueError):
    """A surface or landmarks that a face model cannot be built on; the message says why."""


class UnitsWarning(UserWarning):
    """A scan's (or landmarks') units were inferred from its size and the coordinates rescaled."""


# ------------------------------------------------------------------------------------------------ shape checks
#: One dimension of a :func:`check_shape` spec: an exact size, a label (any size, shown by name) or ``...``.
Dim = int | str | EllipsisType


def _spec_text(spec: Sequence[Any]) -> str:
    parts = ["..." if d is Ellipsis else str(d) for d in spec]
    return "(" + ", ".join(parts) + ("," if len(parts) == 1 else "") + ")"


def _shape_matches(shape: tuple[int, ...], spec: tuple, nonempty: bool) -> bool:
    batched = bool(spec) and spec[0] is Ellipsis
    fixed = spec[1:] if batched else spec
    if any(d is Ellipsis for d in fixed):
        raise TypeError(f"check_shape: '...' may only lead a shape spec, got {spec!r}")  # a caller's bug
    if (len(shape) < len(fixed)) if batched else (len(shape) != len(fixed)):
        return False
    tail = shape[len(shape) - len(fixed):]
    if any(isinstance(d, int) and n != d for n, d in zip(tail, fixed)):
        return False
    return not (nonempty and fixed and tail[0] == 0)


def check_shape(
    name: str,
    value: Any,
    spec: Sequence[Dim],
    *,
    error: type[Exception] = MeshError,
    nonempty: bool = False,
    prefix: str = "",
    suffix: str = "",
) -> None:
    """Raise ``error`` when ``value.shape`` does not fit ``spec``; return ``None`` when it does.

    Only ``value.shape`` is read (a tensor, an array, anything with a shape tuple), so the check never
    synchronizes a device nor copies data. ``spec`` is a tuple of dimensions:

    - an ``int``: exactly that size;
    - a ``str`` (``"N"``, ``"P"``): any size, the label shown in the message;
    - ``...`` (only first): any number (zero or more) of leading batch dimensions.

    ``nonempty=True`` also requires the first non-batch dimension to be > 0 (the message says
    ``with N > 0``). The message is ``{prefix}{name} must have shape {spec}[ with N > 0], got {shape}{suffix}``,
    e.g. ``check_shape("points", p, (..., "N", 3))`` raises ``MeshError("points must have shape (..., N, 3),
    got (4, 2)")``.

    Example::

        check_shape("params", params, (..., mesh.n_params, 3))
        check_shape("vertices", V, ("V", 3), error=TemplateError, nonempty=True)
    """
    shape = tuple(value.shape)  # torch.Size or a numpy shape; nothing else is read, so no device sync
    spec = tuple(spec)
    if _shape_matches(shape, spec, nonempty):
        return
    fixed = spec[1:] if spec and spec[0] is Ellipsis else spec
    cond = f" with {fixed[0]} > 0" if nonempty and fixed else ""
    raise error(f"{prefix}{name} must have shape {_spec_text(spec)}{cond}, got {shape}{suffix}")


def require(module: str, extra: str, feature: str):
    """Import an optional dependency or raise :class:`MissingDependencyError` saying how to install it."""
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise MissingDependencyError(
            f"{feature} needs the optional dependency {module!r}: pip install 'facemorph[{extra}]'"
        ) from exc
