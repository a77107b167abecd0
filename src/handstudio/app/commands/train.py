"""`handstudio train DATASET --components K --out MODEL`: learn a shape model (Algorithm 1).

On the threads of this process by default; with --workers N (a local Dask cluster) or
--scheduler ADDRESS on Dask, every worker holding a block of the subjects
(engine.learn.distributed): the same model up to rounding, the same checkpoints.
"""
from __future__ import annotations

import sys

MAX_COMPONENTS = 64     # K: the paper uses up to 5; each adds a mesh and a skeleton


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "train", help="learn a hand shape model from a dataset of subjects (Algorithm 1)",
        description="Learn the model (K basis meshes and skeletons) jointly with every "
                    "subject's shape, every frame's pose and every point's correspondence "
                    "(docs/method.md Algorithm 1). DATASET is a folder of subjects (see "
                    "docs/data-layout.md). Progress on stderr; interrupted runs resume from the "
                    "checkpoint beside MODEL.")
    p.add_argument("dataset", help="dataset folder (subjects with recordings)")
    p.add_argument("--components", "-K", type=int, default=3, help="K (default 3)")
    p.add_argument("--out", required=True, help="model file to write (.npz)")
    p.add_argument("--points", type=int, default=600, help="points per frame (default 600)")
    p.add_argument("--max-frames", type=int, default=None, help="at most this many frames per subject")
    p.add_argument("--init", choices=("rigid", "auto", "thorough"), default="rigid",
                   help="pose initialisation: rigid alignment of the open hand (default), "
                        "auto (the coarse-to-fine search of handstudio fit: articulations too, "
                        "a fraction of a second a frame) or thorough (the older "
                        "multi-hypothesis search, several seconds a frame)")
    p.add_argument("--iterations", type=int, default=25, help="LM iterations per NonLinear (25)")
    p.add_argument("--repeats", type=int, default=4, help="LocalOpt repeats per stage (4)")
    p.add_argument("--l-skin", type=float, default=1.0,
                   help="weight of the skin prior sum_m (sum_b alpha_bm - 1)^2 (default 1)")
    p.add_argument("--fixed-skin", action="store_true",
                   help="keep the template's skin weights (Algorithm 1's last stage learns them)")
    p.add_argument("--skin-dilate", type=int, choices=(0, 1), default=0,
                   help="learnable skin weights: 0 = the template's nonzero ones (default), "
                        "1 = also the bones of each vertex's one-ring neighbours")
    p.add_argument("--threads", type=int, default=0,
                   help="worker threads for training (default 0: every CPU this process may "
                        "use; 1: serial)")
    p.add_argument("--workers", type=int, default=None, metavar="N",
                   help="train on a local Dask cluster of N worker processes (one thread "
                        "each, at most one per core), every worker holding a block of the "
                        "subjects")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="train on this Dask scheduler's workers (e.g. tcp://host:8786; they "
                        "need HandStudio installed, not the data)")
    p.add_argument("--checkpoint", help="checkpoint file (default: MODEL.checkpoint.npz)")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(run=run)


def run(args) -> int:
    from dataclasses import replace

    from handstudio.app.commands import cancel_on_sigint, check_finite
    from handstudio.app.commands.fit import CLOUD_BUDGET
    from handstudio.engine.core.cancel import Cancelled, CancelToken
    from handstudio.engine.core.errors import HandStudioError
    from handstudio.engine.data.depth import DepthOptions
    from handstudio.engine.data.frame import limit_points
    from handstudio.engine.fit.schedules import algorithm1
    from handstudio.engine.fit.subject import default_options
    from handstudio.engine.formats.recording import read_dataset
    from handstudio.engine.learn.trainer import TrainOptions
    from handstudio.engine.learn.training import train_model
    from handstudio.engine.model.hand_model import save_model
    from handstudio.engine.model.template import load_template

    check_finite(args, ("l_skin",), nonnegative=("l_skin",))
    if not 1 <= args.components <= MAX_COMPONENTS:
        raise HandStudioError(f"--components must be 1..{MAX_COMPONENTS}, got {args.components}")
    if not 0 <= args.threads <= 1024:
        raise HandStudioError("--threads must be 0 (all CPUs) or a positive count up to 1024")
    if args.workers is not None and args.scheduler is not None:
        raise HandStudioError("give either --workers (a local cluster) or --scheduler, not both")
    if args.workers is not None and args.workers < 1:       # capped by the cores
        raise HandStudioError(f"--workers must be at least 1, got {args.workers}")
    for name, v, lo, hi in (("--points", args.points, 10, 200_000),
                            ("--iterations", args.iterations, 1, 10_000),
                            ("--repeats", args.repeats, 1, 1000),
                            ("--max-frames", args.max_frames, 1, 100_000)):
        if v is not None and not lo <= v <= hi:
            raise HandStudioError(f"{name} must be {lo}..{hi}, got {v}")
    from handstudio.engine.core.atomic_file import check_outputs

    out, ckpt = check_outputs(
        [(args.out, {"make_parents": True, "label": "--out"}),
         (args.checkpoint or (args.out + ".checkpoint.npz"), {"make_parents": True, "label": "--checkpoint"})],
        [args.dataset])
    if out.suffix.lower() != ".npz":
        raise HandStudioError(f"{out}: a model file is a .npz file")
    ds = read_dataset(args.dataset)
    opts = DepthOptions(max_points=args.points)
    subjects, groups, names = [], [], []
    for sub in ds:
        frames = list(sub.frames(opts))
        if args.max_frames:
            frames = frames[:args.max_frames]
        if frames:
            frames, notes = limit_points(frames, max(args.points, CLOUD_BUDGET))
            for note in notes:
                print(f"note: {note}", file=sys.stderr)
            subjects.append(frames)
            groups.append(sub.group or "")
            names.append(sub.name)
    if not subjects:
        raise HandStudioError(f"{args.dataset}: no subject has frames")
    template = load_template()
    sched = algorithm1(args.repeats, args.iterations, fixed_skin=args.fixed_skin)
    fit = replace(default_options(template), schedule=sched)
    options = TrainOptions(K=args.components, fit=fit, schedule=sched, l_skin=args.l_skin,
                           skin_dilate=args.skin_dilate, threads=args.threads)
    cancel = CancelToken()

    def progress(step, total, info):
        if not args.quiet:
            frac = min(step / max(total, 1), 1.0)
            bar = "#" * int(30 * frac)
            print(f"\r[{bar:<30}] {100 * frac:5.1f}%  E={info['energy']:.4e}  {info['stage']}   ",
                  end="", file=sys.stderr, flush=True)

    try:
        with cancel_on_sigint(cancel, "stopping after this iteration (the checkpoint keeps "
                                      "the work)"):
            model, state = train_model(template, subjects, options, groups, init=args.init,
                                       progress=progress, cancel=cancel,
                                       checkpoint_path=ckpt, names=names,
                                       notice=lambda text: print(text, file=sys.stderr,
                                                                 flush=True),
                                       scheduler=args.scheduler, workers=args.workers)
    except Cancelled:
        print(f"\ninterrupted: run the same command again to resume from {ckpt}", file=sys.stderr)
        return 130
    if not args.quiet:
        print(file=sys.stderr)
    save_model(model, args.out)
    te = model.meta["train_error"]
    print(f"trained K={args.components} on {len(subjects)} subjects, "
          f"{model.meta['frames']} frames: train rmse {te['rmse_mm']:.2f} mm, "
          f"mae {te['mae_mm']:.2f} mm, {model.meta['seconds']:.0f} s -> {args.out}")
    sk = model.meta["skin_training"]
    print(f"  skin weights {'learned' if model.meta['skin_learned'] else 'kept (template)'}: "
          f"row sums {sk['row_sum_min']:.4f}..{sk['row_sum_max']:.4f}, largest change "
          f"{sk['max_change']:.3f}")
    dk = model.meta.get("dask")
    if dk:
        print(f"  on Dask: {dk['shards']} blocks of subjects"
              + (f", {dk['recoveries']} lost worker(s) survived" if dk["recoveries"] else ""))
    for st in state.history:
        print(f"  {st['name']}: E={st['energy']:.4e}")
    return 0
