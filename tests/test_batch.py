"""`facemorph batch`: population batches, end to end on real runs (the builtin shell model, small fits).

Subjects are synthetic sag / cheek scans of the shell (differently seeded and scaled) written to PLY; one
is made corrupt (a truncated binary PLY). Every batch goes through ``facemorph.cli.main`` (or a subprocess
of ``python -m facemorph`` for SIGTERM), with the local process pool or a Dask LocalCluster.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
import yaml

from facemorph.cli import main
from facemorph.io.exformat import read_ex
from facemorph.io.scans import Scan, write_scan
from facemorph.mesh.synthetic import make_case
from facemorph.runs import shell_face_model

ROOT = Path(__file__).resolve().parent.parent

SHELL_RUN = {
    "model": {"builtin": "shell", "shape": [4, 3, 1]},
    "scan": {"units": "mm"},
    "registration": {"enabled": False},
    "fit": {"max_outer": 2, "max_inner": 20},
    "output": {"figures": False, "formats": ["exf"]},
}

#: The same model as files (reading them is much faster than building the shell in every worker process).
FILE_MODEL = {"host": "model/host.exf", "muscles": ["model/muscles"]}

_MODEL = None


def _model():
    global _MODEL
    if _MODEL is None:
        _MODEL = shell_face_model((4, 3, 1))
    return _MODEL


def _host():
    return _model()[0]


def write_model(root: Path) -> None:
    from facemorph.io.exformat import write_ex

    host, muscles = _model()
    write_ex(host, root / "model" / "host.exf")
    for name, m in muscles.items():
        write_ex(m, root / "model" / "muscles" / f"{name}.exf")


def write_subject_scan(path: Path, k: int, seed: int | None = None, points: int = 300) -> None:
    """Subject k: a sag (even k) or cheek (odd k) scan of the shell, seeded and scaled by k."""
    case = make_case("sag" if k % 2 == 0 else "cheek", mesh=_host(), n_points=points, noise=0.1,
                     seed=k if seed is None else seed)
    pts = case.points.numpy()
    c = 0.5 * (pts.min(0) + pts.max(0))
    write_scan(Scan(c + (pts - c) * (1 + 0.005 * k)), path)


def corrupt(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])  # the header promises more vertices than there are


def make_workspace(root: Path, n: int = 6, bad: tuple[str, ...] = ("s04",), extra: dict | None = None,
                   columns: dict[str, dict[str, str]] | None = None, batch: dict | None = None) -> Path:
    """Scans sNN.ply, landmarks for s01/s02 (read, not used: registration is off), subjects.csv with a
    per-subject fit.volume_local override, the builtin shell model as EX files, and batch.yaml; returns the
    batch config."""
    root.mkdir(parents=True, exist_ok=True)
    cols = {"fit.volume_local": {"s03": "50"}, **(columns or {})}
    header = ["id", "scan", "landmarks", *cols]
    rows = [",".join(header)]
    for k in range(n):
        sid = f"s{k + 1:02d}"
        write_subject_scan(root / f"{sid}.ply", k)
        if sid in bad:
            corrupt(root / f"{sid}.ply")
        lm = ""
        if k < 2:
            (root / f"{sid}_lm.csv").write_text("name,x,y,z\nnasion,0,80,10\npronasale,0,95,-5\n")
            lm = f"{sid}_lm.csv"
        rows.append(",".join([sid, f"{sid}.ply", lm, *(cols[c].get(sid, "") for c in cols)]))
    (root / "subjects.csv").write_text("# shell subjects\n" + "\n".join(rows) + "\n")
    write_model(root)
    cfg = {"subjects": "subjects.csv", "run": {**SHELL_RUN, "model": FILE_MODEL, **(extra or {})}, "workers": 2,
           "population": False, **(batch or {})}
    (root / "batch.yaml").write_text(yaml.safe_dump(cfg, sort_keys=False))
    return root / "batch.yaml"


def digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def tree(d: Path) -> dict[str, tuple[int, str]]:
    """{relative path: (mtime_ns, sha256)} of every file under d."""
    return {p.relative_to(d).as_posix(): (p.stat().st_mtime_ns, digest(p)) for p in sorted(d.rglob("*")) if p.is_file()}


def state(out: Path) -> dict:
    return json.loads((out / "batch.json").read_text())


def batch(*args) -> int:
    return main(["batch", *map(str, args)])


def copy_workspace(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst, copy_function=shutil.copy2)
    return dst / "batch.yaml"


@pytest.fixture(scope="module")
def first(tmp_path_factory):
    """The 6-subject batch with s04 corrupt, on the local executor (2 workers)."""
    root = tmp_path_factory.mktemp("batch") / "ws"
    cfg = make_workspace(root)
    t0 = time.perf_counter()
    rc = batch(cfg, f"output={root / 'out'}", "-q")
    return {"root": root, "cfg": cfg, "out": root / "out", "rc": rc, "time": time.perf_counter() - t0}


def test_partial_batch_records_the_failure_and_the_others_finish(first):
    out = first["out"]
    assert first["rc"] == 4
    st = state(out)
    assert st["status"] == "partial" and st["counts"]["done"] == 5 and st["counts"]["failed"] == 1
    subs = st["subjects"]
    assert [k for k, v in subs.items() if v["status"] == "failed"] == ["s04"]
    err = subs["s04"]["error"]
    assert err["type"] == "FileFormatError" and "s04.ply" in err["message"]
    assert err["traceback"].startswith("Traceback") and "read_scan" in err["traceback"]
    on_disk = json.loads((out / "subjects" / "s04" / "ERROR.json").read_text())
    assert on_disk["type"] == "FileFormatError" and on_disk["traceback"] == err["traceback"]
    for sid in ("s01", "s02", "s03", "s05", "s06"):
        rec, d = subs[sid], out / "subjects" / sid
        assert rec["status"] == "done" and rec["action"] == "ran" and (d / "DONE").is_file()
        assert not (d / "ERROR.json").exists()
        files = rec["outputs"]["files"]
        for name in ("metrics.json", "host.exf", "muscles/zygomaticus.exf", "muscles/orbicularis_oris.exf"):
            assert files[name]["sha256"] == digest(d / name) and files[name]["size"] == (d / name).stat().st_size
        assert rec["inputs"]["scan"]["sha256"] == digest(first["root"] / f"{sid}.ply")
        assert rec["time_s"] > 0
    assert subs["s01"]["inputs"]["landmarks"]["sha256"] == digest(first["root"] / "s01_lm.csv")
    assert subs["s05"]["inputs"]["landmarks"] is None
    assert subs["s03"]["inputs"]["overrides"] == {"fit.volume_local": 50}
    model_files = subs["s01"]["inputs"]["files"]
    assert model_files["model.host"]["sha256"] == digest(first["root"] / "model" / "host.exf")
    assert model_files["model.muscles"]["folder"] is True
    cfg3 = yaml.safe_load((out / "subjects" / "s03" / "config.resolved.yaml").read_text())
    assert cfg3["fit"]["volume_local"] == 50 and cfg3["name"] == "s03" and cfg3["scan"]["synthetic"] is None
    # the summary: one row per subject, the failure's reason in one line, Table 1 metrics for the rest
    import csv

    rows = list(csv.DictReader((out / "summary.csv").open()))
    assert [r["id"] for r in rows] == [f"s{k:02d}" for k in range(1, 7)]
    bad = rows[3]
    assert bad["status"] == "failed" and bad["error"].startswith("FileFormatError:") and "\n" not in bad["error"]
    for r in rows[:3] + rows[4:]:
        assert r["status"] == "done" and r["error"] == ""
        assert float(r["rms_final"]) < float(r["rms_initial"]) and float(r["min_jacobian"]) > 0
        for col in ("host.initial_rms_mm", "host.customized_rms_mm", "host.abs_volume_change_percent",
                    "zygomaticus.abs_volume_change_percent", "rounds", "max_final", "run_time_s"):
            assert r[col] != ""
    summary = json.loads((out / "summary.json").read_text())
    assert summary["counts"]["failed"] == 1 and len(summary["subjects"]) == 6
    assert summary["statistics"]["rms_final"]["n"] == 5
    assert not [p for p in out.rglob("*") if ".tmp" in p.name]  # atomic writes left nothing behind
    assert not (out / ".batch.lock").exists()


def test_rerun_after_fixing_the_scan_runs_only_that_subject(first, tmp_path, capsys):
    cfg = copy_workspace(first["root"], tmp_path / "ws")
    out = tmp_path / "ws" / "out"
    before = {sid: tree(out / "subjects" / sid) for sid in ("s01", "s02", "s03", "s05", "s06")}
    write_subject_scan(tmp_path / "ws" / "s04.ply", 3)  # the fixed scan
    capsys.readouterr()
    assert batch(cfg, f"output={out}", "--dry-run") == 0
    plan = capsys.readouterr().out
    assert "would run 1, resume 0, skip 5" in plan
    assert [ln.split()[:2] for ln in plan.splitlines() if ln.startswith("  ")] == [
        ["skip", "s01"], ["skip", "s02"], ["skip", "s03"], ["run", "s04"], ["skip", "s05"], ["skip", "s06"]]
    assert "failed before (FileFormatError" in plan
    assert batch(cfg, f"output={out}", "workers=1") == 0
    report = capsys.readouterr().out
    assert "6 done (5 skipped as up to date), 0 failed" in report
    st = state(out)
    assert st["status"] == "complete"
    assert st["subjects"]["s04"]["action"] == "ran" and st["subjects"]["s04"]["status"] == "done"
    for sid, files in before.items():
        assert st["subjects"][sid]["action"] == "skipped" and st["subjects"][sid]["reason"] == "up to date"
        assert tree(out / "subjects" / sid) == files  # untouched: same mtimes and contents
    assert not (out / "subjects" / "s04" / "ERROR.json").exists()
    text = (out / "batch.log").read_text()
    assert "skip s01: up to date" in text and "run s04: failed before" in text


def test_tampered_missing_or_changed_files_rerun_their_subjects(first, tmp_path, capsys):
    ws = tmp_path / "ws"
    cfg = copy_workspace(first["root"], ws)
    out = ws / "out"
    host2 = out / "subjects" / "s02" / "host.exf"
    good = digest(host2)
    with open(host2, "a") as fh:
        fh.write("tampered\n")
    (out / "subjects" / "s03" / "muscles" / "zygomaticus.exf").unlink()
    write_subject_scan(ws / "s05.ply", 4, seed=99)  # a new scan for s05
    untouched = tree(out / "subjects" / "s01")
    capsys.readouterr()
    assert batch(cfg, f"output={out}", "--dry-run") == 0
    plan = {ln.split()[1]: ln.split(None, 2) for ln in capsys.readouterr().out.splitlines() if ln.startswith("  ")}
    assert plan["s02"][0] == "run" and "host.exf modified" in plan["s02"][2]
    assert plan["s03"][0] == "run" and "muscles/zygomaticus.exf missing" in plan["s03"][2]
    assert plan["s05"][0] == "run" and "scan changed" in plan["s05"][2]
    assert plan["s01"][0] == plan["s06"][0] == "skip"
    assert batch(cfg, f"output={out}", "-q") == 4  # s04 is still corrupt
    st = state(out)
    assert {k for k, v in st["subjects"].items() if v["action"] == "ran"} == {"s02", "s03", "s04", "s05"}
    assert st["subjects"]["s01"]["action"] == st["subjects"]["s06"]["action"] == "skipped"
    assert tree(out / "subjects" / "s01") == untouched
    assert digest(host2) == good  # the fit is deterministic: the rerun rewrites the same file
    assert (out / "subjects" / "s03" / "muscles" / "zygomaticus.exf").is_file()
    assert st["subjects"]["s05"]["inputs"]["scan"]["sha256"] == digest(ws / "s05.ply")
    # a run-config change reruns every subject it reaches (s03's manifest value wins over the command line)
    capsys.readouterr()
    assert batch(cfg, f"output={out}", "run.fit.volume_local=200", "--dry-run") == 0
    plan = {ln.split()[1]: ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("  ")}
    assert "config changed (fit.volume_local)" in plan["s01"] and plan["s03"].split()[0] == "skip"


def test_dask_local_cluster_gives_the_same_results_as_the_local_pool(first, tmp_path):
    pytest.importorskip("distributed")
    cfg = copy_workspace(first["root"], tmp_path / "ws")
    shutil.rmtree(tmp_path / "ws" / "out")
    out = tmp_path / "ws" / "dask"
    assert batch(cfg, f"output={out}", "executor=dask", "workers=2", "-q") == 4
    st = state(out)
    assert st["executor"] == "dask" and st["counts"]["done"] == 5
    assert st["subjects"]["s04"]["error"]["type"] == "FileFormatError"
    for sid in ("s01", "s02", "s03", "s05", "s06"):
        a, b = first["out"] / "subjects" / sid, out / "subjects" / sid
        ma, mb = json.loads((a / "metrics.json").read_text()), json.loads((b / "metrics.json").read_text())
        for k in ("rms_initial", "rms_final", "max_final", "volume_change_percent", "min_jacobian", "rounds"):
            assert mb["fit"][k] == pytest.approx(ma["fit"][k], rel=1e-10, abs=1e-10), (sid, k)
        for name, row in ma["structures"].items():
            assert mb["structures"][name]["customized_rms_mm"] == pytest.approx(row["customized_rms_mm"], abs=1e-10)
        pa = torch.load(a / "checkpoint.pt", weights_only=True)["params"]
        pb = torch.load(b / "checkpoint.pt", weights_only=True)["params"]
        assert float((pa - pb).abs().max()) <= 1e-10, sid
        from facemorph.io.exformat import read_ex

        assert float((read_ex(a / "host.exf").params - read_ex(b / "host.exf").params).abs().max()) <= 1e-10


_BAD = {
    "duplicate id": ({"csv": "id,scan\ns1,a.ply\ns2,b.ply\nS1,c.ply\n"}, ["subjects.csv:4", "duplicate id 'S1'", "first at"]),
    "missing column": ({"csv": "id,landmarks\ns1,a.csv\n"}, ["subjects.csv:1", "'scan' column"]),
    "unknown column": ({"csv": "id,scan,fit.volume_locl\ns1,a.ply,3\n"}, ["subjects.csv:1", "did you mean fit.volume_local"]),
    "reserved column": ({"csv": "id,scan,output.dir\ns1,a.ply,x\n"}, ["subjects.csv:1", "set by the batch"]),
    "bad id": ({"csv": "id,scan\ns1,a.ply\nx/y,b.ply\n"}, ["subjects.csv:3", "'x/y'"]),
    "cell count": ({"csv": "id,scan\ns1,a.ply,extra\n"}, ["subjects.csv:2", "expected 2 cells"]),
    "bad value": ({"csv": "id,scan,fit.max_outer\ns1,a.ply,2\ns2,b.ply,two\n"}, ["subjects.csv:3", "max_outer", "integer"]),
    "yaml manifest key": ({"yaml": "- id: s1\n  scan: a.ply\n- id: s2\n  scna: b.ply\n"},
                          ["subjects.yaml:4", "did you mean scan"]),
    "yaml override key": ({"yaml": "- id: s1\n  scan: a.ply\n  overrides: {fit.max_outr: 3}\n"},
                          ["subjects.yaml:3", "fit.max_outer"]),
    "batch key": ({"batch": {"worker": 3}}, ["batch.yaml:", "unknown key 'worker'", "did you mean workers"]),
    "executor": ({"batch": {"executor": "slurm"}}, ["batch.yaml:", "executor must be one of local, dask"]),
    "workers": ({"batch": {"workers": 0}}, ["batch.yaml:", "workers must be >= 1"]),
    "run key": ({"run": {"fitt": {}}}, ["batch.yaml", "fitt", "did you mean fit"]),
    "command line": ({"argv": ["wrkers=2"]}, ["command line", "did you mean workers"]),
    "run override": ({"argv": ["run.fit.volume_locl=3"]}, ["volume_locl", "volume_local"]),
    "scheduler without dask": ({"argv": ["scheduler=tcp://127.0.0.1:1"]}, ["scheduler applies to executor: dask"]),
    "no manifest": ({"batch": {"subjects": "nothere.csv"}}, ["batch.yaml:", "no such manifest", "nothere.csv"]),
    "bad yaml": ({"raw": "subjects: [a\nrun: {}\n"}, ["batch.yaml:", "not valid YAML"]),
}


@pytest.mark.parametrize("case", list(_BAD))
def test_bad_config_or_manifest_exits_2_naming_file_and_line(case, tmp_path, capsys):
    spec, expected = _BAD[case]
    if "yaml" in spec:
        (tmp_path / "subjects.yaml").write_text(spec["yaml"])
        subjects = "subjects.yaml"
    else:
        (tmp_path / "subjects.csv").write_text(spec.get("csv", "id,scan\ns1,a.ply\n"))
        subjects = "subjects.csv"
    cfg = {"subjects": subjects, "run": {**SHELL_RUN, **spec.get("run", {})}, **spec.get("batch", {})}
    (tmp_path / "batch.yaml").write_text(spec.get("raw") or yaml.safe_dump(cfg, sort_keys=False))
    capsys.readouterr()
    out = tmp_path / "out"
    assert batch(tmp_path / "batch.yaml", f"output={out}", *spec.get("argv", [])) == 2
    err = capsys.readouterr().err
    for e in expected:
        assert e in err, (e, err)
    assert len(err.strip().splitlines()) == 1
    assert not out.exists()  # nothing ran, nothing was written


def test_batched_fitting_gives_the_results_of_the_local_pool(first, tmp_path):
    """batched=3: subjects fitted three at a time as one batched problem (facemorph.runs.run_many) end where
    the one-subject-per-process pool does; the corrupt scan still fails alone, and s03 (its own
    fit.volume_local) is fitted in its own group."""
    cfg = copy_workspace(first["root"], tmp_path / "ws")
    shutil.rmtree(tmp_path / "ws" / "out")
    out = tmp_path / "ws" / "batched"
    assert batch(cfg, f"output={out}", "batched=3", "workers=1", "-q") == 4
    st = state(out)
    assert st["counts"]["done"] == 5 and st["subjects"]["s04"]["error"]["type"] == "FileFormatError"
    for sid in ("s01", "s02", "s03", "s05", "s06"):
        a, b = first["out"] / "subjects" / sid, out / "subjects" / sid
        ma, mb = json.loads((a / "metrics.json").read_text()), json.loads((b / "metrics.json").read_text())
        # The float32 preconditioner: batched and single fits agree to the inner tolerance.
        for k in ("rms_final", "volume_change_percent", "rounds"):
            assert mb["fit"][k] == pytest.approx(ma["fit"][k], rel=1e-5, abs=1e-5), (sid, k)
        pa = torch.load(a / "checkpoint.pt", weights_only=True)["params"]
        pb = torch.load(b / "checkpoint.pt", weights_only=True)["params"]
        assert float((pa - pb).abs().max()) <= 1e-2, sid  # measured 3e-3 (weakly determined derivative rows, mm per unit ξ)
        hist = [json.loads(line) for line in (b / "metrics.jsonl").read_text().splitlines()]
        assert sid == "s03" or any(h.get("batch_size", 1) > 1 for h in hist), sid


def test_yaml_manifest_missing_scan_is_a_subject_failure_and_none_done_exits_5(tmp_path, capsys):
    write_subject_scan(tmp_path / "a.ply", 0)
    corrupt(tmp_path / "a.ply")
    (tmp_path / "subjects.yaml").write_text(
        "- id: bad\n  scan: a.ply\n  overrides: {fit.max_outer: 1}\n"
        "- {id: gone, scan: missing.ply, landmarks: null}\n")
    (tmp_path / "batch.yaml").write_text(yaml.safe_dump({"subjects": "subjects.yaml", "run": SHELL_RUN, "workers": 1,
                                                         "population": False}))
    out = tmp_path / "out"
    assert batch(tmp_path / "batch.yaml", f"output={out}") == 5
    report = capsys.readouterr().out
    assert "0 done" in report and "failed gone:" in report and "failed bad: FileFormatError" in report
    st = state(out)
    assert st["status"] == "failed" and st["counts"]["failed"] == 2
    assert "missing.ply" in st["subjects"]["gone"]["error"]["message"]
    assert st["subjects"]["gone"]["inputs"]["scan"]["missing"] is True
    assert st["subjects"]["bad"]["inputs"]["overrides"] == {"fit.max_outer": 1}
    assert (out / "subjects" / "gone" / "ERROR.json").is_file()
    assert (out / "summary.csv").read_text().count("failed") == 2


def test_sigterm_mid_batch_marks_it_interrupted_and_a_rerun_resumes_it(tmp_path):
    # s02 has many rounds (and tolerances 0, so it does not stop early): SIGTERM arrives after its first checkpoint.
    cfg = make_workspace(tmp_path / "ws", n=3, bad=(), columns={"fit.max_outer": {"s02": "8"}, "fit.tol": {"s02": "0"},
                                                                "fit.decrease_tol": {"s02": "0"},
                                                                "fit.inner_tol": {"s02": "0"}},
                         batch={"workers": 1})
    out = tmp_path / "ws" / "out"
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    proc = subprocess.Popen([sys.executable, "-m", "facemorph", "batch", str(cfg), f"output={out}", "-q"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    ck = out / "subjects" / "s02" / "checkpoint.pt"
    deadline = time.monotonic() + 120
    while not ck.exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    assert ck.exists(), proc.communicate(timeout=30)
    proc.send_signal(signal.SIGTERM)
    stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 130, stderr
    assert "interrupted" in stderr
    st = state(out)
    assert st["status"] == "interrupted"
    statuses = {k: v["status"] for k, v in st["subjects"].items()}
    assert statuses == {"s01": "done", "s02": "interrupted", "s03": "pending"}
    assert not (out / "subjects" / "s02" / "DONE").exists()
    assert not (out / ".batch.lock").exists()
    assert (out / "summary.csv").is_file()
    done1 = tree(out / "subjects" / "s01")
    # the rerun skips s01, resumes s02 from its checkpoint, runs s03
    assert batch(cfg, f"output={out}", "-q") == 0
    st = state(out)
    assert {k: v["action"] for k, v in st["subjects"].items()} == {"s01": "skipped", "s02": "resumed", "s03": "ran"}
    assert all(v["status"] == "done" for v in st["subjects"].values())
    assert tree(out / "subjects" / "s01") == done1
    m2 = json.loads((out / "subjects" / "s02" / "metrics.json").read_text())
    assert m2["resumed_from_round"] >= 1 and m2["fit"]["rounds"] == 8
    assert st["subjects"]["s02"]["resumed_from_round"] == m2["resumed_from_round"]
    # the interrupted-and-resumed batch fits what an uninterrupted one fits (to the inner tolerance)
    ref = tmp_path / "ws" / "uninterrupted"
    assert batch(cfg, f"output={ref}", "-q") == 0
    for sid in ("s01", "s02", "s03"):
        a = read_ex(out / "subjects" / sid / "host.exf").params
        b = read_ex(ref / "subjects" / sid / "host.exf").params
        assert float((a - b).abs().max()) <= 1e-3, sid


def _descendants(pid: int) -> set[int]:
    """Every live process below ``pid`` (Linux /proc)."""
    children: dict[int, list[int]] = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                fields = (d / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if fields[0] != "Z":
                children.setdefault(int(fields[1]), []).append(int(d.name))
    out, todo = set(), [pid]
    while todo:
        for c in children.get(todo.pop(), []):
            out.add(c)
            todo.append(c)
    return out


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_kill_9_of_a_batch_leaves_no_live_worker_within_5_s(tmp_path):
    cfg = make_workspace(tmp_path / "ws", n=2, bad=(), columns={"fit.max_outer": {"s01": "30", "s02": "30"},
                                                                "fit.tol": {"s01": "0", "s02": "0"},
                                                                "fit.decrease_tol": {"s01": "0", "s02": "0"},
                                                                "fit.inner_tol": {"s01": "0", "s02": "0"}},
                         batch={"workers": 2})
    out = tmp_path / "ws" / "out"
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    proc = subprocess.Popen([sys.executable, "-m", "facemorph", "batch", str(cfg), f"output={out}", "-q"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
    try:
        deadline = time.monotonic() + 120
        cks = [out / "subjects" / s / "checkpoint.pt" for s in ("s01", "s02")]
        while not any(c.exists() for c in cks) and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
        assert any(c.exists() for c in cks) and proc.poll() is None
        workers = _descendants(proc.pid)
        assert len(workers) >= 2, workers  # the pool's workers (and multiprocessing's resource tracker)
        proc.kill()
        proc.wait(timeout=10)
        t0 = time.monotonic()
        while any(_alive(w) for w in workers) and time.monotonic() - t0 < 5.0:
            time.sleep(0.05)
        assert not [w for w in workers if _alive(w)], "workers outlived their batch by 5 s"
    finally:
        if proc.poll() is None:
            proc.kill()
        for w in _descendants(proc.pid):
            os.kill(w, signal.SIGKILL)


def test_population_config_loads_as_a_batch_config(tmp_path):
    from facemorph.batch import load_batch_config, load_run_config

    bc = load_batch_config(ROOT / "configs" / "population.yaml", ["run.fit.max_outer=3"])
    assert bc.executor == "local" and bc.workers == 2 and bc.threads == 1 and bc.scheduler is None
    assert bc.subjects == str(ROOT / "runs" / "population_subjects" / "subjects.csv")
    assert bc.output == str(Path.cwd() / "runs" / "population")
    run_cfg = load_run_config(bc)  # the inline run config with its include (morph_subject.yaml, base.yaml)
    assert run_cfg.model.builtin == "fsaverage" and run_cfg.registration.enabled
    assert run_cfg.fit.volume_local == 0.5 and run_cfg.fit.max_outer == 3 and run_cfg.fit.robust == "huber"
    assert run_cfg.scan.units == "mm" and run_cfg.scan.dataset is None and not run_cfg.output.figures


def test_manifest_path_overrides_are_relative_to_the_manifest(tmp_path):
    """Every input-path key of the run config (facemorph.runs.config.PATH_KEYS) that a manifest column sets is
    relative to the manifest: model.landmarks too (the batch's own path-key list once lacked it, so a
    relative one was read against the working directory)."""
    from facemorph.batch import read_manifest

    (tmp_path / "subjects.csv").write_text("id,scan,model.landmarks,model.host,registration.model_landmarks\n"
                                           "s1,a.ply,lm.csv,host.exf,auto\n")
    (s,) = read_manifest(tmp_path / "subjects.csv")
    assert s.overrides == {"model.landmarks": str(tmp_path / "lm.csv"), "model.host": str(tmp_path / "host.exf"),
                           "registration.model_landmarks": "auto"}


def test_config_fingerprint_leaves_out_what_it_always_left_out():
    """The config fingerprint's sha256 is recorded per subject in batch.json: it leaves out where a subject
    writes and the input paths whose content is hashed, and keeps model.landmarks (as it always did), so an
    earlier batch's done subjects stay done."""
    from facemorph.batch.plan import _fingerprint
    from facemorph.runs.config import config_from_dict

    fp = _fingerprint(config_from_dict({"model": {"builtin": "shell"}, "scan": {"synthetic": {}}}))
    assert "model.landmarks" in fp and fp["registration.model_landmarks"] == "auto" and "fit.max_outer" in fp
    gone = {"output.dir", "output.overwrite", "model.host", "model.muscles", "model.folder", "scan.path",
            "scan.landmarks", "scan.muscle_data", "registration.transform", "registration.map"}
    assert not gone & set(fp)


def test_inline_run_config_including_a_folder_says_so(tmp_path):
    """An inline run config's include that names a folder is refused as a folder (as a run-config file's
    include is: one include rule), naming the batch config's line and the folder."""
    from facemorph.batch import load_batch_config, load_run_config
    from facemorph.config import ConfigError

    (tmp_path / "inc").mkdir()
    (tmp_path / "batch.yaml").write_text("subjects: subjects.csv\nrun: {include: inc, model: {builtin: shell}}\n")
    with pytest.raises(ConfigError, match="is a directory") as e:
        load_run_config(load_batch_config(tmp_path / "batch.yaml"))
    assert f"{tmp_path / 'batch.yaml'}:2" in str(e.value) and str(tmp_path / "inc") in str(e.value)


@pytest.mark.network
def test_population_config_on_real_geometry(tmp_path):
    """configs/population.yaml on real-geometry subjects (facemorph.population.make_subjects: menpo3d's james
    and mean face from PyPI, cached), with tiny fit settings."""
    pop = pytest.importorskip("facemorph.population")
    if not callable(getattr(pop, "make_subjects", None)):
        pytest.skip("facemorph.population.make_subjects is not available")
    manifest = pop.make_subjects(tmp_path / "subjects", n=2, seed=0, max_points=2000)
    out = tmp_path / "out"
    rc = batch(ROOT / "configs" / "population.yaml", f"subjects={manifest}", f"output={out}", "workers=2", "-q",
               "run.fit.max_outer=1", "run.fit.max_inner=10", "run.fit.volume_local=100", "run.scan.max_points=1000",
               "run.output.formats=[exf]", "population={figure: false}")
    st = state(out)
    assert rc == 0, {k: (v["status"], (v.get("error") or {}).get("message")) for k, v in st["subjects"].items()}
    assert st["counts"]["done"] == 2
    for sid in ("s01", "s02"):
        d = out / "subjects" / sid
        assert (d / "DONE").is_file() and (d / "host.exf").is_file() and list((d / "muscles").glob("*.exf"))
        assert st["subjects"][sid]["inputs"]["landmarks"]["sha256"]
    assert (out / "summary.csv").is_file()
    if callable(getattr(pop, "summarize", None)):
        assert st["population"]["ran"] is True, st["population"]
        assert (out / "population").is_dir()


def test_a_larger_max_outer_resumes_each_subject_from_its_checkpoint(first, tmp_path, capsys):
    """Only the round budget changed: every finished subject goes on from its checkpoint (the dry run says
    so), and ends where a batch asked for the larger budget from the start does."""
    cfg = make_workspace(tmp_path / "ws", n=3, bad=())
    out = tmp_path / "ws" / "out"
    assert batch(cfg, f"output={out}", "run.fit.tol=0", "run.fit.decrease_tol=0", "run.fit.inner_tol=0", "workers=1", "-q") == 0
    capsys.readouterr()
    assert batch(cfg, f"output={out}", "run.fit.max_outer=3", "run.fit.tol=0", "run.fit.decrease_tol=0", "run.fit.inner_tol=0",
                 "--dry-run") == 0
    plan = capsys.readouterr().out
    lines = {ln.split()[1]: ln for ln in plan.splitlines() if ln.startswith("  ")}
    for sid in ("s01", "s02", "s03"):
        assert lines[sid].split()[0] == "resume" and "fit.max_outer 2 -> 3" in lines[sid], lines[sid]
        assert "resuming its checkpoint (round 2)" in lines[sid]
    capsys.readouterr()
    assert batch(cfg, f"output={out}", "run.fit.max_outer=3", "run.fit.tol=0", "run.fit.decrease_tol=0", "run.fit.inner_tol=0",
                 "workers=1") == 0
    table = [ln.split() for ln in capsys.readouterr().out.splitlines()]  # the end table, a row a subject
    assert ["subject", "status", "rounds"] == table[1][:3]
    assert [r[:5] for r in table[2:5]] == [[sid, "done", "(resumed", "after", "2)"] for sid in ("s01", "s02", "s03")]
    st = state(out)
    for sid in ("s01", "s02", "s03"):
        rec = st["subjects"][sid]
        m = json.loads((out / "subjects" / sid / "metrics.json").read_text())
        assert rec["action"] == "resumed" and m["resumed_from_round"] is not None, sid
        rounds = [json.loads(x)["round"] for x in (out / "subjects" / sid / "metrics.jsonl").read_text().splitlines()]
        assert rounds == list(range(1, len(rounds) + 1)) and len(rounds) == 3, (sid, rounds)
    # the same batch asked for three rounds from the start
    from facemorph.io.exformat import read_ex

    out3 = tmp_path / "ws" / "out3"
    assert batch(cfg, f"output={out3}", "run.fit.max_outer=3", "run.fit.tol=0", "run.fit.decrease_tol=0", "run.fit.inner_tol=0",
                 "workers=1", "-q") == 0
    for sid in ("s01", "s02", "s03"):
        a, b = (read_ex(o / "subjects" / sid / "host.exf") for o in (out, out3))
        gap = float((a.evaluate(*_grid(a)) - b.evaluate(*_grid(b))).norm(dim=-1).max())
        assert gap <= 1e-3  # 0 to 3e-5 mm measured before checkpoints held the projection


def _grid(mesh):
    g = torch.linspace(0, 1, 3, dtype=mesh.dtype)
    xi = torch.cartesian_prod(g, g, g)
    el = torch.arange(mesh.n_elements).repeat_interleave(len(xi))
    return el, xi.repeat(mesh.n_elements, 1)


def test_without_a_terminal_a_batch_logs_a_line_a_round_per_subject(tmp_path):
    cfg = make_workspace(tmp_path / "ws", n=2, bad=())
    out = tmp_path / "ws" / "out"
    p = subprocess.run([sys.executable, "-m", "facemorph", "batch", str(cfg), f"output={out}", "workers=1"],
                       capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    err = p.stderr.splitlines()
    for sid in ("s01", "s02"):
        assert any(ln.startswith(f"subject {sid}: round 1") for ln in err), p.stderr
        assert any(ln.startswith(f"batch: subject {sid} done") for ln in err), p.stderr
    q = subprocess.run([sys.executable, "-m", "facemorph", "batch", str(cfg), f"output={tmp_path / 'q'}", "workers=1",
                        "-q"], capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert q.returncode == 0 and "round" not in q.stderr, q.stderr
