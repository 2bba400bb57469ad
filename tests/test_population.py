"""facemorph.population: subject populations from real geometry, and population outputs of a batch
(mean model, per-node spread, principal modes, overview figure)."""

from __future__ import annotations

import json
import pickle
import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from facemorph import cli
from facemorph import population as pop
from facemorph.errors import FileFormatError
from facemorph.io.exformat import read_ex, write_ex
from facemorph.io.landmarks import read_landmarks
from facemorph.io.scans import read_scan
from facemorph.mesh.builders import shell_mesh
from facemorph.runs import shell_face_model

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


# ================================================================================================ make_subjects
@pytest.fixture(scope="module")
def subjects(tmp_path_factory) -> Path:
    """Four subjects (james and mean_face recipes only: no fsaverage model build), s04 corrupt; james (6393
    vertices) stays a mesh, the mean face (53,349) becomes 7000 points."""
    out = tmp_path_factory.mktemp("subjects")
    return pop.make_subjects(out, n=4, seed=3, max_points=7000, corrupt=("s04",))


@pytest.mark.network
def test_make_subjects_is_deterministic(subjects, tmp_path):
    again = pop.make_subjects(tmp_path / "again", n=4, seed=3, max_points=7000, corrupt=("s04",))
    names = sorted(p.name for p in subjects.parent.iterdir())
    assert names == sorted(p.name for p in again.parent.iterdir())
    assert {"subjects.csv", "subjects.json", "s01.ply", "s01.csv", "s04.ply"} <= set(names)
    for n in names:
        assert (subjects.parent / n).read_bytes() == (again.parent / n).read_bytes(), n
    other = pop.make_subjects(tmp_path / "other", n=2, seed=4, max_points=7000)
    assert (other.parent / "s02.ply").read_bytes() != (subjects.parent / "s02.ply").read_bytes()
    assert not list(subjects.parent.glob(".*.tmp*"))  # atomic writes leave no temporaries


@pytest.mark.network
def test_manifest_and_provenance(subjects):
    entries = pop.read_manifest(subjects)
    assert [e.id for e in entries] == ["s01", "s02", "s03", "s04"]
    assert subjects.read_text().splitlines()[0] == "id,scan,landmarks"
    assert "s01.ply" in subjects.read_text()  # relative paths
    meta = json.loads((subjects.parent / "subjects.json").read_text())
    recs = {r["id"]: r for r in meta["subjects"]}
    assert [recs[k]["source"] for k in ("s01", "s02", "s03", "s04")] == ["james", "mean_face", "james", "mean_face"]
    assert [d["kind"] for d in recs["s02"]["deformations"]] == ["sag"]
    assert recs["s02"]["volume_preserving"] and recs["s02"]["volume_ratio"] == 1.0
    assert recs["s04"]["corrupt"]["kind"] == "truncated binary PLY"
    assert recs["s01"]["scan_kind"] == "mesh" and recs["s01"]["faces"] == 12228  # james: 6393 vertices <= max_points
    assert recs["s02"]["scan_kind"] == "points" and recs["s02"]["points"] == 7000
    for e in entries[:3]:
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # written in mm: no units inference warning
            scan = read_scan(e.scan)
        assert scan.units == "mm" and scan.normals is not None
        lms = read_landmarks(e.landmarks)
        # the face model's landmark names, which registration matches by name
        assert {"nasion", "pronasale", "menton", "stomion", "cheilion_left", "exocanthion_right"} <= set(lms)
        assert len(lms) == 69  # 68 iBUG points + stomion
    d = recs["s03"]["deformations"]
    assert [x["kind"] for x in d] == ["stretch", "rigid"]
    assert np.prod(d[0]["factors"]) == pytest.approx(1.0, abs=1e-14)


@pytest.mark.network
def test_landmarks_are_carried_by_the_deformation(subjects):
    meta = json.loads((subjects.parent / "subjects.json").read_text())
    recs = {r["id"]: r for r in meta["subjects"]}
    for sid in ("s02", "s03"):
        r = recs[sid]
        src = pop.source_geometry(r["source"])
        frame = meta["frames"][r["source"]]
        lms = read_landmarks(subjects.parent / r["landmarks"])
        names = list(src.landmarks)
        want = pop.deform(np.stack([src.landmarks[k] for k in names]), frame, r["deformations"])
        got = np.stack([lms[k] for k in names])
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-9)
        moved = np.linalg.norm(got - np.stack([src.landmarks[k] for k in names]), axis=1)
        assert moved.max() > 1.0  # the deformation did something
    # the identity subject is the source itself: mesh vertices unchanged
    s01 = read_scan(subjects.parent / "s01.ply")
    np.testing.assert_array_equal(s01.points, pop.source_geometry("james").vertices)
    np.testing.assert_array_equal(s01.faces, pop.source_geometry("james").faces)
    # s02's scan points are the sag map of a subset of the mean face's vertices
    src = pop.source_geometry("mean_face")
    s02 = read_scan(subjects.parent / "s02.ply")
    keep = np.sort(np.random.default_rng(recs["s02"]["subsample_seed"]).choice(len(src.vertices), 7000, replace=False))
    np.testing.assert_allclose(s02.points, pop.deform(src.vertices[keep], meta["frames"]["mean_face"],
                                                      recs["s02"]["deformations"]), atol=1e-9)


def test_deformations_preserve_volume_exactly(rng):
    frame = {"origin": np.array([1.0, 2.0, 3.0]), "axes": np.linalg.qr(rng.normal(size=(3, 3)))[0]}
    if np.linalg.det(frame["axes"]) < 0:
        frame["axes"][2] *= -1
    x = rng.normal(scale=40.0, size=(50, 3))
    h = 1e-4
    for kind in ("sag", "bulge", "stretch", "scale", "rigid"):
        d = pop._draw(kind, np.random.default_rng(7))
        J = np.stack([(pop.deform(x + h * e, frame, [d]) - pop.deform(x - h * e, frame, [d])) / (2 * h)
                      for e in np.eye(3)], axis=-1)  # (N, 3, 3)
        det = np.linalg.det(J)
        np.testing.assert_allclose(det, pop.deformation_determinant(d), rtol=1e-7)
        if kind in pop.VOLUME_PRESERVING:
            np.testing.assert_allclose(det, 1.0, rtol=1e-7)
    assert pop._draw("scale", np.random.default_rng(7))["factors"] != [1.0, 1.0, 1.0]


@pytest.mark.network
def test_corrupt_subjects_fail_to_read_naming_the_file(subjects):
    bad = subjects.parent / "s04.ply"
    with pytest.raises(FileFormatError, match="s04.ply"):
        read_scan(bad)
    with pytest.raises(Exception, match="unknown subjects s09"):
        pop.make_subjects(subjects.parent / "x", n=2, corrupt=("s09",))


def test_read_manifest_errors(tmp_path):
    p = tmp_path / "m.csv"
    p.write_text("id,scan\na,a.ply\na,b.ply\n")
    with pytest.raises(FileFormatError, match=r"m.csv:3: subject id 'a' appears twice"):
        pop.read_manifest(p)
    p.write_text("name,file\n")
    with pytest.raises(FileFormatError, match="id and scan"):
        pop.read_manifest(p)
    p.write_text("id,scan,landmarks\n# a comment\nb,sub/b.ply,\n")
    (e,) = pop.read_manifest(p)
    assert e.id == "b" and e.scan == (tmp_path / "sub" / "b.ply").resolve() and e.landmarks is None


@pytest.mark.network
def test_fsaverage_subject(tmp_path):
    m = pop.make_subjects(tmp_path, n=1, sources=("fsaverage",), max_points=None)
    (e,) = pop.read_manifest(m)
    scan = read_scan(e.scan)
    lms = read_landmarks(e.landmarks)
    assert scan.is_mesh and scan.n_points > 5000
    assert set(lms) == set(pop._FACE_MODEL_NAMES)  # the face model's own landmarks, carried by the map
    meta = json.loads((tmp_path / "subjects.json").read_text())
    assert meta["subjects"][0]["source"] == "fsaverage"
    assert [d["kind"] for d in meta["subjects"][0]["deformations"]] == ["stretch"]


# ================================================================================================ the maths
def _shell():
    return shell_mesh((3, 2, 1))


def test_pca_recovers_a_known_mode(rng):
    mesh = _shell()
    a = mesh.params.numpy().reshape(-1)
    d = rng.normal(size=a.shape)
    d /= np.linalg.norm(d)
    k = np.array([-2.0, -1.0, 0.5, 1.0, 1.5, 3.0]) * 4.0
    X = a + k[:, None] * d
    res = pop.pca_modes(X)
    assert res.n_modes == 1  # rank one after centring
    assert abs(float(res.components[0] @ d)) == pytest.approx(1.0, abs=1e-12)
    assert res.variance[0] == pytest.approx(np.var(k, ddof=1), rel=1e-12)
    assert res.explained_variance_ratio[0] == pytest.approx(1.0)
    np.testing.assert_allclose(pop.population_mean(X), a + k.mean() * d, rtol=0, atol=1e-12)
    np.testing.assert_allclose(res.mean, X.mean(0), atol=1e-12)
    # the scores are the subjects' coordinates along the mode (up to the sign)
    s = np.sign(res.components[0] @ d)
    np.testing.assert_allclose(res.scores[:, 0] * s, k - k.mean(), atol=1e-9)
    # mode_displacements of the PCA's own block: sigma * v
    np.testing.assert_allclose(pop.mode_displacements(X, res)[0], res.std[0] * res.components[0], atol=1e-9)
    # the +2 sigma shape moves the mean by 2 sigma along d
    np.testing.assert_allclose(np.abs((res.shape(0, 2.0) - res.mean) @ d), 2 * res.std[0], rtol=1e-12)


def test_pca_two_modes_and_small_populations(rng):
    D = 60
    Q = np.linalg.qr(rng.normal(size=(D, 2)))[0]  # two orthonormal directions
    z = np.linalg.qr(np.c_[np.ones(6), rng.normal(size=(6, 2))])[0][:, 1:]  # centred, orthonormal scores
    X = 5.0 + (z * [10.0, 3.0]) @ Q.T
    res = pop.pca_modes(X)
    assert res.n_modes == 2
    for i, s in enumerate([10.0, 3.0]):
        assert abs(res.components[i] @ Q[:, i]) == pytest.approx(1.0, abs=1e-10)
        assert res.variance[i] == pytest.approx(s**2 / 5, rel=1e-10)
    assert res.explained_variance_ratio.sum() == pytest.approx(1.0)
    assert res.explained_variance_ratio[0] == pytest.approx(100 / 109)
    one = pop.pca_modes(X[:1])
    assert one.n_modes == 0 and one.scores.shape == (1, 0)
    two = pop.pca_modes(X[:2])
    assert two.n_modes == 1
    np.testing.assert_allclose(abs(two.components[0] @ (X[1] - X[0])), np.linalg.norm(X[1] - X[0]), rtol=1e-12)
    same = pop.pca_modes(np.repeat(X[:1], 3, axis=0))
    assert same.n_modes == 0


def test_spread_equals_a_naive_loop(rng):
    x = rng.normal(size=(5, 7, 3)) * [1.0, 2.0, 3.0]
    want = np.zeros(7)
    for n in range(7):
        m = sum(x[i, n] for i in range(5)) / 5
        want[n] = np.sqrt(sum(np.sum((x[i, n] - m) ** 2) for i in range(5)) / 5)
    np.testing.assert_allclose(pop.node_spread(x), want, rtol=1e-12)
    assert np.all(pop.node_spread(x[:1]) == 0)
    # node_positions picks each node's value row
    mesh = _shell()
    pos = pop.node_positions(mesh)
    assert pos.shape == (mesh.n_nodes, 3)
    np.testing.assert_array_equal(pos, mesh.params.numpy()[mesh.param_label == 0])


def _affine_params(mesh, A: np.ndarray, t: np.ndarray) -> torch.Tensor:
    """Nodal parameters of the mesh after x -> A x + t: values map affinely, derivatives linearly."""
    u = mesh.params.numpy()
    out = u @ A.T
    out[mesh.param_label == 0] += t
    return torch.as_tensor(out)


def test_mean_of_affine_copies_is_the_affine_map_of_the_mean(rng):
    mesh = _shell()
    maps = [(np.eye(3) + 0.1 * rng.normal(size=(3, 3)), rng.normal(scale=5.0, size=3)) for _ in range(4)]
    copies = [mesh.with_params(_affine_params(mesh, A, t)) for A, t in maps]
    el = torch.tensor([0, 2, 5])
    xi = torch.tensor([[0.2, 0.3, 0.4], [0.5, 0.5, 1.0], [0.9, 0.1, 0.0]], dtype=torch.float64)
    for (A, t), c in zip(maps, copies):  # the DOFs transform linearly: each copy is the affine image
        np.testing.assert_allclose(c.evaluate(el, xi).numpy(), mesh.evaluate(el, xi).numpy() @ A.T + t, atol=1e-10)
    X = pop.parameter_matrix(copies)
    mean = pop.population_mean(X).reshape(-1, 3)
    Abar = np.mean([A for A, _ in maps], axis=0)
    tbar = np.mean([t for _, t in maps], axis=0)
    np.testing.assert_allclose(mean, _affine_params(mesh, Abar, tbar).numpy(), atol=1e-10)
    mm = mesh.with_params(torch.as_tensor(mean))
    np.testing.assert_allclose(mm.evaluate(el, xi).numpy(), mesh.evaluate(el, xi).numpy() @ Abar.T + tbar, atol=1e-10)


# ================================================================================================ summarize
def _fake_run(d: Path, host, muscles, metrics: dict | None = None) -> Path:
    write_ex(host, d / "host.exf")
    for name, m in muscles.items():
        write_ex(m, d / "muscles" / f"{name}.exf")
    (d / "metrics.json").write_text(json.dumps(metrics or {"fit": {"rms_initial": 2.0, "rms_final": 0.5,
                                                                   "volume_change_percent": 0.01}}))
    (d / "DONE").write_text("now\n")
    return d


@pytest.fixture(scope="module")
def affine_batch(tmp_path_factory):
    """A fake batch output folder: 4 subjects = the builtin shell model under known affine maps (host and
    muscles alike), plus one FAILED subject."""
    root = tmp_path_factory.mktemp("batch")
    host, muscles = shell_face_model((4, 3, 1))
    g = np.random.default_rng(11)
    maps = [(np.eye(3) + 0.05 * g.normal(size=(3, 3)), g.normal(scale=3.0, size=3)) for _ in range(4)]
    for i, (A, t) in enumerate(maps):
        h = host.with_params(_affine_params(host, A, t))
        ms = {n: m.with_params(_affine_params(m, A, t)) for n, m in muscles.items()}
        _fake_run(root / "subjects" / f"s{i + 1:02d}", h, ms,
                  {"fit": {"rms_initial": 3.0 + i, "rms_final": 0.5 + 0.1 * i, "volume_change_percent": 0.02 * i}})
    (root / "subjects" / "s05").mkdir()
    (root / "subjects" / "s05" / "FAILED").write_text("fit diverged\n")
    return root, host, muscles, maps


def test_summarize_writes_the_population_outputs(affine_batch, tmp_path):
    root, host, muscles, maps = affine_batch
    done, failed = pop.done_run_dirs(root)
    assert sorted(done) == ["s01", "s02", "s03", "s04"] and failed == {"s05": {"reason": "fit diverged"}}
    out = tmp_path / "population"
    s = pop.summarize(done, out, failed, modes=2, space="parameters")
    assert s["n"] == 4 and s["failed"] == failed and s["n_modes"] == 3
    # the mean model: the affine map of the mean (exactly, as the DOFs are linear), muscles too
    Abar = np.mean([A for A, _ in maps], axis=0)
    tbar = np.mean([t for _, t in maps], axis=0)
    mean_host = read_ex(out / "mean" / "host.exf")
    assert mean_host.same_topology(host) and set(mean_host.groups) == set(host.groups)
    np.testing.assert_allclose(mean_host.params.numpy(), _affine_params(host, Abar, tbar).numpy(), atol=1e-9)
    for name, m in muscles.items():
        mm = read_ex(out / "mean" / "muscles" / f"{name}.exf")
        np.testing.assert_allclose(mm.params.numpy(), _affine_params(m, Abar, tbar).numpy(), atol=1e-9)
    # spread: the naive RMS distance of each node from the mean
    pos = np.stack([pop.node_positions(host, _affine_params(host, A, t).numpy()) for A, t in maps])
    naive = np.sqrt(((pos - pos.mean(0)) ** 2).sum(-1).mean(0))
    np.testing.assert_allclose(np.load(out / "spread.npy"), naive, rtol=1e-9)
    assert s["mean_spread_mm"] == pytest.approx(naive.mean(), rel=1e-9)
    rows = (out / "spread.csv").read_text().splitlines()
    assert rows[0] == "structure,node_id,x,y,z,spread_mm"
    assert len(rows) == 1 + host.n_nodes + sum(m.n_nodes for m in muscles.values())
    pv = pytest.importorskip("pyvista")
    poly = pv.read(out / "spread.vtp")
    sp = np.asarray(poly.point_data["spread"])
    assert poly.n_points > 0 and np.isfinite(sp).all() and sp.max() <= naive.max() * 1.5
    # modes: json, and meshes at mean +- 2 sigma for the first two
    modes = json.loads((out / "modes.json").read_text())
    assert modes["n_modes"] == 3 and len(modes["explained_variance_ratio"]) == 3
    assert sum(modes["explained_variance_ratio"]) == pytest.approx(1.0)
    assert set(modes["modes"][0]["scores"]) == {"s01", "s02", "s03", "s04"}
    for k in (1, 2):
        for tag in ("plus", "minus"):
            m = read_ex(out / "modes" / f"mode{k}_{tag}.exf")
            assert m.same_topology(host)
            for name in muscles:
                assert (out / "modes" / f"mode{k}_{tag}_muscles" / f"{name}.exf").exists()
    assert not (out / "modes" / "mode3_plus.exf").exists()
    plus = read_ex(out / "modes" / "mode1_plus.exf").params.numpy().reshape(-1)
    minus = read_ex(out / "modes" / "mode1_minus.exf").params.numpy().reshape(-1)
    np.testing.assert_allclose(0.5 * (plus + minus), mean_host.params.numpy().reshape(-1), atol=1e-8)
    assert np.linalg.norm(plus - minus) == pytest.approx(4 * modes["std_mm"][0], rel=1e-9)
    # the figure, the summary
    png = (out / "overview.png").read_bytes()
    assert png.startswith(PNG_MAGIC) and len(png) > 20000
    summary = json.loads((out / "population.json").read_text())
    assert summary["subjects"]["s02"]["rms_final_mm"] == pytest.approx(0.6)
    assert "overview.png" in summary["files"] and "mean/host.exf" in summary["files"]
    assert not list(out.rglob(".*.tmp*"))


def test_summarize_small_populations(affine_batch, tmp_path):
    root, host, _, _ = affine_batch
    done, _ = pop.done_run_dirs(root)
    one = pop.summarize({"s01": done["s01"]}, tmp_path / "one", figure=False)
    assert one["n"] == 1 and one["n_modes"] == 0 and one["max_spread_mm"] == 0.0
    assert json.loads((tmp_path / "one" / "modes.json").read_text())["note"].startswith("one subject")
    np.testing.assert_allclose(read_ex(tmp_path / "one" / "mean" / "host.exf").params.numpy(),
                               read_ex(done["s01"] / "host.exf").params.numpy())
    two = pop.summarize({k: done[k] for k in ("s01", "s02")}, tmp_path / "two", modes=3, figure=False,
                        space="nodes")
    assert two["n_modes"] == 1 and two["explained_variance_ratio"] == [pytest.approx(1.0)]
    assert (tmp_path / "two" / "modes" / "mode1_plus.exf").exists()
    assert not (tmp_path / "two" / "modes" / "mode2_plus.exf").exists()
    with pytest.raises(pop.PopulationError, match="no successful subjects"):
        pop.summarize({}, tmp_path / "none", {"s05": {"reason": "x"}})


def test_summarize_names_the_subject_out_of_correspondence(affine_batch, tmp_path):
    root, host, muscles, _ = affine_batch
    done, _ = pop.done_run_dirs(root)
    other_host, other_muscles = shell_face_model((5, 3, 1))
    odd = _fake_run(tmp_path / "odd", other_host, muscles)
    with pytest.raises(pop.PopulationError, match=r"subject odd: its host is not in correspondence.*elements") as e:
        pop.summarize({"s01": done["s01"], "s02": done["s02"], "odd": odd}, tmp_path / "out", figure=False)
    assert e.value.subject == "odd"
    lacking = _fake_run(tmp_path / "lacking", host, {k: v for k, v in muscles.items() if k != "zygomaticus"})
    with pytest.raises(pop.PopulationError, match="subject lacking: other muscles.*missing zygomaticus"):
        pop.summarize({"s01": done["s01"], "lacking": lacking}, tmp_path / "out", figure=False)
    with pytest.raises(FileNotFoundError):
        pop.summarize({"s01": done["s01"], "empty": tmp_path}, tmp_path / "out", figure=False)


@pytest.fixture(scope="module")
def real_batch(tmp_path_factory):
    """Three real runs of the builtin shell (facemorph.runs.run) laid out as a batch output folder."""
    root = tmp_path_factory.mktemp("realbatch")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # small fits: one thread is as fast, and far faster on a shared, loaded machine
    try:
        _real_runs(root)
    finally:
        torch.set_num_threads(threads)
    return root


def _real_runs(root: Path) -> None:
    from facemorph.runs import run
    from facemorph.runs.config import config_from_dict

    for i, case in enumerate(["sag", "cheek", "sag"]):
        cfg = config_from_dict({
            "model": {"builtin": "shell", "shape": [4, 3, 1]},
            "scan": {"synthetic": {"case": case, "points": 1500, "seed": i}},
            "fit": {"max_outer": 2},
            "output": {"figures": False, "formats": ["exf"], "dir": str(root / "subjects" / f"r{i}")},
        })
        run(cfg)


def test_summarize_real_runs(real_batch, tmp_path):
    done, failed = pop.done_run_dirs(real_batch)
    assert sorted(done) == ["r0", "r1", "r2"] and not failed
    s = pop.summarize(done, tmp_path / "pop")
    assert s["n"] == 3 and s["n_modes"] == 2 and s["mean_spread_mm"] > 0
    assert s["subjects"]["r1"]["rms_final_mm"] < s["subjects"]["r1"]["rms_initial_mm"]
    assert set(s["mean"]["muscles"]) == {"zygomaticus", "orbicularis_oris"}
    assert s["mean"]["min_jacobian"] > 0
    assert (tmp_path / "pop" / "overview.png").read_bytes().startswith(PNG_MAGIC)
    host = read_ex(done["r0"] / "host.exf")
    assert read_ex(tmp_path / "pop" / "mean" / "host.exf").same_topology(host)


# ================================================================================================ CLI
def test_cli_population_summarize(real_batch, tmp_path, capsys):
    batch = tmp_path / "batch"
    shutil.copytree(real_batch, batch)
    (batch / "subjects" / "r3").mkdir()  # a run that never finished
    (batch / "subjects" / "r4").mkdir()  # a subject facemorph batch recorded as failed
    (batch / "subjects" / "r4" / "ERROR.json").write_text(json.dumps({"id": "r4", "type": "FileFormatError",
                                                                      "message": "r4.ply: malformed PLY"}))
    assert cli.main(["population", "summarize", str(batch), "--modes", "1"]) == 0
    out = capsys.readouterr().out
    assert "3 subjects pooled, 2 failed (r3, r4)" in out
    s = json.loads((batch / "population" / "population.json").read_text())
    assert s["failed"]["r3"] == {"reason": "incomplete run (no DONE file)"}
    assert s["failed"]["r4"]["reason"] == "FileFormatError: r4.ply: malformed PLY"
    assert (batch / "population" / "modes" / "mode1_plus.exf").exists()
    assert not (batch / "population" / "modes" / "mode2_plus.exf").exists()
    assert cli.main(["population", "summarize", str(batch), "--modes", "2", "--space", "nodes"]) == 0
    assert json.loads((batch / "population" / "modes.json").read_text())["space"] == "nodes"
    assert (batch / "population" / "modes" / "mode2_minus.exf").exists()
    assert cli.main(["population", "summarize", str(batch), "--modes", "1"]) == 0  # stale mode 2 meshes go
    assert not (batch / "population" / "modes" / "mode2_minus.exf").exists()
    assert not (batch / "population" / "modes" / "mode2_minus_muscles").exists()
    assert (batch / "population" / "modes" / "mode1_minus_muscles" / "zygomaticus.exf").exists()
    assert cli.main(["population", "summarize", str(batch), "-o", str(tmp_path / "elsewhere"), "--no-figure"]) == 0
    assert (tmp_path / "elsewhere" / "mean" / "host.exf").exists()
    assert not (tmp_path / "elsewhere" / "overview.png").exists()


def test_cli_population_errors(tmp_path, capsys):
    assert cli.main(["population", "summarize", str(tmp_path / "nope")]) == 2
    assert "not a batch output folder" in capsys.readouterr().err
    (tmp_path / "subjects").mkdir()
    assert cli.main(["population", "summarize", str(tmp_path)]) == 2
    assert "no successful subjects" in capsys.readouterr().err
    assert cli.main(["population"]) == 2
    assert cli.main(["population", "make", str(tmp_path / "p"), "--subjects", "0"]) == 2


@pytest.mark.network
def test_cli_population_make(tmp_path, capsys):
    out = tmp_path / "pop"
    assert cli.main(["population", "make", str(out), "--subjects", "2", "--seed", "1", "--max-points", "2000",
                     "--corrupt", "s02"]) == 0
    assert "wrote" in capsys.readouterr().out
    entries = pop.read_manifest(out / "subjects.csv")
    assert [e.id for e in entries] == ["s01", "s02"]
    first = read_scan(entries[0].scan)
    assert first.n_points == 2000 and not first.is_mesh and first.normals is not None  # james subsampled
    with pytest.raises(FileFormatError, match="s02.ply"):
        read_scan(entries[1].scan)


# ================================================================================================ one manifest reader
# facemorph.population.read_manifest is the batch's reader (facemorph.batch.read_manifest) seen as
# (id, scan, landmarks) rows. Until 2026-12-22 it was a reader of its own that differed from the batch's in the
# 13 cases below (the answers it gave then are in git history, tests/test_population.py at ca77ccd); now both
# give the batch's answer, the population reader's rows typed as Paths.
_SAME_MANIFESTS = {
    "make_subjects": "id,scan,landmarks\ns01,s01.ply,s01.csv\ns02,s02.ply,s02.csv\n",
    "comment, blank line, no landmarks": "id,scan,landmarks\n# a comment\n\nb,sub/b.ply,\n",
    "no landmarks column": "id,scan\na,a.ply\n",
    "CRLF": "id,scan,landmarks\r\na,a.ply,a.csv\r\n",
    "parent folder": "id,scan\na,../x/a.ply\n",
    "an extra column": "id,scan,notes\na,a.ply,hello\n",  # the batch takes it as a run key; population drops it
}

# case: (manifest, answer); a list is the ids read, a string is words of the error (a ManifestError).
_FORMERLY_DIFFERENT_MANIFESTS = {
    "ids differing in case": ("id,scan\ns1,a.ply\nS1,b.ply\n", "duplicate id 'S1', first at"),
    "an id with a slash": ("id,scan\nx/y,a.ply\n", "must be letters, digits"),
    "an id with a space": ("id,scan\na b,a.ply\n", "must be letters, digits"),
    "a short row": ("id,scan,landmarks\na,a.ply\n", "expected 3 cells"),
    "a long row": ("id,scan\na,a.ply,extra\n", "expected 2 cells"),
    "upper-case header": ("ID,Scan\na,a.ply\n", "no 'id' or 'scan' column"),
    "a UTF-8 byte-order mark": ("\ufeffid,scan\na,a.ply\n", ["a"]),
    "a header only": ("id,scan\n", "no subjects"),
    "an empty file": ("", "no header"),
    "a duplicate id": ("id,scan\na,a.ply\na,b.ply\n", "subjects.csv:3: subject id 'a' appears twice"),
    "no id column": ("name,file\n", "the header must name the columns id and scan"),
    "a row of empty cells": ("id,scan\n,,\na,a.ply\n", ["a"]),
    "an empty scan cell": ("id,scan\na,\n", "the scan cell is empty"),
}


def _both_readers(p: Path):
    from facemorph.batch import read_manifest as batch_read_manifest
    from facemorph.config import ConfigError
    from facemorph.errors import ManifestError

    def answer(read):
        try:
            return read(p)
        except ManifestError as exc:
            assert isinstance(exc, FileFormatError) and isinstance(exc, ConfigError) and exc.path == str(p)
            assert exc.problems and all(q.startswith(str(p)) for q in exc.problems)
            head = exc.problems[0][len(str(p)) + 1:].split(":", 1)[0]  # the first problem's line, when it has one
            assert exc.line == (int(head) if head.isdigit() else None)
            back = pickle.loads(pickle.dumps(exc))  # it crosses process pools whole
            assert (str(back), back.problems, back.line) == (str(exc), exc.problems, exc.line)
            return str(exc)

    return answer(pop.read_manifest), answer(batch_read_manifest)


@pytest.mark.parametrize("case", list(_SAME_MANIFESTS))
def test_the_two_manifest_readers_agree(case, tmp_path):
    p = tmp_path.resolve() / "subjects.csv"
    p.write_text(_SAME_MANIFESTS[case], encoding="utf-8")
    ours, batch = _both_readers(p)
    assert [(e.id, e.scan, e.landmarks) for e in ours] == \
        [(s.id, Path(s.scan), Path(s.landmarks) if s.landmarks else None) for s in batch]
    assert all(isinstance(e.scan, Path) for e in ours) and all(isinstance(s.scan, str) for s in batch)


@pytest.mark.parametrize("case", list(_FORMERLY_DIFFERENT_MANIFESTS))
def test_the_two_manifest_readers_agree_on_edge_cases(case, tmp_path):
    text, want = _FORMERLY_DIFFERENT_MANIFESTS[case]
    p = tmp_path / "subjects.csv"
    p.write_text(text, encoding="utf-8")
    ours, batch = _both_readers(p)
    if isinstance(want, list):
        assert [x.id for x in ours] == [x.id for x in batch] == want
    else:
        assert ours == batch and isinstance(ours, str) and want in ours


def test_the_two_manifest_readers_read_paths_alike(tmp_path, monkeypatch):
    """Relative to the manifest's folder, ``~`` and ``$VAR`` expanded, then normalised (links kept)."""
    real = tmp_path.resolve() / "real"
    real.mkdir()
    (tmp_path / "link").symlink_to(real)
    monkeypatch.setenv("FM_SCANS", str(real))
    p = tmp_path.resolve() / "subjects.csv"
    p.write_text("id,scan\na,link/a.ply\nb,$FM_SCANS/b.ply\n", encoding="utf-8")
    ours, batch = _both_readers(p)
    assert [s.scan for s in batch] == [str(tmp_path.resolve() / "link" / "a.ply"), str(real / "b.ply")]
    assert [e.scan for e in ours] == [Path(s.scan) for s in batch]
