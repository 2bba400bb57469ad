"""``python -m facemorph.template OUTDIR``: write the fsaverage face model into OUTDIR."""

from ..cli.template import main  # the entry point is the CLI's

raise SystemExit(main())
