"""The benchmarks (`python -m benchmarks.NAME`).

Importing the package sets the thread pools of numba, OpenMP and the BLAS to one thread
(NUMBA_NUM_THREADS, OMP_NUM_THREADS, OPENBLAS_NUM_THREADS, MKL_NUM_THREADS = 1) before any
benchmark module imports numpy: `python -m benchmarks.NAME` runs this first, whatever
order the module's own imports are sorted in (numpy imported before benchmarks._common
had started OpenBLAS with one thread per CPU; pinned to one core, its threads then took
turns on it: 78 % of the tracking benchmark's samples were OpenBLAS's thread hand-off).
USER_ENV holds the variables as they were, for benchmarks that run the user's commands
in child processes (user_env()).
"""
import os

THREAD_VARS = ("NUMBA_NUM_THREADS", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
USER_ENV = {v: os.environ.get(v) for v in THREAD_VARS}
for _var in THREAD_VARS:
    os.environ[_var] = "1"


def user_env(extra: dict | None = None) -> dict:
    """os.environ with the thread variables as the user had them (before this package
    set them), plus `extra`."""
    env = dict(os.environ)
    for k, v in USER_ENV.items():
        if v is None:
            env.pop(k, None)
        else:
            env[k] = v
    env.update(extra or {})
    return env
