"""A catalogue of bad inputs, each run through the command line as a user would.

Every case asserts the same contract (docs/reliability.md lists the cases and what each gives):

- the exit code: 2 for a user error (a bad file, option or config), 3 for a fit that failed; never 1
  (an internal error) and never 0 with a wrong result;
- stderr is ONE line, ``facemorph: error: ...`` (``facemorph: fit failed: ...`` for exit 3), of at most
  :data:`MAX_LINE` characters;
- the line names the offending file (or the command-line option, or "command line");
- nothing was written: the ``-o`` output does not exist and no temporary ``.*.tmp*`` file is left.

The meshes are tiny (a 3 x 2 x 1 shell) and the fits that must run do one round, so the whole file runs in
well under the few minutes a CI job allows. Cases where a process must die (a file-size limit) run in a
subprocess; the rest run ``facemorph.cli.main`` in-process.
"""

from __future__ import annotations

import json
import logging
import os
import re
import resource
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from facemorph.cli import _NOT_RAISED, main

#: The longest stderr line a case may print (the CLI's 500 characters plus its "... (N more characters
#: with --verbose)" tail).
MAX_LINE = 560
ROOT = Path(__file__).resolve().parent.parent


# ----------------------------------------------------------------------------------------------- helpers
class _Lines(logging.Handler):
    """Log records as the lines a real run prints on stderr (in-process, logging's handler holds the stderr
    of the first test, not capsys's), so that the one-line check sees warnings too."""

    def __init__(self):
        super().__init__(logging.WARNING)
        self.lines: list[str] = []
        self.addFilter(_NOT_RAISED)  # as the CLI's stderr handler: an error that is raised is printed once

    def emit(self, record):
        self.lines.append(f"{record.levelname} {record.name}: {record.getMessage()}")


def cli(capsys, *argv) -> tuple[int, str, str]:
    """``facemorph ARGV`` in-process: (exit code, stdout, stderr with the warnings logged)."""
    capsys.readouterr()
    handler = _Lines()
    logging.getLogger().addHandler(handler)
    try:
        rc = main([str(a) for a in argv])
    finally:
        logging.getLogger().removeHandler(handler)
    out, err = capsys.readouterr()
    return rc, out, "".join(line + "\n" for line in handler.lines) + err


def check_error(rc: int, err: str, names, code: int = 2) -> str:
    """The contract: exit ``code``, one ``facemorph: error:`` line of at most MAX_LINE characters naming each
    of ``names``. Returns the line."""
    lines = err.strip().splitlines()
    assert rc == code, f"exit {rc}, expected {code}; stderr: {err}"
    assert len(lines) == 1, f"stderr is not one line: {err}"
    line = lines[0]
    prefix = "facemorph: fit failed: " if code == 3 else "facemorph: error: "
    assert line.startswith(prefix), line
    assert "internal error" not in line and "Traceback" not in err, line
    assert len(line) <= MAX_LINE, f"{len(line)} characters: {line}"
    for name in [names] if isinstance(names, (str, Path)) else names:
        name = Path(name).name if isinstance(name, Path) else name
        assert name in line, f"{name!r} not named in: {line}"
    return line


def nothing_written(folder: Path, *outputs: Path) -> None:
    for out in outputs:
        assert not Path(out).exists(), f"{out} was written"
    temps = [p for p in Path(folder).rglob(".*.tmp*")]
    assert not temps, f"temporary files left: {temps}"


def _yaml(path: Path, data) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def _run_config(run_dir: Path, **sections) -> dict:
    """A run config of the tiny shell: a one-round fit to 300 synthetic points into ``run_dir``."""
    cfg = {
        "name": "tiny",
        "model": {"builtin": "shell", "shape": [3, 2, 1]},
        "scan": {"synthetic": {"case": "sag", "points": 300, "material_points": 100, "muscle_points": 100,
                               "attachments": 10}},
        "fit": {"max_outer": 1},
        "output": {"dir": str(run_dir), "figures": False, "formats": ["exf"]},
    }
    for k, v in sections.items():
        cfg[k] = {**cfg.get(k, {}), **v} if isinstance(v, dict) and isinstance(cfg.get(k), dict) else v
    return cfg


# ----------------------------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def data(tmp_path_factory) -> dict:
    """Good inputs, made once: the tiny shell, its inverted mirror image, 300 points on its skin."""
    from facemorph.io.exformat import read_ex, write_ex
    from facemorph.io.points import read_points

    d = tmp_path_factory.mktemp("inputs")
    mesh = d / "shell.exf"
    assert main(["example", "shell", "--shape", "3", "2", "1", "-o", str(mesh)]) == 0
    pts = d / "points.npy"
    assert main(["synthetic", "sag", str(mesh), "-o", str(pts), "--points", "300"]) == 0
    m = read_ex(mesh)
    inv = m.with_params(m.params * m.params.new_tensor([-1.0, 1.0, 1.0]))  # a mirror image: det J < 0
    inverted = d / "inverted.exf"
    write_ex(inv, inverted)
    return {"dir": d, "mesh": mesh, "points": pts, "inverted": inverted, "xyz": read_points(pts)[0]}


def _fit_surface(capsys, data, points, out, *extra):
    return cli(capsys, "fit-surface", data["mesh"], points, "-o", out, "max_outer=1", "-q", *extra)


# ----------------------------------------------------------------------------------------------- points
def _npy_strings(p):
    np.save(p, np.array([["a", "b", "c"], ["d", "e", "f"]]))


def _npy_2cols(p):
    np.save(p, np.zeros((10, 2)))


def _csv_bad_cell(p):
    p.write_text("x,y,z\n1,2,3\n4,oops,6\n7,8,9\n")


def _nan_points(p):
    a = np.random.default_rng(0).normal(size=(20, 3)) * 50
    a[7, 1] = np.nan
    np.save(p, a)


POINT_CASES = {
    "npy-strings": ("bad.npy", _npy_strings, None),
    "npy-zero-bytes": ("bad.npy", lambda p: p.write_bytes(b""), None),
    "npy-shape-N2": ("bad.npy", _npy_2cols, "shape"),
    "csv-non-number": ("bad.csv", _csv_bad_cell, "bad.csv:3"),
    "csv-empty": ("bad.csv", lambda p: p.write_text(""), "no points"),
    "csv-header-only": ("bad.csv", lambda p: p.write_text("x,y,z\n"), "no points"),
    "points-nan": ("bad.npy", _nan_points, "not finite"),
}


@pytest.mark.parametrize("case", list(POINT_CASES))
def test_bad_points(capsys, tmp_path, data, case):
    name, make, needle = POINT_CASES[case]
    bad = tmp_path / name
    make(bad)
    out = tmp_path / "out.exf"
    rc, _, err = _fit_surface(capsys, data, bad, out)
    line = check_error(rc, err, bad)
    if needle:
        assert needle in line, line
    nothing_written(tmp_path, out)


@pytest.mark.parametrize("suffix,extra", [(".npy", []), (".csv", []), (".npy", ["data=point"])],
                         ids=["npy", "csv", "npy-data-point"])
def test_one_point(capsys, tmp_path, data, suffix, extra):
    """Decided: ONE data point is a fit (exit 0; the smoothing priors carry the rest of the face), not a
    confusing shape mismatch ("shapes disagree: elements (1, 1), ..." with data=point: a (1, 3) target read
    as one point's derivatives)."""
    one = tmp_path / f"one{suffix}"
    if suffix == ".npy":
        np.save(one, data["xyz"][:1])
    else:
        np.savetxt(one, data["xyz"][:1], delimiter=",")
    out = tmp_path / "out.exf"
    rc, stdout, err = _fit_surface(capsys, data, one, out, *extra)
    assert rc == 0, err
    assert "shapes disagree" not in err and out.exists() and "wrote" in stdout
    nothing_written(tmp_path)


def test_scan_in_metres(capsys, tmp_path, data):
    """A scan in metres on a mesh in mm (extent ~0.2 vs ~200): refused naming both extents, not a fit that
    exits 0 with the mesh shrunk or moved."""
    bad = tmp_path / "metres.npy"
    np.save(bad, data["xyz"] / 1000.0)
    out = tmp_path / "out.exf"
    rc, _, err = _fit_surface(capsys, data, bad, out)
    line = check_error(rc, err, [bad, "extent", "units"])
    data_extent = float(re.search(r"data's extent is ([\d.e+-]+)", line).group(1))
    mesh_extent = float(re.search(r"faces' is ([\d.e+-]+)", line).group(1))
    assert data_extent < 1.0 < 100.0 < mesh_extent, line
    nothing_written(tmp_path, out)


# ----------------------------------------------------------------------------------------------- surfaces
def _stl_binary(p, n=4, keep=None):
    import struct

    body = b"".join(struct.pack("<12fH", *([0.0] * 3), *np.random.default_rng(i).normal(size=9) * 50, 0)
                    for i in range(n))
    data = b"\0" * 80 + struct.pack("<I", n) + body
    p.write_bytes(data if keep is None else data[:keep])


def _ply(p, nan=False, truncate=False):
    v = np.random.default_rng(0).normal(size=(30, 3)) * 50
    if nan:
        v[3, 2] = np.nan
    rows = "\n".join(" ".join(f"{x:.6g}" for x in r) for r in v)
    text = f"ply\nformat ascii 1.0\nelement vertex {len(v)}\nproperty float x\nproperty float y\nproperty float z\n" \
           f"end_header\n{rows}\n"
    if truncate:
        text = text[: len(text) // 2]
    p.write_text(text)


SCAN_CASES = {
    "stl-truncated": ("bad.stl", lambda p: _stl_binary(p, 50, keep=84 + 50 * 25)),
    "stl-empty": ("bad.stl", lambda p: p.write_bytes(b"")),
    "stl-garbage": ("bad.stl", lambda p: p.write_bytes(bytes(np.random.default_rng(1).integers(0, 256, 3000,
                                                                                          dtype=np.uint8)))),
    "ply-truncated": ("bad.ply", lambda p: _ply(p, truncate=True)),
    "ply-nan-vertex": ("bad.ply", lambda p: _ply(p, nan=True)),
}


@pytest.mark.parametrize("case", list(SCAN_CASES))
def test_bad_scan(capsys, tmp_path, data, case):
    name, make = SCAN_CASES[case]
    bad = tmp_path / name
    make(bad)
    out = tmp_path / "out.exf"
    rc, _, err = _fit_surface(capsys, data, bad, out)
    check_error(rc, err, bad)
    nothing_written(tmp_path, out)


def test_obj_without_faces_is_a_point_cloud(capsys, tmp_path, data):
    """Decided: an OBJ of ``v`` lines only is a point cloud, and a scan may be one (fits use points)."""
    obj = tmp_path / "cloud.obj"
    obj.write_text("".join(f"v {x:.9g} {y:.9g} {z:.9g}\n" for x, y, z in data["xyz"]))
    out = tmp_path / "out.exf"
    rc, stdout, err = _fit_surface(capsys, data, obj, out)
    assert rc == 0, err
    assert out.exists() and "wrote" in stdout


# ----------------------------------------------------------------------------------------------- run configs
def _cfg_case(tmp_path, case):
    """(config file, overrides, names the error line must hold) for the config catalogue."""
    run_dir = tmp_path / "run"
    good = _run_config(run_dir)
    cfg = tmp_path / "c.yaml"
    if case == "binary":
        cfg.write_bytes(b"fit:\n  max_outer: 1\x00\x00\x01\x02\n")
        return cfg, [], [cfg]
    if case == "duplicate-key":
        text = yaml.safe_dump(good, sort_keys=False)
        text = text.replace("fit:\n  max_outer: 1\n", "fit:\n  max_outer: 1\n  max_outer: 2\n")
        cfg.write_text(text)
        line = text.splitlines().index("  max_outer: 2") + 1
        return cfg, [], [f"c.yaml:{line}", "max_outer"]
    if case == "tol-nan":
        cfg.write_text(yaml.safe_dump(good, sort_keys=False) + "")
        cfg.write_text(cfg.read_text().replace("  max_outer: 1\n", "  max_outer: 1\n  tol: .nan\n"))
        return cfg, [], ["c.yaml", "tol"]
    if case == "alpha-negative":
        _yaml(cfg, _run_config(run_dir, fit={"max_outer": 1, "alpha": [-1.0, 0.01]}))
        return cfg, [], ["c.yaml", "alpha"]
    if case == "volume-local-1e400":
        cfg.write_text(yaml.safe_dump(good, sort_keys=False).replace("  max_outer: 1\n",
                                                                     "  max_outer: 1\n  volume_local: 1e400\n"))
        return cfg, [], ["c.yaml", "volume_local"]
    if case == "bad-value-in-base":
        base = tmp_path / "shared" / "base.yaml"
        base.parent.mkdir()
        base.write_text("seed: 1\nfit:\n  max_outer: -3\n")
        _yaml(cfg, {"include": "shared/base.yaml", **{k: v for k, v in good.items() if k != "fit"}})
        return cfg, [], ["base.yaml:3", "max_outer"]
    if case == "bad-override":
        _yaml(cfg, good)
        return cfg, ["fit.tol=abc"], ["command line", "fit.tol"]
    if case == "unknown-key":
        _yaml(cfg, _run_config(run_dir, fit={"max_outer": 1, "volume_locl": 3}))
        return cfg, [], ["c.yaml", "volume_locl", "volume_local"]
    if case == "alias-bomb":
        lines = ['a: &a ["x","x","x","x","x","x","x","x","x"]']
        for i in range(1, 10):
            lines.append(f"{chr(97 + i)}: &{chr(97 + i)} [" + ",".join([f"*{chr(96 + i)}"] * 9) + "]")
        cfg.write_text("\n".join(lines) + "\n")
        return cfg, [], [cfg]
    if case == "alias-recursive":
        cfg.write_text("name: &a [*a]\n")
        return cfg, [], [cfg]
    raise AssertionError(case)


CONFIG_CASES = ["binary", "duplicate-key", "tol-nan", "alpha-negative", "volume-local-1e400", "bad-value-in-base",
                "bad-override", "unknown-key", "alias-bomb", "alias-recursive"]


@pytest.mark.parametrize("case", CONFIG_CASES)
def test_bad_config(capsys, tmp_path, case):
    cfg, overrides, names = _cfg_case(tmp_path, case)
    t0 = time.perf_counter()
    rc, _, err = cli(capsys, "fit", cfg, *overrides, "-q")
    check_error(rc, err, names)
    assert time.perf_counter() - t0 < 30
    nothing_written(tmp_path, tmp_path / "run")


# ----------------------------------------------------------------------------------------------- options
def test_example_shape_too_big(capsys, tmp_path):
    out = tmp_path / "x.exf"
    rc, _, err = cli(capsys, "example", "shell", "--shape", "100000", "100000", "100000", "-o", out)
    line = check_error(rc, err, ["--shape", "memory"])
    nothing_written(tmp_path, out)
    assert "give a smaller --shape" in line


@pytest.mark.parametrize("option,value", [("--points", "0"), ("--noise", "-1"), ("--points", "many")],
                         ids=["points-0", "noise-negative", "points-not-a-number"])
def test_synthetic_bad_option(capsys, tmp_path, data, option, value):
    out = tmp_path / "p.npy"
    rc, _, err = cli(capsys, "synthetic", "sag", data["mesh"], "-o", out, option, value)
    check_error(rc, err, option)
    nothing_written(tmp_path, out)


def test_output_unknown_suffix_found_before_the_fit(capsys, tmp_path, data, monkeypatch):
    import facemorph.cli
    import facemorph.fit

    def no(*a, **k):
        raise AssertionError("the output was not checked first")

    monkeypatch.setattr(facemorph.fit, "fit_surface", no)
    monkeypatch.setattr(facemorph.cli.files, "read", no)  # not even the mesh is read
    out = tmp_path / "out.xyz"
    t0 = time.perf_counter()
    rc, stdout, err = cli(capsys, "fit-surface", data["mesh"], data["points"], "-o", out)
    elapsed = time.perf_counter() - t0
    check_error(rc, err, ["-o", "out.xyz", ".exf"])
    assert elapsed < 2.0, f"{elapsed:.2f} s: the fit ran before the output was checked"
    assert stdout == ""
    nothing_written(tmp_path, out)


def test_output_under_a_file(capsys, tmp_path, data):
    (tmp_path / "afile").write_text("not a folder\n")
    out = tmp_path / "afile" / "out.exf"
    rc, _, err = _fit_surface(capsys, data, data["points"], out)
    check_error(rc, err, ["-o", "afile", "is a file"])
    assert (tmp_path / "afile").read_text() == "not a folder\n"
    nothing_written(tmp_path)


def test_output_is_a_directory(capsys, tmp_path, data):
    out = tmp_path / "folder.exf"
    out.mkdir()
    rc, _, err = _fit_surface(capsys, data, data["points"], out)
    check_error(rc, err, ["-o", "folder.exf", "directory"])
    assert out.is_dir() and not any(out.iterdir())
    nothing_written(tmp_path)


def test_failed_fit_exits_3_and_writes_nothing(capsys, tmp_path, data):
    """A fit that fails (here: made to diverge at once) is exit 3, 'facemorph: fit failed: ...', no output."""
    out = tmp_path / "out.exf"
    rc, _, err = _fit_surface(capsys, data, data["points"], out, "divergence_factor=1e-12")
    check_error(rc, err, ["diverge", "points.npy", "shell.exf"], code=3)
    nothing_written(tmp_path, out)


# ----------------------------------------------------------------------------------------------- EX files
def _ex_text(data) -> str:
    return data["mesh"].read_text()


def _cut_after_element(text: str, k: int) -> str:
    """The text up to (not including) the (k+1)-th record of the 3-D mesh's elements: a cut on a record
    boundary, a file that would parse."""
    start = text.index("!#mesh mesh3d")
    starts = [start + m.start() for m in re.finditer(r"^Element: ", text[start:], re.M)]
    return text[: starts[k]]


def _cut_mid_record(text: str) -> str:
    start = text.index("!#mesh mesh3d")
    starts = [start + m.start() for m in re.finditer(r"^Element: ", text[start:], re.M)]
    rec = text[starts[2]:starts[3]]
    return text[: starts[2] + len(rec) // 2]


EX_CASES = {
    "cut-after-element-1": lambda t: _cut_after_element(t, 1),
    "cut-after-element-5": lambda t: _cut_after_element(t, 5),
    "cut-mid-record": _cut_mid_record,
    "cut-in-groups": lambda t: t[: t.index("Group name: xi2_1") + 40],  # ends in "Node g"
    "zero-bytes": lambda t: "",
    "group-names-undefined-element": lambda t: t.replace("Element group:\n1..6\n", "Element group:\n1..7\n"),
}


@pytest.mark.parametrize("case", list(EX_CASES))
def test_bad_ex(capsys, tmp_path, data, case):
    bad = tmp_path / "cut.exf"
    bad.write_text(EX_CASES[case](_ex_text(data)))
    out = tmp_path / "out.exf"
    rc, _, err = cli(capsys, "convert", bad, out)
    check_error(rc, err, bad)
    nothing_written(tmp_path, out)


def test_ex_without_trailing_newline_warns(capsys, tmp_path, data):
    """A file whose last line has no newline may have lost the end of a number: read, with ONE warning line."""
    p = tmp_path / "nonl.exf"
    p.write_text(_ex_text(data).rstrip("\n"))
    out = tmp_path / "out.exf"
    rc, _, err = cli(capsys, "convert", p, out)
    assert rc == 0, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "nonl.exf" in lines[0] and "newline" in lines[0], err
    assert out.exists()


# ----------------------------------------------------------------------------------------------- embed
def test_embed_slaves_with_the_same_name(capsys, tmp_path, data):
    for sub in ("a", "b"):
        (tmp_path / sub).mkdir()
        np.savetxt(tmp_path / sub / "pts.csv", data["xyz"][:5] * 0.9, delimiter=",")
    outdir = tmp_path / "out"
    rc, _, err = cli(capsys, "embed", "--host-ref", data["mesh"], "--host-deformed", data["mesh"],
                     tmp_path / "a" / "pts.csv", tmp_path / "b" / "pts.csv", "-o", outdir)
    check_error(rc, err, ["pts.csv", "rename"])
    nothing_written(tmp_path, outdir)


def test_embed_inverted_host(capsys, tmp_path, data):
    np.savetxt(tmp_path / "pts.csv", data["xyz"][:5], delimiter=",")
    outdir = tmp_path / "out"
    rc, _, err = cli(capsys, "embed", "--host-ref", data["mesh"], "--host-deformed", data["inverted"],
                     tmp_path / "pts.csv", "-o", outdir)
    line = check_error(rc, err, ["--host-deformed", "inverted.exf", "inverted"])
    assert "topology" not in line, line
    nothing_written(tmp_path, outdir)


# ----------------------------------------------------------------------------------------------- runs
def test_fit_inverted_host_leaves_no_run_directory(capsys, tmp_path, data):
    run_dir = tmp_path / "run"
    cfg = _yaml(tmp_path / "c.yaml", _run_config(run_dir, model={"builtin": None, "host": str(data["inverted"])}))
    rc, _, err = cli(capsys, "fit", cfg, "-q")
    check_error(rc, err, ["inverted.exf", "inverted"])
    nothing_written(tmp_path, run_dir)
    assert not (tmp_path / "runs").exists()


def test_overwrite_keeps_the_users_files(capsys, tmp_path):
    run_dir = tmp_path / "run"
    cfg = _yaml(tmp_path / "c.yaml", _run_config(run_dir))
    rc, _, err = cli(capsys, "fit", cfg, "-q")
    assert rc == 0, err
    (run_dir / "notes.txt").write_text("my notes\n")
    ck = (run_dir / "checkpoint.pt").stat().st_mtime_ns
    rc, _, err = cli(capsys, "fit", cfg, "output.overwrite=true", "-q")
    assert rc == 0, err
    assert (run_dir / "notes.txt").read_text() == "my notes\n"
    assert (run_dir / "checkpoint.pt").stat().st_mtime_ns != ck and (run_dir / "DONE").exists()
    # without overwrite the same directory is refused, naming what to do
    rc, _, err = cli(capsys, "fit", cfg, "-q")
    check_error(rc, err, ["run", "overwrite"])
    assert (run_dir / "notes.txt").exists()


def test_unmarked_directory_with_a_checkpoint_is_refused(capsys, tmp_path):
    """A folder facemorph did not make (no marker) holding notes.txt and a checkpoint.pt: never emptied."""
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "notes.txt").write_text("my notes\n")
    (run_dir / "checkpoint.pt").write_bytes(b"not mine")
    cfg = _yaml(tmp_path / "c.yaml", _run_config(run_dir, output={"overwrite": True}))
    rc, _, err = cli(capsys, "fit", cfg, "-q")
    check_error(rc, err, ["notes.txt", "not a facemorph run directory"])
    assert (run_dir / "notes.txt").read_text() == "my notes\n"
    assert (run_dir / "checkpoint.pt").read_bytes() == b"not mine"


def test_fit_on_a_locked_directory(capsys, tmp_path):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        (run_dir / ".facemorph.lock").write_text(json.dumps(
            {"pid": sleeper.pid, "host": socket.gethostname(), "started": "2026-01-01T00:00:00", "token": "x"}))
        cfg = _yaml(tmp_path / "c.yaml", _run_config(run_dir, output={"overwrite": True}))
        rc, _, err = cli(capsys, "fit", cfg, "-q")
        check_error(rc, err, [f"pid {sleeper.pid}", "run"])
        assert sorted(p.name for p in run_dir.iterdir()) == [".facemorph.lock"]
    finally:
        sleeper.kill()
        sleeper.wait()


# ----------------------------------------------------------------------------------------------- resources
def _limit_file_size():
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (20000, 20000))


def test_disk_full(tmp_path):
    """A file-size limit (as a full disk): exit 2 naming the target, no partial file, no temporary file."""
    out = tmp_path / "out.exf"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
    r = subprocess.run([sys.executable, "-m", "facemorph", "example", "shell", "-o", str(out)], cwd=tmp_path,
                       env=env, preexec_fn=_limit_file_size, capture_output=True, text=True, timeout=120)
    line = check_error(r.returncode, r.stderr, [])
    assert line == f"facemorph: error: cannot write {out}: File too large", line
    nothing_written(tmp_path, out)


def test_too_many_points_for_the_memory(capsys, tmp_path, data, monkeypatch):
    """50 000 points with 200 MB 'available' (FACEMORPH_MEMORY): refused up front, saying what to do;
    --max-points 2000 then fits."""
    monkeypatch.setenv("FACEMORPH_MEMORY", "200000000")
    rng = np.random.default_rng(0)
    many = data["xyz"][rng.integers(0, len(data["xyz"]), 50_000)] + rng.normal(scale=0.1, size=(50_000, 3))
    pts = tmp_path / "many.npy"
    np.save(pts, many)
    out = tmp_path / "out.exf"
    t0 = time.perf_counter()
    rc, _, err = _fit_surface(capsys, data, pts, out)
    check_error(rc, err, ["many.npy", "memory", "--max-points"])
    assert time.perf_counter() - t0 < 10
    nothing_written(tmp_path, out)
    rc, _, err = _fit_surface(capsys, data, pts, out, "--max-points", "2000")
    assert rc == 0, err
    assert out.exists()
