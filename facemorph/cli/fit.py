"""``facemorph fit``: a YAML-configured, resumable fitting run (:mod:`facemorph.runs`); its progress lines and
its end-of-run summary."""

from __future__ import annotations

import sys
from collections.abc import Mapping


def round_line(rec: Mapping, max_outer: int | None = None) -> str:
    """One progress line for a round's record (what runs print when there is no terminal)."""
    lm = rec.get("landmarks")
    return (f"round {rec.get('round', rec.get('iteration'))}{'/' + str(max_outer) if max_outer else ''}: data RMS "
            f"{rec['rms']:.4g} mm (max {rec['max']:.4g}), volume {rec['volume_change_percent']:+.4g} %, "
            f"{rec['evaluations']} evaluations, {rec['time_s']:.1f} s"
            + (f", landmark term {lm:.3g}" if isinstance(lm, float) else "")
            + (f", converged ({rec.get('stop_reason')})" if rec.get("converged") else ""))


def _report(result) -> None:
    """The end-of-run summary: one line, the metrics table, the landmark table."""
    from ..runs.metrics import landmark_markdown

    f = result.metrics["fit"]
    print(f"{result.run_dir}: {f['rounds']} round(s){' (converged)' if f['converged'] else ''}"
          + (f", resumed after round {result.resumed_from}" if result.resumed_from is not None else "")
          + f", data RMS {f['rms_initial']:.4g} -> {f['rms_final']:.4g} mm, volume change "
          f"{f['volume_change_percent']:+.2g} %, {result.metrics['time_s']:.1f} s")
    print(result.table(), end="")
    lm = landmark_markdown(result.metrics)
    if lm:
        print("\n" + lm, end="")


def cli_fit(args) -> int:
    """``facemorph fit CONFIG [key=value ...] [--resume] [--run-dir DIR] [-q | -v]`` (see :mod:`facemorph.cli`)."""
    from tqdm import tqdm

    from ..runs.config import load_config
    from ..runs.drivers import run

    overrides = list(args.overrides or ())
    if getattr(args, "threads", None) is not None:
        overrides.append(f"threads={args.threads}")
    cfg = load_config(args.config, overrides)
    quiet = bool(getattr(args, "quiet", False))
    tty = sys.stderr.isatty()
    bar = None if quiet or not tty else tqdm(total=cfg.fit.max_outer, desc="fit", unit="round", file=sys.stderr,
                                             leave=False, dynamic_ncols=True)

    def progress(rec: dict) -> None:
        if bar is not None:
            bar.n = rec["round"]
            bar.set_postfix(rms=f"{rec['rms']:.4g}", dV=f"{rec['volume_change_percent']:+.3g}%", refresh=False)
            bar.refresh()
        elif not quiet:  # no terminal (nohup, SLURM, a notebook's !facemorph): one line a round
            print(round_line(rec, cfg.fit.max_outer), file=sys.stderr, flush=True)

    try:
        result = run(cfg, run_dir=args.run_dir, resume=bool(args.resume), callback=progress)
    finally:
        if bar is not None:
            bar.close()
    if quiet:
        print(result.run_dir)
    else:
        _report(result)
    return 0


def add_fit(sub, common) -> None:
    q = sub.add_parser("fit", parents=[common], help="run a YAML-configured, resumable fit (model, scan, muscles)",
                       description="Fit a face model (host + embedded muscles) to a scan as CONFIG (YAML, see "
                       "docs/config.md and configs/) describes, with key=value overrides of dotted keys (e.g. "
                       "fit.volume_local=10 scan.synthetic.points=2000). Writes a run directory: resolved config, "
                       "versions, log, per-round metrics.jsonl, checkpoints, the customized meshes (EX, VTK), "
                       "metrics.json (Table 1), figures, and DONE last. Exit codes: 0 done, 2 bad config or input, "
                       "3 the fit failed (diverged or inverted elements).")
    q.add_argument("config", help="run config (.yaml)")
    q.add_argument("overrides", nargs="*", metavar="key=value", help="config overrides (dotted keys, YAML values)")
    q.add_argument("--resume", action="store_true", help="continue a run from its last checkpoint (the run in "
                   "--run-dir or output.dir, else the latest runs/<name>-*)")
    q.add_argument("--run-dir", default=None, metavar="DIR", help="run directory (default: output.dir, else "
                   "runs/<name>-<YYYYmmdd-HHMMSS>)")
    q.add_argument("-q", "--quiet", action="store_true", help="no progress bar or table: print the run directory only")
    q.add_argument("--threads", default=None, metavar="N|auto",
                   help="torch and BLAS threads (the config's threads, default auto)")
    q.set_defaults(func=cli_fit)
