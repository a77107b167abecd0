"""`handstudio synth OUT`: write a synthetic dataset (the paper's datasets i and ii).

    handstudio synth OUT --subjects 50 --frames 15 --kind 3d|2.5d --noise MM --seed S
                     [--points N] [--camera kinect2] [--groups woman:17,man:31,child:2]
                     [--write-true-models] [--depth-format npy|png] [--gestures LIST]
                     [--quiet] [--json]

Layout and ground truth: docs/synthetic-data.md (engine.data.synth.generate_dataset).
"""
from __future__ import annotations

import json
import sys
import time


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "synth", help="write a synthetic dataset of hands with ground truth (3D or 2.5D)",
        description="Draw N distinct hands from a hidden shape space (size, finger lengths and "
                    "widths, palm shape, thumb placement; groups of women, men and children), "
                    "pose each in F varied poses within the joint limits, and write what is "
                    "observed: 3d = area-uniform points over the whole limit surface with "
                    "normals; 2.5d = the depth image a virtual depth camera sees. The output "
                    "is a dataset folder (subjects with recordings, read like real data) plus "
                    "ground truth beside it (docs/synthetic-data.md). Deterministic for a seed.")
    p.add_argument("out", help="output folder (created; existing subject folders are overwritten)")
    p.add_argument("--subjects", type=int, default=50, metavar="N", help="number of subjects (default 50)")
    p.add_argument("--frames", type=int, default=15, metavar="F", help="poses per subject (default 15)")
    p.add_argument("--kind", choices=("3d", "2.5d"), default="3d",
                   help="3d: full point clouds; 2.5d: depth images from one viewpoint (default 3d)")
    p.add_argument("--noise", type=float, default=0.0, metavar="MM",
                   help="2.5d: depth noise std (mm) at 1 m, growing with depth squared, plus flying "
                        "pixels and a wall behind the hand; 3d: isotropic Gaussian std (mm). "
                        "Default 0 (noise-free)")
    p.add_argument("--seed", type=int, default=0, metavar="S", help="random seed (default 0)")
    p.add_argument("--points", type=int, default=None, metavar="N",
                   help="points per frame (3d default 1500; 2.5d default: every visible pixel "
                        "in the ground truth)")
    p.add_argument("--camera", default="kinect2",
                   help="2.5d camera: a preset name or fx,fy,cx,cy[,width,height] (default kinect2)")
    p.add_argument("--groups", default=None, metavar="MIX",
                   help="group mix as weights or counts, e.g. woman:17,man:31,child:2 (the "
                        "paper's mix, the default) or child:1,man:1")
    p.add_argument("--write-true-models", action="store_true",
                   help="also write each subject's true shape as a K = 1 model file (true_model.npz)")
    p.add_argument("--depth-format", choices=("npy", "png"), default="npy",
                   help="2.5d depth frames: npy (float32 camera units, exact) or png (16-bit)")
    p.add_argument("--gestures", default=None, metavar="LIST",
                   help="a labelled gesture set instead of random poses: all, or some of "
                        "open,fist,pinch,grip,point,thumbs-up,crossed; frame f shows the "
                        "(f mod n)-th (grip holds a cylinder, seen in the depth); the labels "
                        "are in the truth files and synth.json")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.set_defaults(run=run)


LIMITS = {"--subjects": ("subjects", 1, 10_000), "--frames": ("frames", 1, 10_000),
          "--points": ("points", 10, 200_000)}


def run(args) -> int:
    from handstudio.engine.core.atomic_file import check_outputs
    from handstudio.engine.core.errors import HandStudioError
    from handstudio.engine.data.camera import parse_intrinsics
    from handstudio.engine.data.synth import generate_dataset

    for flag, (attr, lo, hi) in LIMITS.items():
        v = getattr(args, attr)
        if v is not None and not lo <= v <= hi:
            raise HandStudioError(f"{flag} must be {lo}..{hi}, got {v}")
    if not (0 <= args.noise <= 100):
        raise HandStudioError(f"--noise must be 0..100 mm, got {args.noise:g}")
    if args.subjects * args.frames > 1_000_000:
        raise HandStudioError(f"--subjects x --frames is {args.subjects * args.frames} frames; "
                              "at most 1000000 are written")
    camera = parse_intrinsics(args.camera)
    check_outputs([(args.out, {"folder": True, "label": "output folder"})])
    last = [0.0]

    def progress(step, total, info):
        now = time.monotonic()
        if args.quiet or (now - last[0] < 0.5 and step < total):
            return
        last[0] = now
        print(f"\r[{step}/{total}] {info}   ", end="" if step < total else "\n",
              file=sys.stderr, flush=True)

    summary = generate_dataset(args.out, args.subjects, args.frames, kind=args.kind,
                               noise_mm=args.noise, seed=args.seed, n_points=args.points,
                               camera=camera, groups=args.groups,
                               write_true_models=args.write_true_models,
                               depth_format=args.depth_format, progress=progress,
                               gestures=args.gestures)
    if args.json:
        print(json.dumps(summary, sort_keys=True))
    else:
        counts = {}
        for g in summary["groups"].values():
            counts[g] = counts.get(g, 0) + 1
        mix = ", ".join(f"{n} {g}" for g, n in sorted(counts.items()))
        print(f"wrote {summary['subjects']} subjects x {summary['frames']} frames ({summary['kind']}, "
              f"noise {summary['noise_mm']:g} mm, seed {summary['seed']}; {mix}) to {args.out} "
              f"in {summary['seconds']:.1f} s")
    return 0
