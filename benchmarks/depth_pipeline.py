"""Depth frame -> segmented, subsampled cloud with normals, frames per second.

    python -m benchmarks.depth_pipeline [--seconds 3] [--points 2000]

Input: the four real SR305 frames of examples/sr305-right-open-hand, (a) at their own
640 x 480, (b) re-rendered into a Kinect v2 depth image (512 x 424, mm, the kinect2
preset with its lens distortion) by projecting their back-projected points with a
z-buffer - the geometry a Kinect v2 at the same place would see (hand, forearm, body) -
and (c) re-rendered the same way into a RealSense D435's 848 x 480 depth stream (1 mm
units) and written to a RealSense recording: a .db3 by the SDK's own recorder (through a
software_device) when pyrealsense2 is installed, else a RealSense-Viewer-layout .bag; (c)
is timed from the recording - reading and decoding each frame (engine.formats.realsense_file) through
to the segmented cloud.
The measured pipeline is engine.data.depth.depth_to_frame with default options (automatic
segmentation, 2000 points, normals). Baseline in the same run: the same pipeline with
backend="numpy" (plain numpy edge detection and component statistics, scipy Dijkstra).
Prints one JSON line at the end.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from handstudio.engine.data.camera import Camera, camera_preset
from handstudio.engine.data.depth import DepthOptions, depth_to_frame, depth_to_points
from handstudio.engine.formats.depth_image import load_depth_image

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "sr305-right-open-hand"
NAMES = ["30", "70", "110", "150"]
# a D435's depth stream at 848 x 480 (typical factory intrinsics; 1 mm units)
D435_848 = Camera(848, 480, 424.7, 424.7, 423.6, 239.4, None, 1e-3, "realsense-d435-848x480")


def realsense_recording(depths, cam, folder):
    """The frames as a RealSense recording: (path, how it was written)."""
    from handstudio.engine.data.realsense import SDKRecorder, realsense_available
    from handstudio.engine.data.sources import CallbackSource
    if realsense_available() is None:
        path = Path(folder) / "d435.db3"
        src = CallbackSource(lambda i, t: depths[i] if i < len(depths) else None, cam, 30.0,
                             speed=0, name="benchmark")
        rec = SDKRecorder(path, src)
        src.start()
        src._thread.join(120)
        rec.close()
        return path, "db3 (pyrealsense2 SDK recorder)"
    from handstudio.engine.formats.realsense_file import write_bag
    return write_bag(Path(folder) / "d435.bag", cam, depths), "bag (rosbags, RealSense Viewer layout)"


def rate_from_recording(rec, options, seconds):
    """(frames per wall second, frames per CPU second of this process, ms per frame
    reading + decoding, ms per frame of each frame) reading, decoding and segmenting
    frames from a recording. The CPU-time rate is the one to read on a shared machine."""
    n = len(rec)
    for i in range(n):                              # warm-up
        depth_to_frame(rec.depth(i), rec.camera, options)
    count, t0, c0 = 0, time.perf_counter(), time.process_time()
    t_read = 0.0
    per = np.zeros(n)
    while time.perf_counter() - t0 < seconds or count < 2 * n:
        i = count % n
        t = time.perf_counter()
        z = rec.depth(i)
        t_read += time.perf_counter() - t
        depth_to_frame(z, rec.camera, options)
        per[i] += time.perf_counter() - t
        count += 1
    elapsed, cpu = time.perf_counter() - t0, time.process_time() - c0
    counts = np.array([(count + n - 1 - i) // n for i in range(n)])
    return count / elapsed, count / cpu, 1000.0 * t_read / count, (per / counts * 1000).round(2).tolist()


def rerender(z_src, cam_src, cam_dst):
    """Depth image of the source frame's points as seen by cam_dst at the same pose (z-buffer)."""
    pts = depth_to_points(z_src, cam_src).points
    uv = np.rint(cam_dst.project(pts)).astype(np.int64)
    ok = (uv[:, 0] >= 0) & (uv[:, 0] < cam_dst.width) & (uv[:, 1] >= 0) & (uv[:, 1] < cam_dst.height)
    flat = uv[ok, 1] * cam_dst.width + uv[ok, 0]
    depth = np.full(cam_dst.width * cam_dst.height, np.inf)
    np.minimum.at(depth, flat, pts[ok, 2])
    depth[~np.isfinite(depth)] = 0
    mm = np.rint(depth * 1000.0) / 1000.0          # quantise like the sensor (1 mm)
    return mm.reshape(cam_dst.shape).astype(np.float32)


def extents(p):
    q = p - p.mean(axis=0)
    _, vecs = np.linalg.eigh(q.T @ q)
    t = q @ vecs[:, ::-1]
    return (np.percentile(t, 99.5, axis=0) - np.percentile(t, 0.5, axis=0)).tolist()


def rate(depths, cam, options, seconds):
    for z in depths:                                # warm-up (numba cache load / compile)
        depth_to_frame(z, cam, options)
    n, t0 = 0, time.perf_counter()
    per = np.zeros(len(depths))
    while time.perf_counter() - t0 < seconds or n < 2 * len(depths):
        i = n % len(depths)
        t = time.perf_counter()
        depth_to_frame(depths[i], cam, options)
        per[i] += time.perf_counter() - t
        n += 1
    elapsed = time.perf_counter() - t0
    counts = np.array([(n + len(depths) - 1 - i) // len(depths) for i in range(len(depths))])
    return n / elapsed, (per / counts * 1000).round(2).tolist()


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=3.0, help="timing budget per configuration")
    ap.add_argument("--points", type=int, default=2000, help="point budget")
    args = ap.parse_args(argv)

    sr = camera_preset("sr305")
    k2 = camera_preset("kinect2")
    native = [load_depth_image(EXAMPLE / f"{n}.png", sr) for n in NAMES]
    kinect = [rerender(z, sr, k2) for z in native]
    opts = DepthOptions(max_points=args.points)
    base = opts.with_(backend="numpy")

    seg = {}
    for n, z in zip(NAMES, kinect):
        fr = depth_to_frame(z, k2, opts)
        seg[n] = {"points": fr.n_points, "extent_m": [round(e, 3) for e in extents(fr.points)],
                  "median_depth_m": round(float(np.median(fr.points[:, 2])), 3)}

    fps_k, per_k = rate(kinect, k2, opts, args.seconds)
    fps_kb, per_kb = rate(kinect, k2, base, args.seconds)
    fps_n, per_n = rate(native, sr, opts, args.seconds)
    fps_nb, _ = rate(native, sr, base, args.seconds)
    import tempfile

    from handstudio.engine.formats.realsense_file import read_realsense
    d435 = [rerender(z, sr, D435_848) for z in native]
    with tempfile.TemporaryDirectory() as tmp:
        rec_path, written = realsense_recording(d435, D435_848, tmp)
        rec = read_realsense(rec_path)
        fps_rs, cpu_rs, read_ms, per_rs = rate_from_recording(rec, opts, args.seconds)
        fps_rsb, cpu_rsb, _, _ = rate_from_recording(rec, base, args.seconds)
        seg_rs = {n: depth_to_frame(rec.depth(i), rec.camera, opts).n_points for i, n in enumerate(NAMES)}
    result = {
        "benchmark": "depth_pipeline",
        "input": "4 real SR305 frames; re-rendered to Kinect v2 512x424 and native 640x480",
        "points_budget": args.points,
        "fps_512x424": round(fps_k, 1),
        "ms_per_frame_512x424": per_k,
        "baseline_fps_512x424": round(fps_kb, 1),
        "baseline_ms_per_frame_512x424": per_kb,
        "speedup_512x424": round(fps_k / fps_kb, 2),
        "fps_640x480": round(fps_n, 1),
        "ms_per_frame_640x480": per_n,
        "baseline_fps_640x480": round(fps_nb, 1),
        "speedup_640x480": round(fps_n / fps_nb, 2),
        "fps_realsense_848x480_from_recording": round(fps_rs, 1),
        "cpu_fps_realsense_848x480_from_recording": round(cpu_rs, 1),
        "ms_per_frame_realsense_848x480": per_rs,
        "realsense_read_decode_ms_per_frame": round(read_ms, 2),
        "baseline_fps_realsense_848x480_from_recording": round(fps_rsb, 1),
        "baseline_cpu_fps_realsense_848x480": round(cpu_rsb, 1),
        "speedup_realsense_848x480": round(cpu_rs / cpu_rsb, 2),
        "realsense_recording": written,
        "realsense_points": seg_rs,
        "goal_fps": 60,
        "meets_goal_512x424": bool(fps_k >= 60),
        "meets_goal_realsense_848x480": bool(fps_rs >= 60),
        "meets_goal_realsense_848x480_cpu_time": bool(cpu_rs >= 60),
        "segmentation_512x424": seg,
    }
    print(json.dumps(result))


if __name__ == "__main__":
    main()
