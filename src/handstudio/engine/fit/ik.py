"""Inverse kinematics of one finger: move a joint or a fingertip towards a 3D point.

The app's "drag a fingertip or a joint" (issue 6, Align) is a small bound-constrained
least-squares problem over the pose theta of docs/method.md eq. (4)-(6):

    min_{theta_C}  1/2 || g_b(theta) - x ||^2    s.t.  theta_min_i <= theta_i <= theta_max_i,

where g_b is the posed position of joint b (the translation of G_b, eq. 5-6; engine.
kinematics.posed_joints), x the target (3,) in the same world (camera) frame, and C the
*finger chain* of b: the joint DOFs of b's strict ancestors that lie below the root bone
(`chain_dofs`). The root (wrist) DOFs and the six global DOFs are never changed, so the
other fingers and the hand as a whole stay where they are; the DOFs of b's own bone and of
its descendants do not move g_b and are left as they are.

A fingertip is the joint of a bone without children: in the template (the WebXR hand
skeleton, src/handstudio/engine/model/template.py) the "*-tip" bones, whose joint is the end of the distal
phalanx. `fingertips(model)` lists them.

Solver: projected Levenberg-Marquardt (damped Gauss-Newton) on the analytic Jacobian
    d g_b / d theta_j = w_j x (g_b - o_j)       (j in C)
with w_j the world axis of DOF j and o_j a point on it (as engine.model.kinematics.Pose.dof_axes,
dof_origins; the same derivative as PoseJacobians.dJ_dtheta), run by the engine's one LM
loop (engine.solve.lm over a `_ChainProblem`). Each linearisation fixes the DOFs that sit
on a limit with the gradient pointing out of the box; each trial takes a step on the others,
damped by Levenberg's lam I (lam = mu x the largest diagonal entry of J^T J at the start,
mu from `damping` on, by Nielsen's update), clips the result into the box and keeps it only
if the distance went down (else the damping grows). When the target is out of reach the residual stays large and
Gauss-Newton converges only linearly, so the last steps use the full Hessian
J^T J + sum_k r_k d2 g_k, with the exact second derivatives
    d2 g_b / d theta_u d theta_d = w_u x (w_d x (g_b - o_d))    (u nearer the root than d)
(`chain_hessian`). The result is a point where the residual is normal to every direction
the chain can still move in: the reachable point nearest to the target. The joint limits
give the thumb corner minima, so a solve stuck on a limit short of the target is retried
once from the middle of the limit box (`solve_ik`, `restart`).
Speed: one full FK pass per solve fixes everything above the chain; each trial step then
walks only the chain's few bones in a compiled kernel (`_chain_kernel`: position,
Jacobian and second derivatives together). Measured on the template (one pinned core of 2
shared ones, load ~7): a drag step (warm start, target a few mm on) 0.14 ms median, 0.2 ms
p95; a target out of reach 0.95 ms median, 1.6 ms p95 (the one LM loop's bookkeeping costs
about 10 % and 20 % of that over the loop the IK had of its own).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.model.hand_model import N_GLOBAL, HandModel
from handstudio.engine.model.kinematics import forward_kinematics
from handstudio.engine.solve.lm import LMProblem, LMStage, levenberg_marquardt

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


def _build_chain_dofs(model: HandModel, joint: int) -> tuple:
    parents = np.asarray(model.parents, np.int64)
    dof_bone = np.asarray(model.dof_bone, np.int64)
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
    return np.array(_chain_dofs(model, _check_joint(model, joint)), np.int64)


def _chain_dofs(model: HandModel, joint: int) -> tuple:
    """chain_dofs as a tuple, built once per model and joint (its topology cache)."""
    return model.cache.topology.get(("ik.chain_dofs", joint),
                                    lambda: _build_chain_dofs(model, joint))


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


@dataclass(frozen=True, eq=False)
class _Path:
    """A joint's finger chain as the kernel walks it (root outwards).

    start : bone whose posed transform G is fixed during the solve (the parent of the
            first bone with chain DOFs; the metacarpal for a finger)
    path  : (k,) bones from that first bone down to the joint itself
    ptr   : (k,) path bone q owns chain DOFs dofs[ptr[q]:ptr[q+1]] (the joint's own none)
    dofs  : (n,) theta indices in path order (bone by bone, table order within a bone,
            so a DOF's rotation turns the axes of every later one, eq. 4)
    axis  : (n,) their local axes
    """

    start: int
    path: np.ndarray
    ptr: np.ndarray
    dofs: np.ndarray
    axis: np.ndarray


def _build_path(model: HandModel, joint: int) -> _Path:
    parents = np.asarray(model.parents, np.int64)
    dof_bone = np.asarray(model.dof_bone, np.int64)
    dof_axis = np.asarray(model.dof_axis, np.int64)
    chain = set(_chain_dofs(model, joint))
    up = []                                   # the joint and its ancestors, joint first
    a = joint
    while a >= 0:
        up.append(a)
        a = int(parents[a])
    down = up[::-1]                           # root ... joint
    owns = [[d for d in range(len(dof_bone)) if d in chain and dof_bone[d] == c] for c in down]
    first = next((q for q, o in enumerate(owns) if o), len(down) - 1)
    path = down[first:]
    dofs = [d for o in owns[first:] for d in o]
    ptr = np.cumsum([0] + [len(o) for o in owns[first:]])
    return _Path(start=int(parents[path[0]]), path=np.array(path, np.int64),
                 ptr=ptr.astype(np.int64), dofs=np.array(dofs, np.int64),
                 axis=dof_axis[np.array(dofs, np.int64)].astype(np.int64)
                 if dofs else np.zeros(0, np.int64))


def _path(model: HandModel, joint: int) -> _Path:
    """The joint's finger chain, built once per model and joint (its topology cache)."""
    return model.cache.topology.get(("ik.path", int(joint)),
                                    lambda: _build_path(model, int(joint)))


@njit(cache=True, nogil=True)
def _chain_kernel(G0, Tp, ptr, axis, t, second, g, J, S):  # pragma: no cover - compiled
    """Position, Jacobian and (if `second`) second derivatives of the joint at the end of a
    path, eq. (5)-(6) restricted to the chain.

    G0 (4,4): posed transform of the path's fixed parent; Tp (k,4,4): parent-relative rest
    transforms T of the path bones (the last is the joint's bone, whose own rotation does
    not move it); t (n,) the chain angles in path order. Fills g (3,), J (3,n) with
    J[:, s] = w_s x (g - o_s), and S (n,n,3) with S[a, c] = w_a x J[:, c] for a <= c (a nearer
    the root: rotating about w_a turns w_c, o_c and g rigidly), symmetric.
    """
    n = t.shape[0]
    k = Tp.shape[0]
    R = np.empty((3, 3))
    p = np.empty(3)
    Rn = np.empty((3, 3))
    pn = np.empty(3)
    w = np.empty((n, 3))
    o = np.empty((n, 3))
    for i in range(3):
        for c in range(3):
            R[i, c] = G0[i, c]
        p[i] = G0[i, 3]
    for q in range(k):
        for i in range(3):             # [R | p] <- [R | p] T_q
            for c in range(3):
                Rn[i, c] = R[i, 0] * Tp[q, 0, c] + R[i, 1] * Tp[q, 1, c] + R[i, 2] * Tp[q, 2, c]
            pn[i] = R[i, 0] * Tp[q, 0, 3] + R[i, 1] * Tp[q, 1, 3] + R[i, 2] * Tp[q, 2, 3] + p[i]
        for i in range(3):
            for c in range(3):
                R[i, c] = Rn[i, c]
            p[i] = pn[i]
        if q == k - 1:
            break
        for s in range(ptr[q], ptr[q + 1]):
            a = axis[s]
            for i in range(3):
                w[s, i] = R[i, a]      # world axis: this bone's earlier DOFs already applied
                o[s, i] = p[i]
            cs = math.cos(t[s])
            sn = math.sin(t[s])
            j1 = (a + 1) % 3
            k1 = (a + 2) % 3
            for i in range(3):         # R <- R R_a(t_s)
                cj = R[i, j1]
                ck = R[i, k1]
                R[i, j1] = cs * cj + sn * ck
                R[i, k1] = -sn * cj + cs * ck
    for i in range(3):
        g[i] = p[i]
    for s in range(n):
        v0 = p[0] - o[s, 0]
        v1 = p[1] - o[s, 1]
        v2 = p[2] - o[s, 2]
        J[0, s] = w[s, 1] * v2 - w[s, 2] * v1
        J[1, s] = w[s, 2] * v0 - w[s, 0] * v2
        J[2, s] = w[s, 0] * v1 - w[s, 1] * v0
    if second:
        for a in range(n):
            for c in range(a, n):
                x0 = w[a, 1] * J[2, c] - w[a, 2] * J[1, c]
                x1 = w[a, 2] * J[0, c] - w[a, 0] * J[2, c]
                x2 = w[a, 0] * J[1, c] - w[a, 1] * J[0, c]
                S[a, c, 0] = x0
                S[a, c, 1] = x1
                S[a, c, 2] = x2
                S[c, a, 0] = x0
                S[c, a, 1] = x1
                S[c, a, 2] = x2


class _ChainEval:
    """Evaluates one joint's chain for trial angles t (path order), the rest of the pose
    fixed: G of the path's parent and the rest transforms come from one full FK pass."""

    def __init__(self, model: HandModel, theta: np.ndarray, joint: int, beta):
        self.path = _path(model, joint)
        pose = forward_kinematics(model, theta, beta)
        pth = self.path
        self.G0 = np.ascontiguousarray(pose.G[pth.start])
        self.Tp = np.ascontiguousarray(pose.T[pth.path])
        n = len(pth.dofs)
        self.g = np.empty(3)
        self.J = np.empty((3, n))
        self.S = np.empty((n, n, 3))

    def __call__(self, t: np.ndarray, second: bool = False):
        """(g (3,), J (3, n), S (n, n, 3) or None); arrays are reused, copy to keep."""
        pth = self.path
        _chain_kernel(self.G0, self.Tp, pth.ptr, pth.axis, np.ascontiguousarray(t, float),
                      second, self.g, self.J, self.S)
        return self.g, self.J, (self.S if second else None)


def chain_hessian(model: HandModel, theta, joint: int, beta=None) -> tuple:
    """Joint position, Jacobian and second derivatives w.r.t. its chain DOFs.

    Returns (g (3,), J (3, n), T (n, n, 3)) for dofs = chain_dofs(joint) (ascending):
    T[a, c] = d2 g_b / dtheta_a dtheta_c = w_u x (w_d x (g_b - o_d)), where u is whichever
    of the two DOFs is nearer the root (its rotation turns the other's axis) and d the other.
    """
    j = _check_joint(model, joint)
    theta = np.asarray(theta, float).reshape(-1)
    if not len(_path(model, j).dofs):
        return joint_position(model, theta, j, beta), np.zeros((3, 0)), np.zeros((0, 0, 3))
    ev = _ChainEval(model, theta, j, beta)
    g, J, S = ev(theta[ev.path.dofs], second=True)
    order = np.argsort(ev.path.dofs)              # path order -> ascending theta index
    return g.copy(), J[:, order].copy(), S[np.ix_(order, order)].copy()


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
    pth = _path(model, j)
    dofs = pth.dofs                                   # path order (root outwards)
    if len(dofs) == 0:
        g = joint_position(model, theta, j, beta)
        d = float(np.linalg.norm(g - x))
        return IKResult(theta, g, d, 0, bool(d <= tolerance), chain_dofs(model, j))
    lo = np.asarray(model.theta_min, float)[dofs]
    hi = np.asarray(model.theta_max, float)[dofs]
    t0 = np.clip(theta[dofs], lo, hi)
    ev = _ChainEval(model, theta, j, beta)
    args = (ev, x, lo, hi)
    opts = (tolerance, damping)

    def polish(res):
        # out of reach: a few full-Newton steps from the Gauss-Newton point (GN converges
        # only linearly when the residual stays large)
        if res[2] <= tolerance:
            return res
        t, g, d, it = _lm(res[0], *args, NEWTON_ITERATIONS, *opts, newton=True)
        return t, g, d, res[3] + it

    best = polish(_lm(t0, *args, max_iterations, *opts))
    t = best[0]
    if restart and best[2] > tolerance and np.any((t <= lo) | (t >= hi)):
        # stuck on a limit short of the target (where the corner minima are): try again
        other = _lm(0.5 * (lo + hi), *args, min(max_iterations, RESTART_ITERATIONS), *opts)
        if other[2] < best[2] - RESTART_GAIN:
            if other[2] > tolerance:                  # finish in the better basin
                more = polish(_lm(other[0], *args, max_iterations, *opts))
                other = (more[0], more[1], more[2], other[3] + more[3])
            best = (other[0], other[1], other[2], best[3] + other[3])
    t, g, d, it = best
    theta[dofs] = t
    return IKResult(theta, g, d, it, bool(d <= tolerance), chain_dofs(model, j))


@dataclass(eq=False, slots=True)
class _ChainPoint:
    """The IK's LM state: chain angles t (n,) (path order, inside the box) and what the
    kernel gives there: the joint g (3,), J (3, n), S (n, n, 3) (None unless Newton) and the
    cost |g - x|^2."""

    t: np.ndarray
    g: np.ndarray
    J: np.ndarray
    S: np.ndarray | None
    cost: float


@dataclass(eq=False, slots=True)
class _ChainSystem:
    """The linearisation at a point, on its free DOFs (not held by an active limit): the
    gradient of cost / 2, the Hessian used (Gauss-Newton J^T J or, with Newton,
    J^T J + sum_k r_k d2 g_k), J^T J itself (the fallback where that is indefinite; on all
    DOFs, `sel` picks the free ones) and the identity of their size."""

    point: _ChainPoint
    free: np.ndarray
    grad: np.ndarray
    H: np.ndarray
    JtJ: np.ndarray
    sel: tuple
    eye: np.ndarray


class _ChainProblem(LMProblem):
    """min |g_b(t) - x|^2 over the chain angles t in [lo, hi] as an engine.solve.lm problem
    (projected LM, module docstring). Damping is Levenberg's, lam = mu * scale * I with
    scale the largest diagonal entry of J^T J at the start (mu0 = solve_ik's `damping`).
    A point within `tolerance` of the target, one with no free DOF, or one whose residual is
    (almost) normal to every direction the chain can still move in is stationary; an
    accepted step that brings the joint less than GN_STALL (Newton: STALL) closer ends it."""

    def __init__(self, ev: _ChainEval, x, lo, hi, tolerance: float, newton: bool, t0):
        self.ev, self.x, self.lo, self.hi = ev, x, lo, hi
        self.tol2 = tolerance * tolerance
        self.newton = bool(newton)
        self.stall = STALL if newton else GN_STALL
        self.start = self.point(np.array(t0, float))
        J = self.start.J
        self.scale = max(float(np.max(np.diag(J.T @ J))), 1e-12)

    def point(self, t) -> _ChainPoint:
        g, J, S = self.ev(t, second=self.newton)
        r = g - self.x
        return _ChainPoint(t, g.copy(), J.copy(), None if S is None else S.copy(), float(r @ r))

    def energy(self, p: _ChainPoint) -> float:
        return p.cost

    def linearise(self, p: _ChainPoint):
        if p.cost <= self.tol2:
            return None
        r = p.g - self.x
        grad = p.J.T @ r                               # gradient of cost / 2
        # active set: at a limit with the descent direction -grad pointing outwards
        free = ~(((p.t <= self.lo) & (grad > 0)) | ((p.t >= self.hi) & (grad < 0)))
        if not np.any(free):
            return None
        # stationary: the residual is (almost) normal to the chain's reachable directions
        if np.abs(grad[free]).max() <= GRAD_TOL * np.abs(p.J).max() * np.sqrt(p.cost):
            return None
        JtJ = p.J.T @ p.J
        # the second term matters when the target is out of reach and r stays large
        H = JtJ + p.S @ r if self.newton else JtJ
        sel = np.ix_(free, free)
        return _ChainSystem(p, free, grad[free], H[sel], JtJ, sel, np.eye(int(free.sum())))

    def solve(self, sys: _ChainSystem, mu: float):
        lam = mu * self.scale
        Hf = sys.H
        try:
            Lc = np.linalg.cholesky(Hf + lam * sys.eye)
        except np.linalg.LinAlgError:                  # indefinite: the Gauss-Newton part
            Hf = sys.JtJ[sys.sel]
            Lc = np.linalg.cholesky(Hf + lam * sys.eye)
        gf = sys.grad
        step = -np.linalg.solve(Lc.T, np.linalg.solve(Lc, gf))
        # the model's decrease -(2 g.s + s^T Hf s), with (Hf + lam I) s = -g
        predicted = float(lam * (step @ step) - gf @ step)
        if not math.isfinite(predicted):
            return None
        return (sys.point.t, sys.free, step), predicted

    def apply(self, p: _ChainPoint, step) -> _ChainPoint:
        t, free, dt = step
        t_new = t.copy()
        t_new[free] += dt
        return self.point(np.clip(t_new, self.lo, self.hi))

    def accept(self, p: _ChainPoint, trial: _ChainPoint) -> tuple:
        small = (math.sqrt(p.cost) - math.sqrt(trial.cost) < self.stall
                 or float(np.max(np.abs(trial.t - p.t))) < 1e-12)
        return trial, small


def _lm(t, ev, x, lo, hi, max_iterations, tolerance, damping, newton: bool = False):
    """Projected Levenberg-Marquardt over the chain angles t (n,) (path order, inside the
    box [lo, hi]), see `solve_ik`: Gauss-Newton (J^T J), or with `newton` the full Hessian
    of the distance (falling back to J^T J where it is indefinite); the one LM loop of
    engine.solve.lm over a _ChainProblem. Returns (t, g (3,), distance, trial steps)."""
    problem = _ChainProblem(ev, x, lo, hi, tolerance, newton, t)
    res = levenberg_marquardt(problem, problem.start,
                              LMStage(max_iterations, mu0=damping, tol=0.0))
    p = res.state
    return p.t, p.g, float(np.sqrt(p.cost)), res.iterations
