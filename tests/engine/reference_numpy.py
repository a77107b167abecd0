"""Reference implementations the tests (and a benchmark's baseline) compare the engine's
compiled kernels with: plain numpy / Python versions of the same computations, kept
out of the engine because only tests and benchmarks call them.

    forward_numpy(model, theta, Ls)          engine.model.kinematics forward kinematics
                                             (eq. 3-6), level by level
    dP_dtheta_dense(model, pose, V)          dP/dtheta (M, 3, D) as one dense product
    scores_reference(R, t, group, ...)       engine.fit.init_kernels.scores_kernel
    icp_system_reference(X, NX, ...)         engine.fit.init_kernels.icp_system_kernel
    lzf_reference(src, expected)             engine.formats.cloud_kernels.lzf_kernel
    skip_list_element_reference(data, ...)   engine.formats.cloud_kernels.skip_list_element
"""
from __future__ import annotations

import numpy as np

from handstudio.engine.fit.init_kernels import nearest_kernel
from handstudio.engine.formats.cloud_kernels import (
    LZF_BAD_REFERENCE,
    LZF_LITERAL_PAST_END,
    LZF_OK,
    LZF_OUTPUT_OVERFLOW,
    LZF_TRUNCATED,
)
from handstudio.engine.model.hand_model import HandModel
from handstudio.engine.model.kinematics import Pose, _chain, axis_rotation, rodrigues_derivative


def hat(v: np.ndarray) -> np.ndarray:
    """Cross-product matrices [v]x (..., 3, 3) of v (..., 3)."""
    v = np.asarray(v, float)
    out = np.zeros(v.shape[:-1] + (3, 3))
    out[..., 0, 1], out[..., 0, 2], out[..., 1, 2] = -v[..., 2], v[..., 1], -v[..., 0]
    out[..., 1, 0], out[..., 2, 0], out[..., 2, 1] = v[..., 2], -v[..., 1], v[..., 0]
    return out


def rest_from_skeleton(Q: np.ndarray, parents: np.ndarray, Ls: np.ndarray):
    """H_b = [[Q_b, l_b], [0, 1]] (eq. 3) and T_b = H_{pi_b}^{-1} H_b (T_root = H_root),
    (B, 4, 4) each, from the shaped skeleton Ls (B, 3), bone by bone."""
    B = Ls.shape[0]
    H = np.zeros((B, 4, 4))
    H[:, :3, :3], H[:, :3, 3], H[:, 3, 3] = Q, Ls, 1.0
    T = H.copy()
    for b in range(B):
        p = parents[b]
        if p >= 0:
            T[b, :3, :3] = Q[p].T @ Q[b]
            T[b, :3, 3] = Q[p].T @ (Ls[b] - Ls[p])
    return H, T


# ---- forward kinematics and its Jacobian (engine.model.kinematics) ----------------------
def forward_numpy(model: HandModel, theta: np.ndarray, Ls: np.ndarray) -> Pose:
    """Array-code version of kinematics._forward (level by level), the kernel's
    reference."""
    ch = _chain(model)
    B = Ls.shape[0]
    H, T = rest_from_skeleton(model.Q, model.parents, Ls)
    Rg, dRg = rodrigues_derivative(theta[0:3])
    tg = theta[3:6].copy()

    # 1. local joint rotations R~_b, composed in table order (eq. 4); the prefix product
    #    before DOF j gives its axis in the frame of G_{pi_c} T_c: u_j = P_j e_{a_j}.
    Rloc = np.broadcast_to(np.eye(3), (B, 3, 3)).copy()
    u = np.zeros((len(ch.joint_dofs), 3))
    for bones, dofs, axes, pos in ch.slots:
        Rb = Rloc[bones]
        u[pos] = Rb[np.arange(len(bones)), :, axes]
        Rloc[bones] = Rb @ np.array([axis_rotation(int(a), t) for a, t in zip(axes, theta[dofs])])

    # 2. G over the chain, one depth level at a time; index 0 of Gx is R(theta) (eq. 5)
    Gx = np.zeros((B + 1, 4, 4))
    Gx[0, :3, :3] = Rg
    Gx[0, :3, 3] = tg
    Gx[0, 3, 3] = 1.0
    GT = np.zeros((B, 4, 4))        # G_{pi_b} T_b, the joint frame before its own rotation
    for bones, px in ch.levels:
        GT[bones] = Gx[px] @ T[bones]
        Gb = GT[bones].copy()
        Gb[:, :3, :3] = Gb[:, :3, :3] @ Rloc[bones]          # G_b = G_pi T_b R_b, eq. (6)
        Gx[bones + 1] = Gb
    G = Gx[1:]

    # 3. skinning transforms A_b = G_b H_b^{-1}: rotation N_b = Rot(G_b) Q_b^T,
    #    translation g_b - N_b l_b
    N = G[:, :3, :3] @ np.swapaxes(model.Q, 1, 2)
    A = np.empty((B, 3, 4))
    A[:, :, :3] = N
    A[:, :, 3] = G[:, :3, 3] - np.einsum("bij,bj->bi", N, Ls)

    jb = ch.joint_bone
    dof_axes = np.einsum("jik,jk->ji", GT[jb, :3, :3], u)
    dof_origins = G[jb, :3, 3].copy()
    return Pose(G=G, A=A, joints=G[:, :3, 3].copy(), H=H, T=T, R_global=Rg, dR_global=dRg,
                t_global=tg, dof_axes=dof_axes, dof_origins=dof_origins)


def dP_dtheta_dense(model: HandModel, pose: Pose, V: np.ndarray) -> np.ndarray:
    """Array-code reference for dP/dtheta (M, 3, D), used to cross-check the kernel.

    Every column is a world twist S_j = [[w_j]x, -w_j x o_j] (3x4) applied to the
    homogeneous contributions Yh[m, :, b] = alpha_bm [A_b [v_m; 1]; 1] of the bones it
    moves, so dP/dtheta = Yh (M, 4B) @ Kt (4B, 3D), Kt[k, b, i, j] = [j moves b] S_j[i, k].
    """
    ch = _chain(model)
    alpha = model.weights
    M, B = alpha.shape
    D = model.n_dofs
    Ah = np.zeros((B, 4, 4))
    Ah[:, :3] = pose.A
    Ah[:, 3, 3] = 1.0
    Vh = np.concatenate([V, np.ones((M, 1))], axis=1)
    # Yh[m, k, b] = alpha_bm sum_j Ah[b, k, j] Vh[m, j]
    Yh = np.einsum("bkj,mj->mkb", Ah, Vh) * alpha[:, None, :]
    Kt = np.zeros((4, B, 3, D))
    Om = pose.dR_global @ pose.R_global.T
    Kt[:3, :, :, 0:3] = Om.transpose(2, 1, 0)[:, None]
    Kt[3, :, :, 0:3] = -(Om @ pose.t_global).T[None]
    for i in range(3):
        Kt[3, :, i, 3 + i] = 1.0
    jd, jb = ch.joint_dofs, ch.joint_bone
    if len(jd):
        Dsel = ch.desc[jb]
        Kt[:3, :, :, jd] = np.einsum("jb,jik->kbij", Dsel, hat(pose.dof_axes))
        Kt[3][:, :, jd] = -np.einsum("jb,ji->bij", Dsel, np.cross(pose.dof_axes, pose.dof_origins))
    return (Yh.reshape(M, 4 * B) @ Kt.reshape(4 * B, 3 * D)).reshape(M, 3, D)


# ---- the automatic initialisation's kernels (engine.fit.init_kernels) ------------------
def scores_reference(R, t, group, Y, NY, X, NX, rays, sigma, cap, w_normal, camera=None,
                     depth=None, u0=0, v0=0, tol=0.015, w_free=0.0, vis_cloud=False):
    """numpy reference of scores_kernel (the same score, one hypothesis at a time).
    NX None: no normals; depth None: no free-space / occlusion test."""
    out = np.empty(len(R))
    cost = lambda dd: np.log1p(np.minimum(dd, cap) ** 2 / sigma ** 2)  # noqa: E731
    for c in range(len(R)):
        Yw = Y[group[c]] @ R[c].T + t[c]
        Nw = NY[group[c]] @ R[c].T
        d = np.linalg.norm(X[:, None, :] - Yw[None], axis=2)            # (N, S)
        use = np.einsum("si,si->s", Nw, Yw) < 0 if rays else np.ones(len(Yw), bool)
        free = np.zeros(len(Yw), bool)
        if depth is not None:
            seen = np.zeros(len(Yw))
            z = Yw[:, 2]
            ok = z > 1e-3
            zs = np.where(ok, z, 1.0)
            u = np.floor(camera.fx * Yw[:, 0] / zs + camera.cx + 0.5).astype(int) - u0
            v = np.floor(camera.fy * Yw[:, 1] / zs + camera.cy + 0.5).astype(int) - v0
            inside = ok & (u >= 0) & (v >= 0) & (u < depth.shape[1]) & (v < depth.shape[0])
            seen[inside] = depth[v[inside], u[inside]]
            use &= ~((seen > 0) & (z > seen + tol))
            free = (seen == 0) | (z < seen - tol)
        dc = np.where(use[None], d, np.inf) if (vis_cloud and use.any()) else d
        j = np.argmin(dc, axis=1)
        e1 = cost(d[np.arange(len(X)), j])
        if NX is not None:
            e1 = e1 + w_normal * (1.0 - np.einsum("ni,ni->n", NX, Nw[j]))
        if not use.any():
            out[c] = e1.mean() + np.log1p(cap ** 2 / sigma ** 2) + w_free
            continue
        e2 = cost(d[:, use].min(axis=0))
        fs = free[use].mean() if depth is not None else 0.0
        out[c] = e1.mean() + e2.mean() + w_free * fs
    return out


def icp_system_reference(X, NX, use_nx, Y, NY, dY, fi, vis, s2, w_model, vis_cloud=False):
    """numpy reference of init_kernels.icp_system_kernel: (H (Df, Df), g (Df,))."""
    N = len(X)
    j, d2 = np.empty(N, np.int64), np.empty(N)
    if vis_cloud and np.any(vis):
        seen = np.flatnonzero(vis)
        nearest_kernel(X, np.ascontiguousarray(Y[seen]), j, d2)
        j = seen[j]
    else:
        nearest_kernel(X, Y, j, d2)
    w1 = 1.0 / (1.0 + d2 / s2)
    if use_nx:
        w1 = w1 * (np.einsum("ni,ni->n", NX, NY[j]) > -0.2)
    w1 /= max(N, 1)
    vis = np.flatnonzero(vis)
    k, e2 = np.empty(len(vis), np.int64), np.empty(len(vis))
    nearest_kernel(np.ascontiguousarray(Y[vis]), X, k, e2)
    w2 = w_model / (1.0 + e2 / s2) / max(len(vis), 1)
    r1 = np.einsum("ni,ni->n", NY[j], X - Y[j])
    J1 = -np.einsum("ni,nid->nd", NY[j], dY[j][:, :, fi])
    if use_nx:
        r2 = np.einsum("ni,ni->n", NX[k], Y[vis] - X[k])
        J2 = np.einsum("ni,nid->nd", NX[k], dY[vis][:, :, fi])
    else:
        r2 = np.linalg.norm(Y[vis] - X[k], axis=1)
        u = (Y[vis] - X[k]) / np.maximum(r2, 1e-12)[:, None]
        J2 = np.einsum("ni,nid->nd", u, dY[vis][:, :, fi])
    H = J1.T @ (w1[:, None] * J1) + J2.T @ (w2[:, None] * J2)
    g = J1.T @ (w1 * r1) + J2.T @ (w2 * r2)
    return H, g


# ---- the point-cloud readers' kernels (engine.formats.cloud_kernels) -------------------
def lzf_reference(src: bytes, expected: int):
    """Plain-Python LZF decompression (the reference lzf_kernel is tested against):
    (status, bytes) with the same status codes."""
    out = bytearray()
    ip, n = 0, len(src)
    while ip < n:
        ctrl = src[ip]
        ip += 1
        if ctrl < 32:
            length = ctrl + 1
            if ip + length > n:
                return LZF_LITERAL_PAST_END, bytes(out)
            if len(out) + length > expected:
                return LZF_OUTPUT_OVERFLOW, bytes(out)
            out += src[ip:ip + length]
            ip += length
        else:
            length = ctrl >> 5
            if length == 7:
                if ip >= n:
                    return LZF_TRUNCATED, bytes(out)
                length += src[ip]
                ip += 1
            if ip >= n:
                return LZF_TRUNCATED, bytes(out)
            ref = len(out) - ((ctrl & 0x1F) << 8) - 1 - src[ip]
            ip += 1
            length += 2
            if ref < 0:
                return LZF_BAD_REFERENCE, bytes(out)
            if len(out) + length > expected:
                return LZF_OUTPUT_OVERFLOW, bytes(out)
            for _ in range(length):
                out.append(out[ref])
                ref += 1
    return LZF_OK, bytes(out)


def skip_list_element_reference(data: bytes, pos, count, item_sizes, count_sizes,
                                count_signed, big):
    """Plain-Python skip_list_element (the reference it is tested against)."""
    n = len(data)
    order = "big" if big else "little"
    for _ in range(count):
        for size, cs, signed in zip(item_sizes, count_sizes, count_signed):
            if cs == 0:
                pos += size
            else:
                if pos + cs > n:
                    return -1
                k = int.from_bytes(data[pos:pos + cs], order, signed=bool(signed))
                if k < 0:
                    return -2
                pos += cs + k * size
            if pos > n:
                return -1
    return pos
