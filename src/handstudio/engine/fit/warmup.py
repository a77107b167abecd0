"""Compile the fitting's numba kernels once per process, in one thread (engine.core.warmup
says why), and tell whether numba's on-disk cache already holds them.
engine.learn.trainer.compile_training_kernels does the same for the training.

With the disk cache warm this takes about a second; cold, the compilation itself (tens of
seconds on two cores), which the first fit would pay anyway. `kernels_cached()` lets a
caller say so before it happens (the CLI prints a line, the window a status message).
"""
from __future__ import annotations

import importlib

import numpy as np

from handstudio.engine.core.warmup import once

# the compiled kernels an automatic fit of depth frames calls (their first calls compile;
# tests/engine/test_warmup.py checks that the warm-up compiles exactly these)
FIT_KERNELS = {
    "handstudio.engine.model.kinematics": ("_dtheta_kernel", "_fk_kernel"),
    "handstudio.engine.surface.kernels": ("_point_weights", "stencil_kernel", "evaluate_kernel",
                                          "walk_kernel"),
    "handstudio.engine.fit.kernels": ("terms_kernel", "_u_terms", "refine_u_kernel",
                                      "linearize_kernel", "schur_point_kernel"),
    "handstudio.engine.fit.init_kernels": ("_score_one", "scores_kernel", "_rotvec_matrix",
                                           "_solve_spd", "icp_kernel", "posed_samples_kernel",
                                           "icp_system_kernel"),
    "handstudio.engine.data.depth_kernels": ("surface_mask_nb", "label_stats_nb", "_root",
                                             "grid_dijkstra_nb"),
}


def tiny_frame(model, theta):
    """A 60-point frame of the model's front side in pose theta (D,), for warm-ups."""
    from handstudio.engine.data.frame import Frame
    from handstudio.engine.model.kinematics import pose_vertices
    from handstudio.engine.surface.loop import surface_for

    surf = surface_for(model.faces, model.n_vertices)
    P = pose_vertices(model, theta, model.default_beta())
    faces, barys = surf.sample(P, 200, 0)
    ev = surf.evaluate(faces, barys, P)
    front = np.flatnonzero(np.einsum("ni,ni->n", ev.normals, ev.points) < 0)[:60]
    return Frame(ev.points[front], ev.normals[front])


def warm_pose(model):
    """A pose (D,) facing a depth camera 0.5 m away."""
    theta = model.zero_pose()
    theta[0:3] = [np.pi, 0.0, 0.0]
    theta[3:6] = [0.0, 0.0, 0.5]
    return theta


def _dispatchers():
    """The numba dispatchers of FIT_KERNELS."""
    out = []
    for name, kernels in FIT_KERNELS.items():
        mod = importlib.import_module(name)
        out += [getattr(mod, k) for k in kernels]
    return out


def kernels_cached() -> bool | None:
    """True when numba's on-disk cache holds a compiled version of every kernel of
    FIT_KERNELS for their current source (the first fit then loads them in about a
    second), False when one is missing (a fresh install: the first fit compiles them), None
    when it cannot tell (numba's cache layout is its own; this reads its index files)."""
    try:
        found = _dispatchers()
        if not found:
            return None
        return all(bool(d._cache._cache_file._load_index()) for d in found)
    except Exception:   # noqa: BLE001 - numba internals changed: unknown, not an error
        return None


def compile_kernels() -> None:
    """Run a tiny automatic initialisation and fit once (idempotent, thread-safe;
    engine.core.warmup.once)."""
    once("fit", _exercise)


PARTS = ("fit", "init")     # compile_kernels' work in two halves of about equal cost


def compile_kernels_in_parallel() -> None:
    """compile_kernels with its compilation split over two spawned child processes (the
    fit's kernels; the initialisation's, the correspondence update's and the depth
    pipeline's), which fill numba's on-disk cache side by side on two cores; then
    compile_kernels here loads them from it (about a second). For a fresh install's first
    run, where compiling is most of the wait. The kernels both halves need (posing and the
    limit surface) are compiled by the first while the second compiles the depth kernels;
    it then loads them from the cache instead of compiling them a second time. A child
    that fails leaves its kernels to this process; in a daemonic process (which may not
    start children) it is compile_kernels."""
    import multiprocessing as mp

    if mp.current_process().daemon:     # a daemonic process may not have children
        compile_kernels()
        return
    ctx = mp.get_context("spawn")
    shared_ready = ctx.Event()
    procs = [ctx.Process(target=_exercise, args=(part, shared_ready),
                         name=f"handstudio-compile-{part}", daemon=True) for part in PARTS]
    for p in procs:
        p.start()
    try:
        for p in procs:
            p.join()
    finally:
        for p in procs:
            if p.is_alive():
                p.terminate()
    compile_kernels()


SHARED_WAIT_S = 300.0     # how long the "init" half waits for the shared kernels at most


def _exercise(part: str | None = None, shared_ready=None) -> None:
    """The warm-up's calls: the fit's (part "fit"), the initialisation's, the
    correspondence update's and the depth pipeline's (part "init"), or all (None).
    shared_ready (a multiprocessing Event, or None): part "fit" sets it once the shared
    kernels (posing, the limit surface) are compiled and cached; part "init" waits for it
    (at most SHARED_WAIT_S) after the depth kernels, which need none of them."""
    from handstudio.engine.fit.fast_init import FastInitOptions, fast_initial_pose
    from handstudio.engine.fit.subject import fit_subject
    from handstudio.engine.model.template import load_template

    model = load_template()
    theta = warm_pose(model)
    if part == "init":
        _exercise_depth()
        if shared_ready is not None:
            shared_ready.wait(SHARED_WAIT_S)
    try:
        frame = tiny_frame(model, theta)
    finally:
        if part == "fit" and shared_ready is not None:
            shared_ready.set()
    if part == "init":
        _exercise_refinement(model, theta, frame)
        # without its short LM fit (the fit's kernels): the other part compiles those
        fast_initial_pose(model, frame, config=FastInitOptions(refine=0))
    if part in (None, "fit"):
        fit_subject(model, [frame], init=theta[None, :], score_truth=False)
    if part is None:
        fast_initial_pose(model, frame)
        _exercise_depth()


def _exercise_refinement(model, theta, frame) -> None:
    """The correspondence update's kernels. A fit first calls them after its first
    iterations, so this half usually compiles them before the "fit" half gets there, which
    then loads them from the cache (if not, both compile them: slower, still correct)."""
    from handstudio.engine.fit.energy import TermWeights, refine_correspondences
    from handstudio.engine.model.kinematics import pose_vertices
    from handstudio.engine.surface.loop import surface_for

    surf = surface_for(model.faces, model.n_vertices)
    P = pose_vertices(model, theta, model.default_beta())
    face, bary = surf.sample(P, len(frame.points), 1)
    Mn = np.tile(np.eye(3), (len(frame.points), 1, 1))     # (N, 3, 3) ray metrics
    refine_correspondences(surf, surf.refine(P), face, bary, frame.points, frame.normals, Mn,
                           TermWeights())


def _exercise_depth() -> None:
    """The depth pipeline's kernels (segmentation, normals) on a small synthetic image: an
    arm-sized slab 0.5 m away in front of a wall, cut by the image border (so the automatic
    segmentation searches its end geodesically, as for a hand with its forearm)."""
    from handstudio.engine.core.errors import HandStudioError
    from handstudio.engine.data.camera import Camera
    from handstudio.engine.data.depth import DepthOptions, depth_to_frame

    cam = Camera(width=96, height=96, fx=120.0, fy=120.0, cx=48.0, cy=48.0, name="warm-up")
    z = np.full((96, 96), 1.2, np.float32)
    z[36:60, 0:84] = 0.5
    try:
        depth_to_frame(z, cam, DepthOptions(max_points=200), source="warm-up")
    except HandStudioError:
        pass        # the slab need not pass as a hand: the kernels ran
