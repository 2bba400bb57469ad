"""Directories facemorph owns: the run-directory marker, what facemorph writes there, and directory locks.

:data:`MARKER` (``.facemorph-run``) is the first file of every run or batch-subject directory; replacing a run
removes only what :func:`is_output` recognises; :class:`DirLock` keeps one process at a time in a directory.
The rules: ``docs/run.md#the-run-directory``.
"""

from __future__ import annotations

import fnmatch
import json
import os
import secrets
import socket
import time
from pathlib import Path

from ..config import ConfigError

__all__ = ["MARKER", "RUN_LOCK", "DirLock", "is_output", "is_marked", "mark", "foreign_files", "check_dir", "prepare_dir",
           "check_resumable", "alive", "is_temp"]

#: The marker file of a facemorph run directory (written first).
MARKER = ".facemorph-run"
#: The lock file of a run directory while a run uses it.
RUN_LOCK = ".facemorph.lock"

_MESH = ("exf", "vtu", "vtp", "ply", "obj", "stl")
#: What facemorph writes into a run directory, as POSIX glob patterns relative to it (facemorph.runs's
#: module notes list the files; ERROR.json is a failed batch subject's).
OUTPUT_PATTERNS: tuple[str, ...] = (
    MARKER, RUN_LOCK, "config.resolved.yaml", "versions.json", "run.log", "metrics.jsonl", "checkpoint.pt",
    "scan_points.npy", "transform.json", "scan_registered.exf", "scan_registered.ply", "scan_registered.vtp",
    "scan_landmarks.vtp", "metrics.json",
    "metrics.md", "DONE", "FAILED", "ERROR.json",
    "reference/host.exf", "reference/muscles/*.exf", "subject/host.exf", "subject/muscles/*.exf",
    "figures/*.png",
    *(f"host.{s}" for s in _MESH), *(f"host_*.{s}" for s in _MESH), *(f"muscles/*.{s}" for s in _MESH),
)
#: Folders facemorph makes in a run directory (removed when a replaced run leaves them empty).
OUTPUT_DIRS = ("reference/muscles", "reference", "subject/muscles", "subject", "muscles", "figures")


def is_temp(name: str) -> bool:
    """An atomic write's temporary file (:func:`facemorph.io.atomic.atomic_write`: ``.<stem>.<pid>.<hex>.tmp<suffix>``)."""
    return name.startswith(".") and ".tmp" in name


def is_output(rel: str) -> bool:
    """Whether ``rel`` (a POSIX path relative to a run directory) is a file facemorph writes there."""
    parent, _, name = rel.rpartition("/")
    if is_temp(name) and (not parent or parent in OUTPUT_DIRS):
        return True
    return any(fnmatch.fnmatchcase(rel, p) for p in OUTPUT_PATTERNS)


def _files(d: Path) -> list[str]:
    """Every file under ``d`` (relative POSIX paths), but a run's lock (held while the directory is prepared)."""
    return sorted(r for r in (p.relative_to(d).as_posix() for p in d.rglob("*") if not p.is_dir()) if r != RUN_LOCK)


def is_marked(d: Path) -> bool:
    """Whether ``d`` holds facemorph's run-directory marker."""
    return (Path(d) / MARKER).is_file()


def foreign_files(d: Path) -> list[str]:
    """Files (relative POSIX paths) in ``d`` that facemorph did not write there."""
    return [f for f in _files(Path(d)) if not is_output(f)]


def mark(d: Path, kind: str = "run") -> Path:
    """Write the marker into ``d`` (made if missing) unless it is there; returns its path."""
    from .. import __version__
    from ..io.atomic import atomic_write_text

    d = Path(d)
    d.mkdir(parents=True, exist_ok=True)
    p = d / MARKER
    if not p.is_file():
        atomic_write_text(p, json.dumps({"facemorph": __version__, "kind": kind,
                                         "created": time.strftime("%Y-%m-%dT%H:%M:%S%z")}) + "\n")
    return p


def _refuse(d: Path, foreign: list[str], what: str) -> ConfigError:
    shown = ", ".join(foreign[:5]) + (f" and {len(foreign) - 5} more" if len(foreign) > 5 else "")
    return ConfigError(f"{what}: {d} holds files facemorph did not write ({shown}) and no {MARKER} marker: it is not "
                       "a facemorph run directory; refusing to use it (choose another directory, or move those files)")


def check_dir(d: Path, *, replace: bool, what: str = "run directory") -> list[str]:
    """The checks of :func:`prepare_dir` (nothing is changed); returns the files in ``d``."""
    d = Path(d)
    if d.exists() and not d.is_dir():
        raise ConfigError(f"{what}: {d} exists and is not a directory")
    files = _files(d) if d.exists() else []
    if files:
        foreign = [f for f in files if not is_output(f)]
        if not is_marked(d) and foreign:
            raise _refuse(d, foreign, what)
        if not replace:
            raise ConfigError(f"{what} {d} exists: continue it with --resume, replace it with output.overwrite=true, "
                              "or choose another --run-dir")
    return files


def prepare_dir(d: Path, *, replace: bool, what: str = "run directory", kind: str = "run") -> list[str]:
    """Make ``d`` a fresh run directory: marked, and without facemorph's outputs of an earlier run.

    ``d`` may be missing or empty; otherwise ``replace`` must be true, and then only facemorph's outputs
    (:func:`is_output`) are removed. A directory without the marker that holds other files is refused.

    Returns:
        the files kept (relative paths of files facemorph did not write), to report.

    Raises:
        ConfigError: ``d`` is not a directory; it is not empty and ``replace`` is false; it is unmarked and
            holds files facemorph did not write.
    """
    d = Path(d)
    files = check_dir(d, replace=replace, what=what)
    kept: list[str] = []
    if files:
        foreign = [f for f in files if not is_output(f)]
        for f in files:
            if f in foreign or f in (MARKER, RUN_LOCK):
                continue
            (d / f).unlink(missing_ok=True)
        for sub in OUTPUT_DIRS:  # deepest first
            p = d / sub
            if p.is_dir() and not any(p.iterdir()):
                p.rmdir()
        kept = foreign
    mark(d, kind)
    return kept


def check_resumable(d: Path, what: str = "--resume") -> None:
    """Raise unless ``d`` holds a facemorph run to continue (marked, or a run from before markers)."""
    d = Path(d)
    if not d.is_dir() or not ((d / "config.resolved.yaml").is_file() or (d / "checkpoint.pt").is_file()):
        raise ConfigError(f"{what}: {d} is not a facemorph run directory (no config.resolved.yaml)")
    if not is_marked(d):
        foreign = foreign_files(d)
        if foreign:
            raise _refuse(d, foreign, what)


# ------------------------------------------------------------------------------------------------ locks
def alive(pid) -> bool:
    """Whether process ``pid`` exists on this host."""
    if not isinstance(pid, int) or pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


class DirLock:
    """One facemorph process at a time in a directory: ``path`` created with ``O_EXCL``, holding the pid, host,
    start time and ``token``. A lock left by a dead process on this host is taken over; a live one (or one
    from another host) is a :class:`ConfigError` naming its holder. :meth:`release` removes the file if it is
    still this lock's (a later holder's is left alone)."""

    def __init__(self, path: str | os.PathLike, what: str = "run") -> None:
        self.path = Path(path)
        self.token = secrets.token_hex(8)
        me = {"pid": os.getpid(), "host": socket.gethostname(), "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
              "token": self.token}
        where = self.path.parent
        for _ in range(3):
            try:
                fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
            except FileExistsError:
                try:
                    other = json.loads(self.path.read_text(encoding="utf-8"))
                except (OSError, ValueError):
                    other = {}
                if not isinstance(other, dict):
                    other = {}
                if other.get("host") == me["host"] and alive(other.get("pid")):
                    raise ConfigError(f"{where}: another facemorph {what} (pid {other.get('pid')}, started "
                                      f"{other.get('started')}) is using this directory") from None
                if other.get("host") not in (None, me["host"]):
                    raise ConfigError(f"{where}: a facemorph {what} on host {other.get('host')} (pid "
                                      f"{other.get('pid')}) holds {self.path}; remove it if that {what} is gone") from None
                if not other and time.time() - _mtime(self.path) < 2.0:
                    time.sleep(0.2)  # being written by its holder right now
                    continue
                self.path.unlink(missing_ok=True)
                continue
            except FileNotFoundError:
                raise ConfigError(f"{where}: no such directory for the {what} lock") from None
            with os.fdopen(fd, "w", encoding="utf-8") as fh:
                json.dump(me, fh)
                fh.flush()
                os.fsync(fh.fileno())
            return
        raise ConfigError(f"{where}: cannot take the {what} lock {self.path}")

    def holds(self) -> bool:
        try:
            return json.loads(self.path.read_text(encoding="utf-8")).get("token") == self.token
        except (OSError, ValueError, AttributeError):
            return False

    def release(self) -> None:
        if self.holds():
            self.path.unlink(missing_ok=True)

    def __enter__(self) -> DirLock:
        return self

    def __exit__(self, *exc) -> None:
        self.release()


def _mtime(p: Path) -> float:
    try:
        return p.stat().st_mtime
    except OSError:
        return 0.0
