"""Training at scale on Dask: time and memory per LM iteration vs subjects and workers (issue 16).

    python -m benchmarks.train_scale [--subjects 30,60,120] [--workers 1,2,4] [--frames 15]
                                     [--points 1000] [--K 5] [--iterations 2]
                                     [--subject-iterations 1] [--compare 120] [--rounds 2]
                                     [--cache DIR]

The problem is benchmarks.train_speed's at the paper's per-subject scale: S synthetic
subjects (engine.data.synth.make_subject, each its own hidden shape) x F 2.5D Kinect v2
frames (make_frame) x N points, K components, the frames' true poses as the start, U by a
discrete update (Trainer.initial_state). Frames are made once per subject and kept in
--cache (they take ~0.3-0.6 s each), so later runs and other S reuse them.

Measured per (S, W), W Dask worker processes of a fresh LocalCluster (one thread each;
engine.learn.distributed.DaskTrainer):
  joint_s_per_iter   wall seconds per LM iteration of a model-free joint stage
                     (Stage(1, --iterations, "l2", (theta, beta, model)), as train_speed: a
                     linearisation, the PCG solve and the trial; per attempt, rejected ones
                     included), after each worker loaded the compiled kernels
  subject_s_per_iter wall seconds per LM iteration of a model-fixed stage (one
                     personalisation per subject, --subject-iterations)
  worker_peak_mib    each worker process's peak RSS (VmHWM) at the end: its block's frames,
                     correspondences and linearisation, plus the process's own ~0.3 GiB
  driver_peak_mib    this process's peak over the run (VmHWM reset before)
  bytes_per_pcg_iteration  arrays sent and received per PCG iteration (all workers: each
                     block's pose and shape slices, and the model part once per block)
  bytes_per_lm_iteration   everything the joint stage moved, per iteration
  worker_busy_s_per_iter   the busiest worker's seconds inside its methods per iteration
And the threaded trainer (engine.learn.trainer.Trainer, 2 threads, this process) at each S:
the same two timings and this process's peak RSS (VmHWM reset before): the single-process
baseline. At --compare S the threaded and the W = 2 runs alternate --rounds times (least
per-iteration time of each): ratio_dask_over_threaded (goal <= 1.3) and
memory_ratio_worker_over_single (goal about 0.5).

Projection to 1,000 subjects on 16 workers (from these measurements, stated assumptions):
each worker on its own core doing the per-frame work measured here per frame (the busy
time of W <= cores runs); the driver's own time per iteration fitted as a + b F (F all
frames) from the W <= cores runs; the bytes per LM iteration computed for that size and
sent at 1 Gbit/s; worker memory fitted as m0 + m1 (frames per worker), the driver's as
d0 + d1 F, the single process's as t0 + t1 F; Algorithm 1 = 200 joint and 200 model-fixed
LM iterations (4 x 4 x 25, the paper's), an upper bound (stages stop early once converged).

This machine has 2 cores shared with other work: W = 4 is oversubscribed (reported, not used
in the fits), and the load average is reported with every run. Prints one JSON line.
"""
import argparse  # noqa: E402
import os  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from dataclasses import replace  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from benchmarks._common import emit, load_report  # first: thread env
from handstudio.engine.core.cluster import Cluster  # noqa: E402
from handstudio.engine.data import synth  # noqa: E402
from handstudio.engine.data.camera import camera_preset  # noqa: E402
from handstudio.engine.data.frame import Frame  # noqa: E402
from handstudio.engine.fit.schedules import Stage  # noqa: E402
from handstudio.engine.fit.subject import default_options  # noqa: E402
from handstudio.engine.learn.distributed import DaskTrainer  # noqa: E402
from handstudio.engine.learn.trainer import Trainer, TrainOptions, compile_training_kernels  # noqa: E402
from handstudio.engine.model.template import load_template  # noqa: E402

JOINT = ("theta", "beta", "model")
SUBJECT = ("theta", "beta")
SEED = 5
BANDWIDTH = 125e6          # bytes/s: a 1 Gbit/s lab network, for the projection
JOINT_METHODS = ("linearize", "sums", "product", "u_steps", "make_trial", "terms")


# ---- data ----------------------------------------------------------------------------------
def _subject_file(cache: Path, s: int, F: int, N: int) -> Path:
    return cache / f"train_scale_seed{SEED}_s{s}_F{F}_N{N}.npz"


def _make_subject(args):
    """Subject s's F frames (points, normals, true poses) into the cache (a pool task)."""
    s, F, N, cache = args
    path = _subject_file(Path(cache), s, F, N)
    if path.is_file():
        return str(path)
    template = load_template()
    cam = camera_preset("kinect2")
    group = synth.group_assignment(s + 1)[s]
    _, model = synth.make_subject(template, SEED, s, group)
    pts, nrm, th = [], [], []
    for f in range(F):
        d = synth.make_frame(model, "2.5d", SEED, s, f, cam, n_points=N)
        pts.append(d["points"]); nrm.append(d["normals"]); th.append(d["theta"])
    tmp = path.with_suffix(".tmp.npz")
    np.savez(tmp, points=np.stack(pts), normals=np.stack(nrm), theta=np.stack(th))
    os.replace(tmp, path)
    return str(path)


def load_data(S: int, F: int, N: int, cache: Path) -> tuple:
    """(subjects: S lists of F Frames, thetas: S (F, D) arrays), made once into the cache."""
    import multiprocessing as mp
    cache.mkdir(parents=True, exist_ok=True)
    todo = [(s, F, N, str(cache)) for s in range(S) if not _subject_file(cache, s, F, N).is_file()]
    if todo:
        t = time.perf_counter()
        print(f"making {len(todo)} subjects x {F} frames into {cache} ...", file=sys.stderr,
              flush=True)
        with mp.get_context("spawn").Pool(min(2, os.cpu_count() or 1)) as pool:
            for i, _ in enumerate(pool.imap_unordered(_make_subject, todo)):
                print(f"\r  {i + 1}/{len(todo)}", end="", file=sys.stderr, flush=True)
        print(f"\n  {time.perf_counter() - t:.0f} s", file=sys.stderr)
    cam = camera_preset("kinect2")
    subjects, thetas = [], []
    for s in range(S):
        with np.load(_subject_file(cache, s, F, N)) as z:
            subjects.append([Frame(p, n, camera=cam) for p, n in zip(z["points"], z["normals"])])
            thetas.append(z["theta"].astype(float))
    return subjects, thetas


# ---- measurements --------------------------------------------------------------------------
def reset_peak() -> None:
    """Reset this process's VmHWM (Linux: /proc/self/clear_refs, 5) to what it holds now,
    after the garbage is collected and glibc handed freed heap back (malloc_trim), so an
    earlier run's freed memory does not count."""
    import ctypes
    import gc
    gc.collect()
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass
    try:
        with open("/proc/self/clear_refs", "w") as fh:
            fh.write("5")
    except OSError:
        pass


def peak_mib() -> float:
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def options(template, K: int, threads: int) -> TrainOptions:
    sched = (Stage(1, 1, "l2", JOINT),)
    return TrainOptions(K=K, fit=replace(default_options(template), schedule=sched),
                        schedule=sched, threads=threads)


def measure(tr, state, iterations: int, subject_iterations: int, between=None) -> dict:
    """The joint stage's and then the model-fixed stage's seconds per LM iteration
    (between(): called after the joint stage, untimed)."""
    n_pcg = len(tr.pcg_log)
    t = time.perf_counter()
    out = tr.nonlinear(state.copy(), Stage(1, iterations, "l2", JOINT), None, None, 0,
                       iterations, "bench")
    joint = time.perf_counter() - t
    attempts = max(len(tr.pcg_log) - n_pcg, 1)
    E = tr.energy(out, "l2", dists=False)[0]
    res = {"joint_s_per_iter": joint / attempts, "attempts": attempts, "E": E,
           "pcg_products": int(sum(u for u, _ in list(tr.pcg_log)[n_pcg:]))}
    if between is not None:
        between()
    if subject_iterations:
        t = time.perf_counter()
        tr.nonlinear(out, Stage(1, subject_iterations, "l2", SUBJECT), None, None, 0,
                     subject_iterations, "bench")
        res["subject_s_per_iter"] = (time.perf_counter() - t) / subject_iterations
    return res


def run_threaded(template, subjects, thetas, a) -> dict:
    reset_peak()
    t = time.perf_counter()
    tr = Trainer(template, subjects, options(template, a.K, 2))
    st = tr.initial_state(thetas=thetas)
    setup = time.perf_counter() - t
    res = measure(tr, st, a.iterations, a.subject_iterations)
    res.update({"kind": "threaded", "S": len(subjects), "threads": 2, "setup_s": setup,
                "peak_mib": peak_mib(), "load": load_report()["loadavg"]})
    del tr, st
    return res


def run_dask(template, subjects, thetas, W: int, a) -> dict:
    reset_peak()
    with Cluster(None, W, what="the benchmark") as client:
        client.run(compile_training_kernels)          # each worker loads the kernels first
        t = time.perf_counter()
        tr = DaskTrainer(template, subjects, options(template, a.K, 1), client=client)
        st = tr.initial_state(thetas=thetas)
        setup = time.perf_counter() - t
        before = {m: v[:] for m, v in tr.traffic.items()}
        busy0 = tr.shard_timings()
        snap = {}

        def after_joint():
            snap["busy"] = tr.shard_timings()
            snap["traffic"] = {m: [v[i] - before.get(m, [0, 0, 0, 0.0])[i] for i in range(4)]
                               for m, v in tr.traffic.items() if m != "timings"}

        res = measure(tr, st, a.iterations, a.subject_iterations, after_joint)
        mem = tr.memory()
        tr.close()
    prod = snap["traffic"].get("product", [0, 0, 0, 0.0])
    moved = sum(v[1] + v[2] for v in snap["traffic"].values())
    busiest = max(sum(b1["busy"].get(m, 0.0) - b0["busy"].get(m, 0.0) for m in JOINT_METHODS)
                  for b0, b1 in zip(busy0, snap["busy"]))
    res.update({"kind": "dask", "S": len(subjects), "W": W, "setup_s": setup,
                "worker_peak_mib": [m["peak_rss"] / 2 ** 20 for m in mem],
                "driver_peak_mib": peak_mib(),
                "bytes_per_pcg_iteration": (prod[1] + prod[2]) / prod[0] if prod[0] else None,
                "bytes_per_lm_iteration": moved / res["attempts"],
                "worker_busy_s_per_iter": busiest / res["attempts"],
                "frames_per_worker": [b["frames"] for b in snap["busy"]],
                "load": load_report()["loadavg"]})
    return res


# ---- projection ----------------------------------------------------------------------------
def projection(runs, F: int, N: int, K: int, cores: int, template) -> dict:
    """1,000 subjects on 16 workers, from the runs (module docstring)."""
    S_p, W_p = 1000, 16
    dask = [r for r in runs if r["kind"] == "dask" and r["W"] <= cores]
    thr = [r for r in runs if r["kind"] == "threaded"]
    if not dask or not thr:
        return {"skipped": "needs Dask runs with W <= cores and threaded runs"}
    Df = int(template.n_dofs - len(default_options(template).fixed_dofs))
    # per frame of the busiest worker, per joint LM iteration
    w_frame = float(np.mean([r["worker_busy_s_per_iter"] / max(r["frames_per_worker"])
                             for r in dask]))
    # the rest of the wall time (driver, messages, imbalance) as a + b F
    Fs = np.array([r["S"] * F for r in dask], float)
    rest = np.array([r["joint_s_per_iter"] - r["worker_busy_s_per_iter"] for r in dask])
    if len(set(Fs)) > 1:
        a0, b0 = np.linalg.lstsq(np.stack([np.ones_like(Fs), Fs], 1), rest, rcond=None)[0]
    else:
        a0, b0 = float(rest.mean()), 0.0
    F_p = S_p * F
    # bytes per LM iteration at that size: per PCG product each block's pose + shape slices
    # and the model part, both ways; the sums (per-frame pose blocks Df x Df, g and diag);
    # the u steps and trial (the same slices)
    n_model = K * (template.n_vertices + template.n_bones) * 3
    per_product = 2 * 8 * (F_p * Df + S_p * K + W_p * n_model)
    pcg = float(np.mean([r["pcg_products"] / r["attempts"] for r in dask]))
    sums = 8 * (F_p * Df * Df + 2 * (F_p * Df + S_p * K + W_p * n_model))
    per_iter_bytes = pcg * per_product + sums + 2 * per_product
    comm = per_iter_bytes / BANDWIDTH
    joint = w_frame * F_p / W_p + a0 + b0 * F_p + comm
    # model-fixed stages: personalisations are independent, per frame of a worker
    subj = [r for r in dask if "subject_s_per_iter" in r]
    s_frame = float(np.mean([r["subject_s_per_iter"] * r["W"] / (r["S"] * F) for r in subj])) \
        if subj else None
    subject = s_frame * F_p / W_p if s_frame is not None else None

    def fit_line(x, y):
        x, y = np.asarray(x, float), np.asarray(y, float)
        if len(set(x)) < 2:
            return float(y.mean()), 0.0
        c1, c0 = np.polyfit(x, y, 1)
        return float(c0), float(c1)

    wm = [(f, m) for r in runs if r["kind"] == "dask"
          for f, m in zip(r["frames_per_worker"], r["worker_peak_mib"])]
    m0, m1 = fit_line([f for f, _ in wm], [m for _, m in wm])
    d0, d1 = fit_line([r["S"] * F for r in runs if r["kind"] == "dask"],
                      [r["driver_peak_mib"] for r in runs if r["kind"] == "dask"])
    t0, t1 = fit_line([r["S"] * F for r in thr], [r["peak_mib"] for r in thr])
    thr_frame = float(np.mean([r["joint_s_per_iter"] / (r["S"] * F) for r in thr]))
    out = {
        "subjects": S_p, "workers": W_p, "frames": F_p, "points_per_frame": N, "K": K,
        "joint_s_per_iter": joint,
        "joint_parts_s": {"workers": w_frame * F_p / W_p, "driver_and_messages": a0 + b0 * F_p,
                          "network_1gbit": comm},
        "bytes_per_pcg_iteration": per_product, "bytes_per_lm_iteration": per_iter_bytes,
        "subject_s_per_iter": subject,
        "algorithm1_hours_upper_bound": (200 * joint + 200 * (subject or 0.0)) / 3600,
        "worker_peak_gib": (m0 + m1 * F_p / W_p) / 1024, "driver_peak_gib": (d0 + d1 * F_p) / 1024,
        "single_process_peak_gib": (t0 + t1 * F_p) / 1024,
        "single_process_joint_s_per_iter_2threads": thr_frame * F_p,
        "fits": {"worker_s_per_frame": w_frame, "driver_a_s": a0, "driver_b_s_per_frame": b0,
                 "worker_mib": [m0, m1], "driver_mib": [d0, d1], "single_mib": [t0, t1],
                 "subject_s_per_frame": s_frame, "pcg_products_per_iter": pcg},
        "assumptions": "16 workers, each on its own core (one thread) with this machine's "
                       "per-frame speed; the driver's time per iteration a + b F fitted on "
                       "W <= 2 runs here; every array moved at 1 Gbit/s with no overlap; "
                       "Algorithm 1 = 200 joint + 200 model-fixed LM iterations (upper bound)",
    }
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m benchmarks.train_scale")
    ap.add_argument("--subjects", default="30,60,120")
    ap.add_argument("--workers", default="1,2,4")
    ap.add_argument("--frames", type=int, default=15)
    ap.add_argument("--points", type=int, default=1000)
    ap.add_argument("--K", type=int, default=5)
    ap.add_argument("--iterations", type=int, default=2, help="joint LM iterations timed")
    ap.add_argument("--subject-iterations", type=int, default=1,
                    help="model-fixed LM iterations timed (0: skip)")
    ap.add_argument("--compare", type=int, default=120, help="S of the threaded vs Dask comparison")
    ap.add_argument("--rounds", type=int, default=2, help="threaded/Dask alternations at --compare")
    ap.add_argument("--cache", default=str(Path.home() / ".cache" / "handstudio-bench"))
    a = ap.parse_args(argv)
    Ss = sorted({int(x) for x in a.subjects.split(",")} | {a.compare})
    Ws = sorted({int(x) for x in a.workers.split(",")} | {2})
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    template = load_template()
    compile_training_kernels()
    print(f"== benchmark train_scale: S {Ss}, W {Ws}, {a.frames} frames x {a.points} points, "
          f"K = {a.K}; load {load_report()['loadavg']} on {cores} CPUs ==")
    subjects_all, thetas_all = load_data(max(Ss), a.frames, a.points, Path(a.cache))
    runs, compare = [], {"threaded": [], "dask": []}
    for S in Ss:
        subjects, thetas = subjects_all[:S], thetas_all[:S]
        rounds = a.rounds if S == a.compare else 1
        for _ in range(rounds):
            r = run_threaded(template, subjects, thetas, a)
            runs.append(r)
            print(f"S={S} threaded: {r['joint_s_per_iter']:.2f} s/iter joint, "
                  f"{r.get('subject_s_per_iter', float('nan')):.2f} s/iter per-subject, "
                  f"peak {r['peak_mib']:.0f} MiB, load {r['load']}", flush=True)
            if S == a.compare:
                compare["threaded"].append(r)
            for W in (Ws if _ == 0 else [2]):
                r = run_dask(template, subjects, thetas, W, a)
                runs.append(r)
                print(f"S={S} W={W}: {r['joint_s_per_iter']:.2f} s/iter joint "
                      f"(busiest worker {r['worker_busy_s_per_iter']:.2f} s), "
                      f"{r.get('subject_s_per_iter', float('nan')):.2f} s/iter per-subject, "
                      f"workers {[round(m) for m in r['worker_peak_mib']]} MiB, driver "
                      f"{r['driver_peak_mib']:.0f} MiB, {r['bytes_per_pcg_iteration'] / 1e6:.2f} "
                      f"MB per PCG iteration, load {r['load']}", flush=True)
                if S == a.compare and W == 2:
                    compare["dask"].append(r)
    thr = min(compare["threaded"], key=lambda r: r["joint_s_per_iter"])
    dk = min(compare["dask"], key=lambda r: r["joint_s_per_iter"])
    cmp = {"S": a.compare, "W": 2,
           "threaded_s_per_iter": [r["joint_s_per_iter"] for r in compare["threaded"]],
           "dask_s_per_iter": [r["joint_s_per_iter"] for r in compare["dask"]],
           "ratio_dask_over_threaded": dk["joint_s_per_iter"] / thr["joint_s_per_iter"],
           "subject_stage_ratio": (dk.get("subject_s_per_iter") or np.nan) /
                                  (thr.get("subject_s_per_iter") or np.nan),
           "threaded_peak_mib": thr["peak_mib"], "dask_worker_peak_mib": dk["worker_peak_mib"],
           "memory_ratio_worker_over_single": max(dk["worker_peak_mib"]) / thr["peak_mib"],
           "energy_rel_diff": abs(dk["E"] - thr["E"]) / thr["E"]}
    cmp["goal_time_met"] = bool(cmp["ratio_dask_over_threaded"] <= 1.3)
    print(f"S={a.compare}: Dask on 2 workers {cmp['ratio_dask_over_threaded']:.2f}x the threaded "
          f"trainer's time per iteration; worker peak {cmp['memory_ratio_worker_over_single']:.2f}x "
          f"the single-process peak; energies differ by {cmp['energy_rel_diff']:.1e} relative")
    proj = projection(runs, a.frames, a.points, a.K, cores, template)
    if "joint_s_per_iter" in proj:
        print(f"projection, 1,000 subjects on 16 workers: {proj['joint_s_per_iter']:.1f} s per "
              f"joint LM iteration, worker peak {proj['worker_peak_gib']:.1f} GiB (one process: "
              f"{proj['single_process_peak_gib']:.0f} GiB), Algorithm 1 <= "
              f"{proj['algorithm1_hours_upper_bound']:.1f} h")
    emit({"benchmark": "train_scale", "frames": a.frames, "points": a.points, "K": a.K,
          "cores": cores, "load_end": load_report(), "runs": runs, "compare": cmp,
          "projection_1000_subjects_16_workers": proj})


if __name__ == "__main__":
    main()
