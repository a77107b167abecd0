"""Exact evaluation machinery for Loop limit-surface patches (docs/method.md eq. (8)).

Two kinds of patch, after one global subdivision has isolated every extraordinary vertex:

* regular triangle (all three corners of valence 6): the limit surface is the quartic box
  spline over the 12 control points of the triangle's one-rings;
* triangle with one extraordinary corner of valence N: Stam (1998). Its N + 6 control
  points are subdivided towards the corner; a parameter point at level n lies in one of
  three regular sub-triangles, whose 12 control points are B_k A^(n-1) times the patch's.

Nothing here is transcribed from tables: the 12 box-spline basis polynomials and the
matrices A and B_k are derived by applying our own Loop subdivision (`engine.surface.topology`)
to small model meshes: a planar regular lattice for the basis, and a regular lattice glued
around a valence-N centre for A and B_k. So the evaluation is consistent with the
subdivision rules by construction, and tests compare it with libigl's refinement.

Canonical control-point orders (both derived from counter-clockwise one-rings):
* regular patch of face (a, b, c), lattice coordinates a = (0,0), b = (1,0), c = (0,1):
      [a, b, c, (-1,1), (-1,0), (0,-1), (1,-1), (2,-1), (2,0), (1,1), (0,2), (-1,2)]
* extraordinary patch of face (e, p, q) with e of valence N, ring(e) = r_0 = p, r_1 = q, ...:
      [e, r_0 .. r_{N-1}, x_1, x_2, x_3, y_1, y_2]
  where ring(p) from q is [q, e, r_{N-1}, x_1, x_2, x_3] and ring(q) from e is
  [e, p, x_3, y_1, y_2, r_2].
Parameters: a point of face (a, b, c) has barycentric (1 - v - w, v, w).
"""
from __future__ import annotations

from functools import lru_cache

import numpy as np

from handstudio.engine.surface.topology import limit_matrix, one_rings, ring_from, subdivide

# monomials v^i w^j, i + j <= 4, in this order
MONO_EXP = np.array([(i, d - i) for d in range(5) for i in range(d, -1, -1)], dtype=np.int64)
MAX_EXP = MONO_EXP  # alias passed to the compiled kernels
MAX_LEVEL = 24  # subdivision levels towards an extraordinary vertex (points are kept >= 2^-20 away)


def regular_patch(rings: list, face) -> np.ndarray:
    """The 12 control points of a regular face (a, b, c), in the canonical order. (12,)"""
    a, b, c = (int(x) for x in face)
    ra, rb, rc = ring_from(rings[a], b), ring_from(rings[b], c), ring_from(rings[c], a)
    return np.array([a, b, c, ra[2], ra[3], ra[4], ra[5], rb[3], rb[4], rb[5], rc[3], rc[4]],
                    dtype=np.int64)


def extraordinary_patch(rings: list, face) -> np.ndarray:
    """The N + 6 control points of face (e, p, q) with e extraordinary. (N + 6,)"""
    e, p, q = (int(x) for x in face)
    re = ring_from(rings[e], p)
    rp = ring_from(rings[p], q)
    rq = ring_from(rings[q], e)
    return np.concatenate([[e], re, rp[3:6], rq[3:5]]).astype(np.int64)


def _lattice_mesh(R: int):
    """Planar regular triangle lattice |i|, |j| <= R: (coords (n, 2), faces, index dict)."""
    idx, coords = {}, []
    for i in range(-R, R + 1):
        for j in range(-R, R + 1):
            idx[(i, j)] = len(coords)
            coords.append((i, j))
    faces = []
    for i in range(-R, R):
        for j in range(-R, R):
            faces.append((idx[(i, j)], idx[(i + 1, j)], idx[(i, j + 1)]))
            faces.append((idx[(i + 1, j)], idx[(i + 1, j + 1)], idx[(i, j + 1)]))
    return np.array(coords, float), np.array(faces, np.int64), idx


def _monomials(v, w, order: int = 0):
    """Monomials v^i w^j (i + j <= 4) and their derivatives.

    order 0: (Q, 15); order 1: adds d/dv, d/dw (Q, 15) each; order 2: adds d2/dv2, d2/dvdw,
    d2/dw2. Returns a tuple of arrays.
    """
    v = np.asarray(v, float)[:, None]
    w = np.asarray(w, float)[:, None]
    i, j = MONO_EXP[:, 0], MONO_EXP[:, 1]

    def pw(x, k):
        k = np.asarray(k)
        return np.where(k >= 0, x ** np.maximum(k, 0), 0.0)

    out = [pw(v, i) * pw(w, j)]
    if order >= 1:
        out += [i * pw(v, i - 1) * pw(w, j), j * pw(v, i) * pw(w, j - 1)]
    if order >= 2:
        out += [i * (i - 1) * pw(v, i - 2) * pw(w, j), i * j * pw(v, i - 1) * pw(w, j - 1),
                j * (j - 1) * pw(v, i) * pw(w, j - 2)]
    return tuple(out)


@lru_cache(maxsize=1)
def box_spline_coefficients() -> np.ndarray:
    """Monomial coefficients of the 12 regular-patch basis functions: C (12, 15).

    b_i(v, w) = sum_m C[i, m] v^a_m w^b_m. Derived from two levels of our Loop subdivision
    on a planar lattice, then the limit mask, sampled at the 15 points (i/4, j/4) of the
    degree-4 principal lattice, which determine a bivariate quartic uniquely.
    """

    coords, faces, idx = _lattice_mesh(6)
    M = len(coords)
    rings = one_rings(faces, M)
    f0 = (idx[(0, 0)], idx[(1, 0)], idx[(0, 1)])
    patch = regular_patch(rings, f0)
    s1 = subdivide(faces, M)
    s2 = subdivide(s1.faces, s1.S.shape[0])
    # lattice coordinates of level-2 vertices by midpoint subdivision (not smoothing)
    mid1 = _midpoint_positions(coords, s1)
    mid2 = _midpoint_positions(mid1, s2)
    op = limit_matrix(s2.faces, s2.S.shape[0]) @ s2.S @ s1.S  # level-0 values -> limits
    pts, rows = [], []
    for i in range(5):
        for j in range(5 - i):
            target = np.array([i / 4.0, j / 4.0])
            k = int(np.argmin(np.abs(mid2 - target).sum(1)))
            assert np.abs(mid2[k] - target).sum() < 1e-12
            rows.append(k)
            pts.append(target)
    pts = np.array(pts)
    values = op[rows][:, patch].toarray()            # (15 points, 12 basis functions)
    (mono,) = _monomials(pts[:, 0], pts[:, 1])        # (15, 15)
    C = np.linalg.solve(mono, values).T               # (12, 15)
    # the true coefficients are multiples of 1/12; snap the round-off away
    snapped = np.round(C * 12.0) / 12.0
    assert np.abs(snapped - C).max() < 1e-9
    C = snapped
    return C


def _midpoint_positions(X, sd):
    """Positions after a 1-to-4 split with plain edge midpoints (for labelling)."""
    e = sd.topology.edges
    return np.vstack([X, 0.5 * (X[e[:, 0]] + X[e[:, 1]])])


def _ev_model_mesh(N: int, R: int = 4):
    """A regular lattice glued around one vertex of valence N, R rings. (faces, M)."""
    key = {(0, 0, 0): 0}

    def vid(s, i, j):
        if i == 0 and j == 0:
            return 0
        if i == 0:  # on the ray shared with the next sector
            s, i, j = (s + 1) % N, j, 0
        k = (s % N, i, j)
        if k not in key:
            key[k] = len(key)
        return key[k]

    faces = []
    for s in range(N):
        for i in range(R):
            for j in range(R - i):
                faces.append((vid(s, i, j), vid(s, i + 1, j), vid(s, i, j + 1)))
                if i + j <= R - 2:
                    faces.append((vid(s, i + 1, j), vid(s, i + 1, j + 1), vid(s, i, j + 1)))
    return np.array(faces, np.int64), len(key), vid


@lru_cache(maxsize=None)
def extraordinary_tables(N: int):
    """Weight tables of an extraordinary patch of valence N.

    Returns W (3, MAX_LEVEL, 12, N + 6): W[k, j] = B_k A^j maps the patch's N + 6 control
    points to the 12 control points of regular sub-triangle k (k = 0: towards p, 1: towards
    q, 2: the middle one) at depth j + 1 below the patch.
    """
    faces, M, vid = _ev_model_mesh(N)
    rings0 = one_rings(faces, M)
    sd = subdivide(faces, M)
    rings1 = one_rings(sd.faces, sd.S.shape[0])
    T = (0, vid(0, 1, 0), vid(0, 0, 1))
    t = int(np.flatnonzero((faces == T).all(1))[0])
    P0 = extraordinary_patch(rings0, T)
    kids = sd.faces[4 * t:4 * t + 4]
    P1 = extraordinary_patch(rings1, kids[0])
    S = sd.S.tocsr()

    def restrict(rows):
        sub = S[rows]
        full = sub.toarray()
        outside = np.delete(full, P0, axis=1)
        assert np.abs(outside).max() == 0.0, "patch stencil leaks outside the patch"
        return full[:, P0]

    A = restrict(P1)                                           # (N+6, N+6)
    Bk = [restrict(regular_patch(rings1, kids[k])) for k in (1, 2, 3)]  # (12, N+6) each
    W = np.empty((3, MAX_LEVEL, 12, N + 6))
    Aj = np.eye(N + 6)
    for j in range(MAX_LEVEL):
        for k in range(3):
            W[k, j] = Bk[k] @ Aj
        Aj = A @ Aj
    return W
