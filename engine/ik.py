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
the damping grows). When the target is out of reach the residual stays large and
Gauss-Newton converges only linearly, so the last steps use the full Hessian
J^T J + sum_k r_k d2 g_k, with the exact second derivatives
    d2 g_b / d theta_u d theta_d = w_u x (w_d x (g_b - o_d))    (u nearer the root than d)
(`chain_hessian`). The result is a point where the residual is normal to every direction
the chain can still move in: the reachable point nearest to the target. The joint limits
give the thumb corner minima, so a solve stuck on a limit short of the target is retried
once from the middle of the limit box (`solve_ik`, `restart`).
Cost on the template: one compiled FK pass (~0.03-0.05 ms) per trial step; a drag step
(warm start, target a few mm away) takes ~5 of them, an out-of-reach target ~20-30.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from engine.errors import HandStudioError
from engine.hand_model import N_GLOBAL, HandModel
from engine.kinematics import forward_kinematics

RESTART_GAIN = 1e-4      # m: a restart's result replaces the warm one if this much closer
RESTART_ITERATIONS = 12  # the restart's iteration budget (it only has to find the basin)
NEWTON_ITERATIONS = 8    # full-Newton polishing steps for an out-of-reach target
GN_STALL = 1e-5          # m: a Gauss-Newton step less than this much closer ends GN
STALL = 1e-9             # m: a step that brings the joint less than this much closer ends it
GRAD_TOL = 1e-4          # ...as does |J^T r| <= GRAD_TOL |J| |r| (r within 0.006 deg of normal)

__all__ = ["IKResult", "chain_dofs", "fingertips", "draggable_joints", "joint_position",
           "chain_jacobian", "chain_hessian", "solve_ik"]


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


def _second(pose, joint: int, dofs: np.ndarray, dof_pos: np.ndarray, rank: np.ndarray
            ) -> np.ndarray:
    # d2 g_b / dtheta_a dtheta_c = w_u x (w_d x (g_b - o_d)), u / d = the upstream /
    # downstream one of a, c (rotating about w_u turns w_d, o_d and g_b rigidly; Jacobi)
    w = pose.dof_axes[dof_pos]                                   # (n, 3)
    wv = np.cross(w, pose.joints[joint][None, :] - pose.dof_origins[dof_pos])   # (n, 3)
    n = len(dofs)
    a, c = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    up = np.where(rank[a] <= rank[c], a, c)
    dn = np.where(rank[a] <= rank[c], c, a)
    return np.cross(w[up], wv[dn])                               # (n, n, 3)


def _upstream_rank(model: HandModel, dofs: np.ndarray) -> np.ndarray:
    """Order of the chain DOFs from the root outwards: by bone depth, then table order
    (a bone's earlier DOF turns the axes of its later ones, eq. 4)."""
    parents = np.asarray(model.parents)
    depth = np.zeros(model.n_bones, np.int64)
    for b in range(model.n_bones):
        depth[b] = 0 if parents[b] < 0 else depth[parents[b]] + 1
    key = depth[np.asarray(model.dof_bone)[dofs]] * (model.n_dofs + 1) + dofs
    return np.argsort(np.argsort(key, kind="stable"), kind="stable")


def chain_hessian(model: HandModel, theta, joint: int, beta=None) -> tuple:
    """Joint position, Jacobian and second derivatives w.r.t. its chain DOFs.

    Returns (g (3,), J (3, n), T (n, n, 3)) for dofs = chain_dofs(joint):
    T[a, c] = d2 g_b / dtheta_a dtheta_c = w_u x (w_d x (g_b - o_d)), where u is whichever
    of the two DOFs is nearer the root (its rotation turns the other's axis) and d the other.
    """
    j = _check_joint(model, joint)
    dofs = chain_dofs(model, j)
    pose = forward_kinematics(model, theta, beta)
    pos = _dof_positions(model, dofs)
    return (pose.joints[j].copy(), _jacobian(pose, j, dofs, pos),
            _second(pose, j, dofs, pos, _upstream_rank(model, dofs)))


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
    relative to the largest diagonal entry of J^T J. A target out of reach is finished by
    a few full-Newton steps (`chain_hessian`). With `restart`, a solve that stops short of
    the target with a DOF on a limit is repeated from the middle of the chain's limit box
    (the limits give the thumb's distance corner minima) and the closer result is kept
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
    args = (model, j, x, beta, dofs, lo, hi)
    opts = (tolerance, damping)

    def polish(res):
        # out of reach: a few full-Newton steps from the Gauss-Newton point (GN converges
        # only linearly when the residual stays large)
        if res.reached or not len(dofs):
            return res
        more = _lm(res.theta, *args, NEWTON_ITERATIONS, *opts, newton=True)
        return IKResult(more.theta, more.position, more.distance,
                        res.iterations + more.iterations, more.reached, dofs)

    best = polish(_lm(theta, *args, max_iterations, *opts))
    t = best.theta[dofs]
    if restart and not best.reached and np.any((t <= lo) | (t >= hi)):
        # stuck on a limit short of the target (where the corner minima are): try again
        mid = theta.copy()
        mid[dofs] = 0.5 * (lo + hi)
        other = _lm(mid, *args, min(max_iterations, RESTART_ITERATIONS), *opts)
        if other.distance < best.distance - RESTART_GAIN:
            if not other.reached:                     # finish in the better basin
                more = polish(_lm(other.theta, *args, max_iterations, *opts))
                other = IKResult(more.theta, more.position, more.distance,
                                 other.iterations + more.iterations, more.reached, dofs)
            best = IKResult(other.theta, other.position, other.distance,
                            best.iterations + other.iterations, other.reached, dofs)
    return best


def _lm(theta, model, j, x, beta, dofs, lo, hi, max_iterations, tolerance, damping,
        newton: bool = False) -> IKResult:
    """Projected Levenberg-Marquardt from `theta` (chain DOFs inside the box), see
    `solve_ik`: Gauss-Newton (J^T J), or with `newton` the full Hessian of the distance
    (falling back to J^T J where it is indefinite)."""
    pos = _dof_positions(model, dofs)
    rank = _upstream_rank(model, dofs) if newton else None
    pose = forward_kinematics(model, theta, beta)
    r = pose.joints[j] - x
    cost = float(r @ r)
    it = 0
    if len(dofs) == 0:
        return IKResult(theta, pose.joints[j].copy(), float(np.sqrt(cost)), 0,
                        bool(np.sqrt(cost) <= tolerance), dofs)
    lam = None
    tol2 = tolerance * tolerance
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
        # converged: the residual is (almost) normal to the chain's reachable directions
        if np.abs(g[free]).max() <= GRAD_TOL * np.abs(J).max() * np.sqrt(cost):
            break
        # 2. Hessian of cost / 2: J^T J (+ sum_k r_k d2 g_k with `newton`: the second term
        #    matters when the target is out of reach and r stays large)
        H = J.T @ J
        if newton:
            H = H + _second(pose, j, dofs, pos, rank) @ r
        Hf = H[np.ix_(free, free)]
        if lam is None:
            lam = damping * max(float(np.max(np.diag(J.T @ J))), 1e-12)
        gf = g[free]
        eye = np.eye(len(gf))
        improved = False
        for _ in range(16):
            # 3. damped Newton step on the free DOFs (lambda grows until the system is
            #    positive definite and the step lowers the distance), clipped into the box
            try:
                Lc = np.linalg.cholesky(Hf + lam * eye)
            except np.linalg.LinAlgError:          # indefinite: the Gauss-Newton part
                Jf = J[:, free]
                Lc = np.linalg.cholesky(Jf.T @ Jf + lam * eye)
            step = -np.linalg.solve(Lc.T, np.linalg.solve(Lc, gf))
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
                # ...or the distance fell by less than STALL (m) in this step
                small = np.sqrt(cost) - np.sqrt(c_new) < (STALL if newton else GN_STALL) or \
                    float(np.max(np.abs(t_new - t))) < 1e-12
                cost = c_new
                lam = max(lam * 0.2, 1e-15)
                improved = not small
                break
            lam *= 10.0
        if not improved:
            break
    d = float(np.sqrt(cost))
    return IKResult(theta, pose.joints[j].copy(), d, it, bool(d <= tolerance), dofs)
