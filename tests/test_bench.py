"""Smoke runs of bench scripts at tiny sizes (``--quick``): the JSON has its fields and the configurations
agree. No timing assertions: the machine is shared."""

from __future__ import annotations

import json

import pytest
from conftest import load_bench


@pytest.fixture(scope="module")
def batch_bench():
    return load_bench("batch")


def test_batch_bench_quick(batch_bench, tmp_path, capsys):
    import torch

    threads = torch.get_num_threads()
    capsys.readouterr()
    try:
        res = batch_bench.main(["--quick", "--workdir", str(tmp_path)])  # sets torch's threads to 1
    finally:
        torch.set_num_threads(threads)
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 1 and json.loads(lines[0]) == json.loads(json.dumps(res))  # ONE JSON line
    assert res["bench"] == "batch"
    for k in ("platform", "cpus", "load_1min_start", "load_1min_end", "torch", "threads", "device"):
        assert k in res["machine"], k
    s = res["settings"]
    S = s["subjects"]
    assert S == 2 and s["rounds"] == 2 and s["elements"] > 0
    cli = res["cli"]
    names = [c["name"] for c in cli["configs"]]
    assert names == ["local workers=1", "local workers=2", "batched=2 workers=1"]
    for c in cli["configs"]:
        assert c["exit_code"] == 0 and c["done"] == S, c
        for k in ("wall_s", "cpu_s", "subjects_per_min"):
            assert c[k] > 0, (c["name"], k)
        assert c["max_abs_param_diff_mm"] <= 1e-3, c  # float32 preconditioner: batched and single fits agree to the inner tolerance
    assert cli["configs"][0]["subject_rounds_in_batched_fits"] == 0
    assert cli["configs"][2]["subject_rounds_in_batched_fits"] > 0  # the batched run did fit subjects together
    assert cli["max_abs_param_diff_mm"] <= 1e-3
    assert cli["reference_vs_fit_surface_max_abs_diff_mm"] <= 1e-3
    fit = res["fit"]
    assert [r["B"] for r in fit["rows"]] == [1, 2]
    for r in fit["rows"]:
        for k in ("batched_s", "loop_s", "batched_subjects_per_min", "loop_subjects_per_min", "speedup"):
            assert r[k] > 0, (r["B"], k)
        assert len(r["rounds_batched"]) == len(r["rounds_loop"]) == r["B"]
        assert r["max_abs_param_diff_mm"] <= 1e-3, r
    assert fit["max_abs_param_diff_mm"] <= 1e-3


def test_family_bench_one_shell(capsys):
    """bench/family.py on one curved shell: ONE JSON line, the case's rounds and quality against its floor."""
    import torch

    bench = load_bench("family")
    threads = torch.get_num_threads()
    capsys.readouterr()
    try:
        res = bench.main(["--cases", "shell0", "max_outer=3"])  # sets torch's threads to 1
    finally:
        torch.set_num_threads(threads)
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 1 and json.loads(lines[0]) == json.loads(json.dumps(res))
    assert res["bench"] == "family" and res["overrides"] == {"max_outer": "3"}
    row = res["shell0"]
    assert row["converged"] and 1 <= row["rounds"] <= 3 and row["cpu_s"] > 0
    assert 0.98 < row["rms_over_floor"] < 1.02 and abs(row["volume_change_percent"]) < 0.01
