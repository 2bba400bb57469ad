"""``facemorph batch``: one run per subject of a manifest, restartable (:mod:`facemorph.batch`); a dry run's
listing, or a run and its end-of-batch report."""

from __future__ import annotations

import argparse

from .options import COUNT


def _stderr_line(line: str) -> None:
    """A finished subject's line on stderr (``run_batch``'s ``report`` without a terminal)."""
    import sys

    print(line, file=sys.stderr, flush=True)


def subject_round_line(sid: str, rec: dict) -> None:
    """A round's line on stderr, in the worker (``run_batch``'s ``on_round``; module-level, so it pickles)."""
    import sys

    from .fit import round_line

    print(f"subject {sid}: {round_line(rec)}", file=sys.stderr, flush=True)


def _report(res) -> None:
    """The end-of-batch report: the counts, the summary table, each failure in a line, the population."""
    from ..batch.records import one_line
    from ..batch.summary import format_summary

    c = res.counts
    print(f"{res.output}: {c['done']} done ({len(res.skipped)} skipped as up to date), {c['failed']} failed"
          + (f", {c['interrupted']} interrupted" if c.get("interrupted") else "")
          + f"; summary {res.output / 'summary.csv'}")
    print(format_summary(res.output), end="")
    for sid, err in res.failed.items():
        print(f"  failed {sid}: {one_line(str(err.get('type', 'error')) + ': ' + str(err.get('message', '')), 200)}")
    pop = res.state.get("population") or {}
    if pop.get("ran"):
        print(f"  population: {res.output / 'population'}")


def cli_batch(args) -> int:
    """``facemorph batch CONFIG [key=value ...] [--dry-run] [-q | -v]`` (see :mod:`facemorph.cli`)."""
    from ..batch.plan import format_plan, plan_batch
    from ..batch.runner import run_batch

    quiet = bool(getattr(args, "quiet", False))
    overrides = list(getattr(args, "overrides", None) or ())
    if getattr(args, "threads", None) is not None:
        overrides.append(f"threads={args.threads}")
    if getattr(args, "dry_run", False):
        print(format_plan(plan_batch(args.config, overrides)), end="")
        return 0
    res = run_batch(args.config, overrides, progress=not quiet, report=_stderr_line, on_round=subject_round_line)
    if quiet:
        print(res.output)
    else:
        _report(res)
    return res.exit_code


def add_batch(sub, common) -> None:
    q = sub.add_parser("batch", parents=[common], help="run a population batch: one fit per subject of a manifest",
                       formatter_class=argparse.RawDescriptionHelpFormatter,
                       description="Fit the run config of CONFIG (a batch config, YAML: subjects, run, executor, workers,\n"
                       "threads, scheduler, output, batched, population; see facemorph.batch) once per subject of its\n"
                       "manifest (CSV id,scan[,landmarks][,run keys...], or YAML), on a local process pool or a Dask\n"
                       "cluster. Overrides: batch keys (executor=dask workers=4 scheduler=tcp://HOST:PORT) and\n"
                       "run.<dotted run key>=value for every subject (run.fit.max_outer=2).\n\n"
                       "Writes OUTPUT/batch.json (the state: per subject status, input and output sha256, errors),\n"
                       "batch.log, subjects/<id>/ (run directories; ERROR.json for a failure), summary.csv/.json and\n"
                       "population/. A rerun skips the subjects that are done and intact and redoes the rest\n"
                       "(failed, interrupted, changed inputs, tampered outputs); --dry-run says which and why.",
                       epilog="exit codes:\n  0    every subject done\n  4    partial: some subjects done, some "
                       "failed\n  5    no subject done\n  2    a bad batch config or manifest (nothing is run)\n"
                       "  130  interrupted (Ctrl-C, SIGTERM): running subjects are marked interrupted; rerun to "
                       "complete")
    q.add_argument("config", help="batch config (.yaml)")
    q.add_argument("overrides", nargs="*", metavar="key=value",
                   help="batch keys (executor, workers, threads, scheduler, output, ...) and run.<dotted key> overrides")
    q.add_argument("--dry-run", action="store_true",
                   help="check everything and list which subjects would run, resume or be skipped, and why")
    q.add_argument("-q", "--quiet", action="store_true", help="no progress bar or report: print the batch directory only")
    q.add_argument("--threads", default=None, metavar="N", type=COUNT, help="torch and BLAS threads per worker (the "
                   "batch config's threads, default 1)")
    q.set_defaults(func=cli_batch)
