"""Array-code references of the training's compiled per-frame products (tests only): the
kernels of engine.learn.reduced_kernels (via engine.learn.reduced_system.forward_product and
adjoint_product, and the stencil rows of Trainer.linearize) are checked against these."""
import numpy as np
import scipy.sparse as sp


def stencil_matrix_numpy(surf, stc):
    """C9 (3N, M) by scipy.sparse, W1 @ S1 (what engine.learn.reduced_kernels.stencil_rows builds):
    row 3 n + t is point n's stencil for S (t = 0), dS/dv, dS/dw over the level-0 control
    vertices."""
    N, width = stc.idx.shape
    vals = np.stack([stc.w, stc.dw[:, :, 0], stc.dw[:, :, 1]], axis=1)  # (N, 3, S)
    W1 = sp.csr_matrix((vals.ravel(), np.repeat(stc.idx, 3, axis=0).ravel(),
                        np.arange(0, 3 * N * width + 1, width)),
                       shape=(3 * N, surf.S1.shape[0]))
    return (W1 @ surf.S1).tocsr()


def forward_numpy(fr, pV, pL, px, pw, skin):
    """J_x p of one linearised frame (N, R), in array code (forward_product's reference)."""
    N, R = fr["r"].shape
    y = (fr["Jx2"] @ px).reshape(N, R)          # pose and shape: frame_terms' own J_x
    if pV is None and pw is None:
        return y
    dP = np.zeros((fr["blend"].shape[0], 3))
    if pV is not None:
        beta = fr["beta"]
        dV = np.tensordot(beta, pV, axes=1)                       # (M, 3)
        dL = np.tensordot(beta, pL, axes=1)                       # (B, 3)
        dP += np.matmul(fr["blend"], dV[:, :, None])[:, :, 0]
        dP += fr["W"] @ np.matmul(fr["Rd"], dL[:, :, None])[:, :, 0]
    if pw is not None:
        # dP_m += sum_{i: m_i = m} alpha_i A_{b_i} [v_m; 1] pw_i
        dP += skin.rows @ (fr["Xw"] * pw[:, None])
    S9 = (fr["C9"] @ dP).reshape(N, 9, 1)       # [n, 3 t + j]: S, S_v, S_w moved
    return y + np.matmul(fr["G9"], S9)[:, :, 0]


def adjoint_numpy(fr, z, skin, model=True, skin_free=False):
    """J_x^T z of one frame -> (gV | None, gL | None, gx, gw | None), in array code
    (adjoint_product's reference)."""
    N = z.shape[0]
    gx = fr["Jx2"].T @ z.ravel()
    gV = gL = gw = None
    if not (model or skin_free):
        return gV, gL, gx, gw
    S9a = np.matmul(z[:, None, :], fr["G9"])[:, 0, :]           # (N, 9)
    dPa = fr["C9"].T @ S9a.reshape(3 * N, 3)                    # (M, 3)
    if model:
        gVm = np.matmul(dPa[:, None, :], fr["blend"])[:, 0, :]
        gLc = np.matmul((fr["W"].T @ dPa)[:, None, :], fr["Rd"])[:, 0, :]
        beta = fr["beta"]
        gV, gL = beta[:, None, None] * gVm[None], beta[:, None, None] * gLc[None]
    if skin_free:
        gw = np.einsum("ij,ij->i", fr["Xw"], dPa[skin.m])
    return gV, gL, gx, gw
