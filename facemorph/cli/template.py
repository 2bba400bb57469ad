"""``python -m facemorph.template OUTDIR``: write the fsaverage face model into OUTDIR (printing its summary)."""

from __future__ import annotations

import json
import logging
from collections.abc import Sequence

from ..errors import FacemorphError
from ..template.fsaverage import fsaverage_face_model
from ..template.model import jsonable


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m facemorph.template OUTDIR``: write the fsaverage face model into OUTDIR."""
    import argparse

    p = argparse.ArgumentParser(prog="python -m facemorph.template", description="Write the fsaverage face model.")
    p.add_argument("outdir", help="output folder (host.exf, muscles/, landmarks.csv, model.json)")
    p.add_argument("--shape", type=int, nargs=3, default=(10, 8, 2), metavar=("N1", "N2", "N3"))
    p.add_argument("--thickness", type=float, default=12.0, help="nominal soft-tissue depth in mm")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        model = fsaverage_face_model(shape=tuple(args.shape), thickness=args.thickness)
    except FacemorphError as exc:
        print(f"error: {exc}")
        return 1
    model.write(args.outdir)
    print(json.dumps(jsonable(model.summary()), indent=1))
    return 0
