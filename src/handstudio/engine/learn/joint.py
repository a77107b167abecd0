"""The joint LM's reduced system (docs/method.md 4.2, Algorithm 1's stages with the model free).

Each point's correspondence u is eliminated by its 2x2 Schur complement; what is left is a
system over every frame's pose, every subject's shape and the model (V, L and the log skin
weights while they are free), solved by preconditioned conjugate gradients, matrix-free
(Ceres' ITERATIVE_SCHUR). This module holds its pieces as data: where each unknown sits
(Layout), a linearisation (Linearization), the frames' Schur-reduced sums (FrameSums), the
whole system with its priors (ReducedSystem), and the PCG loop itself (pcg). The per-frame
products and the steps that build these are engine.learn.trainer.Trainer's.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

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
    pieces (frames: dicts in (subject, frame) order, Trainer._linearize_frame), the layout,
    the skin weights (M, B) of the state, the ARAP residuals ra and their constant Jacobian A w.r.t. [V, L] (model free, else
    None), the skin prior's residuals rs (M,) and Jacobian Js (M, n_w) (skin free, else
    None). invs: per frame the damped 2x2 u-block inverses (3, N) of the latest
    Trainer._frame_sums (they depend on the damping)."""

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
    shape prior (17) with weights ls (S K,) and the pose barrier (18), linearised with
    Jacobian diagonal pose_J (nth,), in g and diag. The undamped product is
    Trainer._product; the preconditioner and the damping are built from this."""

    sums: FrameSums
    ls: np.ndarray
    pose_J: np.ndarray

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
