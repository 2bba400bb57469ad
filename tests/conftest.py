"""Shared test fixtures (the kornia pattern): ``dtype`` and ``device`` are parametrised for every test
that asks for them, ``rng`` / ``torch_rng`` are seeded generators.

    pytest --dtype float64            # only float64 (default: float64,float32)
    pytest --device cpu               # only the CPU (default: cpu, plus cuda when available)
"""

from __future__ import annotations

import importlib.util
import os
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

os.environ.setdefault("PYVISTA_OFF_SCREEN", "true")

_DTYPES = {"float64": torch.float64, "float32": torch.float32}


def _default_devices() -> str:
    return "cpu,cuda" if torch.cuda.is_available() else "cpu"


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption("--dtype", default="float64,float32", help="comma-separated dtypes for the dtype fixture")
    parser.addoption("--device", default=None, help="comma-separated devices for the device fixture")


def _parametrized_by_test(metafunc: pytest.Metafunc, name: str) -> bool:
    """Whether the test parametrises ``name`` itself (then the test's own values win)."""
    for mark in metafunc.definition.iter_markers("parametrize"):
        names = mark.args[0] if mark.args else mark.kwargs.get("argnames", "")
        names = [n.strip() for n in names.split(",")] if isinstance(names, str) else list(names)
        if name in names:
            return True
    return False


def pytest_generate_tests(metafunc: pytest.Metafunc) -> None:
    if "dtype" in metafunc.fixturenames and not _parametrized_by_test(metafunc, "dtype"):
        names = [s.strip() for s in metafunc.config.getoption("--dtype").split(",") if s.strip()]
        bad = [n for n in names if n not in _DTYPES]
        if bad:
            raise pytest.UsageError(f"--dtype: unknown {bad}; choose from {sorted(_DTYPES)}")
        metafunc.parametrize("dtype", [_DTYPES[n] for n in names], ids=names)
    if "device" in metafunc.fixturenames and not _parametrized_by_test(metafunc, "device"):
        names = [s.strip() for s in (metafunc.config.getoption("--device") or _default_devices()).split(",")]
        metafunc.parametrize("device", [torch.device(n) for n in names if n], ids=[n for n in names if n])


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", "slow: a long test (deselect with -m 'not slow')")
    if not any(str(m).split(":")[0].strip() == "network" for m in config.getini("markers")):
        config.addinivalue_line("markers", "network: fetches real data from PyPI once (cached; runs in CI)")


@pytest.fixture
def rng() -> np.random.Generator:
    """A numpy generator with a fixed seed (fresh for every test)."""
    return np.random.default_rng(20130601)


@pytest.fixture
def torch_rng() -> torch.Generator:
    """A CPU torch generator with a fixed seed (fresh for every test)."""
    return torch.Generator().manual_seed(20130601)


def tolerance(dtype: torch.dtype) -> dict:
    """``rtol``/``atol`` suited to ``dtype`` for ``torch.testing.assert_close``."""
    return {"rtol": 1e-10, "atol": 1e-10} if dtype == torch.float64 else {"rtol": 1e-4, "atol": 1e-4}


@pytest.fixture
def tol(request) -> dict:
    """Tolerances for the test's ``dtype`` (float64 when the test has none)."""
    dtype = request.node.callspec.params.get("dtype", torch.float64) if hasattr(request.node, "callspec") else torch.float64
    return tolerance(dtype)


BENCH_DIR = Path(__file__).resolve().parents[1] / "bench"


def load_bench(name: str):
    """Import ``bench/<name>.py`` as a module (bench scripts are not a package), registered in sys.modules."""
    spec = importlib.util.spec_from_file_location(name, BENCH_DIR / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod
