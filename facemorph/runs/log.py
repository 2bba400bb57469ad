"""A run's log: facemorph's records go to ``run.log`` while other handlers see what they saw before
(:class:`LoggerTakeover`, which the batch's ``batch.log`` uses too)."""

from __future__ import annotations

import logging
import logging.handlers
import time
from pathlib import Path


class Forward(logging.Handler):
    """Pass records on to the root logger's handlers, from the level that applied before the run."""

    def emit(self, record: logging.LogRecord) -> None:  # pragma: no cover - trivial
        logging.getLogger().handle(record)


class LoggerTakeover:
    """A logger that writes files of its own (``run.log``, ``batch.log``): it handles INFO and up itself and no
    longer propagates, while the root logger's handlers keep seeing what they saw before (records from the
    level in force before, :class:`Forward`). Add the logger's handlers after this; :meth:`release` removes
    and closes them and puts the logger back as it was."""

    def __init__(self, logger: logging.Logger) -> None:
        self.logger = logger
        self.saved = (logger.level, logger.propagate)
        eff = logger.getEffectiveLevel()
        self.forward = Forward(eff)
        logger.setLevel(min(eff, logging.INFO))
        logger.propagate = False
        logger.addHandler(self.forward)

    def release(self, *handlers: logging.Handler | None) -> None:
        for h in (self.forward, *handlers):
            if h is not None:
                self.logger.removeHandler(h)
                h.close()
        self.logger.setLevel(self.saved[0])
        self.logger.propagate = self.saved[1]


class RunLog:
    """The run's log file: facemorph's INFO records go to ``run.log`` (buffered until the directory exists);
    other handlers keep seeing what they saw before (records from the level in force before the run)."""

    def __init__(self) -> None:
        self.memory = logging.handlers.MemoryHandler(100000, flushLevel=logging.CRITICAL + 1)
        self.memory.setLevel(logging.INFO)
        self.file: logging.Handler | None = None
        self.taken = LoggerTakeover(logging.getLogger("facemorph"))
        self.logger = self.taken.logger
        self.logger.addHandler(self.memory)

    def open(self, path: Path) -> None:
        self.file = logging.FileHandler(path, mode="a", encoding="utf-8")
        self.file.setLevel(logging.INFO)
        self.file.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
        self.memory.setTarget(self.file)
        self.memory.flush()
        self.logger.removeHandler(self.memory)
        self.memory.close()
        self.logger.addHandler(self.file)

    def close(self) -> None:
        self.taken.release(self.memory, self.file)


def log_line(d: Path, msg: str, level: str = "INFO") -> None:
    from ..io.atomic import append_line

    append_line(d / "run.log", f"{time.strftime('%Y-%m-%d %H:%M:%S')} {level} facemorph.runs: {msg}")
