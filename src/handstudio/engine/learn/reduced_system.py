"""The joint LM's reduced system (docs/method.md 4.2, Algorithm 1's stages with the model free).

Each point's correspondence u is eliminated by its 2x2 Schur complement; what is left is a
system over every frame's pose, every subject's shape and the model (V, L and the log skin
weights while they are free), solved by preconditioned conjugate gradients, matrix-free
(Ceres' ITERATIVE_SCHUR): the Jacobian of the data and normal residuals w.r.t. the model is
applied through its structure, never formed (`forward_product`, `adjoint_product`: the
compiled kernels of engine.learn.reduced_kernels over a linearised frame).

This module holds it as data and plain functions:
  Layout          where each unknown sits in the reduced vector
  SkinSupport     the learnable skin weights (their support, start, prior weight)
  Linearization   every frame's linearisation at one state, with the ARAP and skin priors'
  FrameSums       the frames' Schur-reduced gradient, curvature diagonal and blocks
                  (`frame_sums`)
  ReducedSystem   FrameSums plus the priors (`reduced_system`)
and one damped step (`joint_step`): the frames' sums at the damping, the priors, the
damping (`joint_damping`), the PCG solve (`pcg` with `preconditioner` and `product`; the
log-weights' step limited, `damped_step`), the u back-substitution (`u_steps`).

The frame work (sums, products, u steps over every frame) goes through a `work` object with
three methods, frame_sums(lin, mu), frames_product(lin, p) and frames_u_steps(lin, x):
engine.learn.trainer.Trainer does them on its thread pool (`frame_sums`, `frames_product`,
`frames_u_steps` here, over fixed chunks of frames added in chunk order),
engine.learn.distributed.DaskTrainer on the workers holding the frames.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.fit.personalize import damped_inverse
from handstudio.engine.learn.reduced_kernels import frame_adjoint, frame_forward, frame_product
from handstudio.engine.solve.lm import marquardt_damping
from handstudio.engine.solve.priors import DiagonalPrior

# Levenberg floor of the log-weights' damping, in units of their mean curvature (tuned on
# tests/engine/test_train_skin.py's subject: 1 -> 0.18 mm, 30 -> 0.14 mm train RMSE after
# the same 12 LM iterations)
SKIN_FLOOR = 30.0

NONE3 = np.zeros((1, 1, 3))     # placeholders for the kernels' unused arguments
NONE1 = np.zeros(1)


@dataclass(frozen=True)
class Layout:
    """Where each group of unknowns sits in the joint LM's reduced vector (n,) (u eliminated):

        [ theta of every frame | beta of every subject | V (K, M, 3) | L (K, B, 3) | a (n_w,) ]
          0 ..................  nth ................... o_model ..................  o_w ..... n

    theta: the free pose DOFs (Df each), subject by subject, frame by frame (subject s's
    first frame at th_off[s]); beta: K per subject; V, L only while the model is free
    (nV = K M 3, nL = K B 3, else 0); a: the log skin weights on their support only while
    they are free (nw = n_w, else 0)."""

    Df: int
    K: int
    M: int
    B: int
    th_off: tuple
    nth: int
    nb: int
    nV: int
    nL: int
    nw: int

    @property
    def o_model(self) -> int:
        return self.nth + self.nb

    @property
    def o_w(self) -> int:
        return self.o_model + self.nV + self.nL

    @property
    def n(self) -> int:
        return self.o_w + self.nw

    @property
    def model_free(self) -> bool:
        return self.nV > 0

    @property
    def skin_free(self) -> bool:
        return self.nw > 0

    @property
    def thetas(self) -> slice:
        return slice(0, self.nth)

    @property
    def betas(self) -> slice:
        return slice(self.nth, self.o_model)

    @property
    def model(self) -> slice:
        """V and L together (empty while the model is fixed)."""
        return slice(self.o_model, self.o_w)

    @property
    def skin(self) -> slice:
        return slice(self.o_w, self.n)

    def theta(self, s: int, f: int) -> slice:
        """Frame f of subject s's pose DOFs."""
        at = self.th_off[s] + f * self.Df
        return slice(at, at + self.Df)

    def beta(self, s: int) -> slice:
        return slice(self.nth + s * self.K, self.nth + (s + 1) * self.K)

    def split(self, p):
        """p (n,) -> (pV (K, M, 3) | None, pL (K, B, 3) | None, pw (n_w,) | None), views."""
        o = self.o_model
        pV = p[o:o + self.nV].reshape(self.K, self.M, 3) if self.nV else None
        pL = p[o + self.nV:self.o_w].reshape(self.K, self.B, 3) if self.nV else None
        pw = p[self.o_w:self.n] if self.nw else None
        return pV, pL, pw

    def model_views(self, out):
        """split(out) with the kernels' placeholders for the groups that are fixed (the
        compiled adjoint adds into these views in place)."""
        pV, pL, pw = self.split(out)
        return (NONE3 if pV is None else pV, NONE3 if pL is None else pL,
                NONE1 if pw is None else pw)


@dataclass
class Linearization:
    """The joint LM's linearisation at one state: every frame's residuals and Jacobian
    pieces (frames: dicts in (subject, frame) order, engine.learn.trainer.Trainer.linearize),
    the layout,
    the skin weights (M, B) of the state, the ARAP residuals ra and their constant Jacobian A w.r.t. [V, L] (model free, else
    None), the skin prior's residuals rs (M,) and Jacobian Js (M, n_w) (skin free, else
    None). invs: per frame the damped 2x2 u-block inverses (3, N) of the latest
    `frame_sums` (they depend on the damping)."""

    frames: list
    layout: Layout
    weights: np.ndarray
    ra: np.ndarray | None = None
    A: object = None
    rs: np.ndarray | None = None
    Js: object = None
    invs: list | None = None


@dataclass
class FrameSums:
    """The frames' share of the reduced normal equations at one damping (u eliminated by
    each point's 2x2 Schur complement): gradient g (n,), curvature diagonal diag (n,), the
    exact per-frame pose blocks pose (F x (Df, Df), frame order), the per-subject shape
    blocks shape (S, K, K), the per-vertex log-weight blocks skin (M, nb, nb) (skin free,
    else None)."""

    g: np.ndarray
    diag: np.ndarray
    pose: list
    shape: np.ndarray
    skin: np.ndarray | None = None


@dataclass
class ReducedSystem:
    """FrameSums plus the priors: ARAP (12)-(16) and the skin prior in g, diag, skin; the
    shape prior (17) (S K,) and the pose barrier (18) (nth,), linearised (engine.solve.priors
    DiagonalPriors over the reduced vector's beta and theta entries), in g and diag. The
    undamped product is `product`; the preconditioner and the damping are built from
    this."""

    sums: FrameSums
    shape: DiagonalPrior
    pose: DiagonalPrior

    @property
    def g(self) -> np.ndarray:
        return self.sums.g

    @property
    def diag(self) -> np.ndarray:
        return self.sums.diag


def pcg(H, Minv, g, iterations: int, tol: float):
    """Preconditioned conjugate gradients on H x = -g from x = 0: at most `iterations`
    products, stopping once |r| < tol |r_0| or the curvature p^T H p is not positive.
    Returns (x (n,) or None if not finite, products used, final relative residual), or
    None when the starting residual is not finite."""
    x = np.zeros(len(g))
    rvec = -g - H(x)
    zvec = Minv(rvec)
    pvec = zvec.copy()
    rz = rvec @ zvec
    r0 = np.sqrt(rvec @ rvec)
    if not np.isfinite(r0):
        return None
    used = 0
    for _ in range(iterations):
        Ap = H(pvec)
        used += 1
        denom = pvec @ Ap
        if denom <= 0 or not np.isfinite(denom):
            break
        alpha = rz / denom
        x += alpha * pvec
        rvec -= alpha * Ap
        if np.sqrt(rvec @ rvec) < tol * r0:
            break
        zvec = Minv(rvec)
        rz_new = rvec @ zvec
        pvec = zvec + (rz_new / rz) * pvec
        rz = rz_new
    rel = float(np.sqrt(rvec @ rvec) / r0) if r0 > 0 else 0.0
    return (x if np.all(np.isfinite(x)) else None), used, rel


# ---- the learnable skin weights ------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class SkinSupport:
    """The learnable skin weights alpha_bm = exp(a_bm) on a fixed support (engine.learn.
    trainer's module docstring).

    m, b   : (n_w,) vertex and bone of each support entry, sorted by vertex
    slot   : (n_w,) the entry's place within its vertex's row (per-vertex blocks (nb, nb))
    nb     : the most entries any vertex has
    rows   : (M, n_w) CSR, rows[m, i] = 1 where entry i is vertex m's (the row sums)
    w0     : (M, B) the starting weights
    weight : the skin prior's weight w_skin (engine.solve.priors.skin_prior)
    """

    m: np.ndarray
    b: np.ndarray
    slot: np.ndarray
    nb: int
    rows: sp.csr_matrix
    w0: np.ndarray
    weight: float

    @property
    def n(self) -> int:
        return len(self.m)

    def alpha(self, weights: np.ndarray) -> np.ndarray:
        """The support's entries (n_w,) of skin weights (M, B)."""
        return weights[self.m, self.b]


def skin_support(weights: np.ndarray, edges: np.ndarray, dilate: int, init: float,
                 weight: float) -> SkinSupport:
    """The support of the template's skin weights (M, B): their nonzeros, with dilate = 1
    also the bones of every vertex's one-ring neighbours (edges (E, 2)), started at `init`
    and the rows renormalised; `weight` is the skin prior's."""
    w = np.asarray(weights, float)
    M, B = w.shape
    mask = w > 0
    if dilate not in (0, 1):
        raise HandStudioError(f"skin_dilate must be 0 or 1, got {dilate}")
    w0 = w.copy()
    if dilate:
        grown = mask.copy()
        np.logical_or.at(grown, edges[:, 0], mask[edges[:, 1]])
        np.logical_or.at(grown, edges[:, 1], mask[edges[:, 0]])
        w0[grown & ~mask] = init
        w0 /= w0.sum(axis=1, keepdims=True)
        mask = grown
    sup_m, sup_b = np.nonzero(mask)                      # row-major: sorted by vertex
    n_w = len(sup_m)
    rows = sp.csr_matrix((np.ones(n_w), (sup_m, np.arange(n_w))), shape=(M, n_w))
    start = np.searchsorted(sup_m, np.arange(M))
    slot = np.arange(n_w) - start[sup_m]
    nb = int(slot.max()) + 1 if n_w else 0
    return SkinSupport(sup_m, sup_b, slot, nb, rows, w0, float(weight))


# ---- one linearised frame's products -----------------------------------------------------
def frame_px(fr: dict, p: np.ndarray) -> np.ndarray:
    """A frame's pose and shape entries (Df + K,) of a reduced vector p (n,)."""
    return np.concatenate([p[fr["th_slice"]], p[fr["b_slice"]]])


def forward_product(fr: dict, pV, pL, px, pw, skin: SkinSupport) -> np.ndarray:
    """J_x p for one linearised frame's residuals (N, R); pV, pL (K, M/B, 3) or None (model
    fixed), px (Df + K,) pose and shape, pw (n_w,) log skin weights or None (compiled
    kernel, engine.learn.reduced_kernels.frame_forward)."""
    N, R = fr["r"].shape
    y = np.empty((N, R))
    frame_forward(np.ascontiguousarray(px, float), NONE3 if pV is None else pV,
                  NONE3 if pL is None else pL, NONE1 if pw is None else pw, fr["beta"],
                  *fr["k"], skin.m, pV is not None, pw is not None,
                  np.empty((fr["blend"].shape[0], 3)), y)
    return y


def adjoint_into(fr: dict, z, gV, gL, gw, model: bool, skin_free: bool,
                 skin: SkinSupport) -> np.ndarray:
    """Accumulate the model/skin part of J_x^T z (z (N, R)) into gV, gL, gw (arrays,
    written in place; placeholders when not free) and return the pose/shape part (X,)."""
    gx = np.zeros(fr["Jx2"].shape[1])
    frame_adjoint(z, fr["beta"], *fr["k"], skin.m, model, skin_free,
                  np.empty((fr["blend"].shape[0], 3)), gx, gV, gL, gw)
    return gx


def adjoint_product(fr: dict, z, n_bones: int, skin: SkinSupport, model: bool = True,
                    skin_free: bool = False) -> tuple:
    """J_x^T z for one frame -> (gV (K, M, 3) | None, gL (K, B, 3) | None, gx (X,),
    gw (n_w,) | None) (compiled kernel, engine.learn.reduced_kernels.frame_adjoint)."""
    K, M = len(fr["beta"]), fr["blend"].shape[0]
    gV = np.zeros((K, M, 3)) if model else NONE3
    gL = np.zeros((K, n_bones, 3)) if model else NONE3
    gw = np.zeros(skin.n) if skin_free else NONE1
    gx = adjoint_into(fr, np.ascontiguousarray(z, float), gV, gL, gw, model, skin_free, skin)
    return (gV if model else None), (gL if model else None), gx, (gw if skin_free else None)


def project_out_u(fr: dict, y: np.ndarray, inv: np.ndarray) -> np.ndarray:
    """y - J_u (J_u^T J_u + D)^-1 J_u^T y per point (the Schur projection; inv (3, N) the
    damped u-block inverses; engine.learn.reduced_kernels.schur_project does it in place)."""
    Ju = fr["Ju"]
    a = np.einsum("nra,nr->na", Ju, y)
    b = np.stack([inv[0] * a[:, 0] + inv[1] * a[:, 1], inv[1] * a[:, 0] + inv[2] * a[:, 1]], 1)
    return y - np.einsum("nra,na->nr", Ju, b)


# ---- the frames' share (the local frame work, on a thread pool) -------------------------
def frame_sums(lin: Linearization, mu: float, skin: SkinSupport, pool) -> FrameSums:
    """The frames' share of the reduced system at damping mu (see FrameSums), summed over
    fixed chunks of frames on `pool` (engine.learn.executor.ThreadPool; chunk order: a fixed
    rounding per thread count); sets lin.invs, the damped u-block inverses the products
    use."""
    lay, frames = lin.layout, lin.frames
    n, Df, K, M = lay.n, lay.Df, lay.K, lay.M
    nF = len(frames)
    invs = [None] * nF
    pose = [None] * nF
    g, diag = np.zeros(n), np.zeros(n)
    shape = np.zeros((lay.nb // K, K, K))
    skin_blk = np.zeros((M, skin.nb, skin.nb)) if lay.skin_free else None
    if lay.skin_free:
        wts = lin.weights
        alpha_w = skin.alpha(wts)
        rsum = wts.sum(axis=1)

    def chunk(c, lo, hi):
        """Frames lo..hi-1: chunk 0 adds into g, diag, shape, skin, the others into
        their own arrays (summed after)."""
        if c == 0:
            gc, dc, pbc, pwc = g, diag, shape, skin_blk
        else:
            gc, dc, pbc = np.zeros(n), np.zeros(n), np.zeros_like(shape)
            pwc = None if skin_blk is None else np.zeros_like(skin_blk)
        gV, gL, gw = lay.model_views(gc)
        for i in range(lo, hi):
            fr = frames[i]
            # u elimination: damped inverse of the point's 2x2 block, gradient of the
            # projected residuals
            inv, _, _, _ = damped_inverse(fr["blocks"]["Huu"], mu)
            inv = np.ascontiguousarray(inv)
            invs[i] = inv
            z = np.ascontiguousarray(project_out_u(fr, fr["r"], inv))
            gx = adjoint_into(fr, z, gV, gL, gw, lay.model_free, lay.skin_free, skin)
            gc[fr["th_slice"]] += gx[:Df]
            gc[fr["b_slice"]] += gx[Df:]
            # exact per-frame pose/shape Schur blocks for the preconditioner and damping
            blk = fr["blocks"]
            Hux = blk["Hux"]
            t0 = inv[0][:, None] * Hux[:, 0] + inv[1][:, None] * Hux[:, 1]
            t1 = inv[1][:, None] * Hux[:, 0] + inv[2][:, None] * Hux[:, 1]
            S = blk["Hxx"] - Hux[:, 0].T @ t0 - Hux[:, 1].T @ t1
            pose[i] = S[:Df, :Df]
            pbc[fr["s"]] += S[Df:, Df:]
            dc[fr["th_slice"]] += np.diag(S)[:Df]
            dc[fr["b_slice"]] += np.diag(S)[Df:]
            # model diagonal estimate: sum_t sum_n C_t[n, m]^2 |G[n, :, t, :]|^2 / 3 per
            # vertex coordinate, times |dp_m / d(variable)|^2
            N = fr["r"].shape[0]
            gn = (fr["G9"].reshape(N, -1, 3, 3) ** 2).sum(axis=(1, 3)) / 3.0   # (N, 3)
            C9 = fr["C9"]
            dm = sp.csr_matrix((C9.data ** 2, C9.indices, C9.indptr), shape=C9.shape).T @ gn.ravel()
            if lay.model_free:
                beta = fr["beta"]
                dc[lay.o_model:lay.o_model + lay.nV] += np.repeat(
                    ((beta[:, None] ** 2) * dm[None]).ravel(), 3)            # (K, M)
                W = fr["W"]
                dLc = sp.csr_matrix((W.data ** 2, W.indices, W.indptr), shape=W.shape).T @ dm
                dc[lay.o_model + lay.nV:lay.o_w] += np.repeat(
                    ((beta[:, None] ** 2) * dLc[None]).ravel(), 3)
            if lay.skin_free:
                # per-vertex blocks dm_m X_m X_m^T of the log-weights (X_m: the rows of Xw of
                # vertex m): nearly rank one, since every dp_m/da_bm ~ alpha_bm p_m (the row-sum
                # direction moves the vertex along its world position); the damping uses the
                # curvature left after removing that direction (redistribution within the row)
                Xp = np.zeros((M, skin.nb, 3))
                Xp[skin.m, skin.slot] = fr["Xw"]
                pwc += dm[:, None, None] * np.einsum("mid,mjd->mij", Xp, Xp)
                Xc = fr["Xw"] - (alpha_w / rsum[skin.m])[:, None] * Xp.sum(axis=1)[skin.m]
                dc[lay.o_w:] += dm[skin.m] * np.einsum("ij,ij->i", Xc, Xc)
        return gc, dc, pbc, pwc

    for gc, dc, pbc, pwc in pool.map_chunks(chunk, nF)[1:]:
        g += gc
        diag += dc
        shape += pbc
        if skin_blk is not None:
            skin_blk += pwc
    lin.invs = invs
    return FrameSums(g, diag, pose, shape, skin_blk)


def frames_product(lin: Linearization, p: np.ndarray, skin: SkinSupport, pool) -> np.ndarray:
    """sum over frames of J_f^T (I - Schur projection) J_f p (n,): the frames' part of the
    undamped reduced product, on fixed chunks of frames (chunk 0 into `out`, the others
    into their own vectors, added in chunk order)."""
    lay, frames, invs = lin.layout, lin.frames, lin.invs
    out = np.zeros(lay.n)
    p = np.ascontiguousarray(p, float)
    pV, pL, pw = lay.split(p)
    pV, pL, pw = (NONE3 if pV is None else pV), (NONE3 if pL is None else pL), \
        (NONE1 if pw is None else pw)

    def chunk(c, lo, hi):
        o = out if c == 0 else np.zeros(lay.n)
        gV, gL, gw = lay.model_views(o)      # J^T z's model and skin parts, in place
        if lo == hi:
            return o
        M, X = frames[lo]["blend"].shape[0], frames[lo]["Jx2"].shape[1]
        dP, dPa, gx = np.empty((M, 3)), np.empty((M, 3)), np.empty(X)   # scratch
        for i in range(lo, hi):
            # forward, Schur projection and adjoint in one compiled pass (the same numbers
            # as forward_product, schur_project and adjoint_into one after another)
            fr = frames[i]
            frame_product(p, fr["th_slice"].start, fr["b_slice"].start, lay.Df, pV, pL, pw,
                          fr["beta"], *fr["k"], skin.m, lay.model_free, lay.skin_free,
                          fr["Ju"], invs[i], dP, dPa, gx, o, gV, gL, gw)
        return o

    for o in pool.map_chunks(chunk, len(frames))[1:]:
        out += o
    return out


def frames_u_steps(lin: Linearization, x: np.ndarray, skin: SkinSupport, pool) -> tuple:
    """Each frame's u step for the reduced step x (back-substitution through its 2x2
    blocks) -> (du per frame (N, 2), the frames' GN model quadratic sum_f |J_f dx +
    J_u du|^2, their linear term sum_f gu . du), summed in frame order."""
    lay, frames, invs = lin.layout, lin.frames, lin.invs
    pV, pL, pw = lay.split(x)

    def one(i):
        fr, inv = frames[i], invs[i]
        y = forward_product(fr, pV, pL, frame_px(fr, x), pw, skin)
        h = fr["blocks"]["gu"] + np.einsum("nra,nr->na", fr["Ju"], y)
        du = -np.stack([inv[0] * h[:, 0] + inv[1] * h[:, 1],
                        inv[1] * h[:, 0] + inv[2] * h[:, 1]], axis=1)
        return du, float(np.sum((y + np.einsum("nra,na->nr", fr["Ju"], du)) ** 2))

    per = pool.map(one, range(len(frames)))
    dus = [du for du, _ in per]
    quad = 0.0
    for _, q in per:                  # summed in frame order (as the serial loop)
        quad += q
    lin_u = sum(float(np.sum(fr["blocks"]["gu"] * du)) for fr, du in zip(frames, dus))
    return dus, quad, lin_u


# ---- the whole system: priors, damping, product, preconditioner ---------------------------
def reduced_system(lin: Linearization, sums: FrameSums, shape: DiagonalPrior,
                   pose: DiagonalPrior, skin: SkinSupport) -> ReducedSystem:
    """Add the priors to the frames' sums (in place): ARAP (linear in the model given the
    rotations, r = A x - c) and the skin prior to g, diag and the skin blocks, the shape
    prior (17) (S K,) and the pose barrier (18) (nth,), linearised, to g and diag."""
    lay = lin.layout
    g, diag = sums.g, sums.diag
    if lay.model_free:
        g[lay.model] += lin.A.T @ lin.ra
        diag[lay.model] += np.asarray(lin.A.multiply(lin.A).sum(axis=0)).ravel()
    if lay.skin_free:
        alpha_w = skin.alpha(lin.weights)
        g[lay.skin] += lin.Js.T @ lin.rs
        ap = np.zeros((lay.M, skin.nb))
        ap[skin.m, skin.slot] = np.sqrt(skin.weight) * alpha_w
        sums.skin += ap[:, :, None] * ap[:, None, :]                  # the prior's J^T J
    g[lay.betas] += shape.g
    diag[lay.betas] += shape.h
    g[lay.thetas] += pose.g
    diag[lay.thetas] += pose.h
    return ReducedSystem(sums, shape, pose)


def joint_damping(diag: np.ndarray, mu: float, lay: Layout) -> np.ndarray:
    """LM damping (n,): Marquardt's (engine.solve.lm.marquardt_damping) with the floor
    relative to the largest curvature outside the log-weights; theirs is SKIN_FLOOR times
    their mean curvature."""
    damp = marquardt_damping(diag, mu, scale=diag[:lay.o_w].max())
    if lay.skin_free:
        dw = diag[lay.skin]
        damp[lay.skin] = marquardt_damping(dw, mu, scale=dw.mean(), floor=SKIN_FLOOR)
    return damp


def product(lin: Linearization, system: ReducedSystem, p: np.ndarray, work) -> np.ndarray:
    """The undamped reduced product H p (n,): the frames' part (work.frames_product), then
    the priors'."""
    lay = lin.layout
    out = work.frames_product(lin, p)
    if lay.model_free:
        out[lay.model] += lin.A.T @ (lin.A @ p[lay.model])
    if lay.skin_free:
        out[lay.skin] += lin.Js.T @ (lin.Js @ p[lay.skin])
    out[lay.betas] += system.shape.h * p[lay.betas]
    out[lay.thetas] += system.pose.h * p[lay.thetas]
    return out


def preconditioner(lay: Layout, system: ReducedSystem, damp: np.ndarray, skin: SkinSupport):
    """Block Jacobi M^-1 of the damped system, as a function v -> M^-1 v: exact per-frame
    pose blocks, per-subject shape blocks (with the prior), the model's diagonal,
    per-vertex blocks of the log skin weights."""
    sums, Df, K = system.sums, lay.Df, lay.K
    # frame i's pose DOFs are at i Df (frames in (subject, frame) order)
    pose_inv = [np.linalg.inv(v + np.diag(damp[i * Df:(i + 1) * Df]) + 1e-12 * np.eye(Df))
                for i, v in enumerate(sums.pose)]
    ls = system.shape.h
    shape_inv = [np.linalg.inv(sums.shape[s] + np.diag(ls[s * K:(s + 1) * K])
                               + np.diag(damp[lay.beta(s)]))
                 for s in range(len(sums.shape))]
    dmod = sums.diag[lay.model] + damp[lay.model]
    if lay.skin_free:
        dpad = np.ones((lay.M, skin.nb))       # padding slots: identity
        dpad[skin.m, skin.slot] = damp[lay.skin]
        pw_blk = sums.skin.copy()
        pw_blk[:, np.arange(skin.nb), np.arange(skin.nb)] += dpad
        skin_inv = np.linalg.inv(pw_blk)

    def Minv(v):
        out = np.empty_like(v)
        for i, Pi in enumerate(pose_inv):
            out[i * Df:(i + 1) * Df] = Pi @ v[i * Df:(i + 1) * Df]
        for s, Pi in enumerate(shape_inv):
            sl = lay.beta(s)
            out[sl] = Pi @ v[sl]
        out[lay.model] = v[lay.model] / np.maximum(dmod, 1e-30)
        if lay.skin_free:
            vp = np.zeros((lay.M, skin.nb))
            vp[skin.m, skin.slot] = v[lay.skin]
            out[lay.skin] = np.einsum("mij,mj->mi", skin_inv, vp)[skin.m, skin.slot]
        return out

    return Minv


def solve_pcg(lin: Linearization, system: ReducedSystem, damp: np.ndarray, work,
              skin: SkinSupport, iterations: int, tol: float, log=None):
    """The damped reduced system by PCG (block-Jacobi preconditioned): x (n,) or None;
    (products used, final relative residual) go to `log` (a list or deque) when given."""
    Minv = preconditioner(lin.layout, system, damp, skin)
    out = pcg(lambda p: product(lin, system, p, work) + damp * p, Minv, system.g,
              iterations, tol)
    if out is None:
        return None
    x, used, rel = out
    if log is not None:
        log.append((used, rel))
    return x


def damped_step(lin: Linearization, system: ReducedSystem, damp: np.ndarray, work,
                skin: SkinSupport, skin_damp: list, max_step: float, iterations: int,
                tol: float, log=None):
    """The step x (n,) (None: not finite). While the skin weights are free, their damping
    has its own factor skin_damp[0] (a trust region of radius max_step per log-weight;
    adapted here, kept by the caller across iterations): directions the data barely see
    (bones that hardly move relative to each other at a vertex) would take steps the
    linear model of exp() cannot follow. It grows until the step fits and shrinks when the
    step is far inside."""
    lay = lin.layout
    if not lay.skin_free:
        return solve_pcg(lin, system, damp, work, skin, iterations, tol, log)
    base_w = damp[lay.skin].copy()
    for _ in range(4):
        damp[lay.skin] = base_w * skin_damp[0]
        x = solve_pcg(lin, system, damp, work, skin, iterations, tol, log)
        if x is None:
            return None
        big = float(np.abs(x[lay.skin]).max())
        if big <= max_step:
            if big < 0.25 * max_step:
                skin_damp[0] = max(skin_damp[0] / 2.0, 1.0)
            break
        skin_damp[0] *= min((big / max_step) ** 2, 1e3)
    if big > max_step:
        x *= max_step / big          # shortening the whole step lowers the convex model
    return x


def u_steps(lin: Linearization, system: ReducedSystem, x: np.ndarray, work) -> tuple:
    """(u steps per frame (work.frames_u_steps), predicted decrease of the GN model,
    priors included)."""
    lay = lin.layout
    dus, quad, lin_u = work.frames_u_steps(lin, x)
    if lay.model_free:
        quad += float(np.sum((lin.A @ x[lay.model]) ** 2))
    if lay.skin_free:
        quad += float(np.sum((lin.Js @ x[lay.skin]) ** 2))
    quad += float(np.sum(system.shape.h * x[lay.betas] ** 2))
    quad += float(np.sum((system.pose.J * x[lay.thetas]) ** 2))
    return dus, -(2.0 * (system.g @ x + lin_u) + quad)


def joint_step(lin: Linearization, mu: float, shape: DiagonalPrior, pose: DiagonalPrior,
               work, skin: SkinSupport, skin_damp: list, max_step: float, iterations: int,
               tol: float, log=None):
    """One damped Gauss-Newton step of the joint LM -> (x (n,), u steps per frame,
    predicted decrease) or None (no finite step): the frames' Schur-reduced sums at mu
    (work.frame_sums), the priors (shape (S K,), pose (nth,): engine.solve.priors over the
    reduced vector's entries), the damping, the PCG solve (the log-weights' step limited,
    skin_damp a one-element list kept across iterations), the u back-substitution."""
    sums = work.frame_sums(lin, mu)
    system = reduced_system(lin, sums, shape, pose, skin)
    damp = joint_damping(system.diag, mu, lin.layout)
    x = damped_step(lin, system, damp, work, skin, skin_damp, max_step, iterations, tol, log)
    if x is None:
        return None
    dus, pred = u_steps(lin, system, x, work)
    return x, dus, pred
