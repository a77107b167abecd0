"""Shared helpers for the benchmarks: one-core pinning, timing, load report, JSON line.

The thread pools start single-threaded: the package (benchmarks/__init__.py) sets
NUMBA_NUM_THREADS, OMP_NUM_THREADS, OPENBLAS_NUM_THREADS and MKL_NUM_THREADS to 1 before
any benchmark module imports numpy, scipy or numba.
"""
from __future__ import annotations

import os

import benchmarks  # noqa: F401  (the thread variables; already imported by `-m benchmarks.X`)

import json  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402


def _cpu_busy(sample_s: float = 0.3) -> dict:
    """Fraction of time each allowed CPU was busy over a short sample (from /proc/stat)."""
    def read():
        out = {}
        with open("/proc/stat") as f:
            for line in f:
                if line.startswith("cpu") and line[3].isdigit():
                    parts = line.split()
                    vals = [int(x) for x in parts[1:]]
                    idle = vals[3] + (vals[4] if len(vals) > 4 else 0)
                    out[int(parts[0][3:])] = (sum(vals), idle)
        return out
    try:
        a = read()
        time.sleep(sample_s)
        b = read()
    except OSError:
        return {}
    busy = {}
    for c in a:
        if c in b:
            tot = b[c][0] - a[c][0]
            busy[c] = 1.0 - (b[c][1] - a[c][1]) / tot if tot > 0 else 0.0
    return busy


def pin_one_core() -> dict:
    """Pin this process to one CPU (the least busy allowed one, sampled) and report it.

    Returns {"threads_env": 1, "pinned_cpu": int or None, "cpu_busy_before": {...}}.
    """
    info = {"threads_env": 1, "pinned_cpu": None, "cpu_busy_before": {}}
    if not hasattr(os, "sched_setaffinity"):
        return info
    allowed = sorted(os.sched_getaffinity(0))
    busy = {c: v for c, v in _cpu_busy().items() if c in allowed}
    cpu = min(busy, key=busy.get) if busy else allowed[0]
    os.sched_setaffinity(0, {cpu})
    info["pinned_cpu"] = cpu
    info["cpu_busy_before"] = {str(c): round(v, 2) for c, v in sorted(busy.items())}
    return info


def load_report() -> dict:
    """Load averages (1, 5, 15 min) and the CPU count, for the output."""
    la = os.getloadavg() if hasattr(os, "getloadavg") else (float("nan"),) * 3
    return {"loadavg": [round(x, 2) for x in la], "cpus": os.cpu_count()}


def timings(fn, repeat: int = 5, number: int = 1) -> tuple[float, float]:
    """(best, median) seconds per call of fn() over `repeat` rounds of `number` calls."""
    per = []
    for _ in range(repeat):
        t = time.perf_counter()
        for _ in range(number):
            fn()
        per.append((time.perf_counter() - t) / number)
    return min(per), statistics.median(per)


def header(name: str, pin: dict) -> None:
    """Print the run conditions (pinning, thread env, load)."""
    ld = load_report()
    print(f"== benchmark {name} ==")
    print(f"threads: NUMBA/OMP/OPENBLAS/MKL_NUM_THREADS=1; pinned to CPU {pin['pinned_cpu']} "
          f"(busy fraction per CPU just before: {pin['cpu_busy_before']})")
    print(f"load average (1/5/15 min): {ld['loadavg']} on {ld['cpus']} CPUs "
          "(other processes share this machine; best-of-N is the least disturbed figure)")


def emit(out: dict) -> None:
    """Print the final JSON line (always the last line of a benchmark's output)."""
    print(json.dumps(out), flush=True)
