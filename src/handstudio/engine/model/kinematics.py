"""Shape, forward kinematics and linear blend skinning of docs/method.md section 2, eq. (1)-(7),
with analytic Jacobians.

Conventions (see src/handstudio/engine/model/hand_model.py): row-major point lists, metres; bone 0 is the root
(parents[b] < b, -1 for a root); Q[b] has bone b's axes as columns; the pose vector is
    theta[0:3] global rotation vector, theta[3:6] global translation,
    theta[6:]  joint angles about bone-local axes, one per DOF-table row, composed per bone
               in table order: R~_b = R_{a_i}(theta_i) R_{a_j}(theta_j) ...      eq. (4)

The chain of the paper, as built here (4x4 homogeneous, column vectors):
    H_b = [[Q_b, l_b], [0, 1]]                  rest transform, l_b = L(beta)[b]   eq. (3)
    T_b = H_{pi_b}^{-1} H_b,   T_root = H_root  parent-relative rest transform
    G_root = R(theta) T_root R_root(theta)                                          eq. (5)
    G_b    = G_{pi_b} T_b R_b(theta)                                                eq. (6)
    A_b    = I_{3x4} G_b H_b^{-1}               skinning transform (B, 3, 4)
    p_m    = sum_b alpha_bm A_b [v_m; 1]                                            eq. (7)
(eq. 7 exactly as docs/method.md writes it: R(theta) is inside G_root and so inside every G_b and
is not applied a second time.)  Weights are used as given, not renormalised.

Derivatives used below (all exact, no finite differences):
  * A joint DOF j of bone c about local axis a rotates, in the world, about the axis
    w_j = Rot(G_{pi_c} T_c) P_j e_a (P_j = product of bone c's earlier DOF rotations)
    through the point o_j = translation of G_c.  Hence dG_b/dtheta_j = S_j G_b for every b in
    the subtree of c, S_j = [[ [w_j]x, -[w_j]x o_j ], [0, 0]], and
        dp_m/dtheta_j = w_j x (Z_mc - W_mc o_j),
        Z_mc = sum_{b in sub(c)} alpha_bm A_b [v_m; 1],  W_mc = sum_{b in sub(c)} alpha_bm.
  * Global rotation vector r: p_m = R(r) q_m + t w_m with w_m = sum_b alpha_bm, so
    dp_m/dr_k = dR/dr_k q_m (Rodrigues derivative), dp_m/dt = w_m I.
  * Skeleton: with N_b = Rot(A_b) (= Rot(G_b) Q_b^T, independent of L) and N_{pi_root} =
    R(r), the joint g_b = g_{pi_b} + N_{pi_b} (l_b - l_{pi_b}), and
        dp_m/dl_c = W_mc (N_{pi_c} - N_c),
        dg_b/dl_c = [c in anc*(b)] (N_{pi_c} - N_c) + [b = c] N_c.
  * Mesh: dp_m/dv_m = R_m = sum_b alpha_bm N_b ("blend"), so dp_m/dV_{k,m} = beta_k R_m.
  * Log skin weights alpha = exp(alpha~): dp_m/dalpha~_bm = alpha_bm A_b [v_m; 1].

Speed: the chain recursion and the per-vertex Jacobian pass are numba kernels
(`_fk_kernel`, `_dtheta_kernel`, cache=True); tests/engine/reference_numpy.py holds the
equivalent array code (`forward_numpy`, `dP_dtheta_dense`) the tests compare them with.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.model.hand_model import N_GLOBAL, HandModel

__all__ = [
    "rodrigues", "rodrigues_derivative", "axis_rotation", "axis_rotation_derivative",
    "shape_mesh", "shape_skeleton", "rest_transforms", "Pose", "forward_kinematics",
    "blend_transforms", "pose_vertices", "posed_joints", "unpose_vertices",
    "PoseJacobians", "pose_jacobians",
]

# Rodrigues / derivative: below this angle use Taylor series of the coefficient functions.
_SMALL_ANGLE = 0.05


# ---------------------------------------------------------------------------------------
# rotation helpers
# ---------------------------------------------------------------------------------------
def _hat(v: np.ndarray) -> np.ndarray:
    """Cross-product matrix [v]x of v (..., 3) -> (..., 3, 3)."""
    v = np.asarray(v, float)
    z = np.zeros(v.shape[:-1])
    return np.stack([np.stack([z, -v[..., 2], v[..., 1]], -1),
                     np.stack([v[..., 2], z, -v[..., 0]], -1),
                     np.stack([-v[..., 1], v[..., 0], z], -1)], -2)


def _rodrigues_coefficients(angle: float):
    """a = sin t / t, b = (1 - cos t) / t^2, c = a'(t) / t, d = b'(t) / t (stable at t = 0)."""
    t = angle
    if t < _SMALL_ANGLE:
        t2 = t * t
        a = 1.0 - t2 / 6.0 * (1.0 - t2 / 20.0 * (1.0 - t2 / 42.0))
        b = 0.5 - t2 / 24.0 * (1.0 - t2 / 30.0 * (1.0 - t2 / 56.0))
        c = -1.0 / 3.0 + t2 / 30.0 - t2 * t2 / 840.0 + t2 ** 3 / 45360.0
        d = -1.0 / 12.0 + t2 / 180.0 - t2 * t2 / 6720.0 + t2 ** 3 / 453600.0
    else:
        s, co = math.sin(t), math.cos(t)
        a = s / t
        b = (1.0 - co) / (t * t)
        c = (t * co - s) / t ** 3
        d = (t * s - 2.0 * (1.0 - co)) / t ** 4
    return a, b, c, d


_E = np.array([[[0.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]],
               [[0.0, 0.0, 1.0], [0.0, 0.0, 0.0], [-1.0, 0.0, 0.0]],
               [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0]]])   # _E[k] = [e_k]x


def _hat3(r: np.ndarray) -> np.ndarray:
    x, y, z = float(r[0]), float(r[1]), float(r[2])
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def rodrigues(r) -> np.ndarray:
    """Rotation matrix of a rotation vector (axis * angle), R = I + a [r]x + b [r]x^2.

    r : (3,) float  ->  (3, 3) float.  Stable at r = 0.
    """
    r = np.asarray(r, float).reshape(3)
    a, b, _, _ = _rodrigues_coefficients(math.sqrt(float(r @ r)))
    K = _hat3(r)
    return np.eye(3) + a * K + b * (K @ K)


def rodrigues_derivative(r) -> tuple[np.ndarray, np.ndarray]:
    """Rotation matrix and its derivative with respect to the rotation vector.

    r : (3,) float  ->  (R (3, 3), dR (3, 3, 3)) with dR[k] = dR / dr_k.
    With R = I + a(t) [r]x + b(t) [r]x^2, t = |r|:
        dR/dr_k = a [e_k]x + b ([e_k]x [r]x + [r]x [e_k]x) + r_k (c [r]x + d [r]x^2),
    c = a'(t)/t, d = b'(t)/t evaluated by series near t = 0 (so dR/dr_k(0) = [e_k]x).
    """
    r = np.asarray(r, float).reshape(3)
    a, b, c, d = _rodrigues_coefficients(math.sqrt(float(r @ r)))
    K = _hat3(r)
    K2 = K @ K
    R = np.eye(3) + a * K + b * K2
    dR = (a * _E + b * (_E @ K + K @ _E)
          + r[:, None, None] * (c * K + d * K2)[None])
    return R, dR


def _axis_rotations(axes: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """Stack of rotations about coordinate axes. axes (n,) in {0,1,2}, angles (n,) -> (n,3,3)."""
    axes = np.asarray(axes, np.int64)
    angles = np.asarray(angles, float)
    n = axes.shape[0]
    c, s = np.cos(angles), np.sin(angles)
    R = np.zeros((n, 3, 3))
    i = np.arange(n)
    j = (axes + 1) % 3
    k = (axes + 2) % 3
    R[i, axes, axes] = 1.0
    R[i, j, j] = c
    R[i, k, k] = c
    R[i, k, j] = s
    R[i, j, k] = -s
    return R


def axis_rotation(axis: int, angle: float) -> np.ndarray:
    """Rotation by `angle` (rad, right-handed) about coordinate axis 0 = x, 1 = y, 2 = z. (3, 3)"""
    if axis not in (0, 1, 2):
        raise HandStudioError(f"axis_rotation: axis must be 0, 1 or 2, got {axis!r}")
    return _axis_rotations(np.array([axis]), np.array([angle], float))[0]


def axis_rotation_derivative(axis: int, angle: float) -> np.ndarray:
    """d/d angle of axis_rotation(axis, angle) = [e_axis]x R. (3, 3)"""
    R = axis_rotation(axis, angle)
    e = np.zeros(3)
    e[axis] = 1.0
    return _hat(e) @ R


# ---------------------------------------------------------------------------------------
# shape, eq. (1)-(2)
# ---------------------------------------------------------------------------------------
def _beta(model: HandModel, beta) -> np.ndarray:
    if beta is None:
        return model.default_beta()
    beta = np.asarray(beta, float).reshape(-1)
    if beta.shape[0] != model.K:
        raise HandStudioError(f"beta has {beta.shape[0]} entries, the model has K = {model.K}")
    return beta


def shape_mesh(model: HandModel, beta=None) -> np.ndarray:
    """V(beta) = sum_k beta_k V_k, eq. (1).  beta (K,) (default (1,0,...)) -> (M, 3)."""
    beta = _beta(model, beta)
    return np.tensordot(beta, model.V, axes=(0, 0))


def shape_skeleton(model: HandModel, beta=None) -> np.ndarray:
    """L(beta) = sum_k beta_k L_k, eq. (2).  beta (K,) -> (B, 3) rest joint positions."""
    beta = _beta(model, beta)
    return np.tensordot(beta, model.L, axes=(0, 0))


def _rest_from_skeleton(Q: np.ndarray, parents: np.ndarray, Ls: np.ndarray):
    """H (B,4,4) of eq. (3) and parent-relative T (B,4,4) from the shaped skeleton Ls (B,3)."""
    B = Ls.shape[0]
    H = np.zeros((B, 4, 4))
    H[:, :3, :3] = Q
    H[:, :3, 3] = Ls
    H[:, 3, 3] = 1.0
    T = H.copy()
    nr = parents >= 0
    p = parents[nr]
    Qp_t = np.swapaxes(Q[p], 1, 2)
    # T_b = H_p^{-1} H_b = [[Q_p^T Q_b, Q_p^T (l_b - l_p)], [0, 1]]
    T[nr, :3, :3] = Qp_t @ Q[nr]
    T[nr, :3, 3] = np.einsum("bij,bj->bi", Qp_t, Ls[nr] - Ls[p])
    return H, T


def rest_transforms(model: HandModel, beta=None) -> tuple[np.ndarray, np.ndarray]:
    """Rest transforms H_b = [[Q_b, l_b], [0, 1]] (eq. 3) and parent-relative T_b.

    Returns (H (B, 4, 4), T (B, 4, 4)) with H_b = T_root ... T_{pi_b} T_b, i.e.
    T_b = H_{pi_b}^{-1} H_b and T_root = H_root, for l_b = L(beta)[b].
    """
    return _rest_from_skeleton(model.Q, model.parents, shape_skeleton(model, beta))


# ---------------------------------------------------------------------------------------
# structure of the kinematic chain (built once per model: its topology cache)
# ---------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class _Chain:
    levels: tuple            # tuple of (bones (n,), parents+1 (n,)) by depth
    desc: np.ndarray         # (B, B) float: desc[c, b] = 1 if b is c or a descendant of c
    joint_dofs: np.ndarray   # (Dj,) indices into theta of the joint DOFs
    joint_bone: np.ndarray   # (Dj,) their bones
    slots: tuple             # per composition slot s: (bones, dofs, axes, positions in joint_dofs)
    bone_ptr: np.ndarray     # (B + 1,) bone b's DOFs are joint_dofs[bone_pos[bone_ptr[b]:bone_ptr[b+1]]]
    bone_pos: np.ndarray     # (Dj,) positions into joint_dofs, grouped by bone, table order
    ancestor_parent: np.ndarray  # (B,) parents + 1 (index into the extended array, 0 = global)


def _build_chain(model: HandModel) -> _Chain:
    parents = np.ascontiguousarray(model.parents, np.int64)
    dof_bone = np.ascontiguousarray(model.dof_bone, np.int64)
    dof_axis = np.ascontiguousarray(model.dof_axis, np.int64)
    B = parents.shape[0]
    depth = np.zeros(B, np.int64)
    for b in range(B):
        depth[b] = 0 if parents[b] < 0 else depth[parents[b]] + 1
    levels = []
    for d in range(int(depth.max()) + 1 if B else 0):
        bones = np.nonzero(depth == d)[0]
        levels.append((bones, parents[bones] + 1))
    desc = np.eye(B)
    for b in range(B - 1, -1, -1):          # children have larger indices than parents
        if parents[b] >= 0:
            desc[parents[b]] += desc[b]
    desc = (desc > 0).astype(float)
    joint_dofs = np.nonzero(dof_bone >= 0)[0]
    joint_dofs = joint_dofs[joint_dofs >= N_GLOBAL]
    joint_bone = dof_bone[joint_dofs]
    # slot s holds, for each bone, its s-th DOF in table order
    seen = np.zeros(B, np.int64)
    slot_of = np.zeros(len(joint_dofs), np.int64)
    for i, b in enumerate(joint_bone):
        slot_of[i] = seen[b]
        seen[b] += 1
    slots = []
    for s in range(int(slot_of.max()) + 1 if len(slot_of) else 0):
        pos = np.nonzero(slot_of == s)[0]
        slots.append((joint_bone[pos], joint_dofs[pos], dof_axis[joint_dofs[pos]], pos))
    bone_pos = np.argsort(joint_bone, kind="stable").astype(np.int64)
    bone_ptr = np.zeros(B + 1, np.int64)
    bone_ptr[1:] = np.cumsum(np.bincount(joint_bone, minlength=B))
    return _Chain(levels=tuple(levels), desc=desc, joint_dofs=np.ascontiguousarray(joint_dofs),
                  joint_bone=np.ascontiguousarray(joint_bone), slots=tuple(slots),
                  ancestor_parent=parents + 1, bone_ptr=bone_ptr, bone_pos=bone_pos)


def _chain(model: HandModel) -> _Chain:
    """The model's kinematic chain (levels, descendants, DOF slots), built on first use and
    kept in its topology cache (it depends on parents and the DOF table only)."""
    return model.cache.topology.get("kinematic_chain", lambda: _build_chain(model))


def _theta(model: HandModel, theta) -> np.ndarray:
    theta = np.asarray(theta, float).reshape(-1)
    if theta.shape[0] != model.n_dofs:
        raise HandStudioError(f"theta has {theta.shape[0]} entries, the model has "
                              f"D = {model.n_dofs} degrees of freedom")
    return theta


# ---------------------------------------------------------------------------------------
# forward kinematics, eq. (3)-(6)
# ---------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class Pose:
    """Forward-kinematics result for one (theta, beta), eq. (3)-(6).

    G       : (B, 4, 4)  bone-to-world transforms G_b(theta), eq. (5)-(6)
    A       : (B, 3, 4)  skinning transforms I_{3x4} G_b H_b^{-1}, eq. (7)
    joints  : (B, 3)     posed joint positions (translation of G_b)
    H       : (B, 4, 4)  rest transforms, eq. (3)
    T       : (B, 4, 4)  parent-relative rest transforms
    R_global: (3, 3)     global rotation R(theta[0:3]);  dR_global (3, 3, 3) its derivative
    t_global: (3,)       global translation theta[3:6]
    dof_axes   : (Dj, 3) world axis of each joint DOF (order of theta[6:] joint rows)
    dof_origins: (Dj, 3) world point on that axis (the joint of the DOF's bone)
    """

    G: np.ndarray
    A: np.ndarray
    joints: np.ndarray
    H: np.ndarray
    T: np.ndarray
    R_global: np.ndarray
    dR_global: np.ndarray
    t_global: np.ndarray
    dof_axes: np.ndarray
    dof_origins: np.ndarray


def _forward(model: HandModel, theta: np.ndarray, Ls: np.ndarray) -> Pose:
    """Eq. (3)-(6) by the compiled chain kernel (one pass over the bones, parents first)."""
    ch = _chain(model)
    B = Ls.shape[0]
    Dj = len(ch.joint_dofs)
    Rg, dRg = rodrigues_derivative(theta[0:3])
    tg = theta[3:6].copy()
    H = np.zeros((B, 4, 4))
    T = np.zeros((B, 4, 4))
    G = np.zeros((B, 4, 4))
    A = np.empty((B, 3, 4))
    dof_axes = np.empty((Dj, 3))
    dof_origins = np.empty((Dj, 3))
    _fk_kernel(np.ascontiguousarray(model.Q, float), np.ascontiguousarray(Ls, float),
               np.ascontiguousarray(model.parents, np.int64), theta,
               np.ascontiguousarray(model.dof_axis, np.int64), ch.joint_dofs, ch.bone_ptr,
               ch.bone_pos, Rg, tg, H, T, G, A, dof_axes, dof_origins)
    return Pose(G=G, A=A, joints=G[:, :3, 3].copy(), H=H, T=T, R_global=Rg, dR_global=dRg,
                t_global=tg, dof_axes=dof_axes, dof_origins=dof_origins)


def forward_kinematics(model: HandModel, theta, beta=None) -> Pose:
    """Forward kinematics, eq. (3)-(6), for pose theta (D,) and shape beta (K,)."""
    return _forward(model, _theta(model, theta), shape_skeleton(model, beta))


# ---------------------------------------------------------------------------------------
# linear blend skinning, eq. (7)
# ---------------------------------------------------------------------------------------
def blend_transforms(weights: np.ndarray, A: np.ndarray) -> np.ndarray:
    """Per-vertex blended transforms sum_b alpha_bm A_b.  weights (M,B), A (B,3,4) -> (M,3,4)."""
    B = A.shape[0]
    return (weights @ A.reshape(B, 12)).reshape(-1, 3, 4)


def _mesh(model: HandModel, beta, V) -> np.ndarray:
    if V is None:
        return shape_mesh(model, beta)
    V = np.asarray(V, float)
    if V.shape != (model.n_vertices, 3):
        raise HandStudioError(f"V must have shape ({model.n_vertices}, 3), got {V.shape}")
    return V


def _apply(Tm: np.ndarray, V: np.ndarray) -> np.ndarray:
    # p_m = Tm[m, :, :3] v_m + Tm[m, :, 3]     (m: vertex, i: out coord, j: in coord)
    return np.einsum("mij,mj->mi", Tm[:, :, :3], V) + Tm[:, :, 3]


def pose_vertices(model: HandModel, theta, beta=None, V=None, *, pose: Pose | None = None
                  ) -> np.ndarray:
    """Posed control vertices, eq. (7): p_m = sum_b alpha_bm A_b [v_m; 1].

    theta (D,), beta (K,); V (M, 3) optional mesh used instead of V(beta) (the skeleton is
    still L(beta)); pose: a Pose already computed for (theta, beta).  Returns (M, 3).
    """
    if pose is None:
        pose = forward_kinematics(model, theta, beta)
    V = _mesh(model, beta, V)
    return _apply(blend_transforms(model.weights, pose.A), V)


def posed_joints(model: HandModel, theta, beta=None) -> np.ndarray:
    """Posed joint positions (translation of G_b, eq. 5-6). theta (D,), beta (K,) -> (B, 3)."""
    return forward_kinematics(model, theta, beta).joints


def unpose_vertices(model: HandModel, theta, beta, P) -> np.ndarray:
    """Invert eq. (7) per vertex: v_m = R_m^{-1} (p_m - t_m), [R_m | t_m] = sum_b alpha_bm A_b.

    P (M, 3) posed vertices -> (M, 3) rest vertices.
    """
    pose = forward_kinematics(model, theta, beta)
    Tm = blend_transforms(model.weights, pose.A)
    P = np.asarray(P, float)
    return np.linalg.solve(Tm[:, :, :3], (P - Tm[:, :, 3])[..., None])[..., 0]


# ---------------------------------------------------------------------------------------
# Jacobians
# ---------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class PoseJacobians:
    """Analytic derivatives of posed vertices P (M,3) and joints J (B,3); None = not asked.

    P, J            : (M, 3), (B, 3)  the posed vertices and joints themselves
    pose            : Pose
    dP_dtheta       : (M, 3, D)   dJ_dtheta : (B, 3, D)
    dP_dbeta        : (M, 3, K)   dJ_dbeta  : (B, 3, K)   (through V(beta) and L(beta))
    blend           : (M, 3, 3)   R_m = sum_b alpha_bm A_b[:, :3] = dp_m/dv_m;
                                  dp_m/dV_{k,m} = beta_k R_m
    dP_dL_w         : (M, B)      W_mc = sum over the subtree of c of alpha_bm
    dP_dL_R         : (B, 3, 3)   N_{pi_c} - N_c;  dp_m/dl_c = W_mc (N_{pi_c} - N_c)
                                  (property dP_dL gives the dense (M, 3, B, 3));
                                  dp_m/dL_{k,c} = beta_k dp_m/dl_c
    dJ_dL           : (B, 3, B, 3) dJ_b/dl_c
    dP_dlogw        : (M, B, 3)   dp_m/dalpha~_bm = alpha_bm A_b [v_m; 1], alpha = exp(alpha~)
    """

    P: np.ndarray
    J: np.ndarray
    pose: Pose
    blend: np.ndarray
    dP_dtheta: np.ndarray | None = None
    dJ_dtheta: np.ndarray | None = None
    dP_dbeta: np.ndarray | None = None
    dJ_dbeta: np.ndarray | None = None
    dP_dL_w: np.ndarray | None = None
    dP_dL_R: np.ndarray | None = None
    dJ_dL: np.ndarray | None = None
    dP_dlogw: np.ndarray | None = None

    @property
    def dP_dL(self) -> np.ndarray | None:
        """Dense dP/dL(beta), (M, 3, B, 3): [m, i, c, j] = W_mc (N_{pi_c} - N_c)[i, j]."""
        if self.dP_dL_w is None:
            return None
        return np.einsum("mc,cij->micj", self.dP_dL_w, self.dP_dL_R)


_WRT = ("theta", "beta", "L", "logw")


def pose_jacobians(model: HandModel, theta, beta=None, wrt=("theta", "beta"), V=None
                   ) -> PoseJacobians:
    """Posed vertices and joints, eq. (7), (5)-(6), and their analytic derivatives.

    theta (D,), beta (K,) (default (1,0,...)); wrt: any of "theta", "beta", "L" (the shaped
    skeleton L(beta) of eq. 2), "logw" (log skin weights).  `blend` is always returned.
    V (M, 3): mesh used instead of V(beta); it is then taken as independent of beta, so
    dP_dbeta holds only the skeleton path (add beta-chain terms via `blend` yourself).
    Shapes: see PoseJacobians.  P and dP/dtheta come from one compiled pass over the
    vertices that skips zero skin weights (`_dtheta_kernel`; tests/engine/reference_numpy.py's
    `dP_dtheta_dense` is the array-code reference); the forward kinematics is one compiled pass over the bones.
    Measured on the template (M = 1159, B = 25, D = 29, one core): ~0.03 ms FK, ~0.1 ms
    pose_vertices, ~0.23 ms for wrt=("theta",), ~0.4 ms for ("theta", "beta").
    """
    wrt = tuple(wrt)
    bad = [w for w in wrt if w not in _WRT]
    if bad:
        raise HandStudioError(f"pose_jacobians: unknown wrt {bad}; choose from {_WRT}")
    theta = _theta(model, theta)
    beta = _beta(model, beta)
    mesh_given = V is not None
    V = _mesh(model, beta, V)
    Ls = shape_skeleton(model, beta)
    pose = _forward(model, theta, Ls)
    ch = _chain(model)
    alpha = model.weights
    M, B = alpha.shape
    D = model.n_dofs
    A = pose.A
    N = A[:, :, :3]
    J = pose.joints

    Rg, tg = pose.R_global, pose.t_global
    # R_global: p = Rg q + t w, dp/dr_r = dRg[r] q = Om_r (p - t w), Om_r = dRg[r] Rg^T
    Om = pose.dR_global @ Rg.T                                  # (3, 3, 3) [r, i, k], skew
    blend = (alpha @ N.reshape(B, 9)).reshape(M, 3, 3)          # R_m
    out = {}
    if "theta" in wrt:
        dP = np.zeros((M, 3, D))
        P = np.empty((M, 3))
        wsum = np.empty(M)
        _dtheta_kernel(np.ascontiguousarray(V), np.ascontiguousarray(alpha), A,
                       np.ascontiguousarray(model.parents, np.int64), ch.joint_dofs,
                       ch.joint_bone, pose.dof_axes, pose.dof_origins, Om, tg, P, wsum, dP)
        # joints: g_b moves like a point fixed to bone b (weight 1 on b)
        jd, jb = ch.joint_dofs, ch.joint_bone
        dJ = np.zeros((B, 3, D))
        dJ[:, :, 0:3] = np.einsum("rik,bk->bir", Om, J - tg)
        for i in range(3):
            dJ[:, i, 3 + i] = 1.0
        if len(jd):
            o = pose.dof_origins
            Jd = (J[:, :, None] - o.T[None]) * ch.desc[jb].T[:, None, :]  # (B, 3, Dj)
            dJ[:, :, jd] = _cross_cols(pose.dof_axes.T, Jd)
        out["dP_dtheta"], out["dJ_dtheta"] = dP, dJ
    else:
        P = _apply(blend_transforms(alpha, A), V)

    need_W = ("beta" in wrt) or ("L" in wrt)
    # W[m, c] = sum_b alpha_bm desc[c, b]   (subtree weight of bone c)
    W = alpha @ ch.desc.T if need_W else None

    if "beta" in wrt or "L" in wrt:
        # N_{pi_c} - N_c, with N of the virtual parent of a root = R(theta)
        Next = np.concatenate([pose.R_global[None], N], axis=0)
        Rdiff = Next[ch.ancestor_parent] - N                      # (B, 3, 3)
        # dJ_b/dl_c = desc[c, b] Rdiff_c + [b = c] N_c
        dJ_dL = np.einsum("cb,cij->bicj", ch.desc, Rdiff)
        idx = np.arange(B)
        dJ_dL[idx, :, idx, :] += N
        if "L" in wrt:
            out["dP_dL_w"], out["dP_dL_R"], out["dJ_dL"] = W, Rdiff, dJ_dL
        if "beta" in wrt:
            # skeleton path: dp_m/dbeta_k = sum_c W_mc Rdiff_c L_k[c]
            K = model.K
            RL = np.einsum("cij,kcj->cki", Rdiff, model.L)        # (B, K, 3)
            dPb = (W @ RL.reshape(B, K * 3)).reshape(M, K, 3).transpose(0, 2, 1)
            if not mesh_given:                                    # mesh path: R_m V_k[m]
                dPb += np.einsum("mij,kmj->mik", blend, model.V)
            out["dP_dbeta"] = dPb
            out["dJ_dbeta"] = np.einsum("bicj,kcj->bik", dJ_dL, model.L)

    if "logw" in wrt:
        # alpha_bm A_b [v_m; 1]:  X[m, b, i] = sum_j V[m, j] A[b, i, j] + A[b, i, 3]
        X = (V @ N.transpose(2, 0, 1).reshape(3, B * 3)).reshape(M, B, 3) + A[None, :, :, 3]
        X *= alpha[:, :, None]
        out["dP_dlogw"] = X                                      # (M, B, 3)

    return PoseJacobians(P=P, J=J, pose=pose, blend=blend, **out)


def _cross_cols(w: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Column-wise cross product w_j x x[..., :, j].  w (3, n), x (..., 3, n) -> (..., 3, n)."""
    return np.stack([w[1] * x[..., 2, :] - w[2] * x[..., 1, :],
                     w[2] * x[..., 0, :] - w[0] * x[..., 2, :],
                     w[0] * x[..., 1, :] - w[1] * x[..., 0, :]], axis=-2)


@njit(cache=True, nogil=True)
def _dtheta_kernel(V, alpha, A, parents, joint_dofs, joint_bone, w_ax, o, Om, tg,
                   P, wsum, dP):  # pragma: no cover - compiled
    """Posed vertices P (M,3), w_m = sum_b alpha_bm (M,) and dP/dtheta (M,3,D) in one pass.

    For vertex m: x_b = alpha_bm A_b [v_m; 1] for the bones with alpha_bm != 0 (sparse
    skinning touches few), accumulated up the chain into subtree sums Z_c, W_c; then
        dp/dr_r = Om_r (p - t w),  dp/dt = w I,  dp/dtheta_j = w_j x (Z_c - W_c o_j).
    dP must be zero on entry (columns of untouched DOFs stay zero).
    """
    M = V.shape[0]
    B = A.shape[0]
    Dj = joint_dofs.shape[0]
    Z = np.zeros((B, 3))
    Wc = np.zeros(B)
    for m in range(M):
        v0, v1, v2 = V[m, 0], V[m, 1], V[m, 2]
        p0 = 0.0
        p1 = 0.0
        p2 = 0.0
        ws = 0.0
        for b in range(B):
            a = alpha[m, b]
            if a == 0.0:
                continue
            x0 = a * (A[b, 0, 0] * v0 + A[b, 0, 1] * v1 + A[b, 0, 2] * v2 + A[b, 0, 3])
            x1 = a * (A[b, 1, 0] * v0 + A[b, 1, 1] * v1 + A[b, 1, 2] * v2 + A[b, 1, 3])
            x2 = a * (A[b, 2, 0] * v0 + A[b, 2, 1] * v1 + A[b, 2, 2] * v2 + A[b, 2, 3])
            p0 += x0
            p1 += x1
            p2 += x2
            ws += a
            c = b
            while c >= 0:
                Z[c, 0] += x0
                Z[c, 1] += x1
                Z[c, 2] += x2
                Wc[c] += a
                c = parents[c]
        P[m, 0] = p0
        P[m, 1] = p1
        P[m, 2] = p2
        wsum[m] = ws
        q0 = p0 - ws * tg[0]
        q1 = p1 - ws * tg[1]
        q2 = p2 - ws * tg[2]
        for r in range(3):
            for i in range(3):
                dP[m, i, r] = Om[r, i, 0] * q0 + Om[r, i, 1] * q1 + Om[r, i, 2] * q2
            dP[m, r, 3 + r] = ws
        for j in range(Dj):
            c = joint_bone[j]
            wc = Wc[c]
            if wc == 0.0:
                continue
            d0 = Z[c, 0] - wc * o[j, 0]
            d1 = Z[c, 1] - wc * o[j, 1]
            d2 = Z[c, 2] - wc * o[j, 2]
            col = joint_dofs[j]
            dP[m, 0, col] = w_ax[j, 1] * d2 - w_ax[j, 2] * d1
            dP[m, 1, col] = w_ax[j, 2] * d0 - w_ax[j, 0] * d2
            dP[m, 2, col] = w_ax[j, 0] * d1 - w_ax[j, 1] * d0
        for c in range(B):
            Z[c, 0] = 0.0
            Z[c, 1] = 0.0
            Z[c, 2] = 0.0
            Wc[c] = 0.0


@njit(cache=True, nogil=True)
def _fk_kernel(Q, Ls, parents, theta, dof_axis, joint_dofs, bone_ptr, bone_pos, Rg, tg,
               H, T, G, A, dof_axes, dof_origins):  # pragma: no cover - compiled
    """Eq. (3)-(6) over the chain, bones in index order (parents first).

    Fills H, T, G (B,4,4) (zero on entry), A (B,3,4), dof_axes, dof_origins (Dj,3).
    Per bone b with parent p (p = -1: the global [Rg, tg]):
        T_b = [[Q_p^T Q_b, Q_p^T (l_b - l_p)]]  (root: H_b)
        GT  = G_p T_b;  R~_b = prod of its axis rotations (table order);  G_b = GT R_b
        DOF j's world axis = Rot(GT) (R~ prefix before j) e_{a_j}, origin = GT's translation
        A_b = G_b H_b^{-1} = [N_b, g_b - N_b l_b], N_b = Rot(G_b) Q_b^T
    """
    B = Q.shape[0]
    Tr = np.empty((3, 3))
    Tt = np.empty(3)
    GTr = np.empty((3, 3))
    GTt = np.empty(3)
    Rl = np.empty((3, 3))
    Gr = np.empty((3, 3))
    for b in range(B):
        p = parents[b]
        for i in range(3):
            for k in range(3):
                H[b, i, k] = Q[b, i, k]
            H[b, i, 3] = Ls[b, i]
        H[b, 3, 3] = 1.0
        if p < 0:
            for i in range(3):
                for k in range(3):
                    Tr[i, k] = Q[b, i, k]
                Tt[i] = Ls[b, i]
        else:
            for i in range(3):
                for k in range(3):
                    acc = 0.0
                    for n in range(3):
                        acc += Q[p, n, i] * Q[b, n, k]
                    Tr[i, k] = acc
                Tt[i] = (Q[p, 0, i] * (Ls[b, 0] - Ls[p, 0]) + Q[p, 1, i] * (Ls[b, 1] - Ls[p, 1])
                         + Q[p, 2, i] * (Ls[b, 2] - Ls[p, 2]))
        for i in range(3):
            for k in range(3):
                T[b, i, k] = Tr[i, k]
            T[b, i, 3] = Tt[i]
        T[b, 3, 3] = 1.0
        # GT = G_p T_b
        for i in range(3):
            for k in range(3):
                acc = 0.0
                for n in range(3):
                    acc += (Rg[i, n] if p < 0 else G[p, i, n]) * Tr[n, k]
                GTr[i, k] = acc
            acc = tg[i] if p < 0 else G[p, i, 3]
            for n in range(3):
                acc += (Rg[i, n] if p < 0 else G[p, i, n]) * Tt[n]
            GTt[i] = acc
        # local rotation, composed in table order, eq. (4)
        for i in range(3):
            for k in range(3):
                Rl[i, k] = 1.0 if i == k else 0.0
        for s in range(bone_ptr[b], bone_ptr[b + 1]):
            jpos = bone_pos[s]
            dof = joint_dofs[jpos]
            a = dof_axis[dof]
            for i in range(3):
                dof_axes[jpos, i] = GTr[i, 0] * Rl[0, a] + GTr[i, 1] * Rl[1, a] + GTr[i, 2] * Rl[2, a]
                dof_origins[jpos, i] = GTt[i]
            c = math.cos(theta[dof])
            sn = math.sin(theta[dof])
            j1 = (a + 1) % 3
            k1 = (a + 2) % 3
            for i in range(3):          # Rl <- Rl R_a(theta): columns j1, k1 rotate
                cj = Rl[i, j1]
                ck = Rl[i, k1]
                Rl[i, j1] = c * cj + sn * ck
                Rl[i, k1] = -sn * cj + c * ck
        for i in range(3):
            for k in range(3):
                Gr[i, k] = GTr[i, 0] * Rl[0, k] + GTr[i, 1] * Rl[1, k] + GTr[i, 2] * Rl[2, k]
                G[b, i, k] = Gr[i, k]
            G[b, i, 3] = GTt[i]
        G[b, 3, 3] = 1.0
        for i in range(3):
            tr = GTt[i]
            for k in range(3):
                nik = Gr[i, 0] * Q[b, k, 0] + Gr[i, 1] * Q[b, k, 1] + Gr[i, 2] * Q[b, k, 2]
                A[b, i, k] = nik
                tr -= nik * Ls[b, k]
            A[b, i, 3] = tr


# The warm-up's list (the forward kinematics' kernels a fit calls): (kernel, the kernels it calls,
# the argument types of every call a fit makes) in the notation of
# engine.fit.kernel_warmup.parse_signature; engine.fit.kernel_warmup compiles them by these types.
WARMUP_KERNELS = (
    (_fk_kernel, (), (
        "f8:3C, f8:2C, i8:1C, f8:1C, i8:1C*4, f8:2C, f8:1C, f8:3C*4, f8:2C*2",)),
    (_dtheta_kernel, (), (
        "f8:2C, f8:2C, f8:3C, i8:1C*3, f8:2C*2, f8:3C, f8:1C, f8:2C, f8:1C, f8:3C",)),
)
