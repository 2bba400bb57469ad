"""End-to-end: `facemorph fit-surface` and `facemorph embed` on real files, and their exit codes."""

import json

import numpy as np
import pytest
import torch

from facemorph.cli import main
from facemorph.io.exformat import read_ex, write_ex
from facemorph.io.points import read_points, write_points
from facemorph.mesh.builders import box_mesh, shell_mesh
from facemorph.mesh.synthetic import make_case


@pytest.fixture(scope="module")
def case_files(tmp_path_factory):
    d = tmp_path_factory.mktemp("fit")
    case = make_case("cheek", mesh=shell_mesh((6, 4, 1)), n_points=1500, seed=5)
    write_ex(case.mesh, d / "ref.exf")
    np.save(d / "points.npy", case.points.numpy())
    write_points(case.points.numpy(), d / "points.csv")
    return d, case


def test_fit_surface_json_and_output(case_files, capsys):
    d, case = case_files
    rc = main(["fit-surface", str(d / "ref.exf"), str(d / "points.npy"), "--group", "skin", "-o", str(d / "fit.exf"),
               "--json", "-q", "max_outer=3", "volume_local=100"])
    out = capsys.readouterr().out
    assert rc == 0, out
    m = json.loads(out)
    for k in ("rms_initial", "rms_final", "max_final", "volume_change_percent", "min_jacobian", "iterations", "time_s"):
        assert k in m
    assert m["rms_final"] < 0.5 * m["rms_initial"]
    fitted = read_ex(d / "fit.exf")
    assert fitted.same_topology(case.mesh)
    assert np.array_equal(fitted.element_ids, case.mesh.element_ids) and np.array_equal(fitted.node_ids, case.mesh.node_ids)
    assert sorted(fitted.groups) == sorted(case.mesh.groups)
    assert not torch.allclose(fitted.params, case.mesh.params)


def test_fit_surface_bad_input_exit_codes(case_files, tmp_path, capsys):
    d, _ = case_files
    ref, pts = str(d / "ref.exf"), str(d / "points.csv")
    assert main(["fit-surface", ref, pts, "-o", str(tmp_path / "x.exf"), "volume_locl=3"]) == 2
    err = capsys.readouterr().err
    assert "volume_locl" in err and "volume_local" in err  # the suggestion
    assert main(["fit-surface", ref, pts, "-o", str(tmp_path / "x.exf"), "max_outer=two"]) == 2
    assert "max_outer" in capsys.readouterr().err
    assert main(["fit-surface", ref, str(tmp_path / "missing.npy"), "-o", str(tmp_path / "x.exf")]) == 2
    bad = tmp_path / "bad.csv"
    bad.write_text("x,y,z\n1,2,3\n4,nan,6\n")
    assert main(["fit-surface", ref, str(bad), "-o", str(tmp_path / "x.exf")]) == 2
    assert "bad.csv" in capsys.readouterr().err
    assert main(["fit-surface", ref, pts, "--group", "nose", "-o", str(tmp_path / "x.exf")]) == 2
    assert not (tmp_path / "x.exf").exists()


def test_fit_surface_failed_fit_exit_code(tmp_path, capsys):
    """A fit that inverts elements exits 3 (a failed fit), not 2 (bad input), and writes nothing."""
    m = shell_mesh((3, 2, 1))
    write_ex(m, tmp_path / "ref.exf")
    t = m.tessellate("skin", 4)
    pts = t.vertices.detach().numpy()
    # skin data pulled 40 mm inward: through the 15 mm tissue, past the deep surface
    pts = pts - 40 * pts / np.linalg.norm(pts, axis=1, keepdims=True)
    np.save(tmp_path / "p.npy", pts)
    rc = main(["fit-surface", str(tmp_path / "ref.exf"), str(tmp_path / "p.npy"), "-o", str(tmp_path / "out.exf"),
               "volume_local=0", "volume_smoothing=0", "exclude_boundary=false", "normal_angle=null", "max_outer=3"])
    assert rc == 3, capsys.readouterr()
    assert "inverted" in capsys.readouterr().err
    assert not (tmp_path / "out.exf").exists()


def test_embed_command_transfers_meshes_points_and_surfaces(tmp_path):
    host = box_mesh((2, 2, 1), size=(40.0, 40.0, 10.0))
    A = torch.tensor([[1.1, 0.1, 0.0], [0.0, 0.9, 0.2], [0.05, 0.0, 1.2]], dtype=torch.float64)
    vals = torch.as_tensor(host.param_label == 0)[:, None]
    deformed = host.with_params(host.params @ A.T + vals * torch.tensor([1.0, -2.0, 3.0], dtype=torch.float64))
    write_ex(host, tmp_path / "ref.exf")
    write_ex(deformed, tmp_path / "def.exf")
    slave = box_mesh((2, 1, 1), size=(20.0, 10.0, 4.0), origin=(5.0, 10.0, 3.0))
    write_ex(slave, tmp_path / "muscle.exf")
    g = np.random.default_rng(0)
    pts = g.uniform([1, 1, 1], [39, 39, 9], size=(50, 3))
    write_points(pts, tmp_path / "pts.csv")
    import trimesh

    tm = trimesh.creation.icosphere(subdivisions=1, radius=3.0)
    tm.apply_translation([20, 20, 5])
    tm.export(tmp_path / "ball.ply")
    out = tmp_path / "out"
    rc = main(["embed", "--host-ref", str(tmp_path / "ref.exf"), "--host-deformed", str(tmp_path / "def.exf"),
               str(tmp_path / "muscle.exf"), str(tmp_path / "pts.csv"), str(tmp_path / "ball.ply"), "-o", str(out)])
    assert rc == 0
    moved = read_ex(out / "muscle.exf")
    expect = slave.params @ A.T + torch.as_tensor(slave.param_label == 0)[:, None] * torch.tensor([1.0, -2.0, 3.0], dtype=torch.float64)
    torch.testing.assert_close(moved.params, expect, atol=1e-9, rtol=0)
    mp, _ = read_points(out / "pts.csv")
    np.testing.assert_allclose(mp, pts @ A.numpy().T + [1.0, -2.0, 3.0], atol=1e-9)
    ball = trimesh.load(out / "ball.ply", process=False)
    np.testing.assert_allclose(ball.vertices, tm.vertices @ A.numpy().T + [1.0, -2.0, 3.0], atol=1e-4)
    # a slave outside the host: exit 2, named
    write_points(np.array([[100.0, 0, 0]]), tmp_path / "far.csv")
    assert main(["embed", "--host-ref", str(tmp_path / "ref.exf"), "--host-deformed", str(tmp_path / "def.exf"),
                 str(tmp_path / "far.csv"), "-o", str(out)]) == 2


def test_overrides_are_typed():
    from facemorph.config import ConfigError, apply_overrides, parse_overrides
    from facemorph.fit import FitOptions

    o = apply_overrides(FitOptions(), parse_overrides(["volume_local=1e-5", "alpha=[0.1, 0.2]", "cutoff=null", "fixed=[deep]"]))
    assert o.volume_local == 1e-5 and o.alpha == (0.1, 0.2) and o.cutoff is None and o.fixed == ("deep",)
    for bad in (["alpha=[1]"], ["max_outer=1.5"], ["exclude_boundary=3"], ["volume_local=abc"], ["nokey"]):
        with pytest.raises(ConfigError):
            apply_overrides(FitOptions(), parse_overrides(bad))
