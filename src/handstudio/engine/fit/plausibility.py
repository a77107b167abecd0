"""Is a fit a hand? Plausibility checks that turn a wrong answer into a warning with its
likely cause.

A personalisation fit (docs/method.md section 4, eq. 17-24) always returns *a* shape and
pose; it exits "fitted" on a wall, on a cloud in the wrong unit, or on the other hand. The
checks below read only what the fit produced (FitResult: points, residuals, beta, poses)
and, for the left/right check, one quick extra fit of the mirrored model:

    not-a-hand   residuals far above a hand fit's (RMSE > POOR_RMSE_MM or fewer than
                 POOR_WITHIN_10MM of the points within 10 mm of the surface); its causes
                 are named in order of evidence: first whether the points form a surface at
                 all (surface_score: random points or heavy noise have no hand-like shape,
                 and then no side is suggested), then what was segmented, the depth unit,
                 and last the side
    extent       the points cover far more (or far less) than the fitted hand: nothing was
                 segmented (a wall, a table, the body), or only a piece of the hand is seen
    size         the fitted hand is far from human size (beta scaled it outside
                 SIZE_RANGE x the mean hand): a wrong unit
    depth-unit   frames from a depth camera whose hand lies at a depth no hand is held at
                 (outside HAND_DEPTH_M), or a poor fit of depth frames: the depth unit
    side         the mirrored model fits the same frame much better (MIRROR_GAIN): a left
                 hand fitted as a right one (or the reverse); `--left` is suggested

`check_fit(result, frames)` returns a list of warnings, each a dict {"code", "message",
"cause"} of plain strings (JSON-ready: the CLI prints them, the report JSON and the window
show them). `side_check(...)` runs the mirrored fit; it is separate because it costs one
short fit (a few seconds).
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np
from scipy.spatial import cKDTree

from handstudio.engine.core.cancel import is_cancelled
from handstudio.engine.fit.schedules import fit_schedule
from handstudio.engine.fit.subject import default_options, fit_subject
from handstudio.engine.model.kinematics import pose_vertices, shape_mesh
from handstudio.engine.model.template import mirror_model

POOR_RMSE_MM = 6.0             # real SR305 fits: 2.6-3.3 mm; synthetic: 0.3-2.3 mm
POOR_WITHIN_10MM = 0.8
EXTENT_RANGE = (0.35, 2.2)     # data extent / fitted hand extent
SIZE_RANGE = (0.6, 1.6)        # fitted hand size / mean hand size
HAND_DEPTH_M = (0.12, 2.5)     # where hands are held in front of a depth camera
HAND_DEPTH_BY_CAMERA = {       # the presets' working ranges (engine.data.camera)
    "sr305": (0.1, 1.5), "kinect2": (0.4, 4.5), "kinect2-pinhole": (0.4, 4.5),
    "realsense-d435": (0.1, 3.0)}
MIRROR_GAIN = 0.75             # mirrored RMSE below this fraction of the fit's: wrong side
MIRROR_MIN_MM = 0.4            # ... and better by at least this much
SIDE_CHECK_ABOVE_MM = 1.5      # fits this good need no left/right check (synthetic: 0.3-1 mm)
SURFACE_MAX = 0.082            # surface_score above this: the points form no surface
SURFACE_MIN_POINTS = 150       # fewer points say too little about their shape
SURFACE_NEIGHBOURS = 8
#   measured (the median over points of their 8 nearest neighbours' smallest covariance
#   share; 8 seeds each): SR305 hand frames 0.002-0.004; synthetic hands sampled all round
#   at most 0.064 (150 points), 0.053 (300), 0.015 (1000), with 2 mm noise at most 0.072;
#   uniform, Gaussian or flattened noise of a hand's size at least 0.093


def _warning(code: str, message: str, cause: str) -> dict:
    return {"code": code, "message": message, "cause": cause}


def _extent(p: np.ndarray) -> float:
    """Robust largest extent of an (N, 3) point set along its principal axes (2nd-98th
    percentile), metres."""
    p = np.asarray(p, float)
    if len(p) < 3:
        return 0.0
    c = p - np.median(p, axis=0)
    _, _, vt = np.linalg.svd(c[:: max(1, len(c) // 5000)], full_matrices=False)
    q = c @ vt.T
    lo, hi = np.percentile(q, [2, 98], axis=0)
    return float((hi - lo).max())


def surface_score(points, k: int = SURFACE_NEIGHBOURS, max_points: int = 2000) -> float:
    """How far `points` (N, 3) are from lying on a surface: the median over the points of
    the smallest eigenvalue's share of their k nearest neighbours' covariance (0 on a
    plane or any smooth surface sampled densely; about 0.15 for points scattered in a
    volume). A seeded subsample of max_points is used."""

    p = np.asarray(points, float)
    if len(p) > max_points:
        p = p[np.sort(np.random.default_rng(0).choice(len(p), max_points, replace=False))]
    k = min(k, len(p))
    if k < 4:
        return 0.0
    _, idx = cKDTree(p).query(p, k=k)
    nb = p[idx] - p[idx].mean(axis=1, keepdims=True)
    ev = np.linalg.eigvalsh(np.einsum("nki,nkj->nij", nb, nb))
    return float(np.median(ev[:, 0] / np.maximum(ev.sum(axis=1), 1e-300)))


def is_surface_like(result) -> bool | None:
    """Whether the fitted frames' points form a surface (surface_score <= SURFACE_MAX on
    the frame with the most points); None when it has too few points to tell."""
    pts = max(result.points, key=len) if len(result.points) else np.zeros((0, 3))
    if len(pts) < SURFACE_MIN_POINTS:
        return None
    return surface_score(pts) <= SURFACE_MAX


def hand_size_ratio(model, beta) -> float:
    """Size of the shaped hand V(beta) relative to the mean hand V_1 (ratio of the rest
    meshes' largest extents), eq. (1)."""
    return _extent(shape_mesh(model, beta)) / max(_extent(model.V[0]), 1e-9)


def check_fit(result, frames=None) -> list:
    """Warnings for a FitResult (see the module docstring); `frames` (the fitted
    engine.data.frame.Frame list) add the depth-camera checks. [] for a plausible hand."""
    rep = result.report or {}
    rmse = float(rep.get("rmse_mm", np.nan))
    within10 = float(rep.get("within_10mm", np.nan))
    out = []
    poor = bool(np.isfinite(rmse) and (rmse > POOR_RMSE_MM or within10 < POOR_WITHIN_10MM))

    ratios = []
    for i, pts in enumerate(result.points):
        if len(pts) < 10:
            continue
        hand = pose_vertices(result.model, result.thetas[i], result.beta)
        ratios.append(_extent(pts) / max(_extent(hand), 1e-9))
    ratio = float(np.median(ratios)) if ratios else 1.0
    size = hand_size_ratio(result.model, result.beta)
    depth_frames = [f for f in (frames or []) if getattr(f, "camera", None) is not None]
    median_z = (float(np.median(np.concatenate([np.asarray(f.points)[:, 2] for f in depth_frames])))
                if depth_frames else None)
    lo, hi = (HAND_DEPTH_BY_CAMERA.get(depth_frames[0].camera.name, HAND_DEPTH_M)
              if depth_frames else HAND_DEPTH_M)
    odd_depth = median_z is not None and not (lo <= median_z <= hi)

    if poor:
        causes = []
        surface = is_surface_like(result)
        if surface is False:             # the strongest evidence first: no shape at all
            causes.append("the points form no surface (random points or heavy noise?): "
                          "nothing hand-like to fit")
        if ratio > EXTENT_RANGE[1]:
            causes.append("nothing was segmented: the points cover an area "
                          f"{ratio:.1f}x the size of the hand (a wall, a table or the body?)")
        elif ratio < EXTENT_RANGE[0]:
            causes.append(f"the points cover only {ratio:.2f}x the hand: a piece of it, or "
                          "something small")
        if depth_frames:
            causes.append("a wrong depth unit (the hand then looks too large or too small)"
                          + (f"; the points lie at {median_z:.2f} m, where no hand is held"
                             if odd_depth else ""))
        if surface is not False and (not causes or depth_frames):   # a side only of a
            causes.append("a left hand fitted as a right one (or the reverse)")  # shape
        out.append(_warning(
            "not-a-hand",
            f"this does not look like a hand: RMSE {rmse:.1f} mm, {100 * within10:.0f}% of the "
            "points within 10 mm of the surface",
            "; or ".join(causes)))
    elif ratio > EXTENT_RANGE[1] or ratio < EXTENT_RANGE[0]:
        out.append(_warning(
            "extent", f"the points cover {ratio:.2f}x the fitted hand",
            "more than the hand was kept (segment or crop the cloud)" if ratio > 1
            else "only part of the hand is seen"))
    if not SIZE_RANGE[0] <= size <= SIZE_RANGE[1]:
        out.append(_warning(
            "size", f"the fitted hand is {size:.2f}x the mean hand, far outside human sizes",
            "the points are in another unit (millimetres read as metres, or a wrong depth "
            "unit)"))
    if odd_depth and not poor:
        out.append(_warning(
            "depth-unit", f"the hand lies at {median_z:.2f} m from the camera, where no hand "
            "is held", "a wrong depth unit (check --depth-unit or the camera's depth unit)"))
    return out


def side_check(model, frames, result, options=None, max_points: int = 400, cancel=None):
    """Fit the mirrored model to the frame with the most points (subsampled to max_points,
    automatic initialisation, the "quick" schedule) and compare with the result's RMSE on
    that frame. Returns (warning dict or None, facts dict with both RMSEs, mm)."""

    i = int(np.argmax([len(f.points) for f in frames]))
    fr = frames[i]
    if len(fr.points) > max_points:
        idx = np.sort(np.random.default_rng(0).choice(len(fr.points), max_points, replace=False))
        fr = fr.subset(idx)
    mirrored = mirror_model(model)
    opts = default_options(mirrored, schedule=fit_schedule("quick"))
    if options is not None:
        opts = replace(opts, terms=options.terms)
    res = fit_subject(mirrored, [fr], init="auto", options=opts, cancel=cancel,
                      score_truth=False)
    d = np.asarray(result.distances[i], float) * 1000.0
    fit_rmse = float(np.sqrt(np.mean(d ** 2))) if d.size else float("nan")
    mirror_rmse = float(res.report["rmse_mm"])
    facts = {"frame": i, "fit_rmse_mm": fit_rmse, "mirrored_rmse_mm": mirror_rmse,
             "mirrored_side": mirrored.side}
    if (np.isfinite(fit_rmse) and mirror_rmse < MIRROR_GAIN * fit_rmse
            and fit_rmse - mirror_rmse > MIRROR_MIN_MM):
        flag = "--left" if mirrored.side == "left" else "no --left"
        return _warning(
            "side", f"the mirrored ({mirrored.side}) hand fits much better: RMSE "
            f"{mirror_rmse:.2f} mm against {fit_rmse:.2f} mm on frame {i}",
            f"this is probably a {mirrored.side} hand: fit the {mirrored.side} model "
            f"(handstudio fit {flag})"), facts
    return None, facts


def assess_fit(model, frames, result, options=None, side: bool = True, cancel=None,
               side_above_mm: float | None = None) -> list:
    """check_fit plus, when `side` and the fit's RMSE is above side_above_mm (default
    SIDE_CHECK_ABOVE_MM), side_check; the warnings (and the side check's facts) are also
    stored in result.report["warnings"] / ["side_check"]. A cancel during the side check
    drops it."""

    warnings = check_fit(result, frames)
    rep = result.report
    above = SIDE_CHECK_ABOVE_MM if side_above_mm is None else float(side_above_mm)
    shapeless = any(w["code"] == "not-a-hand" and w["cause"].startswith("the points form no "
                                                                        "surface")
                    for w in warnings)          # no hand-like shape: no side to suggest
    if side and not shapeless and float(rep.get("rmse_mm", 0.0)) > above \
            and not is_cancelled(cancel):
        warn, facts = side_check(model, frames, result, options, cancel=cancel)
        if not is_cancelled(cancel):
            rep["side_check"] = facts
            if warn is not None:
                warnings.append(warn)
    rep["warnings"] = warnings
    return warnings
