"""Inverse kinematics of one finger: move a joint or a fingertip towards a 3D point.

The app's "drag a fingertip or a joint" (issue 6, Align) is a small bound-constrained
least-squares problem over the pose theta of PAPER.md eq. (4)-(6):

    min_{theta_C}  1/2 || g_b(theta) - x ||^2    s.t.  theta_min_i <= theta_i <= theta_max_i,

where g_b is the posed position of joint b (the translation of G_b, eq. 5-6; engine.
kinematics.posed_joints), x the target (3,) in the same world (camera) frame, and C the
*finger chain* of b: the joint DOFs of b's strict ancestors that lie below the root bone
(`chain_dofs`). The root (wrist) DOFs and the six global DOFs are never changed, so the
other fingers and the hand as a whole stay where they are; the DOFs of b's own bone and of
its descendants do not move g_b and are left as they are.

A fingertip is the joint of a bone without children: in the template (the WebXR hand
skeleton, engine/template.py) the "*-tip" bones, whose joint is the end of the distal
phalanx. `fingertips(model)` lists them.

Solver: projected Levenberg-Marquardt (damped Gauss-Newton) on the analytic Jacobian
    d g_b / d theta_j = w_j x (g_b - o_j)       (j in C)
with w_j the world axis of DOF j and o_j a point on it (engine.kinematics.Pose.dof_axes,
dof_origins; the same derivative as PoseJacobians.dJ_dtheta). Each iteration fixes the DOFs
that sit on a limit with the gradient pointing out of the box, takes a damped step on the
others, clips the result into the box and keeps it only if the distance went down (else
the damping grows). An unreachable target therefore ends at a local minimiser of the
distance inside the limits - the reachable point of the chain nearest to the target.
Cost on the template: a few hundredths of a millisecond per iteration (one compiled FK
pass); see `IKResult.iterations`.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from engine.errors import HandStudioError
from engine.hand_model import N_GLOBAL, HandModel
from engine.kinematics import forward_kinematics

RESTART_GAIN = 1e-4      # m: a restart's result replaces the warm one if this much closer

__all__ = ["IKResult", "chain_dofs", "fingertips", "draggable_joints", "joint_position",
           "chain_jacobian", "solve_ik"]


@dataclass(frozen=True, eq=False)
class IKResult:
    """Outcome of `solve_ik`.

    theta      : (D,) the new pose (only the entries `dofs` differ from the input's, and
                 those lie within [theta_min, theta_max])
    position   : (3,) the joint's posed position in the new pose (m)
    distance   : |position - target| (m)
    iterations : LM iterations taken
    reached    : distance <= the tolerance asked for
    dofs       : (n,) int, the chain DOFs that were free to move (indices into theta)
    """

    theta: np.ndarray
    position: np.ndarray
    distance: float
    iterations: int
    reached: bool
    dofs: np.ndarray


@functools.lru_cache(maxsize=64)
def _chain_cached(parents_b: bytes, dof_bone_b: bytes, joint: int) -> tuple:
    parents = np.frombuffer(parents_b, np.int64)
    dof_bone = np.frombuffer(dof_bone_b, np.int64)
    bones = []
    a = int(parents[joint])
    while a >= 0 and parents[a] >= 0:        # strict ancestors below the root
        bones.append(a)
        a = int(parents[a])
    sel = np.isin(dof_bone, bones) & (np.arange(len(dof_bone)) >= N_GLOBAL)
    return tuple(int(i) for i in np.nonzero(sel)[0])


def _check_joint(model: HandModel, joint) -> int:
    j = int(joint)
    if not 0 <= j < model.n_bones:
        raise HandStudioError(f"ik: joint index {joint!r} is out of range (the model has "
                              f"{model.n_bones} bones)")
    return j


def chain_dofs(model: HandModel, joint: int) -> np.ndarray:
    """Indices into theta (ascending) of the DOFs that move joint `joint` within its finger:
    the joint DOFs of its strict ancestors except the root bone's. (n,) int64, maybe empty
    (the wrist, the metacarpal joints)."""
    j = _check_joint(model, joint)
    return np.array(_chain_cached(np.ascontiguousarray(model.parents, np.int64).tobytes(),
                                  np.ascontiguousarray(model.dof_bone, np.int64).tobytes(), j),
                    np.int64)


def fingertips(model: HandModel) -> np.ndarray:
    """Bones without children whose finger chain can move them (the five "*-tip" bones of
    the template), ascending. (F,) int64."""
    parents = np.asarray(model.parents)
    has_child = np.zeros(model.n_bones, bool)
    has_child[parents[parents >= 0]] = True
    return np.array([b for b in range(model.n_bones)
                     if not has_child[b] and len(chain_dofs(model, b))], np.int64)


def draggable_joints(model: HandModel) -> np.ndarray:
    """Every joint a finger chain can move (tips and the inner finger joints), ascending."""
    return np.array([b for b in range(model.n_bones) if len(chain_dofs(model, b))], np.int64)


def joint_position(model: HandModel, theta, joint: int, beta=None) -> np.ndarray:
    """Posed position g_b (3,) of joint `joint`, eq. (5)-(6)."""
    return forward_kinematics(model, theta, beta).joints[_check_joint(model, joint)].copy()


def _jacobian(pose, joint: int, dofs: np.ndarray, dof_pos: np.ndarray) -> np.ndarray:
    # column j: w_j x (g_b - o_j), w_j / o_j = world axis / origin of DOF dofs[j]
    w = pose.dof_axes[dof_pos]                       # (n, 3)
    d = pose.joints[joint][None, :] - pose.dof_origins[dof_pos]
    return np.cross(w, d).T                          # (3, n)


def _dof_positions(model: HandModel, dofs: np.ndarray) -> np.ndarray:
    """Rows of Pose.dof_axes (ordered like the joint DOFs of theta[6:]) for theta indices."""
    joint_dofs = np.nonzero((np.asarray(model.dof_bone) >= 0)
                            & (np.arange(model.n_dofs) >= N_GLOBAL))[0]
    where = {int(d): i for i, d in enumerate(joint_dofs)}
    return np.array([where[int(d)] for d in dofs], np.int64)


def chain_jacobian(model: HandModel, theta, joint: int, beta=None, dofs=None) -> tuple:
    """Joint position and its analytic derivative w.r.t. the chain DOFs.

    theta (D,), beta (K,); dofs (n,) indices into theta (default `chain_dofs(joint)`; any
    joint DOFs may be given). Returns (g (3,), J (3, n)) with J[:, j] = d g_b / d theta_dofs[j]
    = w_j x (g_b - o_j) (zero for DOFs that do not move the joint).
    """
    j = _check_joint(model, joint)
    dofs = chain_dofs(model, j) if dofs is None else np.asarray(dofs, np.int64).reshape(-1)
    if np.any(dofs < N_GLOBAL) or np.any(np.asarray(model.dof_bone)[dofs] < 0):
        raise HandStudioError("ik: chain_jacobian takes joint DOFs only (not the global six)")
    pose = forward_kinematics(model, theta, beta)
    J = _jacobian(pose, j, dofs, _dof_positions(model, dofs))
    anc = np.zeros(model.n_bones, bool)              # DOFs of non-ancestors do not move g_b
    a = int(model.parents[j])
    while a >= 0:
        anc[a] = True
        a = int(model.parents[a])
    J[:, ~anc[np.asarray(model.dof_bone)[dofs]]] = 0.0
    return pose.joints[j].copy(), J


def solve_ik(model: HandModel, theta, joint: int, target, beta=None, *,
             max_iterations: int = 40, tolerance: float = 1e-5, damping: float = 1e-4,
             restart: bool = True) -> IKResult:
    """Move joint `joint` (a bone index; a fingertip for a "*-tip" bone) towards `target`.

    theta (D,) the current pose, target (3,) world point (m), beta (K,) the shape (default
    (1, 0, ...)). Only the finger chain `chain_dofs(model, joint)` changes; those DOFs are
    first clipped into [theta_min, theta_max] and stay there. Projected Levenberg-Marquardt
    (see the module docstring) stops when the distance is below `tolerance` (m), when no
    step lowers it any more, or after `max_iterations`. `damping` is the initial LM lambda
    relative to the largest diagonal entry of J^T J. With `restart`, a solve that stops
    short of the target is repeated from the middle of the chain's limit box (the limits
    make the thumb's distance landscape have corner minima) and the closer result is kept
    (the warm one unless the other is RESTART_GAIN closer, so a drag does not flicker).
    Returns an IKResult; a joint without a chain (the wrist) comes back unchanged.
    """
    j = _check_joint(model, joint)
    theta = np.array(theta, float).reshape(-1)
    if theta.shape[0] != model.n_dofs:
        raise HandStudioError(f"ik: theta has {theta.shape[0]} entries, the model has "
                              f"D = {model.n_dofs}")
    x = np.asarray(target, float).reshape(-1)
    if x.shape != (3,) or not np.all(np.isfinite(x)):
        raise HandStudioError(f"ik: the target must be a finite 3D point, got {target!r}")
    dofs = chain_dofs(model, j)
    lo = np.asarray(model.theta_min, float)[dofs]
    hi = np.asarray(model.theta_max, float)[dofs]
    theta[dofs] = np.clip(theta[dofs], lo, hi)
    args = (model, j, x, beta, dofs, lo, hi, max_iterations, tolerance, damping)
    best = _lm(theta, *args)
    if restart and not best.reached and len(dofs):
        mid = theta.copy()
        mid[dofs] = 0.5 * (lo + hi)
        other = _lm(mid, *args)
        if other.distance < best.distance - RESTART_GAIN:
            best = IKResult(other.theta, other.position, other.distance,
                            best.iterations + other.iterations, other.reached, dofs)
    return best


def _lm(theta, model, j, x, beta, dofs, lo, hi, max_iterations, tolerance, damping
        ) -> IKResult:
    """Projected LM from `theta` (chain DOFs inside the box), see `solve_ik`."""
    pos = _dof_positions(model, dofs)
    pose = forward_kinematics(model, theta, beta)
    r = pose.joints[j] - x
    cost = float(r @ r)
    it = 0
    if len(dofs) == 0:
        return IKResult(theta, pose.joints[j].copy(), float(np.sqrt(cost)), 0,
                        bool(np.sqrt(cost) <= tolerance), dofs)
    lam = None
    tol2 = tolerance * tolerance
    eye = np.eye(len(dofs))
    while it < max_iterations and cost > tol2:
        it += 1
        J = _jacobian(pose, j, dofs, pos)            # (3, n)
        g = J.T @ r                                  # gradient of cost / 2
        t = theta[dofs]
        # 1. active set: at a limit with the descent direction -g pointing outwards
        active = ((t <= lo) & (g > 0)) | ((t >= hi) & (g < 0))
        free = ~active
        if not np.any(free):
            break
        Jf = J[:, free]
        A = Jf.T @ Jf
        if lam is None:
            lam = damping * max(float(np.max(np.diag(A))), 1e-12)
        gf = g[free]
        improved = False
        for _ in range(12):
            # 2. damped Gauss-Newton step on the free DOFs, clipped into the box
            step = np.linalg.solve(A + lam * eye[:len(gf), :len(gf)], -gf)
            t_new = t.copy()
            t_new[free] += step
            t_new = np.clip(t_new, lo, hi)
            th_new = theta.copy()
            th_new[dofs] = t_new
            pose_new = forward_kinematics(model, th_new, beta)
            r_new = pose_new.joints[j] - x
            c_new = float(r_new @ r_new)
            if c_new < cost:
                theta, pose, r = th_new, pose_new, r_new
                small = cost - c_new <= 1e-12 * max(cost, 1e-30) or \
                    float(np.max(np.abs(t_new - t))) < 1e-10
                cost = c_new
                lam = max(lam * 0.3, 1e-15)
                improved = not small
                break
            lam *= 10.0
        if not improved:
            break
    d = float(np.sqrt(cost))
    return IKResult(theta, pose.joints[j].copy(), d, it, bool(d <= tolerance), dofs)
