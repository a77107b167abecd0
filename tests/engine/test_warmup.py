"""engine.fit.kernel_warmup / engine.core.compile_once: the kernels' first calls in one thread,
once per process."""
import threading

from handstudio.engine.core import compile_once as core_warmup
from handstudio.engine.fit import kernel_warmup as warmup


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


def test_the_signature_table_is_what_a_fit_compiles_and_the_cache_check_sees_it(tmp_path):
    """In a fresh process with an empty numba cache: kernels_cached() says False; a tiny
    fit's calls (warmup.exercise) compile exactly the kernels and argument types of
    FIT_SIGNATURES (the WARMUP_KERNELS lists of the modules of WARMUP_MODULES; of the
    cached kernels of those modules and of engine.fit.energy), and
    afterwards kernels_cached() says True."""
    import os
    import subprocess
    import sys

    code = """
import importlib
from numba.core.caching import FunctionCache
from numba.core.registry import CPUDispatcher
from handstudio.engine.fit import kernel_warmup as warmup
print("before", warmup.kernels_cached())
warmup.exercise()
table = {(k.py_func.__module__, k.py_func.__name__):
         sorted(warmup.signature_text(warmup.parse_signature(s)) for s in sigs)
         for k, _, sigs in warmup.FIT_SIGNATURES}
seen = {}
for m in sorted({m.__name__ for m in warmup.WARMUP_MODULES} | {"handstudio.engine.fit.energy"}):
    for k, obj in vars(importlib.import_module(m)).items():
        if (isinstance(obj, CPUDispatcher) and obj.__module__ == m and obj.signatures
                and isinstance(getattr(obj, "_cache", None), FunctionCache)):
            seen[(m, k)] = sorted(warmup.signature_text(s) for s in obj.signatures)
print("differ", sorted((f"{m}.{k}", seen.get((m, k))) for m, k in set(table) | set(seen)
                       if table.get((m, k)) != seen.get((m, k))))
print("after", warmup.kernels_cached())
"""
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path))
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         timeout=1500)
    assert out.returncode == 0, out.stderr
    lines = dict(line.split(" ", 1) for line in out.stdout.strip().splitlines())
    assert lines["before"] == "False"
    assert lines["differ"] == "[]", lines["differ"]       # (kernel, the types it compiled)
    assert lines["after"] == "True"


def test_two_processes_compile_every_kernel_once_into_the_cache(tmp_path):
    """compile_kernels_in_parallel in a fresh process with an empty cache: the child and
    this process share the kernels (each compiled by one of them: numba's compile events
    here, one a signature, name only this process's share, a part of the table), and
    afterwards every
    signature of the table is loaded here and in the cache."""
    import os
    import subprocess
    import sys

    code = """
import numba.core.event as ev
from handstudio.engine.fit import kernel_warmup as warmup

compiled = []

class Listener(ev.Listener):
    def on_start(self, event):
        d = event.data["dispatcher"]
        if d.py_func.__module__.startswith("handstudio."):
            compiled.append(d.py_func.__name__)

    def on_end(self, event):
        pass

if __name__ == "__main__":
    ev.register("numba:compile", Listener())
    warmup.compile_kernels_in_parallel()
    table = [k.py_func.__name__ for k, _, _ in warmup.FIT_SIGNATURES]
    n_sigs = {k.py_func.__name__: len(sigs) for k, _, sigs in warmup.FIT_SIGNATURES}
    twice = sorted(n for n in set(compiled) if compiled.count(n) > n_sigs.get(n, 0))
    print("here", len(set(compiled)), len(table), set(compiled) <= set(table))
    print("twice", twice)
    print("loaded", all(len(k.signatures) == len(sigs) for k, _, sigs in warmup.FIT_SIGNATURES))
    print("cached", warmup.kernels_cached())
"""
    script = tmp_path / "two.py"
    script.write_text(code)
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "cache"))
    out = subprocess.run([sys.executable, str(script)], env=env, capture_output=True,
                         text=True, timeout=1500)
    assert out.returncode == 0, out.stderr
    lines = dict(line.split(" ", 1) for line in out.stdout.strip().splitlines())
    here, total, subset = lines["here"].split()
    assert subset == "True"
    assert lines["twice"] == "[]"         # nothing compiled twice here (one event a signature)
    assert 0 < int(here) < int(total), lines["here"]   # the child compiled the others
    assert lines["loaded"] == "True" and lines["cached"] == "True"


def test_signature_text_round_trips():
    from handstudio.engine.fit.kernel_warmup import parse_signature, signature_text

    sig = parse_signature("ro i8:2C, f8:2C*2, b, f4, i4:1A")
    assert signature_text(sig) == "ro i8:2C, f8:2C, f8:2C, b, f4, i4:1A"
    assert not sig[0].mutable and sig[1].layout == "C" and sig[5].layout == "A"


def test_each_kernels_module_lists_its_own_kernels_and_every_call_is_in_the_table():
    """FIT_SIGNATURES is the modules' WARMUP_KERNELS lists, nothing named by a string: every
    kernel is a numba dispatcher of the module listing it, each once, after its callees."""
    from numba.core.registry import CPUDispatcher

    seen = []
    for mod in warmup.WARMUP_MODULES:
        for k, calls, sigs in mod.WARMUP_KERNELS:
            assert isinstance(k, CPUDispatcher) and k.py_func.__module__ == mod.__name__
            assert sigs and all(isinstance(s, str) for s in sigs)
            seen.append(k)
    order = [k for k, _, _ in warmup.FIT_SIGNATURES]
    assert len(order) == len(set(map(id, order))) == len(seen)
    assert {id(k) for k in order} == {id(k) for k in seen}
    for i, (k, calls, _) in enumerate(warmup.FIT_SIGNATURES):
        for c in calls:
            assert any(c is x for x in order[:i]), (warmup.kernel_name(k), warmup.kernel_name(c))
