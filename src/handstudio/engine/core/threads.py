"""How many threads the BLAS (OpenBLAS, MKL) and OpenMP pools may use: the one setting for
every process HandStudio runs.

The numerics' matrix products are small (a frame's 2,000 x 28 Jacobian, a 29 x 29 normal
matrix, a subject's 32 x 32 Schur block): OpenBLAS's default of one thread per CPU hands
each of them to a second thread and waits for it, and on a 2-core machine that second
thread waits for a core. The tracker was measured 4-8x slower so (78 % of its samples in
OpenBLAS's thread hand-off), a tracked frame on a busy machine 10-20x; the fits and the
training's per-frame products lose the same way, and where HandStudio runs work side by
side (the frames' initialisations on two threads, the training's thread pool, two Dask
workers) the parallelism is its own, one BLAS thread each. docs/benchmarks.md ("BLAS
threads") has the measurements.

    limit_blas_threads()       this process's pools to BLAS_THREADS for the rest of its
                               life, and the variables its child processes start with
    one_blas_thread()          a context with the pools at BLAS_THREADS while it lasts

The command line (app.cli.main) calls limit_blas_threads first, so the window, every
command and the processes they start (the fit, training and dataset children, the local
Dask cluster's workers, the kernel compilation) run with it; the children's entry points
call it too. A library user who calls the engine from their own script keeps their own
settings unless they call it.
"""
from __future__ import annotations

import os
import sys

from threadpoolctl import threadpool_limits

BLAS_THREADS = 1       # BLAS / OpenMP threads per HandStudio process (module docstring)
THREAD_VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def limit_blas_threads() -> None:
    """BLAS and OpenMP at BLAS_THREADS thread(s) in this process and in the processes it
    starts from now on: THREAD_VARS in os.environ (a BLAS reads them when it is loaded:
    numpy's and scipy's, here if they are not loaded yet, and in every spawned child),
    and, when numpy is already loaded, its pools set by threadpoolctl."""

    for var in THREAD_VARS:
        os.environ[var] = str(BLAS_THREADS)
    if "numpy" in sys.modules or "scipy" in sys.modules:
        threadpool_limits(limits=BLAS_THREADS)


def one_blas_thread():
    """A context in which BLAS (OpenBLAS, MKL) runs on BLAS_THREADS thread(s)
    (threadpoolctl; process-wide while it lasts), for code that may run in a process
    limit_blas_threads has not set (the tracker called from a user's script)."""

    return threadpool_limits(limits=BLAS_THREADS, user_api="blas")
