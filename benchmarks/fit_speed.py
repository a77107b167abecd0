"""Fit speed: one frame of about 1,000 points, converged (issue 4, "Measured").

    python -m benchmarks.fit_speed [--points 1000] [--poses 5] [--repeat 3] [--seed 0] [--no-real]

Model: the template (K = 1; the solver is what is measured);
options: engine.fit.subject.default_options (wrist DOFs fixed) with each schedule of
engine.fit.schedules.FIT_SCHEDULES "fast" and "paper", the default one ("fast") first, the paper's LocalOpt(4) Cauchy
then LocalOpt(4) Geman-McClure with NonLinear(25) next. Per schedule:
  rough      2.5D synthetic frames (engine.data.synth.render_depth of a synthetic 'man' subject,
             Kinect v2, --poses gestures, subsampled to --points): Personalizer.fit from the
             true pose with the wrist folded into the global pose, every joint angle reset to
             0, the hand turned by 10 deg about a random axis through its centroid and moved
             by 1.5 cm; beta default. Wall time of fit() (includes its first discrete
             update), iterations, final RMSE, mean joint-position error vs the truth.
  perturbed  the same with the joint angles kept, each off by N(0, 10 deg) (a hand-set pose).
  rough+search, perturbed+search
             the same starts through fit_subject(init=start, search_articulation=True):
             engine.fit.auto_init.articulation_search (from the start's global pose:
             articulation presets, each rigidly re-aligned by ICP, and per-finger flexion
             moves, short fits on a subsample, its default time budget) then the fit; wall
             time includes the search (search and fit).
  auto       fit_subject(init="auto"): automatic initialisation (engine.fit.fast_init) + the
             fit; init and total. With the default schedule also today's initialisation
             beside it in the same run (auto_search="thorough":
             engine.fit.auto_init.search_initial_pose), with the same number of runs
             (--repeat - 1, at least 1; the best kept) as the new one.
  real       the eight SR305 frames (examples/ and the held-out benchmarks/data/
             sr305-unseen; depth pipeline, auto segmentation, DepthOptions(max_points=
             --points)) with fit_subject(init="auto"), and today's beside it as for auto
             (the same number of runs each).
Goal (issue 4: "one frame ... beta and theta from a rough initialisation: converged in
under 0.5 s"): from the "rough" start, what the tool runs for one (rough+search: the
articulation search, then the fit, timed together) with the default schedule, converged in
under 0.5 s (median over poses of the best of --repeat runs) and every fit found the pose
(final RMSE under 2 mm; a fast fit into a wrong local minimum is not a fit) - goal_met
(goal_met_time: the time alone). The plain fit from the same start (no search: "rough")
is goal_met_plain_rough; goal_met_perturbed / goal_met_with_auto_init /
goal_met_perturbed_search: the same from the other starts (auto, +search: the
initialisation counted in the time).

One core (pinned) and one thread per pool; the load average is printed before and after.
Prints one JSON line at the end.
"""
import argparse  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402
from dataclasses import replace  # noqa: E402

import numpy as np  # noqa: E402

from benchmarks._common import emit, header, load_report, pin_one_core  # first: thread env
from benchmarks._fitdata import (  # noqa: E402
    joint_error_mm,
    perturbed_init,
    real_frames,
    rough_init,
    synthetic_frame,
    synthetic_subject,
    true_pose,
)
from handstudio.engine.fit.personalize import Personalizer  # noqa: E402
from handstudio.engine.fit.result import error_stats  # noqa: E402
from handstudio.engine.fit.subject import default_options, fit_subject  # noqa: E402
from handstudio.engine.model.template import load_template  # noqa: E402  (the template, K = 1: what these measure is the solver)

GOAL_S = 0.5
ACC_MM = 2.0     # a fit "found the pose" when its RMSE is under this (noise-free frames; the
                 # template's best fit to the subject's true shape is ~0.4-0.7 mm RMSE)
GESTURES = ("open", "relaxed", "pinch", "point", "fist")


def _schedules():
    from handstudio.engine.fit.schedules import FIT_SCHEDULES
    return {name: FIT_SCHEDULES[name] for name in ("paper", "fast")}


def _name_of(schedule, schedules):
    for k, v in schedules.items():
        if tuple(v) == tuple(schedule):
            return k
    return "custom"


def run_init(model, opts, frames, thetas, true_model, init, repeat, label):
    """Personalizer.fit from a rough ("rough") or hand-set-like ("perturbed") start."""
    pz = Personalizer(model, opts)
    rows = []
    for i, (fr, th_true) in enumerate(zip(frames, thetas)):
        if init == "rough":
            th0 = rough_init(model, th_true, 10.0, 0.015, seed=100 + i)
        else:
            th0 = perturbed_init(model, th_true, 10.0, 10.0, 0.015, seed=100 + i)
        times, rep = [], None
        for _ in range(repeat):
            t = time.perf_counter()
            rep = pz.fit([fr], th0, None)
            times.append(time.perf_counter() - t)
        st = error_stats(rep.distances)
        best, med = min(times), statistics.median(times)
        row = {"gesture": GESTURES[i % len(GESTURES)], "points": fr.n_points,
               "best_s": round(best, 3), "median_s": round(med, 3),
               "iterations": rep.iterations, "reason": rep.reason, "converged": rep.converged,
               "ms_per_iteration": round(1e3 * best / max(rep.iterations, 1), 2),
               "rmse_mm": round(st["rmse_mm"], 3), "mae_mm": round(st["mae_mm"], 3),
               "joint_err_mm": round(joint_error_mm(model, rep.state.thetas[0], rep.state.beta,
                                                    true_model, th_true), 2),
               "beta": [round(float(b), 4) for b in rep.state.beta]}
        rows.append(row)
        print(f"  [{label}] {init} init, {row['gesture']} ({fr.n_points} pts): best {best:.3f} s, "
              f"median {med:.3f} s, {rep.iterations} it ({row['ms_per_iteration']} ms/it), "
              f"{rep.reason}; RMSE {row['rmse_mm']} mm, joints {row['joint_err_mm']} mm, "
              f"beta {row['beta']}")
    return rows


def _start(model, init, th_true, i):
    if init == "rough":
        return rough_init(model, th_true, 10.0, 0.015, seed=100 + i)
    return perturbed_init(model, th_true, 10.0, 10.0, 0.015, seed=100 + i)


def run_search(model, opts, frames, thetas, true_model, init, repeat, label):
    """fit_subject(init=start, search_articulation=True): the articulation search from the
    "rough" / "perturbed" start, then the fit; timed together."""
    rows = []
    for i, (fr, th_true) in enumerate(zip(frames, thetas)):
        th0 = _start(model, init, th_true, i)
        tot, ini, res = [], [], None
        for _ in range(repeat):
            t = time.perf_counter()
            res = fit_subject(model, [fr], init=th0, options=opts, search_articulation=True,
                              score_truth=False)
            tot.append(time.perf_counter() - t)
            ini.append(res.report["init_seconds"])
        r = res.report
        j = int(np.argmin(tot))
        row = {"gesture": GESTURES[i % len(GESTURES)], "points": fr.n_points,
               "best_s": round(tot[j], 3), "median_s": round(statistics.median(tot), 3),
               "search_s": round(ini[j], 3), "fit_s": round(tot[j] - ini[j], 3),
               "iterations": r["iterations"], "reason": r["stopped"], "converged": r["converged"],
               "rmse_mm": round(r["rmse_mm"], 3), "mae_mm": round(r["mae_mm"], 3),
               "joint_err_mm": round(joint_error_mm(model, res.thetas[0], res.beta,
                                                    true_model, th_true), 2)}
        rows.append(row)
        print(f"  [{label}] {init}+search, {row['gesture']} ({fr.n_points} pts): best {tot[j]:.3f} s "
              f"= search {ini[j]:.3f} s + fit {tot[j] - ini[j]:.3f} s, {r['iterations']} it, "
              f"{r['stopped']}; RMSE {row['rmse_mm']} mm, joints {row['joint_err_mm']} mm")
    return rows


def run_auto(model, opts, frames, label, repeat, thetas=None, true_model=None,
             search: str = "fast"):
    """fit_subject(init="auto", auto_search=search): automatic initialisation + the fit."""
    rows = []
    for i, fr in enumerate(frames):
        tot, init, res = [], [], None
        for _ in range(repeat):
            t = time.perf_counter()
            res = fit_subject(model, [fr], init="auto", options=opts, auto_search=search,
                              score_truth=False)
            tot.append(time.perf_counter() - t)
            init.append(res.report["init_seconds"])
        r = res.report
        j = int(np.argmin(tot))
        row = {"points": fr.n_points, "source": fr.source.split("/")[-1],
               "best_total_s": round(tot[j], 3),
               "median_total_s": round(statistics.median(tot), 3),
               "init_s": round(init[j], 3), "fit_s": round(tot[j] - init[j], 3),
               "iterations": r["iterations"], "reason": r["stopped"], "converged": r["converged"],
               "rmse_mm": round(r["rmse_mm"], 3), "mae_mm": round(r["mae_mm"], 3),
               "within_5mm": round(r["within_5mm"], 3),
               "beta": [round(float(b), 4) for b in res.beta]}
        if thetas is not None:
            row["gesture"] = GESTURES[i % len(GESTURES)]
            row["joint_err_mm"] = round(joint_error_mm(model, res.thetas[0], res.beta,
                                                       true_model, thetas[i]), 2)
        rows.append(row)
        print(f"  [{label}] {row.get('gesture', 'frame %d' % i)} ({fr.n_points} pts): total "
              f"{tot[j]:.3f} s = init {init[j]:.3f} s + fit {tot[j] - init[j]:.3f} s, "
              f"{r['iterations']} it, {r['stopped']}; RMSE {row['rmse_mm']} mm, MAE "
              f"{row['mae_mm']} mm, within 5 mm {row['within_5mm']}"
              + (f", joints {row['joint_err_mm']} mm" if "joint_err_mm" in row else ""))
    return rows


def _med(rows, key):
    return round(statistics.median(r[key] for r in rows), 3) if rows else None


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--points", type=int, default=1000)
    ap.add_argument("--poses", type=int, default=len(GESTURES))
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-real", action="store_true")
    ap.add_argument("--no-today", action="store_true",
                    help="skip today's initialisation (auto_search='thorough') beside the new")
    args = ap.parse_args(argv)
    pin = pin_one_core()
    header("fit_speed", pin)
    load0 = load_report()
    model = load_template()
    print(f"model: K = {model.K}, {model.n_vertices} control vertices, {model.n_dofs} DOFs")
    _, true_model, _ = synthetic_subject(args.seed, "man")
    thetas = [true_pose(true_model, 1000 * args.seed + i, GESTURES[i % len(GESTURES)])
              for i in range(args.poses)]
    frames = [synthetic_frame(true_model, th, args.points, seed=i) for i, th in enumerate(thetas)]
    rf = [] if args.no_real else real_frames(args.points, unseen=True)
    base = default_options(model)
    schedules = _schedules()
    default_name = _name_of(base.schedule, schedules)
    order = [default_name] + [k for k in schedules if k != default_name]
    # warm up (numba compilation, limit-mesh and sample operators)
    Personalizer(model, base).fit([frames[0]], rough_init(model, thetas[0]), None)
    fit_subject(model, [frames[0]], init="auto", options=base)
    fit_subject(model, [frames[0]], init=rough_init(model, thetas[0]), options=base,
                search_articulation=True, score_truth=False)
    out_sched = {}
    for name in order:
        opts = replace(base, schedule=schedules[name])
        label = f"{name}{' (default)' if name == default_name else ''}"
        print(f"schedule {label}: " + ", ".join(f"LocalOpt({s.repeats}) x NonLinear({s.iterations}) "
                                                 f"{s.kernel}" for s in opts.schedule))
        print(" synthetic 2.5D frames (Kinect v2, subject 'man', fitted with the default model):")
        rough = run_init(model, opts, frames, thetas, true_model, "rough", args.repeat, name)
        pert = run_init(model, opts, frames, thetas, true_model, "perturbed", args.repeat, name)
        rsearch = run_search(model, opts, frames, thetas, true_model, "rough", args.repeat, name)
        psearch = run_search(model, opts, frames, thetas, true_model, "perturbed", args.repeat,
                             name)
        auto = run_auto(model, opts, frames, name + " auto", max(1, args.repeat - 1), thetas,
                        true_model)
        auto_today, real_today = [], []
        if name == default_name and not args.no_today:
            auto_today = run_auto(model, opts, frames, name + " auto, today's",
                                  max(1, args.repeat - 1), thetas, true_model, search="thorough")
        real = []
        if rf:
            print(f" real SR305 frames ({len(rf)}, auto segmentation, max_points={args.points}):")
            real = run_auto(model, opts, rf, name + " real", max(1, args.repeat - 1))
            if name == default_name and not args.no_today:
                real_today = run_auto(model, opts, rf, name + " real, today's",
                                      max(1, args.repeat - 1), search="thorough")
        out_sched[name] = {
            "rough_median_s": _med(rough, "best_s"), "rough_median_rmse_mm": _med(rough, "rmse_mm"),
            "rough_median_joint_err_mm": _med(rough, "joint_err_mm"),
            "rough_iterations": [r["iterations"] for r in rough],
            "rough_found_pose": sum(r["rmse_mm"] < ACC_MM for r in rough),
            "rough_converged": sum(bool(r["converged"]) for r in rough),
            "perturbed_found_pose": sum(r["rmse_mm"] < ACC_MM for r in pert),
            "auto_found_pose": sum(r["rmse_mm"] < ACC_MM for r in auto),
            "rough_search_median_s": _med(rsearch, "best_s"),
            "rough_search_median_search_s": _med(rsearch, "search_s"),
            "rough_search_median_rmse_mm": _med(rsearch, "rmse_mm"),
            "rough_search_found_pose": sum(r["rmse_mm"] < ACC_MM for r in rsearch),
            "rough_search_converged": sum(bool(r["converged"]) for r in rsearch),
            "perturbed_search_median_s": _med(psearch, "best_s"),
            "perturbed_search_median_rmse_mm": _med(psearch, "rmse_mm"),
            "perturbed_search_found_pose": sum(r["rmse_mm"] < ACC_MM for r in psearch),
            "perturbed_median_s": _med(pert, "best_s"),
            "perturbed_median_rmse_mm": _med(pert, "rmse_mm"),
            "perturbed_median_joint_err_mm": _med(pert, "joint_err_mm"),
            "auto_median_total_s": _med(auto, "best_total_s"), "auto_median_init_s": _med(auto, "init_s"),
            "auto_median_rmse_mm": _med(auto, "rmse_mm"),
            "auto_median_joint_err_mm": _med(auto, "joint_err_mm"),
            "real_median_total_s": _med(real, "best_total_s"), "real_median_fit_s": _med(real, "fit_s"),
            "real_mae_mm": [r["mae_mm"] for r in real], "real_within_5mm": [r["within_5mm"] for r in real],
            "real_median_init_s": _med(real, "init_s"),
            "real_init_over_fit": [round(r["init_s"] / max(r["fit_s"], 1e-9), 2) for r in real],
            "auto_today_found_pose": sum(r["rmse_mm"] < ACC_MM for r in auto_today),
            "auto_today_median_total_s": _med(auto_today, "best_total_s"),
            "auto_today_median_init_s": _med(auto_today, "init_s"),
            "real_today_median_total_s": _med(real_today, "best_total_s"),
            "real_today_median_init_s": _med(real_today, "init_s"),
            "real_today_mae_mm": [r["mae_mm"] for r in real_today],
            "rough": rough, "perturbed": pert, "auto": auto, "real": real,
            "auto_today": auto_today, "real_today": real_today,
            "rough+search": rsearch, "perturbed+search": psearch,
        }
        o = out_sched[name]
        print(f" [{label}] median over poses: rough init {o['rough_median_s']} s (RMSE "
              f"{o['rough_median_rmse_mm']} mm), perturbed {o['perturbed_median_s']} s (RMSE "
              f"{o['perturbed_median_rmse_mm']} mm), rough+search {o['rough_search_median_s']} s "
              f"(RMSE {o['rough_search_median_rmse_mm']} mm), perturbed+search "
              f"{o['perturbed_search_median_s']} s (RMSE {o['perturbed_search_median_rmse_mm']} mm), auto total {o['auto_median_total_s']} s"
              + (f", real total {o['real_median_total_s']} s" if real else ""))
    d = out_sched[default_name]
    n = len(frames)
    plain_met = d["rough_median_s"] < GOAL_S and d["rough_found_pose"] == n
    met_time = d["rough_search_median_s"] < GOAL_S
    met = met_time and d["rough_search_found_pose"] == n
    for name, o in out_sched.items():
        print(f"[{name}] found the pose (RMSE < {ACC_MM} mm): rough {o['rough_found_pose']}/{n}, "
              f"perturbed {o['perturbed_found_pose']}/{n}, auto {o['auto_found_pose']}/{n}, "
              f"rough+search {o['rough_search_found_pose']}/{n}, perturbed+search "
              f"{o['perturbed_search_found_pose']}/{n}; rough "
              f"fits that stopped converged (not at the iteration cap): {o['rough_converged']}/{n}")
    print(f"goal (default schedule '{default_name}', rough start, search + fit, median of "
          f"best-of-{args.repeat}): {d['rough_search_median_s']} s vs < {GOAL_S} s: "
          f"{'met' if met_time else 'NOT met'} on time; found the pose in "
          f"{d['rough_search_found_pose']}/{n} (median RMSE {d['rough_search_median_rmse_mm']} mm): "
          f"goal {'met' if met else 'NOT met'}. The plain fit from the rough start (no search): "
          f"{d['rough_median_s']} s, pose found in {d['rough_found_pose']}/{n}")
    load1 = load_report()
    print(f"load average after: {load1['loadavg']}")
    rows_keys = ("rough", "perturbed", "auto", "real", "rough+search", "perturbed+search",
                 "auto_today", "real_today")
    init_goal = {}
    if d["real"]:
        tot_med = d["real_median_total_s"]
        ratio_med = statistics.median(d["real_init_over_fit"])
        init_goal = {"real_median_total_s": tot_med, "real_median_init_over_fit": ratio_med,
                     "goal_real_total_met": bool(tot_med < 1.0),
                     "goal_init_le_fit_met": bool(ratio_med <= 1.0)}
        msg = (f"issue 14 (default schedule, real frames): init + fit median {tot_med} s "
               f"(goal < 1 s, aim 0.3 s), init / fit median {ratio_med}")
        if d["real_today"]:
            diff = [round(a["mae_mm"] - b["mae_mm"], 3) for a, b in zip(d["real"], d["real_today"])]
            init_goal.update({"real_mae_minus_today_mm": diff,
                              "goal_real_mae_met": bool(max(diff) <= 0.1),
                              "real_speedup_total": round(d["real_today_median_total_s"]
                                                          / max(tot_med, 1e-9), 1)})
            msg += (f"; today's {d['real_today_median_total_s']} s "
                    f"({init_goal['real_speedup_total']}x), MAE new - today's per frame {diff}")
        if d["auto_today"]:
            msg += (f"; synthetic pose found {d['auto_found_pose']}/{n} (today's "
                    f"{d['auto_today_found_pose']}/{n})")
        print(msg)
    summary = {k: {kk: vv for kk, vv in v.items() if kk not in rows_keys}
               for k, v in out_sched.items()}
    emit({
        "benchmark": "fit_speed", "points": args.points, "model_K": model.K,
        "pinned_cpu": pin["pinned_cpu"], "loadavg_before": load0["loadavg"],
        "loadavg_after": load1["loadavg"], "repeat": args.repeat, "gestures": list(GESTURES[:args.poses]),
        "default_schedule": default_name, "goal_s": GOAL_S,
        "rough_median_s": d["rough_median_s"], "rough_median_rmse_mm": d["rough_median_rmse_mm"],
        "ratio_goal_over_rough": round(GOAL_S / d["rough_median_s"], 2),
        "accuracy_mm": ACC_MM, "rough_found_pose": d["rough_found_pose"], "cases": n,
        "goal_met_time": bool(met_time), "goal_met": bool(met),
        "goal_met_plain_rough": bool(plain_met),
        "goal_met_perturbed": bool(d["perturbed_median_s"] < GOAL_S and d["perturbed_found_pose"] == n),
        "goal_met_with_auto_init": bool(d["auto_median_total_s"] < GOAL_S and d["auto_found_pose"] == n),
        "rough_search_median_s": d["rough_search_median_s"],
        "rough_search_found_pose": d["rough_search_found_pose"],
        "ratio_goal_over_rough_search": round(GOAL_S / d["rough_search_median_s"], 2),
        "goal_met_perturbed_search": bool(d["perturbed_search_median_s"] < GOAL_S
                                          and d["perturbed_search_found_pose"] == n),
        **init_goal, "schedules": summary,
    })


if __name__ == "__main__":
    main()
