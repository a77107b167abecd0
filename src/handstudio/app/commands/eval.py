"""`handstudio eval DATASET --components 1..5 --out REPORT`: the paper's evaluation (section 5).

    handstudio eval DATASET --components 1..5 --out REPORT [--train-fraction 0.6]
                    [--scheduler ADDRESS] [--workers 2] [--noise-sweep 0,1,2,4]
                    [--points N] [--max-frames F] [--iterations N --repeats R]
                    [--init auto|thorough|rigid] [--seed S] [--real FOLDER ...] [--quiet]

REPORT is a folder: report.json, errors.npz and the figures fig3_error_vs_k.png,
fig4_threshold.png, fig4_noise.png (with --noise-sweep), fig6_beta_scatter.png,
fig7_offsets.png (K >= 2), fig3_error_vs_k_real.png (with --real), and units/: every unit
of the work as it finishes, so an interrupted run continues when the same command is run
again. See docs/evaluation.md; engine.jobs.evaluation does the work.
"""
from __future__ import annotations

import sys


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "eval", help="evaluate the learned model against the PCA baseline (paper section 5)",
        description="Split the dataset's subjects into training and test sets, learn our model "
                    "(Algorithm 1) for every K and the baseline (each training subject "
                    "personalised alone, then PCA), fit every test subject with each model "
                    "held fixed, and write RMSE/MAE vs K (Fig. 3), the error-threshold curves "
                    "(Fig. 4), an optional training-noise sweep (Fig. 4 right), the subjects' "
                    "beta (Fig. 6) and the offset components (Fig. 7). The work runs on a Dask "
                    "cluster: a local one by default. See docs/evaluation.md.")
    p.add_argument("dataset", help="dataset folder (subjects with recordings)")
    p.add_argument("--components", "-K", default="1..5", metavar="KS",
                   help="values of K (the mean counted): a range 1..5 (default) or a list 1,2,3")
    p.add_argument("--out", required=True, metavar="REPORT",
                   help="report folder to write (report.json, errors.npz, PNG figures)")
    p.add_argument("--train-fraction", type=float, default=0.6, metavar="F",
                   help="share of subjects used for training (default 0.6: the paper's 30 of 50)")
    p.add_argument("--seed", type=int, default=0, metavar="S",
                   help="seed of the subject split and point subsampling (default 0)")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="Dask scheduler to use (e.g. tcp://host:8786; its workers need "
                        "HandStudio installed); default: a local cluster")
    p.add_argument("--workers", type=int, default=2, metavar="N",
                   help="worker processes of the local cluster (default 2, one thread each; "
                        "at most one per core)")
    p.add_argument("--noise-sweep", default=None, metavar="MM,...",
                   help="training noise std values in mm for Fig. 4 right, e.g. 0,1,2,4 "
                        "(default: skipped); ours is retrained at K = 4 for each")
    p.add_argument("--noise-K", type=int, default=4, metavar="K",
                   help="K of the noise sweep (default 4, as the paper)")
    p.add_argument("--points", type=int, default=1000, metavar="N",
                   help="at most this many points per frame (default 1000)")
    p.add_argument("--max-frames", type=int, default=None, metavar="F",
                   help="at most this many frames per subject")
    p.add_argument("--iterations", type=int, default=25, metavar="N",
                   help="LM iterations per NonLinear step of training (paper: 25)")
    p.add_argument("--repeats", type=int, default=4, metavar="R",
                   help="LocalOpt repeats per stage of training (paper: 4)")
    p.add_argument("--init", choices=("auto", "thorough", "rigid"), default="auto",
                   help="initial poses: auto = coarse-to-fine search per frame (default, a "
                        "fraction of a second a frame), thorough = the older multi-hypothesis "
                        "search (several seconds a frame), rigid = rigid alignment of the open "
                        "hand only (fast, worse)")
    p.add_argument("--l-offset", type=float, default=None, metavar="W",
                   help="training weight of the offset smoothness terms (14)+(16) "
                        "(default: handstudio train's)")
    p.add_argument("--l-arap", type=float, default=None, metavar="W",
                   help="training weight of the mean-hand ARAP terms (13)+(15) (default: "
                        "handstudio train's)")
    p.add_argument("--real", action="append", default=[], metavar="FOLDER",
                   help="real recordings to test on as well (a recording folder or .bag/.db3 "
                        "file, a subject or dataset folder; repeat for more): fitted with every model, never trained on, "
                        "reported apart (point-to-surface error; no ground truth needed)")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    p.set_defaults(run=run)


def _print_table(components, ours: dict, base: dict) -> None:
    """Rows K: ours' and the baseline's RMSE / MAE, then the baseline at its 90 % K."""
    for K in components:
        o, b = ours[str(K)], base.get(str(K))
        bs = f"{b['rmse_mm']:6.2f} / {b['mae_mm']:5.2f}" if b else "   n/a (too few subjects)"
        print(f"  {K}   {o['rmse_mm']:6.2f} / {o['mae_mm']:5.2f}         {bs}")
    b = base["90%"]
    print(f"  baseline at its 90%-variance K={b['K']}: {b['rmse_mm']:.2f} / {b['mae_mm']:.2f}")


def run(args) -> int:
    from handstudio.app.commands import cancel_on_sigint, check_finite
    from handstudio.engine.core.cancel import Cancelled, CancelToken
    from handstudio.engine.core.errors import HandStudioError
    from handstudio.engine.evaluate.protocol import (
        EvalOptions,
        claims_text,
        parse_components,
        parse_floats,
        save_evaluation,
    )
    from handstudio.engine.jobs.evaluation import evaluate

    components = parse_components(args.components)
    noise = parse_floats(args.noise_sweep)
    for name, v, lo, hi in (("--points", args.points, 10, 200_000),
                            ("--iterations", args.iterations, 1, 10_000),
                            ("--repeats", args.repeats, 1, 1000),
                            ("--workers", args.workers, 1, None),      # capped by the cores
                            ("--noise-K", args.noise_K, 1, 64),
                            ("--max-frames", args.max_frames, 1, 100_000)):
        if v is not None and (v < lo or (hi is not None and v > hi)):
            raise HandStudioError(f"{name} must be {lo}..{hi}, got {v}" if hi is not None else
                                  f"{name} must be at least {lo}, got {v}")
    check_finite(args, ("train_fraction", "l_offset", "l_arap"),
                 nonnegative=("l_offset", "l_arap"))
    from handstudio.engine.core.atomic_file import check_outputs
    from handstudio.engine.core.folder_lock import folder_lock
    from handstudio.engine.evaluate.protocol import check_report_folder
    from handstudio.engine.jobs.evaluation import UNITS

    check_outputs([(args.out, {"folder": True, "label": "--out"})],      # before the evaluation runs
                  [args.dataset, *args.real])
    check_report_folder(args.out)
    options = EvalOptions(points=args.points, max_frames=args.max_frames,
                          iterations=args.iterations, repeats=args.repeats, init=args.init,
                          noise_sweep=noise, noise_K=args.noise_K, n_workers=args.workers,
                          l_arap=args.l_arap, l_offset=args.l_offset)
    cancel = CancelToken()

    def progress(step, total, info):
        if args.quiet:
            return
        # info also carries "subject" and "K"; the task label names both
        print(f"[{step:>4}/{total}] {info['seconds']:7.1f} s  {info['stage']}: {info['task']}",
              file=sys.stderr, flush=True)

    def notice(text):
        print(f"note: {text}", file=sys.stderr, flush=True)

    try:
        with folder_lock(args.out, "handstudio eval") as lock, \
                cancel_on_sigint(cancel, "stopping the evaluation"):
            if lock.note:
                notice(lock.note)
            ev = evaluate(args.dataset, components, args.train_fraction, args.seed, options,
                          scheduler=args.scheduler, progress=progress,
                          cancel=cancel, real=tuple(args.real), out=args.out, notice=notice)
            figs = save_evaluation(ev, args.out)
    except Cancelled:
        from pathlib import Path
        print(f"evaluation cancelled: its finished work is kept in {Path(args.out) / UNITS}; "
              f"run the same command again to continue", file=sys.stderr)
        return 130
    rep = ev.report
    print(f"evaluated {rep['dataset']['subjects']} subjects ({len(rep['split']['train'])} train, "
          f"{len(rep['split']['test'])} test) in {rep['seconds']:.0f} s -> {args.out}/report.json")
    print("  K   ours RMSE / MAE (mm)   baseline RMSE / MAE (mm)")
    _print_table(rep["components"], rep["ours"], rep["baseline"])
    real = rep.get("real")
    if real:
        print(f"  real recordings ({', '.join(real['subjects'])}; {real['frames']} frames, "
              f"{real['points']} points), point-to-surface RMSE / MAE (mm):")
        _print_table(rep["components"], real["ours"], real["baseline"])
    for p in rep["noise_sweep"]:
        print(f"  noise {p['noise_mm']:g} mm (K={p['K']}): {p['rmse_mm']:.2f} / {p['mae_mm']:.2f}")
    for line in claims_text(rep):
        print("  " + line)
    for name in figs.values():
        print(f"  figure: {name}")
    return 0
