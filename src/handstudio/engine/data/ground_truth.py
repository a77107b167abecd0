"""Scoring a fit against the ground truth `handstudio synth` writes beside its frames.

For a frame file SUBJECT/recording/NNNNNN.ext the truth is SUBJECT/truth/NNNNNN.npz (theta,
the noise-free surface points, their correspondences) and the subject's true shape is
SUBJECT/true_model.npz (or SUBJECT/truth/shape.npz: rest vertices and joints in the
template's topology). See docs/synthetic-data.md.

Scores (millimetres, degrees):
    surface_rmse_mm / surface_mae_mm : the true visible surface points (S(u) of the true
                                       posed model at each hand point's u; noise and flying
                                       pixels left out) to the fitted posed limit surface
    mesh_rmse_mm / mesh_max_mm       : fitted vs true posed limit mesh, vertex by vertex
                                       (same topology: the whole hand, hidden parts too)
    joint_mae_deg                    : mean |theta_fit - theta_true| over the joint DOFs
"""
from __future__ import annotations

from pathlib import Path

import igl
import numpy as np

from handstudio.engine.core import guard
from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.model.hand_model import load_model
from handstudio.engine.model.kinematics import pose_vertices
from handstudio.engine.surface.loop import surface_for


def truth_paths(source) -> tuple | None:
    """(truth frame .npz, true model path or shape .npz) for a synthetic frame, else None."""
    p = Path(str(source))
    subject = p.parent.parent
    t = subject / "truth" / (p.stem + ".npz")
    if not t.is_file():
        return None
    model = subject / "true_model.npz"
    if not model.is_file():
        model = subject / "truth" / "shape.npz"
        if not model.is_file():
            return None
    return t, model


def _true_model(path, template_like):
    path = Path(path)
    if path.name == "true_model.npz":
        return load_model(path)
    z = guard.load_npz(path, guard.TRUTH_LIMITS, "ground-truth file", ("rest_vertices", "rest_joints"))
    if "rest_vertices" not in z or "rest_joints" not in z:
        raise HandStudioError(f"{path}: ground-truth shape file lacks rest_vertices/rest_joints")
    V, L = z["rest_vertices"].astype(float), z["rest_joints"].astype(float)
    if V.shape != template_like.V.shape[1:] or L.shape != template_like.L.shape[1:]:
        raise HandStudioError(f"{path}: true shape does not match the model's topology")
    return template_like.with_basis(V[None], L[None])


def load_truths(sources, model) -> list:
    """The ground truth of each frame source (`handstudio synth` files beside it): a list of
    (theta (D,), face (N,), bary (N, 2), true HandModel) or None where a frame has none.
    Reads files; score_result does the arithmetic (so a worker can score what the reader
    loaded)."""
    out, models = [], {}
    for src in sources:
        tp = truth_paths(src)
        if tp is None:
            out.append(None)
            continue
        tframe, tmodel = tp
        z = guard.load_npz(tframe, guard.TRUTH_LIMITS, "ground-truth file", ("theta", "face", "bary"))
        if len(z) != 3:
            raise HandStudioError(f"{tframe}: ground-truth frame lacks theta/face/bary")
        if tmodel not in models:
            models[tmodel] = _true_model(tmodel, model)
        out.append((z["theta"].astype(float), z["face"].astype(np.int64),
                    z["bary"].astype(float), models[tmodel]))
    return out


def score_result(result, level: int = 3, truths=None) -> dict | None:
    """Ground-truth scores of a FitResult whose frames come from `handstudio synth`.
    truths: load_truths(result.sources, result.model) when already read (default: read
    here).

    Returns None when no frame has ground truth beside it.
    """
    model = result.model
    if truths is None:
        truths = load_truths(result.sources, model)
    if not any(t is not None for t in truths):
        return None
    surf = surface_for(model)
    A, F, _, _ = surf.limit_mesh_operator(level)
    per = []
    for f, tr in enumerate(truths):
        if tr is None:
            continue
        theta_t, face_t, bary_t, true = tr
        if true.n_vertices != model.n_vertices or theta_t.shape != (model.n_dofs,):
            continue
        Xf = np.asarray(A @ pose_vertices(model, result.thetas[f], result.beta))
        Pt = pose_vertices(true, theta_t, true.default_beta())
        Xt = np.asarray(A @ Pt)
        # the true surface points S(u) of the hand's points: with --noise the stored points
        # are the noisy observations and include flying pixels off the hand (face -1)
        hand = face_t >= 0
        if not hand.any():
            continue
        pts_t = surface_for(true).evaluate(face_t[hand], bary_t[hand], Pt).points
        d2, _, _ = igl.point_mesh_squared_distance(pts_t, Xf, F)
        ds = np.sqrt(d2) * 1000.0
        dv = np.linalg.norm(Xf - Xt, axis=1) * 1000.0
        joints = model.dof_bone >= 0
        dj = np.degrees(np.abs(result.thetas[f][joints] - theta_t[joints]))
        per.append({"frame": f, "surface_rmse_mm": float(np.sqrt(np.mean(ds ** 2))),
                    "surface_mae_mm": float(np.mean(ds)),
                    "mesh_rmse_mm": float(np.sqrt(np.mean(dv ** 2))),
                    "mesh_max_mm": float(dv.max()), "joint_mae_deg": float(dj.mean())})
    if not per:
        return None
    keys = ("surface_rmse_mm", "surface_mae_mm", "mesh_rmse_mm", "mesh_max_mm", "joint_mae_deg")
    out = {k: float(np.mean([p[k] for p in per])) for k in keys}
    out["frames_scored"] = len(per)
    out["per_frame"] = per
    return out
