"""``facemorph batch``'s command: a dry run's listing, or a run and its end-of-batch report."""

from __future__ import annotations

from .plan import format_plan, plan_batch
from .records import one_line
from .runner import run_batch
from .summary import format_summary


def cli_batch(args) -> int:
    """``facemorph batch CONFIG [key=value ...] [--dry-run] [-q | -v]`` (see :mod:`facemorph.cli`)."""
    quiet = bool(getattr(args, "quiet", False))
    overrides = list(getattr(args, "overrides", None) or ())
    if getattr(args, "threads", None) is not None:
        overrides.append(f"threads={args.threads}")
    if getattr(args, "dry_run", False):
        print(format_plan(plan_batch(args.config, overrides)), end="")
        return 0
    res = run_batch(args.config, overrides, progress=not quiet)
    if quiet:
        print(res.output)
        return res.exit_code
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
    return res.exit_code
