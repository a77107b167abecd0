"""`handstudio export INPUT --format glb|obj|ply|json|csv|model --out FILE`: write a fitted
hand, a posed mesh, the fitted parameters or the model from a fit result or a project;
from a pose sequence (POSES.npz, `handstudio track`): glb = the personalised hand with the
tracked poses as a glTF animation (engine.files.animation), csv = the poses per frame.
The formats are the format table's (engine.files.catalog): kind "export" from a fit,
"poses-export" from a pose sequence."""
from __future__ import annotations

from pathlib import Path

from handstudio.app.commands import TableNames

FORMATS = TableNames("export")


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "export", help="export a fit result or project: rigged glTF, OBJ/PLY mesh, JSON/CSV, model",
        description="Export PROJECT_OR_RESULT (a fit result written by `handstudio fit --out`, a project "
                    ".hsproj, or a model file) as: glb = the subject's personalised hand as a "
                    "rigged glTF 2.0 binary (the limit surface baked to a subdivided LBS mesh, "
                    "skeleton, skin weights; the fitted pose of --frame as a one-keyframe "
                    "animation; +Y up: the camera frame rotated 180 deg about x); obj/ply = the "
                    "posed limit mesh of --frame with normals (camera frame, metres); json/csv "
                    "= beta and every frame's pose by DOF name with errors; model = the model "
                    "file. Writes only FILE (through a temporary file beside it, renamed into "
                    "place); an existing FILE is replaced; its folder must exist unless --mkdir.")
    p.add_argument("input", metavar="PROJECT_OR_RESULT",
                   help="fit result (.npz), project (.hsproj), model file, or a pose sequence "
                        "(POSES.npz from `handstudio track`: --format glb or csv)")
    p.add_argument("--format", choices=FORMATS, metavar="FORMAT",
                   help="output format: glb, obj, ply, json, csv or model (default: from the --out "
                        "suffix: .glb .obj .ply .json .csv, .npz = model)")
    p.add_argument("--out", required=True, metavar="FILE", help="file to write")
    p.add_argument("--frame", type=int, default=0, metavar="I",
                   help="frame whose fitted pose glb/obj/ply show (default 0)")
    p.add_argument("--level", type=int, default=2, metavar="L",
                   help="subdivision level of the baked/limit mesh, 0..5 (default 2)")
    p.add_argument("--rest", action="store_true", help="glb/obj/ply: the rest (bind) pose, no fitted pose")
    p.add_argument("--pose-as", choices=("animation", "nodes"), default="animation",
                   help="glb: write the fitted pose as a one-keyframe animation (default) or as "
                        "the nodes' transforms; the bind pose is the rest pose either way")
    p.add_argument("--subject", help="project: the subject to export (needed when it has several)")
    p.add_argument("--mkdir", action="store_true", help="create the folder of FILE if it is missing")
    p.add_argument("--allow-outside", action="store_true",
                   help="a project may refer to any file outside its own folder (without it, only "
                        "to point clouds, depth images, models and dataset folders)")
    p.set_defaults(run=run)


def _check_out(out: Path, inp: Path, mkdir: bool) -> None:
    from handstudio.engine.core.atomic_file import check_outputs
    from handstudio.engine.core.errors import HandStudioError

    if out.is_dir() or str(out).endswith(("/", "\\")):
        raise HandStudioError(f"{out}: is a folder; --out must name a file")
    try:
        check_outputs([(out, {"make_parents": True, "label": "--out"})], [inp])
    except HandStudioError as exc:
        if "is one of this command's inputs" in str(exc):
            raise HandStudioError(f"{out}: is the input file; choose another --out") from None
        if "cannot write" in str(exc):
            raise
    parent = out.parent if str(out.parent) else Path(".")
    if not parent.exists():
        if not mkdir:
            raise HandStudioError(f"{out}: the folder {parent} does not exist (create it, or pass --mkdir)")
        try:
            parent.mkdir(parents=True)
        except OSError as exc:
            raise HandStudioError(f"{out}: cannot create the folder {parent} ({exc.strerror or exc})") from None
    elif not parent.is_dir():
        raise HandStudioError(f"{out}: {parent} is not a folder")


def run_poses(args, out: Path, inp: Path, fmt: str) -> int:
    """A pose sequence (POSES.npz): glb = the animated hand, csv = the poses per frame."""
    from handstudio.engine.core.errors import HandStudioError
    from handstudio.engine.files.catalog import TABLE

    row = TABLE.named(fmt, "poses-export")
    if row is None:
        raise HandStudioError(f"{inp}: a pose sequence exports as "
                              f"{' or '.join(TABLE.names('poses-export'))}, not {fmt}")
    for flag, given in (("--frame", args.frame != 0), ("--rest", args.rest),
                        ("--pose-as", args.pose_as != "animation"), ("--subject", args.subject)):
        if given:
            raise HandStudioError(f"{flag} is not for a pose sequence (it exports every "
                                  f"tracked frame)")
    seq = TABLE.named("poses", "poses").read(inp)
    if seq.n_frames == 0:
        raise HandStudioError(f"{inp}: the pose sequence has no tracked frames")
    _check_out(out, inp, args.mkdir)
    row.write(out, seq, args.level)
    if fmt == "glb":
        span = float(seq.timestamps[-1] - seq.timestamps[0])
        print(f"wrote the animated hand: {seq.n_frames} keys over {span:.2f} s: {out}")
    else:
        print(f"wrote the poses of {seq.n_frames} frames: {out}")
    return 0


def run(args) -> int:
    import gc

    import handstudio.engine.files.export  # noqa: F401  (the imports, before the freeze)

    # the ~120k objects the imports made (numba, scipy, pygltflib) outlive the command:
    # frozen while it runs, the collector's full passes during a big export (~0.1-0.4 s
    # each) do not walk them; unfrozen after, as they were (the command may run in a
    # longer process)
    gc.freeze()
    try:
        return _run(args)
    finally:
        gc.unfreeze()


def _run(args) -> int:
    from handstudio.engine.core.errors import HandStudioError
    from handstudio.engine.files.catalog import TABLE
    from handstudio.engine.files.export import MAX_LEVEL, export, load_export_source

    out, inp = Path(args.out), Path(args.input)
    if out.is_dir():
        raise HandStudioError(f"{out}: is a folder; --out must name a file")
    by_suffix = TABLE.find(out, "export", write=True)
    fmt = args.format or (by_suffix.name if by_suffix is not None else None)
    if fmt is None:
        raise HandStudioError(f"{out}: cannot tell the format from the suffix {out.suffix!r}; "
                              f"give --format ({', '.join(TABLE.names('export'))})")
    if not 0 <= args.level <= MAX_LEVEL:
        raise HandStudioError(f"--level must be in 0..{MAX_LEVEL}, got {args.level}")
    if TABLE.find(inp, "poses") is not None:                 # a pose sequence (its kind tag)
        return run_poses(args, out, inp, fmt)
    src = load_export_source(inp, subject=args.subject, allow_outside=True if args.allow_outside else None)
    if fmt in ("glb", "obj", "ply") and not args.rest and src.n_frames == 0:
        if args.frame != 0:
            raise HandStudioError(f"{inp}: has no fitted poses; --frame needs a fit result")
    elif fmt in ("glb", "obj", "ply") and not args.rest:
        src.theta(args.frame)                          # range check before touching --out
    if fmt == "csv" and src.n_frames == 0:
        raise HandStudioError(f"{inp}: has no fitted poses to write as CSV")
    _check_out(out, inp, args.mkdir)
    export(src, fmt, out, frame=args.frame, level=args.level, rest=args.rest, pose_as=args.pose_as)
    what = {"glb": "rigged hand", "obj": "mesh", "ply": "mesh", "json": "parameters",
            "csv": "parameters", "model": "model"}[fmt]
    pose = "" if fmt not in ("glb", "obj", "ply") else (
        " (rest pose)" if args.rest or src.n_frames == 0 else f" (frame {args.frame})")
    print(f"wrote {what}{pose}: {out}")
    return 0
