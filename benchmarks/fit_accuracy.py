"""Accuracy of fitting a subject (issue 4, "Accuracy"), measured in one run.

1. Noise-free synthetic 2.5D frames (engine.data.synth, a virtual Kinect v2), each fitted with
   its subject's TRUE shape as a K = 1 model, from the automatic initialisation: the
   pooled RMSE of the data points to the fitted surface (goal < 0.5 mm: the solver finds
   the pose), per-frame figures and the ground-truth scores.
2. The eight real SR305 frames (examples/sr305-right-open-hand and the held-out
   benchmarks/data/sr305-unseen) fitted with the shipped model: MAE (goal <= 4 mm) and
   the fraction of segmented hand points within 5 mm (goal >= 75 %); a Fig. 5-style
   picture of each fit is written when --pictures DIR is given (needs a display or Xvfb).

--init thorough runs both with the older automatic initialisation (auto_init.
search_initial_pose) instead of the default (fast_init).

    python -m benchmarks.fit_accuracy [--subjects 5] [--frames 3] [--seed 1] [--pictures DIR]
                                      [--init auto|thorough]

Prints one line per frame and, last, one JSON object.
"""
from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def synthetic(n_subjects: int, n_frames: int, seed: int, search: str = "fast") -> dict:
    from handstudio.engine.data.depth import DepthOptions
    from handstudio.engine.data.synth import generate_dataset
    from handstudio.engine.fit.subject import fit_subject
    from handstudio.engine.formats.recording import read_recording
    from handstudio.engine.model.hand_model import load_model

    rows, dists = [], []
    with tempfile.TemporaryDirectory() as tmp:
        generate_dataset(tmp, n_subjects, n_frames, kind="2.5d", noise_mm=0.0, seed=seed,
                         write_true_models=True)
        for s in range(n_subjects):
            sub = Path(tmp) / f"subject-{s:03d}"
            model = load_model(sub / "true_model.npz")
            rec = read_recording(sub / "recording")
            for i in range(len(rec)):
                fr = rec.frame(i, DepthOptions(max_points=1000))
                t0 = time.perf_counter()
                res = fit_subject(model, [fr], auto_search=search)
                r = res.report
                gt = r.get("ground_truth", {})
                rows.append({"subject": s, "frame": i, "rmse_mm": r["rmse_mm"],
                             "mae_mm": r["mae_mm"], "seconds": time.perf_counter() - t0,
                             "init_seconds": r["init_seconds"],
                             "gt_surface_rmse_mm": gt.get("surface_rmse_mm"),
                             "gt_mesh_rmse_mm": gt.get("mesh_rmse_mm"),
                             "gt_joint_mae_deg": gt.get("joint_mae_deg")})
                dists.append(res.distances[0])
                print(f"synthetic subject {s} frame {i}: rmse {r['rmse_mm']:.3f} mm "
                      f"(ground truth: surface {gt.get('surface_rmse_mm', float('nan')):.3f} mm, "
                      f"mesh {gt.get('mesh_rmse_mm', float('nan')):.2f} mm, "
                      f"joints {gt.get('joint_mae_deg', float('nan')):.1f} deg) "
                      f"{rows[-1]['seconds']:.1f} s", flush=True)
    d = np.concatenate(dists) * 1000
    per = np.array([r["rmse_mm"] for r in rows])
    return {"frames": len(rows), "pooled_rmse_mm": float(np.sqrt(np.mean(d ** 2))),
            "median_frame_rmse_mm": float(np.median(per)),
            "frames_under_0_5mm": int(np.sum(per < 0.5)),
            "mean_seconds_per_frame": float(np.mean([r["seconds"] for r in rows])),
            "goal_rmse_mm": 0.5, "goal_met": bool(np.sqrt(np.mean(d ** 2)) < 0.5),
            "per_frame": rows}


def real(pictures: str | None, search: str = "fast") -> dict:
    from handstudio.engine.data.camera import camera_preset
    from handstudio.engine.data.depth import DepthOptions
    from handstudio.engine.data.inputs import load_frames
    from handstudio.engine.fit.subject import fit_subject
    from handstudio.engine.model.store import default_model

    model = default_model()
    rows = []
    sets = (("example", ROOT / "examples" / "sr305-right-open-hand"),
            ("unseen", ROOT / "benchmarks" / "data" / "sr305-unseen"))
    pngs = sorted(((label, p) for label, d in sets for p in d.glob("*.png")),
                  key=lambda x: int(x[1].stem))
    for label, png in pngs:
        fr = load_frames([png], camera_preset("sr305"), DepthOptions(max_points=1000))
        res = fit_subject(model, fr, auto_search=search)
        r = res.report
        rows.append({"frame": png.name, "set": label, "mae_mm": r["mae_mm"],
                     "rmse_mm": r["rmse_mm"], "within_5mm": r["within_5mm"],
                     "seconds": r["seconds"], "init_seconds": r["init_seconds"]})
        print(f"real {label} {png.name}: mae {r['mae_mm']:.2f} mm, within 5 mm "
              f"{100 * r['within_5mm']:.1f} %, {r['seconds']:.1f} s (init "
              f"{r['init_seconds']:.1f} s)", flush=True)
        if pictures:
            picture(res, Path(pictures) / f"fit-{png.stem}.png")
    mae = max(r["mae_mm"] for r in rows)
    w5 = min(r["within_5mm"] for r in rows)
    return {"frames": len(rows), "worst_mae_mm": mae, "worst_within_5mm": w5,
            "mean_mae_mm": float(np.mean([r["mae_mm"] for r in rows])),
            "goal_mae_mm": 4.0, "goal_within_5mm": 0.75,
            "goal_met": bool(mae <= 4.0 and w5 >= 0.75), "per_frame": rows,
            "model_K": model.K}


def picture(res, out: Path) -> None:
    """Fig. 5: data points (green), their correspondences (blue), the fitted surface."""
    import pyvista as pv

    from handstudio.engine.model.kinematics import pose_vertices
    from handstudio.engine.surface.loop import surface_for

    m = res.model
    surf = surface_for(m)
    P = pose_vertices(m, res.thetas[0], res.beta)
    X, F = surf.limit_mesh(P, 3)
    S = surf.evaluate(res.faces[0], res.barys[0], P).points
    pts = res.points[0]
    pl = pv.Plotter(off_screen=True, window_size=(900, 700))
    pl.add_mesh(pv.PolyData(X, np.hstack([np.full((len(F), 1), 3), F]).ravel()),
                color=(0.93, 0.76, 0.65), smooth_shading=True, opacity=0.85)
    pl.add_points(pts, color=(0.1, 0.7, 0.2), point_size=5, render_points_as_spheres=True)
    pl.add_points(S, color=(0.1, 0.3, 0.9), point_size=3, render_points_as_spheres=True)
    n = len(pts)
    seg = pv.PolyData(np.vstack([pts, S]),
                      lines=np.hstack([np.full((n, 1), 2), np.arange(n)[:, None],
                                       n + np.arange(n)[:, None]]).ravel())
    pl.add_mesh(seg, color=(0.2, 0.2, 0.8), line_width=1)
    pl.add_text(f"MAE {res.report['mae_mm']:.2f} mm, {100 * res.report['within_5mm']:.0f}% "
                f"within 5 mm", font_size=10)
    pl.camera_position = [(0, 0, 0), tuple(pts.mean(0)), (0, -1, 0)]
    out.parent.mkdir(parents=True, exist_ok=True)
    pl.screenshot(str(out))
    pl.close()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.fit_accuracy")
    ap.add_argument("--subjects", type=int, default=5)
    ap.add_argument("--frames", type=int, default=3)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--pictures", help="write Fig. 5-style PNGs of the real fits here")
    ap.add_argument("--init", choices=("auto", "thorough"), default="auto",
                    help="the automatic initialisation: fast_init (auto) or the older search")
    args = ap.parse_args(argv)
    search = "thorough" if args.init == "thorough" else "fast"
    t0 = time.perf_counter()
    out = {"benchmark": "fit_accuracy", "init": args.init, "loadavg": os.getloadavg()}
    out["synthetic_2_5d_true_shape"] = synthetic(args.subjects, args.frames, args.seed, search)
    out["real_sr305"] = real(args.pictures, search)
    out["seconds"] = time.perf_counter() - t0
    out["loadavg_after"] = os.getloadavg()
    out["goal_met"] = bool(out["synthetic_2_5d_true_shape"]["goal_met"]
                           and out["real_sr305"]["goal_met"])
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
