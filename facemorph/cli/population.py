"""``facemorph population make|summarize``: a population of subject scans; a batch's population outputs."""

from __future__ import annotations

from .options import COUNT, number


def _stderr_line(line: str) -> None:
    """A progress line on stderr (``make_subjects``' ``report`` without a terminal)."""
    import sys

    print(line, file=sys.stderr, flush=True)


def _cmd_population(args) -> int:
    """``facemorph population make|summarize``: a population of subject scans; a batch's population outputs."""
    from .. import population

    if args.population_command == "make":
        manifest = population.make_subjects(args.output, n=args.subjects, seed=args.seed,
                                            max_points=None if args.max_points == 0 else args.max_points,
                                            corrupt=tuple(args.corrupt or ()), progress=not getattr(args, "quiet", False),
                                            report=_stderr_line)
        print(f"wrote {manifest} ({args.subjects} subjects; provenance in {manifest.parent / 'subjects.json'})")
        return 0
    s = population.summarize_batch(args.batch_dir, args.output, modes=args.modes, figure=not args.no_figure,
                                   space=args.space)
    ev = ", ".join(f"{100 * r:.1f}" for r in s["explained_variance_ratio"][:5]) or "none"
    print(f"wrote {s['out_dir']}: {s['n']} subjects pooled" + (f", {len(s['failed'])} failed ({', '.join(sorted(s['failed']))})"
          if s["failed"] else "") + f"; mean node spread {s['mean_spread_mm']:.4g} mm (max {s['max_spread_mm']:.4g}); "
          f"{s['n_modes']} mode(s), explained variance % {ev}")
    return 0


def add_population(sub, common) -> None:
    q = sub.add_parser("population", parents=[common], help="population of subject scans; population outputs of a batch",
                       description="make: write a population of subject scans (real face geometry from menpo3d and "
                       "MNE under known, documented deformations) with landmarks, subjects.json (provenance) and the "
                       "manifest subjects.csv. summarize: recompute the population outputs (mean model, per-node "
                       "spread, principal modes, overview figure) of a batch output folder from its subjects/*/ run "
                       "directories that have a DONE file.")
    pop = q.add_subparsers(dest="population_command", metavar="ACTION")
    pop.required = True
    r = pop.add_parser("make", parents=[common], help="write a population of subject scans and its manifest")
    r.add_argument("output", metavar="OUT", help="output folder (sNN.ply, sNN.csv, subjects.json, subjects.csv)")
    r.add_argument("--subjects", type=COUNT, default=6, metavar="N", help="number of subjects (default 6)")
    r.add_argument("--seed", type=int, default=0, help="random seed of the deformation parameters (default 0)")
    r.add_argument("-q", "--quiet", action="store_true",
                   help="no progress (a bar on a terminal, else a line a subject on stderr)")
    r.add_argument("--max-points", type=number(int, 0), default=20000, metavar="M",
                   help="scans with more vertices become point clouds of M vertices (default 20000; 0: keep all)")
    r.add_argument("--corrupt", nargs="+", metavar="ID", default=None,
                   help="write these subjects' scans damaged (truncated PLY), for fault-tolerance tests")
    r.set_defaults(func=_cmd_population)
    r = pop.add_parser("summarize", parents=[common], help="population outputs of a batch output folder")
    r.add_argument("batch_dir", metavar="BATCH_OUTPUT_DIR", help="a facemorph batch output folder (with subjects/)")
    r.add_argument("-o", "--output", default=None, metavar="DIR",
                   help="where to write (default: BATCH_OUTPUT_DIR/population)")
    r.add_argument("--modes", type=number(int, 0), default=3, help="modes written as meshes at mean +- 2 sigma (default 3)")
    r.add_argument("--space", default="nodes", choices=["parameters", "nodes"],
                   help="PCA of the node positions (default) or of every nodal parameter")
    r.add_argument("--no-figure", action="store_true", help="skip overview.png")
    r.set_defaults(func=_cmd_population)
