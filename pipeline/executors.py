"""Where per-item work runs. Both executors yield each item's finished rows as they come.

``local``: loky worker processes (joblib's engine). Each worker watches the run's pid
and exits when the run is gone (``watch_parent``): a ``kill -9`` of the run leaves no
worker taking queued items. At most ``2 × workers`` tasks are in flight, so when a worker dies (segfault, OOM kill) the suspects are known: they are run
again one at a time in a fresh pool, and the one that kills its worker alone becomes a
``failed: crashed`` row. Everything else carries on.

``dask``: dask.distributed futures (``pure=False``: re-running an item must not be
deduplicated by the scheduler). Tasks retry their own transient errors (``run_item``), so
dask's ``retries`` stays 0; a task that kills its worker too often comes back as
``KilledWorker`` and becomes a ``failed: crashed`` row.
"""
from __future__ import annotations

import os
from collections import deque
from concurrent.futures import FIRST_COMPLETED, wait
from typing import Callable, Iterable, Iterator

from joblib.externals.loky import ProcessPoolExecutor
from joblib.externals.loky.process_executor import BrokenProcessPool, TerminatedWorkerError

from pipeline.worker import Task, crashed_rows, run_item, watch_parent

Outcome = list[dict]


class LocalExecutor:
    name = "local"

    def __init__(self, workers: int = 1, window: int = 2):
        self.workers = max(1, int(workers))
        self.window = max(1, int(window))
        self._executor, self._size = None, 0

    def map(self, tasks: Iterable[Task], fn: Callable[[Task], Outcome] = run_item) -> Iterator[Outcome]:
        if self.workers == 1:
            for task in tasks:  # in-process: no pickling, easy to debug
                yield fn(task)
            return
        yield from self._map_pool(iter(tasks), fn, self.workers)

    def _pool(self, workers: int, fresh: bool = False):
        """This run's own loky pool (not loky's process-wide reusable one, which joblib's
        ``Parallel`` in the same process would also take over); a new one after a crash."""
        if fresh or self._executor is None or self._size != workers:
            self.close()
            self._executor = ProcessPoolExecutor(max_workers=workers, initializer=watch_parent,
                                                 initargs=(os.getpid(),))
            self._size = workers
        return self._executor

    def _map_pool(self, tasks: Iterator[Task], fn, workers: int) -> Iterator[Outcome]:
        executor = self._pool(workers)
        in_flight: dict = {}
        suspects: deque[Task] = deque()

        def refill():
            while len(in_flight) < self.window * workers:
                task = next(tasks, None)
                if task is None:
                    return
                in_flight[executor.submit(fn, task)] = task

        refill()
        while in_flight:
            done, _ = wait(list(in_flight), return_when=FIRST_COMPLETED)
            broken = False
            for future in done:
                task = in_flight.pop(future)
                try:
                    yield future.result()
                except (TerminatedWorkerError, BrokenProcessPool):
                    suspects.append(task)
                    broken = True
            if broken:
                suspects.extend(in_flight.values())
                in_flight.clear()
                yield from self._isolate(list(suspects), fn)
                suspects.clear()
                executor = self._pool(workers, fresh=True)
            refill()

    def _isolate(self, suspects: Iterable[Task], fn) -> Iterator[Outcome]:
        for task in suspects:
            executor = self._pool(1, fresh=True)
            try:
                yield executor.submit(fn, task).result()
            except (TerminatedWorkerError, BrokenProcessPool) as exc:
                yield crashed_rows(task, f"worker process died running this item: {exc}"[:500])

    def close(self) -> None:
        if self._executor is not None:
            self._executor.shutdown(wait=True, kill_workers=True)
            self._executor = None


class DaskExecutor:
    name = "dask"

    def __init__(self, scheduler: str | None = None, workers: int = 2, window: int = 4,
                 resources: dict[str, float] | None = None):
        from distributed import Client, LocalCluster

        self._cluster = None
        if scheduler:
            self.client = Client(scheduler)
        else:
            # Each worker offers what the stages ask for, once (e.g. one SfM task at a time).
            self._cluster = LocalCluster(n_workers=max(1, workers), threads_per_worker=1,
                                         processes=True, host="127.0.0.1",
                                         dashboard_address="127.0.0.1:0",
                                         resources=dict(resources or {}) or None)
            self.client = Client(self._cluster)
        self.window = max(1, int(window)) * max(1, workers)
        self._warned: set[str] = set()

    def _resources_for(self, wanted: dict[str, float]) -> dict[str, float] | None:
        """A resource no worker offers would leave tasks waiting forever: drop it, and say so."""
        if not wanted:
            return None
        offered = set()
        for info in self.client.scheduler_info().get("workers", {}).values():
            offered |= set(info.get("resources") or {})
        missing = set(wanted) - offered
        for name in missing - self._warned:
            print(f"warning: no dask worker offers resource {name!r} (start workers with "
                  f"`dask worker ... --resources {name}=1`); running without it")
            self._warned.add(name)
        kept = {k: v for k, v in wanted.items() if k not in missing}
        return kept or None

    def map(self, tasks: Iterable[Task], fn: Callable[[Task], Outcome] = run_item) -> Iterator[Outcome]:
        from distributed import as_completed
        from distributed.scheduler import KilledWorker

        tasks = iter(tasks)
        owner: dict = {}

        def submit(task: Task):
            resources = self._resources_for(task.stage.resources)
            future = self.client.submit(fn, task, pure=False, retries=0, resources=resources,
                                        key=f"{task.stage.name}-{task.item_key[:16]}-{id(task):x}")
            owner[future.key] = task
            return future

        first = [submit(t) for _, t in zip(range(self.window), tasks)]
        pending = as_completed(first)
        for future in pending:
            task = owner.pop(future.key)
            try:
                yield future.result()
            except KilledWorker as exc:
                yield crashed_rows(task, f"dask worker died running this item: {exc}"[:500])
            except Exception as exc:  # noqa: BLE001 - e.g. unpicklable result
                yield crashed_rows(task, f"{type(exc).__name__}: {exc}"[:500])
            future.release()
            nxt = next(tasks, None)
            if nxt is not None:
                pending.add(submit(nxt))

    def close(self) -> None:
        self.client.close()
        if self._cluster is not None:
            self._cluster.close()


def make_executor(kind: str, workers: int, scheduler: str | None = None, window: int = 2,
                  resources: dict[str, float] | None = None):
    """``resources``: what one task of any stage may hold (a LocalCluster offers each once)."""
    if kind == "local":
        return LocalExecutor(workers, window)
    if kind == "dask":
        return DaskExecutor(scheduler=scheduler, workers=workers, window=window, resources=resources)
    raise ValueError(f"unknown executor {kind!r} (choose local or dask)")
