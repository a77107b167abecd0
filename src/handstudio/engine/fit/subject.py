"""Fit one subject end to end: initialise every frame, personalise, and package the result.

    result = fit_subject(model, frames, init="auto")          # or init=thetas (F, D)/(D,)

Initialisation is per frame: "auto" runs engine.fit.fast_init.fast_initial_pose on each
frame (coarse to fine: orientations x articulation presets scored on posed surface samples,
articulated ICP, a short LM fit; a fraction of a second per frame), or with
auto_search="thorough" the older engine.fit.auto_init.search_initial_pose (every hypothesis
with its own LM fit, per-finger refinement; ~30x slower); an array gives the poses the user
set (the app's drag, or a pose file), used as they are or, with search_articulation=True,
with their finger articulation searched first (engine.fit.auto_init.articulation_search:
the global pose kept, ~0.25 s per frame). The result says which was used (`init_method`).
Then engine.fit.personalize.Personalizer runs the schedule and the per-point residuals give
the report (rmse, mae, fraction within 2/5/10 mm).

Progress: fit_subject's and initial_poses' `progress(step, total, info)` first reports the
initialisation, with info {"phase": "initialising", "stage": "orienting" | "articulating"
| "refining" | "searching", "frame": i (1-based), "frames": F}, then the LM's iterations
(info with "energy", "stage", "iteration", ...).
"""
from __future__ import annotations

import os
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace

import numpy as np

from handstudio.engine.core.cancel import is_cancelled
from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.fit.auto_init import (ARTICULATION_BUDGET_S, articulation_search,
                                             search_initial_pose)
from handstudio.engine.fit.fast_init import fast_initial_pose
from handstudio.engine.fit.personalize import FitOptions, Personalizer, default_options
from handstudio.engine.fit.result import FitResult, error_stats
from handstudio.engine.fit.schedules import DEFAULT_FIT, fit_schedule
from handstudio.engine.model.hand_model import HandModel

MIN_FRAME_POINTS = 10
AUTO_SEARCHES = ("fast", "thorough")    # initial_poses' auto_search: fast_init / auto_init
INIT_STEPS = 100                        # progress steps per initialised frame
MAX_INIT_THREADS = 4                    # init_threads' cap


def init_threads() -> int:
    """Threads for initial_poses in a process that has the machine to itself: the cores it
    may use, at most MAX_INIT_THREADS (the search's Python parts hold the GIL: more threads
    gain little)."""
    try:
        cores = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):       # not on Linux
        cores = os.cpu_count() or 1
    return max(1, min(cores, MAX_INIT_THREADS))


def check_frame_sizes(frames) -> None:
    """Every frame has at least MIN_FRAME_POINTS points; else HandStudioError naming the
    frame (and, for a depth frame, the likely cause: a wrong depth unit)."""
    for i, f in enumerate(frames):
        if f.n_points < MIN_FRAME_POINTS:
            hint = ""
            if f.camera is not None:
                z = float(np.median(f.points[:, 2])) if f.n_points else float("nan")
                hint = (f"; the depth image left almost nothing after segmentation (points at "
                        f"{z:.2f} m): a wrong depth unit is the likely cause (check --depth-unit; "
                        f"the camera says {f.camera.depth_unit_m * 1000:g} mm per count)")
            raise HandStudioError(f"{f.source or f'frame {i}'}: a fit needs at least "
                                  f"{MIN_FRAME_POINTS} points per frame, this one has {f.n_points}{hint}")


def initial_poses(model: HandModel, frames, init="auto", beta=None, options=None, cancel=None,
                  search_articulation: bool = False,
                  search_budget_s: float | None = ARTICULATION_BUDGET_S, progress=None,
                  auto_search: str = "fast", threads: int = 1):
    """(thetas (F, D), beta (K,), method) for the frames.

    init: "auto" (an automatic search per frame, method "auto"), the poses the user set
    ((F, D) or (D,), method "user"), or a list of F entries, each a pose (D,) or None: the
    frames with None start from the automatic search, the others as user poses (method
    "user+auto" / "user+search+auto"; the app's "Start the fit from this pose" sets the
    pose of the frame it was set on). auto_search: "fast" (engine.fit.fast_init.
    fast_initial_pose, default) or "thorough" (engine.fit.auto_init.search_initial_pose,
    the older search, ~30x slower). search_articulation: with user poses, keep each pose's
    global placement and search its finger articulation (engine.fit.auto_init.
    articulation_search, search_budget_s per frame; method "user+search"; the searches'
    median shape estimate becomes the returned beta): for a rough
    start (a pose set by hand with the fingers not matched). Off by default: the other
    callers pass poses that are already fitted or searched (evaluation, the app's cancel
    path) and must be used as they are.

    progress(step, total, info): INIT_STEPS steps per frame searched, info {"phase":
    "initialising", "stage", "frame" (1-based: the frame reporting), "frames", "running"
    ([(frame, stage)] of the frames being searched now, sorted: more than one with
    threads)}; step is the sum over the frames, so it only grows. With a cancel token set, the
    search stops early: frames not yet searched start from the last pose found (the fit
    that follows then returns at once, "cancelled").

    threads: frames searched side by side (default 1; `init_threads()` for a process that
    fits one subject with the machine to itself, e.g. the CLI and the window's fit; the
    dataset and evaluation runs keep 1, their workers already fill the cores). The poses
    found do not depend on it.
    """

    check_frame_sizes(frames)

    if auto_search not in AUTO_SEARCHES:
        raise HandStudioError(f"initial poses: auto_search must be one of {AUTO_SEARCHES}, "
                              f"got {auto_search!r}")
    F, D = len(frames), model.n_dofs
    poses = _per_frame_poses(init, F, D)                  # (D,) arrays, None: automatic
    given = [f for f in range(F) if poses[f] is not None]
    th = np.zeros((F, D))
    for f in given:
        th[f] = poses[f]
    b = model.default_beta() if beta is None else np.array(beta, float)
    searched = (given if search_articulation else []) + [f for f in range(F) if poses[f] is None]
    total = INIT_STEPS * len(searched)

    lock = threading.Lock()
    done_steps = {}               # searched index -> its steps done (the bar shows the sum)
    running = {}                  # frame (1-based) -> its stage, for the frames searched now

    def frame_relay(k, f, stage):
        """progress for the k-th searched frame (frame f): its steps added to the others'
        (the bar moves forward also when frames are searched side by side on threads)."""
        def relay(step, n, info):
            if progress is None:
                return
            with lock:
                done_steps[k] = int(INIT_STEPS * min(step / max(n, 1), 1.0))
                now = info.get("stage", stage)
                if f + 1 in running:
                    running[f + 1] = now
                progress(min(sum(done_steps.values()), total), total,
                         {**info, "phase": "initialising", "stage": now, "frame": f + 1,
                          "frames": F, "running": sorted(running.items()) or [(f + 1, now)]})
        relay(0, 1, {"stage": stage})
        return relay

    if search_articulation and given:
        found = []
        for k, f in enumerate(given):
            if is_cancelled(cancel):
                break  # the remaining frames start from the poses given
            frame_relay(k, f, "articulating")
            th[f], info = articulation_search(model, frames[f], th[f], b, options,
                                              budget_s=search_budget_s, cancel=cancel)
            done_steps[k] = INIT_STEPS
            found.append(info["beta"])
        if found:   # the searches' shape estimates (median over frames) start the fit
            b = np.median(np.array(found), axis=0)
    auto = [f for f in range(F) if poses[f] is None]
    k0 = len(given) if search_articulation else 0
    bf_start = beta if not given else b
    poses_found = {}              # frame -> pose found
    sizes = {}

    def search(k, f):
        """The automatic pose of frame f (None when cancelled before it started and
        another frame's pose can stand in for it)."""
        if is_cancelled(cancel) and (poses_found or given):
            return None
        with lock:
            running[f + 1] = "orienting" if auto_search == "fast" else "searching"
        try:
            relay = frame_relay(k0 + k, f, "orienting" if auto_search == "fast"
                                else "searching")
            if auto_search == "fast":
                pose, bf, _ = fast_initial_pose(model, frames[f], bf_start, options=options,
                                                progress=relay, cancel=cancel)
            else:
                pose, bf, _ = search_initial_pose(model, frames[f], bf_start,
                                                  options=options, cancel=cancel)
        finally:
            with lock:
                running.pop(f + 1, None)
        with lock:
            poses_found[f] = pose
            sizes[f] = bf[0]
            done_steps[k0 + k] = INIT_STEPS
        return pose

    n_threads = max(1, min(int(threads), len(auto)))
    if n_threads == 1:
        for k, f in enumerate(auto):
            search(k, f)
    else:
        # frames are independent: searched side by side (the compiled kernels release the
        # GIL); the results do not depend on the number of threads

        with ThreadPoolExecutor(n_threads, thread_name_prefix="handstudio-init") as pool:
            list(pool.map(search, range(len(auto)), auto))
    # a frame not searched (cancelled) starts from the pose found before it; frames
    # before the first one found, from that one
    last = (th[given[0]].copy() if given else
            next((poses_found[f] for f in auto if f in poses_found), None))
    for f in auto:
        if f in poses_found:
            th[f] = poses_found[f]
            last = th[f].copy()
        elif last is not None:
            th[f] = last
    sizes = [sizes[f] for f in auto if f in sizes]
    if not given and sizes:        # every frame automatic: the size from their searches
        b[0] = float(np.median(sizes))
    return th, b, init_method(init, search_articulation)


def _per_frame_poses(init, F: int, D: int) -> list:
    """initial_poses' init as F entries: a pose (D,) each, or None (automatic)."""
    if isinstance(init, str):
        if init != "auto":
            raise HandStudioError(f"initial poses: 'auto' or poses, got {init!r}")
        return [None] * F
    if isinstance(init, (list, tuple)) and any(t is None for t in init):
        if len(init) != F:
            raise HandStudioError(f"initial poses: {len(init)} entries for {F} frames")
        out = [None if t is None else np.asarray(t, float) for t in init]
        for f, t in enumerate(out):
            if t is not None and t.shape != (D,):
                raise HandStudioError(f"initial pose of frame {f} must have {D} values, "
                                      f"got {t.shape}")
        return out
    th = np.array(init, float)
    if th.ndim == 1:
        th = np.tile(th, (F, 1))
    if th.shape != (F, D):
        raise HandStudioError(f"initial poses must be ({F}, {D}) or ({D},), got {th.shape}")
    return list(th)


def init_method(init, search_articulation: bool = False) -> str:
    """The label initial_poses gives its result (report["init"]): "auto", "user",
    "user+search", "user+auto" or "user+search+auto"."""
    if isinstance(init, str):
        return "auto"
    partly = isinstance(init, (list, tuple)) and any(t is None for t in init)
    return "user" + ("+search" if search_articulation else "") + ("+auto" if partly else "")


def fit_subject(model: HandModel, frames, init="auto", beta=None, options: FitOptions | None = None,
                progress=None, cancel=None, init_label: str | None = None,
                score_truth: bool = True, search_articulation: bool = False,
                search_budget_s: float | None = ARTICULATION_BUDGET_S,
                auto_search: str = "fast", init_threads: int = 1) -> FitResult:
    """Personalise `model` to a subject's frames (list of engine.data.frame.Frame).

    init / search_articulation / search_budget_s / auto_search: as initial_poses ("auto",
    or user poses, optionally with their finger articulation searched first:
    report["init"] says which); init_threads: its `threads`. progress gets the initialisation's steps first (module
    docstring), then the LM's; report["init_seconds"] is the initialisation's share of
    report["seconds"].

    When the frames come from `handstudio synth` (ground truth beside them) the report also
    holds report["ground_truth"] (engine.data.ground_truth.score_result).
    """
    if not frames:
        raise HandStudioError("no frames to fit")
    check_frame_sizes(frames)
    t0 = time.perf_counter()
    opts = options or default_options(model)
    thetas0, beta0, method = initial_poses(model, frames, init, beta, opts, cancel,
                                           search_articulation, search_budget_s, progress,
                                           auto_search, threads=init_threads)
    if init_label:
        method = init_label
    t_init = time.perf_counter() - t0
    pz = Personalizer(model, opts)
    rep = pz.fit(frames, thetas0, beta0, progress=progress, cancel=cancel, final=True)
    st = rep.state
    # the figures: every point's distance to the closest point of the fitted surface; the
    # lifted correspondences' own distances beside them, and how far above they are
    dist = rep.closest if rep.closest is not None else rep.distances
    report = error_stats(dist)
    excess = np.concatenate([a - b for a, b in zip(rep.distances, dist)]) * 1e3
    report.update({
        "distance": "closest point of the posed limit surface",
        "lifted": error_stats(rep.distances),
        "lifted_excess_mm": {"mean": float(excess.mean()) if len(excess) else 0.0,
                             "max": float(excess.max()) if len(excess) else 0.0},
        "global_update_changed": int(rep.global_changed),
        "beta": [float(x) for x in st.beta], "theta": st.thetas.tolist(),
        "dof_names": list(model.dof_names), "iterations": int(rep.iterations),
        "seconds": float(time.perf_counter() - t0), "init_seconds": float(t_init),
        "init": method, "energy": float(rep.energy),
        "terms": {k: float(v) for k, v in rep.terms.items()},
        "stopped": rep.reason, "converged": bool(rep.converged), "frames": len(frames),
        "per_frame": [error_stats([d]) for d in dist],
    })
    res = FitResult(model=model, beta=st.beta.copy(), thetas=st.thetas.copy(),
                     init_thetas=thetas0, init_method=method,
                     points=[np.asarray(f.points) for f in frames],
                     normals=[None if f.normals is None else np.asarray(f.normals) for f in frames],
                     faces=[np.asarray(x) for x in st.faces], barys=[np.asarray(x) for x in st.barys],
                     distances=list(dist), sources=tuple(f.source for f in frames),
                     report=report)
    if score_truth:
        from handstudio.engine.data.ground_truth import score_result
        gt = score_result(res)
        if gt is not None:
            report["ground_truth"] = gt
    return res
