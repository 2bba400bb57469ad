"""Batches: ``facemorph batch CONFIG [key=value ...] [--dry-run] [-q | -v]``: one template, many subjects.

The single-subject run (:func:`facemorph.runs.run`) once per subject of a manifest, on a local process pool or
a Dask cluster, restartable from its state file (``batch.json``); one module a step: config → manifest → plan
→ executors (worker) → runner → summary. docs/batch.md; the command is :mod:`facemorph.cli.batch`.
"""

from __future__ import annotations

from .config import BatchConfig, load_batch_config, load_run_config
from .manifest import Subject, read_manifest
from .plan import STATE_VERSION, Plan, format_plan, plan_batch
from .runner import EXIT_CODES, BatchResult, run_batch
from .runner import EXIT_CONFIG as EXIT_CONFIG
from .runner import EXIT_DONE as EXIT_DONE
from .runner import EXIT_INTERRUPTED as EXIT_INTERRUPTED
from .runner import EXIT_NONE_DONE as EXIT_NONE_DONE
from .runner import EXIT_PARTIAL as EXIT_PARTIAL
from .summary import flatten_metrics as flatten_metrics
from .summary import format_summary as format_summary
from .worker import WATCHDOG_PERIOD as WATCHDOG_PERIOD

__all__ = [
    "EXIT_CODES",
    "STATE_VERSION",
    "BatchConfig",
    "BatchResult",
    "Plan",
    "Subject",
    "format_plan",
    "load_batch_config",
    "load_run_config",
    "plan_batch",
    "read_manifest",
    "run_batch",
]
