"""Compiled per-point kernel of the data and normal terms (eq. 11) with their Jacobians.

One pass per point: limit-surface stencil (engine.surface.limit_kernels._point_weights), the surface
point, its tangents (and their u-derivatives for the normal term), the derivative of the
surface point and tangents w.r.t. the frame's global parameters x from the level-1 control
point derivatives dP1 (M1, 3, X), the ray-weighted residual, the robust IRLS weights, and
the normal residual. See src/handstudio/engine/fit/energy.py for the formulas.
"""
from __future__ import annotations

import numpy as np
from numba import njit

from handstudio.engine.surface.limit_kernels import _point_weights, walk_kernel

KERNEL_ID = {"l2": 0, "cauchy": 1, "gm": 2}


@njit(cache=True, nogil=True, inline="always")
def _rho(s, kid, sig):
    if kid == 0:
        return s, 1.0
    c = sig * sig
    if kid == 1:
        return c * np.log1p(s / c), 1.0 / (1.0 + s / c)
    return c * s / (s + c), c * c / ((s + c) * (s + c))


@njit(cache=True, nogil=True)
def terms_kernel(face, bary, patch_idx, patch_val, patch_rot, C, exps, tabs, tab_off,
                 max_level, P1, dP1, pts, nrm, Mn, kid, sigma, sigma_n, l_normal, use_n,
                 want_jac, energy, dist, r, Ju, Jx, want_g, G):
    """Fill energy (N,), dist (N,), r (N,R), and if want_jac Ju (N,R,2), Jx (N,R,X).

    With want_g also G (N, R, 3, 3): the residuals' derivatives w.r.t. the surface point S,
    its tangent S_v and its tangent S_w (G[n, row, 0|1|2, :]), for Jacobians w.r.t. any
    control-vertex parameters through the stencils (the training's model variables).
    """
    width = patch_idx.shape[1]
    X = dP1.shape[2]
    oi = np.empty(width, np.int64); ow = np.empty(width)
    odw = np.empty((width, 2)); od2 = np.empty((width, 3))
    b = np.empty(12); bs = np.empty(12); bt = np.empty(12)
    bss = np.empty(12); bst = np.empty(12); btt = np.empty(12)
    m = np.empty(15); ms = np.empty(15); mt = np.empty(15)
    mss = np.empty(15); mst = np.empty(15); mtt = np.empty(15)
    S = np.empty(3); Sv = np.empty(3); Sw = np.empty(3)
    Svv = np.empty(3); Svw = np.empty(3); Sww = np.empty(3)
    dS = np.empty((3, X)); dSv = np.empty((3, X)); dSw = np.empty((3, X))
    rd = np.empty(3); g = np.empty(3); c = np.empty(3)
    order = 2 if (use_n and want_jac) else 1
    for q in range(face.shape[0]):
        n = _point_weights(face[q], bary[q, 0], bary[q, 1], patch_idx, patch_val, patch_rot,
                           C, exps, tabs, tab_off, max_level, order, oi, ow, odw, od2,
                           b, bs, bt, bss, bst, btt, m, ms, mt, mss, mst, mtt)
        for k in range(3):
            S[k] = 0.0; Sv[k] = 0.0; Sw[k] = 0.0
            Svv[k] = 0.0; Svw[k] = 0.0; Sww[k] = 0.0
        if want_jac:
            dS[:, :] = 0.0
            if use_n:
                dSv[:, :] = 0.0
                dSw[:, :] = 0.0
        for i in range(n):
            j = oi[i]
            w0, wv, ww = ow[i], odw[i, 0], odw[i, 1]
            for k in range(3):
                p = P1[j, k]
                S[k] += w0 * p
                Sv[k] += wv * p
                Sw[k] += ww * p
                if order == 2:
                    Svv[k] += od2[i, 0] * p
                    Svw[k] += od2[i, 1] * p
                    Sww[k] += od2[i, 2] * p
            if want_jac:
                for k in range(3):
                    for x in range(X):
                        d = dP1[j, k, x]
                        dS[k, x] += w0 * d
                        if use_n:
                            dSv[k, x] += wv * d
                            dSw[k, x] += ww * d
        # data residual r_d = Mn (x - S)
        dx0 = pts[q, 0] - S[0]; dx1 = pts[q, 1] - S[1]; dx2 = pts[q, 2] - S[2]
        dist[q] = (dx0 * dx0 + dx1 * dx1 + dx2 * dx2) ** 0.5
        s = 0.0
        for k in range(3):
            rd[k] = Mn[q, k, 0] * dx0 + Mn[q, k, 1] * dx1 + Mn[q, k, 2] * dx2
            s += rd[k] * rd[k]
        e, wprime = _rho(s, kid, sigma)
        wd = wprime ** 0.5
        for k in range(3):
            r[q, k] = wd * rd[k]
        if want_g:
            for k in range(3):
                for l in range(3):
                    G[q, k, 0, l] = -wd * Mn[q, k, l]
        if want_jac:
            for k in range(3):
                for d in range(2):
                    acc = 0.0
                    for l in range(3):
                        acc += Mn[q, k, l] * (Sv[l] if d == 0 else Sw[l])
                    Ju[q, k, d] = -wd * acc
                for x in range(X):
                    acc = 0.0
                    for l in range(3):
                        acc += Mn[q, k, l] * dS[l, x]
                    Jx[q, k, x] = -wd * acc
        if use_n:
            c[0] = Sv[1] * Sw[2] - Sv[2] * Sw[1]
            c[1] = Sv[2] * Sw[0] - Sv[0] * Sw[2]
            c[2] = Sv[0] * Sw[1] - Sv[1] * Sw[0]
            cn = (c[0] * c[0] + c[1] * c[1] + c[2] * c[2]) ** 0.5
            if cn < 1e-300:
                cn = 1e-300
            nd = 0.0
            for k in range(3):
                c[k] /= cn
                nd += nrm[q, k] * c[k]
            en = 1.0 - nd
            e2, wp2 = _rho(en * en, kid, sigma_n)
            e += l_normal * e2
            wn = (l_normal * wp2) ** 0.5
            r[q, 3] = wn * en
            if want_jac:
                for k in range(3):
                    g[k] = -(nrm[q, k] - nd * c[k]) / cn
                # dc/dv = Svv x Sw + Sv x Svw ; dc/dw = Svw x Sw + Sv x Sww
                for d in range(2):
                    A0 = Svv if d == 0 else Svw
                    A1 = Svw if d == 0 else Sww
                    t0 = (A0[1] * Sw[2] - A0[2] * Sw[1]) + (Sv[1] * A1[2] - Sv[2] * A1[1])
                    t1 = (A0[2] * Sw[0] - A0[0] * Sw[2]) + (Sv[2] * A1[0] - Sv[0] * A1[2])
                    t2 = (A0[0] * Sw[1] - A0[1] * Sw[0]) + (Sv[0] * A1[1] - Sv[1] * A1[0])
                    Ju[q, 3, d] = wn * (g[0] * t0 + g[1] * t1 + g[2] * t2)
                if want_g:  # d r_n = wn [dSv . (Sw x g) + dSw . (g x Sv)]
                    G[q, 3, 1, 0] = wn * (Sw[1] * g[2] - Sw[2] * g[1])
                    G[q, 3, 1, 1] = wn * (Sw[2] * g[0] - Sw[0] * g[2])
                    G[q, 3, 1, 2] = wn * (Sw[0] * g[1] - Sw[1] * g[0])
                    G[q, 3, 2, 0] = wn * (g[1] * Sv[2] - g[2] * Sv[1])
                    G[q, 3, 2, 1] = wn * (g[2] * Sv[0] - g[0] * Sv[2])
                    G[q, 3, 2, 2] = wn * (g[0] * Sv[1] - g[1] * Sv[0])
                for x in range(X):
                    a0, a1, a2 = dSv[0, x], dSv[1, x], dSv[2, x]
                    b0, b1, b2 = dSw[0, x], dSw[1, x], dSw[2, x]
                    t0 = (a1 * Sw[2] - a2 * Sw[1]) + (Sv[1] * b2 - Sv[2] * b1)
                    t1 = (a2 * Sw[0] - a0 * Sw[2]) + (Sv[2] * b0 - Sv[0] * b2)
                    t2 = (a0 * Sw[1] - a1 * Sw[0]) + (Sv[0] * b1 - Sv[1] * b0)
                    Jx[q, 3, x] = wn * (g[0] * t0 + g[1] * t1 + g[2] * t2)
        energy[q] = e


@njit(cache=True, nogil=True)
def _u_terms(f, v, w, patch_idx, patch_val, patch_rot, C, exps, tabs, tab_off, max_level,
             P1, q, pts, nrm, Mn, kid, sigma, sigma_n, l_normal, use_n, want_ju, r, Ju,
             oi, ow, odw, od2, b, bs, bt, bss, bst, btt, m, ms, mt, mss, mst, mtt):
    """Energy of data point q at surface coordinate (f, v, w) (data and normal terms, as
    terms_kernel); with want_ju also the IRLS data residual r (3,) and its u-Jacobian Ju
    (3, 2) (the normal term, ~1 % of a point's energy, is left out of the Gauss-Newton model
    so that first derivatives of the stencil suffice; it still counts in the energy)."""
    n = _point_weights(f, v, w, patch_idx, patch_val, patch_rot, C, exps, tabs, tab_off,
                       max_level, np.int64(1), oi, ow, odw, od2, b, bs, bt, bss, bst, btt,
                       m, ms, mt, mss, mst, mtt)
    S0 = 0.0; S1_ = 0.0; S2 = 0.0
    v0 = 0.0; v1 = 0.0; v2 = 0.0
    w0_ = 0.0; w1 = 0.0; w2 = 0.0
    for i in range(n):
        j = oi[i]
        p0, p1, p2 = P1[j, 0], P1[j, 1], P1[j, 2]
        wi, wv, ww = ow[i], odw[i, 0], odw[i, 1]
        S0 += wi * p0; S1_ += wi * p1; S2 += wi * p2
        v0 += wv * p0; v1 += wv * p1; v2 += wv * p2
        w0_ += ww * p0; w1 += ww * p1; w2 += ww * p2
    dx0 = pts[q, 0] - S0; dx1 = pts[q, 1] - S1_; dx2 = pts[q, 2] - S2
    rd0 = Mn[q, 0, 0] * dx0 + Mn[q, 0, 1] * dx1 + Mn[q, 0, 2] * dx2
    rd1 = Mn[q, 1, 0] * dx0 + Mn[q, 1, 1] * dx1 + Mn[q, 1, 2] * dx2
    rd2 = Mn[q, 2, 0] * dx0 + Mn[q, 2, 1] * dx1 + Mn[q, 2, 2] * dx2
    e, wprime = _rho(rd0 * rd0 + rd1 * rd1 + rd2 * rd2, kid, sigma)
    if want_ju:
        wd = wprime ** 0.5
        r[0] = wd * rd0; r[1] = wd * rd1; r[2] = wd * rd2
        for k in range(3):
            Ju[k, 0] = -wd * (Mn[q, k, 0] * v0 + Mn[q, k, 1] * v1 + Mn[q, k, 2] * v2)
            Ju[k, 1] = -wd * (Mn[q, k, 0] * w0_ + Mn[q, k, 1] * w1 + Mn[q, k, 2] * w2)
    if use_n:
        x0 = v1 * w2 - v2 * w1
        x1 = v2 * w0_ - v0 * w2
        x2 = v0 * w1 - v1 * w0_
        cn = (x0 * x0 + x1 * x1 + x2 * x2) ** 0.5
        if cn < 1e-300:
            cn = 1e-300
        en = 1.0 - (nrm[q, 0] * x0 + nrm[q, 1] * x1 + nrm[q, 2] * x2) / cn
        e2_, _ = _rho(en * en, kid, sigma_n)
        e += l_normal * e2_
    return e


@njit(cache=True, nogil=True)
def refine_u_kernel(faces, face_adj, walk, face, bary, patch_idx, patch_val, patch_rot, C,
                    exps, tabs, tab_off, max_level, P1, pts, nrm, Mn, kid, sigma, sigma_n,
                    l_normal, use_n, n_iter, min_gain, energy):
    """Per-point damped Gauss-Newton on the correspondences u with the pose held fixed.

    For every point q: up to n_iter steps du = -(H + lam diag H)^-1 Ju^T r in u alone
    (H = Ju^T Ju of the data residual), each kept only if the point's energy decreases
    (lam / 10 then, else lam x 10), so no point's energy ever increases. A point whose
    Gauss-Newton model predicts a decrease below min_gain x its energy stops there (no
    second evaluation). The step walks across edges (walk) or is clamped into the face
    (barycentrics clipped to the triangle, as LoopSurface._check_u). face (N,)
    and bary (N, 2) are updated in place; energy (N,) receives every point's final energy.
    """
    width = patch_idx.shape[1]
    R = 3
    oi = np.empty(width, np.int64); ow = np.empty(width)
    odw = np.empty((width, 2)); od2 = np.empty((width, 3))
    b = np.empty(12); bs = np.empty(12); bt = np.empty(12)
    bss = np.empty(12); bst = np.empty(12); btt = np.empty(12)
    m = np.empty(15); ms = np.empty(15); mt = np.empty(15)
    mss = np.empty(15); mst = np.empty(15); mtt = np.empty(15)
    r = np.zeros(3); Ju = np.zeros((3, 2))
    r2 = np.zeros(3); Ju2 = np.zeros((3, 2))
    f1 = np.empty(1, np.int64); lam3 = np.empty((1, 3)); dl3 = np.empty((1, 3))
    for q in range(face.shape[0]):
        f = face[q]
        v = bary[q, 0]
        w = bary[q, 1]
        e = _u_terms(f, v, w, patch_idx, patch_val, patch_rot, C, exps, tabs, tab_off,
                     max_level, P1, q, pts, nrm, Mn, kid, sigma, sigma_n, l_normal, use_n,
                     n_iter > 0, r, Ju, oi, ow, odw, od2, b, bs, bt, bss, bst, btt,
                     m, ms, mt, mss, mst, mtt)
        lam = 1e-3
        for it in range(n_iter):
            h00 = 0.0; h01 = 0.0; h11 = 0.0; g0 = 0.0; g1 = 0.0
            for k in range(R):
                h00 += Ju[k, 0] * Ju[k, 0]
                h01 += Ju[k, 0] * Ju[k, 1]
                h11 += Ju[k, 1] * Ju[k, 1]
                g0 += Ju[k, 0] * r[k]
                g1 += Ju[k, 1] * r[k]
            a = h00 * (1.0 + lam) + 1e-30
            c = h11 * (1.0 + lam) + 1e-30
            det = a * c - h01 * h01
            if not (det > 0.0):
                break
            du0 = -(c * g0 - h01 * g1) / det
            du1 = -(a * g1 - h01 * g0) / det
            if -(du0 * g0 + du1 * g1) <= min_gain * e:
                break
            if walk:
                f1[0] = f
                lam3[0, 0] = 1.0 - v - w; lam3[0, 1] = v; lam3[0, 2] = w
                dl3[0, 0] = -du0 - du1; dl3[0, 1] = du0; dl3[0, 2] = du1
                walk_kernel(faces, face_adj, f1, lam3, dl3, np.int64(16))
                fn = f1[0]; vn = lam3[0, 1]; wn = lam3[0, 2]
            else:
                fn = f
                vn = min(max(v + du0, 0.0), 1.0)
                wn = min(max(w + du1, 0.0), 1.0)
                sv = vn + wn
                if sv > 1.0:
                    vn /= sv
                    wn /= sv
            last = it == n_iter - 1
            en = _u_terms(fn, vn, wn, patch_idx, patch_val, patch_rot, C, exps, tabs,
                          tab_off, max_level, P1, q, pts, nrm, Mn, kid, sigma, sigma_n,
                          l_normal, use_n, not last, r2, Ju2, oi, ow, odw, od2, b, bs, bt,
                          bss, bst, btt, m, ms, mt, mss, mst, mtt)
            if en < e:
                f, v, w, e = fn, vn, wn, en
                for k in range(R):
                    r[k] = r2[k]
                    Ju[k, 0] = Ju2[k, 0]
                    Ju[k, 1] = Ju2[k, 1]
                lam *= 0.1
            else:
                lam *= 10.0
        face[q] = f
        bary[q, 0] = v
        bary[q, 1] = w
        energy[q] = e


@njit(cache=True, nogil=True)
def linearize_kernel(face, bary, patch_idx, patch_val, patch_rot, C, exps, tabs, tab_off,
                     max_level, P1, dP1, pts, nrm, Mn, kid, sigma, sigma_n, l_normal, use_n,
                     energy, dist, r, Ju, Jx, Huu, Hux, gu):
    """terms_kernel with want_jac (the same energy, dist, r, Ju, Jx) fused with the point
    blocks of the normal equations (engine.fit.personalize.point_blocks): Huu (N, 3) =
    (Ju^T Ju)_{00,01,11}, Hux (N, 2, X) = Ju^T Jx, gu (N, 2) = Ju^T r."""
    G = np.zeros((1, 4, 3, 3))
    terms_kernel(face, bary, patch_idx, patch_val, patch_rot, C, exps, tabs, tab_off,
                 max_level, P1, dP1, pts, nrm, Mn, kid, sigma, sigma_n, l_normal, use_n,
                 np.bool_(True), energy, dist, r, Ju, Jx, np.bool_(False), G)
    R = r.shape[1]
    X = Jx.shape[2]
    for q in range(face.shape[0]):
        h00 = 0.0; h01 = 0.0; h11 = 0.0; g0 = 0.0; g1 = 0.0
        for k in range(R):
            a_, b_ = Ju[q, k, 0], Ju[q, k, 1]
            h00 += a_ * a_; h01 += a_ * b_; h11 += b_ * b_
            g0 += a_ * r[q, k]; g1 += b_ * r[q, k]
        Huu[q, 0] = h00; Huu[q, 1] = h01; Huu[q, 2] = h11
        gu[q, 0] = g0; gu[q, 1] = g1
        for x in range(X):
            Hux[q, 0, x] = 0.0
            Hux[q, 1, x] = 0.0
        for k in range(R):
            a_, b_ = Ju[q, k, 0], Ju[q, k, 1]
            for x in range(X):
                j_ = Jx[q, k, x]
                Hux[q, 0, x] += a_ * j_
                Hux[q, 1, x] += b_ * j_


@njit(cache=True, nogil=True)
def schur_point_kernel(Huu, Hux, gu, mu, med_floor, diag_floor, inv, Y, z):
    """The per point part of the u elimination (engine.fit.personalize.damped_inverse and the
    Schur factors) in one pass: each point's Marquardt-damped 2 x 2 block (damping floor
    max(diag_floor max(diag), med_floor)), its inverse inv[:, n] = (00, 01, 11) and, with
    inv = L L^T, the rows Y[2n:2n+2] = L^T Hux[n] (2, X) and z[2n:2n+2] = L^T gu[n], so that
    Hux^T inv Hux = Y^T Y and Hux^T inv gu = Y^T z."""
    N = Huu.shape[0]
    X = Hux.shape[2]
    for n in range(N):
        h0, h1, h2 = Huu[n, 0], Huu[n, 1], Huu[n, 2]
        fl = diag_floor * max(h0, h2)
        if med_floor > fl:
            fl = med_floor
        a = h0 + mu * max(h0, fl) + 1e-12
        c = h2 + mu * max(h2, fl) + 1e-12
        det = a * c - h1 * h1
        i00, i01, i11 = c / det, -h1 / det, a / det
        inv[0, n] = i00
        inv[1, n] = i01
        inv[2, n] = i11
        L00 = i00 ** 0.5
        L10 = i01 / L00
        L11 = max(i11 - L10 * L10, 0.0) ** 0.5
        for x in range(X):
            Y[2 * n, x] = L00 * Hux[n, 0, x] + L10 * Hux[n, 1, x]
            Y[2 * n + 1, x] = L11 * Hux[n, 1, x]
        z[2 * n] = L00 * gu[n, 0] + L10 * gu[n, 1]
        z[2 * n + 1] = L11 * gu[n, 1]


# The warm-up's list (the fit's LM and correspondence kernels): (kernel, the kernels it calls,
# the argument types of every call a fit makes) in the notation of
# engine.fit.kernel_warmup.parse_signature; engine.fit.kernel_warmup compiles them by these types.
WARMUP_KERNELS = (
    (terms_kernel, (_point_weights,), (
        "i8:1C, f8:2C, i8:2C, i8:1C, i8:1C, f8:2F, i8:2C, f8:1C, i8:1C, i8, f8:2C, f8:3C, "
        "ro f8:2C*2, f8:3C, i8, f8*3, b, b, f8:1C*2, f8:2C, f8:3C*2, b, f8:4C",)),
    (_u_terms, (_point_weights,), (
        "i8, f8, f8, i8:2C, i8:1C, i8:1C, f8:2F, i8:2C, f8:1C, i8:1C, i8, f8:2C, i8, "
        "ro f8:2C*2, f8:3C, i8, f8*3, b, b, f8:1C, f8:2C, i8:1C, f8:1C, f8:2C*2, f8:1C*12",)),
    (refine_u_kernel, (_u_terms, walk_kernel), (
        "ro i8:2C, i8:2C, b, i8:1C, f8:2C, i8:2C, i8:1C, i8:1C, f8:2F, i8:2C, f8:1C, i8:1C, "
        "i8, f8:2C, ro f8:2C*2, f8:3C, i8, f8*3, b, i8, f8, f8:1C",)),
    (linearize_kernel, (), (
        "i8:1C, f8:2C, i8:2C, i8:1C, i8:1C, f8:2F, i8:2C, f8:1C, i8:1C, i8, f8:2C, f8:3C, "
        "ro f8:2C*2, f8:3C, i8, f8*3, b, f8:1C*2, f8:2C, f8:3C*2, f8:2C, f8:3C, f8:2C",)),
    (schur_point_kernel, (), (
        "f8:2C, f8:3C, f8:2C, f8*3, f8:2C*2, f8:1C",)),
)
