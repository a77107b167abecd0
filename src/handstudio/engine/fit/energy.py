"""Residual blocks of the fitting energy, docs/method.md section 3, with analytic Jacobians.

Per data point n of a frame (eq. 11), with S = S(u_n; P(theta, Phi(beta))):

    data residual    r_d = M_n (x_n - S)                         (3,)
                     M_n = I + (zeta - 1) d_n d_n^T  is the symmetric square root of
                     (W Q_n)^T (W Q_n): W = diag(1, 1, zeta) along the camera ray d_n,
                     so |r_d| = |W Q_n (x_n - S)| exactly.
    normal residual  r_n = 1 - n_n . S_perp(u_n)                 (1,)

and robust kernels rho (on |r_d|^2) and rho_perp (on r_n^2), see `engine.fit.robust`. The
energy of a point is rho(|r_d|^2) + l_normal rho_perp(r_n^2).

The solver needs the residuals weighted for IRLS, sqrt(rho') r, and their Jacobians with
respect to the point's own u (2 numbers, the face's barycentrics) and to the frame's global
parameters x (any columns: the pose theta, the shape beta, ...), given dP/dx of the posed
control vertices. Everything is vectorised over the points of a frame.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from handstudio.engine.fit.data_term_kernels import (KERNEL_ID, linearize_kernel, refine_u_kernel,
                                                     terms_kernel)
from handstudio.engine.surface.loop import LoopSurface


@dataclass(frozen=True)
class TermWeights:
    """Kernels and weights of the data and normal terms (eq. 11).

    zeta       : weight of the error along the camera ray (W = diag(1, 1, zeta))
    l_normal   : weight of the normal term, in m^2 per unit of (1 - cos)^2
    kernel     : "cauchy" | "gm" | "l2" for the point error
    sigma      : kernel scale for the point error (m)
    sigma_n    : kernel scale for the normal disagreement (1 - cos)
    """

    zeta: float = 1.0
    l_normal: float = 1e-6
    kernel: str = "cauchy"
    sigma: float = 0.005
    sigma_n: float = 0.5


@dataclass(frozen=True, eq=False)
class FrameTerms:
    """Residual blocks of one frame.

    energy  : (N,) robust energy of each point
    dist    : (N,) plain 3D distance |x_n - S| (m), for reports
    r       : (N, R) IRLS-weighted residuals (R = 3, or 4 with normals)
    Ju      : (N, R, 2) their Jacobian w.r.t. u_n
    Jx      : (N, R, X) their Jacobian w.r.t. the frame's global parameters
    G       : (N, R, 3, 3) or None: d r / d(S, S_v, S_w) (with want_local), for Jacobians
              w.r.t. control-vertex parameters through the stencils
    """

    energy: np.ndarray
    dist: np.ndarray
    r: np.ndarray | None = None
    Ju: np.ndarray | None = None
    Jx: np.ndarray | None = None
    G: np.ndarray | None = None

# the kernels' normals when none are used: read-only like the frames' own normals, so that
# every call has the same argument types (one compiled signature; engine.fit.kernel_warmup)
_NO_NORMALS = np.zeros((1, 3))
_NO_NORMALS.setflags(write=False)


def _read_only(a) -> np.ndarray:
    """a as the kernels take a frame's points or normals: float64, C-contiguous and
    read-only (a view, no copy when a already is float64 and contiguous), whoever made the
    frame (a file reader's read-only arrays, the window's writable ones): one compiled
    signature per kernel, the one engine.fit.kernel_warmup compiles."""
    v = np.ascontiguousarray(a, float).view()
    v.setflags(write=False)
    return v


def ray_matrices(points: np.ndarray, has_camera: bool, zeta: float) -> np.ndarray:
    """M_n = I + (zeta - 1) d d^T for rays d from the camera centre (origin). (N, 3, 3)."""
    N = len(points)
    Mn = np.broadcast_to(np.eye(3), (N, 3, 3)).copy()
    if has_camera and zeta != 1.0:
        d = points / np.maximum(np.linalg.norm(points, axis=1, keepdims=True), 1e-12)
        Mn += (zeta - 1.0) * d[:, :, None] * d[:, None, :]
    return Mn


def level1_derivatives(surf: LoopSurface, dP_dx: np.ndarray) -> np.ndarray:
    """dP1/dx = S1 dP/dx for all level-1 control points. (M1, 3, X).

    (Restricting it to the rows the stencils touch was measured slower: CSR row slicing
    costs more than the product it saves.)
    """
    X = dP_dx.shape[2]
    return np.asarray(surf.S1 @ dP_dx.reshape(len(dP_dx), 3 * X)).reshape(-1, 3, X)


def frame_terms(surf: LoopSurface, P: np.ndarray, face: np.ndarray, bary: np.ndarray,
                points: np.ndarray, normals: np.ndarray | None, Mn: np.ndarray,
                tw: TermWeights, dP_dx: np.ndarray | None = None,
                use_normals: bool = True, want_local: bool = False) -> FrameTerms:
    """Energies (and, given dP_dx, IRLS residuals and Jacobians) of one frame's points.

    surf   : the model's LoopSurface;  P (M, 3) posed control vertices
    face (N,), bary (N, 2): correspondences u_n;  points (N, 3);  normals (N, 3) or None
    Mn (N, 3, 3): ray matrices (`ray_matrices`);  dP_dx (M, 3, X): dP/dx, or None for
    energies only.
    """
    with_n = bool(use_normals and normals is not None and tw.l_normal > 0)
    want_jac = dP_dx is not None
    face, bary = surf._check_u(face, bary)
    N = len(face)
    P1 = surf.refine(P)
    if want_jac:
        X = dP_dx.shape[2]
        dP1 = level1_derivatives(surf, dP_dx)
    else:
        X = 0
        dP1 = np.zeros((1, 3, 0))
    R = 4 if with_n else 3
    energy, dist, r = np.empty(N), np.empty(N), np.zeros((N, R))
    Ju = np.zeros((N, R, 2)) if want_jac else np.zeros((1, R, 2))
    Jx = np.zeros((N, R, X)) if want_jac else np.zeros((1, R, 0))
    nrm = _read_only(normals) if with_n else _NO_NORMALS
    want_g = bool(want_local and want_jac)
    G = np.zeros((N, R, 3, 3)) if want_g else np.zeros((1, R, 3, 3))
    terms_kernel(face, bary, *surf._kernel_args(), np.ascontiguousarray(P1),
                 np.ascontiguousarray(dP1), _read_only(points), nrm,
                 np.ascontiguousarray(Mn, float), KERNEL_ID[tw.kernel], float(tw.sigma),
                 float(tw.sigma_n), float(tw.l_normal), with_n, want_jac, energy, dist, r, Ju, Jx,
                 want_g, G)
    if not want_jac:
        return FrameTerms(energy, dist, r)
    return FrameTerms(energy, dist, r, Ju, Jx, G if want_g else None)


def refine_correspondences(surf: LoopSurface, P1: np.ndarray, face: np.ndarray,
                           bary: np.ndarray, points: np.ndarray, normals: np.ndarray | None,
                           Mn: np.ndarray, tw: TermWeights, steps: int = 2,
                           walk: bool = True, use_normals: bool = True,
                           min_gain: float = 0.1):
    """Move every correspondence u_n downhill in its own energy with the pose held fixed.

    P1 (M1, 3): level-1 control points (surf.refine(P)); face (N,), bary (N, 2): the
    current u_n; the other arguments as `frame_terms`. Each point takes up to `steps`
    damped Gauss-Newton steps in its 2 surface coordinates, each kept only if the point's
    energy (eq. 11, robust kernel of tw) decreases; steps walk across triangle edges
    (walk=True) or are clamped into the face; a point whose Gauss-Newton model promises less
    than min_gain x its energy (it sits at its closest point already) is left where it is.
    Returns (face (N,), bary (N, 2), energy (N,)), new arrays; with steps = 0 just the
    energies of the clamped u.
    """
    with_n = bool(use_normals and normals is not None and tw.l_normal > 0)
    face, bary = surf._check_u(face, bary)
    face, bary = face.copy(), bary.copy()
    energy = np.empty(len(face))
    nrm = _read_only(normals) if with_n else _NO_NORMALS
    refine_u_kernel(surf.faces, surf.topology.face_adj, bool(walk), face, bary,
                    *surf._kernel_args(), np.ascontiguousarray(P1, float),
                    _read_only(points), nrm, np.ascontiguousarray(Mn, float),
                    KERNEL_ID[tw.kernel], float(tw.sigma), float(tw.sigma_n),
                    float(tw.l_normal), with_n, int(steps), float(min_gain), energy)
    return face, bary, energy


def frame_blocks(surf: LoopSurface, P: np.ndarray, face: np.ndarray, bary: np.ndarray,
                 points: np.ndarray, normals: np.ndarray | None, Mn: np.ndarray,
                 tw: TermWeights, dP_dx: np.ndarray, use_normals: bool = True):
    """One frame's linearisation straight to its normal-equation blocks.

    The same residuals and Jacobians as `frame_terms(..., dP_dx=dP_dx)` followed by
    engine.fit.personalize.point_blocks, the per point products in the compiled kernel (the
    array code spent more time than the kernel). Returns (energy (N,), blocks) with blocks a dict of
    Huu (N, 3) as (uu00, uu01, uu11), Hux (N, 2, X), gu (N, 2), Hxx (X, X), gx (X,).
    """
    with_n = bool(use_normals and normals is not None and tw.l_normal > 0)
    face, bary = surf._check_u(face, bary)
    N = len(face)
    X = dP_dx.shape[2]
    P1 = np.ascontiguousarray(surf.refine(P))
    dP1 = np.ascontiguousarray(level1_derivatives(surf, dP_dx))
    R = 4 if with_n else 3
    energy, dist, r = np.empty(N), np.empty(N), np.empty((N, R))
    Ju, Jx = np.empty((N, R, 2)), np.empty((N, R, X))  # all written
    Huu, Hux, gu = np.empty((N, 3)), np.empty((N, 2, X)), np.empty((N, 2))
    nrm = _read_only(normals) if with_n else _NO_NORMALS
    linearize_kernel(face, bary, *surf._kernel_args(), P1, dP1,
                     _read_only(points), nrm, np.ascontiguousarray(Mn, float),
                     KERNEL_ID[tw.kernel], float(tw.sigma), float(tw.sigma_n),
                     float(tw.l_normal), with_n, energy, dist, r, Ju, Jx, Huu, Hux, gu)
    Jf = Jx.reshape(-1, X)
    return energy, dict(Huu=Huu, Hux=Hux, gu=gu, Hxx=Jf.T @ Jf, gx=Jf.T @ r.ravel())
