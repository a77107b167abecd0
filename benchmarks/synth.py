"""Synthetic data generation speed (engine.data.synth).

    python -m benchmarks.synth [--frames 40]

Measures, per frame on one core: posing + 2.5D rendering (`render_depth`: level-3 limit
mesh, numba z-buffer at 512 x 424, exact S(u) per visible pixel), the same with Kinect-like
noise, and 3D sampling (`sample_3d`, 1500 area-uniform points); plus subject creation
(`make_subject`). Baseline in the same run: a plain-numpy point splat of the level-4 limit
mesh vertices into a z-buffer (np.minimum.at; gives depth only, no correspondences, holes at
grazing angles) for the same poses. Estimated time for 50 subjects x 15 frames (compute
only, no file writes). Prints one JSON line at the end.
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np

from handstudio.engine.data import synth
from handstudio.engine.data.camera import camera_preset
from handstudio.engine.model.kinematics import pose_vertices
from handstudio.engine.model.template import load_template
from handstudio.engine.surface.loop import surface_for


def splat_baseline(model, theta, cam, level=4):
    P = pose_vertices(model, theta)
    A, _, _, _ = surface_for(model).limit_mesh_operator(level)
    X = np.asarray(A @ P)
    uv = np.rint(cam.project(X)).astype(np.int64)
    ok = (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0) & (uv[:, 1] < cam.height)
    depth = np.full(cam.width * cam.height, np.inf)
    np.minimum.at(depth, uv[ok, 1] * cam.width + uv[ok, 0], X[ok, 2])
    return depth.reshape(cam.shape)


def _time(fn, items):
    t = time.perf_counter()
    for it in items:
        fn(it)
    return (time.perf_counter() - t) / len(items)


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=40)
    args = ap.parse_args(argv)
    tpl = load_template()
    cam = camera_preset("kinect2")
    _, model = synth.make_subject(tpl, 0, 0, "man")
    thetas = [synth.sample_pose(model, np.random.default_rng(i)) for i in range(args.frames)]
    # warm up (numba compilation, limit-mesh operators)
    synth.render_depth(model, thetas[0], cam, 1.0, 0)
    synth.sample_3d(model, thetas[0], 1500, 0)
    splat_baseline(model, thetas[0], cam)
    t_pose = _time(lambda i: synth.sample_pose(model, np.random.default_rng(i)), range(args.frames))
    t_25 = _time(lambda th: synth.render_depth(model, th, cam, 0.0, 0), thetas)
    t_25n = _time(lambda th: synth.render_depth(model, th, cam, 1.5, 0), thetas)
    t_3d = _time(lambda th: synth.sample_3d(model, th, 1500, 0), thetas)
    t_base = _time(lambda th: splat_baseline(model, th, cam), thetas)
    t_subj = _time(lambda s: synth.make_subject(tpl, 0, s, "woman"), range(10))
    n_vis = np.mean([len(synth.render_depth(model, th, cam).points) for th in thetas[:10]])
    est = lambda t: 50 * t_subj + 750 * (t_pose + t)  # noqa: E731
    out = {
        "benchmark": "synth", "frames": args.frames,
        "pose_ms": round(1e3 * t_pose, 2), "subject_ms": round(1e3 * t_subj, 2),
        "render_2.5d_ms": round(1e3 * t_25, 2), "render_2.5d_noisy_ms": round(1e3 * t_25n, 2),
        "sample_3d_ms": round(1e3 * t_3d, 2), "visible_points_mean": int(n_vis),
        "baseline_numpy_splat_ms": round(1e3 * t_base, 2),
        "ratio_baseline_over_render_2.5d": round(t_base / t_25, 2),
        "estimate_50x15_2.5d_s": round(est(t_25), 1), "estimate_50x15_3d_s": round(est(t_3d), 1),
    }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
