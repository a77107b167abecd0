"""Compiled per-frame products of the training LM's reduced system (engine.learn.reduced_system).

The joint LM of engine.learn.trainer solves the reduced normal equations (J^T P J + D) p = -g by
matrix-free PCG, where per frame J maps the reduced step p = (px: the frame's pose and
shape, pV, pL: the model's V (K, M, 3) and L (K, B, 3), pw: the log skin weights on their
support) to the change of the frame's residuals (N, R), and P is the per-point Schur
projection that eliminates each u (2x2). One product per frame and PCG iteration is

    y   = Jx2 px + G9 . C9 dP,       dP_m = R_m sum_k beta_k pV_km
                                           + sum_c W_mc Rd_c sum_k beta_k pL_kc
                                           + sum_{i: m_i = m} Xw_i pw_i
    z   = y - Ju (Ju^T Ju + D)^-1 Ju^T y          (per point; `inv` holds the 2x2 inverse)
    out += J^T z                                  (px, V, L and w parts)

with Jx2 (N R, X) the frame's pose/shape Jacobian (frame_terms), G9 (N, R, 9) d r / d(S,
S_v, S_w), C9 (3N, M) CSR the stencils (row 3 n + t), R_m the skinning blend (M, 3, 3), W
(M, B) CSR the subtree weights and Rd (B, 3, 3) the joint terms of engine.model.kinematics, Xw
(n_w, 3) = dp_{m_i} / da_i. engine.learn.reduced_system.forward_product and adjoint_product
call these; tests compare them with array code (tests/engine/train_reference.py).
stencil_rows builds the frames' C9 (the sparse
product W1 @ S1 without scipy's per-frame overhead).
"""
from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def frame_forward(px, pV, pL, pw, beta, Jx2, G9, c_ptr, c_idx, c_val, blend, w_ptr, w_idx,
                  w_val, Rd, Xw, sup_m, do_model, do_skin, dP, y):  # pragma: no cover - compiled
    """y (N, R) = J p for one frame (see the module docstring). dP (M, 3) is scratch."""
    N, R = y.shape[0], y.shape[1]
    X = Jx2.shape[1]
    for i in range(N * R):
        acc = 0.0
        for x in range(X):
            acc += Jx2[i, x] * px[x]
        y[i // R, i % R] = acc
    if not (do_model or do_skin):
        return
    _model_dP(pV, pL, pw, beta, blend, w_ptr, w_idx, w_val, Rd, Xw, sup_m, do_model,
              do_skin, dP)
    s9 = np.zeros(9)
    for n in range(N):
        for t in range(3):
            a0 = 0.0
            a1 = 0.0
            a2 = 0.0
            row = 3 * n + t
            for e in range(c_ptr[row], c_ptr[row + 1]):
                m = c_idx[e]
                cv = c_val[e]
                a0 += cv * dP[m, 0]
                a1 += cv * dP[m, 1]
                a2 += cv * dP[m, 2]
            s9[3 * t] = a0
            s9[3 * t + 1] = a1
            s9[3 * t + 2] = a2
        for r in range(R):
            acc = 0.0
            for k in range(9):
                acc += G9[n, r, k] * s9[k]
            y[n, r] += acc


@njit(cache=True, nogil=True)
def frame_adjoint(z, beta, Jx2, G9, c_ptr, c_idx, c_val, blend, w_ptr, w_idx, w_val, Rd,
                  Xw, sup_m, do_model, do_skin, dPa, gx, gV, gL, gw):  # pragma: no cover
    """Accumulate J^T z of one frame: gx (X,) += , gV (K, M, 3) +=, gL (K, B, 3) +=,
    gw (n_w,) +=. dPa (M, 3) is scratch."""
    N, R = z.shape[0], z.shape[1]
    X = Jx2.shape[1]
    M = dPa.shape[0]
    for i in range(N * R):
        zi = z[i // R, i % R]
        if zi != 0.0:
            for x in range(X):
                gx[x] += Jx2[i, x] * zi
    if not (do_model or do_skin):
        return
    for m in range(M):
        dPa[m, 0] = 0.0
        dPa[m, 1] = 0.0
        dPa[m, 2] = 0.0
    s9 = np.zeros(9)
    for n in range(N):
        for k in range(9):
            acc = 0.0
            for r in range(R):
                acc += G9[n, r, k] * z[n, r]
            s9[k] = acc
        for t in range(3):
            row = 3 * n + t
            a0 = s9[3 * t]
            a1 = s9[3 * t + 1]
            a2 = s9[3 * t + 2]
            for e in range(c_ptr[row], c_ptr[row + 1]):
                m = c_idx[e]
                cv = c_val[e]
                dPa[m, 0] += cv * a0
                dPa[m, 1] += cv * a1
                dPa[m, 2] += cv * a2
    _model_adjoint(dPa, beta, blend, w_ptr, w_idx, w_val, Rd, Xw, sup_m, do_model, do_skin,
                   gV, gL, gw)


@njit(cache=True, nogil=True)
def _model_adjoint(dPa, beta, blend, w_ptr, w_idx, w_val, Rd, Xw, sup_m, do_model, do_skin,
                   gV, gL, gw):  # pragma: no cover - compiled
    """gV, gL, gw += the model and skin parts of J^T z from dPa (M, 3), the adjoint at the
    control vertices (_model_dP's adjoint; frame_adjoint's and frame_product's last part)."""
    M = dPa.shape[0]
    K = beta.shape[0]
    if do_model:
        B = Rd.shape[0]
        wa = np.zeros((B, 3))
        for m in range(M):
            a0, a1, a2 = dPa[m, 0], dPa[m, 1], dPa[m, 2]
            for j in range(3):
                v = blend[m, 0, j] * a0 + blend[m, 1, j] * a1 + blend[m, 2, j] * a2
                for k in range(K):
                    gV[k, m, j] += beta[k] * v
            for e in range(w_ptr[m], w_ptr[m + 1]):
                c = w_idx[e]
                wv = w_val[e]
                wa[c, 0] += wv * a0
                wa[c, 1] += wv * a1
                wa[c, 2] += wv * a2
        for c in range(B):
            for j in range(3):
                v = Rd[c, 0, j] * wa[c, 0] + Rd[c, 1, j] * wa[c, 1] + Rd[c, 2, j] * wa[c, 2]
                for k in range(K):
                    gL[k, c, j] += beta[k] * v
    if do_skin:
        for i in range(sup_m.shape[0]):
            m = sup_m[i]
            gw[i] += Xw[i, 0] * dPa[m, 0] + Xw[i, 1] * dPa[m, 1] + Xw[i, 2] * dPa[m, 2]


@njit(cache=True, nogil=True)
def _model_dP(pV, pL, pw, beta, blend, w_ptr, w_idx, w_val, Rd, Xw, sup_m, do_model, do_skin,
              dP):  # pragma: no cover - compiled
    """dP (M, 3) = the model and skin parts of a step (frame_forward's first half)."""
    M = dP.shape[0]
    K = beta.shape[0]
    for m in range(M):
        dP[m, 0] = 0.0
        dP[m, 1] = 0.0
        dP[m, 2] = 0.0
    if do_model:
        B = Rd.shape[0]
        q = np.zeros((B, 3))
        for c in range(B):
            d0 = 0.0
            d1 = 0.0
            d2 = 0.0
            for k in range(K):
                d0 += beta[k] * pL[k, c, 0]
                d1 += beta[k] * pL[k, c, 1]
                d2 += beta[k] * pL[k, c, 2]
            for i in range(3):
                q[c, i] = Rd[c, i, 0] * d0 + Rd[c, i, 1] * d1 + Rd[c, i, 2] * d2
        for m in range(M):
            d0 = 0.0
            d1 = 0.0
            d2 = 0.0
            for k in range(K):
                d0 += beta[k] * pV[k, m, 0]
                d1 += beta[k] * pV[k, m, 1]
                d2 += beta[k] * pV[k, m, 2]
            for i in range(3):
                dP[m, i] += blend[m, i, 0] * d0 + blend[m, i, 1] * d1 + blend[m, i, 2] * d2
            for e in range(w_ptr[m], w_ptr[m + 1]):
                c = w_idx[e]
                wv = w_val[e]
                dP[m, 0] += wv * q[c, 0]
                dP[m, 1] += wv * q[c, 1]
                dP[m, 2] += wv * q[c, 2]
    if do_skin:
        for i in range(sup_m.shape[0]):
            m = sup_m[i]
            dP[m, 0] += Xw[i, 0] * pw[i]
            dP[m, 1] += Xw[i, 1] * pw[i]
            dP[m, 2] += Xw[i, 2] * pw[i]


@njit(cache=True, nogil=True)
def frame_product(p, th0, b0, Df, pV, pL, pw, beta, Jx2, G9, c_ptr, c_idx, c_val, blend,
                  w_ptr, w_idx, w_val, Rd, Xw, sup_m, do_model, do_skin, Ju, inv, dP, dPa,
                  gx, out, gV, gL, gw):  # pragma: no cover - compiled
    """One frame's J^T P J p, added into out (the reduced vector: the frame's pose at
    th0..th0+Df, its shape at b0..b0+K) and the model and skin parts gV, gL, gw (views of
    it, or placeholders when fixed): frame_forward, schur_project and frame_adjoint in one
    pass over the points, so that each point's rows of Jx2, G9 and C9 are read from memory
    once, not twice. The same operations in the same order as those three, so the same
    numbers to the last bit. p (n,) the reduced vector; dP, dPa (M, 3) and gx (X,) scratch."""
    N, R = G9.shape[0], G9.shape[1]
    X = Jx2.shape[1]
    M = dPa.shape[0]
    for x in range(X):
        gx[x] = 0.0
    px = np.empty(X)
    for x in range(Df):
        px[x] = p[th0 + x]
    for x in range(Df, X):
        px[x] = p[b0 + x - Df]
    full = do_model or do_skin
    if full:
        _model_dP(pV, pL, pw, beta, blend, w_ptr, w_idx, w_val, Rd, Xw, sup_m, do_model,
                  do_skin, dP)
        for m in range(M):
            dPa[m, 0] = 0.0
            dPa[m, 1] = 0.0
            dPa[m, 2] = 0.0
    y = np.empty(R)
    s9 = np.zeros(9)
    for n in range(N):
        for r in range(R):              # forward: y = Jx2 px + G9 . C9 dP
            i = n * R + r
            acc = 0.0
            for x in range(X):
                acc += Jx2[i, x] * px[x]
            y[r] = acc
        if full:
            # the point's three stencil rows share one column pattern (stencil_rows): one
            # pass over it gives the nine sums, each over the columns in order as before
            e0 = c_ptr[3 * n]
            w = c_ptr[3 * n + 1] - e0
            a0 = 0.0
            a1 = 0.0
            a2 = 0.0
            b0_ = 0.0
            b1_ = 0.0
            b2_ = 0.0
            d0 = 0.0
            d1 = 0.0
            d2 = 0.0
            for j in range(w):
                m = c_idx[e0 + j]
                q0, q1, q2 = dP[m, 0], dP[m, 1], dP[m, 2]
                cv = c_val[e0 + j]
                a0 += cv * q0
                a1 += cv * q1
                a2 += cv * q2
                cv = c_val[e0 + w + j]
                b0_ += cv * q0
                b1_ += cv * q1
                b2_ += cv * q2
                cv = c_val[e0 + 2 * w + j]
                d0 += cv * q0
                d1 += cv * q1
                d2 += cv * q2
            s9[0] = a0
            s9[1] = a1
            s9[2] = a2
            s9[3] = b0_
            s9[4] = b1_
            s9[5] = b2_
            s9[6] = d0
            s9[7] = d1
            s9[8] = d2
            for r in range(R):
                acc = 0.0
                for k in range(9):
                    acc += G9[n, r, k] * s9[k]
                y[r] += acc
        a0 = 0.0                        # the Schur projection of the point's u
        a1 = 0.0
        for r in range(R):
            a0 += Ju[n, r, 0] * y[r]
            a1 += Ju[n, r, 1] * y[r]
        c0 = inv[0, n] * a0 + inv[1, n] * a1
        c1 = inv[1, n] * a0 + inv[2, n] * a1
        for r in range(R):
            y[r] -= Ju[n, r, 0] * c0 + Ju[n, r, 1] * c1
        for r in range(R):              # adjoint: gx += Jx2^T z, dPa += C9^T G9^T z
            zi = y[r]
            if zi != 0.0:
                i = n * R + r
                for x in range(X):
                    gx[x] += Jx2[i, x] * zi
        if full:
            for k in range(9):
                acc = 0.0
                for r in range(R):
                    acc += G9[n, r, k] * y[r]
                s9[k] = acc
            # each column appears once in each of the three rows, so adding the rows'
            # terms column by column adds them to dPa[m] in the same order (row 0, 1, 2)
            for j in range(w):
                m = c_idx[e0 + j]
                cv0 = c_val[e0 + j]
                cv1 = c_val[e0 + w + j]
                cv2 = c_val[e0 + 2 * w + j]
                dPa[m, 0] = ((dPa[m, 0] + cv0 * s9[0]) + cv1 * s9[3]) + cv2 * s9[6]
                dPa[m, 1] = ((dPa[m, 1] + cv0 * s9[1]) + cv1 * s9[4]) + cv2 * s9[7]
                dPa[m, 2] = ((dPa[m, 2] + cv0 * s9[2]) + cv1 * s9[5]) + cv2 * s9[8]
    _model_adjoint(dPa, beta, blend, w_ptr, w_idx, w_val, Rd, Xw, sup_m, do_model, do_skin,
                   gV, gL, gw)
    for x in range(Df):
        out[th0 + x] += gx[x]
    for x in range(Df, X):
        out[b0 + x - Df] += gx[x]


@njit(cache=True, nogil=True)
def schur_project(y, Ju, inv):  # pragma: no cover - compiled
    """In place: y <- y - Ju (Ju^T Ju + D)^-1 Ju^T y per point; inv (3, N) = (00, 01, 11)."""
    N, R = y.shape[0], y.shape[1]
    for n in range(N):
        a0 = 0.0
        a1 = 0.0
        for r in range(R):
            a0 += Ju[n, r, 0] * y[n, r]
            a1 += Ju[n, r, 1] * y[n, r]
        b0 = inv[0, n] * a0 + inv[1, n] * a1
        b1 = inv[1, n] * a0 + inv[2, n] * a1
        for r in range(R):
            y[n, r] -= Ju[n, r, 0] * b0 + Ju[n, r, 1] * b1


@njit(cache=True, nogil=True)
def stencil_rows(idx, w, dw, s_ptr, s_idx, s_val, M):  # pragma: no cover - compiled
    """C9 = W1 @ S1 as CSR arrays (ptr (3N + 1,), cols, vals): row 3 n + t is point n's
    limit-surface stencil for S (t = 0), dS/dv (t = 1), dS/dw (t = 2) over the level-0
    control vertices. idx (N, S) level-1 vertices with weights w (N, S), dw (N, S, 2);
    S1 (level-1 x M) the subdivision matrix as CSR arrays. The three rows of a point share
    one column pattern (the level-0 vertices behind the point's level-1 stencil, in order
    of first appearance)."""
    N, S = idx.shape
    where = np.full(M, -1, np.int64)          # slot of vertex m in the current point's row
    cnt = np.zeros(N, np.int64)
    for n in range(N):
        c = 0
        for j in range(S):
            v = idx[n, j]
            for e in range(s_ptr[v], s_ptr[v + 1]):
                m = s_idx[e]
                if where[m] != n:
                    where[m] = n
                    c += 1
        cnt[n] = c
    ptr = np.zeros(3 * N + 1, np.int64)
    for n in range(N):
        for t in range(3):
            ptr[3 * n + t + 1] = ptr[3 * n + t] + cnt[n]
    cols = np.empty(ptr[3 * N], np.int64)
    vals = np.zeros(ptr[3 * N])
    where[:] = -1
    for n in range(N):
        b0, c = ptr[3 * n], 0
        w_ = cnt[n]
        for j in range(S):
            v = idx[n, j]
            a0, a1, a2 = w[n, j], dw[n, j, 0], dw[n, j, 1]
            for e in range(s_ptr[v], s_ptr[v + 1]):
                m = s_idx[e]
                sv = s_val[e]
                k = where[m]
                if k < b0:                    # first time in this point's row
                    k = b0 + c
                    where[m] = k
                    cols[k] = m
                    cols[k + w_] = m
                    cols[k + 2 * w_] = m
                    c += 1
                vals[k] += a0 * sv
                vals[k + w_] += a1 * sv
                vals[k + 2 * w_] += a2 * sv
    return ptr, cols, vals


def _index(a: np.ndarray) -> np.ndarray:
    """A CSR index array as the kernels take it (int32, scipy's own for these sizes: the
    same memory, not a copy)."""
    return np.ascontiguousarray(a, np.int32)


def frame_arrays(fr: dict) -> tuple:
    """The kernel arguments of one linearised frame (engine.learn.trainer.Trainer.linearize's
    frame dict). The CSR index arrays are the matrices' own (int32), not int64 copies:
    those were 0.5 MB a frame, 0.2 GB at the paper's scale."""
    C9, W = fr["C9"], fr["W"]
    M = fr["blend"].shape[0]
    if W is None:
        w_ptr, w_idx, w_val = np.zeros(M + 1, np.int32), np.zeros(0, np.int32), np.zeros(0)
        Rd = np.zeros((0, 3, 3))
    else:
        w_ptr, w_idx, w_val = _index(W.indptr), _index(W.indices), W.data
        Rd = np.ascontiguousarray(fr["Rd"])
    Xw = fr["Xw"] if fr["Xw"] is not None else np.zeros((0, 3))
    return (np.ascontiguousarray(fr["Jx2"]), np.ascontiguousarray(fr["G9"]),
            _index(C9.indptr), _index(C9.indices), C9.data,
            np.ascontiguousarray(fr["blend"]), w_ptr, w_idx, w_val, Rd,
            np.ascontiguousarray(Xw))
