"""The training's worker threads (TrainOptions.threads): a thread pool for the per-frame loops
of the joint LM and the per-subject loops (engine.learn.trainer, engine.learn.reduced_system).

The compiled kernels (engine.learn.reduced_kernels) and most numpy work release the GIL, so threads
give real parallelism here. Independent items (`map`) come back in order, the same results
for any thread count; sums over frames are split into `threads` fixed contiguous chunks
(`chunks`, `map_chunks`), each with its own accumulators, which the caller adds in chunk
order: the results are deterministic for a given thread count and differ from the serial
ones by rounding only (tests/engine/test_train_threads.py).

Each trainer owns its pool (made on first use, shut down when the pool object goes); no
pool is shared between trainers or kept by the module.
"""
from __future__ import annotations

import os
import threading
import weakref
from concurrent.futures import Future, ThreadPoolExecutor


def available_cpus() -> int:
    """The CPUs this process may run on (its affinity mask; the CPU count elsewhere)."""
    try:
        return max(len(os.sched_getaffinity(0)), 1)
    except AttributeError:       # pragma: no cover - platforms without affinity
        return max(os.cpu_count() or 1, 1)


def thread_count(threads: int) -> int:
    """The worker threads for a TrainOptions.threads value: itself, or (0 or less) every
    CPU this process may use."""
    t = int(threads)
    return available_cpus() if t <= 0 else t


def chunks(n: int, threads: int) -> list:
    """The fixed split of range(n) into min(threads, n) contiguous (lo, hi) chunks."""
    T = max(min(int(threads), n), 1)
    return [(n * c // T, n * (c + 1) // T) for c in range(T)]


class ThreadPool:
    """`threads` worker threads (1: everything runs in the calling thread).

    map(fn, items): [fn(x) for x in items] on the workers, results in order;
    map_chunks(fn, n): [fn(c, lo, hi) for the fixed chunks of range(n)], chunk 0 on the
        calling thread, the others on the workers;
    submit(fn, *args): a concurrent.futures.Future (run at once when serial)."""

    def __init__(self, threads: int):
        self.threads = max(int(threads), 1)
        self._pool = None
        self._lock = threading.Lock()

    def _executor(self):
        """The ThreadPoolExecutor (None when serial), made on first use."""
        if self.threads == 1:
            return None
        with self._lock:
            if self._pool is None:
                self._pool = ThreadPoolExecutor(self.threads, thread_name_prefix="handstudio-train")
                weakref.finalize(self, self._pool.shutdown, wait=False)
            return self._pool

    def map(self, fn, items) -> list:
        items = list(items)
        ex = self._executor() if len(items) > 1 else None
        if ex is None:
            return [fn(x) for x in items]
        return list(ex.map(fn, items))

    def chunks(self, n: int) -> list:
        return chunks(n, self.threads)

    def map_chunks(self, fn, n: int) -> list:
        """Callers sum the chunks' partial results in chunk order, so a given thread count
        always gives the same rounding."""
        parts = self.chunks(n)
        ex = self._executor() if len(parts) > 1 else None
        if ex is None:
            return [fn(c, lo, hi) for c, (lo, hi) in enumerate(parts)]
        futs = [ex.submit(fn, c, lo, hi) for c, (lo, hi) in enumerate(parts) if c > 0]
        first = fn(0, *parts[0])
        return [first] + [f.result() for f in futs]

    def submit(self, fn, *args):
        ex = self._executor()
        if ex is None:
            fut = Future()
            try:
                fut.set_result(fn(*args))
            except BaseException as exc:   # noqa: BLE001 - handed to the caller's result()
                fut.set_exception(exc)
            return fut
        return ex.submit(fn, *args)

    def shutdown(self) -> None:
        with self._lock:
            if self._pool is not None:
                self._pool.shutdown(wait=False)
                self._pool = None
