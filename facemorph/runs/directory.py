"""The run directory: choosing it (fresh, resumed, default ``runs/<name>-<time>``), the config fingerprint
that a resume must match, and the checkpoint written after every round."""

from __future__ import annotations

import os
import time
from pathlib import Path

import torch

from ..config import ConfigError
from ..errors import FacemorphError
from .config import RESUMABLE_KEYS, RunConfig, config_to_dict, flatten

CHECKPOINT_VERSION = 1
_RUNS_ROOT = "runs"


def _timestamped(name: str) -> Path:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    base = Path(_RUNS_ROOT) / f"{name}-{stamp}"
    p, k = base, 2
    while p.exists():
        p, k = Path(f"{base}-{k}"), k + 1
    return p


def _latest_run(name: str) -> Path | None:
    root = Path(_RUNS_ROOT)
    if not root.is_dir():
        return None
    cands = [p for p in root.glob(f"{name}-*") if (p / "config.resolved.yaml").exists()]
    return max(cands, key=lambda p: (p.stat().st_mtime, p.name)) if cands else None


def choose_run_dir(cfg: RunConfig, run_dir, resume: bool) -> Path:
    """The run directory, checked (nothing is written): one to resume must hold a run; a fresh run's must be
    missing, empty, or (``output.overwrite``) facemorph's own (:mod:`facemorph.runs.rundir`)."""
    from .rundir import check_dir, check_resumable

    name = str(cfg.name)  # load_config names every run; a RunConfig built without one gives "None", as it always has
    if run_dir is not None:
        d = Path(run_dir)
    elif cfg.output.dir:
        d = Path(cfg.output.dir)
    elif resume:
        latest = _latest_run(name)
        if latest is None:
            raise ConfigError(f"--resume: no earlier run of {cfg.name!r} under {_RUNS_ROOT}/; give --run-dir")
        d = latest
    else:
        return _timestamped(name)
    if resume:
        check_resumable(d)
    else:
        check_dir(d, replace=cfg.output.overwrite, what="run directory")
    return d


def config_fingerprint(cfg: RunConfig) -> dict:
    """The config's keys that decide the fit (all but :data:`RESUMABLE_KEYS`), flattened (``scan.muscle_data``
    stays one value, as checkpoints have recorded it)."""
    return {k: v for k, v in flatten(config_to_dict(cfg), stop=("scan.muscle_data",)).items()
            if not any(k == r or (r.endswith(".") and k.startswith(r)) for r in RESUMABLE_KEYS)}


def write_checkpoint(path: Path, obj: dict) -> None:
    from ..io.atomic import atomic_write

    atomic_write(path, lambda tmp: torch.save(obj, tmp))


def load_checkpoint(path: Path) -> dict:
    try:
        ck = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unreadable checkpoint is bad input
        raise ConfigError(f"{path}: not a readable facemorph checkpoint ({type(exc).__name__}: {exc})") from None
    if not isinstance(ck, dict) or ck.get("version") != CHECKPOINT_VERSION:
        raise ConfigError(f"{path}: not a facemorph checkpoint of version {CHECKPOINT_VERSION}")
    return ck


def checkpoint_round(run_dir: str | os.PathLike) -> int | None:
    """The round of a run directory's checkpoint, or None when it has none or cannot be read (not a facemorph
    checkpoint of :data:`CHECKPOINT_VERSION`): what a resume would continue after."""
    path = Path(run_dir) / "checkpoint.pt"
    if not path.is_file():
        return None
    try:
        return int(load_checkpoint(path)["round"])
    except (FacemorphError, KeyError, TypeError, ValueError):  # unreadable, or not a round: nothing to resume
        return None
