"""Work on every core: images are independent, so per-image work runs in a pool of processes.

Examples
--------
>>> from conecal.parallel import default_workers, map_ordered
>>> default_workers() >= 1
True
>>> list(map_ordered(abs, [-1, -2, 3], workers=1))
[1, 2, 3]
"""

from __future__ import annotations

from concurrent.futures import ProcessPoolExecutor
import multiprocessing
import os

__all__ = ["default_workers", "map_ordered"]


def default_workers() -> int:
    """The number of processes for per-image work: the cores this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


def map_ordered(fn, items, workers: int, bar=None, chunksize: int | None = None):
    """``fn`` over ``items``, results in order, on ``workers`` processes (forked), or here for one.

    Parameters
    ----------
    fn : callable
        A module-level function (it is pickled by name).
    items : sequence
        Small, picklable inputs.
    workers : int
    bar : tqdm, optional
        Updated once per item.
    chunksize : int, optional
        Items per task; default: about eight tasks per worker, at most 16 items each.

    Yields
    ------
    The results of ``fn``, in the order of ``items``.
    """
    items = list(items)
    if workers <= 1 or len(items) < 4:
        for it in items:
            yield fn(it)
            if bar is not None:
                bar.update()
        return
    ctx = multiprocessing.get_context("fork") if "fork" in multiprocessing.get_all_start_methods() else None
    chunk = chunksize or max(1, min(16, len(items) // (8 * workers)))
    with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
        for res in pool.map(fn, items, chunksize=chunk):
            yield res
            if bar is not None:
                bar.update()
