"""Helpers of the hostile-input tests: run a loader in a child process under a memory cap
(resource.setrlimit), so that a blow-up fails the test instead of the machine, and a hang
is ended by a generous timeout instead of stalling the suite.

    outcome = run_capped("handstudio.engine.formats.clouds:load_points", path)
    outcome.kind   "ok" | "error" (a HandStudioError; .message) | "crash" (any other
                   exception or signal; .message has the traceback) | "hang"
    outcome.peak_mb   the child's peak resident memory (MB), for the benchmark
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from dataclasses import dataclass

CAP_BYTES = 1 << 30            # extra address space a loader may use above its start
HANG_S = 120.0                 # generous: a hang, not a slow machine

_CHILD = r"""
import importlib, json, resource, sys, traceback
target, args, cap = sys.argv[1], json.loads(sys.argv[2]), int(sys.argv[3])
mod, _, fn = target.partition(":")
func = getattr(importlib.import_module(mod), fn)
from handstudio.engine.core.errors import HandStudioError
def vm():
    for line in open("/proc/self/status"):
        if line.startswith("VmSize:"):
            return int(line.split()[1]) * 1024
limit = vm() + cap
resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
try:
    func(*args)
    out = {"kind": "ok", "message": ""}
except HandStudioError as e:
    out = {"kind": "error", "message": str(e)}
except BaseException as e:
    out = {"kind": "crash", "message": "".join(traceback.format_exception(e))[-3000:]}
out["peak_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
out["base_mb"] = base / 1024
print("@@" + json.dumps(out))
"""


@dataclass
class Outcome:
    kind: str
    message: str = ""
    peak_mb: float = 0.0
    base_mb: float = 0.0


def run_capped(target: str, *args, cap: int = CAP_BYTES, timeout: float = HANG_S) -> Outcome:
    """Call module:function(*args) (JSON-able args) in a fresh interpreter whose address
    space may grow by at most `cap` bytes after its imports."""
    env = dict(os.environ)
    try:
        proc = subprocess.run([sys.executable, "-c", _CHILD, target, json.dumps([str(a) for a in args]),
                               str(cap)], capture_output=True, text=True, timeout=timeout, env=env)
    except subprocess.TimeoutExpired:
        return Outcome("hang", f"no answer in {timeout:.0f} s")
    for line in proc.stdout.splitlines():
        if line.startswith("@@"):
            d = json.loads(line[2:])
            return Outcome(d["kind"], d["message"], d["peak_mb"], d["base_mb"])
    return Outcome("crash", f"exit {proc.returncode}: {proc.stderr[-3000:]}")
