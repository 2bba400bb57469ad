"""Runs: ``facemorph fit CONFIG [key=value ...] [--resume]``, one subject through the pipeline, resumable.

:func:`run` takes a config (:mod:`.config`: YAML → :class:`RunConfig`) through model → inputs (scan,
registration) → rounds (the fit) → outputs and metrics (transfer, files), recorded in a run directory
(:mod:`.directory`; :mod:`.rundir`: which files are facemorph's, the lock); :func:`run_many` fits several runs
of one template as one batch. docs/run.md; ``facemorph fit``'s printing part is :mod:`facemorph.cli.fit`.
"""

from __future__ import annotations

from ..fit import stop_reason  # the fit's stopping rule, re-exported where runs had it
from .directory import CHECKPOINT_VERSION, checkpoint_round
from .drivers import run, run_many
from .inputs import Inputs, Truth, prepare
from .log import LoggerTakeover
from .metrics import RunResult, landmark_markdown, package_versions, table_markdown
from .model import shell_face_model

__all__ = [
    "CHECKPOINT_VERSION",
    "Inputs",
    "LoggerTakeover",
    "RunResult",
    "Truth",
    "checkpoint_round",
    "landmark_markdown",
    "package_versions",
    "prepare",
    "run",
    "run_many",
    "shell_face_model",
    "stop_reason",
    "table_markdown",
]
