"""Compiled scoring, rigid alignment and posing of pose hypotheses for the automatic
initialisation (engine.fit.fast_init), each with a plain numpy reference or a test against
the model's own functions.

A hypothesis is a set of posed model samples: points Y (S, 3) with outward normals NY
(S, 3) on the model's limit surface, placed in the camera frame by a rotation R (3, 3) and
a translation t (3,): y = R y_s + t. Its score against a cloud X (N, 3) (normals NX),
with the Cauchy-like cost c(d) = log(1 + min(d, cap)^2 / sigma^2), is the sum of

    cloud term   mean over x of c(min_y |x - y|) + w_normal (1 - nx . n_y*), n_y* the
                 normal of the nearest sample (w_normal = 0 without normals);
    model term   mean over the samples the camera sees of c(min_x |y - x|): model surface
                 where the sensor saw none costs. "Sees": facing the camera (n_y . y < 0,
                 a camera at the origin) and not more than `tol` behind the observed depth
                 at its pixel (behind it, the sample is occluded: no evidence either way);
                 every sample when the cloud has no camera;
    free space   w_free times the fraction of those samples that are where the sensor saw
                 no hand (off the hand's pixels, off the image, behind the camera) or more
                 than `tol` in front of the observed depth.

Nearest neighbours are found by brute force: the clouds and sample sets here are small
(tens to a few hundred points), and one pass over all pairs in compiled code beats
building a tree per hypothesis.
"""
from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def _score_one(R, t, Y, NY, X, NX, use_nx, rays, sigma2, cap2, w_normal, fx, fy, cx, cy,
               depth, u0, v0, tol, use_depth, w_free, vis_cloud, Yw, Nw, seen, best_s):
    S = Y.shape[0]
    N = X.shape[0]
    for s in range(S):
        for i in range(3):
            Yw[s, i] = R[i, 0] * Y[s, 0] + R[i, 1] * Y[s, 1] + R[i, 2] * Y[s, 2] + t[i]
            Nw[s, i] = R[i, 0] * NY[s, 0] + R[i, 1] * NY[s, 1] + R[i, 2] * NY[s, 2]
    # which samples the camera sees (seen[s]), and how many of those lie in free space
    nvis = 0
    free = 0
    for s in range(S):
        seen[s] = False
        best_s[s] = 1e300
        if rays and (Nw[s, 0] * Yw[s, 0] + Nw[s, 1] * Yw[s, 1] + Nw[s, 2] * Yw[s, 2]) >= 0.0:
            continue
        if use_depth:
            z = Yw[s, 2]
            obs = 0.0
            if z > 1e-3:
                u = int(np.floor(fx * Yw[s, 0] / z + cx + 0.5)) - u0
                v = int(np.floor(fy * Yw[s, 1] / z + cy + 0.5)) - v0
                if u >= 0 and v >= 0 and u < depth.shape[1] and v < depth.shape[0]:
                    obs = depth[v, u]
            if obs > 0.0 and z > obs + tol:
                continue                 # behind the observed surface: occluded
            if obs == 0.0 or z < obs - tol:
                free += 1                # where the sensor saw no hand, or in front of it
        seen[s] = True
        nvis += 1
    # one pass over all pairs: every point's nearest sample (cloud -> model) and every
    # seen sample's nearest point (model -> cloud)
    e1 = 0.0
    only_seen = vis_cloud and nvis > 0
    for n in range(N):
        best = 1e300
        arg = 0
        for s in range(S):
            d0 = X[n, 0] - Yw[s, 0]
            d1 = X[n, 1] - Yw[s, 1]
            d2 = X[n, 2] - Yw[s, 2]
            d = d0 * d0 + d1 * d1 + d2 * d2
            if d < best and (seen[s] or not only_seen):
                best = d
                arg = s
            if d < best_s[s]:
                best_s[s] = d
        e1 += np.log1p(min(best, cap2) / sigma2)
        if use_nx:
            e1 += w_normal * (1.0 - (NX[n, 0] * Nw[arg, 0] + NX[n, 1] * Nw[arg, 1]
                                     + NX[n, 2] * Nw[arg, 2]))
    e1 /= max(N, 1)
    if nvis == 0:
        # a hypothesis showing the camera no surface at all cannot be right
        return e1 + np.log1p(cap2 / sigma2) + w_free
    e2 = 0.0
    for s in range(S):
        if seen[s]:
            e2 += np.log1p(min(best_s[s], cap2) / sigma2)
    e2 /= nvis
    fs = free / nvis if use_depth else 0.0
    return e1 + e2 + w_free * fs


@njit(cache=True, nogil=True)
def scores_kernel(R, t, group, Y, NY, X, NX, use_nx, rays, sigma2, cap2, w_normal,
                  fx, fy, cx, cy, depth, u0, v0, tol, use_depth, w_free, vis_cloud, out):
    """out[c] = the score of hypothesis c: samples Y[group[c]], NY[group[c]] (G, S, 3)
    placed by R[c] (C, 3, 3), t[c] (C, 3) against the cloud X (N, 3), NX (N, 3); with
    vis_cloud the cloud term's nearest samples are among those the camera sees only."""
    S = Y.shape[1]
    Yw = np.empty((S, 3))
    Nw = np.empty((S, 3))
    seen = np.empty(S, np.bool_)
    best_s = np.empty(S)
    for c in range(R.shape[0]):
        g = group[c]
        out[c] = _score_one(R[c], t[c], Y[g], NY[g], X, NX, use_nx, rays, sigma2, cap2,
                            w_normal, fx, fy, cx, cy, depth, u0, v0, tol, use_depth,
                            w_free, vis_cloud, Yw, Nw, seen, best_s)


@njit(cache=True, nogil=True)
def _rotvec_matrix(w, out):
    """out (3, 3) = the rotation of rotation vector w (3,) (Rodrigues), in plain loops (no
    matrix products: they would pull numba's BLAS bindings into the compilation)."""
    a = np.sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2])
    if a < 1e-12:
        s, c = 1.0, 0.5
    else:
        s, c = np.sin(a) / a, (1.0 - np.cos(a)) / (a * a)
    K = ((0.0, -w[2], w[1]), (w[2], 0.0, -w[0]), (-w[1], w[0], 0.0))
    for i in range(3):
        for j in range(3):
            kk = K[i][0] * K[0][j] + K[i][1] * K[1][j] + K[i][2] * K[2][j]
            out[i, j] = (1.0 if i == j else 0.0) + s * K[i][j] + c * kk


@njit(cache=True, nogil=True)
def _solve_spd(H, g, x):
    """x = H^-1 g for a symmetric positive definite H (n, n), by Cholesky in plain loops (a
    6 x 6 system here: numba's np.linalg.solve costs more to compile than the whole ICP)."""
    n = H.shape[0]
    L = np.zeros((n, n))
    for i in range(n):
        for j in range(i + 1):
            v = H[i, j]
            for k in range(j):
                v -= L[i, k] * L[j, k]
            if i == j:
                L[i, i] = np.sqrt(max(v, 1e-300))
            else:
                L[i, j] = v / L[j, j]
    y = np.empty(n)
    for i in range(n):
        v = g[i]
        for k in range(i):
            v -= L[i, k] * y[k]
        y[i] = v / L[i, i]
    for i in range(n - 1, -1, -1):
        v = y[i]
        for k in range(i + 1, n):
            v -= L[k, i] * x[k]
        x[i] = v / L[i, i]


@njit(cache=True, nogil=True)
def icp_kernel(R, t, Y, NY, X, NX, use_nx, iters, sigma2, Rout, tout):
    """Robust point-to-plane rigid ICP of the cloud X (N, 3) onto the samples Y (S, 3)
    (outward normals NY), from y_world = R y + t: each iteration matches every cloud point
    to its nearest sample (in the samples' frame), weights it 1 / (1 + d^2 / sigma2) (0
    when its normal and the sample's disagree by more than ~100 degrees), and takes one
    Gauss-Newton step of the weighted point-to-plane distances. Writes Rout, tout."""
    N = X.shape[0]
    S = Y.shape[0]
    Rc = np.empty((3, 3))
    tc = np.empty(3)
    for i in range(3):
        tc[i] = t[i]
        for k in range(3):
            Rc[i, k] = R[i, k]
    xm = np.empty(3)
    nx = np.empty(3)
    H = np.empty((6, 6))
    g = np.empty(6)
    J = np.empty(6)
    dx = np.empty(6)
    dR = np.empty((3, 3))
    Rn = np.empty((3, 3))
    for _ in range(iters):
        H[:, :] = 0.0
        g[:] = 0.0
        for n in range(N):
            # the cloud point in the samples' frame: R^T (x - t)
            for i in range(3):
                xm[i] = (Rc[0, i] * (X[n, 0] - tc[0]) + Rc[1, i] * (X[n, 1] - tc[1])
                         + Rc[2, i] * (X[n, 2] - tc[2]))
            best = 1e300
            j = 0
            for s in range(S):
                d0 = xm[0] - Y[s, 0]
                d1 = xm[1] - Y[s, 1]
                d2 = xm[2] - Y[s, 2]
                d = d0 * d0 + d1 * d1 + d2 * d2
                if d < best:
                    best = d
                    j = s
            w = 1.0 / (1.0 + best / sigma2)
            if use_nx:
                for i in range(3):
                    nx[i] = Rc[0, i] * NX[n, 0] + Rc[1, i] * NX[n, 1] + Rc[2, i] * NX[n, 2]
                if nx[0] * NY[j, 0] + nx[1] * NY[j, 1] + nx[2] * NY[j, 2] <= -0.2:
                    continue
            r = (NY[j, 0] * (xm[0] - Y[j, 0]) + NY[j, 1] * (xm[1] - Y[j, 1])
                 + NY[j, 2] * (xm[2] - Y[j, 2]))
            # d/d(omega, dt) of n . (xm + omega x xm + dt - y) = [xm x n, n]
            J[0] = xm[1] * NY[j, 2] - xm[2] * NY[j, 1]
            J[1] = xm[2] * NY[j, 0] - xm[0] * NY[j, 2]
            J[2] = xm[0] * NY[j, 1] - xm[1] * NY[j, 0]
            J[3] = NY[j, 0]
            J[4] = NY[j, 1]
            J[5] = NY[j, 2]
            for a in range(6):
                g[a] -= w * J[a] * r
                for b in range(6):
                    H[a, b] += w * J[a] * J[b]
        for a in range(6):
            H[a, a] += 1e-9
        _solve_spd(H, g, dx)
        _rotvec_matrix(dx[:3], dR)
        # xm' = dR xm + dt  =>  world = R' xm' + t' with R' = R dR^T, t' = t - R' dt
        for i in range(3):
            for k in range(3):
                Rn[i, k] = Rc[i, 0] * dR[k, 0] + Rc[i, 1] * dR[k, 1] + Rc[i, 2] * dR[k, 2]
        for i in range(3):
            tc[i] -= Rn[i, 0] * dx[3] + Rn[i, 1] * dx[4] + Rn[i, 2] * dx[5]
            for k in range(3):
                Rc[i, k] = Rn[i, k]
    for i in range(3):
        tout[i] = tc[i]
        for k in range(3):
            Rout[i, k] = Rc[i, k]


@njit(cache=True, nogil=True)
def icp_batch_kernel(R, t, Y, NY, X, NX, use_nx, iters, sigma2, Rout, tout):
    """icp_kernel from every start R[c] (C, 3, 3), t[c] (C, 3): Rout (C, 3, 3), tout (C, 3)."""
    for c in range(R.shape[0]):
        icp_kernel(R[c], t[c], Y, NY, X, NX, use_nx, iters, sigma2, Rout[c], tout[c])


@njit(cache=True, nogil=True)
def posed_samples_kernel(ptr, bone, Z, Zu, Zv, A, parents, joint_dofs, joint_bone, w_ax, o,
                         Om, tg, want_jac, Y, N, dY):
    """Posed surface samples, their unit normals and (want_jac) dY/dtheta, eq. (7)-(8).

    A sample is a fixed linear combination of control vertices (its limit-surface stencil
    W_sm), so with skinning weights alpha_mb its posed position is sum_b A_b Z_sb with
    Z_sb = sum_m W_sm alpha_mb [v_m; 1], precomputed; the tangents likewise from the
    stencil's u-derivatives (Zu, Zv). Stored sparsely: sample s has the bones
    bone[ptr[s]:ptr[s+1]] with rows Z, Zu, Zv (nnz, 4) there. A (B, 3, 4) skinning
    transforms; the rest as engine.model.kinematics._dtheta_kernel (whose chain
    accumulation this mirrors): for joint DOF j on bone c with world axis w_j through o_j,
    dY_s/dtheta_j = w_j x (sum_{b in subtree(c)} A_b Z_sb - o_j sum_{b in subtree(c)} Z_sb[3]).
    Writes Y (S, 3), N (S, 3) and, with want_jac, dY (S, 3, D) (zero on entry).
    """
    S = ptr.shape[0] - 1
    B = A.shape[0]
    Dj = joint_dofs.shape[0]
    Zc = np.zeros((B, 3))
    Wc = np.zeros(B)
    for s in range(S):
        p0 = 0.0
        p1 = 0.0
        p2 = 0.0
        u0 = 0.0
        u1 = 0.0
        u2 = 0.0
        v0 = 0.0
        v1 = 0.0
        v2 = 0.0
        ws = 0.0
        for q in range(ptr[s], ptr[s + 1]):
            b = bone[q]
            u0 += A[b, 0, 0] * Zu[q, 0] + A[b, 0, 1] * Zu[q, 1] + A[b, 0, 2] * Zu[q, 2] + A[b, 0, 3] * Zu[q, 3]
            u1 += A[b, 1, 0] * Zu[q, 0] + A[b, 1, 1] * Zu[q, 1] + A[b, 1, 2] * Zu[q, 2] + A[b, 1, 3] * Zu[q, 3]
            u2 += A[b, 2, 0] * Zu[q, 0] + A[b, 2, 1] * Zu[q, 1] + A[b, 2, 2] * Zu[q, 2] + A[b, 2, 3] * Zu[q, 3]
            v0 += A[b, 0, 0] * Zv[q, 0] + A[b, 0, 1] * Zv[q, 1] + A[b, 0, 2] * Zv[q, 2] + A[b, 0, 3] * Zv[q, 3]
            v1 += A[b, 1, 0] * Zv[q, 0] + A[b, 1, 1] * Zv[q, 1] + A[b, 1, 2] * Zv[q, 2] + A[b, 1, 3] * Zv[q, 3]
            v2 += A[b, 2, 0] * Zv[q, 0] + A[b, 2, 1] * Zv[q, 1] + A[b, 2, 2] * Zv[q, 2] + A[b, 2, 3] * Zv[q, 3]
            c = Z[q, 3]
            if c == 0.0:
                continue
            x0 = A[b, 0, 0] * Z[q, 0] + A[b, 0, 1] * Z[q, 1] + A[b, 0, 2] * Z[q, 2] + A[b, 0, 3] * c
            x1 = A[b, 1, 0] * Z[q, 0] + A[b, 1, 1] * Z[q, 1] + A[b, 1, 2] * Z[q, 2] + A[b, 1, 3] * c
            x2 = A[b, 2, 0] * Z[q, 0] + A[b, 2, 1] * Z[q, 1] + A[b, 2, 2] * Z[q, 2] + A[b, 2, 3] * c
            p0 += x0
            p1 += x1
            p2 += x2
            ws += c
            if want_jac:
                k = b
                while k >= 0:
                    Zc[k, 0] += x0
                    Zc[k, 1] += x1
                    Zc[k, 2] += x2
                    Wc[k] += c
                    k = parents[k]
        Y[s, 0] = p0
        Y[s, 1] = p1
        Y[s, 2] = p2
        n0 = u1 * v2 - u2 * v1
        n1 = u2 * v0 - u0 * v2
        n2 = u0 * v1 - u1 * v0
        nn = np.sqrt(n0 * n0 + n1 * n1 + n2 * n2)
        if nn > 0.0:
            N[s, 0] = n0 / nn
            N[s, 1] = n1 / nn
            N[s, 2] = n2 / nn
        else:
            N[s, 0] = 0.0
            N[s, 1] = 0.0
            N[s, 2] = 0.0
        if not want_jac:
            continue
        q0 = p0 - ws * tg[0]
        q1 = p1 - ws * tg[1]
        q2 = p2 - ws * tg[2]
        for r in range(3):
            for i in range(3):
                dY[s, i, r] = Om[r, i, 0] * q0 + Om[r, i, 1] * q1 + Om[r, i, 2] * q2
            dY[s, r, 3 + r] = ws
        for j in range(Dj):
            c = joint_bone[j]
            wc = Wc[c]
            if wc == 0.0:
                continue
            d0 = Zc[c, 0] - wc * o[j, 0]
            d1 = Zc[c, 1] - wc * o[j, 1]
            d2 = Zc[c, 2] - wc * o[j, 2]
            col = joint_dofs[j]
            dY[s, 0, col] = w_ax[j, 1] * d2 - w_ax[j, 2] * d1
            dY[s, 1, col] = w_ax[j, 2] * d0 - w_ax[j, 0] * d2
            dY[s, 2, col] = w_ax[j, 0] * d1 - w_ax[j, 1] * d0
        for k in range(B):
            Zc[k, 0] = 0.0
            Zc[k, 1] = 0.0
            Zc[k, 2] = 0.0
            Wc[k] = 0.0


@njit(cache=True, nogil=True)
def nearest_kernel(X, Y, j_out, d2_out):
    """For every x in X (N, 3) the index of its nearest y in Y (S, 3) and the squared
    distance (brute force: the sets are small)."""
    for n in range(X.shape[0]):
        d2_out[n], j_out[n] = _nearest_to(X, n, Y)


@njit(cache=True, nogil=True, inline="always")
def _nearest_to(P, i, Q):
    """(squared distance, index) of the point of Q (S, 3) nearest to P[i] (the first of
    equals)."""
    best = 1e300
    arg = 0
    for s in range(Q.shape[0]):
        d0 = P[i, 0] - Q[s, 0]
        d1 = P[i, 1] - Q[s, 1]
        d2 = P[i, 2] - Q[s, 2]
        d = d0 * d0 + d1 * d1 + d2 * d2
        if d < best:
            best = d
            arg = s
    return best, arg


@njit(cache=True, nogil=True, inline="always")
def _nearest_masked(P, i, Q, mask):
    """_nearest_to among the points of Q whose mask is set."""
    best = 1e300
    arg = 0
    for s in range(Q.shape[0]):
        if not mask[s]:
            continue
        d0 = P[i, 0] - Q[s, 0]
        d1 = P[i, 1] - Q[s, 1]
        d2 = P[i, 2] - Q[s, 2]
        d = d0 * d0 + d1 * d1 + d2 * d2
        if d < best:
            best = d
            arg = s
    return best, arg


@njit(cache=True, nogil=True)
def icp_system_kernel(X, NX, use_nx, Y, NY, dY, fi, vis, s2, w_model, vis_cloud, H, g):
    """The normal equations H (Df, Df), g (Df,) of one articulated-ICP iteration
    (engine.fit.fast_init.articulated_icp, whose docstring states the two sides; the
    numpy original is tests/engine/reference_numpy.py's `icp_system_reference`): cloud X (N, 3), NX (N, 3) (use_nx:
    whether NX holds normals); posed samples Y (S, 3), NY (S, 3) with dY/dtheta dY (S, 3, D);
    fi (Df,) the free DOFs; vis (S,) bool the samples the camera sees; s2 = sigma^2;
    vis_cloud: every point matched to its nearest sample among those the camera sees (a
    point cannot be the image of a finger hidden behind the palm), else among all."""
    N = X.shape[0]
    S = Y.shape[0]
    Df = fi.shape[0]
    for a in range(Df):
        g[a] = 0.0
        for b in range(Df):
            H[a, b] = 0.0
    J = np.empty(Df)
    wn = 1.0 / max(N, 1)
    nvis = 0
    for s in range(S):
        if vis[s]:
            nvis += 1
    only_seen = vis_cloud and nvis > 0
    for n in range(N):                              # cloud -> model (point to plane)
        if only_seen:
            best, j = _nearest_masked(X, n, Y, vis)
        else:
            best, j = _nearest_to(X, n, Y)
        w = 1.0 / (1.0 + best / s2)
        if use_nx and (NX[n, 0] * NY[j, 0] + NX[n, 1] * NY[j, 1] + NX[n, 2] * NY[j, 2]) <= -0.2:
            w = 0.0
        w *= wn
        r = (NY[j, 0] * (X[n, 0] - Y[j, 0]) + NY[j, 1] * (X[n, 1] - Y[j, 1])
             + NY[j, 2] * (X[n, 2] - Y[j, 2]))
        for a in range(Df):
            c = fi[a]
            J[a] = -(NY[j, 0] * dY[j, 0, c] + NY[j, 1] * dY[j, 1, c] + NY[j, 2] * dY[j, 2, c])
        _accumulate(H, g, J, w, r)
    wv = w_model / max(nvis, 1)
    for s in range(S):                              # visible model -> cloud
        if not vis[s]:
            continue
        best, k = _nearest_to(Y, s, X)
        w = wv / (1.0 + best / s2)
        e0 = Y[s, 0] - X[k, 0]
        e1 = Y[s, 1] - X[k, 1]
        e2 = Y[s, 2] - X[k, 2]
        if use_nx:
            m0, m1, m2 = NX[k, 0], NX[k, 1], NX[k, 2]
            r = m0 * e0 + m1 * e1 + m2 * e2
        else:
            r = np.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
            rr = max(r, 1e-12)
            m0, m1, m2 = e0 / rr, e1 / rr, e2 / rr
        for a in range(Df):
            c = fi[a]
            J[a] = m0 * dY[s, 0, c] + m1 * dY[s, 1, c] + m2 * dY[s, 2, c]
        _accumulate(H, g, J, w, r)


@njit(cache=True, nogil=True, inline="always")
def _accumulate(H, g, J, w, r):
    """H += w J J^T (upper triangle mirrored), g += w r J."""
    Df = J.shape[0]
    for a in range(Df):
        wa = w * J[a]
        g[a] += wa * r
        for b in range(a, Df):
            v = wa * J[b]
            H[a, b] += v
            if b != a:
                H[b, a] += v


# The warm-up's list (the automatic initialisation's kernels): (kernel, the kernels it calls,
# the argument types of every call a fit makes) in the notation of
# engine.fit.kernel_warmup.parse_signature; engine.fit.kernel_warmup compiles them by these types.
WARMUP_KERNELS = (
    (_score_one, (), (
        "f8:2C, f8:1C, f8:2C*4, b, b, f8*7, f8:2C, i8, i8, f8, b, f8, b, f8:2C*2, b:1C, "
        "f8:1C",)),
    (_rotvec_matrix, (), ("f8:1C, f8:2C",)),
    (_solve_spd, (), ("f8:2C, f8:1C, f8:1C",)),
    (icp_kernel, (_rotvec_matrix, _solve_spd), (
        "f8:2C, f8:1C, f8:2C*4, b, i8, f8, f8:2C, f8:1C",)),
    (icp_batch_kernel, (icp_kernel,), (
        "f8:3C, f8:2C*5, b, i8, f8, f8:3C, f8:2C",)),
    (icp_system_kernel, (), (
        "f8:2C*2, b, f8:2C*2, f8:3C, i8:1C, b:1C, f8, f8, b, f8:2C, f8:1C",)),
    (posed_samples_kernel, (), (
        "i8:1C*2, f8:2C*3, f8:3C, i8:1C*3, f8:2C*2, f8:3C, f8:1C, b, f8:2C*2, f8:3C",)),
    (scores_kernel, (_score_one,), (
        "f8:3C, f8:2C, i8:1C, f8:3C*2, f8:2C*2, b, b, f8*7, f8:2C, i8, i8, f8, b, f8, "
        "b, f8:1C",)),
)
