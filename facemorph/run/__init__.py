"""YAML-configured, resumable fitting runs: ``facemorph fit CONFIG [key=value ...] [--resume]``.

:func:`run` takes a config through model → scan (→ registration) → surface fit → host-mesh transfer →
outputs and records it in a run directory; :func:`run_many` fits several runs of one template as one batched
problem. The run directory, rounds and resuming: docs/run.md. One module a stage: model → inputs →
directory (and its checkpoint) → rounds → outputs and metrics, driven by drivers; ``facemorph fit``'s printing
part is :mod:`facemorph.cli.fit`.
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
