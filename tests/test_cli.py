"""The facemorph command line: info, convert, example; exit codes and messages."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from facemorph import __version__, cli
from facemorph.io import read_mesh
from facemorph.io.exformat import write_ex
from facemorph.mesh.builders import box_mesh, shell_mesh

ROOT = Path(__file__).resolve().parents[1]


def run(*args: str, cwd=None) -> subprocess.CompletedProcess:
    """``python -m facemorph ARGS`` in a fresh interpreter (real exit codes, stdout and stderr)."""
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return subprocess.run(
        [sys.executable, "-m", "facemorph", *args], capture_output=True, text=True, cwd=cwd, env=env, timeout=300
    )


@pytest.fixture(scope="module")
def shell_file(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("cli") / "shell.exf"
    write_ex(shell_mesh((4, 3, 1)), path)
    return path


def _legacy_cube(folder: Path) -> Path:
    """A legacy (EX Version 1) ``cube.exnode`` + ``cube.exelem`` pair: one trilinear 2 × 1 × 1 mm element."""
    node = [" Group name: cube", " #Fields=1", " 1) coordinates, coordinate, rectangular cartesian, #Components=3"]
    node += [f"   {c}.  Value index= {i + 1}, #Derivatives= 0" for i, c in enumerate("xyz")]
    for n in range(8):
        node += [f" Node:            {n + 1}", f"    {2.0 * (n & 1)}  {float((n >> 1) & 1)}  {float((n >> 2) & 1)}"]
    elem = [" Group name: cube", " Shape.  Dimension=3", " #Scale factor sets= 0", " #Nodes=           8", " #Fields=1",
            " 1) coordinates, coordinate, rectangular cartesian, #Components=3"]  # fmt: skip
    for c in "xyz":
        elem += [f"   {c}.  l.Lagrange*l.Lagrange*l.Lagrange, no modify, standard node based.", "     #Nodes= 8"]
        for n in range(8):
            elem += [f"      {n + 1}.  #Values=1", "       Value indices:     1", "       Scale factor indices:   0"]
    elem += [" Element:            1 0 0", "   Nodes:", "     1 2 3 4 5 6 7 8"]
    (folder / "cube.exnode").write_text("\n".join(node) + "\n")
    (folder / "cube.exelem").write_text("\n".join(elem) + "\n")
    return folder / "cube.exnode"


# ---------------------------------------------------------------------------------------------- help, version
def test_help_and_version(capsys):
    r = run("--help")
    assert r.returncode == 0 and "info" in r.stdout and "convert" in r.stdout
    assert cli.main(["--version"]) == 0
    assert capsys.readouterr().out.strip() == f"facemorph {__version__}"
    for sub in ("info", "convert", "example"):
        assert cli.main([sub, "--help"]) == 0


def test_usage_errors_exit_2(capsys):
    assert cli.main([]) == 2
    assert cli.main(["frobnicate"]) == 2
    assert cli.main(["info"]) == 2
    assert cli.main(["convert", "a.exf"]) == 2
    assert "usage" in capsys.readouterr().err


# ---------------------------------------------------------------------------------------------- info
def test_info_text(shell_file, capsys):
    assert cli.main(["info", str(shell_file)]) == 0
    out = capsys.readouterr().out
    d = read_mesh(shell_file).describe()
    assert f"elements     {d['elements']}" in out
    assert f"nodes        {d['nodes']}" in out
    assert f"parameters   {d['parameters']}" in out
    assert "c.Hermite*c.Hermite*c.Hermite" in out
    assert f"{d['volume']:.6g} mm³" in out
    assert f"{d['min_jacobian']:.6g}" in out
    for name, s in d["groups"].items():
        line = next(ln for ln in out.splitlines() if ln.split()[:1] == [name])
        assert line.split()[1:] == ["elements", str(s["elements"]), "faces", str(s["faces"]), "nodes", str(s["nodes"])]


def test_info_json_matches_describe(shell_file):
    r = run("info", str(shell_file), "--json")
    assert r.returncode == 0, r.stderr
    assert len(r.stdout.strip().splitlines()) == 1  # ONE JSON object
    got = json.loads(r.stdout)
    assert {"elements", "nodes", "groups", "volume", "min_jacobian", "bbox"} <= set(got)
    want = shell_mesh((4, 3, 1)).describe()
    for k in ("elements", "nodes", "parameters", "basis", "groups"):
        assert got[k] == want[k], k
    np.testing.assert_allclose(got["volume"], want["volume"], rtol=1e-12)
    np.testing.assert_allclose(got["min_jacobian"], want["min_jacobian"], rtol=1e-12)
    np.testing.assert_allclose(got["bbox"], want["bbox"], rtol=1e-12, atol=1e-9)
    assert set(got["groups"]) >= {"skin", "deep"}


def test_info_json_field_option(tmp_path, capsys):
    path = tmp_path / "box.exf"
    write_ex(box_mesh((1, 1, 1), size=(2.0, 3.0, 4.0)), path, field="geometry")
    assert cli.main(["info", str(path), "--field", "geometry", "--json"]) == 0
    got = json.loads(capsys.readouterr().out)
    assert got["field"] == "geometry" and got["elements"] == 1
    np.testing.assert_allclose(got["volume"], 24.0, rtol=1e-12)


# ---------------------------------------------------------------------------------------------- convert
def test_convert_ex_to_ex_is_faithful(shell_file, tmp_path):
    out = tmp_path / "again.exf"
    assert cli.main(["convert", str(shell_file), str(out)]) == 0
    a, b = read_mesh(shell_file), read_mesh(out)
    assert a.same_topology(b)
    torch.testing.assert_close(a.params, b.params, rtol=0, atol=0)
    np.testing.assert_array_equal(a.node_ids, b.node_ids)
    np.testing.assert_array_equal(a.element_ids, b.element_ids)
    assert {k: g.sizes() for k, g in a.groups.items()} == {k: g.sizes() for k, g in b.groups.items()}


def test_convert_legacy_to_exf(tmp_path, capsys):
    legacy = _legacy_cube(tmp_path)
    out = tmp_path / "cube.exf"
    assert cli.main(["convert", str(legacy), str(out)]) == 0
    m = read_mesh(out)
    assert m.n_elements == 1 and m.basis == ("linear",) * 3 and "cube" in m.groups
    np.testing.assert_allclose(float(m.volume()), 2.0, rtol=1e-12)
    assert "EX Version: 3" in out.read_text().splitlines()[0]


@pytest.mark.parametrize("suffix", [".vtu", ".vtp", ".ply", ".obj", ".stl"])
def test_convert_to_view_formats(shell_file, tmp_path, suffix, capsys):
    pv = pytest.importorskip("pyvista")
    trimesh = pytest.importorskip("trimesh")
    out = tmp_path / f"shell{suffix}"
    assert cli.main(["convert", str(shell_file), str(out), "--resolution", "2"]) == 0
    assert capsys.readouterr().out.strip() == f"wrote {out}"
    m = read_mesh(shell_file)
    if suffix == ".vtu":
        g = pv.read(out)
        assert g.n_cells == m.n_elements * 8
        np.testing.assert_allclose(g.compute_cell_sizes().cell_data["Volume"].sum(), float(m.volume()), rtol=0.05)
    elif suffix == ".vtp":
        s = pv.read(out)
        assert s.n_cells == 2 * 4 * len(m.external_faces())
    else:
        s = trimesh.load(out, force="mesh")
        assert s.is_watertight and s.volume > 0
        assert len(s.faces) == 2 * 4 * len(m.external_faces())


def test_convert_group_surface(shell_file, tmp_path):
    trimesh = pytest.importorskip("trimesh")
    out = tmp_path / "skin.stl"
    assert cli.main(["convert", str(shell_file), str(out), "--group", "skin", "--resolution", "3"]) == 0
    s = trimesh.load(out, force="mesh")
    assert len(s.vertices) == (4 * 3 + 1) * (3 * 3 + 1)


# ---------------------------------------------------------------------------------------------- bad input
def _one_line_error(code: int, stderr: str) -> str:
    assert code == 2, (code, stderr)
    lines = stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in stderr, stderr
    assert lines[0].startswith("facemorph: error: ")
    return lines[0]


def test_missing_file(tmp_path, capsys):
    missing = tmp_path / "nope.exf"
    r = run("info", str(missing))  # once through a real process: the exit status itself
    assert str(missing) in _one_line_error(r.returncode, r.stderr)
    code = cli.main(["convert", str(missing), str(tmp_path / "out.vtu")])
    assert str(missing) in _one_line_error(code, capsys.readouterr().err)
    assert not (tmp_path / "out.vtu").exists()


def test_malformed_file(tmp_path, capsys):
    bad = tmp_path / "bad.exf"
    bad.write_text("EX Version: 3\nRegion: /\n!#nodeset nodes\nDefine node template: node1\nShape. Dimension=zero\n")
    r = run("info", str(bad))
    assert str(bad) in _one_line_error(r.returncode, r.stderr)
    code = cli.main(["convert", str(bad), str(tmp_path / "out.exf")])
    assert str(bad) in _one_line_error(code, capsys.readouterr().err)
    assert not (tmp_path / "out.exf").exists()
    # --verbose adds the traceback, same exit code.
    assert cli.main(["--verbose", "info", str(bad)]) == 2
    assert "Traceback" in capsys.readouterr().err


def test_bad_options_and_formats(shell_file, tmp_path, capsys):
    assert cli.main(["convert", str(shell_file), str(tmp_path / "x.stl"), "--group", "nope"]) == 2
    assert "no group 'nope'" in capsys.readouterr().err
    assert cli.main(["convert", str(shell_file), str(tmp_path / "x.xyz")]) == 2
    assert "unsupported output format" in capsys.readouterr().err
    assert cli.main(["convert", str(shell_file), str(tmp_path / "x.exf"), "--group", "skin"]) == 2
    assert cli.main(["convert", str(shell_file), str(tmp_path / "x.vtu"), "--resolution", "0"]) == 2
    assert cli.main(["info", str(shell_file), "--field", "nope"]) == 2
    assert list(tmp_path.iterdir()) == []


def test_internal_failure_exit_1(shell_file, monkeypatch, capsys):
    def boom(*a, **k):
        raise RuntimeError("kaboom")

    monkeypatch.setattr(cli.files, "read", boom)
    assert cli.main(["info", str(shell_file)]) == 1
    err = capsys.readouterr().err
    assert "internal error: RuntimeError: kaboom" in err and "Traceback" not in err
    assert cli.main(["info", str(shell_file), "-v"]) == 1
    assert "Traceback" in capsys.readouterr().err


# ---------------------------------------------------------------------------------------------- example
def test_example_then_info(tmp_path):
    out = tmp_path / "example" / "shell.exf"
    assert cli.main(["example", "shell", "-o", str(out), "--shape", "4", "2", "1"]) == 0
    m = read_mesh(out)
    assert m.n_elements == 8 and "skin" in m.groups
    assert cli.main(["example", "box", "-o", str(tmp_path / "box.vtu"), "--size", "2", "1", "1"]) == 0
