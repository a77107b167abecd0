"""Closed-hand views against open-hand views of the same hand and sensor: a SYNTHETIC PROXY
for issue 25's goal "real closed-hand views: MAE within 1.5x of open-hand views of the same
hand and sensor, >= 93 % of points within 5 mm". The project has no real closed-hand scans;
this renders a synthetic subject's hand as real frames are seen, so it says how the method
behaves on closed hands of hands like its synthetic ones, not how it does on real ones.

    python -m benchmarks.closed_hands [--views 6] [--subjects 2] [--sensors kinect2,sr305]
                                      [--l-collision L] [--seed 0]

Hands: --subjects synthetic subjects (engine.data.synth.make_subject: a man and a woman of
the paper's mix, their shapes hidden from the fit). Views: per subject and sensor, --views
frames of each of open, fist and grip (engine.data.gestures.gesture_pose; "grip": the held
cylinder segmented away by its label, "grip+object": the same views with the cylinder left
in the depth image as clutter, as a real held object is unless a mask removes it), each
with the forearm in view (engine.data.gestures.forearm), rendered by engine.data.gestures.
render_gesture with the sensor's noise (Kinect v2 at 0.6-0.8 m, 1.5 mm at 1 m; SR305 at
0.45-0.6 m, 3 mm at 1 m; both: depth noise growing with z^2, flying pixels, a wall behind),
the SR305's depth quantised to its 0.125 mm unit, and turned into a frame by the depth
pipeline as a real frame is (engine.data.depth.depth_to_frame: flying-pixel removal, auto
segmentation that cuts the forearm, 1,000 points, normals from the depth). Each view is
fitted alone with the shipped model (engine.fit.subject.fit_subject, init "auto"), as
benchmarks.real_init fits the real SR305 frames.

Per sensor and gesture: MAE (every point's distance to the closest point of the fitted
surface) and the share of points within 5 mm, as for real frames (no ground truth used),
and the mean joint error against the true pose; the closed / open MAE ratio. Where the
residuals concentrate: the MAE of the points by the fitted surface region they lie on (the
bone with the largest skin weight at their correspondence: palm, thumb, the fingers'
proximal, middle and distal segments). For the fists also the interpenetration of the
fitted pose (engine.model.spheres: the largest sphere overlap, mm; with --l-collision the
fits use the collision prior, engine.solve.priors.collision_prior). Prints one JSON line.
"""
import argparse  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402
from dataclasses import replace  # noqa: E402

import numpy as np  # noqa: E402

from benchmarks._common import emit, header, load_report, pin_one_core  # first: thread env
from benchmarks._fitdata import joint_error_mm  # noqa: E402

GESTURES = ("open", "fist", "grip", "grip+object")   # grip: the held object segmented away
SENSORS = {"kinect2": ((0.6, 0.8), 1.5), "sr305": ((0.45, 0.6), 3.0)}
GOAL_RATIO = 1.5
GOAL_WITHIN = 0.93


def region_of(model) -> np.ndarray:
    """(B,) region name of every bone: palm, thumb, proximal, middle, distal."""
    out = []
    for n in model.bone_names:
        if n == "wrist" or ("metacarpal" in n and not n.startswith("thumb")):
            out.append("palm")
        elif n.startswith("thumb"):
            out.append("thumb")
        elif "proximal" in n:
            out.append("proximal")
        elif "intermediate" in n:
            out.append("middle")
        else:
            out.append("distal")
    return np.array(out)


def views(n_views: int, n_subjects: int, sensors, seed: int):
    """[(sensor, subject, gesture, k, true model, theta, Frame)]."""
    from handstudio.engine.data import synth
    from handstudio.engine.data.camera import camera_preset
    from handstudio.engine.data.depth import DepthOptions, depth_to_frame
    from handstudio.engine.data.gestures import LABELS, forearm, gesture_pose, render_gesture
    from handstudio.engine.model.template import load_template

    tpl = load_template("right")
    groups = ("man", "woman", "man", "woman")[:n_subjects]
    subjects = [synth.make_subject(tpl, seed, s, g)[1] for s, g in enumerate(groups)]
    out = []
    for sensor in sensors:
        cam = camera_preset(sensor)
        depth_range, noise = SENSORS[sensor]
        for s, model in enumerate(subjects):
            for gi, g in enumerate(GESTURES):
                for k in range(n_views):
                    gesture = g.split("+")[0]
                    gi0 = GESTURES.index(gesture)       # grip and grip+object: the same views
                    rng = np.random.default_rng([seed, 31, s, gi0, k, len(sensor)])
                    theta, objects = gesture_pose(model, gesture, rng, target_depth=depth_range)
                    r = render_gesture(model, theta, cam, list(objects) + [forearm(model, theta)],
                                       noise, rng)
                    depth = r.depth.copy()
                    if g == "grip":                     # the object segmented away
                        depth[r.label == LABELS["object"]] = 0.0
                    if cam.depth_unit_m > 0:
                        depth = np.round(depth / cam.depth_unit_m) * cam.depth_unit_m
                    fr = depth_to_frame(depth, cam, DepthOptions(max_points=1000),
                                        source=f"{sensor} subject {s} {g} {k}")
                    out.append((sensor, s, g, k, model, theta, fr))
    return out


def fit_views(model, vs, options, label):
    from handstudio.engine.fit.subject import fit_subject
    from handstudio.engine.model.kinematics import posed_joints
    from handstudio.engine.model.spheres import collision_spheres

    sph = collision_spheres(model)
    regions = region_of(model)
    rows = []
    for sensor, s, g, k, true_model, theta, fr in vs:
        t0 = time.perf_counter()
        res = fit_subject(model, [fr], options=options, score_truth=False)
        wall = time.perf_counter() - t0
        r = res.report
        d = 1e3 * np.asarray(res.distances[0])
        # the region of each point: the bone with the largest skin weight at its u
        face = np.asarray(res.faces[0])
        w = model.weights[model.faces[face]].sum(axis=1)             # (N, B)
        reg = regions[np.argmax(w, axis=1)]
        pen = sph.penetrations(posed_joints(model, res.thetas[0], res.beta), res.beta)
        row = {"sensor": sensor, "subject": s, "gesture": g, "k": k, "points": fr.n_points,
               "mae_mm": round(float(d.mean()), 3), "within_5mm": round(float((d < 5).mean()), 4),
               "joint_err_mm": round(joint_error_mm(model, res.thetas[0], res.beta, true_model,
                                                    theta), 2),
               "overlap_mm": round(float(max(pen.max(), 0.0)) * 1e3, 2),
               "regions": {q: [float(d[reg == q].sum()), int((reg == q).sum())]
                           for q in ("palm", "thumb", "proximal", "middle", "distal")},
               "at_limits": int(np.sum((res.thetas[0][6:] <= model.theta_min[6:] + 1e-3)
                                       | (res.thetas[0][6:] >= model.theta_max[6:] - 1e-3))),
               "seconds": round(wall, 3)}
        rows.append(row)
        print(f"  [{label}] {sensor} subject {s} {g} {k}: MAE {row['mae_mm']} mm, within 5 mm "
              f"{row['within_5mm']}, joints {row['joint_err_mm']} mm, overlap "
              f"{row['overlap_mm']} mm, {wall:.2f} s", flush=True)
    return rows


def summary(rows, sensors):
    out = {}
    for sensor in sensors:
        part = [r for r in rows if r["sensor"] == sensor]
        per = {}
        for g in GESTURES:
            q = [r for r in part if r["gesture"] == g]
            if not q:
                continue
            reg = {}
            for name in ("palm", "thumb", "proximal", "middle", "distal"):
                tot = sum(r["regions"][name][0] for r in q)
                n = sum(r["regions"][name][1] for r in q)
                reg[name] = round(tot / n, 3) if n else None
            per[g] = {"views": len(q),
                      "mae_mm": round(statistics.mean(r["mae_mm"] for r in q), 3),
                      "within_5mm": round(statistics.mean(r["within_5mm"] for r in q), 4),
                      "joint_err_mm": round(statistics.median(r["joint_err_mm"] for r in q), 2),
                      "overlap_mm_median": round(statistics.median(r["overlap_mm"] for r in q), 2),
                      "overlap_mm_max": round(max(r["overlap_mm"] for r in q), 2),
                      "dofs_at_limits": round(statistics.mean(r["at_limits"] for r in q), 2),
                      "region_mae_mm": reg}
        for g in GESTURES[1:]:
            if g in per and "open" in per:
                per[g]["mae_over_open"] = round(per[g]["mae_mm"] / per["open"]["mae_mm"], 3)
        out[sensor] = per
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m benchmarks.closed_hands")
    ap.add_argument("--views", type=int, default=6, help="views per gesture, subject, sensor")
    ap.add_argument("--subjects", type=int, default=2)
    ap.add_argument("--sensors", default="kinect2,sr305")
    ap.add_argument("--l-collision", type=float, default=None,
                    help="the collision prior's weight (default: the fit's default)")
    ap.add_argument("--l-pose", type=float, default=None,
                    help="the joint-limit prior's weight (default: the fit's default)")
    ap.add_argument("--skin", choices=("model", "template"), default="model",
                    help="template: the shipped model with the template's skin weights "
                         "instead of its learned ones")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    sensors = tuple(args.sensors.split(","))
    pin = pin_one_core()
    header("closed_hands", pin)
    load0 = load_report()
    from handstudio.engine.fit.subject import default_options
    from handstudio.engine.fit.kernel_warmup import compile_kernels
    from handstudio.engine.model.store import default_model

    compile_kernels()
    model = default_model()
    if args.skin == "template":
        from handstudio.engine.model.template import load_template

        model = replace(model, weights=load_template(model.side).weights.copy())
    opts = default_options(model)
    if args.l_collision is not None:
        opts = replace(opts, l_collision=float(args.l_collision))
    if args.l_pose is not None:
        opts = replace(opts, l_pose=float(args.l_pose))
    vs = views(args.views, args.subjects, sensors, args.seed)
    print(f"{len(vs)} synthetic views (a proxy: no real closed-hand scans), shipped model "
          f"K = {model.K}, l_collision {opts.l_collision}")
    rows = fit_views(model, vs, opts, "fit")
    summ = summary(rows, sensors)
    goals = {}
    for sensor, per in summ.items():
        for g in GESTURES[1:]:
            if g in per:
                ok = (per[g]["mae_over_open"] <= GOAL_RATIO
                      and per[g]["within_5mm"] >= GOAL_WITHIN)
                goals[f"{sensor}_{g}"] = bool(ok)
                print(f"{sensor} {g}: MAE {per[g]['mae_mm']} mm vs open {per['open']['mae_mm']} mm"
                      f" ({per[g]['mae_over_open']}x, goal <= {GOAL_RATIO}x), within 5 mm "
                      f"{100 * per[g]['within_5mm']:.1f} % (goal >= {100 * GOAL_WITHIN:.0f} %): "
                      f"{'met' if ok else 'NOT met'}; overlap median {per[g]['overlap_mm_median']}"
                      f" mm; MAE by region {per[g]['region_mae_mm']} (open "
                      f"{per['open']['region_mae_mm']})")
    load1 = load_report()
    print(f"load average after: {load1['loadavg']}")
    emit({"benchmark": "closed_hands", "proxy": "synthetic", "views": args.views,
          "subjects": args.subjects, "sensors": list(sensors), "l_collision": opts.l_collision,
          "l_pose": opts.l_pose, "skin": args.skin,
          "model_K": model.K, "pinned_cpu": pin["pinned_cpu"],
          "loadavg_before": load0["loadavg"], "loadavg_after": load1["loadavg"],
          "summary": summ, "goals_met": goals, "goal_met": bool(goals and all(goals.values())),
          "rows": [{k: v for k, v in r.items() if k != "regions"} for r in rows]})


if __name__ == "__main__":
    main()
