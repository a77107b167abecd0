"""Tracking people meet (issue 24): the window tracking a replayed recording, where the
source's work runs, and `handstudio track` of a recording, beside benchmarks.tracking's
headless tracker in the same run.

    xvfb-run -a -s "-screen 0 1920x1080x24" python -m benchmarks.live_tracking \
        [--frames 300] [--points 500] [--seconds 12] [--no-window] [--seed 0]

The recording: --frames frames of the synthetic live hand (engine.data.synth.
SyntheticLiveSource, the "man" of --seed, its smooth motion at 30 frames/s) written by the
RealSense SDK's recorder to a .db3 (as `handstudio record --source synthetic --out x.db3`;
a recording folder when pyrealsense2 is missing), with each frame's true pose.

  headless   benchmarks.tracking.run_tracker (the Tracker stepping through frames in
             memory, the process pinned to one core as benchmarks.tracking is) on the
             recording's frames at --points points: the rate the others are held against
             (fps = 1 / median step, after the first frame), per-frame MAE, joint error;
             twice, the better of the two kept.
  placement  the tracker beside a running source in this process (engine.fit.tracking.
             LiveTracking, both cores), for the replay and the synthetic hand, with the
             source's work (i) on a thread of this process, (ii) in a child process
             (engine.data.sources.ProcessSource), (iii) prepared beforehand (SequenceSource:
             no work per frame): tracked and dropped frames per second and the tracker's
             capacity, 1 / median step time, which is what the source's work takes from it.
  window     the real MainWindow (QT platform xcb; under Xvfb: software OpenGL): the Live
             dock replaying the recording with "Track the hand" on, as a user starts it
             (app.controllers.live: the source in its own process), --seconds measured
             after the first tracked answer plus 2 s: frames shown / tracked / dropped per
             second, capacity (the synthetic hand: its first 6 s rendered in the child,
             then played from memory, engine.data.sources.LoopingSource); the same with
             the source on a thread of the window's
             process (make_source(in_process=False)), with every answer drawn
             (DRAW_DUTY = 1: no pause after a draw), and with the synthetic live hand.
  command    `handstudio track RECORDING --out POSES.npz --report R.json --model TEMPLATE`
             in a fresh process (as a user runs it): its throughput (tracked frames / wall
             time from the first frame) and per-frame MAE median against headless; with
             --refine-beta, the final beta_1 against the subject's true scale.

The thread environment is the user's (benchmarks._common's one-thread settings are undone
before numpy loads): the tracker limits BLAS to one thread itself
(engine.fit.tracking.one_blas_thread). Goals (2 cores): window >= 25 frames/s tracked and
within 1.5x of headless; command >= 40 frames/s, MAE within 10 % of headless; refine-beta
final beta within 0.05 of the subject's. Prints one JSON line at the end, with the load
averages: on a shared machine the rates move with the load; the ratios, measured side by
side, less so.
"""
from __future__ import annotations

import os

_THREAD_VARS = ("NUMBA_NUM_THREADS", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
_USER_ENV = {k: os.environ.get(k) for k in _THREAD_VARS}

from benchmarks._common import emit, load_report, pin_one_core  # noqa: E402

for _k, _v in _USER_ENV.items():          # the app runs with the user's thread settings
    if _v is None:
        os.environ.pop(_k, None)
    else:
        os.environ[_k] = _v

import argparse  # noqa: E402
import json  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

GOAL_WINDOW_FPS = 25.0
GOAL_WINDOW_RATIO = 1.5
GOAL_COMMAND_FPS = 40.0
GOAL_MAE_REL = 0.10
GOAL_BETA = 0.05
TEMPLATE = Path(__file__).resolve().parents[1] / "src" / "handstudio" / "resources" / "template_right.npz"


def make_recording(folder: Path, n: int, seed: int):
    """(path, true thetas (n, D), ShapeParams): the synthetic hand recorded to a .db3 by the
    SDK's recorder (a recording folder without pyrealsense2)."""
    from handstudio.engine.data.depth import DepthOptions
    from handstudio.engine.data.realsense import SDKRecorder, realsense_available
    from handstudio.engine.data.sources import Recorder
    from handstudio.engine.data.synth import SyntheticLiveSource

    src = SyntheticLiveSource(seed=seed, frame_rate=0, n_frames=n,
                              options=DepthOptions(max_points=500))
    if realsense_available() is None:
        path = folder / "synthetic.db3"
        rec = SDKRecorder(path, src, fps=30)
    else:
        path = folder / "synthetic"
        rec = Recorder(path, src, kind="depth", frame_rate=30.0)
    thetas = []
    src.add_listener(lambda s: thetas.append(src.truth()[0]))
    src.start()
    src._thread.join()
    rec.close()
    if src.error:
        raise SystemExit(f"recording failed: {src.error}")
    return path, np.array(thetas), src.params


def headless(model, frames, thetas, true_model):
    """benchmarks.tracking's run_tracker (one core)."""
    import benchmarks.tracking as bt
    from handstudio.engine.fit import tracking as trk

    with trk.one_blas_thread():
        return bt.run_tracker(model, frames, thetas, true_model, False, "headless")


def live_run(tracker, source, seconds: float, warm_s: float = 2.0) -> dict:
    """LiveTracking beside a started source: warm up (first answer + warm_s), then count
    for `seconds`."""
    from handstudio.engine.core.cancel import CancelToken
    from handstudio.engine.fit.tracking import LiveTracking

    steps = []
    live = LiveTracking(tracker, source, on_result=steps.append)
    token = CancelToken()
    th = threading.Thread(target=live.run, kwargs={"cancel": token}, daemon=True)
    th.start()
    t_end = time.perf_counter() + 180
    while live.latest() is None and time.perf_counter() < t_end and source.is_running:
        time.sleep(0.05)
    time.sleep(warm_s)
    c0, n0, t0 = live.counts(), len(steps), time.perf_counter()
    time.sleep(seconds)
    c1, dt = live.counts(), time.perf_counter() - t0
    token.cancel()
    th.join(30)
    tracker.close()
    meas = steps[n0:len(steps)]
    return rates(c0, c1, dt, meas)


def rates(c0: dict, c1: dict, dt: float, steps: list) -> dict:
    """Counts per second between two count snapshots, and the tracker's steps (TrackedFrame)
    in between: median wall time (capacity = 1 / it), and per step the means of its CPU
    time, its wait for a CPU (the machine's load) and the rest of its wall time, a wait
    for a lock: the interpreter's, held by another thread of the process."""
    out = {f"{k}_per_s": round((c1[k] - c0.get(k, 0)) / dt, 2) for k in c1}
    wall = [tf.state.seconds for tf in steps]
    med = statistics.median(wall) if wall else float("nan")
    out.update({"step_ms_median": round(1e3 * med, 2),
                "capacity_fps": round(1.0 / med, 1) if wall else None,
                "seconds": round(dt, 2)})
    timed = [tf for tf in steps if tf.cpu_s is not None]
    if timed:
        cpu = statistics.mean(tf.cpu_s for tf in timed)
        wait = statistics.mean(tf.runqueue_s for tf in timed)
        w = statistics.mean(tf.state.seconds for tf in timed)
        out.update({"step_ms_mean": round(1e3 * w, 2), "step_cpu_ms": round(1e3 * cpu, 2),
                    "step_runqueue_ms": round(1e3 * wait, 2),
                    "step_lock_wait_ms": round(1e3 * max(w - cpu - wait, 0.0), 2)})
    return out


def _step_words(r: dict) -> str:
    if "step_cpu_ms" not in r:
        return f"step {r['step_ms_median']} ms"
    return (f"step {r['step_ms_mean']} ms = {r['step_cpu_ms']} CPU + {r['step_runqueue_ms']} "
            f"waiting for a CPU + {r['step_lock_wait_ms']} waiting for the lock")


def placements(model, path: Path, seconds: float, points: int, seed: int) -> dict:
    """The tracker beside the replay / synthetic source: thread, process, prepared."""
    from handstudio.app.session import DEFAULT_DEPTH_OPTIONS as OPTS
    from handstudio.engine.data.sources import (ProcessSource, SequenceSource, SourceSpec,
                                                build_source)
    from handstudio.engine.fit.tracking import Tracker

    specs = {"replay": SourceSpec("replay", {"path": str(path), "loop": True}),
             "synthetic": SourceSpec("synthetic", {"frame_rate": 30.0, "seed": seed,
                                                   "loop_keys": 4})}
    out = {}
    for kind, spec in specs.items():
        prepared = None
        for where in ("thread", "process", "prepared"):
            if where == "thread":
                src = build_source(spec, OPTS)
            elif where == "process":
                src = ProcessSource(spec, options=OPTS)
            else:
                prepared = prepared or prepare(spec, OPTS)
                src = SequenceSource(prepared, name=f"{kind} prepared")
            src.start()
            try:
                r = live_run(Tracker(model, max_points=points), src, seconds)
            finally:
                src.stop()
            r["source_error"] = src.error
            out[f"{kind}-{where}"] = r
            print(f"  {kind:9s} source on a {where:8s}: {r['tracked_per_s']:5.1f} tracked/s, "
                  f"{r['dropped_per_s']:5.1f} dropped/s, capacity {r['capacity_fps']} fps, "
                  f"source {r['delivered_per_s']} frames/s; {_step_words(r)}", flush=True)
    return out


def prepare(spec, options) -> list:
    """Every sample of one period of the source (a periodic synthetic motion, or the whole
    recording), rendered / decoded beforehand in a child process."""
    from dataclasses import replace

    from handstudio.engine.data.sources import ProcessSource
    from handstudio.engine.formats.recording import open_recording

    args = dict(spec.args, loop=False, speed=0.0) if spec.kind == "replay" else dict(spec.args)
    if spec.kind == "synthetic":
        n = int(round(args["loop_keys"] * args.get("key_seconds", 1.5) * args["frame_rate"]))
        args.update(frame_rate=0, n_frames=n)
    else:
        n = len(open_recording(args["path"]))
    src = ProcessSource(replace(spec, args=args), options=options, queue_size=8)
    src.start()
    got = []
    while len(got) < n:
        s = src.next_sample(timeout=120)
        if s is None:
            break
        got.append(s)
    src.stop()
    from handstudio.engine.data.sources import Sample

    return [Sample(s.depth, s.frame, i / 30.0, s.frame_error, s.index) for i, s in enumerate(got)]


def window_runs(path: Path, seconds: float) -> dict:
    """The real window: the Live dock replaying `path` with tracking on (source in its own
    process, then on a thread), and the synthetic live hand."""
    os.environ.setdefault("QT_QPA_PLATFORM", "xcb")
    os.environ.setdefault("QT_API", "pyside6")
    from PySide6 import QtCore, QtWidgets

    from handstudio.app import main_thread_gc
    from handstudio.app.controllers import live as live_mod

    app = QtWidgets.QApplication.instance() or QtWidgets.QApplication([])
    main_thread_gc.install()
    from handstudio.app.main_window import MainWindow

    w = MainWindow()
    w.resize(1200, 800)
    w.show()

    def pump(sec: float, until=None) -> None:
        """Run the event loop (as app.exec() does: idle in Qt, the interpreter lock free)
        for `sec` seconds or until until() is true (checked every 50 ms)."""
        loop = QtCore.QEventLoop()
        end = time.perf_counter() + sec

        def check():
            if time.perf_counter() >= end or (until is not None and until()):
                loop.quit()

        timer = QtCore.QTimer(interval=50)
        timer.timeout.connect(check)
        timer.start()
        loop.exec()
        timer.stop()

    pump(1.0)
    w.scene.update_now()
    out = {}
    duty = live_mod.DRAW_DUTY
    runs = [("replay-process", "replay", True, duty), ("replay-thread", "replay", False, duty),
            ("replay-process-every-answer", "replay", True, 1.0),
            ("synthetic-process", "synthetic", True, duty)]
    for label, key, in_process, draw_duty in runs:
        live_mod.SOURCE_IN_PROCESS = in_process
        live_mod.DRAW_DUTY = draw_duty
        w.live_panel.track_check.setChecked(True)
        if not w.live.start(key, path=path if key == "replay" else None):
            raise SystemExit(f"the window could not start {key}: {w.live_panel.status.text()}")
        steps = []
        w.live.tracker.progress.connect(steps.append)
        pump(180.0, until=lambda: w.live.shown_track is not None)
        pump(2.0)
        c0, n0, t0 = w.live.counts(), len(steps), time.perf_counter()
        pump(seconds)
        c1, dt = w.live.counts(), time.perf_counter() - t0
        r = rates(c0, c1, dt, steps[n0:])
        r["dock"] = w.live_panel.track_status.text()
        r["update_ms"] = round(w.scene.last_update_ms, 1)
        w.live.stop()
        pump(0.5)
        out[label] = r
        print(f"  window, {label:27s}: {r.get('tracked_per_s')} tracked/s, "
              f"{r.get('dropped_per_s')} dropped/s, {r['shown_per_s']} shown/s, capacity "
              f"{r['capacity_fps']} fps; last draw {r['update_ms']} ms; {_step_words(r)}",
              flush=True)
    live_mod.SOURCE_IN_PROCESS, live_mod.DRAW_DUTY = True, duty
    w.close()
    pump(0.5)
    return out


def command_run(path: Path, out_dir: Path, refine: bool) -> dict:
    """`handstudio track` in a fresh process (the user's thread environment)."""
    out = out_dir / ("refine.npz" if refine else "poses.npz")
    rep = out.with_suffix(".json")
    cmd = [sys.executable, "-m", "handstudio.app.cli", "track", str(path), "--out", str(out),
           "--report", str(rep), "--model", str(TEMPLATE), "--quiet"]
    if refine:
        cmd.append("--refine-beta")
    t = time.perf_counter()
    run = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - t
    if run.returncode != 0:
        raise SystemExit(f"handstudio track failed: {run.stderr.strip()}")
    r = json.loads(rep.read_text())
    return {"throughput_fps": round(r["throughput_fps"], 1),
            "throughput_after_first_fps": round(r["throughput_after_first_fps"], 1),
            "process_seconds": round(wall, 2), "tracking_seconds": round(r["wall_seconds"], 2),
            "frames_tracked": r["frames_tracked"], "frames_dropped": r["frames_dropped"],
            "frames_reinitialised": r["frames_reinitialised"],
            "mae_mm_median": round(r["mae_mm"]["median"], 3),
            "rmse_mm_median": round(r["rmse_mm"]["median"], 3),
            "rmse_mm_p90": round(r["rmse_mm"]["p90"], 3), "beta": r["beta"],
            "summary": run.stdout.strip()}


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--points", type=int, default=500)
    ap.add_argument("--seconds", type=float, default=12.0, help="measured per live run")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-window", action="store_true", help="skip the window runs")
    ap.add_argument("--no-placement", action="store_true", help="skip the placement runs")
    args = ap.parse_args(argv)
    from benchmarks._fitdata import synthetic_subject
    from handstudio.engine.data.depth import DepthOptions
    from handstudio.engine.fit.tracking import subsample
    from handstudio.engine.formats.recording import open_recording
    from handstudio.engine.model.template import load_template

    allowed = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    load0 = load_report()
    print(f"== benchmark live_tracking ==\nload average before: {load0['loadavg']} on "
          f"{load0['cpus']} CPUs; thread env {_USER_ENV}", flush=True)
    tmp = Path(tempfile.mkdtemp(prefix="hs-live-tracking-"))
    t = time.perf_counter()
    path, thetas, params = make_recording(tmp, args.frames, args.seed)
    _, true_model, p2 = synthetic_subject(args.seed, "man")
    assert abs(p2.scale - params.scale) < 1e-12
    print(f"recorded {len(thetas)} frames to {path.name} in {time.perf_counter() - t:.1f} s; "
          f"the subject's scale (beta_1 of the template) {params.scale:.4f}", flush=True)
    model = load_template()
    rec = open_recording(path)
    frames = [subsample(rec.frame(i, DepthOptions(max_points=max(1000, args.points))), args.points)
              for i in range(len(rec))]
    out = {"benchmark": "live_tracking", "frames": len(frames), "points": args.points,
           "recording": path.suffix or "folder", "loadavg_before": load0["loadavg"],
           "true_beta_1": round(float(params.scale), 4)}
    pin = pin_one_core()
    print(f"headless (benchmarks.tracking.run_tracker, pinned to CPU {pin['pinned_cpu']}):")
    runs = [headless(model, frames, thetas, true_model) for _ in range(2)]  # the load moves
    head = max(runs, key=lambda r: r["fps_median"])
    if allowed:
        os.sched_setaffinity(0, set(allowed))
    out["headless"] = head
    base_fps = head["fps_median"]
    if not args.no_placement:
        print("placement (LiveTracking beside a running source, both cores):")
        out["placement"] = placements(model, path, args.seconds, args.points, args.seed)
    if not args.no_window:
        print("window (MainWindow, the Live dock, Track the hand):")
        out["window"] = window_runs(path, args.seconds)
    print("command (handstudio track, a fresh process):")
    cmd = command_run(path, tmp, refine=False)
    print(f"  {cmd['summary']}", flush=True)
    ref = command_run(path, tmp, refine=True)
    print(f"  --refine-beta: {ref['summary']}", flush=True)
    out["command"], out["command_refine_beta"] = cmd, ref
    load1 = load_report()
    out["loadavg_after"] = load1["loadavg"]
    # the goals
    goals = {}
    win = out.get("window", {}).get("replay-process")
    if win:
        fps = win["tracked_per_s"]
        goals["window_fps"] = {"value": fps, "goal": GOAL_WINDOW_FPS, "met": fps >= GOAL_WINDOW_FPS}
        # the window tracks at the replayed recording's rate (source_per_s, ~30 frames/s),
        # so its own speed is its capacity, 1 / its median step time, beside the headless
        # tracker's frames/s
        cap = win["capacity_fps"]
        ratio = base_fps / cap if cap > 0 else float("inf")
        goals["window_vs_headless"] = {"headless_fps": base_fps, "window_capacity_fps": cap,
                                       "window_tracked_per_s": fps,
                                       "source_per_s": win["source_per_s"],
                                       "ratio": round(ratio, 2), "goal": GOAL_WINDOW_RATIO,
                                       "met": ratio <= GOAL_WINDOW_RATIO}
    goals["command_fps"] = {"value": cmd["throughput_fps"], "goal": GOAL_COMMAND_FPS,
                            "headless_fps": base_fps, "met": cmd["throughput_fps"] >= GOAL_COMMAND_FPS}
    rel = cmd["mae_mm_median"] / head["mae_mm_median"] - 1.0
    goals["command_mae"] = {"command_mm": cmd["mae_mm_median"], "headless_mm": head["mae_mm_median"],
                            "relative": round(rel, 3), "goal": GOAL_MAE_REL, "met": rel <= GOAL_MAE_REL}
    db = abs(ref["beta"][0] - params.scale)
    goals["refine_beta"] = {"final_beta_1": round(ref["beta"][0], 4),
                            "true": round(float(params.scale), 4), "difference": round(db, 4),
                            "goal": GOAL_BETA, "met": db <= GOAL_BETA}
    out["goals"] = goals
    for k, g in goals.items():
        print(f"goal {k}: {g} -> {'met' if g['met'] else 'NOT met'}")
    print(f"load average after: {load1['loadavg']}")
    emit(out)


if __name__ == "__main__":
    main()
