"""Automatic initialisation + fit on real SR305 frames, today's search beside the new one
(issue 14, "What it must show"), in one run.

    python -m benchmarks.real_init [--points 1000] [--repeat 2] [--no-thorough]

Frames: the eight real SR305 depth frames in the repository, examples/
sr305-right-open-hand (30, 70, 110, 150) and benchmarks/data/sr305-unseen (50, 90, 130,
170: held out, never used for tuning), each through the depth pipeline (auto
segmentation, DepthOptions(max_points=--points)), fitted one at a time with the shipped
model by engine.fit.subject.fit_subject(init="auto"): auto_search "fast"
(engine.fit.fast_init) and "thorough" (engine.fit.auto_init.search_initial_pose, today's).
Per frame: the report's init_seconds and the rest of seconds (the LM fit), the wall total,
MAE, RMSE and the fraction of points within 5 mm (to the closest point of the fitted
surface), and how far the lifted correspondences' distances were above those (mean, max),
from the best of --repeat runs of each frame; both searches get the same --repeat runs.

Goals: the initialisation no longer than the fit after it (median over frames of init /
fit <= 1), initialisation + fit under 1 s wall median (aim 0.3 s), MAE no worse than
today's by more than 0.1 mm on any frame. One core (pinned), one thread per pool; the load
average is printed before and after. Prints one JSON line at the end.
"""
import argparse  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402

from benchmarks._common import emit, header, load_report, pin_one_core  # first: thread env
from benchmarks._fitdata import REPO  # noqa: E402

FOLDERS = (("example", REPO / "examples" / "sr305-right-open-hand"),
           ("unseen", REPO / "benchmarks" / "data" / "sr305-unseen"))
GOAL_TOTAL_S = 1.0
AIM_TOTAL_S = 0.3
MAE_SLACK_MM = 0.1


def real_frames(points: int):
    """[(set, name, Frame)] of the eight SR305 frames, in frame-number order."""
    from handstudio.engine.data.camera import camera_preset
    from handstudio.engine.data.depth import DepthOptions
    from handstudio.engine.data.inputs import load_frames

    out = []
    for label, folder in FOLDERS:
        for png in sorted(folder.glob("*.png"), key=lambda p: int(p.stem)):
            fr = load_frames([png], camera_preset("sr305"), DepthOptions(max_points=points))[0]
            out.append((label, png.stem, fr))
    return sorted(out, key=lambda x: int(x[1]))


def run(model, frames, search: str, repeat: int) -> list:
    from handstudio.engine.fit.subject import fit_subject

    rows = []
    for label, name, fr in frames:
        best = None
        for _ in range(repeat):
            t = time.perf_counter()
            res = fit_subject(model, [fr], auto_search=search, score_truth=False)
            wall = time.perf_counter() - t
            if best is None or wall < best[0]:
                best = (wall, res)
        wall, res = best
        r = res.report
        init, fit = r["init_seconds"], r["seconds"] - r["init_seconds"]
        row = {"frame": name, "set": label, "points": fr.n_points, "total_s": round(wall, 3),
               "init_s": round(init, 3), "fit_s": round(fit, 3),
               "init_over_fit": round(init / max(fit, 1e-9), 2),
               "mae_mm": round(r["mae_mm"], 3), "rmse_mm": round(r["rmse_mm"], 3),
               "within_5mm": round(r["within_5mm"], 3),
               # the lifted correspondences' distances above the closest point's (issue 25)
               "lifted_excess_mean_mm": round(r["lifted_excess_mm"]["mean"], 3),
               "lifted_excess_max_mm": round(r["lifted_excess_mm"]["max"], 3),
               "global_update_changed": r["global_update_changed"]}
        rows.append(row)
        print(f"  [{search}] {label} {name}.png ({fr.n_points} pts): total {wall:.3f} s = init "
              f"{init:.3f} s + fit {fit:.3f} s; MAE {row['mae_mm']} mm, RMSE {row['rmse_mm']} "
              f"mm, within 5 mm {row['within_5mm']}; lifted u above the closest point by "
              f"{row['lifted_excess_mean_mm']} mm mean, {row['lifted_excess_max_mm']} mm max",
              flush=True)
    return rows


def summary(rows: list) -> dict:
    med = lambda k: round(statistics.median(r[k] for r in rows), 3)  # noqa: E731
    out = {"median_total_s": med("total_s"), "median_init_s": med("init_s"),
           "median_fit_s": med("fit_s"), "median_init_over_fit": med("init_over_fit"),
           "max_init_over_fit": max(r["init_over_fit"] for r in rows),
           "mean_mae_mm": round(statistics.mean(r["mae_mm"] for r in rows), 3),
           "max_mae_mm": max(r["mae_mm"] for r in rows),
           "mean_lifted_excess_mm": round(statistics.mean(r["lifted_excess_mean_mm"]
                                                          for r in rows), 3),
           "max_lifted_excess_mm": max(r["lifted_excess_max_mm"] for r in rows)}
    for s in ("example", "unseen"):
        part = [r for r in rows if r["set"] == s]
        if part:
            out[f"{s}_mean_mae_mm"] = round(statistics.mean(r["mae_mm"] for r in part), 3)
            out[f"{s}_median_total_s"] = round(statistics.median(r["total_s"] for r in part), 3)
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m benchmarks.real_init")
    ap.add_argument("--points", type=int, default=1000)
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--no-thorough", action="store_true", help="skip today's search")
    args = ap.parse_args(argv)
    pin = pin_one_core()
    header("real_init", pin)
    load0 = load_report()
    from handstudio.engine.fit.kernel_warmup import compile_kernels
    from handstudio.engine.model.store import default_model

    compile_kernels()
    model = default_model()
    frames = real_frames(args.points)
    print(f"{len(frames)} real SR305 frames, shipped model K = {model.K}")
    fast = run(model, frames, "fast", args.repeat)
    thorough = [] if args.no_thorough else run(model, frames, "thorough", args.repeat)
    out = {"benchmark": "real_init", "points": args.points, "repeat": args.repeat,
           "pinned_cpu": pin["pinned_cpu"], "loadavg_before": load0["loadavg"],
           "fast": summary(fast), "frames_fast": fast}
    f = out["fast"]
    goal_ratio = f["median_init_over_fit"] <= 1.0
    goal_total = f["median_total_s"] < GOAL_TOTAL_S
    print(f"fast: median init {f['median_init_s']} s vs fit {f['median_fit_s']} s "
          f"(init / fit median {f['median_init_over_fit']}, max {f['max_init_over_fit']}); "
          f"median total {f['median_total_s']} s (goal < {GOAL_TOTAL_S} s, aim {AIM_TOTAL_S} s)")
    if thorough:
        t = out["thorough"] = summary(thorough)
        out["frames_thorough"] = thorough
        worse = [round(a["mae_mm"] - b["mae_mm"], 3) for a, b in zip(fast, thorough)]
        out["mae_fast_minus_thorough_mm"] = worse
        out["speedup_total"] = round(t["median_total_s"] / f["median_total_s"], 1)
        out["speedup_init"] = round(t["median_init_s"] / max(f["median_init_s"], 1e-9), 1)
        out["goal_mae_met"] = bool(max(worse) <= MAE_SLACK_MM)
        print(f"thorough (today's): median init {t['median_init_s']} s, fit {t['median_fit_s']}"
              f" s, total {t['median_total_s']} s; MAE mean {t['mean_mae_mm']} mm vs fast "
              f"{f['mean_mae_mm']} mm; per frame fast - today's: {worse} mm (goal <= "
              f"{MAE_SLACK_MM}: {'met' if out['goal_mae_met'] else 'NOT met'}); speed-up "
              f"{out['speedup_total']}x total, {out['speedup_init']}x initialisation")
    out["goal_init_le_fit_met"] = bool(goal_ratio)
    out["goal_total_met"] = bool(goal_total)
    load1 = load_report()
    out["loadavg_after"] = load1["loadavg"]
    print(f"load average after: {load1['loadavg']}")
    emit(out)


if __name__ == "__main__":
    main()
