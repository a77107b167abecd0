"""Per-gesture pose finding on labelled synthetic gestures (issue 25 item 4): the automatic
initialisation + fit, beside the older `--init thorough` search in the same run.

    python -m benchmarks.gestures [--frames 20] [--kind 2.5d|3d] [--noise 1.5] [--points 1000]
                                  [--subjects 5] [--thorough-frames 4] [--clutter] [--seed 0]
                                  [--gestures all]

Frames: for each gesture of engine.data.gestures.GESTURES (open, fist, pinch, grip around a
held cylinder, point, thumbs-up, crossed) --frames frames, frame i of subject i % --subjects
(engine.data.synth.make_subject, the paper's group mix, seed --seed), posed by
engine.data.gestures.gesture_pose. 2.5D: engine.data.gestures.render_gesture in a Kinect v2
with --noise mm at 1 m (engine.data.synth.sensor_noise: depth noise growing with z^2, flying
pixels, a wall); the held object's pixels are removed from the depth image by their label
(segmented away; with --clutter they stay), and the frame is what the depth pipeline makes
of the image, as for a real frame or a `handstudio synth` dataset (engine.data.depth.
depth_to_frame: flying-pixel removal, auto segmentation, subsampling to --points, normals
from the depth). 3D: engine.data.synth.sample_3d with isotropic noise of --noise mm.

Each frame is fitted with the subject's TRUE shape (its K = 1 model) by
engine.fit.subject.fit_subject(init="auto"): auto_search "fast" (engine.fit.fast_init) on
every frame and "thorough" (engine.fit.auto_init.search_initial_pose, ~7 s a frame) on the
first --thorough-frames of each gesture. Per frame: the pose error RMSE (the noise-free true
points of the hand, S(u_true; P(theta_true)), to the closest point of the fitted surface,
engine.fit.closest; the noise does not enter it), the fit's own MAE (every observed point),
the mean joint error (mm) against the true pose, and the init and fit times. A pose is FOUND
when its pose error RMSE is under 2 mm.

Per gesture and search: found share, median and mean pose RMSE, median joint error, median
init / fit / total seconds. Goal (issue 25): every gesture found in >= 95 % of noisy 2.5D
frames. One core (pinned); the load average is printed before and after. Prints one JSON
line at the end.
"""
import argparse  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from benchmarks._common import emit, header, load_report, pin_one_core  # first: thread env
from benchmarks._fitdata import joint_error_mm  # noqa: E402

FOUND_MM = 2.0
GOAL_SHARE = 0.95


def gesture_frames(gestures, n_frames: int, kind: str, noise_mm: float, n_points: int,
                   n_subjects: int, seed: int, clutter: bool = False):
    """[(gesture, i, true model, true theta, Frame, clean true points (Q, 3))]."""
    from handstudio.engine.data import synth
    from handstudio.engine.data.camera import camera_preset
    from handstudio.engine.data.depth import DepthOptions, depth_to_frame
    from handstudio.engine.data.frame import Frame
    from handstudio.engine.data.gestures import LABELS, gesture_pose, render_gesture
    from handstudio.engine.model.kinematics import pose_vertices
    from handstudio.engine.model.template import load_template
    from handstudio.engine.surface.loop import surface_for

    tpl = load_template("right")
    groups = synth.group_assignment(n_subjects)
    subjects = [synth.make_subject(tpl, seed, s, g)[1] for s, g in enumerate(groups)]
    cam = camera_preset("kinect2")
    surf = surface_for(tpl)
    out = []
    for gi, g in enumerate(gestures):
        for i in range(n_frames):
            model = subjects[i % n_subjects]
            rng = np.random.default_rng([seed, 77, gi, i])
            theta, objects = gesture_pose(model, g, rng)
            P = pose_vertices(model, theta)
            if kind == "3d":
                o = synth.sample_3d(model, theta, n_points, rng)
                clean = o["points"]
                pts = clean + noise_mm * 1e-3 * rng.standard_normal(clean.shape)
                fr = Frame(points=pts, normals=o["normals"], source=f"{g} {i} (3D)")
            else:
                r = render_gesture(model, theta, cam, objects, noise_mm, rng)
                on = r.face >= 0
                clean = surf.evaluate(r.face[on], r.bary[on], P).points
                depth = r.depth.copy()
                if not clutter:         # the held object segmented away by its label
                    depth[r.label == LABELS["object"]] = 0.0
                fr = depth_to_frame(depth, cam, DepthOptions(max_points=n_points,
                                                             rng_seed=int(rng.integers(1 << 30))),
                                    source=f"{g} {i} (2.5D)")
            out.append((g, i, model, theta, fr, clean))
    return out


def pose_rmse_mm(model, theta, beta, clean) -> float:
    """RMS distance (mm) of the clean true points to the fitted surface (closest point)."""
    from handstudio.engine.fit.closest import closest_points
    from handstudio.engine.model.kinematics import pose_vertices
    from handstudio.engine.surface.loop import surface_for

    surf = surface_for(model)
    d = closest_points(surf, pose_vertices(model, theta, beta), clean)[2]
    return float(1e3 * np.sqrt(np.mean(d ** 2)))


def run(frames, search: str, per_gesture: int | None, label: str) -> list:
    from handstudio.engine.fit.subject import fit_subject

    rows = []
    for g, i, model, theta, fr, clean in frames:
        if per_gesture is not None and i >= per_gesture:
            continue
        c0, t0 = time.process_time(), time.perf_counter()
        res = fit_subject(model, [fr], init="auto", auto_search=search, score_truth=False)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        r = res.report
        rmse = pose_rmse_mm(model, res.thetas[0], res.beta, clean)
        row = {"gesture": g, "i": i, "points": fr.n_points, "pose_rmse_mm": round(rmse, 3),
               "found": bool(rmse < FOUND_MM), "mae_mm": round(r["mae_mm"], 3),
               "joint_err_mm": round(joint_error_mm(model, res.thetas[0], res.beta, model,
                                                    theta), 2),
               "init_s": round(r["init_seconds"], 3),
               "fit_s": round(r["seconds"] - r["init_seconds"], 3), "total_s": round(wall, 3),
               "cpu_s": round(cpu, 3)}
        rows.append(row)
        print(f"  [{label}] {g} {i}: pose RMSE {row['pose_rmse_mm']} mm "
              f"({'found' if row['found'] else 'MISSED'}), joints {row['joint_err_mm']} mm, "
              f"MAE {row['mae_mm']} mm, init {row['init_s']} s + fit {row['fit_s']} s",
              flush=True)
    return rows


def summary(rows: list, gestures) -> dict:
    out = {}
    for g in gestures:
        part = [r for r in rows if r["gesture"] == g]
        if not part:
            continue
        med = lambda k: round(statistics.median(r[k] for r in part), 3)  # noqa: E731
        out[g] = {"frames": len(part), "found": sum(r["found"] for r in part),
                  "found_share": round(sum(r["found"] for r in part) / len(part), 3),
                  "median_pose_rmse_mm": med("pose_rmse_mm"),
                  "mean_pose_rmse_mm": round(statistics.mean(r["pose_rmse_mm"] for r in part), 3),
                  "median_joint_err_mm": med("joint_err_mm"), "median_init_s": med("init_s"),
                  "median_fit_s": med("fit_s"), "median_total_s": med("total_s"),
                  "median_cpu_s": med("cpu_s")}
    return out


def main(argv=None):
    from handstudio.engine.data.gestures import GESTURES

    ap = argparse.ArgumentParser(prog="python -m benchmarks.gestures")
    ap.add_argument("--frames", type=int, default=20, help="frames per gesture")
    ap.add_argument("--kind", choices=("2.5d", "3d"), default="2.5d")
    ap.add_argument("--noise", type=float, default=1.5, help="mm (2.5D: at 1 m)")
    ap.add_argument("--points", type=int, default=1000)
    ap.add_argument("--subjects", type=int, default=5)
    ap.add_argument("--thorough-frames", type=int, default=4,
                    help="frames per gesture also fitted with --init thorough (0: none)")
    ap.add_argument("--clutter", action="store_true",
                    help="keep the held object's pixels in the frame")
    ap.add_argument("--gestures", default="all")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    gestures = GESTURES if args.gestures == "all" else tuple(args.gestures.split(","))
    pin = pin_one_core()
    header("gestures", pin)
    load0 = load_report()
    from handstudio.engine.fit.kernel_warmup import compile_kernels

    compile_kernels()
    frames = gesture_frames(gestures, args.frames, args.kind, args.noise, args.points,
                            args.subjects, args.seed, args.clutter)
    print(f"{len(frames)} frames: {args.frames} per gesture, {args.kind}, noise {args.noise} mm,"
          f" {args.subjects} subjects, true shapes; object {'kept as clutter' if args.clutter else 'segmented away'}")
    fast = run(frames, "fast", None, "fast")
    thorough = (run(frames, "thorough", args.thorough_frames, "thorough")
                if args.thorough_frames > 0 else [])
    sf, st = summary(fast, gestures), summary(thorough, gestures)
    # the fast search on the same frames as the thorough one, for a like-for-like row
    same = summary([r for r in fast if r["i"] < args.thorough_frames], gestures)
    for g in gestures:
        a = sf.get(g)
        line = (f"{g:10s} fast: found {a['found']}/{a['frames']} ({100 * a['found_share']:.0f} %), "
                f"pose RMSE median {a['median_pose_rmse_mm']} mm, joints {a['median_joint_err_mm']}"
                f" mm, init {a['median_init_s']} s + fit {a['median_fit_s']} s")
        if g in st:
            b = st[g]
            line += (f" | thorough: found {b['found']}/{b['frames']} (fast on the same "
                     f"{same[g]['found']}/{same[g]['frames']}), pose RMSE median "
                     f"{b['median_pose_rmse_mm']} mm, init {b['median_init_s']} s")
        print(line)
    goal = all(v["found_share"] >= GOAL_SHARE for v in sf.values())
    load1 = load_report()
    print(f"goal (every gesture found in >= {100 * GOAL_SHARE:.0f} % of frames): "
          f"{'met' if goal else 'NOT met'}; load average after: {load1['loadavg']}")
    emit({"benchmark": "gestures", "kind": args.kind, "noise_mm": args.noise,
          "points": args.points, "frames_per_gesture": args.frames, "subjects": args.subjects,
          "clutter": bool(args.clutter), "seed": args.seed, "found_mm": FOUND_MM,
          "pinned_cpu": pin["pinned_cpu"], "loadavg_before": load0["loadavg"],
          "loadavg_after": load1["loadavg"], "fast": sf, "thorough": st,
          "fast_on_thorough_frames": same, "goal_found_share": GOAL_SHARE,
          "goal_met": bool(goal), "rows_fast": fast, "rows_thorough": thorough})


if __name__ == "__main__":
    main()
