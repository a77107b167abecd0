"""`handstudio track RECORDING --out POSES.npz`: track the hand through a recording, frame by
frame, into a pose sequence (engine.fit.tracking.track_recording; the file:
engine.files.animation, docs/project-format.md).

    handstudio track take.db3 --out poses.npz [--realtime] [--frames 0:300:2]
                     [--refine-beta] [--report report.json]
    handstudio export poses.npz --format glb --out hand.glb     (the animated hand)
    handstudio export poses.npz --format csv --out poses.csv    (the poses per frame)

Ctrl-C stops after the frame being tracked and writes what was tracked (a valid, partial
POSES.npz; exit status 130); a second Ctrl-C aborts at once.
"""
from __future__ import annotations

import json
import sys
import time

MIN_POINTS, MAX_POINTS = 10, 200_000


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "track", help="track the hand through a recording into a pose sequence (POSES.npz)",
        description="Track the hand through RECORDING (a recording folder or a RealSense "
                    ".bag/.db3) frame by frame: each frame's pose warm-started from the one "
                    "before (pose-only LM), the hand found again automatically when it is "
                    "lost. Frames are decoded in a process of their own while the tracker "
                    "runs. Writes POSES.npz: every tracked frame's pose, shape, errors and "
                    "timestamp, with the model (`handstudio export POSES.npz --format glb` "
                    "makes it an animated glTF, --format csv a table).")
    p.add_argument("recording", metavar="RECORDING",
                   help="a recording folder (camera.json) or a RealSense .bag / .db3 file")
    p.add_argument("--out", required=True, metavar="POSES.npz", help="the pose sequence to write")
    p.add_argument("--realtime", action="store_true",
                   help="track at the recording's own timestamps (as it was captured), dropping "
                        "the frames the tracker cannot keep up with (counted); default: every "
                        "frame, as fast as it goes")
    p.add_argument("--frames", dest="select", metavar="A:B:S",
                   help="which frames: START:STOP:STEP (e.g. 0:300:2) or indices 1,5,9 "
                        "(default: all)")
    p.add_argument("--refine-beta", action="store_true",
                   help="personalise the shape while tracking (on keyframes, in the "
                        "background), and once more at the end: the final beta")
    p.add_argument("--report", metavar="R.json",
                   help="also write a JSON report: frames tracked / dropped / re-initialised "
                        "(frame, cause, frames until found again), per-frame RMSE/MAE with "
                        "median and 90th percentile, throughput")
    p.add_argument("--model", help="model file (default: the shipped model, else the template)")
    p.add_argument("--left", action="store_true", help="the recording is of a left hand (mirror the model)")
    p.add_argument("--points", type=int, default=None, metavar="N",
                   help="points the tracker uses per frame (default 500, "
                        f"{MIN_POINTS}..{MAX_POINTS})")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    p.set_defaults(run=run)


class TrackProgress:
    """One rewritten line on stderr: a bar, frames done, frames/s, the current RMSE,
    dropped and re-initialised frames (and a line of its own for each loss of the hand)."""

    def __init__(self, stream, enabled: bool = True, width: int = 30):
        self.stream, self.enabled, self.width = stream, enabled, width
        self.last = 0
        self.t_shown = 0.0
        self.reinits = 0

    def __call__(self, step, total, info) -> None:
        if not self.enabled:
            return
        if info.get("reinitialised") and step > 1:
            self.reinits += 1
            print("\r" + f"frame {info['frame']}: re-initialised ({info.get('reinit_cause')})"
                  .ljust(self.last), file=self.stream, flush=True)
            self.last = 0
        now = time.perf_counter()
        if now - self.t_shown < 0.1 and step < total:
            return
        self.t_shown = now
        frac = min(step / max(total, 1), 1.0)
        text = (f"[{'#' * int(self.width * frac):<{self.width}}] {step}/{total} frames, "
                f"{info['fps']:.1f} frames/s, rmse {info['rmse_mm']:.2f} mm, "
                f"{info['dropped']} dropped, {self.reinits} re-initialised")
        print("\r" + text.ljust(self.last), end="", file=self.stream, flush=True)
        self.last = len(text)

    def close(self) -> None:
        if self.enabled and self.last:
            print(file=self.stream, flush=True)
            self.last = 0


def _check_outputs(args) -> None:
    from pathlib import Path

    from handstudio.engine.core.atomic_file import check_outputs
    from handstudio.engine.core.errors import HandStudioError

    out = Path(args.out)
    if out.suffix.lower() != ".npz":
        raise HandStudioError(f"{out}: a pose sequence is a .npz file (for an animated hand, "
                              f"track to POSES.npz, then: handstudio export POSES.npz --format "
                              f"glb --out {out.stem}.glb)")
    if args.report and Path(args.report).resolve() == out.resolve():
        raise HandStudioError(f"{args.report}: --report and --out name the same file")
    check_outputs([(args.out, {"make_parents": True, "label": "--out"}),
                   (args.report, {"label": "--report"})], [args.recording, args.model])


def run(args) -> int:
    from handstudio.app.commands import cancel_on_sigint
    from handstudio.app.commands.fit import _finish_compilation, _start_compilation
    from handstudio.engine.core.atomic_file import atomic_write_bytes
    from handstudio.engine.core.cancel import CancelToken
    from handstudio.engine.core.errors import HandStudioError
    from handstudio.engine.data.depth import DepthOptions
    from handstudio.engine.files.animation import save_poses
    from handstudio.engine.fit.tracking import TRACK_POINTS, track_recording
    from handstudio.engine.formats.recording import is_recording_path, open_recording
    from handstudio.engine.formats.sequence import parse_frame_selection, select_indices
    from handstudio.engine.model.hand_model import load_model
    from handstudio.engine.model.store import default_model
    from handstudio.engine.model.template import mirror_model

    points = TRACK_POINTS if args.points is None else args.points
    if not MIN_POINTS <= points <= MAX_POINTS:
        raise HandStudioError(f"--points must be {MIN_POINTS}..{MAX_POINTS}, got {points}")
    _check_outputs(args)
    if not is_recording_path(args.recording):
        raise HandStudioError(f"{args.recording}: not a recording (a folder with camera.json, "
                              f"or a RealSense .bag / .db3 file)")
    rec = open_recording(args.recording)
    indices = select_indices(len(rec), parse_frame_selection(args.select), str(args.recording))
    if not indices:
        raise HandStudioError(f"{args.recording}: --frames {args.select!r} selects no frames "
                              f"(the recording has {len(rec)})")
    model = load_model(args.model) if args.model else default_model()
    if args.left and model.side == "right":
        model = mirror_model(model)
    say = (lambda text: None) if args.quiet else (lambda text: print(text, file=sys.stderr,
                                                                      flush=True))
    _finish_compilation(_start_compilation(), say)
    bar = TrackProgress(sys.stderr, enabled=not args.quiet)
    cancel = CancelToken()
    try:
        with cancel_on_sigint(cancel, "stopping: the frames tracked so far are kept"):
            seq = track_recording(model, rec, indices=indices,
                                  options=DepthOptions(max_points=max(points, 1000)),
                                  realtime=args.realtime, refine_beta=args.refine_beta,
                                  max_points=points, progress=bar, cancel=cancel)
    finally:
        bar.close()
    save_poses(seq, args.out)
    r = seq.report
    if args.report:
        atomic_write_bytes(args.report, (json.dumps(r, indent=1, sort_keys=True, default=float)
                                         + "\n").encode())
    med = r["rmse_mm"]["median"]
    err = (f"rmse median {med:.2f} mm (90th percentile {r['rmse_mm']['p90']:.2f}), mae median "
           f"{r['mae_mm']['median']:.2f} mm" if med is not None else "no errors")
    rate = r["throughput_fps"]
    print(f"tracked {r['frames_tracked']} of {r['frames_selected']} frames ({r['frames_dropped']} "
          f"dropped, {r['frames_without_hand']} without a hand, {r['frames_reinitialised']} "
          f"re-initialised), {err}, "
          + (f"{rate:.1f} frames/s" if rate else "-")
          + (f", beta {['%.3f' % b for b in r['beta']]}" if args.refine_beta else "")
          + f" -> {args.out}")
    for note in r.get("notes", []):
        print(f"note: {note}", file=sys.stderr)
    if r.get("refine_error"):
        print(f"warning: the shape refinement failed: {r['refine_error']}", file=sys.stderr)
    if r["stopped"] == "cancelled":
        print(f"interrupted: the {r['frames_tracked']} frame(s) tracked are kept in {args.out}",
              file=sys.stderr)
        return 130
    if r["stopped"].startswith("source failed: "):
        raise HandStudioError(f"{r['stopped'][len('source failed: '):]} (tracking stopped "
                              f"there; the {r['frames_tracked']} frame(s) tracked before "
                              f"are in {args.out})")
    if r["stopped"] != "finished":
        print(f"warning: tracking stopped early ({r['stopped']})", file=sys.stderr)
    return 0
