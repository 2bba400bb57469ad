"""``facemorph fit``: YAML run configs (schema, includes, overrides, errors), end-to-end runs, and resuming.

The end-to-end runs use the shipped ``configs/demo.yaml`` shrunk by overrides (a 6 x 4 x 1 shell, 1500
scan points, 3 rounds with ``fit.tol=0`` so that every round runs).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from facemorph.cli import main
from facemorph.config import ConfigError
from facemorph.io.exformat import read_ex, write_ex
from facemorph.runs import run, shell_face_model
from facemorph.runs.config import config_from_dict, dump_config, load_config

CONFIGS = Path(__file__).resolve().parent.parent / "configs"
DEMO = CONFIGS / "demo.yaml"
SMALL = ["model.shape=[6, 4, 1]", "scan.synthetic.points=1500", "scan.synthetic.material_points=400",
         "scan.synthetic.muscle_points=300", "scan.synthetic.attachments=20", "fit.tol=0", "fit.decrease_tol=0"]
QUICK = SMALL + ["output.figures=false", "output.formats=[exf]"]


def _yaml(path: Path, data) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def _params(run_dir: Path) -> torch.Tensor:
    return torch.load(run_dir / "checkpoint.pt", weights_only=True)["params"]


@pytest.fixture(autouse=True)
def _one_thread():
    # Bit-identical resumes need the same reduction order: keep the thread count fixed within the module.
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


# ----------------------------------------------------------------------------------------- schema
def test_unknown_key_suggests_the_closest(tmp_path, capsys):
    cfg = _yaml(tmp_path / "bad.yaml", {"model": {"builtin": "shell"}, "scan": {"synthetic": {"case": "sag"}},
                                        "fit": {"volume_locl": 10}})
    with pytest.raises(ConfigError) as exc:
        load_config(cfg)
    msg = str(exc.value)
    assert "fit.volume_locl" in msg and "fit.volume_local" in msg and str(cfg) in msg
    # A key of another section is suggested there; overrides name the command line.
    with pytest.raises(ConfigError, match=r"command line.*'fit\.outside'.*transfer\.outside"):
        load_config(DEMO, ["fit.outside=nearest"])
    with pytest.raises(ConfigError, match=r"scan\.synthetic\.pionts.*scan\.synthetic\.points"):
        load_config(DEMO, ["scan.synthetic.pionts=3"])
    rc = main(["fit", str(cfg), "--run-dir", str(tmp_path / "run")])
    err = capsys.readouterr().err
    assert rc == 2 and "fit.volume_local" in err
    assert not (tmp_path / "run").exists()


def test_wrong_types_and_choices_name_the_key_and_file(tmp_path):
    cfg = _yaml(tmp_path / "t.yaml", {"model": {"builtin": "shell"}, "scan": {"synthetic": {"case": "sag"}},
                                      "fit": {"max_outer": "two"}})
    with pytest.raises(ConfigError, match=r"t\.yaml.*fit\.max_outer must be an integer, got 'two'"):
        load_config(cfg)
    with pytest.raises(ConfigError, match=r"command line: scan\.synthetic\.points must be an integer"):
        load_config(DEMO, ["scan.synthetic.points=many"])
    with pytest.raises(ConfigError, match=r"transfer\.outside must be one of .*did you mean 'nearest'"):
        load_config(DEMO, ["transfer.outside=near"])
    with pytest.raises(ConfigError, match=r"fit.*max_outer and max_inner must be >= 1"):
        load_config(DEMO, ["fit.max_outer=0"])
    with pytest.raises(ConfigError, match=r"scan needs exactly one of.*scan\.path \(from command line\).*"
                                          r"scan\.synthetic \(from .*demo\.yaml:\d+\)"):
        load_config(DEMO, ["scan.path=x.ply"])
    with pytest.raises(ConfigError, match="not a section"):
        load_config(DEMO, ["seed.x=1"])
    bad = tmp_path / "broken.yaml"
    bad.write_text("fit:\n  max_outer: [1,\n")
    with pytest.raises(Exception, match=r"broken\.yaml:\d+: not valid YAML"):
        load_config(bad)


def test_includes_resolve_paths_against_their_file_and_overrides_win(tmp_path):
    _yaml(tmp_path / "shared" / "base.yaml", {"model": {"host": "../data/host.exf", "muscles": ["../data/muscles"]},
                                              "fit": {"volume_local": 50.0, "max_outer": 4}, "seed": 3})
    main_cfg = _yaml(tmp_path / "exp" / "run.yaml", {"include": "../shared/base.yaml", "fit": {"max_outer": 6},
                                                     "scan": {"path": "scan.ply"}})
    cfg = load_config(main_cfg, ["fit.volume_local=10", "scan.synthetic=null"])
    assert cfg.model.host == str(tmp_path / "data" / "host.exf")
    assert cfg.model.muscles == (str(tmp_path / "data" / "muscles"),)
    assert cfg.scan.path == str(tmp_path / "exp" / "scan.ply")
    assert (cfg.fit.max_outer, cfg.fit.volume_local, cfg.seed, cfg.name) == (6, 10.0, 3, "run")
    assert cfg.where("fit.volume_local") == "command line"
    base = tmp_path / "shared" / "base.yaml"
    seed_line = next(i for i, t in enumerate(base.read_text().splitlines(), 1) if t.startswith("seed:"))
    assert cfg.where("seed") == f"{base}:{seed_line}"  # the file and the line that set it
    # The resolved config loads back to the same config.
    again = _yaml(tmp_path / "resolved.yaml", yaml.safe_load(dump_config(cfg)))
    assert load_config(again) == cfg
    # Cycles and missing includes are errors naming the files.
    _yaml(tmp_path / "a.yaml", {"include": "b.yaml"})
    _yaml(tmp_path / "b.yaml", {"include": "a.yaml"})
    with pytest.raises(ConfigError, match="include cycle"):
        load_config(tmp_path / "a.yaml")
    _yaml(tmp_path / "c.yaml", {"include": "nope.yaml"})
    with pytest.raises(ConfigError, match=r"c\.yaml: include: no such file .*nope\.yaml"):
        load_config(tmp_path / "c.yaml")


def test_dotted_overrides_and_defaults():
    cfg = load_config(DEMO, ["fit.volume_local=10", "scan.synthetic.points=2000", "fit.alpha=[0.1, 0.2]"])
    assert cfg.fit.volume_local == 10.0 and cfg.scan.synthetic.points == 2000 and cfg.fit.alpha == (0.1, 0.2)
    assert cfg.fit.max_inner == 20 and cfg.transfer.outside == "error" and cfg.name == "demo"
    assert cfg.registration.options.scale is True  # RegistrationOptions defaults, laid flat under registration
    d = config_from_dict({"model": {"builtin": "shell"}, "scan": {"synthetic": {}}}, {"registration.icp": False})
    assert d.registration.options.icp is False and d.scan.synthetic.case == "sag"


def _run_configs() -> list[str]:
    """Shipped run configs: all but the shared base and batch configs (those have a subjects manifest)."""
    return sorted(p.name for p in CONFIGS.glob("*.yaml")
                  if p.name != "base.yaml" and "subjects" not in (yaml.safe_load(p.read_text()) or {}))


@pytest.mark.parametrize("name", _run_configs())
def test_shipped_configs_load(name):
    cfg = load_config(CONFIGS / name)
    assert cfg.name == Path(name).stem
    assert cfg.fit.group == "skin" and cfg.output.figures


@pytest.mark.parametrize("name", ["real_scan.yaml", "morph_subject.yaml"])
def test_face_model_configs_say_what_is_missing(name, tmp_path, capsys, monkeypatch):
    import facemorph.runs.model

    monkeypatch.setitem(sys.modules, "facemorph.template", None)  # as in an installation without the face model
    monkeypatch.setattr(facemorph.runs.model, "_BUILTIN_CACHE", {})  # nor one built by an earlier test in this process
    rc = main(["fit", str(CONFIGS / name), "--run-dir", str(tmp_path / "run")])
    err = capsys.readouterr().err
    assert rc == 2 and "facemorph.template" in err and "model.builtin: fsaverage" in err
    assert not (tmp_path / "run").exists()


def test_missing_input_file_is_reported_before_the_run_dir_exists(tmp_path, capsys):
    cfg = _yaml(tmp_path / "files.yaml", {"model": {"host": "nothere/host.exf", "muscles": ["nothere/m.exf"]},
                                          "scan": {"path": "scan.ply"}})
    rc = main(["fit", str(cfg), "--run-dir", str(tmp_path / "run")])
    err = capsys.readouterr().err
    assert rc == 2
    for key, path in (("model.host", "nothere/host.exf"), ("model.muscles", "nothere/m.exf"), ("scan.path", "scan.ply")):
        assert key in err and str(tmp_path / path) in err
    assert not (tmp_path / "run").exists()


# ----------------------------------------------------------------------------------------- runs
@pytest.fixture(scope="module")
def demo_run(tmp_path_factory):
    """The demo, small: 3 rounds with figures, through the CLI."""
    d = tmp_path_factory.mktemp("demo") / "run"
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        rc = main(["fit", str(DEMO), *SMALL, "fit.max_outer=3", "--run-dir", str(d), "-q"])
    finally:
        torch.set_num_threads(n)
    assert rc == 0
    return d


def test_demo_run_writes_every_file(demo_run):
    d = demo_run
    for name in ("config.resolved.yaml", "versions.json", "run.log", "metrics.jsonl", "checkpoint.pt", "scan_points.npy",
                 "metrics.json", "metrics.md", "DONE", "host.exf", "host.vtu", "host_skin.vtp", "reference/host.exf",
                 "muscles/zygomaticus.exf", "muscles/zygomaticus.vtu", "muscles/zygomaticus.vtp",
                 "muscles/orbicularis_oris.exf", "reference/muscles/orbicularis_oris.exf",
                 "figures/skin_error.png", "figures/muscles.png", "figures/muscle_zygomaticus.png",
                 "figures/muscle_orbicularis_oris.png", "figures/convergence.png"):
        assert (d / name).is_file() and (d / name).stat().st_size > 0, name
    assert not (d / "FAILED").exists()
    versions = json.loads((d / "versions.json").read_text())
    assert {"python", "torch", "numpy", "facemorph"} <= set(versions)
    lines = [json.loads(x) for x in (d / "metrics.jsonl").read_text().splitlines()]
    assert [r["round"] for r in lines] == [1, 2, 3]
    assert all({"rms", "objective", "volume_change_percent", "material_rms", "evaluations"} <= set(r) for r in lines)
    m = json.loads((d / "metrics.json").read_text())
    rows = m["structures"]
    assert list(rows) == ["host", "zygomaticus", "orbicularis_oris"]
    host = rows["host"]
    assert host["customized_rms_mm"] < 0.3 * host["initial_rms_mm"]
    assert host["abs_volume_change_percent"] < 0.05
    assert host["material_rms_mm"] < host["material_rms_initial_mm"]
    for name in ("zygomaticus", "orbicularis_oris"):
        r = rows[name]
        assert r["customized_rms_mm"] < r["initial_rms_mm"] and r["material_rms_mm"] < r["material_rms_initial_mm"]
    assert m["fit"]["rounds"] == 3 and not m["fit"]["converged"]
    assert "| host |" in (d / "metrics.md").read_text()
    # The resolved config is the config the run had.
    assert load_config(d / "config.resolved.yaml") == load_config(DEMO, SMALL + ["fit.max_outer=3"])
    # The customized meshes: same topology and groups, parameters of the last checkpoint.
    ref, _ = shell_face_model((6, 4, 1))
    fitted = read_ex(d / "host.exf")
    assert fitted.same_topology(ref) and sorted(fitted.groups) == sorted(ref.groups)
    torch.testing.assert_close(fitted.params, _params(d), rtol=0, atol=1e-12)
    pv = pytest.importorskip("pyvista")
    skin = pv.read(d / "host_skin.vtp")
    assert {"projection_error", "displacement", "error"} <= set(skin.point_data.keys())
    assert np.nanmax(skin.point_data["projection_error"]) < 2.0
    assert "displacement" in pv.read(d / "muscles" / "zygomaticus.vtu").point_data.keys()


def test_resume_after_a_kill_ends_where_an_uninterrupted_run_does(demo_run, tmp_path, capsys):
    d = tmp_path / "killed"

    class Kill(Exception):
        pass

    def kill_after_first(rec):
        if rec["round"] == 1:
            raise Kill

    with pytest.raises(Kill):
        run(load_config(DEMO, QUICK + ["fit.max_outer=3"]), run_dir=d, callback=kill_after_first)
    assert (d / "checkpoint.pt").exists() and not (d / "DONE").exists() and not (d / "metrics.json").exists()
    assert torch.load(d / "checkpoint.pt", weights_only=True)["round"] == 1
    assert len((d / "metrics.jsonl").read_text().splitlines()) == 1
    rc = main(["fit", str(DEMO), *QUICK, "fit.max_outer=3", "--resume", "--run-dir", str(d)])
    out = capsys.readouterr().out
    assert rc == 0 and "resumed after round 1" in out
    torch.testing.assert_close(_params(d), _params(demo_run), rtol=0, atol=1e-12)
    assert [json.loads(x)["round"] for x in (d / "metrics.jsonl").read_text().splitlines()] == [1, 2, 3]
    assert (d / "DONE").exists() and json.loads((d / "metrics.json").read_text())["resumed_from_round"] == 1


@pytest.mark.skipif(sys.platform == "win32", reason="SIGKILL")
def test_kill_9_mid_run_then_resume_ends_where_an_uninterrupted_run_does(tmp_path):
    """A real SIGKILL of `facemorph fit` after its first checkpoint: the run directory holds a whole
    checkpoint (atomic writes), no DONE; --resume ends at the parameters of an uninterrupted run."""
    import os
    import signal
    import subprocess
    import time

    args = [*QUICK, "scan.synthetic.points=6000", "fit.max_outer=4", "fit.tol=0", "fit.decrease_tol=0", "threads=1"]
    ref = tmp_path / "uninterrupted"
    assert main(["fit", str(DEMO), *args, "--run-dir", str(ref), "-q"]) == 0
    d = tmp_path / "killed"
    env = {**os.environ, "OMP_NUM_THREADS": "1",
           "PYTHONPATH": str(CONFIGS.parent) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    proc = subprocess.Popen([sys.executable, "-m", "facemorph", "fit", str(DEMO), *args, "--run-dir", str(d), "-q"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
    try:
        deadline = time.monotonic() + 120
        while not (d / "checkpoint.pt").exists() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.01)
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    assert not (d / "DONE").exists(), "the run ended before the kill"
    ck = torch.load(d / "checkpoint.pt", weights_only=True)  # whole, not a torn write
    assert 1 <= ck["round"] < 4  # (a temporary file of a write the kill cut short may remain: never read)
    assert main(["fit", str(DEMO), *args, "--resume", "--run-dir", str(d), "-q"]) == 0
    torch.testing.assert_close(_params(d), _params(ref), rtol=0, atol=1e-9)
    assert (d / "DONE").exists()


def test_without_a_terminal_fit_logs_a_line_a_round_and_q_silences_it(tmp_path):
    """Under nohup / SLURM / a notebook's `!facemorph` (stderr not a terminal): one line a round on stderr."""
    import os
    import subprocess

    env = {**os.environ, "OMP_NUM_THREADS": "1",
           "PYTHONPATH": str(CONFIGS.parent) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    cmd = [sys.executable, "-m", "facemorph", "fit", str(DEMO), *QUICK, "fit.max_outer=2", "fit.tol=0",
           "fit.decrease_tol=0"]
    r = subprocess.run([*cmd, "--run-dir", str(tmp_path / "a")], capture_output=True, text=True, env=env,
                       stdin=subprocess.DEVNULL, timeout=300)
    assert r.returncode == 0, r.stderr
    rounds = [ln for ln in r.stderr.splitlines() if ln.startswith("round ")]
    assert [ln.split(":")[0] for ln in rounds] == ["round 1/2", "round 2/2"] and "data RMS" in rounds[0]
    q = subprocess.run([*cmd, "--run-dir", str(tmp_path / "b"), "-q"], capture_output=True, text=True, env=env,
                       stdin=subprocess.DEVNULL, timeout=300)
    assert q.returncode == 0 and not [ln for ln in q.stderr.splitlines() if ln.startswith("round ")]


def test_resume_with_more_rounds_continues_a_finished_run(demo_run, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)  # default run dirs: runs/<name>-<time>, found again by --resume
    assert main(["fit", str(DEMO), *QUICK, "output.dir=null", "fit.max_outer=2", "-q"]) == 0
    (first,) = list((tmp_path / "runs").glob("demo-*"))
    assert capsys.readouterr().out.strip() == str(Path("runs") / first.name)
    assert torch.load(first / "checkpoint.pt", weights_only=True)["round"] == 2 and (first / "DONE").exists()
    assert main(["fit", str(DEMO), *QUICK, "output.dir=null", "fit.max_outer=3", "--resume", "-q"]) == 0
    assert list((tmp_path / "runs").glob("demo-*")) == [first]
    torch.testing.assert_close(_params(first), _params(demo_run), rtol=0, atol=1e-12)
    # Any other change is refused, naming the key; so is a new run into an existing directory.
    capsys.readouterr()
    assert main(["fit", str(DEMO), *QUICK, "output.dir=null", "fit.max_outer=3", "fit.volume_local=5", "--resume"]) == 2
    assert "fit.volume_local" in capsys.readouterr().err
    assert main(["fit", str(DEMO), *QUICK, "output.overwrite=false", "--run-dir", str(first)]) == 2
    assert "--resume" in capsys.readouterr().err


def test_failed_fit_exits_3_and_marks_the_run(tmp_path, capsys):
    d = tmp_path / "failed"
    rc = main(["fit", str(DEMO), *QUICK, "fit.divergence_factor=1e-12", "--run-dir", str(d)])
    assert rc == 3 and "fit failed" in capsys.readouterr().err
    assert (d / "FAILED").exists() and (d / "config.resolved.yaml").exists()
    assert not (d / "DONE").exists() and not (d / "metrics.json").exists()


def test_run_from_mesh_files(tmp_path):
    host, muscles = shell_face_model((6, 4, 1))
    write_ex(host, tmp_path / "model" / "host.exf")
    for name, m in muscles.items():
        write_ex(m, tmp_path / "model" / "muscles" / f"{name}.exf")
    # Segmented muscle data (here: points on the reference zygomaticus itself, so its initial RMS is 0).
    from facemorph.io.points import write_points
    from facemorph.mesh.synthetic import sample_surface

    seg, _, _ = sample_surface(muscles["zygomaticus"], None, 300, generator=torch.Generator().manual_seed(0))
    write_points(seg.numpy(), tmp_path / "model" / "zyg_data.csv")
    cfg = _yaml(tmp_path / "cfg" / "files.yaml", {
        "include": str(CONFIGS / "base.yaml"),
        "model": {"host": "../model/host.exf", "muscles": "../model/muscles"},  # a folder of .exf files
        "scan": {"synthetic": {"case": "cheek", "points": 800, "material_points": 200, "muscle_points": 200},
                 "muscle_data": {"zygomaticus": "../model/zyg_data.csv"}},
        "fit": {"max_outer": 1},
        "output": {"figures": False, "formats": ["exf", "vtp"]},
    })
    res = run(cfg, run_dir=tmp_path / "run")
    assert sorted(res.muscles) == ["orbicularis_oris", "zygomaticus"] and res.rounds == 1
    assert (tmp_path / "run" / "muscles" / "zygomaticus.vtp").exists() and (tmp_path / "run" / "DONE").exists()
    zyg, oo = res.metrics["structures"]["zygomaticus"], res.metrics["structures"]["orbicularis_oris"]
    assert zyg["initial_rms_mm"] < 1e-6 < zyg["customized_rms_mm"] and "zyg_data.csv" in zyg["data"]
    assert oo["customized_rms_mm"] < oo["initial_rms_mm"] and "true deformed surface" in oo["data"]
    # A muscle that leaves the host is bad input, found before the run directory is made.
    far = muscles["zygomaticus"].with_params(muscles["zygomaticus"].params + torch.tensor([0.0, 50.0, 0.0]) *
                                             torch.as_tensor(muscles["zygomaticus"].param_label == 0)[:, None])
    write_ex(far, tmp_path / "model" / "muscles" / "zygomaticus.exf")
    with pytest.raises(Exception, match="outside"):
        run(cfg, run_dir=tmp_path / "run2")
    assert not (tmp_path / "run2").exists()


def test_synthetic_scale_makes_another_subject():
    """``scan.synthetic.scale``: the scan, the attachment targets and the truth are scaled about the host's
    centre after the deformation."""
    from facemorph.runs import prepare
    from facemorph.runs.inputs import _centre

    base = load_config(DEMO, QUICK)
    a = prepare(base)
    b = prepare(load_config(DEMO, QUICK + ["scan.synthetic.scale=[1.06, 1.0, 0.96]"]))
    S = torch.tensor([1.06, 1.0, 0.96], dtype=torch.float64)
    c = _centre(a.host)
    torch.testing.assert_close(b.points, c + (a.points - c) * S)
    torch.testing.assert_close(b.attachments[2], c + (a.attachments[2] - c) * S)
    X = a.host.evaluate(*a.truth.material)
    torch.testing.assert_close(b.truth.phi(X), c + (a.truth.phi(X) - c) * S)


def test_registration_attach_pulls_model_landmarks_to_the_scan():
    """registration.attach: shared landmarks become skin material points pulled to the (registered) scan's;
    those the registration rejected stay out."""
    from facemorph.mesh.builders import shell_mesh
    from facemorph.runs.config import config_from_dict
    from facemorph.runs.inputs import _landmarks
    from facemorph.runs.model import Model as _Model
    from facemorph.scan.registration import Transform

    host = shell_mesh((4, 3, 1))
    t = host.tessellate("skin", 2)
    pick = [0, 7, 20]
    model_lms = {f"lm{i}": t.vertices[i].detach().numpy() for i in pick}
    model = _Model(host, {}, model_lms, "test")
    cfg = config_from_dict({"model": {"builtin": "shell"}, "scan": {"synthetic": {"case": "sag"}},
                            "registration": {"attach": True, "model_landmarks": "model"}})
    T = np.eye(4)
    T[:3, 3] = [1.0, 2.0, 3.0]
    scan_lms = {**{k: v - T[:3, 3] for k, v in model_lms.items()}, "other": np.zeros(3)}
    lm = _landmarks(cfg, model, scan_lms, Transform(torch.as_tensor(T)))
    assert lm.names == ("lm0", "lm7", "lm20")
    torch.testing.assert_close(host.evaluate(lm.elements, lm.xi), torch.as_tensor(np.stack(list(model_lms.values()))),
                               atol=1e-8, rtol=0)
    torch.testing.assert_close(lm.targets, torch.as_tensor(np.stack(list(model_lms.values()))), atol=1e-12, rtol=0)
    with pytest.raises(ConfigError, match="share no landmark"):
        _landmarks(cfg, model, {"zz": np.zeros(3)}, None)
    rejected = _landmarks(cfg, model, scan_lms, Transform(torch.as_tensor(T), names=("lm0", "lm7", "lm20"),
                                                          rejected=("lm7",)))
    assert rejected.names == ("lm0", "lm20")


def test_run_many_fits_subjects_as_one_batch_like_separate_runs(tmp_path):
    """run_many: three subjects (sag, cheek, a scaled sag) fitted as one batched problem end where three
    separate runs do; a subject with a missing scan file gets its error and the others finish."""
    from facemorph.runs import run_many

    subjects = [["scan.synthetic.case=sag", "scan.synthetic.seed=1"],
                ["scan.synthetic.case=cheek", "scan.synthetic.seed=2", "scan.synthetic.points=1200"],
                ["scan.synthetic.seed=3", "scan.synthetic.scale=[1.04, 1.0, 0.97]"]]
    cfgs = [load_config(DEMO, QUICK + ["fit.max_outer=2"] + o) for o in subjects]
    bad = load_config(DEMO, ["model.shape=[6, 4, 1]", "output.figures=false", "scan.synthetic=null",
                             f"scan.path={tmp_path / 'missing.ply'}", "registration.enabled=false"])
    dirs = [tmp_path / f"b{i}" for i in range(4)]
    seen = []
    out = run_many(cfgs[:1] + [bad] + cfgs[1:], [dirs[0], dirs[3], dirs[1], dirs[2]],
                   callback=lambda i, rec: seen.append((i, rec["round"])))
    assert isinstance(out[1], Exception) and "missing.ply" in str(out[1])
    done = [out[0], out[2], out[3]]
    assert sorted(seen) == [(i, k) for i in (0, 2, 3) for k in (1, 2)]
    for cfg, res, d in zip(cfgs, done, dirs[:3]):
        assert (d / "DONE").exists() and (d / "metrics.json").exists()
        alone = run(cfg, run_dir=tmp_path / f"alone_{d.name}")
        # The float32 preconditioner: batched and single fits agree to the inner tolerance (measured 3e-4 mm).
        xi = res.host.sample_grid(3, include_boundary=True)
        el = torch.arange(res.host.n_elements).repeat_interleave(len(xi))
        xs = xi.repeat(res.host.n_elements, 1)
        assert float((res.host.evaluate(el, xs) - alone.host.evaluate(el, xs)).norm(dim=-1).max()) <= 1e-3
        assert res.metrics["fit"]["rms_final"] == pytest.approx(alone.metrics["fit"]["rms_final"], rel=1e-5)
        assert all(h.get("batch_size") == 3 for h in res.history)
        assert "round 2/2" in (d / "run.log").read_text()
