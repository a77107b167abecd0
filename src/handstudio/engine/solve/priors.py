"""The priors of the lifted energy as energies, residuals and Jacobians (docs/method.md 3.1.4,
3.1.5; eq. 17, 18): one definition for the personalisation (engine.fit.personalize), the
training (engine.learn.trainer) and the external solvers of the benchmarks.

Each prior is a sum of squares E = r . r, weighted per point: its weight l' = l * N * MM2
(`prior_weight`) is the option's value l per data point and per (1 mm)^2, so that the same
value means the same thing for any number of points N.

* shape prior (17)        E_shape = w ((1 - beta_1)^2 + sum_{k>=2} beta_k^2)
                          r = sqrt(w) (beta - e_1),  dr/dbeta = sqrt(w) I
* joint-limit barrier (18) E_pose = w sum_i viol_i^4, viol_i = theta_i - theta_max_i above
                          the limit, theta_i - theta_min_i below it, 0 inside (the global
                          DOFs have no limits: `joint_limits`)
                          r_i = sqrt(w) viol_i^2,  dr_i/dtheta_i = 2 sqrt(w) viol_i
* skin-weight prior (3.1.5) E_skin = w sum_m (sum_b alpha_bm - 1)^2 over the learnable
                          weights alpha = exp(a) on their support
                          r_m = sqrt(w) (sum_b alpha_bm - 1),  dr_m/da_bm = sqrt(w) alpha_bm

* collision prior            E_coll = w sum_pairs (max(p_ij, 0) / 1 mm)^2 over the pairs of the
  (interpenetration)      hand's collision spheres (engine.model.spheres), p_ij = r_i + r_j
                          - |c_i - c_j| their overlap; c = (1 - s) J_a + s J_b on the posed
                          joints J(theta, beta), r = beta_1 r0
                          r = sqrt(w) p / 1 mm on the overlapping pairs,
                          dr/dtheta = -sqrt(w) / 1 mm n . (dc_i - dc_j), n = (c_i - c_j)/|..|,
                          dr/dbeta = sqrt(w) / 1 mm [(r0_i + r0_j) e_1 - n . (dc_i - dc_j)/dbeta]

The first two have a diagonal Jacobian (each residual depends on one unknown), so they come
as a `DiagonalPrior`: energy, r, the Jacobian's diagonal J, and what an LM loop adds to its
normal equations, the gradient g = J r and the Gauss-Newton curvature h = J^2 (for the shape
prior exactly w (beta - e_1) and w). Every Jacobian is checked by finite differences in
tests/engine/test_priors.py.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

MM2 = 1e-6  # (1 mm)^2 in m^2: the unit of the priors' weights
MM = 1e-3   # 1 mm in m: the unit of the collision prior's overlaps


@dataclass(frozen=True, eq=False)
class DiagonalPrior:
    """A prior sum_i r_i^2 whose residual r_i depends on unknown i alone, at one point.

    energy : float, E = sum r^2 (computed in the prior's own closed form)
    r, J   : (..., n) residuals and the diagonal of dr/dx
    g, h   : (..., n) gradient J r and Gauss-Newton curvature J^2 (half the energy's
             gradient and Hessian: the normal equations' right-hand side and diagonal)
    """

    energy: float
    r: np.ndarray
    J: np.ndarray
    g: np.ndarray
    h: np.ndarray


def prior_weight(l: float, n_points: int) -> float:
    """A prior's weight l' = l * N * MM2 for an option value l per point per mm^2 and N
    data points."""
    return l * n_points * MM2


def joint_limits(model) -> tuple:
    """(lo (D,), hi (D,)): theta_min / theta_max on the DOFs of a joint, -inf / +inf on the
    others (the six global DOFs), the box of the barrier (18)."""
    jmask = np.asarray(model.dof_bone) >= 0
    return (np.where(jmask, model.theta_min, -np.inf), np.where(jmask, model.theta_max, np.inf))


def limit_violation(theta: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """(..., D) how far each theta_i lies outside [lo_i, hi_i]: theta_i - lo_i (< 0) below,
    theta_i - hi_i (> 0) above, 0 inside or where the bound is infinite."""
    below = np.minimum(theta - lo, 0.0)
    above = np.maximum(theta - hi, 0.0)
    return np.where(np.isfinite(below), below, 0.0) + np.where(np.isfinite(above), above, 0.0)


def _rows(weight, x: np.ndarray) -> np.ndarray:
    """A weight per row of x (..., n) (a float, or one per row) as (..., 1)."""
    return np.asarray(weight, float).reshape(x.shape[:-1] + (1,))


def pose_prior(theta: np.ndarray, lo: np.ndarray, hi: np.ndarray, weight) -> DiagonalPrior:
    """The joint-limit barrier (18) of theta (D,) with weight w (a float), or of (F, D)
    with one weight per frame (F,), in the box [lo, hi] (`joint_limits`):
    E = sum w sum_i viol_i^4, r = sqrt(w) viol^2, J = 2 sqrt(w) viol (each (.., D))."""
    theta = np.asarray(theta, float)
    viol = limit_violation(theta, lo, hi)
    w = _rows(weight, theta)
    s = np.sqrt(w)
    r = s * viol ** 2
    J = 2.0 * s * viol
    energy = float(np.sum(w[..., 0] * np.sum(viol ** 4, axis=-1)))
    return DiagonalPrior(energy, r, J, J * r, J * J)


def shape_prior(beta: np.ndarray, weight) -> DiagonalPrior:
    """The shape prior (17) of beta (K,) with weight w (a float), or of (S, K) with one
    weight per subject (S,): E = sum w ((1 - beta_1)^2 + sum_{k>=2} beta_k^2),
    r = sqrt(w) (beta - e_1), J = sqrt(w); g = w (beta - e_1), h = w (each (.., K))."""
    beta = np.asarray(beta, float)
    d = beta.copy()
    d[..., 0] -= 1.0
    w = _rows(weight, beta)
    energy = float(np.sum(w[..., 0] * ((1 - beta[..., 0]) ** 2
                                       + np.sum(beta[..., 1:] ** 2, axis=-1))))
    s = np.sqrt(w)
    full = np.ones_like(beta)
    return DiagonalPrior(energy, s * d, s * full, w * d, w * full)


def skin_prior_energy(weights: np.ndarray, weight: float) -> float:
    """The skin-weight prior (docs/method.md 3.1.5) of the skin weights (M, B):
    w sum_m (sum_b alpha_bm - 1)^2."""
    return float(weight * np.sum((np.asarray(weights).sum(axis=1) - 1.0) ** 2))


def skin_prior(alpha: np.ndarray, rows, weight: float) -> tuple:
    """The skin-weight prior's residuals and Jacobian w.r.t. the log-weights a (alpha =
    exp(a), d alpha / d a = alpha) on their support.

    alpha (n_w,) the weights on the support; rows (M, n_w) sparse, rows[m, i] = 1 where
    support entry i belongs to vertex m. Returns r (M,) = sqrt(w) (rows @ alpha - 1) and
    J (M, n_w) CSR = rows * sqrt(w) alpha.
    """
    sw = np.sqrt(weight)
    r = sw * (rows @ alpha - 1.0)
    J = sp.csr_matrix(rows).multiply(sw * alpha[None, :]).tocsr()
    return r, J


@dataclass(frozen=True, eq=False)
class CollisionPrior:
    """The collision prior (interpenetration of the collision spheres) at one pose.

    energy : float, w sum (max(p, 0) / 1 mm)^2
    pairs  : (A,) int64, the overlapping pairs (indices into spheres.pairs)
    depth  : (A,) their overlaps p (m, > 0)
    r      : (A,) residuals sqrt(w) p / 1 mm
    J      : (A, D) dr/dtheta, or None (energy only)
    Jb     : (A, K) dr/dbeta, or None
    """

    energy: float
    pairs: np.ndarray
    depth: np.ndarray
    r: np.ndarray
    J: np.ndarray | None = None
    Jb: np.ndarray | None = None


def collision_prior(spheres, joints: np.ndarray, beta, weight: float,
                    dJ_dtheta: np.ndarray | None = None,
                    dJ_dbeta: np.ndarray | None = None) -> CollisionPrior:
    """The collision prior of one pose (module docstring): spheres an
    engine.model.spheres.CollisionSpheres, joints (B, 3) the posed joints J(theta, beta),
    beta (K,), weight w. With dJ_dtheta (B, 3, D) (and dJ_dbeta (B, 3, K)) also the
    Jacobians of the residuals (engine.model.kinematics.pose_jacobians' dJ_dtheta,
    dJ_dbeta)."""
    c = spheres.centres(joints)
    rad = spheres.radii(beta)
    i, j = spheres.pairs[:, 0], spheres.pairs[:, 1]
    diff = c[i] - c[j]
    dist = np.linalg.norm(diff, axis=1)
    pen = rad[i] + rad[j] - dist
    act = np.flatnonzero(pen > 0)
    sw = np.sqrt(float(weight)) / MM
    r = sw * pen[act]
    energy = float(r @ r)
    J = Jb = None
    if dJ_dtheta is not None or dJ_dbeta is not None:
        ia, ja = i[act], j[act]
        n = diff[act] / np.maximum(dist[act], 1e-12)[:, None]            # (A, 3)
        s = spheres.s

        def dcentre(dJ, k):
            return ((1.0 - s[k])[:, None, None] * dJ[spheres.joint_a[k]]
                    + s[k][:, None, None] * dJ[spheres.joint_b[k]])       # (A, 3, X)

        if dJ_dtheta is not None:
            dd = dcentre(dJ_dtheta, ia) - dcentre(dJ_dtheta, ja)
            J = -sw * np.einsum("ai,aix->ax", n, dd)
        if dJ_dbeta is not None:
            dd = dcentre(dJ_dbeta, ia) - dcentre(dJ_dbeta, ja)
            Jb = -sw * np.einsum("ai,aix->ax", n, dd)
            Jb[:, 0] += sw * (spheres.radius0[ia] + spheres.radius0[ja])
    return CollisionPrior(energy, act.astype(np.int64), pen[act], r, J, Jb)
