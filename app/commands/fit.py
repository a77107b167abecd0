"""`handstudio fit FRAMES... --out RESULT`: personalise a hand model to one subject's frames."""
from __future__ import annotations

import json
import sys

MIN_POINTS, MAX_POINTS = 10, 200_000
CLOUD_BUDGET = 5000


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "fit", help="fit the hand model to a subject's frames (poses, shape, correspondences)",
        description="Fit per-frame poses, the subject's shape beta and every point's surface "
                    "correspondence to FRAMES (point clouds, depth images or recording "
                    "folders), with the model held fixed. Writes RESULT (open it with "
                    "`handstudio RESULT`, export it with `handstudio export`).")
    p.add_argument("frames", nargs="+",
                   help="point clouds, depth images, recording folders, RealSense recordings "
                        "(.bag, .db3), a subject folder, or a public dataset's sequence (NYU, "
                        "ICVL, MSRA15, HANDS2017; a depth image in a recording folder uses its "
                        "camera.json)")
    p.add_argument("--frames", dest="select", metavar="SEL",
                   help="which frames of each recording: START:STOP:STEP (e.g. 0:300:10, ::10) "
                        "or indices 1,5,9 (default: all)")
    p.add_argument("--every", type=int, metavar="N", help="every Nth frame of each recording (= --frames ::N)")
    p.add_argument("--format", help="read FRAMES as this public dataset format (nyu, icvl, msra, "
                                    "bighand); default: recognised from the files")
    p.add_argument("--model", help="model file (default: the shipped model, else the template)")
    p.add_argument("--left", action="store_true", help="the data is of a left hand (mirror the model)")
    p.add_argument("--init", default="auto",
                   help="'auto' (global alignment search, default) or a pose file (.json with "
                        "'theta': list of D or F x D numbers, or .npy)")
    p.add_argument("--search", action="store_true",
                   help="with a pose file: first search each frame's finger articulation around "
                        "the given global pose (presets, each rigidly re-aligned, and per-finger "
                        "flexion, ~0.25 s a frame; for rough, hand-set starts)")
    from handstudio.engine.fit.schedules import DEFAULT_FIT, FIT_SCHEDULES
    p.add_argument("--schedule", default=DEFAULT_FIT, choices=list(FIT_SCHEDULES),
                   help=f"fit schedule (engine.fit.schedules; default {DEFAULT_FIT}; the "
                        f"window's default is 'standard')")
    p.add_argument("--camera", help="camera preset for depth images (kinect2, sr305, ...)")
    p.add_argument("--intrinsics", help="fx,fy,cx,cy for depth images (with --depth-unit)")
    p.add_argument("--depth-unit", type=float, help="millimetres per depth count (1 for Kinect v2)")
    p.add_argument("--points", type=int, default=1000,
                   help=f"points per depth frame (default 1000, {MIN_POINTS}..{MAX_POINTS})")
    p.add_argument("--cloud-points", type=int, default=CLOUD_BUDGET, metavar="N",
                   help=f"point clouds with more points are subsampled to N (default "
                        f"{CLOUD_BUDGET}; said on stderr and in the report)")
    p.add_argument("--no-side-check", action="store_true",
                   help="skip the left/right check (a quick fit of the mirrored hand to one "
                        "frame, 5-25 s; made when the fit's RMSE is above 1.5 mm)")

    p.add_argument("--out", required=True, help="result file to write (.npz)")
    p.add_argument("--report", help="also write a JSON report here")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    p.set_defaults(run=run)


def _camera(args, width=None, height=None):
    from handstudio.engine.core.errors import HandStudioError
    from handstudio.engine.data.camera import camera_preset, parse_intrinsics

    if args.camera and args.intrinsics:
        raise HandStudioError("give either --camera or --intrinsics, not both")
    if args.camera:
        cam = camera_preset(args.camera)
        if args.depth_unit:
            from dataclasses import replace
            cam = replace(cam, depth_unit_m=args.depth_unit * 1e-3)
        return cam
    if args.intrinsics:
        if not args.depth_unit:
            raise HandStudioError("--intrinsics needs --depth-unit (millimetres per count)")
        return parse_intrinsics(args.intrinsics, depth_unit_m=args.depth_unit * 1e-3)
    return None


def load_pose_file(path, model):
    """The --init pose file's poses for `model` (engine.fit.pose_file)."""
    from handstudio.engine.fit.pose_file import load_pose_file as load

    return load(path, model.n_dofs)


def _check_outputs(args) -> None:
    """--out (a .npz; missing folders are made) and --report, before any frame is loaded:
    writable, and none of the command's inputs (frames, --model, --init)."""
    from pathlib import Path

    from handstudio.engine.core.atomic_file import check_outputs
    from handstudio.engine.core.errors import HandStudioError

    out = Path(args.out)
    if args.report and Path(args.report).resolve() == out.resolve():
        raise HandStudioError(f"{args.report}: --report and --out name the same file")
    inputs = list(args.frames) + [args.model, None if args.init == "auto" else args.init]
    check_outputs([(args.out, {"make_parents": True, "label": "--out"}),
                   (args.report, {"label": "--report"})], inputs)
    if out.suffix.lower() != ".npz":
        raise HandStudioError(f"{out}: a fit result is a .npz file (for a mesh or a glTF hand, "
                              f"fit to RESULT.npz, then: handstudio export RESULT.npz --out "
                              f"{out.name})")


def run(args) -> int:
    from handstudio.engine.core.errors import HandStudioError
    from handstudio.engine.data.depth import DepthOptions
    from handstudio.engine.data.frame import limit_points
    from handstudio.engine.data.inputs import load_frames
    from handstudio.engine.fit.plausibility import SIDE_CHECK_ABOVE_MM, assess_fit
    from handstudio.engine.fit.result import save_result
    from handstudio.engine.fit.schedules import fit_schedule
    from handstudio.engine.fit.subject import default_options, fit_subject
    from handstudio.engine.model.store import default_model, load_any_model
    from handstudio.engine.model.template import mirror_model

    model = load_any_model(args.model) if args.model else default_model()
    if args.left and model.side == "right":
        model = mirror_model(model)
    if args.search and args.init == "auto":
        raise HandStudioError("--search refines a pose file's articulation: give --init POSE_FILE "
                              "(the automatic initialisation already searches)")
    if not MIN_POINTS <= args.points <= MAX_POINTS:
        raise HandStudioError(f"--points must be {MIN_POINTS}..{MAX_POINTS}, got {args.points}")
    if not MIN_POINTS <= args.cloud_points <= MAX_POINTS:
        raise HandStudioError(f"--cloud-points must be {MIN_POINTS}..{MAX_POINTS}, got {args.cloud_points}")
    _check_outputs(args)
    cam = _camera(args)
    from handstudio.engine.data.inputs import parse_frame_selection
    if args.every is not None and args.select:
        raise HandStudioError("give either --frames or --every, not both")
    if args.every is not None and args.every < 1:
        raise HandStudioError(f"--every must be at least 1, got {args.every}")
    select = slice(None, None, args.every) if args.every else parse_frame_selection(args.select)
    frames = load_frames(args.frames, cam, DepthOptions(max_points=args.points), select=select,
                         format=args.format)
    frames, notes = limit_points(frames, args.cloud_points)
    for note in notes:
        print(f"note: {note}", file=sys.stderr)
    init = "auto" if args.init == "auto" else load_pose_file(args.init, model)
    if not isinstance(init, str) and init.ndim == 2 and len(init) != len(frames):
        raise HandStudioError(f"{args.init}: has {len(init)} poses for {len(frames)} frames "
                              f"(give one pose, or one per frame)")
    label = None if args.init == "auto" else f"file:{args.init}" + ("+search" if args.search else "")

    def progress(step, total, info):
        if not args.quiet:
            frac = min(step / max(total, 1), 1.0)
            bar = "#" * int(30 * frac)
            print(f"\r[{bar:<30}] it {step:4d}  E={info['energy']:.4e}  {info['stage']}",
                  end="", file=sys.stderr, flush=True)

    options = default_options(model, schedule=fit_schedule(args.schedule))
    res = fit_subject(model, frames, init=init, options=options, progress=progress,
                      init_label=label, search_articulation=args.search)
    if not args.quiet:
        print(file=sys.stderr)
    r = res.report
    if not args.quiet and not args.no_side_check and r["rmse_mm"] > SIDE_CHECK_ABOVE_MM:
        print("checking the other side (a quick fit of the mirrored hand)...", file=sys.stderr)
    warnings = assess_fit(model, frames, res, options, side=not args.no_side_check)
    if notes:
        r["notes"] = notes
    save_result(res, args.out)
    print(f"fitted {len(frames)} frame(s), {r['n_points']} points: rmse {r['rmse_mm']:.2f} mm, "
          f"mae {r['mae_mm']:.2f} mm, within 5 mm {100 * r['within_5mm']:.1f}%, "
          f"beta {['%.3f' % b for b in r['beta']]}, {r['iterations']} iterations, "
          f"{r['seconds']:.1f} s ({r['stopped']}; init {r['init']}) -> {args.out}")
    gt = r.get("ground_truth")
    if gt:
        print(f"ground truth ({gt['frames_scored']} frame(s)): surface rmse {gt['surface_rmse_mm']:.2f} mm, "
              f"whole-hand mesh rmse {gt['mesh_rmse_mm']:.2f} mm, joint error {gt['joint_mae_deg']:.1f} deg")
    for w in warnings:
        print(f"warning: {w['message']}; likely cause: {w['cause']}", file=sys.stderr)
    if args.report:
        from handstudio.engine.core.atomic_file import atomic_write_bytes
        atomic_write_bytes(args.report, json.dumps(r, indent=1, sort_keys=True, default=float).encode())
    return 0
