"""The house rules of facemorph's errors: one module holds them all, re-exports are the same objects, the
shape check's messages, and no user-facing bare ``raise ValueError(`` creeps back into the package."""

from __future__ import annotations

import ast
import importlib
import inspect
import re
from pathlib import Path

import numpy as np
import pytest
import torch

import facemorph
from facemorph import errors
from facemorph.errors import (
    ConfigError,
    FacemorphError,
    MeshError,
    TemplateError,
    UnitsWarning,
    check_shape,
)

PACKAGE = Path(facemorph.__file__).parent

#: (module, name) of every exception a module re-exports from :mod:`facemorph.errors`.
RE_EXPORTS = [
    ("facemorph", "FacemorphError"),
    ("facemorph", "FileFormatError"),
    ("facemorph", "InvertedElementError"),
    ("facemorph", "MeshError"),
    ("facemorph", "MissingDependencyError"),
    ("facemorph", "OutsideHostError"),
    ("facemorph", "FitError"),
    ("facemorph.config", "ConfigError"),
    ("facemorph.runs.config", "ConfigError"),
    ("facemorph.resources", "ResourceError"),
    ("facemorph.fit", "FitError"),
    ("facemorph.fit.options", "FitError"),
    ("facemorph.population", "PopulationError"),
    ("facemorph.population.stats", "PopulationError"),
    ("facemorph.io.scans", "UnitsWarning"),
    ("facemorph.io.landmarks", "LandmarkError"),
    ("facemorph.scan.registration", "LandmarkError"),
    ("facemorph.template", "TemplateError"),
    ("facemorph.template.errors", "TemplateError"),
]

#: The bare ``raise ValueError(`` left in the package, each a programming assert (never user-caused):
#: ``hermite.py`` is the basis kernel, whose callers check user input first (with MeshError);
#: ``ElementQuadratic.__add__`` is only used by the fit's own code. Add to this list only with such a reason.
ALLOWED_VALUE_ERRORS = {
    ("mesh/hermite.py", 'raise ValueError(f"derivative order must be >= 0, got {order}")'),
    ("mesh/hermite.py", 'raise ValueError(f"unknown basis kind {kind!r}; expected one of {sorted(BASIS_KINDS)}")'),
    ("mesh/hermite.py", 'raise ValueError(f"xi has last dimension {xi.shape[-1]}, expected {d} for basis {basis}")'),
    ("mesh/hermite.py", 'raise ValueError(f"derivative multi-index {tuple(a)} has length {len(a)}, expected {d}")'),
    ("mesh/hermite.py", 'raise ValueError(f"only 1, 2 or 3 dimensions are supported, got {len(f)}")'),
    ("mesh/hermite.py", 'raise ValueError(f"Gauss rule needs n >= 1 points, got {n}")'),
    ("fit/objective/quadratic.py", 'raise ValueError("add shifted forms via .unshifted(mesh) first")'),
    ("fit/objective/quadratic.py", 'raise ValueError("forms over different local DOFs do not add")'),
}


def _classes_of_errors_module():
    return [obj for _, obj in inspect.getmembers(errors, inspect.isclass) if obj.__module__ == errors.__name__]


def test_every_class_in_errors_is_a_facemorph_error_or_a_user_warning():
    classes = _classes_of_errors_module()
    assert len(classes) >= 14
    for cls in classes:
        if issubclass(cls, Warning):
            assert issubclass(cls, UserWarning), cls
        else:
            assert issubclass(cls, FacemorphError), cls
    assert set(errors.__all__) >= {c.__name__ for c in classes}


def test_errors_module_imports_nothing_from_the_package():
    """errors.py must import nothing from facemorph at run time (every module imports it: no cycles)."""
    tree = ast.parse((PACKAGE / "errors.py").read_text(encoding="utf-8"))
    typing_only = {id(n) for b in ast.walk(tree) if isinstance(b, ast.If) and "TYPE_CHECKING" in ast.unparse(b.test)
                   for n in ast.walk(b)}
    for node in ast.walk(tree):
        if isinstance(node, (ast.Import, ast.ImportFrom)) and id(node) not in typing_only:
            names = [node.module or ""] if isinstance(node, ast.ImportFrom) else [a.name for a in node.names]
            assert getattr(node, "level", 0) == 0 and not any(n.startswith("facemorph") for n in names), ast.unparse(node)


def test_no_exception_class_is_defined_outside_errors():
    """Every exception (and warning) class lives in facemorph/errors.py; ``_YamlProblem`` is config.py's private
    signal between its YAML loader and :func:`load_yaml` (turned into a FileFormatError there, never raised out)."""
    found = []
    for path in sorted(PACKAGE.rglob("*.py")):
        rel = path.relative_to(PACKAGE).as_posix()
        if rel == "errors.py":
            continue
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.ClassDef):
                bases = " ".join(ast.unparse(b) for b in node.bases)
                if re.search(r"(Error|Exception|Warning)\b", bases) and (rel, node.name) != ("config.py", "_YamlProblem"):
                    found.append(f"{rel}: class {node.name}({bases})")
    assert not found, "define exceptions in facemorph/errors.py and re-export them:\n" + "\n".join(found)


@pytest.mark.parametrize("module, name", RE_EXPORTS)
def test_re_exports_are_the_same_object(module, name):
    mod = importlib.import_module(module)
    assert getattr(mod, name) is getattr(errors, name)
    if hasattr(mod, "__all__") and module != "facemorph.fit.options":
        assert name in mod.__all__, f"{module}.__all__ lacks {name}"


def test_value_errors_stay_value_errors():
    """The bad-value errors also subclass ValueError, so ``except ValueError`` callers keep working."""
    for name in ("MeshError", "ConfigError", "FileFormatError", "LandmarkError", "PopulationError", "TemplateError",
                 "InvertedElementError", "OutsideHostError"):
        assert issubclass(getattr(errors, name), ValueError), name
    assert issubclass(errors.FitError, RuntimeError)
    assert issubclass(errors.ResourceError, MemoryError)
    assert issubclass(errors.WriteError, OSError)
    assert issubclass(errors.MissingDependencyError, ImportError)
    assert issubclass(UnitsWarning, UserWarning)


def test_no_new_bare_value_errors():
    """User-caused errors raise a FacemorphError subclass; only the listed programming asserts stay ValueError."""
    found = set()
    for path in sorted(PACKAGE.rglob("*.py")):
        rel = path.relative_to(PACKAGE).as_posix()
        for line in path.read_text(encoding="utf-8").splitlines():
            if re.search(r"\braise\s+ValueError\s*\(", line):
                found.add((rel, line.strip()))
    new = found - ALLOWED_VALUE_ERRORS
    assert not new, ("raise a FacemorphError subclass (MeshError, ConfigError, ...) for these, or list them in "
                     "ALLOWED_VALUE_ERRORS with the reason they are programming asserts:\n"
                     + "\n".join(f"facemorph/{r}: {ln}" for r, ln in sorted(new)))


# ------------------------------------------------------------------------------------------------ check_shape
@pytest.mark.parametrize(
    "value, spec, kwargs, message",
    [
        (torch.zeros(4, 2), (..., "P", 3), {}, r"^params must have shape \(\.\.\., P, 3\), got \(4, 2\)$"),
        (torch.zeros(3), (..., "P", 3), {}, r"^params must have shape \(\.\.\., P, 3\), got \(3,\)$"),
        (torch.zeros(2, 7, 3), (..., 5, 3), {}, r"^params must have shape \(\.\.\., 5, 3\), got \(2, 7, 3\)$"),
        (np.zeros(4), (5,), {}, r"^params must have shape \(5,\), got \(4,\)$"),
        (np.zeros((2, 4, 3)), ("N", 3), {}, r"^params must have shape \(N, 3\), got \(2, 4, 3\)$"),
        (torch.zeros(0, 3), ("N", 3), {"nonempty": True, "prefix": "subject 2: "},
         r"^subject 2: params must have shape \(N, 3\) with N > 0, got \(0, 3\)$"),
        (np.zeros((0, 3)), ("V", 3), {"nonempty": True, "suffix": ": the surface is empty"},
         r"^params must have shape \(V, 3\) with V > 0, got \(0, 3\): the surface is empty$"),
    ],
)
def test_check_shape_messages(value, spec, kwargs, message):
    with pytest.raises(MeshError, match=message):
        check_shape("params", value, spec, **kwargs)


@pytest.mark.parametrize(
    "shape, spec",
    [((5, 3), (..., 5, 3)), ((2, 4, 5, 3), (..., 5, 3)), ((3,), (..., 3)), ((7, 3), ("N", 3)), ((4,), (4,)),
     ((0, 3), ("N", 3)), ((), ())],
)
def test_check_shape_accepts(shape, spec):
    assert check_shape("x", np.zeros(shape), spec) is None


def test_check_shape_error_class_and_no_data_read():
    with pytest.raises(TemplateError, match="surface vertices"):
        check_shape("surface vertices", np.zeros((3, 2)), ("V", 3), error=TemplateError)
    with pytest.raises(ConfigError):
        check_shape("x", np.zeros(2), (3,), error=ConfigError)
    # A meta tensor has a shape and no data: the check reads only .shape (no device sync, no copy).
    meta = torch.empty(2, 5, 3, device="meta")
    check_shape("params", meta, (..., 5, 3))
    with pytest.raises(MeshError, match=r"got \(2, 5, 3\)"):
        check_shape("params", meta, ("N", 3))
    with pytest.raises(TypeError, match="may only lead"):
        check_shape("x", np.zeros(3), (3, ...))


def test_check_shape_messages_used_by_the_package():
    """Messages that callers (and the tests) match on, as the package now raises them."""
    from facemorph.mesh.builders import box_mesh

    m = box_mesh((1, 1, 1))
    with pytest.raises(MeshError, match=rf"^params must have shape \(\.\.\., {m.n_params}, 3\), got \(2, 3\)$"):
        m.with_params(torch.zeros(2, 3, dtype=m.dtype))
    with pytest.raises(MeshError, match=r"^params must have shape \(\.\.\., P, 3\), got \(4,\)$"):
        facemorph.HermiteMesh(torch.zeros(4), m.basis, m.dof_index, m.dof_coef, m.element_nodes)
