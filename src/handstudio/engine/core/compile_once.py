"""Run a piece of warm-up work once per process, in one thread, before threads need it.

The engine's numba kernels are compiled on their first call and cached on disk
(`cache=True`). When several threads of one process make that first call at once (the
worker threads of an in-process Dask cluster in the evaluation, the training's thread pool),
they queue on numba's compiler lock, and the fresh-install test run hung twice there with
the GIL held by no Python thread. The third such hang showed the holder: the main thread
inside a Qt destructor, deadlocked with a Dask thread whose automatic garbage collection was
freeing Qt widgets (fixed in the app by app.main_thread_gc). The warm-up stays: it keeps the
compilation out of the threads.

`once(name, work)` runs `work()` under one process-wide lock, at most once per name: other
threads wait for it; calls made while it runs, from the warm-up itself, return at once. The
fit's kernels are warmed by engine.fit.kernel_warmup, the training's by engine.learn.trainer.
"""
from __future__ import annotations

import threading
from typing import Callable

_LOCK = threading.RLock()
_STATE: dict[str, str] = {}          # name -> "running" | "done"


def once(name: str, work: Callable[[], None]) -> None:
    """Run `work()` unless `name` is done or running (idempotent, thread-safe)."""
    with _LOCK:
        if name in _STATE:
            return
        _STATE[name] = "running"
        try:
            work()
            _STATE[name] = "done"
        except BaseException:
            del _STATE[name]
            raise


def state(name: str) -> str | None:
    """"running", "done" or None (not started)."""
    return _STATE.get(name)
