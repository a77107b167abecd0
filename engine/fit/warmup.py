"""Compile the fitting's numba kernels once per process, in one thread (engine.core.warmup
says why). engine.learn.trainer.compile_training_kernels does the same for the training.

With the disk cache warm this takes about a second; cold, the compilation itself (~20 s),
which the first fit would pay anyway.
"""
from __future__ import annotations

import numpy as np

from handstudio.engine.core.warmup import once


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


def compile_kernels() -> None:
    """Run a tiny fit once (idempotent, thread-safe; engine.core.warmup.once)."""
    once("fit", _exercise)


def _exercise() -> None:
    from handstudio.engine.fit.subject import fit_subject
    from handstudio.engine.model.template import load_template

    model = load_template()
    theta = warm_pose(model)
    fit_subject(model, [tiny_frame(model, theta)], init=theta[None, :], score_truth=False)
