"""A run's log: facemorph's records go to ``run.log`` while other handlers see what they saw before."""

from __future__ import annotations

import logging
import logging.handlers
import time
from pathlib import Path


class Forward(logging.Handler):
    """Pass records on to the root logger's handlers, from the level that applied before the run."""

    def emit(self, record: logging.LogRecord) -> None:  # pragma: no cover - trivial
        logging.getLogger().handle(record)


class RunLog:
    """The run's log file: facemorph's INFO records go to ``run.log`` (buffered until the directory exists);
    other handlers keep seeing what they saw before (records from the level in force before the run)."""

    def __init__(self) -> None:
        self.logger = logging.getLogger("facemorph")
        self.saved = (self.logger.level, self.logger.propagate)
        eff = self.logger.getEffectiveLevel()
        self.forward = Forward(eff)
        self.memory = logging.handlers.MemoryHandler(100000, flushLevel=logging.CRITICAL + 1)
        self.memory.setLevel(logging.INFO)
        self.file: logging.Handler | None = None
        self.logger.setLevel(min(eff, logging.INFO))
        self.logger.propagate = False
        self.logger.addHandler(self.forward)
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
        for h in (self.forward, self.memory, self.file):
            if h is not None:
                self.logger.removeHandler(h)
                h.close()
        self.logger.setLevel(self.saved[0])
        self.logger.propagate = self.saved[1]


def log_line(d: Path, msg: str, level: str = "INFO") -> None:
    from ..io.atomic import append_line

    append_line(d / "run.log", f"{time.strftime('%Y-%m-%d %H:%M:%S')} {level} facemorph.run: {msg}")
