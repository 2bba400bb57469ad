"""Where a batch's subjects run: a local 'spawn' process pool or a Dask cluster (:func:`make_executor`)."""

from __future__ import annotations

import logging
import os
import secrets
from collections.abc import Iterable
from typing import Any

from ..config import ConfigError
from ..errors import MissingDependencyError
from .config import BatchConfig
from .worker import init_worker, run_group

_THREAD_ENV = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")


class Executor:
    """What the batch needs of an executor: submit/stop/close (each kind's own), futures' state and results."""

    slots: int
    describe: str

    def submit(self, task: dict) -> Any:  # a future of run_group(task)
        raise NotImplementedError

    def stop(self, futures: Iterable) -> None:  # cancel ``futures`` and close
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError

    @staticmethod
    def done(fut) -> bool:
        return fut.done()

    @staticmethod
    def result(fut):
        return fut.result()


class LocalExecutor(Executor):
    """A 'spawn' process pool with ``workers`` processes, each with ``threads`` threads (torch, OpenMP, BLAS)."""

    def __init__(self, workers: int, threads: int) -> None:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        self.workers, self.threads = workers, threads
        self._make = lambda: ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"),
                                                 initializer=init_worker, initargs=(threads, os.getpid()))
        self.pool = self._make()
        self.slots = workers
        self.describe = f"local process pool ({workers} x {threads} threads)"

    def submit(self, task: dict):
        from concurrent.futures.process import BrokenProcessPool

        saved = {k: os.environ.get(k) for k in _THREAD_ENV}
        os.environ.update({k: str(self.threads) for k in _THREAD_ENV})  # what the spawned workers inherit
        try:
            try:
                return self.pool.submit(run_group, task)
            except BrokenProcessPool:  # a worker died earlier: start a fresh pool for the rest
                self.pool.shutdown(wait=False, cancel_futures=True)
                self.pool = self._make()
                return self.pool.submit(run_group, task)
        finally:
            for k, v in saved.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v

    def stop(self, futures: Iterable) -> None:
        for f in futures:
            f.cancel()
        procs = list(getattr(self.pool, "_processes", {}).values())
        for p in procs:  # terminate the running fits (their checkpoints are atomic)
            if p.is_alive():
                p.terminate()
        for p in procs:
            p.join(5)
        self.pool.shutdown(wait=False, cancel_futures=True)

    def close(self) -> None:
        self.pool.shutdown(wait=True, cancel_futures=True)


class DaskExecutor(Executor):
    """``distributed.Client(scheduler)``, or a LocalCluster of ``workers`` processes started for the batch."""

    def __init__(self, workers: int, threads: int, scheduler: str | None, where: str) -> None:
        try:
            import distributed
        except ImportError:
            raise MissingDependencyError("executor: dask needs the optional dependency 'distributed': "
                                         "pip install 'facemorph[cluster]'") from None
        self.distributed = distributed
        self.cluster: distributed.LocalCluster | None = None
        self.client: distributed.Client | None = None  # set below; None once closed
        env = {k: str(threads) for k in _THREAD_ENV}
        try:
            if scheduler is None:
                self.cluster = distributed.LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                                                        dashboard_address=None, silence_logs=logging.ERROR, env=env)
                self.client = distributed.Client(self.cluster)
                self.describe = f"dask LocalCluster ({workers} x {threads} threads)"
            else:
                self.client = distributed.Client(scheduler, timeout=30)
                self.describe = f"dask scheduler {scheduler}"
        except (OSError, TimeoutError) as exc:
            if self.cluster is not None:
                self.cluster.close()
            raise ConfigError(f"{where}: cannot reach the dask scheduler {scheduler or '(LocalCluster)'}: {exc}") from None
        self.slots = workers

    def submit(self, task: dict):
        ids = "-".join(s["id"] for s in task["subjects"])[:80]
        assert self.client is not None, "the executor is closed"
        return self.client.submit(run_group, task, key=f"facemorph-batch-{ids}-{secrets.token_hex(4)}", pure=False)

    def stop(self, futures: Iterable) -> None:
        futures = list(futures)
        try:
            if futures and self.client is not None:
                self.client.cancel(futures, force=True)
        except Exception:  # noqa: BLE001, S110 - best effort while stopping
            pass
        self.close()

    def close(self) -> None:
        for obj in (self.client, self.cluster):
            if obj is not None:
                try:
                    obj.close()
                except Exception:  # noqa: BLE001, S110 - best effort
                    pass
        self.client = self.cluster = None


def make_executor(bc: BatchConfig) -> Executor:
    """The batch's executor (``executor: local | dask``), started: an unreachable scheduler or a missing
    package fails here, before anything is written."""
    if bc.executor == "local":
        return LocalExecutor(bc.workers, bc.threads)
    return DaskExecutor(bc.workers, bc.threads, bc.scheduler, bc.at("scheduler"))
