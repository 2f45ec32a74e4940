"""Where a study's tasks run: processes on this machine, or a dask.distributed cluster.

Both engines take the same tasks, a picklable function and its argument tuples, and give back
the same results (each task is a plain function of its arguments), through two calls:

- ``map(fn, items)``: the results in the order of ``items`` (the IPSO tuner's swarms);
- ``unordered(fn, items)``: ``(position, result)`` pairs as tasks finish (a study writes each
  subject as soon as it is done).

:class:`LocalEngine` is a ``concurrent.futures.ProcessPoolExecutor`` of spawned processes.
:class:`DaskEngine` starts a ``distributed.LocalCluster`` of worker processes bound to
127.0.0.1 (its HTTP server too, on a free port), or connects to an existing scheduler at ``address`` (a lab's cluster,
or one deployed in a cloud through dask's deployment packages; see docs/study.md). Dask
re-runs the tasks of a worker that dies on the others, so a killed worker loses no task.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import signal
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

from ..errors import UserInputError

ENGINES = ("local", "dask")


def _ignore_sigint() -> None:
    """Worker start-up: Ctrl-C (SIGINT to the whole process group) is the parent's to handle;
    it cancels the pending tasks and shuts the pool down."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


class LocalEngine:
    """``workers`` spawned processes on this machine (1: run in this process, no pool)."""

    name = "local"

    def __init__(self, workers: int = 2) -> None:
        if workers < 1:
            raise UserInputError(f"--workers must be at least 1, got {workers}")
        self.workers = int(workers)
        self._pool: ProcessPoolExecutor | None = None

    def __enter__(self) -> "LocalEngine":
        if self.workers > 1:
            self._pool = ProcessPoolExecutor(max_workers=self.workers, mp_context=mp.get_context("spawn"),
                                             initializer=_ignore_sigint)
        return self

    def __exit__(self, *exc) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None

    def map(self, fn: Callable, items: Iterable) -> list:
        """``[fn(x) for x in items]``, spread over the processes."""
        items = list(items)
        if self._pool is None:
            return [fn(x) for x in items]
        return list(self._pool.map(fn, items))

    def unordered(self, fn: Callable, args: Sequence[tuple]) -> Iterator[tuple[int, object]]:
        """``(k, fn(*args[k]))`` as each finishes; pending tasks are cancelled if the caller stops."""
        if self._pool is None:
            for k, a in enumerate(args):
                yield k, fn(*a)
            return
        pending = {self._pool.submit(fn, *a): k for k, a in enumerate(args)}
        try:
            while pending:
                done, _ = wait(pending, return_when=FIRST_COMPLETED)
                for f in done:
                    yield pending.pop(f), f.result()
        finally:
            for f in pending:
                f.cancel()


class DaskEngine:
    """dask.distributed: a LocalCluster of ``workers`` single-threaded processes on 127.0.0.1, or
    the scheduler at ``address`` (``tcp://host:8786``) when given, reached within ``connect_timeout_s``."""

    name = "dask"

    def __init__(self, workers: int = 2, address: str | None = None, connect_timeout_s: float = 10.0) -> None:
        if workers < 1:
            raise UserInputError(f"--workers must be at least 1, got {workers}")
        self.workers, self.address, self.connect_timeout_s = int(workers), address, float(connect_timeout_s)
        self.cluster = None
        self.client = None

    def __enter__(self) -> "DaskEngine":
        try:
            from distributed import Client, LocalCluster
        except ImportError:
            raise UserInputError("--engine dask needs dask.distributed: pip install 'ewrehab[study]'") from None
        if self.address is None:
            # the worker processes start with Ctrl-C ignored (inherited): it is this process's to handle
            old = signal.signal(signal.SIGINT, signal.SIG_IGN)
            try:
                self.cluster = LocalCluster(n_workers=self.workers, threads_per_worker=1, processes=True,
                                            host="127.0.0.1", dashboard_address="127.0.0.1:0", protocol="tcp",
                                            silence_logs=logging.ERROR)
            finally:
                signal.signal(signal.SIGINT, old)
            self.client = Client(self.cluster)
        else:
            try:
                self.client = Client(self.address, timeout=f"{self.connect_timeout_s}s")
            except (OSError, TimeoutError, ValueError) as e:
                raise UserInputError(f"--address {self.address}: cannot reach a dask scheduler ({e})") from None
        return self

    def __exit__(self, *exc) -> None:
        if self.client is not None:
            self.client.close()
        if self.cluster is not None:
            self.cluster.close()
        self.client = self.cluster = None

    def map(self, fn: Callable, items: Iterable) -> list:
        """``[fn(x) for x in items]`` on the workers (``pure=False``: every call runs)."""
        return self.client.gather(self.client.map(fn, list(items), pure=False))

    def unordered(self, fn: Callable, args: Sequence[tuple]) -> Iterator[tuple[int, object]]:
        """``(k, fn(*args[k]))`` as each finishes; pending tasks are cancelled if the caller stops."""
        from distributed import as_completed

        futures = [self.client.submit(fn, *a, pure=False) for a in args]
        where = {f.key: k for k, f in enumerate(futures)}
        try:
            for f in as_completed(futures):
                yield where[f.key], f.result()
        finally:
            self.client.cancel([f for f in futures if not f.done()])


def make_engine(name: str, workers: int = 2, address: str | None = None):
    """``local`` or ``dask`` (``address`` only with dask)."""
    if name not in ENGINES:
        raise UserInputError(f"--engine must be one of {', '.join(ENGINES)}, got {name!r}")
    if address is not None and name != "dask":
        raise UserInputError("--address needs --engine dask")
    return LocalEngine(workers) if name == "local" else DaskEngine(workers, address)
