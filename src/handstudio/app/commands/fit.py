"""`handstudio fit FRAMES... --out RESULT`: personalise a hand model to one subject's frames.

`handstudio fit DATASET --out RESULTS_DIR [--workers N | --scheduler ADDRESS]`: every
subject of a dataset folder, each as a Dask task (engine.jobs.dataset_fit): a result file per
subject as it finishes, summary.json and summary.csv; Ctrl-C keeps what finished and the
same command fits the rest.
"""
from __future__ import annotations

import json
import sys
import time

MIN_POINTS, MAX_POINTS = 10, 200_000
CLOUD_BUDGET = 5000


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "fit", help="fit the hand model to a subject's frames (poses, shape, correspondences)",
        description="Fit per-frame poses, the subject's shape beta and every point's surface "
                    "correspondence to FRAMES (point clouds, depth images or recording "
                    "folders), with the model held fixed. Writes RESULT (open it with "
                    "`handstudio RESULT`, export it with `handstudio export`). Given a "
                    "dataset folder, fits every subject, each as a task on a Dask cluster, "
                    "into the folder RESULTS_DIR (a result per subject, summary.json, "
                    "summary.csv); run again after an interruption, it fits the rest.")
    p.add_argument("frames", nargs="+",
                   help="point clouds, depth images, recording folders, RealSense recordings "
                        "(.bag, .db3), a subject folder, or a public dataset's sequence (NYU, "
                        "ICVL, MSRA15, HANDS2017; a depth image in a recording folder uses its "
                        "camera.json); or one dataset folder (every subject)")
    p.add_argument("--frames", dest="select", metavar="SEL",
                   help="which frames of each recording: START:STOP:STEP (e.g. 0:300:10, ::10) "
                        "or indices 1,5,9 (default: all)")
    p.add_argument("--every", type=int, metavar="N", help="every Nth frame of each recording (= --frames ::N)")
    p.add_argument("--format", help="read FRAMES as this public dataset format (nyu, icvl, msra, "
                                    "bighand); default: recognised from the files")
    p.add_argument("--model", help="model file (default: the shipped model, else the template)")
    p.add_argument("--left", action="store_true", help="the data is of a left hand (mirror the model)")
    p.add_argument("--init", default="auto",
                   help="'auto' (automatic initialisation, coarse to fine; default), 'thorough' "
                        "(the older multi-hypothesis search, every hypothesis with its own "
                        "short fit: ~30x slower) or a pose file (.json with 'theta': list of D "
                        "or F x D numbers, or .npy)")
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
    p.add_argument("--cloud-units", choices=("m", "mm", "cm", "auto"), default="m",
                   help="the unit of point-cloud files' coordinates (default m; auto: mm when "
                        "they reach beyond 5 m)")
    p.add_argument("--nyu-center", choices=("matlab", "python"), default="matlab",
                   help="NYU's principal point: matlab = (319, 239), the dataset's own scripts "
                        "(default); python = (320, 240), as deep-prior-pp, V2V-PoseNet and A2J "
                        "read it (for joint errors comparable with theirs)")
    p.add_argument("--points", type=int, default=1000,
                   help=f"points per depth frame (default 1000, {MIN_POINTS}..{MAX_POINTS})")
    p.add_argument("--cloud-points", type=int, default=CLOUD_BUDGET, metavar="N",
                   help=f"point clouds with more points are subsampled to N (default "
                        f"{CLOUD_BUDGET}; said on stderr and in the report)")
    p.add_argument("--no-side-check", action="store_true",
                   help="skip the left/right check (a quick fit of the mirrored hand to one "
                        "frame, about a second; made when the fit's RMSE is above 1.5 mm)")

    p.add_argument("--out", required=True,
                   help="result file to write (.npz); for a dataset, the results folder")
    p.add_argument("--workers", type=int, default=None, metavar="N",
                   help="dataset: worker processes of the local Dask cluster (default 2, one "
                        "thread each; at most one per core)")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="dataset: a Dask scheduler to use instead (e.g. tcp://host:8786; its "
                        "workers need HandStudio installed, not the data)")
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
    """The --init pose file's poses for `model` (engine.formats.pose_file), joint angles beyond
    the model's limits brought to them (said on stderr)."""
    from handstudio.engine.formats.pose_file import clamp_to_limits
    from handstudio.engine.formats.pose_file import load_pose_file as load

    th, moved = clamp_to_limits(load(path, model.n_dofs, model.dof_names), model)
    if moved:
        print(f"note: {path}: {moved} joint angle(s) beyond the model's limits were brought "
              f"to them", file=sys.stderr)
    return th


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


class ProgressBar:
    """`progress(step, total, info)` drawn as one rewritten line on a terminal stream: a
    bar over the current phase (the initialisation, then the fit) and
    app.progress_text.describe(info); each phase ends its own line."""

    def __init__(self, stream, enabled: bool = True, width: int = 30):
        self.stream, self.enabled, self.width = stream, enabled, width
        self.phase = None
        self.last = 0

    def __call__(self, step, total, info) -> None:
        if not self.enabled:
            return
        from handstudio.app.progress_text import describe

        phase = info.get("phase", "fitting")
        if self.phase is not None and phase != self.phase:
            print(file=self.stream)
        self.phase = phase
        frac = min(step / max(total, 1), 1.0) if total else 0.0
        text = f"[{'#' * int(self.width * frac):<{self.width}}] {describe(info)}"
        print("\r" + text.ljust(self.last), end="", file=self.stream, flush=True)
        self.last = len(text)

    def close(self) -> None:
        if self.enabled and self.phase is not None:
            print(file=self.stream, flush=True)
        self.phase = None


def _start_compilation():
    """When numba's cache lacks the fit's kernels (a fresh install): start compiling them
    on two processes (engine.fit.kernel_warmup.Compilation) and return (it, the start time), else
    None."""
    from handstudio.engine.fit.kernel_warmup import Compilation, kernels_cached

    if kernels_cached() is not False:
        return None
    return Compilation(), time.perf_counter()


def _finish_compilation(compiling, say) -> None:
    """Say that the kernels are compiled now, finish `compiling` (_start_compilation's;
    None: nothing to do) and say how long it took."""
    if compiling is None:
        return
    job, t_cold = compiling
    say("handstudio: compiling the numerical kernels (the first run after an install; "
        "they are cached for the next ones)...")
    job.finish()
    say(f"handstudio: kernels compiled in {time.perf_counter() - t_cold:.0f} s")


def run(args) -> int:
    from handstudio.app.commands import check_finite
    from handstudio.engine.core.errors import HandStudioError
    from handstudio.engine.data.depth import DepthOptions
    from handstudio.engine.data.frame import limit_points
    from handstudio.engine.data.inputs import load_frames
    from handstudio.engine.fit.plausibility import SIDE_CHECK_ABOVE_MM, assess_fit
    from handstudio.engine.formats.recording import is_dataset_folder

    check_finite(args, ("depth_unit",), positive=("depth_unit",))
    if len(args.frames) == 1 and is_dataset_folder(args.frames[0]):
        return run_dataset(args)
    if args.workers is not None or args.scheduler is not None:
        raise HandStudioError("--workers and --scheduler are for a dataset folder (every "
                              "subject on a Dask cluster); one subject is fitted here")
    from handstudio.engine.fit.result import save_result
    from handstudio.engine.fit.schedules import fit_schedule
    from handstudio.engine.fit.subject import default_options, fit_subject, init_threads
    from handstudio.engine.model.hand_model import load_model
    from handstudio.engine.model.store import default_model
    from handstudio.engine.model.template import mirror_model

    model = load_model(args.model) if args.model else default_model()
    if args.left and model.side == "right":
        model = mirror_model(model)
    automatic = args.init in ("auto", "thorough")
    if args.search and automatic:
        raise HandStudioError("--search refines a pose file's articulation: give --init POSE_FILE "
                              "(the automatic initialisation already searches)")
    if not MIN_POINTS <= args.points <= MAX_POINTS:
        raise HandStudioError(f"--points must be {MIN_POINTS}..{MAX_POINTS}, got {args.points}")
    if not MIN_POINTS <= args.cloud_points <= MAX_POINTS:
        raise HandStudioError(f"--cloud-points must be {MIN_POINTS}..{MAX_POINTS}, got {args.cloud_points}")
    _check_outputs(args)
    cam = _camera(args)
    say = (lambda text: None) if args.quiet else (lambda text: print(text, file=sys.stderr,
                                                                      flush=True))
    from handstudio.engine.formats.sequence import parse_frame_selection
    if args.every is not None and args.select:
        raise HandStudioError("give either --frames or --every, not both")
    if args.every is not None and args.every < 1:
        raise HandStudioError(f"--every must be at least 1, got {args.every}")
    select = slice(None, None, args.every) if args.every else parse_frame_selection(args.select)
    init = "auto" if automatic else load_pose_file(args.init, model)   # a bad one fails first
    # a fresh install compiles the kernels on two processes; the child starts now, while
    # this process reads the input (and compiles the depth pipeline's kernels for it)
    compiling = _start_compilation()
    try:
        frames = load_frames(args.frames, cam, DepthOptions(max_points=args.points),
                             select=select, format=args.format, units=args.cloud_units,
                             nyu_center=args.nyu_center)
        frames, notes = limit_points(frames, args.cloud_points)
    except BaseException:
        if compiling is not None:
            compiling[0].cancel()
        raise
    for note in notes:
        print(f"note: {note}", file=sys.stderr)
    _finish_compilation(compiling, say)   # said after the input is read: bad input fails first
    if not isinstance(init, str) and init.ndim == 2 and len(init) != len(frames):
        raise HandStudioError(f"{args.init}: has {len(init)} poses for {len(frames)} frames "
                              f"(give one pose, or one per frame)")
    label = (None if args.init == "auto" else "auto (thorough)" if args.init == "thorough"
             else f"file:{args.init}" + ("+search" if args.search else ""))
    bar = ProgressBar(sys.stderr, enabled=not args.quiet)
    options = default_options(model, schedule=fit_schedule(args.schedule))
    res = fit_subject(model, frames, init=init, options=options, progress=bar,
                      init_label=label, search_articulation=args.search,
                      auto_search="thorough" if args.init == "thorough" else "fast",
                      init_threads=init_threads())
    bar.close()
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


def run_dataset(args) -> int:
    """`handstudio fit DATASET --out RESULTS_DIR`: every subject on Dask
    (engine.jobs.dataset_fit)."""
    from handstudio.app.commands import cancel_on_sigint
    from handstudio.engine.core.atomic_file import check_writable
    from handstudio.engine.core.cancel import Cancelled, CancelToken
    from handstudio.engine.core.errors import HandStudioError
    from handstudio.engine.jobs.dataset_fit import SUMMARY_JSON, fit_dataset
    from handstudio.engine.model.hand_model import load_model
    from handstudio.engine.model.store import default_model
    from handstudio.engine.model.template import mirror_model

    dataset = args.frames[0]
    for flag, given in (("--init", args.init != "auto"), ("--search", args.search),
                        ("--camera", args.camera), ("--intrinsics", args.intrinsics),
                        ("--depth-unit", args.depth_unit), ("--report", args.report),
                        ("--cloud-units", args.cloud_units != "m"),
                        ("--nyu-center", args.nyu_center != "matlab")):
        if given:
            why = ("the summary is RESULTS_DIR/summary.json" if flag == "--report" else
                   "every recording carries its camera.json" if flag in
                   ("--camera", "--intrinsics", "--depth-unit", "--cloud-units",
                    "--nyu-center") else
                   "every subject starts from the automatic alignment")
            raise HandStudioError(f"{flag} is not for a dataset folder ({why})")
    if args.workers is not None and args.scheduler is not None:
        raise HandStudioError("give either --workers (a local cluster) or --scheduler, not both")
    if args.workers is not None and args.workers < 1:
        raise HandStudioError(f"--workers must be at least 1, got {args.workers}")
    if not MIN_POINTS <= args.points <= MAX_POINTS:
        raise HandStudioError(f"--points must be {MIN_POINTS}..{MAX_POINTS}, got {args.points}")
    out = check_writable(args.out, folder=True)
    if out.suffix.lower() == ".npz":
        raise HandStudioError(f"{out}: a dataset's results are a folder (one result file per "
                              f"subject and a summary); give a folder name")
    model = load_model(args.model) if args.model else default_model()
    if args.left and model.side == "right":
        model = mirror_model(model)
    cancel = CancelToken()

    def progress(step, total, info):
        if args.quiet:
            return
        bar = "#" * int(30 * step / max(total, 1))
        what = (f"rmse {info['rmse_mm']:.2f} mm, {info['seconds']:.0f} s"
                if info["status"] == "done" else
                "done before" if info["status"] == "resumed" else f"FAILED: {info.get('error')}")
        print(f"\r[{bar:<30}] {step}/{total} subjects  {info['subject']}: {what:<40}",
              end="\n" if info["status"] == "failed" or step == total else "",
              file=sys.stderr, flush=True)

    try:
        with cancel_on_sigint(cancel, "stopping: the subjects that finished are kept"):
            summary = fit_dataset(dataset, out, model=model, schedule=args.schedule,
                                  points=args.points, scheduler=args.scheduler,
                                  workers=args.workers or 2, progress=progress, cancel=cancel,
                                  notice=lambda text: print(f"note: {text}", file=sys.stderr,
                                                            flush=True))
    except Cancelled:
        from handstudio.engine.jobs.dataset_fit import read_summary
        done = (read_summary(out) or {}).get("done", 0)
        print(f"\ninterrupted: {done} subject(s) done, kept in {out}; run the same command "
              f"again to fit the rest", file=sys.stderr)
        return 130
    resumed = sum(bool(r.get("resumed")) for r in summary["subjects"])
    pooled = summary["pooled"]["rmse_mm"]
    print(f"fitted {summary['done']} of {summary['total']} subjects"
          + (f" ({resumed} from an earlier run)" if resumed else "")
          + (f", pooled rmse {pooled:.2f} mm" if pooled is not None else "")
          + f", {summary['seconds']:.0f} s -> {out / SUMMARY_JSON}")
    for r in summary["subjects"]:
        for w in r.get("warnings") or []:
            print(f"  {r['subject']}: {w}")
    failed = [r for r in summary["subjects"] if r["status"] == "failed"]
    if failed:
        raise HandStudioError(f"{len(failed)} of {summary['total']} subjects failed (see "
                              f"{out / SUMMARY_JSON}); {failed[0]['subject']}: "
                              f"{failed[0]['error']}")
    return 0
