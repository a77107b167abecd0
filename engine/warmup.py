"""Compile the engine's numba kernels once per process, in one thread, before threads use them.

The kernels (engine.fit_kernels, loop_kernels, train_kernels, kinematics) are compiled on
their first call and cached on disk (`cache=True`). When several threads of one process
make that first call at once (the worker threads of an in-process Dask cluster in the
evaluation, the training's thread pool), they queue on numba's compiler lock, and the
fresh-install test run hung twice there with the GIL held by no Python thread. The third
such hang showed the holder: the main thread inside a Qt destructor, deadlocked with a Dask
thread whose automatic garbage collection was freeing Qt widgets (fixed in the app by
app.main_thread_gc). The warm-up stays: it keeps the compilation out of the threads.

compile_kernels() runs a tiny training (every stage kind of Algorithm 1, one LM iteration
each) and a tiny fit in the calling thread, under a process-wide lock, so the threads that
follow find every kernel compiled. With the disk cache warm it takes about a second; cold,
the compilation itself (~20 s), which the first fit or training would pay anyway.
"""
from __future__ import annotations

import threading

import numpy as np

_LOCK = threading.RLock()
_STATE = {"done": False, "running": False}


def compile_kernels() -> None:
    """Run the kernels once (idempotent, thread-safe; calls made while it runs, from the
    warm-up itself, return at once)."""
    with _LOCK:
        if _STATE["done"] or _STATE["running"]:
            return
        _STATE["running"] = True
        try:
            _exercise()
            _STATE["done"] = True
        finally:
            _STATE["running"] = False


def _exercise() -> None:
    from dataclasses import replace

    from engine.fit_subject import default_options, fit_subject
    from engine.frame import Frame
    from engine.kinematics import pose_vertices
    from engine.loop_surface import surface_for
    from engine.personalize import Stage
    from engine.template import load_template
    from engine.train import TrainOptions, Trainer

    model = load_template()
    theta = model.zero_pose()
    theta[0:3] = [np.pi, 0.0, 0.0]
    theta[3:6] = [0.0, 0.0, 0.5]
    surf = surface_for(model.faces, model.n_vertices)
    P = pose_vertices(model, theta, model.default_beta())
    faces, barys = surf.sample(P, 200, 0)
    ev = surf.evaluate(faces, barys, P)
    front = np.flatnonzero(np.einsum("ni,ni->n", ev.normals, ev.points) < 0)[:60]
    frame = Frame(ev.points[front], ev.normals[front])
    fit_subject(model, [frame], init=theta[None, :], score_truth=False)
    sched = (Stage(1, 1, "cauchy", ("theta", "beta")),
             Stage(1, 1, "gm", ("theta", "beta", "model")),
             Stage(1, 1, "gm", ("theta", "beta", "model", "skin")))
    opts = TrainOptions(K=2, fit=replace(default_options(model), schedule=sched),
                        schedule=sched, pcg_iterations=2, threads=1)
    tr = Trainer(model, [[frame]], opts)
    tr.run(tr.initial_state(thetas=[theta[None, :]]))
