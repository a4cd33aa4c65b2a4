"""Where the batch's tasks run: in this process, a local process pool, or a dask cluster
(the `Executor` protocol: anything with `map_unordered` plugs in)."""

from __future__ import annotations

import concurrent.futures
import logging
import multiprocessing
import os
import signal
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from typing import Protocol, TypeVar

from amr.errors import OptionsError

Item = TypeVar("Item")
Result = TypeVar("Result")



class Executor(Protocol):
    """Runs fn on every item and yields the results as they complete, in any order.
    fn and the items must pickle when the executor runs them in other processes."""

    def map_unordered(self, fn: Callable[[Item], Result], items: Iterable[Item]) -> Iterator[Result]: ...


class SerialExecutor:
    """In this process, one item after another (workers=1, tests, debugging)."""

    def map_unordered(self, fn: Callable[[Item], Result], items: Iterable[Item]) -> Iterator[Result]:
        for item in items:
            yield fn(item)

    def close(self) -> None:
        pass


def _worker_start(parent_pid: int, initializer: Callable[..., None] | None, initargs: tuple) -> None:
    """Runs first in every worker: Ctrl-C is the parent's to handle (it stops the pool), and a
    worker whose parent is gone (killed, even with SIGKILL, which runs no cleanup) exits within
    a second instead of living on with its runtime's memory."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)

    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(WORKER_WATCH_S)
        os._exit(1)

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()
    if initializer is not None:
        initializer(*initargs)


WORKER_WATCH_S = 0.5


class ProcessExecutor:
    """A pool of worker processes; `initializer(*initargs)` runs once in each (load the runtime).

    Spawned, not forked: the parent holds onnxruntime sessions and their threads, which a fork
    would copy in an undefined state. Workers exit by themselves when the parent dies.
    """

    def __init__(self, workers: int, initializer: Callable[..., None] | None = None,
                 initargs: tuple = ()) -> None:
        self.pool = concurrent.futures.ProcessPoolExecutor(
            max_workers=workers, mp_context=multiprocessing.get_context("spawn"),
            initializer=_worker_start, initargs=(os.getpid(), initializer, initargs))

    def map_unordered(self, fn: Callable[[Item], Result], items: Iterable[Item]) -> Iterator[Result]:
        futures = [self.pool.submit(fn, item) for item in items]
        try:
            for future in concurrent.futures.as_completed(futures):
                yield future.result()
        finally:  # the consumer stopped early (an interrupt): drop what has not started
            for future in futures:
                future.cancel()

    def close(self) -> None:
        self.pool.shutdown(wait=True, cancel_futures=True)


class DaskExecutor:
    """Tasks on a dask.distributed cluster: `scheduler` is "local" or "local:N" (a LocalCluster of
    N single-threaded worker processes on this machine, default 2) or a scheduler's address
    (`dask scheduler` elsewhere, `dask worker ADDRESS` on each machine). Workers load the runtime
    once each, on their first task, from the same bundle path; scans and the encoding cache must
    be at the same paths on every machine (a shared folder). Results come back to this process,
    which alone writes them, so resuming works as with any executor.
    """

    def __init__(self, scheduler: str) -> None:
        try:
            from distributed import Client, LocalCluster
        except ImportError as exc:
            raise OptionsError("--scheduler needs dask.distributed (pip install 'amr-registration[dask]')") from exc
        self.cluster = None
        if scheduler == "local" or scheduler.startswith("local:"):
            count = scheduler.partition(":")[2] or "2"
            if not count.isdigit() or int(count) < 1:
                raise OptionsError(f"--scheduler local:N takes a worker count, got {scheduler!r}")
            self.cluster = LocalCluster(n_workers=int(count), threads_per_worker=1, processes=True,
                                        dashboard_address=None, silence_logs=logging.ERROR)
            self.client = Client(self.cluster)
        else:
            self.client = Client(scheduler, timeout="30s")

    def map_unordered(self, fn: Callable[[Item], Result], items: Iterable[Item]) -> Iterator[Result]:
        from distributed import as_completed

        items = list(items)
        if not items:
            return
        # pure=False: two equal tasks (a rerun) are both run, as with the other executors
        futures = self.client.map(fn, items, pure=False)
        try:
            for future in as_completed(futures):
                yield future.result()
        finally:
            self.client.cancel(futures)

    def close(self) -> None:
        self.client.close()
        if self.cluster is not None:
            self.cluster.close()


