"""`handstudio eval-joints DATASET --format F --out REPORT`: joint error against a dataset's
annotations (engine.evaluate.joints).

    handstudio eval-joints DATASET [--format nyu|icvl|msra|bighand] --out REPORT
                           [--model MODEL] [--shape free|fixed] [--frames 0:300:10]
                           [--points N] [--chunk C] [--schedule fast] [--left]
                           [--scheduler ADDRESS] [--workers N] [--nyu-center matlab|python]
                           [--quiet]

REPORT is a folder: report.json (mean error per joint and overall, the fraction of frames
whose worst joint is within X mm for X = 0..80), joint_errors.npz, joint_errors.png, and
units/: every chunk's fit as it finishes, so an interrupted run continues when the same
command is run again.
"""
from __future__ import annotations

import sys


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "eval-joints", help="joint error of the fitted hand against a dataset's annotations",
        description="Fit the model to the frames of a public dataset (NYU, ICVL, MSRA15, "
                    "HANDS2017/BigHand; recognised from its layout or given by --format), place "
                    "the fitted hand's joints in the datasets' common 21-point layout (fingertips "
                    "on the skin) and report the mean 3D joint error per joint and overall, and "
                    "the fraction of frames whose worst joint is within X mm (X = 0..80), as "
                    "JSON and a PNG. Chunks of frames are fitted on the Dask cluster `handstudio "
                    "eval` uses (a local one by default).")
    p.add_argument("dataset", help="dataset file or folder (e.g. MSRA's P3, NYU's test/)")
    p.add_argument("--format", help="nyu, icvl, msra (msra15) or bighand (hands2017); default: "
                                    "recognised from the files")
    p.add_argument("--out", required=True, metavar="REPORT", help="report folder to write")
    p.add_argument("--model", help="model file (default: the shipped model, else the template)")
    p.add_argument("--shape", choices=("free", "fixed"), default="free",
                   help="free: fit a shape per chunk (default); fixed: keep the model's own shape "
                        "(e.g. a subject's true model)")
    p.add_argument("--left", action="store_true", help="the data is of a left hand (mirror the model)")
    p.add_argument("--frames", metavar="SEL",
                   help="frames of each sequence: START:STOP:STEP (e.g. 0:300:10, ::10) or 1,5,9")
    p.add_argument("--points", type=int, default=1000, help="points per depth frame (default 1000)")
    p.add_argument("--chunk", type=int, default=8, help="consecutive frames fitted together (default 8)")
    from handstudio.engine.fit.schedules import DEFAULT_FIT, FIT_SCHEDULES
    p.add_argument("--schedule", default=DEFAULT_FIT, choices=list(FIT_SCHEDULES),
                   help=f"fit schedule (default {DEFAULT_FIT})")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="Dask scheduler (e.g. tcp://host:8786); default: a local cluster")
    p.add_argument("--workers", type=int, default=2,
                   help="local worker processes (default 2; at most one per core)")
    p.add_argument("--nyu-center", choices=("matlab", "python"), default="matlab",
                   help="NYU's principal point: matlab = (319, 239), the dataset's own scripts "
                        "(default); python = (320, 240), as deep-prior-pp, V2V-PoseNet and A2J "
                        "read it (joint errors comparable with their published numbers)")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    p.set_defaults(run=run)


def run(args) -> int:
    from pathlib import Path

    from handstudio.app.commands import cancel_on_sigint
    from handstudio.engine.core.atomic_file import check_outputs
    from handstudio.engine.core.cancel import Cancelled, CancelToken
    from handstudio.engine.core.errors import HandStudioError
    from handstudio.engine.core.folder_lock import folder_lock
    from handstudio.engine.evaluate.joints import (
        ARRAYS,
        FIGURE,
        KIND,
        JointEvalOptions,
        save_joint_evaluation,
    )
    from handstudio.engine.evaluate.protocol import check_report_folder
    from handstudio.engine.jobs.evaluation import UNITS
    from handstudio.engine.jobs.joint_evaluation import evaluate_joints
    from handstudio.engine.formats.datasets import open_dataset
    from handstudio.engine.formats.sequence import parse_frame_selection
    from handstudio.engine.model.hand_model import load_model
    from handstudio.engine.model.store import default_model
    from handstudio.engine.model.template import mirror_model

    for name, v, lo in (("--points", args.points, 10), ("--chunk", args.chunk, 1),
                        ("--workers", args.workers, 1)):
        if v < lo:
            raise HandStudioError(f"{name} must be at least {lo}, got {v}")
    check_outputs([(args.out, {"folder": True, "label": "--out"})],
                  [args.dataset, args.model])                  # before any frame is read
    check_report_folder(args.out, KIND, names=[FIGURE, ARRAYS])
    select = parse_frame_selection(args.frames)
    seqs = open_dataset(args.dataset, args.format, select=select, nyu_center=args.nyu_center)
    model = load_model(args.model) if args.model else default_model()
    if args.left and model.side == "right":
        model = mirror_model(model)
    options = JointEvalOptions(points=args.points, schedule=args.schedule, shape=args.shape,
                               chunk=args.chunk, n_workers=args.workers)
    cancel = CancelToken()

    def progress(step, total, info):
        if not args.quiet:
            print(f"[{step:>4}/{total}] {info['seconds']:7.1f} s  {info['task']}", file=sys.stderr,
                  flush=True)

    def notice(text):
        print(f"note: {text}", file=sys.stderr, flush=True)

    try:
        with folder_lock(args.out, "handstudio eval-joints") as lock, \
                cancel_on_sigint(cancel, "stopping"):
            if lock.note:
                notice(lock.note)
            ev = evaluate_joints(seqs, model, options, scheduler=args.scheduler, progress=progress,
                                 cancel=cancel, dataset=str(args.dataset), out=args.out,
                                 notice=notice)
            paths = save_joint_evaluation(ev, args.out)
    except Cancelled:
        print(f"evaluation cancelled: the chunks fitted are kept in {Path(args.out) / UNITS}; "
              f"run the same command again to continue", file=sys.stderr)
        return 130
    r = ev.report
    curve = dict(zip(r["frames_within"]["thresholds_mm"], r["frames_within"]["fraction"]))
    print(f"{r['frames']} frames ({r['format']}, {len(r['joints_scored'])} joints scored): mean joint "
          f"error {r['mean_mm']:.2f} mm (median {r['median_mm']:.2f}), worst joint per frame "
          f"{r['worst_joint_mean_mm']:.2f} mm; frames with every joint within 20/40/80 mm: "
          + "/".join(f"{100 * curve[t]:.0f}%" for t in (20.0, 40.0, 80.0)) + f" -> {paths['report']}")
    fingers = ", ".join(f"{k} {v:.2f}" for k, v in r["per_finger_mm"].items() if v is not None)
    print(f"  per finger (mm): {fingers}")
    print(f"  figure: {paths['figure']}")
    return 0
