"""The pairs of a benchmark in parallel: `map_pairs` runs one function per pair in this process or in spawned
worker processes and returns the results in input order.

Every pair runs single-threaded (torch, numba and OpenCV), whatever the number of workers: torch's
multi-threaded reductions round differently (inlier probabilities move by up to 7e-6 between one and two
threads), so one thread per pair is what makes the figures independent of `workers`. The default number of
workers is the number of CPUs this process may run on, so workers x threads <= cores.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Callable, Iterable, Iterator, Sequence
from typing import Any

from sfmcli.errors import InputError
from sfmcli.evaluation.cache import FeatureCache
from sfmcli.evaluation.methods import Method, MethodRunner

# fn(runner, cache, methods, item) -> the outcomes of every method on one pair
PairFn = Callable[[MethodRunner, FeatureCache | None, Sequence[Method], Any], list]


def available_cpus() -> int:
    """CPUs this process may run on (its affinity mask where the OS has one, else the CPU count)."""
    if hasattr(os, "sched_getaffinity"):
        return max(1, len(os.sched_getaffinity(0)))
    return os.cpu_count() or 1


def resolve_workers(workers: int | None, num_pairs: int) -> int:
    """Worker processes for `num_pairs` pairs: `workers` (None: available_cpus()), at most one per pair and at
    least 1; InputError when `workers` < 1."""
    if workers is not None and workers < 1:
        raise InputError(f"--workers must be at least 1, got {workers}")
    return max(1, min(available_cpus() if workers is None else workers, num_pairs))


def _set_threads(cv_threads: int, torch_threads: int | None) -> tuple[int, int | None]:
    """Set OpenCV's and (unless None) torch's thread counts (numba follows torch's); returns the previous ones."""
    import cv2

    before = cv2.getNumThreads(), None
    cv2.setNumThreads(cv_threads)
    if torch_threads is not None:
        import torch

        before = before[0], torch.get_num_threads()
        torch.set_num_threads(torch_threads)
    return before


@contextlib.contextmanager
def single_threaded(torch_too: bool) -> Iterator[None]:
    """OpenCV (and, with `torch_too`, torch and so numba) on one thread inside the block, restored after."""
    before = _set_threads(1, 1 if torch_too else None)
    try:
        yield
    finally:
        _set_threads(*before)


@contextlib.contextmanager
def one_blas_thread() -> Iterator[None]:
    """Processes started inside the block give numpy's BLAS one thread (it reads these when it loads): its
    threads otherwise spin after every product, on cores the other workers need."""
    names = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
    before = {name: os.environ.get(name) for name in names}
    os.environ.update(dict.fromkeys(names, "1"))
    try:
        yield
    finally:
        for name, value in before.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value


_WORKER: dict = {}


def _init_worker(fn: PairFn, runner: MethodRunner, cache: FeatureCache | None, methods: Sequence[Method]) -> None:
    """A worker's state, single-threaded; Ctrl-C is left to the main process, which ends the pool."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _set_threads(1, 1 if any(m.is_network for m in methods) else None)
    _WORKER.update(fn=fn, runner=runner, cache=cache, methods=methods)


def _run(task: tuple[int, Any]) -> tuple[int, list, dict]:
    """One pair in a worker: (index, outcomes, the images this pair extracted or read from the disk cache)."""
    index, item = task
    cache = _WORKER["cache"]
    if cache is not None:
        cache.sources.clear()
    out = _WORKER["fn"](_WORKER["runner"], cache, _WORKER["methods"], item)
    return index, out, {} if cache is None else dict(cache.sources)


def map_pairs(fn: PairFn, items: Iterable[Any], num_items: int, runner: MethodRunner, cache: FeatureCache | None,
              methods: Sequence[Method], workers: int | None = 1,
              on_pair: Callable[[], None] | None = None) -> list[list]:
    """[fn(runner, cache, methods, item) for item in items] (`num_items` of them), in input order.

    With one worker (after `resolve_workers`) the pairs run in this process; else in that many spawned
    processes, each with its own copy of `runner` and `cache` (pruners load once per worker; a disk cache is
    shared); `cache`'s counters then count each image the workers extracted or read from the disk once. `fn`
    must be a module-level function (it is pickled), and scripts need the `if __name__ == "__main__":` guard.
    `on_pair()` is called as each pair finishes. An exception of a pair (e.g. an unreadable image) is raised
    here.
    """
    workers = resolve_workers(workers, num_items)
    with_torch = any(m.is_network for m in methods)
    if workers == 1:
        results = []
        with single_threaded(with_torch):
            for item in items:
                results.append(fn(runner, cache, methods, item))
                if on_pair is not None:
                    on_pair()
        return results
    import multiprocessing

    results = [None] * num_items
    sources: dict = {}
    with one_blas_thread():
        pool = multiprocessing.get_context("spawn").Pool(workers, initializer=_init_worker,
                                                         initargs=(fn, runner, cache, methods))
    try:
        # consecutive pairs often share an image: a chunk keeps them in one worker's memory cache
        chunksize = max(1, min(8, num_items // (4 * workers)))
        for index, out, seen in pool.imap_unordered(_run, enumerate(items), chunksize=chunksize):
            results[index] = out
            for path, how in seen.items():  # an image two workers needed counts once, extracted if either did
                if sources.get(path) != "extracted":
                    sources[path] = how
            if on_pair is not None:
                on_pair()
        if cache is not None:
            cache.sources.update(sources)
            cache.misses += sum(how == "extracted" for how in sources.values())
            cache.hits += sum(how == "cached" for how in sources.values())
    finally:
        # once every result is in, the workers have nothing left to write (cache entries are written before a
        # pair returns): ending them skips their interpreter's teardown of torch (about 0.5 s)
        pool.terminate()
        pool.join()
    return results
