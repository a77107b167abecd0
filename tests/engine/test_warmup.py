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
