"""engine.fit.warmup / engine.core.warmup: the kernels' first calls in one thread, once per process."""
import threading

from handstudio.engine.core import warmup as core_warmup
from handstudio.engine.fit import warmup


def test_compile_kernels_once_and_from_threads():
    errors = []

    def call():
        try:
            warmup.compile_kernels()
        except Exception as exc:  # noqa: BLE001 - reported below
            errors.append(exc)

    threads = [threading.Thread(target=call) for _ in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=300)
    assert not any(t.is_alive() for t in threads)
    assert not errors, errors
    assert core_warmup.state("fit") == "done"
    warmup.compile_kernels()                 # a no-op now
    assert core_warmup.state("fit") == "done"


def test_the_warm_up_compiles_the_listed_fit_kernels_and_the_cache_check_sees_them(tmp_path):
    """In a fresh process with an empty numba cache: kernels_cached() says False, the
    warm-up compiles exactly FIT_KERNELS (of their modules' cached kernels, the ones a fit
    uses), and afterwards kernels_cached() says True."""
    import os
    import subprocess
    import sys

    code = """
import importlib
from numba.core.caching import FunctionCache
from numba.core.registry import CPUDispatcher
from handstudio.engine.fit import warmup
print("before", warmup.kernels_cached())
warmup.compile_kernels()
listed = {(m, k) for m, ks in warmup.FIT_KERNELS.items() for k in ks}
compiled = set()
for m in warmup.FIT_KERNELS:
    for k, obj in vars(importlib.import_module(m)).items():
        if (isinstance(obj, CPUDispatcher) and obj.__module__ == m and obj.signatures
                and isinstance(getattr(obj, "_cache", None), FunctionCache)):
            compiled.add((m, k))
print("missing", sorted(compiled - listed))
print("unused", sorted(listed - compiled))
print("after", warmup.kernels_cached())
"""
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path))
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         timeout=1500)
    assert out.returncode == 0, out.stderr
    lines = dict(line.split(" ", 1) for line in out.stdout.strip().splitlines())
    assert lines["before"] == "False"
    assert lines["missing"] == "[]" and lines["unused"] == "[]", out.stdout
    assert lines["after"] == "True"
