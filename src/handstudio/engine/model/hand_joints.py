"""The fitted hand's joints in the 21-point layout of the public datasets
(engine.model.joint_layout), for comparing a fit with joint annotations.

    J = hand_joints(model, theta, beta)          # (21, 3) metres, camera frame

Wrist, MCP, PIP, DIP (thumb: CMC, MCP, IP) are the posed skeleton's joint centres
(engine.model.kinematics.posed_joints, eq. 5-6): the heads of the bones named in
joint_layout.joint_bones(). Fingertips are on the skin: a dataset's tip annotation is the
end of the finger, while the model's "*-tip" bones end about 10 mm inside it. Each tip is a
fixed point of the limit surface, S(u_tip; P(theta, beta)) (eq. 7-8): u_tip is where the
ray from the distal joint along the distal bone (towards the "*-tip" bone's head) leaves
the limit surface of the template at rest (its last crossing of the level-3 limit mesh,
taken as the domain coordinate of that fine triangle, as engine.data.synth renders
pixels). Fixed in the surface's domain, the tip moves with the skin under any pose and
shape; every model with the template's topology shares the same u_tip, so a fitted model
and a synthetic subject's true model name the same point of the hand.
"""
from __future__ import annotations

import numpy as np

from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.model.hand_model import HandModel
from handstudio.engine.model.joint_layout import FINGERS, JOINT_NAMES, TIPS, joint_bones
from handstudio.engine.model.kinematics import pose_vertices, posed_joints
from handstudio.engine.model.template import load_template
from handstudio.engine.surface.loop import surface_for

TIP_LEVEL = 3


def _ray_exit(origin, direction, X, F):
    """(fine face, (b1, b2)) of the farthest intersection of a ray with mesh (X, F), or None."""
    a, b, c = X[F[:, 0]], X[F[:, 1]], X[F[:, 2]]
    e1, e2 = b - a, c - a
    p = np.cross(direction, e2)
    det = np.einsum("ij,ij->i", e1, p)
    ok = np.abs(det) > 1e-18
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    s = origin - a
    u = np.einsum("ij,ij->i", s, p) * inv
    q = np.cross(s, e1)
    v = (q @ direction) * inv
    t = np.einsum("ij,ij->i", e2, q) * inv
    hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0)
    if not hit.any():
        return None
    k = np.flatnonzero(hit)[np.argmax(t[hit])]
    return int(k), (float(u[k]), float(v[k]))


def _tip_coordinates(model: HandModel) -> tuple:
    """u_tip of `model` from its own mean shape V_1, L_1 (module docstring)."""
    surf = surface_for(model)
    L, bones, parents = model.L[0], model.bone_names, model.parents
    A, Ff, _, _ = surf.limit_mesh_operator(TIP_LEVEL)
    X = np.asarray(A @ model.V[0])
    corners = surf.fine_corners(TIP_LEVEL)
    face = np.zeros(len(FINGERS), dtype=np.int64)
    bary = np.zeros((len(FINGERS), 2))
    names = list(bones)
    for i, f in enumerate(FINGERS):
        tip = names.index(joint_bones()[TIPS[i]])
        distal = int(parents[tip])
        d = L[tip] - L[distal]
        hit = _ray_exit(L[distal], d / np.linalg.norm(d), X, Ff)
        if hit is None:
            raise HandStudioError(f"the {f}'s distal bone does not leave the hand's surface")
        k, (b1, b2) = hit
        C = corners[k]
        face[i] = k // (4 ** TIP_LEVEL)
        bary[i] = (1.0 - b1 - b2) * C[0] + b1 * C[1] + b2 * C[2]
    return face, bary


def _template_tips(model: HandModel):
    """The template's u_tip when `model` has the topology of its side's template, else None."""
    t = load_template(side=model.side)
    if t.n_vertices == model.n_vertices and np.array_equal(t.faces, model.faces):
        return t.cache.basis.get("tip_coordinates", lambda: _tip_coordinates(t))
    return None


def tip_coordinates(model: HandModel) -> tuple:
    """(face (5,), bary (5, 2)): the fingertips' surface coordinates u_tip (module
    docstring), thumb to pinky; from the template of the model's side when the model has
    its topology, else from the model's own mean shape. Kept in the model's cache."""
    got = model.cache.topology.get("template_tip_coordinates", lambda: _template_tips(model))
    if got is not None:
        return got
    return model.cache.basis.get("tip_coordinates", lambda: _tip_coordinates(model))


def _bone_indices(model: HandModel) -> np.ndarray:
    names = list(model.bone_names)
    try:
        return np.array([names.index(b) for b in joint_bones()])
    except ValueError as e:
        raise HandStudioError(f"the model lacks a bone of the joint layout ({e})") from None


def hand_joints(model: HandModel, theta, beta=None) -> np.ndarray:
    """(21, 3) metres: the joints of the posed hand in the layout's order (JOINT_NAMES)."""
    bones = _bone_indices(model)
    G = posed_joints(model, theta, beta)
    out = np.asarray(G, dtype=np.float64)[bones].copy()
    face, bary = tip_coordinates(model)
    P = pose_vertices(model, theta, beta)
    out[list(TIPS)] = surface_for(model).evaluate(face, bary, P).points
    return out


def joints_of_frames(model: HandModel, thetas, beta=None) -> np.ndarray:
    """(F, 21, 3) metres for F poses (F, D) with one shape beta (K,)."""
    th = np.asarray(thetas, dtype=np.float64).reshape(-1, model.n_dofs)
    return np.stack([hand_joints(model, t, beta) for t in th]) if len(th) else np.zeros((0, len(JOINT_NAMES), 3))
