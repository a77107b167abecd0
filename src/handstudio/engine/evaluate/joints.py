"""Joint error against annotations: the fitted hand's joints (engine.model.hand_joints, the
21-point layout) compared with a dataset's, their summary and report.

    ev = evaluate_joints(open_dataset("P3"), model, JointEvalOptions(shape="free"))
    save_joint_evaluation(ev, "report")      # report.json, joint_errors.npz, joint_errors.png

evaluate_joints (engine.jobs.joint_evaluation) fits the frames on a Dask cluster, chunk by
chunk, and scores them with joint_errors and summarise here.

Errors (millimetres): for every frame and annotated joint, the 3D distance between the
fitted and the annotated joint; the report gives the mean per joint and overall (over every
annotated joint of every frame), and the fraction of frames whose worst annotated joint is
within X mm for X = 0, 1, ..., 80 (the curve hand-tracking papers report, e.g. Taylor et al.
2016, Sun et al. 2015).
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.core.folder_lock import folder_lock
from handstudio.engine.core.npz import write_npz_atomic
from handstudio.engine.evaluate.figures import plot_joint_errors
from handstudio.engine.evaluate.protocol import check_report_folder
from handstudio.engine.model.joint_layout import FINGERS, JOINT_NAMES, N_JOINTS

THRESHOLDS_MM = np.arange(0, 81, 1.0)
REPORT = "report.json"
FIGURE = "joint_errors.png"
ARRAYS = "joint_errors.npz"
KIND = "handstudio-eval-joints"


@dataclass(frozen=True)
class JointEvalOptions:
    """points   : points per frame (depth_to_frame's max_points)
    schedule : fit schedule name (engine.fit.schedules)
    shape    : "free" (a shape per chunk) or "fixed" (the model's own, beta = (1, 0, ...))
    chunk    : frames per fit (consecutive frames of one sequence)
    n_workers, processes : the default LocalCluster (ignored with a scheduler address)"""

    points: int = 1000
    schedule: str = "fast"
    shape: str = "free"
    chunk: int = 8
    n_workers: int = 2
    processes: bool = True


@dataclass(frozen=True, eq=False)
class JointEvaluation:
    """report      : JSON-ready dict (see save_joint_evaluation)
    errors_mm   : (F, 21) per frame and joint, NaN where the dataset has no such joint
    predicted   : (F, 21, 3) fitted joints, metres
    truth       : (F, 21, 3) annotated joints, metres (NaN rows: not annotated)
    frames      : (F,) the frames' references (files)"""

    report: dict
    errors_mm: np.ndarray
    predicted: np.ndarray
    truth: np.ndarray
    frames: tuple


def joint_errors(predicted: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """(F, 21) mm distances; NaN where the truth is NaN (not annotated)."""
    return np.linalg.norm(np.asarray(predicted) - np.asarray(truth), axis=-1) * 1000.0


def summarise(errors_mm: np.ndarray, thresholds=THRESHOLDS_MM) -> dict:
    """Mean error per joint and overall, and the worst-joint curve (module docstring)."""
    e = np.asarray(errors_mm, dtype=float)
    if e.ndim != 2 or e.shape[1] != N_JOINTS or len(e) == 0:
        raise HandStudioError(f"joint errors must be (frames, {N_JOINTS}), got {e.shape}")
    annotated = ~np.isnan(e)
    if not annotated.any():
        raise HandStudioError("no annotated joint to compare with")
    per = {}
    for j, name in enumerate(JOINT_NAMES):
        col = e[annotated[:, j], j]
        per[name] = None if col.size == 0 else float(col.mean())
    fingers = {}
    for f in ("wrist",) + FINGERS:
        cols = [j for j, n in enumerate(JOINT_NAMES) if n.split("_")[0] == f]
        vals = e[:, cols][annotated[:, cols]]
        fingers[f] = None if vals.size == 0 else float(vals.mean())
    worst = np.nanmax(np.where(annotated, e, np.nan), axis=1)
    frac = [float(np.mean(worst <= t)) for t in thresholds]
    return {"mean_mm": float(e[annotated].mean()), "median_mm": float(np.median(e[annotated])),
            "per_joint_mm": per, "per_finger_mm": fingers,
            "joints_scored": [n for n in JOINT_NAMES if per[n] is not None],
            "worst_joint_mean_mm": float(worst.mean()),
            "frames_within": {"thresholds_mm": [float(t) for t in thresholds], "fraction": frac},
            "frames": int(len(e))}


def save_joint_evaluation(ev: JointEvaluation, out) -> dict:
    """Write folder `out`: report.json, joint_errors.npz (errors_mm, predicted, truth) and
    joint_errors.png. Returns {"report", "figure", "arrays"} paths. A folder holding files
    of these names that are not an earlier joint report's is refused
    (engine.evaluate.protocol.check_report_folder)."""

    check_report_folder(out, KIND, names=[FIGURE, ARRAYS])
    with folder_lock(out, "handstudio eval-joints"):
        return _save(ev, Path(out))


def _save(ev: JointEvaluation, out: Path) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    rep = ev.report
    title = (f"{rep['format'].upper()} {rep['dataset'] or ''}: {rep['frames']} frames, mean joint "
             f"error {rep['mean_mm']:.1f} mm").replace("  ", " ")
    fig = plot_joint_errors(rep["per_joint_mm"], rep["frames_within"]["thresholds_mm"],
                            rep["frames_within"]["fraction"], out / FIGURE, title=title,
                            mean_mm=rep["mean_mm"])
    write_npz_atomic(out / ARRAYS, {"errors_mm": ev.errors_mm, "predicted": ev.predicted,
                                                "truth": ev.truth,
                                                "layout": np.array(JOINT_NAMES, dtype="U16")})
    doc = dict(rep, figure=FIGURE, arrays=ARRAYS, frame_refs=list(ev.frames))
    tmp = out / (REPORT + ".tmp")
    tmp.write_text(json.dumps(doc, indent=2, allow_nan=False, default=float))
    tmp.replace(out / REPORT)
    return {"report": str(out / REPORT), "figure": str(fig), "arrays": str(out / ARRAYS)}
