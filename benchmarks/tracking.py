"""Live pose tracking speed and accuracy (issue 4, "Measured": >= 30 fps at 500 points).

    python -m benchmarks.tracking [--frames 100] [--points 500] [--fps 30] [--seed 0]
                                  [--noise-mm 0] [--baseline-frames 15]

A synthetic 'man' subject (engine.data.synth) moves smoothly (smoothstep between random key poses
every 1.5 s, global rotation by slerp: benchmarks._fitdata.smooth_motion) in front of a
virtual Kinect v2 at --fps; every frame is rendered 2.5D (engine.data.synth.render_depth: exact
visible limit-surface points through the pixels, normals towards the camera; with
--noise-mm, Kinect-like depth noise and flying pixels, the wall dropped) and subsampled to
--points. All frames are rendered before the timing starts.

engine.fit.tracking.Tracker (default model, i.e. the template while no trained model ships;
beta starts at the default) steps through the frames; per frame: wall time of step(),
the tracker's own RMSE/MAE to the data, the mean joint-position error against the true pose
(includes the template-vs-subject shape difference), re-initialisations. Runs:
  pose-only     refine_beta=False, process pinned to one core         (the goal: >= 30 fps)
  pose-only-old-step  the same with Tracker(tol=None): the warm-started step before its
                convergence test (all 6 LM trials per frame), the step's baseline
  pose-only-2core  both cores, SearchAhead: each frame's search (subsampling, fit data,
                correspondence search) on a second thread while the frame before solves
                (issue 26: >= 60 fps on 2 cores); -2core-serial: both cores allowed, one
                frame at a time
  refine-1core  refine_beta=True, pinned to one core (the background beta refinement
                competes with tracking for it; on a thread)
  refine-2core  refine_beta=True, allowed both cores, the refinement in a child process
                (Tracker(refine_in="process"); issue 26: >= 30 fps and faster than on one
                core); -2core-thread: on a thread (the tracker before), -2core-pipelined:
                in a process and SearchAhead. The process is started before the timing
                (refine_start_s).
  true-shape    refine_beta=False with the subject's true K = 1 model: the joint error is
                then the pose error alone
  lost hand    (issue 14) --lost-frames frames of one motion, then --lost-frames of another
               (other key poses, the hand moved 8 cm and turned 90 degrees about the camera
               axis at the cut): the warm start fails at the cut and the tracker
               re-initialises (engine.fit.fast_init); frames until it is back (its MAE and
               joint error within 2x their medians before the cut; 0 = on the cut frame),
               the re-initialising frame's time, fps over the sequence. Beside it in the same
               run, the same sequence with today's re-initialisation (Tracker(reinit=
               "rigid"): the rigid alignment of the open hand, engine.fit.auto_init).
Speed, per run: throughput = frames over the wall time of stepping through them (after the
first frame, the automatic initialisation; also of all frames; nothing but step() runs in
that loop: the errors against the truth are computed afterwards), and 1 / the median and
mean per-frame step time after the first frame. The pose-only run is made twice; both
runs' throughputs are reported, the median-based fps of the better one. Baseline in the same run: per frame a full Personalizer.fit with
the default schedule warm-started from the previous frame's pose (pose and shape free),
on --baseline-frames frames. CPU per frame (the machine is shared: wall-clock rates are
unreliable under load): process CPU time over the frames after the first, and the tracking
thread's own (time.thread_time), per run; the ratio of the old step's to the new step's.

Prints one JSON line at the end.
"""
import argparse  # noqa: E402
import os  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from benchmarks._common import emit, header, load_report, pin_one_core  # first: thread env
from benchmarks._fitdata import joint_error_mm, smooth_motion, synthetic_frame, synthetic_subject  # noqa: E402
from handstudio.engine.fit.personalize import Personalizer  # noqa: E402
from handstudio.engine.fit.result import error_stats  # noqa: E402
from handstudio.engine.fit.subject import default_options  # noqa: E402
from handstudio.engine.fit.tracking import SearchAhead, Tracker  # noqa: E402
from handstudio.engine.model.template import load_template  # noqa: E402  (the template, K = 1: what these measure is the solver)

GOAL_FPS = 30.0           # issue 4: pose-only on one core
GOAL_FPS_2CORE = 60.0     # issue 26: pose-only on two cores
GOAL_REFINE_FPS = 30.0    # issue 26: with shape refinement (and 2 cores faster than 1)


def track(tr, frames, pipeline: bool = False):
    """Step through the frames: (per-frame step times, states, wall seconds from the end of
    the first frame to the end of the last, wall seconds of all frames, CPU seconds of the
    process and of this thread after the first frame). Nothing else runs in the loop (the
    errors against the truth are computed afterwards). With `pipeline`, the frames go
    through engine.fit.tracking.SearchAhead (each frame's search on a second thread while
    the frame before solves); a frame's time is then the time between two answers."""
    times, states = [], []
    t_start = time.perf_counter()
    t_first = cpu0 = th0 = None
    with SearchAhead(tr, enabled=pipeline) as ahead:
        t = time.perf_counter()
        for _, st in ahead.track(frames):
            states.append(st)
            now = time.perf_counter()
            times.append(now - t)
            t = now
            if t_first is None:
                t_first = time.perf_counter()
                cpu0, th0 = time.process_time(), time.thread_time()
    t_end = time.perf_counter()
    cpu = time.process_time() - cpu0
    th = time.thread_time() - th0
    return times, states, t_end - t_first, t_end - t_start, cpu, th


def throughput(n_frames: int, wall_after_first: float, wall_all: float) -> dict:
    """Frames over wall time: after the first frame (the automatic initialisation), and of
    all frames."""
    return {"throughput_fps": round((n_frames - 1) / max(wall_after_first, 1e-12), 1),
            "throughput_fps_all_frames": round(n_frames / max(wall_all, 1e-12), 1)}


def run_tracker(model, frames, thetas, true_model, refine_beta: bool, label: str, beta=None,
                pipeline: bool = False, **tracker_kw):
    tr = Tracker(model, beta=beta, refine_beta=refine_beta, **tracker_kw)
    t = time.perf_counter()
    tr.refinement_ready()          # a refinement process has started (before the timing)
    start_s = time.perf_counter() - t
    try:
        times, states, wall1, wall, cpu, cpu_main = track(tr, frames, pipeline)
        final_beta = [round(float(b), 4) for b in tr.beta]
    finally:
        tr.close()
    rmse = [s.rmse_mm for s in states]
    mae = [s.mae_mm for s in states]
    iters = [s.iterations for s in states]
    bver = [s.beta_version for s in states]
    reinit = sum(int(s.reinitialised and i > 0) for i, s in enumerate(states))
    jerr = [joint_error_mm(model, s.theta, s.beta, true_model, thetas[i])
            for i, s in enumerate(states)]
    after = times[1:]
    med, mean = statistics.median(after), statistics.mean(after)
    out = {
        "frames": len(frames), "first_frame_s": round(times[0], 3),
        **throughput(len(frames), wall1, wall),
        "median_ms": round(1e3 * med, 2), "mean_ms": round(1e3 * mean, 2),
        "p90_ms": round(1e3 * float(np.percentile(after, 90)), 2),
        "max_ms": round(1e3 * max(after), 2),
        "fps_median": round(1.0 / med, 1), "fps_mean": round(1.0 / mean, 1),
        "rmse_mm_median": round(statistics.median(rmse[1:]), 3),
        "rmse_mm_max": round(max(rmse[1:]), 3),
        "mae_mm_median": round(statistics.median(mae[1:]), 3),
        "joint_err_mm_median": round(statistics.median(jerr[1:]), 2),
        "joint_err_mm_max": round(max(jerr[1:]), 2),
        "joint_err_mm_last10": round(statistics.mean(jerr[-10:]), 2),
        "reinitialisations": reinit, "iterations_median": statistics.median(iters[1:]),
        "beta_updates": bver[-1], "final_beta": final_beta,
        "pipelined": bool(pipeline), "loadavg": load_report()["loadavg"],
        "refine_in": tr.refine_in if refine_beta else None,
        "refine_start_s": round(start_s, 2) if refine_beta else None,
        # CPU seconds per frame after the first: the whole process (every thread) and the
        # tracking thread alone (with the pipeline: the solve; the rest is the search and
        # any beta refinement on other threads)
        "cpu_ms_per_frame": round(1e3 * cpu / max(len(frames) - 1, 1), 2),
        "cpu_ms_per_frame_main_thread": round(1e3 * cpu_main / max(len(frames) - 1, 1), 2),
    }
    print(f"  {label}: throughput {out['throughput_fps']} frames/s (frames over wall time after "
          f"the first; {out['throughput_fps_all_frames']} with it); 1 / median frame time "
          f"{out['fps_median']} fps; median {out['median_ms']} ms, mean "
          f"{out['mean_ms']} ms ({out['fps_mean']} fps), p90 {out['p90_ms']} ms, max "
          f"{out['max_ms']} ms; first frame {out['first_frame_s']} s; RMSE median "
          f"{out['rmse_mm_median']} mm (max {out['rmse_mm_max']}), joints median "
          f"{out['joint_err_mm_median']} mm (max {out['joint_err_mm_max']}, last 10 "
          f"{out['joint_err_mm_last10']}); MAE median {out['mae_mm_median']} mm; {reinit} "
          f"re-inits; beta updates {bver[-1]}, beta {final_beta}; CPU per frame "
          f"{out['cpu_ms_per_frame']} ms ({out['cpu_ms_per_frame_main_thread']} ms on the "
          f"tracking thread); load {out['loadavg']}")
    return out


def lost_sequence(true_model, n: int, points: int, seed: int, fps: float, noise_mm: float):
    """(frames, thetas, cut): n frames of one smooth motion, then n of another whose hand is
    moved by 8 cm and turned 90 degrees about the camera's z axis (a cut: the hand lost)."""
    from scipy.spatial.transform import Rotation

    a = smooth_motion(true_model, n, seed + 101, fps)
    b = []
    turn = Rotation.from_rotvec([0.0, 0.0, np.pi / 2])
    for th in smooth_motion(true_model, n, seed + 202, fps):
        th = np.array(th, float)
        th[:3] = (turn * Rotation.from_rotvec(th[:3])).as_rotvec()
        th[3:6] = turn.apply(th[3:6] - [0, 0, th[5]]) + [0.08, 0.0, th[5]]
        b.append(th)
    thetas = list(a) + b
    frames = [synthetic_frame(true_model, th, points, seed=1000 + i, noise_mm=noise_mm)
              for i, th in enumerate(thetas)]
    return frames, thetas, n


def run_lost(model, frames, thetas, true_model, cut: int, reinit: str, label: str):
    """Track the lost-hand sequence; frames from the cut until recovered."""
    tr = Tracker(model, reinit=reinit)
    try:
        times, states, wall1, wall, _, _ = track(tr, frames)
    finally:
        tr.close()
    mae = [st.mae_mm for st in states]
    jerr = [joint_error_mm(model, st.theta, st.beta, true_model, thetas[i])
            for i, st in enumerate(states)]
    flags = [st.reinitialised for st in states]
    mae_ok = 2.0 * statistics.median(mae[1:cut])
    j_ok = 2.0 * statistics.median(jerr[1:cut])
    back = next((k for k in range(cut, len(frames)) if mae[k] <= mae_ok and jerr[k] <= j_ok),
                None)
    after = times[1:]
    out = {"reinit": reinit, "cut_frame": cut,
           "frames_to_recover": None if back is None else back - cut,
           "recovered": back is not None,
           "reinitialised_frames": [i for i, f in enumerate(flags) if f and i > 0],
           "cut_frame_ms": round(1e3 * times[cut], 1),
           "mae_mm_at_cut": round(mae[cut], 2), "joint_err_mm_at_cut": round(jerr[cut], 2),
           "mae_mm_ok": round(mae_ok, 2), "joint_err_mm_ok": round(j_ok, 2),
           "joint_err_mm_after_cut_median": round(statistics.median(jerr[cut:]), 2),
           **throughput(len(frames), wall1, wall),
           "fps_median": round(1.0 / statistics.median(after), 1),
           "fps_mean": round(1.0 / statistics.mean(after), 1)}
    print(f"  {label}: cut at frame {cut}: recovered after {out['frames_to_recover']} frame(s) "
          f"(re-initialised at {out['reinitialised_frames']}), cut frame {out['cut_frame_ms']} "
          f"ms, MAE there {out['mae_mm_at_cut']} mm, joints {out['joint_err_mm_at_cut']} mm "
          f"(back: <= {out['mae_mm_ok']} / {out['joint_err_mm_ok']} mm); joints after the cut "
          f"median {out['joint_err_mm_after_cut_median']} mm; throughput "
          f"{out['throughput_fps']} frames/s; 1 / median frame time {out['fps_median']} fps, "
          f"1 / mean {out['fps_mean']}")
    return out


def run_baseline(model, frames, thetas, true_model, n):
    """Full default-schedule personalisation per frame, warm-started from the last pose."""
    pz = Personalizer(model, default_options(model))
    tr = Tracker(model)
    th = tr.step(frames[0]).theta        # the same automatic start as the tracker
    tr.close()
    beta = model.default_beta()
    times, rmse, jerr = [], [], []
    for i in range(1, min(n + 1, len(frames))):
        t = time.perf_counter()
        rep = pz.fit([frames[i]], th, beta)
        times.append(time.perf_counter() - t)
        th, beta = rep.state.thetas[0], rep.state.beta
        rmse.append(error_stats(rep.distances)["rmse_mm"])
        jerr.append(joint_error_mm(model, th, beta, true_model, thetas[i]))
    med = statistics.median(times)
    out = {"frames": len(times), "median_ms": round(1e3 * med, 2),
           "mean_ms": round(1e3 * statistics.mean(times), 2), "fps_median": round(1.0 / med, 1),
           "rmse_mm_median": round(statistics.median(rmse), 3),
           "joint_err_mm_median": round(statistics.median(jerr), 2)}
    print(f"  baseline (Personalizer.fit per frame, default schedule, warm start): median "
          f"{out['median_ms']} ms ({out['fps_median']} fps), RMSE median {out['rmse_mm_median']} mm, "
          f"joints median {out['joint_err_mm_median']} mm")
    return out


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--points", type=int, default=500)
    ap.add_argument("--fps", type=float, default=30.0, help="frame rate of the synthetic motion")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--noise-mm", type=float, default=0.0)
    ap.add_argument("--baseline-frames", type=int, default=15)
    ap.add_argument("--lost-frames", type=int, default=40,
                    help="frames per motion of the lost-hand sequence (0: skip it)")
    args = ap.parse_args(argv)
    allowed = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    pin = pin_one_core()
    header("tracking", pin)
    load0 = load_report()
    model = load_template()
    _, true_model, params = synthetic_subject(args.seed, "man")
    s_fit = float(params.scale)
    thetas = smooth_motion(true_model, args.frames, args.seed, args.fps)
    t = time.perf_counter()
    frames = [synthetic_frame(true_model, th, args.points, seed=i, noise_mm=args.noise_mm)
              for i, th in enumerate(thetas)]
    print(f"rendered {len(frames)} frames ({args.points} points each, noise {args.noise_mm} mm) "
          f"in {time.perf_counter() - t:.1f} s; model K = {model.K}")
    # warm up (numba compilation, operators)
    w = Tracker(model)
    for fr in frames[:3]:
        w.step(fr)
    w.close()
    runs = {}
    two = len(allowed) > 1

    def both_cores():
        os.sched_setaffinity(0, set(allowed))

    def one_core():
        os.sched_setaffinity(0, {pin["pinned_cpu"]})

    runs["pose-only"] = run_tracker(model, frames, thetas, true_model, False, "pose-only (1 core)")
    runs["pose-only-old-step"] = run_tracker(
        model, frames, thetas, true_model, False,
        "pose-only, the step before its convergence test (tol=None: all 6 trials; 1 core)",
        tol=None)
    runs["pose-only-repeat"] = run_tracker(model, frames, thetas, true_model, False,
                                           "pose-only (1 core, again)")
    if two:
        both_cores()
        runs["pose-only-2core"] = run_tracker(
            model, frames, thetas, true_model, False,
            f"pose-only, pipelined (SearchAhead, {len(allowed)} cores)", pipeline=True)
        runs["pose-only-2core-serial"] = run_tracker(
            model, frames, thetas, true_model, False,
            f"pose-only, not pipelined ({len(allowed)} cores allowed)")
        one_core()
    runs["refine-1core"] = run_tracker(model, frames, thetas, true_model, True,
                                       "refine_beta=True (1 core: refinement on a thread)")
    if two:
        both_cores()
        runs["refine-2core"] = run_tracker(
            model, frames, thetas, true_model, True,
            f"refine_beta=True ({len(allowed)} cores: refinement in a process)",
            refine_in="process")
        runs["refine-2core-thread"] = run_tracker(
            model, frames, thetas, true_model, True,
            f"refine_beta=True ({len(allowed)} cores, refinement on a thread: before)",
            refine_in="thread")
        runs["refine-2core-pipelined"] = run_tracker(
            model, frames, thetas, true_model, True,
            f"refine_beta=True ({len(allowed)} cores, refinement in a process, SearchAhead)",
            refine_in="process", pipeline=True)
        one_core()
    runs["pose-only-true-shape"] = run_tracker(true_model, frames, thetas, true_model, False,
                                               "pose-only, the subject's true shape as the model")
    floor = statistics.median(joint_error_mm(model, th, np.array([s_fit]), true_model, th)
                              for th in thetas)
    print(f"  (joint error of the default model at the true pose, beta_1 = {s_fit:.3f}: {floor:.2f} mm "
          "- the shape part of the joint error)")
    lost = {}
    if args.lost_frames > 0:
        lf, lt, cut = lost_sequence(true_model, args.lost_frames, args.points, args.seed,
                                    args.fps, args.noise_mm)
        print(f" lost hand: {len(lf)} frames, the motion cut at frame {cut}:")
        lost["fast"] = run_lost(model, lf, lt, true_model, cut, "fast",
                                "re-initialisation by engine.fit.fast_init")
        lost["rigid"] = run_lost(model, lf, lt, true_model, cut, "rigid",
                                 "today's re-initialisation (rigid, open hand)")
    base = run_baseline(model, frames, thetas, true_model, args.baseline_frames)
    best = max(runs["pose-only"]["fps_median"], runs["pose-only-repeat"]["fps_median"])
    thr = [runs["pose-only"]["throughput_fps"], runs["pose-only-repeat"]["throughput_fps"]]
    met = best >= GOAL_FPS
    print(f"pose-only at {args.points} points: throughput (frames / wall time) {thr[0]} and "
          f"{thr[1]} frames/s in the two runs; 1 / median frame time {best} fps (the better run)")
    print(f"goal: pose-only tracking >= {GOAL_FPS} fps: 1 / median frame time {best} fps -> "
          f"{'met' if met else 'NOT met'}; throughput {min(thr)}-{max(thr)} frames/s -> "
          f"{'met' if min(thr) >= GOAL_FPS else 'NOT met'} (mean-based "
          f"{max(runs['pose-only']['fps_mean'], runs['pose-only-repeat']['fps_mean'])} fps)")
    if lost:
        lf_ = lost["fast"]
        met_lost = bool(lf_["recovered"] and lf_["frames_to_recover"] <= 2
                        and lf_["fps_median"] >= GOAL_FPS)
        print(f"goal: after a lost hand, back within 2 frames at >= {GOAL_FPS} fps: "
              f"{lf_['frames_to_recover']} frame(s), {lf_['fps_median']} fps -> "
              f"{'met' if met_lost else 'NOT met'} (today's: "
              f"{lost['rigid']['frames_to_recover']} frame(s))")
    old, new = runs["pose-only-old-step"], runs["pose-only"]
    cpu_ratio = round(old["cpu_ms_per_frame"] / max(new["cpu_ms_per_frame"], 1e-9), 2)
    print(f"the step's convergence test: CPU per frame {new['cpu_ms_per_frame']} ms against "
          f"{old['cpu_ms_per_frame']} ms before it ({cpu_ratio}x less CPU); MAE median "
          f"{new['mae_mm_median']} vs {old['mae_mm_median']} mm, joints median "
          f"{new['joint_err_mm_median']} vs {old['joint_err_mm_median']} mm, trials per frame "
          f"median {new['iterations_median']} vs {old['iterations_median']}")
    r2, r1 = runs.get("refine-2core"), runs["refine-1core"]
    p2 = runs.get("pose-only-2core")
    if p2 is not None:
        print(f"goal: pose-only >= {GOAL_FPS_2CORE} fps on 2 cores: throughput "
              f"{p2['throughput_fps']} frames/s pipelined, 1 / median {p2['fps_median']} fps "
              f"-> {'met' if p2['throughput_fps'] >= GOAL_FPS_2CORE else 'NOT met'}")
    if r2 is not None:
        print(f"goal: with shape refinement >= {GOAL_REFINE_FPS} fps and 2 cores faster than 1: "
              f"{r2['throughput_fps']} frames/s on 2 cores (refinement in a process), "
              f"{r1['throughput_fps']} on 1 -> {'met' if r2['throughput_fps'] >= GOAL_REFINE_FPS and r2['throughput_fps'] > r1['throughput_fps'] else 'NOT met'}"
              f" (refinement on a thread on 2 cores: {runs['refine-2core-thread']['throughput_fps']};"
              f" in a process with SearchAhead: {runs['refine-2core-pipelined']['throughput_fps']})")
    load1 = load_report()
    print(f"load average after: {load1['loadavg']} (wall-clock figures on a loaded machine are "
          "not trustworthy; the CPU per frame is)")
    emit({"benchmark": "tracking", "frames": args.frames, "points": args.points,
          "noise_mm": args.noise_mm, "model_K": model.K, "pinned_cpu": pin["pinned_cpu"],
          "loadavg_before": load0["loadavg"], "loadavg_after": load1["loadavg"],
          "fps_median": best, "fps_mean": max(runs["pose-only"]["fps_mean"],
                                             runs["pose-only-repeat"]["fps_mean"]),
          "throughput_fps": thr, "throughput_fps_min": min(thr),
          "goal_throughput_met": bool(min(thr) >= GOAL_FPS),
          "throughput_refine_1core_fps": runs["refine-1core"]["throughput_fps"],
          "throughput_refine_2core_fps": runs.get("refine-2core", {}).get("throughput_fps"),
          "fps_refine_1core_median": runs["refine-1core"]["fps_median"],
          "fps_refine_2core_median": runs.get("refine-2core", {}).get("fps_median"),
          "fps_true_shape_median": runs["pose-only-true-shape"]["fps_median"],
          "joint_err_mm_median": runs["pose-only"]["joint_err_mm_median"],
          "joint_err_mm_median_true_shape": runs["pose-only-true-shape"]["joint_err_mm_median"],
          "joint_err_mm_shape_floor": round(floor, 2),
          "baseline_fps_median": base["fps_median"],
          "ratio_over_baseline": round(best / base["fps_median"], 2),
          "goal_fps": GOAL_FPS, "goal_met": bool(met),
          "cpu_ms_per_frame": new["cpu_ms_per_frame"],
          "cpu_ms_per_frame_old_step": old["cpu_ms_per_frame"],
          "cpu_ratio_old_over_new": cpu_ratio,
          "mae_mm_median": new["mae_mm_median"], "mae_mm_median_old_step": old["mae_mm_median"],
          "joint_err_mm_median_old_step": old["joint_err_mm_median"],
          "throughput_2core_pipelined_fps": p2["throughput_fps"] if p2 else None,
          "cpu_ms_per_frame_2core_main_thread": (p2["cpu_ms_per_frame_main_thread"]
                                                  if p2 else None),
          "goal_fps_2core": GOAL_FPS_2CORE,
          "goal_2core_met": bool(p2 and p2["throughput_fps"] >= GOAL_FPS_2CORE),
          "throughput_refine_2core_thread_fps": (runs["refine-2core-thread"]["throughput_fps"]
                                                 if r2 else None),
          "goal_refine_fps": GOAL_REFINE_FPS,
          "goal_refine_met": bool(r2 and r2["throughput_fps"] >= GOAL_REFINE_FPS
                                  and r2["throughput_fps"] > r1["throughput_fps"]),
          "lost_frames_to_recover": lost.get("fast", {}).get("frames_to_recover"),
          "lost_frames_to_recover_today": lost.get("rigid", {}).get("frames_to_recover"),
          "lost_cut_frame_ms": lost.get("fast", {}).get("cut_frame_ms"),
          "lost_fps_median": lost.get("fast", {}).get("fps_median"),
          "goal_lost_met": bool(lost and met_lost) if lost else None,
          "lost": lost, "runs": runs, "baseline": base})


if __name__ == "__main__":
    main()
