"""Populations (issue #7), one at each end of ``facemorph batch``: :func:`make_subjects` writes a population of
subject scans (real face geometry under known deformations: sources, frames, make, manifest), and
:func:`summarize` pools a finished batch's customized models into its population outputs (mean model, spread,
modes, figure: stats, rundirs, summary, figure). The manual: docs/population.md.
"""

from __future__ import annotations

from .figure import overview_figure
from .frames import VOLUME_PRESERVING, deform, deformation_determinant, face_frame
from .make import PARAMETER_RANGES, RECIPES, make_subjects
from .make import _draw as _draw  # the tests draw deformations as make_subjects does
from .manifest import ManifestEntry, read_manifest
from .rundirs import check_correspondence, done_run_dirs, read_run_models
from .sources import FACE_MODEL_NAMES, SOURCES, source_geometry
from .stats import (
    PCAResult,
    PopulationError,
    mode_displacements,
    node_positions,
    node_spread,
    parameter_matrix,
    pca_modes,
    population_mean,
)
from .summary import summarize, summarize_batch

_FACE_MODEL_NAMES = FACE_MODEL_NAMES  # the name it had before the split (the tests use it)

__all__ = [
    "PARAMETER_RANGES",
    "RECIPES",
    "SOURCES",
    "VOLUME_PRESERVING",
    "ManifestEntry",
    "PCAResult",
    "PopulationError",
    "check_correspondence",
    "deform",
    "deformation_determinant",
    "done_run_dirs",
    "face_frame",
    "make_subjects",
    "mode_displacements",
    "node_positions",
    "node_spread",
    "overview_figure",
    "parameter_matrix",
    "pca_modes",
    "population_mean",
    "read_manifest",
    "read_run_models",
    "source_geometry",
    "summarize",
    "summarize_batch",
]
