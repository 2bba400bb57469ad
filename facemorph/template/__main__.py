"""``python -m facemorph.template OUTDIR``: write the fsaverage face model into OUTDIR."""

from .fsaverage import main

raise SystemExit(main())
