"""The package map (docs/design.md, "Package map"): one folder a pipeline stage, each saying what it is, and a
math core that imports torch and numpy only."""

from __future__ import annotations

import ast
import importlib
import json
import subprocess
import sys
from pathlib import Path

import pytest

import facemorph

PACKAGE = Path(facemorph.__file__).parent

#: The stage folders, in pipeline order.
STAGES = ["mesh", "io", "scan", "fit", "hostmesh", "template", "runs", "batch", "population", "cli"]

#: The math core: importing these loads no facemorph module outside them (errors aside) and, of the
#: third-party packages, none of the edge's.
CORE = ["facemorph", "facemorph.mesh", "facemorph.mesh.builders", "facemorph.mesh.synthetic", "facemorph.fit",
        "facemorph.hostmesh"]
EDGE = ["open3d", "trimesh", "pyvista", "matplotlib", "scipy", "yaml", "mne", "kornia", "dask", "facemorph.io",
        "facemorph.scan", "facemorph.template", "facemorph.runs", "facemorph.cli"]


def test_the_top_level_is_the_stages_and_the_cross_cutting_modules():
    folders = sorted(p.name for p in PACKAGE.iterdir() if p.is_dir() and (p / "__init__.py").exists())
    modules = sorted(p.name for p in PACKAGE.glob("*.py"))
    assert folders == sorted(STAGES)
    assert modules == ["__init__.py", "__main__.py", "config.py", "errors.py", "resources.py", "threads.py", "vis.py"]


@pytest.mark.parametrize("stage", STAGES)
def test_every_stage_says_what_it_is(stage):
    doc = ast.get_docstring(ast.parse((PACKAGE / stage / "__init__.py").read_text(encoding="utf-8")))
    assert doc and 2 <= len(doc.strip().splitlines()) <= 6, f"facemorph/{stage}/__init__.py: a 2-6 line docstring"


def test_the_math_core_imports_torch_and_numpy_only():
    code = ("import json, sys\n" + "".join(f"import {m}\n" for m in CORE)
            + "print(json.dumps(sorted(sys.modules)))")
    loaded = json.loads(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout)
    allowed = ("facemorph.errors", "facemorph.mesh", "facemorph.fit", "facemorph.hostmesh")
    stray = [m for m in loaded if m.startswith("facemorph.") and not any(m == a or m.startswith(a + ".") for a in allowed)]
    assert not stray, stray
    assert not [m for m in loaded if any(m == e or m.startswith(e + ".") for e in EDGE)]


#: What ``facemorph`` exported before the stages moved (the issue: it keeps every name) and the README's main job.
PUBLIC = ["__version__", "HermiteMesh", "MeshGroup", "Marker", "project_to_faces", "embed_points", "Projection",
          "Embedding", "fit_surface", "FitOptions", "FitResult", "FitError", "embed", "embed_many", "Embedded",
          "FacemorphError", "FileFormatError", "InvertedElementError", "MeshError", "MissingDependencyError",
          "OutsideHostError"]
MAIN_JOB = {"load_config": "facemorph.runs.config.load", "run": "facemorph.runs.drivers", "read_mesh": "facemorph.io",
            "write_ex": "facemorph.io.exformat.write"}


def test_the_public_api_keeps_its_names_and_gains_the_main_jobs():
    assert set(PUBLIC) | set(MAIN_JOB) <= set(facemorph.__all__)
    for name in facemorph.__all__:
        assert getattr(facemorph, name) is not None and name in dir(facemorph)
    for name, module in MAIN_JOB.items():
        assert getattr(facemorph, name).__module__ == module
    with pytest.raises(AttributeError, match="no attribute 'nonesuch'"):
        facemorph.nonesuch  # noqa: B018
    # the stage package and the function keep their names apart: facemorph.runs is the package
    runs = importlib.import_module("facemorph.runs")
    assert facemorph.run is runs.run and callable(facemorph.run)


def test_the_main_job_names_load_their_stage_on_first_use():
    code = ("import sys, facemorph; before = 'yaml' in sys.modules or 'facemorph.runs' in sys.modules; "
            "facemorph.load_config; print(before, 'facemorph.runs' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out == ["False", "True"]


def _stage(module: str) -> str:
    """The stage a dotted module belongs to (``facemorph.fit.projection.closest`` -> ``fit``; a top-level
    module is its own)."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else parts[0]


def test_no_private_name_crosses_a_stage():
    """A leading underscore is private to its stage: siblings in a stage share them, other stages do not."""
    crossing = []
    for f in PACKAGE.rglob("*.py"):
        rel = f.relative_to(PACKAGE.parent).with_suffix("")
        here = ".".join(rel.parts[:-1] if rel.name == "__init__" else rel.parts)
        pkg = ".".join(rel.parts[:-1])
        for node in ast.walk(ast.parse(f.read_text(encoding="utf-8"))):
            if not isinstance(node, ast.ImportFrom):
                continue
            base = node.module or ""
            if node.level:
                up = pkg.split(".")[: len(pkg.split(".")) - (node.level - 1)]
                base = ".".join(up + ([node.module] if node.module else []))
            if not base.startswith("facemorph"):
                continue
            for a in node.names:
                if a.name.startswith("_") and not a.name.startswith("__") and _stage(base) != _stage(here):
                    crossing.append(f"{here}: {base}.{a.name}")
    assert not crossing, crossing
