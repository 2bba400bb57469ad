"""Scans, before the fit: clean a skin scan (:mod:`.preprocess`: crop, boundary trim, voxel downsampling,
outliers, normals; Open3D inside the functions) and bring it and its landmarks into the model's frame
(:mod:`.registration`: landmark similarity, then ICP). Reading scan files is :mod:`facemorph.io.scans`.
The former ``facemorph.scan`` module's names are re-exported (so ``facemorph.scan.preprocess`` is the
function; import the module's other names with ``from facemorph.scan.preprocess import ...``).
"""

from __future__ import annotations

from .preprocess import (
    PreprocessOptions,
    Scan,
    StepReport,
    boundary_edges,
    distance_to_boundary,
    estimate_normals,
    orient_normals,
    preprocess,
    read_scan,
    region_mask,
    surface_distance,
    vertex_normals,
)

__all__ = [
    "PreprocessOptions",
    "Scan",
    "StepReport",
    "boundary_edges",
    "distance_to_boundary",
    "estimate_normals",
    "orient_normals",
    "preprocess",
    "read_scan",
    "region_mask",
    "surface_distance",
    "vertex_normals",
]
