"""Per-image work on any executor: images are independent, so per-image work runs in parallel.

:func:`map_ordered` runs a function over small inputs (paths and a few numbers, never images)
on any :class:`concurrent.futures.Executor`: conecal's own pool of processes (the default),
a Dask cluster (``distributed.Client(...).get_executor()``), ``mpi4py.futures.MPIPoolExecutor``.
The inputs go out in chunks of a few; the results, small records, come back in order. A worker
keeps no state that assumes it was forked from the caller: what it reads once (a scan's flat
field) it keeps keyed by the file it came from (:mod:`conecal.imaging.fields`).

Examples
--------
>>> from concurrent.futures import ThreadPoolExecutor
>>> from conecal.parallel import default_workers, map_ordered
>>> default_workers() >= 1
True
>>> list(map_ordered(abs, [-1, -2, 3], workers=1))
[1, 2, 3]
>>> with ThreadPoolExecutor(2) as ex:
...     list(map_ordered(abs, range(-5, 0), executor=ex))
[5, 4, 3, 2, 1]
"""

from __future__ import annotations

from concurrent.futures import ProcessPoolExecutor
import multiprocessing
import os
import uuid

__all__ = ["chunk_limit", "default_workers", "map_ordered", "run_chunk", "Chunk", "process_pool", "DASK_WORKER_CONFIG"]

#: Items per task at most, when nothing says how large an item is.
MAX_CHUNK = 16
#: Pixels a task reads at most (:func:`chunk_limit`): 16 images of 1024 x 1024, about half a
#: second of work; a task of small images then holds more of them, so that what an executor spends
#: on each task (a Dask client and scheduler about 10 ms) stays small beside its work.
PIXELS_PER_TASK = 16 * 1024 * 1024
#: Tasks submitted ahead of the one whose results are awaited, on a given executor (a cluster of many workers).
IN_FLIGHT = 256
#: Dask settings for the workers of a cluster that runs conecal's per-image work, given to
#: ``dask.config.set`` before the cluster (or its workers) start (docs/executors.md): no
#: statistical profiler (a thread that walks the task's stack every 10 ms) and no
#: ``MALLOC_TRIM_THRESHOLD_`` from the nanny (set, it freezes glibc's mmap threshold at 128 KiB,
#: so that every image-sized array is mapped, page-faulted and unmapped afresh); and an event loop's
#: health check every 100 ms instead of every 20 ms (``distributed.admin.tick.interval``; it still
#: warns of a loop blocked for 3 s): with 20 ms the ticks of the scheduler, the nannies and the
#: workers were about half of an idle cluster's processor time (a ``LocalCluster`` of two workers:
#: 0.042 s a second in the caller's process and 0.040 s in the workers, 0.021 and 0.015 s with
#: 100 ms). A setting already in the environment wins: a cluster started earlier in the same process
#: leaves ``MALLOC_TRIM_THRESHOLD_`` there.
DASK_WORKER_CONFIG = {"distributed.worker.profile.enabled": False,
                      "distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None,
                      "distributed.admin.tick.interval": "100ms"}


def chunk_limit(pixels_per_item: int) -> int:
    """Items per task at most for items of ``pixels_per_item`` pixels each: :data:`PIXELS_PER_TASK` of them,
    one image at least and 1024 at most.

    >>> chunk_limit(1024 * 1024), chunk_limit(128 * 128), chunk_limit(4096 * 4096)
    (16, 1024, 1)
    """
    return int(max(1, min(1024, PIXELS_PER_TASK // max(1, int(pixels_per_item)))))


def default_workers() -> int:
    """The number of processes for per-image work: the cores this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


def process_pool(workers: int) -> ProcessPoolExecutor:
    """conecal's default executor: ``workers`` processes (forked where the system can, else spawned)."""
    ctx = multiprocessing.get_context("fork") if "fork" in multiprocessing.get_all_start_methods() else None
    return ProcessPoolExecutor(max_workers=workers, mp_context=ctx)


class Chunk:
    """The items of one task, with a name for Dask that costs nothing to make.

    A Dask client's ``submit`` (which ``Client.get_executor()``'s ``submit`` calls, pure by
    default) names each task by a hash of its arguments, walking every dataclass, array and path
    of every item: for the model fit about 25 ms a task of 16 images (80 times the cost of
    pickling them), in the caller's process, on the cores that a local cluster's workers run
    on. A task reads files, so its result is no function of its arguments alone: each chunk
    names itself afresh (``__dask_tokenize__``), as ``pure=False`` would. Other executors pickle
    it as they would a list of its items.
    """

    __slots__ = ("items",)

    def __init__(self, items):
        self.items = list(items)

    def __iter__(self):
        return iter(self.items)

    def __len__(self) -> int:
        return len(self.items)

    def __dask_tokenize__(self) -> str:
        return uuid.uuid4().hex


def run_chunk(fn, chunk) -> list:
    """``fn`` over one chunk of items, in a worker (module-level: executors pickle it by name)."""
    return [fn(x) for x in chunk]


def map_ordered(fn, items, workers: int | None = None, bar=None, chunksize: int | None = None, *, executor=None,
                max_chunk: int = MAX_CHUNK):
    """``fn`` over ``items``, results in order: on ``executor``, else on ``workers`` processes, or here for one.

    Parameters
    ----------
    fn : callable
        A module-level function (it is pickled by name).
    items : sequence
        Small, picklable inputs (paths and parameters, not images).
    workers : int, optional
        Processes of the default pool (default: :func:`default_workers`); 1 runs here.
    bar : tqdm, optional
        Updated once per item.
    chunksize : int, optional
        Items per task; default: about eight tasks per worker of the default pool (32 tasks in all on a
        given executor), at most ``max_chunk`` items each.
    executor : concurrent.futures.Executor, optional
        Any executor (a Dask client's, MPI's, a process or thread pool); it is not shut down.
    max_chunk : int
        Items per task at most (:func:`chunk_limit` of an image's size; default :data:`MAX_CHUNK`).

    Yields
    ------
    The results of ``fn``, in the order of ``items``.
    """
    items = list(items)
    workers = default_workers() if workers is None else max(1, int(workers))
    if executor is None and (workers <= 1 or len(items) < 4):
        for it in items:
            yield fn(it)
            if bar is not None:
                bar.update()
        return
    if executor is None:
        chunk = chunksize or max(1, min(max_chunk, len(items) // (8 * workers)))
        with process_pool(workers) as pool:
            yield from _submitted(pool, fn, items, chunk, bar, 4 * workers)
        return
    yield from _submitted(executor, fn, items, chunksize or max(1, min(max_chunk, len(items) // 32)), bar, IN_FLIGHT)


def _submitted(executor, fn, items: list, chunk: int, bar, in_flight: int):
    """Submit ``items`` in chunks of ``chunk``, at most ``in_flight`` chunks ahead (results wait in memory until
    their turn); yield the results in order; cancel what is left on an error."""
    chunks = [Chunk(items[i:i + chunk]) for i in range(0, len(items), chunk)]
    futures, ahead = {}, 0
    try:
        for k, c in enumerate(chunks):
            while ahead < min(k + in_flight, len(chunks)):
                futures[ahead] = executor.submit(run_chunk, fn, chunks[ahead])
                ahead += 1
            yield from futures.pop(k).result()
            if bar is not None:
                bar.update(len(c))
    finally:
        for f in futures.values():
            f.cancel()

