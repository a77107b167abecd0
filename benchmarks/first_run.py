"""The first fit after a fresh install: numba's kernels compiled from nothing, then the same
fit again with them cached (issue 26: 24-26 s cold from the command line, 4.2 s warm; goal
<= 10 s cold on a quiet machine, the window within 10 s of the command line).

    python -m benchmarks.first_run [--no-window] [--no-kernels] [--repeat 1]

A fresh install is simulated by an empty numba cache: NUMBA_CACHE_DIR set to a new
temporary folder (numba then reads and writes every kernel there and nowhere else), the
same for every process of a run; the installed package and its imports are the same as
the user's (Python's own bytecode cache is warm either way).

  cli       `handstudio fit examples/sr305-right-open-hand --out FIT --report REPORT` in a
            fresh process: cold (the empty cache; the command compiles the kernels in two
            processes first and says how long that took) and warm (the same cache, filled
            by the cold run). Wall time of the command; from its report the fit's seconds
            and the initialisation's.
  window    (needs a display: under xvfb-run, or started here with xvfb-run when there is
            none; skipped with the reason printed otherwise) the window's first fit, as a
            user gets it: a process of its own creates the MainWindow as `handstudio` does
            (app.main_window.run_app: shown, the background kernel warm-up started), opens
            the example folder (FilesController.open_folder) and starts the fit at once
            (FitController.start), with the window's defaults (automatic initialisation,
            its default schedule, a fit process). Seconds from Fit to the result in the
            session, and from the window's creation; cold (an empty cache of its own) and
            warm. Settings go to a temporary XDG_CONFIG_HOME.
  kernels   each kernel's compile time: a fresh process with an empty cache runs the fit's
            warm-up (engine.fit.kernel_warmup.compile_kernels: a tiny automatic initialisation and
            fit, one process) with a listener on numba's "numba:compile" events; per
            dispatcher the time inside its compilation (inclusive, and exclusive of the
            kernels it compiles inside it, e.g. inlined helpers compiled for a caller) and
            the number of signatures; then the warm-up again in a second process from
            the cache filled by the first (numba raises no compile event for a kernel
            loaded from its cache, so only the warm-up's total is timed there).

Ratios: cold / warm for each; the window's cold first fit against the command line's
cold one (goal: within 10 s). Prints one JSON line at the end. The machine's load is
printed before and after: cold times are compile-bound and suffer most from other work.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
EXAMPLE = REPO / "examples" / "sr305-right-open-hand"
GOAL_COLD_S = 10.0
GOAL_WINDOW_OVER_CLI_S = 10.0


def _env(cache: Path, extra: dict | None = None) -> dict:
    """The user's environment (the thread variables as they were before the benchmarks
    package set them) with NUMBA_CACHE_DIR = cache."""
    from benchmarks import user_env

    return user_env(dict(extra or {}, NUMBA_CACHE_DIR=str(cache)))


def _restore_user_threads() -> None:
    """In a child run as `python -m benchmarks.first_run`: the thread variables back as
    the user had them (the package set them to 1), before numpy or numba is imported."""
    from benchmarks import user_env

    env = user_env()              # read before the clear: it starts from os.environ
    os.environ.clear()
    os.environ.update(env)


def _handstudio() -> list:
    exe = Path(sys.executable).with_name("handstudio")
    if exe.exists():
        return [str(exe)]
    return [sys.executable, "-c",
            "import sys; from handstudio.app.cli import main; sys.exit(main())"]


# ---------------------------------------------------------------------------------------
# the command line
# ---------------------------------------------------------------------------------------
def run_cli(cache: Path, work: Path, tag: str) -> dict:
    out, rep = work / f"fit-{tag}.npz", work / f"report-{tag}.json"
    t = time.perf_counter()
    cp = subprocess.run(_handstudio() + ["fit", str(EXAMPLE), "--out", str(out), "--report",
                                         str(rep)],
                        capture_output=True, text=True, env=_env(cache))
    wall = time.perf_counter() - t
    if cp.returncode != 0:
        raise RuntimeError(f"handstudio fit failed ({cp.returncode}): {cp.stderr[-2000:]}")
    r = json.loads(rep.read_text())
    compiled = None
    for line in cp.stderr.splitlines() + cp.stdout.splitlines():
        if "kernels compiled in" in line:
            try:
                compiled = float(line.split("kernels compiled in")[1].split()[0])
            except (IndexError, ValueError):
                pass
    return {"wall_s": round(wall, 2), "compile_s_said": compiled,
            "fit_seconds": round(float(r.get("seconds", float("nan"))), 2),
            "init_seconds": round(float(r.get("init_seconds", float("nan"))), 2),
            "mae_mm": r.get("mae_mm"), "rmse_mm": r.get("rmse_mm")}


# ---------------------------------------------------------------------------------------
# per-kernel compile times (child)
# ---------------------------------------------------------------------------------------
def child_kernels() -> dict:
    _restore_user_threads()
    import numba.core.event as ev

    spans = []                   # (name, start, end, depth)
    stack = []

    class Listener(ev.Listener):
        def on_start(self, event):
            d = event.data["dispatcher"]
            name = f"{d.py_func.__module__}.{d.py_func.__qualname__}"
            stack.append((name, time.perf_counter()))

        def on_end(self, event):
            name, t0 = stack.pop()
            spans.append((name, t0, time.perf_counter(), len(stack)))

    ev.register("numba:compile", Listener())
    from handstudio.engine.fit.kernel_warmup import compile_kernels

    t = time.perf_counter()
    compile_kernels()
    total = time.perf_counter() - t
    per = {}
    for name, a, b, depth in spans:
        inner = sum(e - s for _, s, e, dd in spans if dd == depth + 1 and a <= s and e <= b)
        row = per.setdefault(name, {"inclusive_s": 0.0, "exclusive_s": 0.0, "compilations": 0})
        row["compilations"] += 1
        row["inclusive_s"] += b - a
        row["exclusive_s"] += (b - a) - inner
    top = sum(b - a for _, a, b, d in spans if d == 0)
    for row in per.values():
        row["inclusive_s"] = round(row["inclusive_s"], 3)
        row["exclusive_s"] = round(row["exclusive_s"], 3)
    return {"warmup_s": round(total, 2), "in_compilation_s": round(top, 2),
            "kernels": dict(sorted(per.items(), key=lambda kv: -kv[1]["exclusive_s"]))}


def run_kernels(cache: Path) -> dict:
    cp = subprocess.run([sys.executable, "-m", "benchmarks.first_run", "--child-kernels"],
                        capture_output=True, text=True, env=_env(cache), cwd=REPO)
    if cp.returncode != 0:
        raise RuntimeError(f"kernel child failed: {cp.stderr[-2000:]}")
    return json.loads(cp.stdout.strip().splitlines()[-1])


# ---------------------------------------------------------------------------------------
# the window (child, under a display)
# ---------------------------------------------------------------------------------------
def child_window(timeout_s: float) -> dict:
    _restore_user_threads()
    t_created = time.perf_counter()
    from PySide6 import QtCore, QtWidgets

    from handstudio.app import main_thread_gc
    from handstudio.app.main_window import MainWindow

    app = QtWidgets.QApplication.instance() or QtWidgets.QApplication(["handstudio"])
    app.setOrganizationName("HandStudio")
    app.setApplicationName("HandStudio")
    main_thread_gc.install()
    window = MainWindow()                        # as app.main_window.run_app
    window.save_settings_on_close = False
    window.show()
    QtCore.QTimer.singleShot(0, window.warmup.start_if_needed)
    t_window = time.perf_counter()

    def wait_until(condition, limit):
        loop = QtCore.QEventLoop()
        end = time.perf_counter() + limit
        timer = QtCore.QTimer(interval=10)
        timer.timeout.connect(lambda: (condition() or time.perf_counter() > end) and loop.quit())
        timer.start()
        if not condition():
            loop.exec()
        timer.stop()
        return bool(condition())

    wait_until(lambda: False, 0.2)               # the window drawn, the warm-up started
    if not window.files.open_folder(EXAMPLE):
        raise RuntimeError(f"the window could not open {EXAMPLE}")
    subjects = window.session.subjects
    before = [s.result for s in subjects]
    t_fit = time.perf_counter()
    if not window.fit.start():
        raise RuntimeError("Fit did not start")
    done = wait_until(lambda: any(s.result is not None and s.result is not b
                                  for s, b in zip(subjects, before)), timeout_s)
    t_end = time.perf_counter()
    if not done:
        raise RuntimeError(f"the window's fit did not end within {timeout_s:.0f} s")
    res = next(s.result for s, b in zip(subjects, before) if s.result is not None
               and s.result is not b)
    r = res.report
    wait_until(lambda: False, 0.3)
    window.files.mark_saved()                    # no "save the project?" question on close
    window.close()
    return {"fit_to_result_s": round(t_end - t_fit, 2),
            "window_to_result_s": round(t_end - t_window, 2),
            "process_start_to_result_s": round(t_end - t_created, 2),
            "fit_seconds": round(float(r.get("seconds", float("nan"))), 2),
            "init_seconds": round(float(r.get("init_seconds", float("nan"))), 2),
            "mae_mm": r.get("mae_mm"), "stopped": r.get("stopped")}


def display_command() -> tuple[list | None, str]:
    """(prefix to run the window child under a display, why not when None)."""
    if os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"):
        return [], ""
    xvfb = shutil.which("xvfb-run")
    if xvfb:
        return [xvfb, "-a", "-s", "-screen 0 1920x1080x24"], ""
    return None, "no display and no xvfb-run (install xvfb, or run under a display)"


def run_window(cache: Path, config: Path, prefix: list, timeout_s: float) -> dict:
    cp = subprocess.run(prefix + [sys.executable, "-m", "benchmarks.first_run",
                                  "--child-window", "--timeout", str(timeout_s)],
                        capture_output=True, text=True, cwd=REPO,
                        env=_env(cache, {"QT_QPA_PLATFORM": os.environ.get("QT_QPA_PLATFORM",
                                                                            "xcb"),
                                         "XDG_CONFIG_HOME": str(config)}))
    if cp.returncode != 0:
        raise RuntimeError(f"window child failed ({cp.returncode}): {cp.stderr[-2000:]}")
    return json.loads(cp.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.first_run")
    ap.add_argument("--repeat", type=int, default=1,
                    help="cold/warm pairs of each (each cold run with a new empty cache)")
    ap.add_argument("--no-window", action="store_true")
    ap.add_argument("--no-kernels", action="store_true")
    ap.add_argument("--no-cli", action="store_true")
    ap.add_argument("--timeout", type=float, default=600.0, help="the window's fit, seconds")
    ap.add_argument("--child-kernels", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--child-window", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child_kernels:
        print(json.dumps(child_kernels()), flush=True)
        return 0
    if args.child_window:
        print(json.dumps(child_window(args.timeout)), flush=True)
        return 0
    load0 = [round(x, 2) for x in os.getloadavg()]
    print("== benchmark first_run ==")
    print(f"load average (1/5/15 min): {load0} on {os.cpu_count()} CPUs (not pinned: the "
          "cold command line compiles in two processes)")
    out = {"benchmark": "first_run", "loadavg_before": load0, "repeat": args.repeat}
    with tempfile.TemporaryDirectory(prefix="handstudio-first-run-") as tmp:
        tmp = Path(tmp)
        if not args.no_cli:
            cold, warm = [], []
            for i in range(args.repeat):
                cache = tmp / f"cli-cache-{i}"
                cache.mkdir()
                cold.append(run_cli(cache, tmp, f"cold{i}"))
                print(f"cli cold (empty kernel cache): {cold[-1]}", flush=True)
                warm.append(run_cli(cache, tmp, f"warm{i}"))
                print(f"cli warm: {warm[-1]}", flush=True)
            c, w = min(r["wall_s"] for r in cold), min(r["wall_s"] for r in warm)
            out["cli"] = {"cold": cold, "warm": warm, "cold_s": c, "warm_s": w,
                          "ratio_cold_over_warm": round(c / w, 2),
                          "goal_cold_10s_met": bool(c <= GOAL_COLD_S)}
            print(f"cli: cold {c} s, warm {w} s (x{out['cli']['ratio_cold_over_warm']}); goal "
                  f"cold <= {GOAL_COLD_S} s: {'met' if c <= GOAL_COLD_S else 'NOT met'}",
                  flush=True)
        if args.no_window:
            out["window"] = {"skipped": "--no-window"}
        else:
            prefix, why = display_command()
            if prefix is None:
                out["window"] = {"skipped": why}
                print(f"window: skipped: {why}", flush=True)
            else:
                try:
                    cold, warm = [], []
                    for i in range(args.repeat):
                        cache, config = tmp / f"win-cache-{i}", tmp / f"win-config-{i}"
                        cache.mkdir()
                        config.mkdir()
                        cold.append(run_window(cache, config, prefix, args.timeout))
                        print(f"window cold (empty kernel cache): {cold[-1]}", flush=True)
                        warm.append(run_window(cache, config, prefix, args.timeout))
                        print(f"window warm: {warm[-1]}", flush=True)
                    c = min(r["fit_to_result_s"] for r in cold)
                    w = min(r["fit_to_result_s"] for r in warm)
                    win = {"cold": cold, "warm": warm, "cold_fit_to_result_s": c,
                           "warm_fit_to_result_s": w, "ratio_cold_over_warm": round(c / w, 2)}
                    if "cli" in out:
                        win["cold_minus_cli_cold_s"] = round(c - out["cli"]["cold_s"], 2)
                        win["goal_within_10s_of_cli_met"] = bool(
                            win["cold_minus_cli_cold_s"] <= GOAL_WINDOW_OVER_CLI_S)
                    out["window"] = win
                    print(f"window: first fit cold {c} s from Fit, warm {w} s "
                          f"(x{win['ratio_cold_over_warm']})"
                          + (f"; cold - the command line's cold: {win['cold_minus_cli_cold_s']} s "
                             f"(goal <= {GOAL_WINDOW_OVER_CLI_S} s)" if "cli" in out else ""),
                          flush=True)
                except RuntimeError as exc:
                    out["window"] = {"skipped": f"the window run failed: {exc}"}
                    print(f"window: skipped: the run failed: {exc}", flush=True)
        if not args.no_kernels:
            cache = tmp / "kernel-cache"
            cache.mkdir()
            cold = run_kernels(cache)
            warm = run_kernels(cache)
            rows = {name: {"compile_s": row["exclusive_s"], "inclusive_s": row["inclusive_s"],
                           "signatures": row["compilations"]}
                    for name, row in cold["kernels"].items()}
            out["kernels"] = {"warmup_cold_s": cold["warmup_s"], "warmup_warm_s": warm["warmup_s"],
                              "in_compilation_cold_s": cold["in_compilation_s"],
                              "in_loading_warm_s": warm["in_compilation_s"],
                              "ratio_cold_over_warm": round(cold["warmup_s"]
                                                            / max(warm["warmup_s"], 1e-9), 2),
                              "per_kernel": rows}
            print(f"kernels (engine.fit.kernel_warmup.compile_kernels, one process): cold "
                  f"{cold['warmup_s']} s ({cold['in_compilation_s']} s inside numba's "
                  f"compilation), warm (from the cache) {warm['warmup_s']} s; per kernel, "
                  f"cold: compile seconds exclusive of the kernels compiled inside it "
                  f"(inclusive), signatures compiled:")
            for name, row in rows.items():
                print(f"  {name:60s} {row['compile_s']:7.3f} s ({row['inclusive_s']:7.3f} s)  "
                      f"x{row['signatures']}")
    load1 = [round(x, 2) for x in os.getloadavg()]
    out["loadavg_after"] = load1
    print(f"load average after: {load1}")
    print(json.dumps(out), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
