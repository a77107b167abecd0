"""The Loop subdivision limit surface S(u; V), docs/method.md eq. (8).

A surface coordinate u = (face, bary) names a point of the control mesh's 2D domain:
`face` a control-mesh triangle (a, b, c) and `bary = (v, w)` the barycentric weights of b
and c (a has 1 - v - w). The surface is linear in the control vertices for fixed u:

    S(u; V) = sum_i w_i(u) V1[idx_i(u)],    V1 = S1 @ V  (one Loop subdivision step)

After that one global step every triangle has at most one extraordinary vertex, so each
level-1 triangle is either a regular box-spline patch (12 control points) or a Stam (1998)
patch around one extraordinary vertex (N + 6 control points); see `engine.surface.patches`.
A `Stencil` holds, for Q surface coordinates, the level-1 indices, weights and weight
derivatives in (v, w); surface points, dS/du, normals and the Jacobian dS/dV are gathers
and small products of it for any V.

Quick use:
    surf = surface_for(model)                 # the HandModel's own, built once (its cache)
    sp_ = surf.evaluate(face, bary, V)        # .points (Q,3) .dS_du (Q,3,2) .normals (Q,3)
    verts, tris = surf.limit_mesh(V, level=3) # a dense mesh lying on the limit surface
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.core.memo import Memo
from handstudio.engine.surface.limit_kernels import (evaluate_kernel, evaluate_poly_kernel,
                                               poly_coeffs_kernel, stencil_kernel, walk_kernel)
from handstudio.engine.surface.patches import (MAX_EXP, MAX_LEVEL, box_spline_coefficients,
                                               extraordinary_patch, extraordinary_tables,
                                               regular_patch)
from handstudio.engine.surface.topology import (Subdivision, Topology, build_topology,
                                                limit_matrix, one_rings, subdivide)

__all__ = ["LoopSurface", "Stencil", "SurfacePoints", "surface_for", "limit_matrix"]

@dataclass(frozen=True, eq=False)
class Stencil:
    """Limit-surface weights of Q surface coordinates over level-1 control points.

    idx : (Q, S) int     level-1 control-point indices (padding entries have weight 0)
    w   : (Q, S) float   S(u) = sum_i w[:, i] V1[idx[:, i]]
    dw  : (Q, S, 2)      dw/dv, dw/dw (derivatives of the weights in the face's bary)
    d2w : (Q, S, 3) or None: d2/dv2, d2/dvdw, d2/dw2
    """

    idx: np.ndarray
    w: np.ndarray
    dw: np.ndarray
    d2w: np.ndarray | None = None


@dataclass(frozen=True, eq=False)
class SurfacePoints:
    """points (Q,3), dS_du (Q,3,2) (columns d/dv, d/dw), normals (Q,3) unit, outward."""

    points: np.ndarray
    dS_du: np.ndarray
    normals: np.ndarray


@dataclass(frozen=True, eq=False)
class LoopSurface:
    """Precomputed patch structure of the Loop limit surface of one control-mesh topology."""

    faces: np.ndarray            # (T, 3) level-0 triangles
    n_vertices: int              # M
    topology: Topology           # level-0 edges and adjacency (walking)
    level1: Subdivision          # S1 (M1, M) and the level-1 faces
    patch_idx: np.ndarray        # (4T, S) level-1 control points of each level-1 face
    patch_valence: np.ndarray    # (4T,) 0 for regular faces, else N of the extraordinary corner
    patch_rot: np.ndarray        # (4T,) corner of the extraordinary vertex (0 if regular)
    ev_tables: np.ndarray        # flat B_k A^j tables of every valence present
    ev_offsets: np.ndarray       # (Nmax + 1,) start of valence N's table in ev_tables
    memo: Memo = field(default_factory=Memo, init=False, repr=False, compare=False)
    # (the limit-mesh operators and fine corners of each level, built on first use)

    @staticmethod
    def build(faces, n_vertices: int) -> "LoopSurface":
        faces = np.array(faces, dtype=np.int64, order="C")   # its own, read-only copy
        faces.setflags(write=False)
        topo = build_topology(faces, n_vertices)
        if not topo.closed:
            raise HandStudioError("the Loop limit surface needs a closed control mesh "
                                  "(this one has boundary edges)")
        sd = subdivide(faces, n_vertices, topo)
        M1 = sd.S.shape[0]
        rings = one_rings(sd.faces, M1)
        val = np.array([len(r) for r in rings])
        nmax = int(val.max())
        width = max(12, nmax + 6)
        F1 = sd.faces
        nf = len(F1)
        patch_idx = np.zeros((nf, width), dtype=np.int64)
        patch_val = np.zeros(nf, dtype=np.int64)
        patch_rot = np.zeros(nf, dtype=np.int64)
        irregular = val[F1] != 6
        ring_lists = [r.tolist() for r in rings]
        if np.any(irregular.sum(1) > 1):
            raise HandStudioError("internal: a level-1 face has two extraordinary vertices")
        for g in range(nf):
            f = F1[g]
            if not irregular[g].any():
                patch_idx[g, :12] = regular_patch(ring_lists, f)
            else:
                r = int(np.flatnonzero(irregular[g])[0])
                rf = np.roll(f, -r)
                p = extraordinary_patch(ring_lists, rf)
                patch_idx[g, :len(p)] = p
                patch_val[g] = val[f[r]]
                patch_rot[g] = r
        offsets = np.zeros(nmax + 1, dtype=np.int64)
        chunks, at = [], 0
        for N in range(3, nmax + 1):
            offsets[N] = at
            if N != 6 and np.any(patch_val == N):
                tab = extraordinary_tables(N).ravel()
                chunks.append(tab)
                at += tab.size
        tables = np.concatenate(chunks) if chunks else np.zeros(1)
        return LoopSurface(faces, int(n_vertices), topo, sd, patch_idx, patch_val, patch_rot,
                           tables, offsets)

    def _kernel_args(self):
        return (self.patch_idx, self.patch_valence, self.patch_rot, box_spline_coefficients(),
                MAX_EXP, self.ev_tables, self.ev_offsets, MAX_LEVEL)

    # ---- control points -------------------------------------------------------------
    @property
    def S1(self) -> sp.csr_matrix:
        """(M1, M) the first subdivision step: V1 = S1 @ V."""
        return self.level1.S

    def refine(self, V: np.ndarray) -> np.ndarray:
        """Level-1 control points of V. V (M, 3) or (M, ...) -> (M1, ...)."""
        V = np.asarray(V, float)
        flat = V.reshape(V.shape[0], -1)
        return np.asarray(self.S1 @ flat).reshape((self.S1.shape[0],) + V.shape[1:])

    # ---- stencils ---------------------------------------------------------------------
    def stencils(self, face, bary, order: int = 1) -> Stencil:
        """Weights of S(u) over level-1 control points, with derivatives up to `order` (1|2).

        face (Q,) int, bary (Q, 2) -> Stencil with idx (Q, S), w (Q, S), dw (Q, S, 2),
        d2w (Q, S, 3) if order == 2.
        """
        face, bary = self._check_u(face, bary)
        Q, width = len(face), self.patch_idx.shape[1]
        idx = np.zeros((Q, width), dtype=np.int64)
        W = np.zeros((Q, width))
        dW = np.zeros((Q, width, 2))
        d2W = np.zeros((Q, width, 3))
        stencil_kernel(face, bary, *self._kernel_args(), int(order), idx, W, dW, d2W)
        return Stencil(idx, W, dW, d2W if order >= 2 else None)

    def _check_u(self, face, bary):
        face = np.ascontiguousarray(np.asarray(face, dtype=np.int64).reshape(-1))
        bary = np.ascontiguousarray(np.asarray(bary, dtype=float).reshape(-1, 2))
        if len(face) != len(bary):
            raise HandStudioError(f"{len(face)} faces but {len(bary)} barycentric pairs")
        if len(face) and (face.min() < 0 or face.max() >= len(self.faces)):
            raise HandStudioError("surface coordinate names a face that does not exist")
        if not np.all(np.isfinite(bary)):
            raise HandStudioError("surface coordinate has NaN or infinite barycentrics")
        bary = np.clip(bary, 0.0, 1.0)
        over = bary.sum(1) > 1.0
        if over.any():
            bary[over] /= bary[over].sum(1, keepdims=True)
        return face, bary

    def stencil_matrix(self, st: Stencil, which: str = "w", column: int = 0) -> sp.csr_matrix:
        """A stencil as a sparse (Q, M) matrix over the level-0 control vertices: dS/dV.

        which = "w" for S itself, "dw" for dS/du[column] (column 0: v, 1: w).
        """
        vals = st.w if which == "w" else st.dw[:, :, column]
        Q, width = vals.shape
        rows = np.repeat(np.arange(Q), width)
        W1 = sp.csr_matrix((vals.ravel(), (rows, st.idx.ravel())), shape=(Q, self.S1.shape[0]))
        return (W1 @ self.S1).tocsr()

    # ---- evaluation -------------------------------------------------------------------
    @staticmethod
    def apply(st: Stencil, V1: np.ndarray) -> SurfacePoints:
        """Surface points, dS/du and unit normals of a stencil for level-1 points V1 (M1, 3)."""
        G = V1[st.idx]                                        # (Q, S, 3)
        pts = np.einsum("qs,qsk->qk", st.w, G)
        dS = np.einsum("qsd,qsk->qkd", st.dw, G)              # (Q, 3, 2)
        nrm = np.cross(dS[:, :, 0], dS[:, :, 1])
        nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-300)
        return SurfacePoints(pts, dS, nrm)

    def evaluate(self, face, bary, V: np.ndarray) -> SurfacePoints:
        """S(u; V), dS/du and unit normals at Q surface coordinates, eq. (8)."""
        return self.evaluate_refined(face, bary, self.refine(V))

    def evaluate_refined(self, face, bary, V1: np.ndarray) -> SurfacePoints:
        """As `evaluate`, for level-1 control points V1 = refine(V) computed once."""
        face, bary = self._check_u(face, bary)
        Q = len(face)
        P, dS, N = np.empty((Q, 3)), np.empty((Q, 3, 2)), np.empty((Q, 3))
        evaluate_kernel(face, bary, *self._kernel_args(),
                        np.ascontiguousarray(V1, dtype=float), P, dS, N)
        return SurfacePoints(P, dS, N)

    def fixed_evaluator(self, V: np.ndarray) -> "FixedSurface":
        """A fast evaluator for one fixed V: regular patches converted to polynomial form."""
        V1 = np.ascontiguousarray(self.refine(V), dtype=float)
        coef = np.zeros((len(self.patch_idx), 15, 3))
        poly_coeffs_kernel(self.patch_idx, self.patch_valence, box_spline_coefficients(), V1, coef)
        return FixedSurface(self, V1, coef)

    # ---- dense meshes on the limit surface --------------------------------------------
    def limit_mesh_operator(self, level: int = 3):
        """(A (N, M) sparse, faces (F, 3), face0 (N,), bary0 (N, 2)).

        The control mesh subdivided `level` times (1-to-4 splits), with every vertex placed
        exactly on the limit surface: verts = A @ V. face0/bary0 are each vertex's surface
        coordinate. Faces are ordered hierarchically: fine face f lies in face f // 4**level.
        Built once per level (this surface's memo).
        """
        return self.memo.get(("limit_mesh_operator", int(level)),
                             lambda: self._build_limit_mesh_operator(int(level)))

    def _build_limit_mesh_operator(self, level: int):
        F, slot = self.limit_mesh_faces(level)
        f0, b0 = self.slot_coordinates(slot, level)
        st = self.stencils(f0, b0, order=1)
        A = self.stencil_matrix(st)
        return A, F, f0, b0

    def limit_mesh_faces(self, level: int, dtype=np.int64):
        """(faces (F, 3) `dtype`, slot (N,) int64) of the control mesh subdivided `level`
        times, without the subdivision matrices (engine.surface.topology.subdivide's 1-to-4
        split and vertex numbering: old vertices first, then one per edge in the order of
        its sorted (min, max) vertex pair).

        slot[v] = 3 f + c is the lowest (fine face, corner) slot where vertex v appears;
        slot_coordinates turns it into v's surface coordinate. It is carried from level to
        level: children of face t are 4t..4t+3 with the corners of subdivide's split, so an
        old vertex at corner k of t first appears at slot 12 t + 4 k, and the vertex on the
        edge opposite corner i of t (t the lowest face of that edge) at 12 t + (5, 2, 1)[i].
        """
        F, mid, slot = self.limit_mesh_parts(level, dtype)
        return (F.astype(dtype, copy=False) if mid is None else split_faces(F, mid)), slot

    def limit_mesh_size(self, level: int) -> tuple:
        """(vertices, faces) of the mesh limit_mesh_faces(level) makes, from the control
        mesh's counts alone (each split adds one vertex per edge; E' = 2 E + 3 T)."""
        N, E, T = self.n_vertices, len(self.topology.edges), len(self.faces)
        for _ in range(level):
            N, E, T = N + E, 2 * E + 3 * T, 4 * T
        return N, T

    def limit_mesh_parts(self, level: int, dtype=np.int64):
        """(coarse (T', 3), mid (T', 3) or None, slot (N,) int64): limit_mesh_faces without
        its last 1-to-4 split, whose faces are split_faces(coarse, mid) (level 0: the
        control faces and None). Lets a caller use the slots before it holds the faces."""
        if level < 0 or level > 6:
            raise HandStudioError(f"limit mesh level must be in 0..6, got {level}")
        F, M = self.faces, self.n_vertices
        flat = F.ravel()
        slot = np.full(M, -1, dtype=np.int64)
        order = np.arange(len(flat) - 1, -1, -1)
        slot[flat[order]] = order                 # later writes win: the lowest slot
        mid = None
        for _ in range(level):
            if mid is not None:
                F = split_faces(F, mid)
            mid, first = _edge_vertices(F, M, dtype)
            t, i = np.divmod(first, 3)
            slot = np.concatenate([12 * (slot // 3) + 4 * (slot % 3),
                                   12 * t + np.array([5, 2, 1])[i]])
            M += len(first)
            del t, i, first
        return F, mid, slot

    # the corners of child k of a triangle in its barycentrics, doubled (integers):
    # children (p0, m01, m20), (m01, p1, m12), (m20, m12, p2), (m01, m12, m20) as subdivide
    # (engine.files.bake_kernels._slot_uv does the same per vertex, compiled)
    CHILD_CORNERS2 = np.array([[[2, 0, 0], [1, 1, 0], [1, 0, 1]],
                               [[1, 1, 0], [0, 2, 0], [0, 1, 1]],
                               [[1, 0, 1], [0, 1, 1], [0, 0, 2]],
                               [[1, 1, 0], [0, 1, 1], [1, 0, 1]]], dtype=np.int64)

    @classmethod
    def slot_coordinates(cls, slot, level: int):
        """Surface coordinates (face0 (n,), bary0 (n, 2)) of limit-mesh vertices from their
        slots (limit_mesh_faces): corner c of fine face f lies in control face
        f // 4**level at fine_corners(level)[f, c] (the same dyadic numbers, exactly)."""
        slot = np.asarray(slot, dtype=np.int64)
        f, c = np.divmod(slot, 3)
        lam = np.zeros((len(slot), 3), dtype=np.int64)
        lam[np.arange(len(slot)), c] = 1
        C2 = cls.CHILD_CORNERS2
        for l in range(level):                   # finest split first, up to the control face
            k = (f >> (2 * l)) & 3
            lam = (lam[:, 0, None] * C2[k, 0] + lam[:, 1, None] * C2[k, 1]
                   + lam[:, 2, None] * C2[k, 2])
        bary = lam[:, 1:] / float(2 ** level)
        return f >> (2 * level), bary

    def limit_mesh(self, V: np.ndarray, level: int = 3):
        """Vertices on the limit surface and faces of the `level`-times subdivided mesh."""
        A, F, _, _ = self.limit_mesh_operator(level)
        return np.asarray(A @ np.asarray(V, float)), F

    # ---- walking over the surface -----------------------------------------------------
    def walk(self, face, bary, dbary, max_crossings: int = 16):
        """Move surface coordinates by a step in the face's barycentric coordinates.

        face (Q,), bary (Q, 2), dbary (Q, 2). A step that leaves the triangle continues into
        the neighbour across the edge it crosses, the two triangles unfolded as a planar pair
        (the shared edge keeps its coordinates; the opposite corners swap sign), as Taylor et
        al. 2014 walk correspondences. Returns (face (Q,), bary (Q, 2)).
        """
        face = np.array(face, dtype=np.int64).reshape(-1)
        bary = np.asarray(bary, float).reshape(-1, 2)
        d = np.asarray(dbary, float).reshape(-1, 2)
        lam = np.ascontiguousarray(np.stack([1.0 - bary[:, 0] - bary[:, 1], bary[:, 0], bary[:, 1]], 1))
        dl = np.ascontiguousarray(np.stack([-d[:, 0] - d[:, 1], d[:, 0], d[:, 1]], 1))
        walk_kernel(self.faces, self.topology.face_adj, face, lam, dl, int(max_crossings))
        return face, lam[:, 1:].copy()

    # ---- sampling ---------------------------------------------------------------------
    def sample(self, V: np.ndarray, n: int, rng=None, level: int = 3):
        """n surface coordinates distributed uniformly by area on the limit surface of V.

        Proposals are drawn from the level-`level` limit mesh (area-weighted triangles,
        uniform barycentrics) and accepted by the ratio of the exact area element |S_v x S_w|
        to the proposal's, so the result is exactly area-uniform. -> (face (n,), bary (n, 2))
        """
        rng = np.random.default_rng(rng)
        A, F, _, _ = self.limit_mesh_operator(level)
        X = np.asarray(A @ np.asarray(V, float))
        tri_area = 0.5 * np.linalg.norm(np.cross(X[F[:, 1]] - X[F[:, 0]], X[F[:, 2]] - X[F[:, 0]]), axis=1)
        p = tri_area / tri_area.sum()
        nsub = len(F) // len(self.faces)
        dom_area = 0.5 / nsub          # every fine triangle covers 1/nsub of its face's domain
        prop_density = tri_area / dom_area   # proposal's area element per unit domain area
        corners = self.fine_corners(level)
        out_f, out_b = [], []
        have = 0
        while have < n:
            m = int(1.3 * (n - have)) + 16
            fi = rng.choice(len(F), size=m, p=p)
            r1, r2 = rng.random(m), rng.random(m)
            flip = r1 + r2 > 1
            r1[flip], r2[flip] = 1 - r1[flip], 1 - r2[flip]
            c = corners[fi]
            b = c[:, 0] + r1[:, None] * (c[:, 1] - c[:, 0]) + r2[:, None] * (c[:, 2] - c[:, 0])
            f0 = fi // nsub
            ev = self.evaluate(f0, b, V)
            true_density = np.linalg.norm(np.cross(ev.dS_du[:, :, 0], ev.dS_du[:, :, 1]), axis=1)
            ratio = true_density / np.maximum(prop_density[fi], 1e-300)
            accept = rng.random(m) * 1.25 < ratio
            out_f.append(f0[accept]); out_b.append(b[accept])
            have += int(accept.sum())
        return np.concatenate(out_f)[:n], np.concatenate(out_b)[:n]

    def fine_corners(self, level: int) -> np.ndarray:
        """Domain barycentrics (F_level, 3, 2) of the corners of the level-`level` faces
        (limit_mesh's faces): fine face f lies in control face f // 4**level, and its corner
        c has the surface coordinate u = (f // 4**level, fine_corners(level)[f, c]).
        Built once per level (this surface's memo)."""
        return self.memo.get(("fine_corners", int(level)),
                             lambda: self._build_fine_corners(int(level)))

    def _build_fine_corners(self, level: int) -> np.ndarray:
        T = len(self.faces)
        corners = np.zeros((T, 3, 2))
        corners[:, 1] = (1.0, 0.0)
        corners[:, 2] = (0.0, 1.0)
        for _ in range(level):
            p0, p1, p2 = corners[:, 0], corners[:, 1], corners[:, 2]
            m01, m12, m20 = 0.5 * (p0 + p1), 0.5 * (p1 + p2), 0.5 * (p2 + p0)
            corners = np.stack([np.stack([p0, m01, m20], 1), np.stack([m01, p1, m12], 1),
                                np.stack([m20, m12, p2], 1), np.stack([m01, m12, m20], 1)],
                               1).reshape(-1, 3, 2)
        return corners


@dataclass(frozen=True, eq=False)
class FixedSurface:
    """The limit surface of one fixed V, ready for fast repeated evaluation.

    Regular patches hold their quartic in monomial form (coef (4T, 15, 3)), so a point with
    its derivatives costs ~100 multiply-adds; extraordinary patches use the Stam tables.
    """

    surface: LoopSurface
    V1: np.ndarray
    coef: np.ndarray

    def __call__(self, face, bary) -> SurfacePoints:
        face, bary = self.surface._check_u(face, bary)
        Q = len(face)
        P, dS, N = np.empty((Q, 3)), np.empty((Q, 3, 2)), np.empty((Q, 3))
        evaluate_poly_kernel(face, bary, self.coef, MAX_EXP, *self.surface._kernel_args()[:4],
                             MAX_EXP, *self.surface._kernel_args()[5:], self.V1, P, dS, N)
        return SurfacePoints(P, dS, N)


def _edge_vertices(F, M: int, dtype):
    """(mid (T, 3) `dtype`, first (E,) int64) for faces F (T, 3) over M vertices: mid[t, i]
    = M + the index of the edge opposite corner i (edges numbered by sorted (min, max)
    vertex pair, as engine.surface.topology.build_topology numbers them), first[e] = the
    lowest half-edge slot 3 t + i of edge e. (np.unique's ranks, with fewer temporaries.)"""
    T = len(F)
    key = np.minimum(F[:, [1, 2, 0]], F[:, [2, 0, 1]]).astype(np.int64).ravel()
    key *= M
    key += np.maximum(F[:, [1, 2, 0]], F[:, [2, 0, 1]]).ravel()
    order = np.argsort(key, kind="stable")
    sk = key[order]
    del key
    new = np.empty(len(sk), bool)
    new[0] = True
    np.not_equal(sk[1:], sk[:-1], out=new[1:])
    del sk
    first = order[new]
    rank = np.cumsum(new, dtype=np.int64)
    rank += M - 1
    mid = np.empty(3 * T, dtype=dtype)
    mid[order] = rank
    return mid.reshape(T, 3), first


def split_faces(F, mid) -> np.ndarray:
    """The 1-to-4 split of faces F (T, 3) with edge vertices mid (T, 3) (mid[t, i] on the
    edge opposite corner i): children of face t = (a, b, c) are rows 4t .. 4t+3, (a, m_ab,
    m_ca), (m_ab, b, m_bc), (m_ca, m_bc, c), (m_ab, m_bc, m_ca), in mid's dtype."""
    T = len(F)
    out = np.empty((T, 4, 3), dtype=mid.dtype)
    a, b, c = F[:, 0], F[:, 1], F[:, 2]
    m_bc, m_ca, m_ab = mid[:, 0], mid[:, 1], mid[:, 2]
    out[:, 0, 0], out[:, 0, 1], out[:, 0, 2] = a, m_ab, m_ca
    out[:, 1, 0], out[:, 1, 1], out[:, 1, 2] = m_ab, b, m_bc
    out[:, 2, 0], out[:, 2, 1], out[:, 2, 2] = m_ca, m_bc, c
    out[:, 3, 0], out[:, 3, 1], out[:, 3, 2] = m_ab, m_bc, m_ca
    return out.reshape(-1, 3)


def vertex_normals(X: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Unit area-weighted vertex normals (V, 3) of a triangle mesh X (V, 3), F (T, 3) (the
    sum of the adjacent faces' cross products, normalised); a vertex whose faces are all
    degenerate gets 0.

    numpy, not libigl's per_vertex_normals: called from worker threads (training, the
    evaluation's Dask threads), libigl's internal thread pool was seen to hang."""
    X = np.asarray(X, float)
    F = np.asarray(F)
    fn = np.cross(X[F[:, 1]] - X[F[:, 0]], X[F[:, 2]] - X[F[:, 0]])
    idx = F.ravel()
    N = np.stack([np.bincount(idx, np.repeat(fn[:, c], 3), minlength=len(X))
                  for c in range(3)], axis=1)
    n = np.linalg.norm(N, axis=1, keepdims=True)
    return np.divide(N, n, out=np.zeros_like(N), where=n > 0)


def surface_for(model, n_vertices: int | None = None) -> LoopSurface:
    """The LoopSurface of a HandModel's control mesh, the model's own: built on first use
    and kept in its topology cache (engine.model.hand_model.ModelCache; so copies made by
    with_basis share it). Thread-safe: threads asking at once for one not built yet wait
    for one build (engine.core.memo.Memo).

    surface_for(faces (T, 3), n_vertices) builds a new one for a bare mesh each time
    (LoopSurface.build): keep it rather than ask again."""
    if n_vertices is not None:
        return LoopSurface.build(faces=model, n_vertices=int(n_vertices))
    return model.cache.topology.get(
        "loop_surface", lambda: LoopSurface.build(model.faces, model.n_vertices))
