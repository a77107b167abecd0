"""`handstudio record --source S --out OUT`: record a live source to the RealSense SDK's
format (.db3) or to a HandStudio recording folder.

    handstudio record --source realsense [--serial S] [--filters spatial,temporal] --out take.db3
    handstudio record --source kinect2 --out take/            (a recording folder)
    handstudio record --source synthetic --frames 60 --out synth.db3
    handstudio record --source capture.bag --out copy/        (replay a recording into OUT)
"""
from __future__ import annotations

import sys
import time


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "record", help="record a live depth source to a .db3 (RealSense SDK format) or a folder",
        description="Start a live source (a RealSense camera, a Kinect v2, the synthetic moving "
                    "hand, or a recording replayed at its own pace) and record its depth frames: "
                    "OUT ending in .db3 is written by the RealSense SDK's recorder (readable by "
                    "RealSense Viewer and HandStudio), anything else is a HandStudio recording "
                    "folder (camera.json + 16-bit PNGs). Stops after --seconds or --frames, at the "
                    "end of a replay, when the device stops, or on Ctrl-C; what was recorded is "
                    "kept.")
    p.add_argument("--source", required=True,
                   help="realsense, kinect2, synthetic, or a recording to replay (.bag, .db3, folder)")
    p.add_argument("--out", required=True, help="a new .db3 file or recording folder")
    p.add_argument("--serial", help="realsense / kinect2: the device's serial number")
    p.add_argument("--filters", default="",
                   help="realsense: SDK filters, comma-separated: decimation, spatial, temporal")
    p.add_argument("--seconds", type=float, help="stop after this many seconds")
    p.add_argument("--frames", type=int, help="stop after this many frames")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    p.set_defaults(run=run)


def make_source(args):
    from pathlib import Path

    from handstudio.engine.core.errors import HandStudioError
    from handstudio.engine.data.depth import DepthOptions

    opts = DepthOptions(max_points=500)
    s = args.source
    if s == "realsense":
        from handstudio.engine.data.realsense import RealSenseSource
        filters = [f.strip() for f in args.filters.split(",") if f.strip()]
        return RealSenseSource(serial=args.serial, filters=filters, options=opts)
    if args.filters:
        raise HandStudioError("--filters applies to --source realsense only")
    if s == "kinect2":
        from handstudio.engine.data.sources import Kinect2Source
        return Kinect2Source(serial=args.serial, options=opts)
    if s == "synthetic":
        from handstudio.engine.data.synth import SyntheticLiveSource
        return SyntheticLiveSource(frame_rate=30.0, options=opts, n_frames=args.frames)
    if Path(s).exists():
        from handstudio.engine.data.sources import ReplaySource
        return ReplaySource(s, options=opts, speed=0)
    raise HandStudioError(f"--source {s!r}: expected realsense, kinect2, synthetic or a recording")


def run(args) -> int:
    from pathlib import Path

    from handstudio.engine.core.errors import HandStudioError
    from handstudio.engine.data.realsense import SDKRecorder
    from handstudio.engine.data.sources import Recorder

    from handstudio.app.commands import check_finite

    check_finite(args, ("seconds",), positive=("seconds",))
    out = Path(args.out)
    if args.seconds is not None and args.seconds <= 0:
        raise HandStudioError(f"--seconds must be positive, got {args.seconds}")
    if args.frames is not None and args.frames < 1:
        raise HandStudioError(f"--frames must be at least 1, got {args.frames}")
    if out.suffix.lower() == ".db3":
        if out.exists():
            raise HandStudioError(f"{out}: exists; choose a new file to record to")
    elif out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise HandStudioError(f"{out}: exists; choose a new (or empty) folder to record to")
    src = make_source(args)
    rec = SDKRecorder(out, fps=30) if out.suffix.lower() == ".db3" else Recorder(out, kind="depth")
    t0 = time.monotonic()
    done = {"n": 0}
    limit = args.frames

    def count(sample):
        done["n"] += 1
        if limit is not None and done["n"] >= limit:
            src.stop()               # (on the source's thread: it ends after this frame)

    rec.attach(src)
    src.add_listener(count)
    src.start()
    try:
        while src.is_running:
            time.sleep(0.1)
            if args.seconds is not None and time.monotonic() - t0 >= args.seconds:
                break
            if not args.quiet:
                print(f"\r{len(rec)} frames recorded", end="", file=sys.stderr, flush=True)
    except KeyboardInterrupt:
        pass
    finally:
        src.stop()
        rec.close()
    if not args.quiet:
        print(file=sys.stderr)
    if len(rec) == 0:
        raise HandStudioError(f"{src.name}: no frames recorded" + (f" ({src.error})" if src.error else ""))
    print(f"recorded {len(rec)} frames from {src.name} -> {out}")
    if src.error:
        print(f"the source stopped: {src.error}", file=sys.stderr)
    return 0
