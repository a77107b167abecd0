"""The closest point of the limit surface to every data point: the data-to-model distance a
fit reports, and the global candidate of the final discrete update (docs/method.md 4.3,
eq. 24, over the whole surface).

For points X (N, 3) and posed control vertices P (M, 3):

1. the level-`level` limit mesh (engine.surface.loop.LoopSurface.limit_mesh_operator: its
   vertices lie exactly on S(.; P)) is searched for every point's closest triangle and the
   point on it (libigl's point_mesh_squared_distance, an AABB tree);
2. that point's barycentrics in its fine triangle give a surface coordinate u (the fine
   triangle's corners' domain coordinates, LoopSurface.fine_corners);
3. u slides to the closest point of the limit surface itself: damped Gauss-Newton steps on
   |x - S(u)|^2 in u, walking across triangle edges (engine.fit.energy.
   refine_correspondences with the plain squared distance and no normal term), each step
   kept only where it brings the point closer.

The fine mesh is a chordal approximation of the surface (sub-millimetre at level 1 on a
hand), so step 1 finds the right stretch of surface (the right finger, the right side) and
step 3 the exact foot point on it.
"""
from __future__ import annotations

import numpy as np

from handstudio.engine.fit.energy import TermWeights, refine_correspondences
from handstudio.engine.surface.loop import LoopSurface

CLOSEST_LEVEL = 1
CLOSEST_STEPS = 6
_L2 = TermWeights(kernel="l2")


def _barycentrics(X, A, B, C):
    """(N, 3) barycentric weights of points X (N, 3) in triangles (A, B, C) (N, 3) each."""
    v0, v1, v2 = B - A, C - A, X - A
    d00 = np.einsum("ni,ni->n", v0, v0)
    d01 = np.einsum("ni,ni->n", v0, v1)
    d11 = np.einsum("ni,ni->n", v1, v1)
    d20 = np.einsum("ni,ni->n", v2, v0)
    d21 = np.einsum("ni,ni->n", v2, v1)
    den = d00 * d11 - d01 * d01
    den = np.where(np.abs(den) > 1e-30, den, 1e-30)
    b = (d11 * d20 - d01 * d21) / den
    c = (d00 * d21 - d01 * d20) / den
    w = np.stack([1.0 - b - c, b, c], axis=1)
    w = np.clip(w, 0.0, 1.0)
    return w / np.maximum(w.sum(1, keepdims=True), 1e-30)


def closest_points(surf: LoopSurface, P: np.ndarray, points: np.ndarray,
                   level: int = CLOSEST_LEVEL, steps: int = CLOSEST_STEPS,
                   P1: np.ndarray | None = None) -> tuple:
    """The closest limit-surface point of every point (module docstring).

    surf: the model's LoopSurface; P (M, 3) posed control vertices; points (N, 3); P1: its
    level-1 control points (surf.refine(P)) if already computed. Returns (face (N,) int64,
    bary (N, 2), dist (N,) |x - S(u)| in metres).
    """
    import igl

    X = np.ascontiguousarray(points, float)
    if len(X) == 0:
        return np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros(0)
    A, F, _, _ = surf.limit_mesh_operator(level)
    Vf = np.ascontiguousarray(A @ P, float)
    F = np.ascontiguousarray(F, np.int64)
    _, tri, C = igl.point_mesh_squared_distance(X, Vf, F)
    w = _barycentrics(C, Vf[F[tri, 0]], Vf[F[tri, 1]], Vf[F[tri, 2]])
    corners = surf.fine_corners(level)[tri]                     # (N, 3, 2)
    bary = np.einsum("nk,nkj->nj", w, corners)
    face = (tri // (4 ** level)).astype(np.int64)
    P1 = surf.refine(P) if P1 is None else P1
    Mn = np.broadcast_to(np.eye(3), (len(X), 3, 3))
    face, bary, e = refine_correspondences(surf, P1, face, bary, X, None, Mn, _L2,
                                           steps=steps, walk=True, use_normals=False,
                                           min_gain=1e-9)
    return face, bary, np.sqrt(np.maximum(e, 0.0))
