"""Where a benchmark's time goes: py-spy samples of `python -m benchmarks.NAME ARGS`, summed.

    pip install py-spy
    python -m benchmarks.where_time_goes [--rate 100] [--top 25] [--native] [--subprocesses]
                                         [--only TEXT] [--raw FILE] NAME [ARGS ...]

py-spy (a sampling profiler; `py-spy record --format raw`) samples the benchmark's Python
stacks (--subprocesses: its child processes too, e.g. Dask workers; --native: the C/C++
frames as well; numba's compiled code has no symbols and is shown as such) and this
prints, over all samples: the functions with the largest share
of the samples in which they are on the stack (inclusive) and at its top (self), each as
`function (file)` with line numbers merged, the share by file, and by the innermost Python
line (with --native, the Python line under the C frames: the numba kernel or numpy call
the time is in; use --native for lines, the Python-only samples of Python 3.11 can name a
neighbouring line of the frame). Time inside a compiled
numba kernel is seen as the Python line that called it (without --native), which is the
view wanted here: which kernel or numpy call the time is in. --only keeps the stacks
passing through a frame whose `function (file)` text contains TEXT (e.g. the timed part). The
shares are of samples, i.e. of wall time of each sampled thread: idle threads waiting on
a lock or a queue are left out (py-spy's default, --idle off). A profiler, not a
benchmark: no baseline, and its output is the table, not a JSON line.
"""
from __future__ import annotations

import argparse
import collections
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

_FRAME = re.compile(r"^(?P<func>.*?) \((?P<file>[^()]*?)(?::(?P<line>\d+))?\)$")


def _source_line(file: str, line: int) -> str:
    """The text of file:line, the file looked up under the repository, its src/ and
    sys.path (py-spy names files relative to those)."""
    import linecache

    roots = [Path(__file__).resolve().parents[1] / "src", Path(__file__).resolve().parents[1]]
    for root in roots + [Path(p) for p in sys.path if p]:
        f = root / file
        if f.is_file():
            return linecache.getline(str(f), line).strip()
    return ""


def _split(frame: str) -> tuple[str, str]:
    m = _FRAME.match(frame.strip())
    if not m:
        return frame.strip(), ""
    f = m.group("file")
    for cut in ("site-packages/", "src/", "lib/python3."):
        if cut in f:
            f = f.split(cut, 1)[1]
            if cut == "lib/python3.":
                f = f.split("/", 1)[-1]
    return m.group("func"), f


def summarise(raw: str, top: int, only: str | None = None) -> str:
    incl, self_, files = collections.Counter(), collections.Counter(), collections.Counter()
    lines = collections.Counter()
    total = 0
    for line in raw.splitlines():
        stack, _, count = line.rpartition(" ")
        if not stack or not count.isdigit():
            continue
        n = int(count)
        frames = [_split(f) for f in stack.split(";") if f]
        if only and not any(only in f"{fn} ({fl})" for fn, fl in frames):
            continue
        total += n
        keys = {f"{fn} ({fl})" for fn, fl in frames}
        for k in keys:
            incl[k] += n
        fn, fl = frames[-1]
        if fl == "?" and fn.startswith("0x"):       # --native: JIT code without symbols
            fn = "(compiled code without symbols: numba's kernels)"
        self_[f"{fn} ({fl})"] += n
        files[fl] += n
        # the innermost Python frame and its line (with --native, under the C frames)
        for raw_frame in reversed(stack.split(";")):
            m = _FRAME.match(raw_frame.strip())
            if m and m.group("line") and m.group("file").endswith(".py"):
                lines[(m.group("func"), m.group("file"), int(m.group("line")))] += n
                break
    if not total:
        return "no samples"
    out = [f"{total} samples" + (f" (stacks through {only!r})" if only else "")]
    for title, c in (("inclusive (on the stack)", incl), ("self (at the top)", self_),
                     ("self, by file", files)):
        out.append(f"-- {title}:")
        for k, n in c.most_common(top):
            out.append(f"  {100.0 * n / total:5.1f} %  {k}")
    out.append("-- by the innermost Python line (time in the kernel or library it calls "
               "is counted there):")
    for (fn, fl, ln), n in lines.most_common(top):
        out.append(f"  {100.0 * n / total:5.1f} %  {_split(f'{fn} ({fl})')[1]}:{ln} {fn}: "
                   f"{_source_line(fl, ln)[:90]}")
    return "\n".join(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.where_time_goes")
    ap.add_argument("--rate", type=int, default=100, help="samples per second (100)")
    ap.add_argument("--top", type=int, default=25)
    ap.add_argument("--native", action="store_true", help="py-spy --native")
    ap.add_argument("--subprocesses", action="store_true", help="py-spy --subprocesses")
    ap.add_argument("--only", default=None,
                    help="only stacks through a frame whose 'function (file)' contains this")
    ap.add_argument("--raw", default=None, help="also keep py-spy's raw samples in this file")
    ap.add_argument("--summarise", default=None, metavar="RAW",
                    help="summarise an existing raw file instead of running anything")
    ap.add_argument("name", nargs="?", help="the benchmark module (benchmarks.NAME)")
    ap.add_argument("args", nargs=argparse.REMAINDER)
    a = ap.parse_args(argv)
    if a.summarise:
        print(summarise(Path(a.summarise).read_text(), a.top, a.only))
        return 0
    if not a.name:
        ap.error("give a benchmark NAME (or --summarise RAW)")
    spy = shutil.which("py-spy") or str(Path(sys.executable).with_name("py-spy"))
    if not Path(spy).exists() and not shutil.which(spy):
        print("py-spy is not installed: pip install py-spy", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory() as tmp:
        raw = Path(a.raw) if a.raw else Path(tmp) / "samples.txt"
        cmd = [spy, "record", "--format", "raw", "-r", str(a.rate), "-o", str(raw)]
        cmd += (["--native"] if a.native else []) + (["--subprocesses"] if a.subprocesses else [])
        cmd += ["--", sys.executable, "-m", f"benchmarks.{a.name}", *a.args]
        rc = subprocess.run(cmd).returncode
        if not raw.exists():
            print(f"py-spy wrote no samples (exit {rc})", file=sys.stderr)
            return 2
        print(f"== where the time goes: benchmarks.{a.name} {' '.join(a.args)} ==")
        print(summarise(raw.read_text(), a.top, a.only))
    return 0 if rc == 0 else rc


if __name__ == "__main__":
    raise SystemExit(main())
