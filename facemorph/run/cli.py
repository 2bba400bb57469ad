"""``facemorph fit``'s printing part: the progress lines and the end-of-run summary."""

from __future__ import annotations

import sys
from collections.abc import Mapping

from ..runconfig import load_config
from .drivers import run
from .metrics import landmark_markdown


def round_line(rec: Mapping, max_outer: int | None = None) -> str:
    """One progress line for a round's record (what runs print when there is no terminal)."""
    lm = rec.get("landmarks")
    return (f"round {rec.get('round', rec.get('iteration'))}{'/' + str(max_outer) if max_outer else ''}: data RMS "
            f"{rec['rms']:.4g} mm (max {rec['max']:.4g}), volume {rec['volume_change_percent']:+.4g} %, "
            f"{rec['evaluations']} evaluations, {rec['time_s']:.1f} s"
            + (f", landmark term {lm:.3g}" if isinstance(lm, float) else "")
            + (f", converged ({rec.get('stop_reason')})" if rec.get("converged") else ""))


def cli_fit(args) -> int:
    """``facemorph fit CONFIG [key=value ...] [--resume] [--run-dir DIR] [-q | -v]`` (see :mod:`facemorph.cli`)."""
    from tqdm import tqdm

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
        return 0
    f = result.metrics["fit"]
    print(f"{result.run_dir}: {f['rounds']} round(s){' (converged)' if f['converged'] else ''}"
          + (f", resumed after round {result.resumed_from}" if result.resumed_from is not None else "")
          + f", data RMS {f['rms_initial']:.4g} -> {f['rms_final']:.4g} mm, volume change "
          f"{f['volume_change_percent']:+.2g} %, {result.metrics['time_s']:.1f} s")
    print(result.table(), end="")
    lm = landmark_markdown(result.metrics)
    if lm:
        print("\n" + lm, end="")
    return 0
