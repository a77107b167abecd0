"""Compiled (numba) per-point kernels of the Loop limit-surface evaluation.

The algorithm is the one `engine.surface.loop` documents (child triangle -> regular box
spline, or rotation + level + sub-triangle of a Stam patch -> B_k A^j); these kernels do it
point by point without temporaries, which is ~10x faster than array code. Two entry points:

* `stencil_kernel`: weights and their u-derivatives over level-1 control points (for
  Jacobians, where V changes every iteration);
* `evaluate_kernel`: points, dS/du and unit normals for given level-1 control points,
  fused, with no stencil written (fast evaluation for a fixed V).
"""
from __future__ import annotations

import numpy as np
from numba import njit

# child-triangle jacobians d(s,t)/d(v,w), rotation jacobians d(x,y)/d(s,t)
_CJ = np.array([[[2.0, 0.0], [0.0, 2.0]], [[2.0, 0.0], [0.0, 2.0]],
                [[2.0, 0.0], [0.0, 2.0]], [[2.0, 2.0], [-2.0, 0.0]]])
_RJ = np.array([[[1.0, 0.0], [0.0, 1.0]], [[0.0, 1.0], [-1.0, -1.0]],
                [[-1.0, -1.0], [1.0, 0.0]]])


@njit(cache=True, nogil=True, inline="always")
def _child(v, w):
    if v >= 0.5:
        return 1, 2 * v - 1, 2 * w
    if w >= 0.5:
        return 2, 2 * v, 2 * w - 1
    if v + w < 0.5:
        return 0, 2 * v, 2 * w
    return 3, 2 * v + 2 * w - 1, 1 - 2 * v


@njit(cache=True, nogil=True, inline="always")
def _mono(s, t, m, ms, mt, mss, mst, mtt, exps, order):
    """Monomials s^i t^j of degree <= 4 and derivatives (into preallocated (15,) arrays)."""
    ps = np.empty(5)
    pt = np.empty(5)
    ps[0] = 1.0
    pt[0] = 1.0
    for k in range(1, 5):
        ps[k] = ps[k - 1] * s
        pt[k] = pt[k - 1] * t
    for q in range(15):
        i = exps[q, 0]
        j = exps[q, 1]
        m[q] = ps[i] * pt[j]
        ms[q] = i * ps[i - 1] * pt[j] if i >= 1 else 0.0
        mt[q] = j * ps[i] * pt[j - 1] if j >= 1 else 0.0
        if order >= 2:
            mss[q] = i * (i - 1) * ps[i - 2] * pt[j] if i >= 2 else 0.0
            mst[q] = i * j * ps[i - 1] * pt[j - 1] if (i >= 1 and j >= 1) else 0.0
            mtt[q] = j * (j - 1) * ps[i] * pt[j - 2] if j >= 2 else 0.0


@njit(cache=True, nogil=True)
def _point_weights(f, v, w, patch_idx, patch_val, patch_rot, C, exps, tabs, tab_off,
                   max_level, order, out_i, out_w, out_dw, out_d2w, b, bs, bt, bss, bst, btt,
                   m, ms, mt, mss, mst, mtt):
    """Weights of one surface coordinate; returns the number of stencil entries written."""
    c, s, t = _child(v, w)
    g = 4 * f + c
    j00, j01, j10, j11 = _CJ[c, 0, 0], _CJ[c, 0, 1], _CJ[c, 1, 0], _CJ[c, 1, 1]
    N = patch_val[g]
    level = 0
    k = 0
    at_vertex = False
    chi = 0.0
    if N != 0:
        r = patch_rot[g]
        l0 = 1.0 - s - t
        if r == 0:
            x, y = s, t
        elif r == 1:
            x, y = t, l0
        else:
            x, y = l0, s
        # J <- RJ[r] @ J
        a00 = _RJ[r, 0, 0] * j00 + _RJ[r, 0, 1] * j10
        a01 = _RJ[r, 0, 0] * j01 + _RJ[r, 0, 1] * j11
        a10 = _RJ[r, 1, 0] * j00 + _RJ[r, 1, 1] * j10
        a11 = _RJ[r, 1, 0] * j01 + _RJ[r, 1, 1] * j11
        j00, j01, j10, j11 = a00, a01, a10, a11
        # Closer than 2^-20 of a patch to the extraordinary vertex, evaluate at that
        # distance (the parameterisation is singular at the vertex itself: dS/du -> 0 or
        # infinity); the vertex itself gets its exact limit position below.
        tiny = 2.0 ** (-20)
        tot = x + y
        at_vertex = tot == 0.0
        if tot < tiny:
            if tot > 0:
                x *= tiny / tot
                y *= tiny / tot
            else:
                x = 0.5 * tiny
                y = 0.5 * tiny
            tot = x + y
        f2 = 1.0
        while tot * f2 < 0.5 and level < max_level - 1:
            f2 *= 2.0
            level += 1
        k, s, t = _child(x * f2, y * f2)
        cj00, cj01, cj10, cj11 = (_CJ[k, 0, 0] * f2, _CJ[k, 0, 1] * f2,
                                  _CJ[k, 1, 0] * f2, _CJ[k, 1, 1] * f2)
        a00 = cj00 * j00 + cj01 * j10
        a01 = cj00 * j01 + cj01 * j11
        a10 = cj10 * j00 + cj11 * j10
        a11 = cj10 * j01 + cj11 * j11
        j00, j01, j10, j11 = a00, a01, a10, a11
    _mono(s, t, m, ms, mt, mss, mst, mtt, exps, order)
    for i in range(12):
        acc = 0.0
        accs = 0.0
        acct = 0.0
        for q in range(15):
            acc += C[i, q] * m[q]
            accs += C[i, q] * ms[q]
            acct += C[i, q] * mt[q]
        b[i] = acc
        bs[i] = accs * j00 + acct * j10
        bt[i] = accs * j01 + acct * j11
        if order >= 2:
            a_ss = 0.0
            a_st = 0.0
            a_tt = 0.0
            for q in range(15):
                a_ss += C[i, q] * mss[q]
                a_st += C[i, q] * mst[q]
                a_tt += C[i, q] * mtt[q]
            bss[i] = a_ss * j00 * j00 + 2 * a_st * j00 * j10 + a_tt * j10 * j10
            bst[i] = a_ss * j00 * j01 + a_st * (j00 * j11 + j10 * j01) + a_tt * j10 * j11
            btt[i] = a_ss * j01 * j01 + 2 * a_st * j01 * j11 + a_tt * j11 * j11
    if N == 0:
        for i in range(12):
            out_i[i] = patch_idx[g, i]
            out_w[i] = b[i]
            out_dw[i, 0] = bs[i]
            out_dw[i, 1] = bt[i]
            if order >= 2:
                out_d2w[i, 0] = bss[i]
                out_d2w[i, 1] = bst[i]
                out_d2w[i, 2] = btt[i]
        return 12
    n6 = N + 6
    base = tab_off[N] + ((k - 1) * max_level + level) * 12 * n6
    if at_vertex:  # exact limit position: Loop's limit mask on the one-ring
        beta = 3.0 / 16.0 if N == 3 else 3.0 / (8.0 * N)
        chi = 1.0 / (N + 3.0 / (8.0 * beta))
    for p in range(n6):
        acc = 0.0
        accs = 0.0
        acct = 0.0
        a_ss = 0.0
        a_st = 0.0
        a_tt = 0.0
        for i in range(12):
            tv = tabs[base + i * n6 + p]
            acc += b[i] * tv
            accs += bs[i] * tv
            acct += bt[i] * tv
            if order >= 2:
                a_ss += bss[i] * tv
                a_st += bst[i] * tv
                a_tt += btt[i] * tv
        out_i[p] = patch_idx[g, p]
        if at_vertex:
            acc = 1.0 - N * chi if p == 0 else (chi if p <= N else 0.0)
        out_w[p] = acc
        out_dw[p, 0] = accs
        out_dw[p, 1] = acct
        if order >= 2:
            out_d2w[p, 0] = a_ss
            out_d2w[p, 1] = a_st
            out_d2w[p, 2] = a_tt
    return n6


@njit(cache=True, nogil=True, inline="always")
def _gather(n, oi, ow, odw, V1):
    """Point and tangents from n stencil entries over control points V1."""
    px = py = pz = 0.0
    ux = uy = uz = 0.0
    vx = vy = vz = 0.0
    for i in range(n):
        j = oi[i]
        x, y, z = V1[j, 0], V1[j, 1], V1[j, 2]
        px += ow[i] * x; py += ow[i] * y; pz += ow[i] * z
        ux += odw[i, 0] * x; uy += odw[i, 0] * y; uz += odw[i, 0] * z
        vx += odw[i, 1] * x; vy += odw[i, 1] * y; vz += odw[i, 1] * z
    return px, py, pz, ux, uy, uz, vx, vy, vz


@njit(cache=True, nogil=True, inline="always")
def _store(q, px, py, pz, ux, uy, uz, vx, vy, vz, P, dS, Nrm):
    """Write point q, its tangents and its unit normal (S_v x S_w normalised)."""
    P[q, 0] = px; P[q, 1] = py; P[q, 2] = pz
    dS[q, 0, 0] = ux; dS[q, 1, 0] = uy; dS[q, 2, 0] = uz
    dS[q, 0, 1] = vx; dS[q, 1, 1] = vy; dS[q, 2, 1] = vz
    nx = uy * vz - uz * vy
    ny = uz * vx - ux * vz
    nz = ux * vy - uy * vx
    ln = (nx * nx + ny * ny + nz * nz) ** 0.5
    if ln > 0:
        nx /= ln; ny /= ln; nz /= ln
    Nrm[q, 0] = nx; Nrm[q, 1] = ny; Nrm[q, 2] = nz


@njit(cache=True, nogil=True)
def stencil_kernel(face, bary, patch_idx, patch_val, patch_rot, C, exps, tabs, tab_off,
                   max_level, order, idx, W, dW, d2W):
    """Fill idx (Q,S), W (Q,S), dW (Q,S,2), d2W (Q,S,3) for Q surface coordinates."""
    b = np.empty(12); bs = np.empty(12); bt = np.empty(12)
    bss = np.empty(12); bst = np.empty(12); btt = np.empty(12)
    m = np.empty(15); ms = np.empty(15); mt = np.empty(15)
    mss = np.empty(15); mst = np.empty(15); mtt = np.empty(15)
    for q in range(face.shape[0]):
        _point_weights(face[q], bary[q, 0], bary[q, 1], patch_idx, patch_val, patch_rot, C,
                       exps, tabs, tab_off, max_level, order, idx[q], W[q], dW[q], d2W[q],
                       b, bs, bt, bss, bst, btt, m, ms, mt, mss, mst, mtt)


@njit(cache=True, nogil=True)
def evaluate_kernel(face, bary, patch_idx, patch_val, patch_rot, C, exps, tabs, tab_off,
                    max_level, V1, P, dS, Nrm):
    """Points P (Q,3), dS/du dS (Q,3,2) and unit normals Nrm (Q,3) for control points V1."""
    width = patch_idx.shape[1]
    oi = np.empty(width, np.int64); ow = np.empty(width)
    odw = np.empty((width, 2)); od2 = np.empty((width, 3))
    b = np.empty(12); bs = np.empty(12); bt = np.empty(12)
    bss = np.empty(12); bst = np.empty(12); btt = np.empty(12)
    m = np.empty(15); ms = np.empty(15); mt = np.empty(15)
    mss = np.empty(15); mst = np.empty(15); mtt = np.empty(15)
    for q in range(face.shape[0]):
        n = _point_weights(face[q], bary[q, 0], bary[q, 1], patch_idx, patch_val, patch_rot,
                           C, exps, tabs, tab_off, max_level, np.int64(1), oi, ow, odw, od2,
                           b, bs, bt, bss, bst, btt, m, ms, mt, mss, mst, mtt)
        px, py, pz, ux, uy, uz, vx, vy, vz = _gather(n, oi, ow, odw, V1)
        _store(q, px, py, pz, ux, uy, uz, vx, vy, vz, P, dS, Nrm)


@njit(cache=True, nogil=True)
def poly_coeffs_kernel(patch_idx, patch_val, C, V1, coef):
    """Monomial coefficients of every regular level-1 patch for fixed control points V1.

    coef (4T, 15, 3): S(s, t) = sum_q coef[g, q] s^i_q t^j_q on regular face g (child-local
    coordinates); rows of extraordinary faces are left untouched.
    """
    for g in range(patch_idx.shape[0]):
        if patch_val[g] != 0:
            continue
        for q in range(15):
            x = y = z = 0.0
            for i in range(12):
                c = C[i, q]
                if c != 0.0:
                    j = patch_idx[g, i]
                    x += c * V1[j, 0]; y += c * V1[j, 1]; z += c * V1[j, 2]
            coef[g, q, 0] = x; coef[g, q, 1] = y; coef[g, q, 2] = z


@njit(cache=True, nogil=True)
def evaluate_poly_kernel(face, bary, coef, exps, patch_idx, patch_val, patch_rot, C, exps2,
                         tabs, tab_off, max_level, V1, P, dS, Nrm):
    """As `evaluate_kernel`, using the per-patch polynomials `coef` on regular patches."""
    width = patch_idx.shape[1]
    oi = np.empty(width, np.int64); ow = np.empty(width)
    odw = np.empty((width, 2)); od2 = np.empty((width, 3))
    b = np.empty(12); bs = np.empty(12); bt = np.empty(12)
    m = np.empty(15); ms = np.empty(15); mt = np.empty(15)
    d = np.empty(15)
    for q in range(face.shape[0]):
        c, s, t = _child(bary[q, 0], bary[q, 1])
        g = 4 * face[q] + c
        if patch_val[g] != 0:
            n = _point_weights(face[q], bary[q, 0], bary[q, 1], patch_idx, patch_val,
                               patch_rot, C, exps2, tabs, tab_off, max_level, np.int64(1), oi, ow, odw,
                               od2, b, bs, bt, b, bs, bt, m, ms, mt, d, d, d)
            px, py, pz, ux, uy, uz, vx, vy, vz = _gather(n, oi, ow, odw, V1)
        else:
            _mono(s, t, m, ms, mt, d, d, d, exps, 1)
            j00, j01, j10, j11 = _CJ[c, 0, 0], _CJ[c, 0, 1], _CJ[c, 1, 0], _CJ[c, 1, 1]
            px = py = pz = 0.0
            sx = sy = sz = 0.0
            tx = ty = tz = 0.0
            for k in range(15):
                a, bb, cc = coef[g, k, 0], coef[g, k, 1], coef[g, k, 2]
                px += m[k] * a; py += m[k] * bb; pz += m[k] * cc
                sx += ms[k] * a; sy += ms[k] * bb; sz += ms[k] * cc
                tx += mt[k] * a; ty += mt[k] * bb; tz += mt[k] * cc
            ux = sx * j00 + tx * j10; uy = sy * j00 + ty * j10; uz = sz * j00 + tz * j10
            vx = sx * j01 + tx * j11; vy = sy * j01 + ty * j11; vz = sz * j01 + tz * j11
        _store(q, px, py, pz, ux, uy, uz, vx, vy, vz, P, dS, Nrm)


@njit(cache=True, nogil=True)
def walk_kernel(faces, face_adj, face, lam, dl, max_crossings):
    """Walk barycentrics lam (Q,3) by dl (Q,3) across edges (in place; see LoopSurface.walk)."""
    for q in range(face.shape[0]):
        f = face[q]
        for _ in range(max_crossings):
            tmin = np.inf
            i = -1
            for k in range(3):
                if dl[q, k] < 0.0:
                    t = -lam[q, k] / dl[q, k]
                    if t < 0.0:
                        t = 0.0
                    if t < tmin:
                        tmin = t
                        i = k
            if tmin >= 1.0 or i < 0:
                for k in range(3):
                    lam[q, k] += dl[q, k]
                break
            for k in range(3):
                lam[q, k] += tmin * dl[q, k]
                dl[q, k] *= 1.0 - tmin
            lam[q, i] = 0.0
            nb = face_adj[f, i]
            if nb < 0:
                break
            lo = lam[q, i]
            do = dl[q, i]
            nl = np.zeros(3)
            nd = np.zeros(3)
            oc = -1
            for c in range(3):
                vnb = faces[nb, c]
                shared = -1
                for k in range(3):
                    if k != i and faces[f, k] == vnb:
                        shared = k
                if shared >= 0:
                    nl[c] = lam[q, shared] + lo
                    nd[c] = dl[q, shared] + do
                else:
                    oc = c
            nl[oc] = -lo
            nd[oc] = -do
            for c in range(3):
                lam[q, c] = nl[c] if nl[c] > 0.0 else 0.0
                dl[q, c] = nd[c]
            f = nb
        face[q] = f
        s = 0.0
        for k in range(3):
            if lam[q, k] < 0.0:
                lam[q, k] = 0.0
            if lam[q, k] > 1.0:
                lam[q, k] = 1.0
            s += lam[q, k]
        for k in range(3):
            lam[q, k] /= s


# The warm-up's list (the limit surface's kernels a fit calls): (kernel, the kernels it calls,
# the argument types of every call a fit makes) in the notation of
# engine.fit.kernel_warmup.parse_signature; engine.fit.kernel_warmup compiles them by these types.
WARMUP_KERNELS = (
    (_point_weights, (), (
        "i8, f8, f8, i8:2C, i8:1C, i8:1C, f8:2F, i8:2C, f8:1C, i8:1C, i8, i8, i8:1C, f8:1C, "
        "f8:2C*2, f8:1C*12",)),
    (walk_kernel, (), (
        "ro i8:2C, i8:2C, i8:1C, f8:2C*2, i8",)),
    (evaluate_kernel, (_point_weights,), (
        "i8:1C, f8:2C, i8:2C, i8:1C, i8:1C, f8:2F, i8:2C, f8:1C, i8:1C, i8, f8:2C*2, f8:3C, "
        "f8:2C",)),
    (stencil_kernel, (_point_weights,), (
        "i8:1C, f8:2C, i8:2C, i8:1C, i8:1C, f8:2F, i8:2C, f8:1C, i8:1C, i8, i8, i8:2C, f8:2C, "
        "f8:3C*2",)),
)
