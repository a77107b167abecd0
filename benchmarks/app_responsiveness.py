"""App responsiveness during a fit: event-loop stalls and Cancel latency (issue 6), and the
window's first fit of the example beside the command line's, cold and warm (issue 23).

    xvfb-run -a -s "-screen 0 1920x1080x24" python -m benchmarks.app_responsiveness \
        [--fits 3] [--cancels 3] [--points 400] [--iterations 8] [--stacks]
        [--fit-all N --fit-all-mode process|thread --workers 2]
        [--first-fit [--first-fit-schedule standard] [--first-fit-delay 0]]

--first-fit (with --fits 0 --cancels 0 for it alone) runs, one after another, each in a
process of its own, with numba's kernel cache in a fresh folder (NUMBA_CACHE_DIR; "cold":
a fresh install) and then again with that folder filled ("warm"):

  cli       `handstudio fit examples/sr305-right-open-hand --schedule S`: seconds from the
            command's start to its exit;
  window    the window as `handstudio` opens it (the background compile started at once on
            a cold cache), the example opened and Fit clicked --first-fit-delay seconds
            after the window shows (0: at once, as a user in a hurry; the background
            compile then has the least head start), seconds from the process's start
            until the fit's result is drawn, and from the click; the longest event-loop
            stall during the fit; the progress bar's values (non-decreasing, 100 % at the
            end) and its phases.

It prints cold/warm seconds for both, the window's minus the command line's (the goal:
within 10 s cold) and their ratio, in the JSON line's "first_fit".

Runs the real MainWindow under the current QT platform (xcb under Xvfb: software OpenGL)
with a synthetic dataset (app.demo.demo_dataset, 3 subjects x 2 frames). A 10 ms QTimer
"heartbeat" on the GUI thread records its ticks; a gap between two ticks is how long the
event loop could not run.

  baseline  the idle window for 2 s (same process): largest and 95th percentile gap;
  fits      --fits fits as the Fit button runs them (automatic initialisation, a child
            process, the live hand redrawn at level 1 ~10 times a second, the energy
            curve), from start_fit to the result shown: largest gap ("max_stall_ms") and
            the 95th percentile gap over all fits; the first fit separately (first-time
            imports and first renders of new actors land in it);
  cancels   --cancels fits of 300 LM iterations from a pose near the points; Cancel is
            clicked after the first reported iteration: seconds from the click until the
            window shows the (cancelled, best-so-far) result; median and worst.
  fit all   --fit-all runs of Fit all subjects (app.controllers.fit_all, the "quick"
            schedule) on a local Dask cluster of --workers processes, fit_dataset driven
            from a child process (--fit-all-mode process, the window's way) or from the
            worker's thread in this process (thread: the cluster's scheduler, the kernels'
            warm-up, the ground-truth scoring and the result writes then run here):
            largest and 95th percentile gap and seconds per run ("fit_all"). Run each mode
            in a process of its own (--fits 0 --cancels 0), so neither inherits the
            other's imports.

--stacks adds a watchdog thread that, whenever the heartbeat is late by more than 50 ms,
samples the GUI thread's Python stack (sys._current_frames) every 10 ms and prints, per
stall, the innermost frames seen: a diagnostic for finding what blocks the loop. (A stall
inside C code that holds the GIL shows only once the GIL is released; py-spy dump --native
on the process is the tool for those.)

Output (one JSON line at the end): max_stall_ms (largest heartbeat gap over the fits),
first_fit_max_stall_ms / warm_fits_max_stall_ms, p95_gap_ms, cancel_latency_ms_median /
_max, cancel_engine_ms (click -> the worker has the result), cancel_child_terminated (how
many cancels used the streamed state after the grace), worst_gap_per_fit (each fit's worst
gap split by the GUI thread's /proc schedstat into on_cpu_ms, runqueue_wait_ms - the
machine was busy - and blocked_ms - waiting on a lock, the X server or the GL rasteriser's
threads), gc_full_collections_during_fits / gc_full_max_ms, the idle baseline and the
ratio max_stall_vs_idle. Timings depend on the machine's load (the load average is in the
output); the idle baseline is measured in the same run.
"""
from __future__ import annotations

import argparse
import dataclasses
import gc
import json
import os
import sys
import tempfile
import threading
import time
import traceback
from pathlib import Path

os.environ.setdefault("QT_QPA_PLATFORM", "xcb")
os.environ.setdefault("QT_API", "pyside6")

import numpy as np  # noqa: E402
from PySide6 import QtCore, QtWidgets  # noqa: E402

HEARTBEAT_MS = 10
STALL_S = 0.05


class Heartbeat:
    """A HEARTBEAT_MS precise QTimer on the GUI thread; `ticks` are its perf_counter times."""

    def __init__(self, sched: bool = False):
        self.ticks: list = []
        self.sched: list = []           # (cpu ns, runqueue wait ns) of the GUI thread per tick
        self._sched_file = "/proc/thread-self/schedstat" if sched and \
            os.path.exists("/proc/thread-self/schedstat") else None
        self.last = time.perf_counter()
        self.timer = QtCore.QTimer(interval=HEARTBEAT_MS)
        self.timer.setTimerType(QtCore.Qt.PreciseTimer)
        self.timer.timeout.connect(self._tick)
        self.timer.start()

    def _tick(self) -> None:
        self.last = time.perf_counter()
        self.ticks.append(self.last)
        if self._sched_file is not None:
            with open(self._sched_file) as f:
                cpu, wait = f.read().split()[:2]
            self.sched.append((int(cpu), int(wait)))

    def worst_gap(self, t0: float, t1: float) -> dict:
        """The largest gap between ticks in [t0, t1] and how the GUI thread spent it (from
        /proc/thread-self/schedstat): on a CPU, waiting in the run queue for one (the
        machine was busy), or neither (blocked: on a lock, the X server, GL threads)."""
        idx = [i for i, t in enumerate(self.ticks) if t0 <= t <= t1]
        best = {"gap_ms": 0.0}
        for i in idx[1:]:
            g = 1000 * (self.ticks[i] - self.ticks[i - 1])
            if g > best["gap_ms"]:
                best = {"gap_ms": round(g, 1)}
                if i < len(self.sched):
                    cpu = (self.sched[i][0] - self.sched[i - 1][0]) / 1e6
                    wait = (self.sched[i][1] - self.sched[i - 1][1]) / 1e6
                    best.update({"on_cpu_ms": round(cpu, 1), "runqueue_wait_ms": round(wait, 1),
                                 "blocked_ms": round(g - cpu - wait, 1)})
        return best

    def gaps_between(self, t0: float, t1: float) -> np.ndarray:
        """Gaps (ms) between consecutive ticks in [t0, t1] (with t0/t1 as the ends)."""
        t = np.array([x for x in self.ticks if t0 <= x <= t1])
        t = np.concatenate([[t0], t, [t1]])
        return 1000.0 * np.diff(t)


class Watchdog(threading.Thread):
    """Samples the GUI thread's stack while the heartbeat is late (> STALL_S)."""

    def __init__(self, beat: Heartbeat, native: bool = False):
        super().__init__(daemon=True, name="stall-watchdog")
        self.beat = beat
        self.native = native            # also `py-spy dump --native` the process once per stall
        self.main = threading.main_thread().ident
        self.stalls: list = []          # (start, [stack summaries])
        self.running = True

    def run(self) -> None:
        current = None
        while self.running:
            time.sleep(0.005)
            late = time.perf_counter() - self.beat.last
            if late > STALL_S:
                frame = sys._current_frames().get(self.main)
                stack = traceback.extract_stack(frame) if frame is not None else []
                text = " <- ".join(f"{Path(f.filename).name}:{f.lineno} {f.name}"
                                   for f in reversed(stack[-8:]))
                if current is None or current[0] != self.beat.last:
                    current = (self.beat.last, [])
                    self.stalls.append(current)
                current[1].append((round(1000 * late), text))
                if self.native and late > 0.08 and not any(x[0] < 0 for x in current[1]):
                    current[1].append((-1, self._native_dump()))
                time.sleep(0.005)

    def _native_dump(self) -> str:
        import subprocess

        exe = Path(sys.executable).with_name("py-spy")
        try:
            out = subprocess.run([str(exe), "dump", "--native", "--pid", str(os.getpid())],
                                 capture_output=True, text=True, timeout=20).stdout
        except (OSError, subprocess.SubprocessError) as exc:
            return f"py-spy failed: {exc}"
        lines = []
        for block in out.split("\nThread ")[1:]:
            if "MainThread" in block.splitlines()[0] or "(idle)" not in block.splitlines()[0]:
                lines.append("Thread " + "\n".join(block.splitlines()[:14]))
        return "\n".join(lines)

    def report(self, min_ms: float = 60.0) -> None:
        ticks = self.beat.ticks
        for last, samples in self.stalls:
            i = ticks.index(last) if last in ticks else None
            after = [t for t in ticks if t > last]
            dur = 1000 * ((after[0] if after else time.perf_counter()) - last)
            if dur < min_ms:
                continue
            how = ""
            if i is not None and i + 1 < len(self.beat.sched):
                (c0, w0), (c1, w1) = self.beat.sched[i], self.beat.sched[i + 1]
                cpu, wait = (c1 - c0) / 1e6, (w1 - w0) / 1e6
                how = (f" (GUI thread: {cpu:.0f} ms on a CPU, {wait:.0f} ms waiting for one, "
                       f"{dur - cpu - wait:.0f} ms blocked)")
            print(f"-- stall {dur:.0f} ms at t={last:.3f}{how}:")
            seen = []
            for late, text in samples:
                if late < 0:
                    print("   py-spy --native:\n" + text)
                elif text not in seen:
                    seen.append(text)
                    print(f"   +{late} ms  {text}")


class GcLog:
    """Durations of the garbage collector's runs (gc.callbacks), by generation."""

    def __init__(self):
        self.runs: list = []            # (perf_counter at the end, generation, ms)
        self._t = None
        gc.callbacks.append(self._cb)

    def _cb(self, phase, info):
        if phase == "start":
            self._t = time.perf_counter()
        elif self._t is not None:
            now = time.perf_counter()
            self.runs.append((now, info["generation"], 1000 * (now - self._t)))

    def full_between(self, t0: float, t1: float) -> list:
        return [ms for t, g, ms in self.runs if g == 2 and t0 <= t <= t1]


def wait_until(condition, timeout_s: float) -> bool:
    """Run the Qt event loop (as app.exec does) until condition() or the timeout."""
    loop = QtCore.QEventLoop()
    end = time.perf_counter() + timeout_s
    timer = QtCore.QTimer(interval=5)

    def check():
        if condition() or time.perf_counter() > end:
            loop.quit()

    timer.timeout.connect(check)
    timer.start()
    if not condition():
        loop.exec()
    timer.stop()
    return bool(condition())


def settle(seconds: float) -> None:
    wait_until(lambda: False, seconds)


def quick_options(model, iterations: int):
    from handstudio.engine.fit.schedules import Stage
    from handstudio.engine.fit.subject import default_options

    return default_options(model, schedule=(Stage(repeats=1, iterations=iterations),))


def start_near_points(window) -> None:
    theta = window.panel.theta()
    theta[3:6] += window.frame.points.mean(0) - window.scene.surface_vertices.mean(0)
    window.edits.edit(theta, window.panel.beta(), "benchmark")
    window.fit_panel.use_pose_check.setChecked(True)


EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "sr305-right-open-hand"


def _first_fit_window(schedule: str, delay_s: float) -> None:
    """The window child of --first-fit: open the window as run_app does, the example, Fit;
    print one JSON line when the result is drawn."""
    t_start = float(os.environ.get("HANDSTUDIO_BENCH_T0", time.time()))
    from handstudio.app import main_thread_gc
    from handstudio.app.main_window import MainWindow

    app = QtWidgets.QApplication.instance() or QtWidgets.QApplication(sys.argv[:1])
    main_thread_gc.install()
    window = MainWindow()
    window.resize(1400, 900)
    window.show()
    QtCore.QTimer.singleShot(0, window.warmup.start_if_needed)     # as run_app
    beat = Heartbeat()
    settle(0.2)
    combo = window.fit_panel.schedule_combo
    combo.setCurrentIndex(combo.findData(schedule))
    settle(delay_s)
    assert window.files.open_folder(EXAMPLE)
    bars, phases = [], []
    window.state.status.changed.connect(lambda: (
        bars.append(window.state.status.job.fraction) if window.state.status.job else None,
        phases.append(window.state.status.job.phase) if window.state.status.job and
        (not phases or phases[-1] != window.state.status.job.phase) else None))
    t_click = time.perf_counter()
    wall_click = time.time()
    kernels_at_click = window.state.kernels
    assert window.fit.start()
    assert wait_until(lambda: window.fit.worker is None, 1800.0), "fit did not end"
    t_end = time.perf_counter()
    res = window.session.subjects[window.fit.subject_index].result
    gaps = beat.gaps_between(t_click, t_end)
    fractions = [f for f in window.state.status.fractions if f is not None]
    out = {"seconds": round(time.time() - t_start, 2),
           "seconds_after_click": round(t_end - t_click, 2),
           "click_after_start_s": round(wall_click - t_start, 2),
           "kernels_at_click": kernels_at_click,
           "compiled_in_background_s": window.warmup.seconds,
           "rmse_mm": None if res is None else round(res.report["rmse_mm"], 3),
           "max_stall_ms": round(float(gaps.max()), 1),
           "bar_non_decreasing": bool(np.all(np.diff(fractions) >= 0)),
           "bar_end": fractions[-1] if fractions else None, "phases": phases}
    print("FIRST_FIT " + json.dumps(out), flush=True)
    beat.timer.stop()
    window.undo_stack.setClean()
    window.state.set_modified(False)
    window.close()


def _first_fit(schedule: str, delay_s: float) -> dict:
    """--first-fit: the command line and the window, cold then warm (see the docstring)."""
    import shutil
    import subprocess

    root = Path(tempfile.mkdtemp(prefix="handstudio-first-fit-"))
    exe = Path(sys.executable)
    out = {"schedule": schedule, "click_delay_s": delay_s}
    try:
        for which in ("cli", "window"):
            cache = root / f"numba-{which}"
            for temp in ("cold", "warm"):
                env = dict(os.environ, NUMBA_CACHE_DIR=str(cache),
                           HANDSTUDIO_SETTINGS=str(root / "settings.ini"),
                           HANDSTUDIO_BENCH_T0=repr(time.time()))
                for var in ("NUMBA_NUM_THREADS", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS",
                            "MKL_NUM_THREADS"):
                    env.pop(var, None)
                t0 = time.perf_counter()
                if which == "cli":
                    cmd = [str(exe), "-m", "handstudio.app.cli", "fit", str(EXAMPLE), "--out",
                           str(root / "cli.npz"), "--schedule", schedule, "--quiet"]
                    r = subprocess.run(cmd, env=env, capture_output=True, text=True)
                    assert r.returncode == 0, r.stderr[-2000:]
                    rec = {"seconds": round(time.perf_counter() - t0, 2)}
                else:
                    cmd = [str(exe), "-m", "benchmarks.app_responsiveness", "--first-fit-child",
                           "--first-fit-schedule", schedule, "--first-fit-delay", str(delay_s)]
                    r = subprocess.run(cmd, env=env, capture_output=True, text=True,
                                       cwd=str(Path(__file__).resolve().parents[1]))
                    line = next((x for x in r.stdout.splitlines() if x.startswith("FIRST_FIT ")),
                                None)
                    assert line is not None, r.stdout[-2000:] + r.stderr[-3000:]
                    rec = json.loads(line[len("FIRST_FIT "):])
                out[f"{which}_{temp}"] = rec
                print(f"first fit, {which}, {temp} cache: {rec['seconds']:.1f} s "
                      f"(load {[round(x, 2) for x in os.getloadavg()]})", flush=True)
    finally:
        shutil.rmtree(root, ignore_errors=True)
    for temp in ("cold", "warm"):
        c, w = out[f"cli_{temp}"]["seconds"], out[f"window_{temp}"]["seconds"]
        out[f"window_minus_cli_{temp}_s"] = round(w - c, 2)
        out[f"window_vs_cli_{temp}"] = round(w / c, 2)
    out["goal_cold_within_s"] = 10.0
    return out


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fits", type=int, default=3)
    ap.add_argument("--cancels", type=int, default=3)
    ap.add_argument("--points", type=int, default=400)
    ap.add_argument("--iterations", type=int, default=8)
    ap.add_argument("--stacks", action="store_true", help="sample the GUI stack on stalls")
    ap.add_argument("--fit-all", type=int, default=0, metavar="N",
                    help="N runs of Fit all subjects (see the docstring)")
    ap.add_argument("--fit-all-mode", choices=("process", "thread"), default="process")
    ap.add_argument("--workers", type=int, default=2, help="--fit-all: local Dask workers")
    ap.add_argument("--native", action="store_true",
                    help="with --stacks: also py-spy dump --native the process once per stall")
    ap.add_argument("--first-fit", action="store_true",
                    help="the first fit of the example, the window beside the command line, "
                         "cold and warm (see the docstring)")
    ap.add_argument("--first-fit-schedule", default="standard",
                    help="--first-fit: the schedule of both (default: the window's)")
    ap.add_argument("--first-fit-delay", type=float, default=0.0,
                    help="--first-fit: seconds between the window showing and Fit")
    ap.add_argument("--first-fit-child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.first_fit_child:
        _first_fit_window(args.first_fit_schedule, args.first_fit_delay)
        return {}

    from handstudio.app.demo import demo_dataset
    from handstudio.app.main_window import MainWindow

    app = QtWidgets.QApplication.instance() or QtWidgets.QApplication(sys.argv[:1])
    print("== benchmark app_responsiveness ==")
    first_fit = _first_fit(args.first_fit_schedule, args.first_fit_delay) \
        if args.first_fit else None
    print(f"load average (1/5/15 min): {[round(x, 2) for x in os.getloadavg()]} on "
          f"{os.cpu_count()} CPUs; QT_QPA_PLATFORM={os.environ.get('QT_QPA_PLATFORM')}")
    tmp = tempfile.TemporaryDirectory(prefix="handstudio-bench-")
    folder = Path(tmp.name) / "dataset"
    demo_dataset(folder, n_subjects=3, n_frames=2, n_points=args.points, seed=3)
    window = MainWindow()
    window.resize(1200, 800)
    window.show()
    window.fit_panel.residuals_check.setChecked(True)
    beat = Heartbeat(sched=True)
    gclog = GcLog()
    dog = Watchdog(beat, args.native) if args.stacks else None
    if dog is not None:
        dog.start()
    settle(1.0)
    assert window.files.open_folder(folder)
    window.dataset_panel.select(0, 0)
    settle(1.0)
    t0 = time.perf_counter()
    settle(2.0)
    idle = beat.gaps_between(t0, time.perf_counter())

    fit_gaps, fit_max, fit_s, worst, gc_full = [], [], [], [], []
    for i in range(args.fits):
        window.dataset_panel.select(i % len(window.session.subjects), 0)
        window.fit_panel.use_pose_check.setChecked(False)      # automatic initialisation
        window.fit.options_override = quick_options(window.model, args.iterations)
        settle(0.3)
        t0 = time.perf_counter()
        assert window.fit.start()
        assert wait_until(lambda: window.fit.worker is None, 300.0), "fit did not end"
        t1 = time.perf_counter()
        res = window.session.subjects[window.fit.subject_index].result
        assert res is not None and res.report["stopped"] != "cancelled"
        g = beat.gaps_between(t0, t1)
        fit_gaps.append(g)
        fit_max.append(float(g.max()))
        fit_s.append(t1 - t0)
        worst.append(beat.worst_gap(t0, t1))
        gc_full.extend(gclog.full_between(t0, t1))
        print(f"fit {i + 1}: {t1 - t0:.1f} s, {window.fit.progress_count} progress reports, "
              f"{window.fit.live_draws} live draws so far, max gap {g.max():.0f} ms, "
              f"p95 {np.percentile(g, 95):.1f} ms")

    latencies, engine_ms, terminated = [], [], 0
    for i in range(args.cancels):
        window.dataset_panel.select(i % len(window.session.subjects), 0)
        # no convergence test (tol 0): the fit is still running when Cancel is clicked,
        # however fast the machine
        window.fit.options_override = dataclasses.replace(quick_options(window.model, 300),
                                                          tol=0.0)
        start_near_points(window)
        settle(0.3)
        assert window.fit.start()
        w = window.fit.worker
        seen = []
        w.progress.connect(lambda d: seen.append("energy" in d))
        assert wait_until(lambda: any(seen) or window.fit.worker is None, 120.0)
        settle(0.25)
        window.fit_panel.cancel_button.click()
        tc = time.perf_counter()
        assert wait_until(lambda: window.fit.worker is None, 60.0), "cancel did not end the fit"
        lat = time.perf_counter() - tc
        res = window.session.subjects[window.fit.subject_index].result
        assert res is not None and res.report["stopped"] == "cancelled", res and res.report
        latencies.append(lat)
        terminated += bool(getattr(w, "terminated", False))
        if getattr(w, "finished_time", None) and w.token.time:
            engine_ms.append(1000 * (w.finished_time - w.token.time))
        print(f"cancel {i + 1}: result shown {1000 * lat:.0f} ms after the click "
              f"({res.report['iterations']} iterations kept)")

    fit_all = []
    if args.fit_all:
        from handstudio.app.session import ClusterChoice

        combo = window.fit_panel.schedule_combo
        combo.setCurrentIndex(combo.findData("quick"))
        window.fit_all.in_process = args.fit_all_mode == "process"
    for i in range(args.fit_all):
        settle(0.3)
        t0 = time.perf_counter()
        assert window.fit_all.start(Path(tmp.name) / f"fit-all-{i}",
                                    ClusterChoice("local", args.workers))
        assert wait_until(lambda: window.fit_all.worker is None, 1800.0), "fit all did not end"
        t1 = time.perf_counter()
        assert len(window.fit_all.attached) == len(window.session.subjects), \
            window.fit_all.attached
        g = beat.gaps_between(t0, t1)
        fit_all.append({"seconds": round(t1 - t0, 1), "max_gap_ms": round(float(g.max()), 1),
                        "p95_gap_ms": round(float(np.percentile(g, 95)), 1),
                        "gaps_over_100ms": int((g > 100).sum()),
                        "worst_gap": beat.worst_gap(t0, t1)})
        print(f"fit all {i + 1} ({args.fit_all_mode}): {t1 - t0:.1f} s, max gap "
              f"{g.max():.0f} ms, p95 {np.percentile(g, 95):.1f} ms")

    beat.timer.stop()                   # (stopped here, on the GUI thread)
    if dog is not None:
        dog.running = False
        dog.report()
    window.fit_panel.residuals_check.setChecked(True)
    window.undo_stack.setClean()
    window.session.modified = False
    window.close()
    allg = np.concatenate(fit_gaps) if fit_gaps else np.array([np.nan])
    warm = fit_max[1:] if len(fit_max) > 1 else fit_max
    out = {
        "benchmark": "app_responsiveness",
        "points": args.points, "fits": args.fits, "iterations": args.iterations,
        "max_stall_ms": round(max(fit_max), 1) if fit_max else None,
        "first_fit_max_stall_ms": round(fit_max[0], 1) if fit_max else None,
        "warm_fits_max_stall_ms": round(max(warm), 1) if warm else None,
        "p95_gap_ms": round(float(np.percentile(allg, 95)), 1),
        "fit_seconds": [round(x, 2) for x in fit_s],
        "cancel_latency_ms_median": round(1000 * float(np.median(latencies)), 0) if latencies else None,
        "cancel_latency_ms_max": round(1000 * max(latencies), 0) if latencies else None,
        "cancel_engine_ms": [round(x) for x in engine_ms],
        "cancel_child_terminated": terminated,
        "worst_gap_per_fit": worst,
        "gc_full_collections_during_fits": len(gc_full),
        "gc_full_max_ms": round(max(gc_full), 1) if gc_full else 0.0,
        "baseline_idle_max_gap_ms": round(float(idle.max()), 1),
        "baseline_idle_p95_gap_ms": round(float(np.percentile(idle, 95)), 1),
        "max_stall_vs_idle": round(max(fit_max) / float(idle.max()), 2) if fit_max else None,
        "fit_all_mode": args.fit_all_mode if args.fit_all else None,
        "fit_all_workers": args.workers if args.fit_all else None,
        "fit_all": fit_all,
        "fit_all_max_gap_vs_idle": round(max(r["max_gap_ms"] for r in fit_all)
                                         / float(idle.max()), 2) if fit_all else None,
        "first_fit": first_fit,
        "goal_ms": {"stall": 100, "cancel": 500},
        "loadavg": [round(x, 2) for x in os.getloadavg()],
    }
    print(json.dumps(out), flush=True)
    tmp.cleanup()
    del app
    return out


if __name__ == "__main__":
    main()
