"""Triangle-mesh topology for Loop subdivision: edges, ordered one-rings, face adjacency,
the Loop subdivision matrix and the Loop limit-position mask.

All functions take `faces : (T, 3) int` (counter-clockwise seen from outside) and the
number of vertices M. Closed 2-manifolds are the main case; meshes with a boundary are
accepted (their boundary rows use the usual boundary rules) because the local model meshes
used to derive the extraordinary-patch matrices have a rim far from where they are used.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from handstudio.engine.core.errors import HandStudioError


def loop_beta(n) -> np.ndarray:
    """Vertex weight of the Loop vertex rule (1 - n beta) v + beta sum(neighbours).

    Warren's choice beta_n = 3 / (8 n) for n > 3 and 3/16 for n = 3, the one libigl's
    `loop` uses, so our limit surface is the limit of igl.loop_matrix refinement. (Loop's
    original 1987 weight (5/8 - (3/8 + cos(2 pi / n) / 4)^2) / n differs only at
    extraordinary vertices; both give C2 surfaces away from them and C1 at them.)
    """
    n = np.asarray(n, float)
    return np.where(n == 3, 3.0 / 16.0, 3.0 / (8.0 * np.maximum(n, 1.0)))


@dataclass(frozen=True, eq=False)
class Topology:
    """Edges and adjacency of a triangle mesh.

    edges       : (E, 2) int   unique undirected edges, edges[:, 0] < edges[:, 1]
    face_edges  : (T, 3) int   edge index of the edge opposite corner i of each face
    edge_faces  : (E, 2) int   the (up to) two faces of each edge, -1 where missing
    face_adj    : (T, 3) int   neighbour face across the edge opposite corner i (-1: none)
    adj_corner  : (T, 3) int   in that neighbour, the corner opposite the shared edge
    valence     : (M,) int     number of edges at each vertex
    boundary_v  : (M,) bool    vertex lies on a boundary edge
    """

    faces: np.ndarray
    n_vertices: int
    edges: np.ndarray
    face_edges: np.ndarray
    edge_faces: np.ndarray
    face_adj: np.ndarray
    adj_corner: np.ndarray
    valence: np.ndarray
    boundary_v: np.ndarray

    @property
    def closed(self) -> bool:
        return bool(np.all(self.edge_faces[:, 1] >= 0))


def build_topology(faces, n_vertices: int) -> Topology:
    """Edges, face adjacency and valences; raises HandStudioError if not manifold."""
    faces = np.asarray(faces, dtype=np.int64)
    T = len(faces)
    # half-edge of corner i goes from corner (i+1) to corner (i+2): the edge opposite i
    a = faces[:, [1, 2, 0]].ravel()
    b = faces[:, [2, 0, 1]].ravel()
    key = np.minimum(a, b) * n_vertices + np.maximum(a, b)
    uniq, inv, counts = np.unique(key, return_inverse=True, return_counts=True)
    if counts.max() > 2:
        raise HandStudioError("mesh is not a 2-manifold: an edge has more than two faces")
    directed = a * n_vertices + b
    if len(np.unique(directed)) != len(directed):
        raise HandStudioError("mesh is not consistently oriented (a directed edge repeats)")
    E = len(uniq)
    edges = np.stack([uniq // n_vertices, uniq % n_vertices], axis=1)
    face_edges = inv.reshape(T, 3)
    edge_faces = -np.ones((E, 2), dtype=np.int64)
    edge_slot = -np.ones((E, 2), dtype=np.int64)  # which corner of the face is opposite
    hf = np.repeat(np.arange(T), 3)
    hc = np.tile(np.arange(3), T)
    order = np.argsort(inv, kind="stable")
    first = np.ones(len(order), bool)
    first[1:] = inv[order][1:] != inv[order][:-1]
    e_first, e_second = order[first], order[~first]
    edge_faces[inv[e_first], 0] = hf[e_first]
    edge_slot[inv[e_first], 0] = hc[e_first]
    edge_faces[inv[e_second], 1] = hf[e_second]
    edge_slot[inv[e_second], 1] = hc[e_second]
    face_adj = -np.ones((T, 3), dtype=np.int64)
    adj_corner = -np.ones((T, 3), dtype=np.int64)
    for s, o in ((0, 1), (1, 0)):
        ok = (edge_faces[:, s] >= 0) & (edge_faces[:, o] >= 0)
        face_adj[edge_faces[ok, s], edge_slot[ok, s]] = edge_faces[ok, o]
        adj_corner[edge_faces[ok, s], edge_slot[ok, s]] = edge_slot[ok, o]
    valence = np.bincount(edges.ravel(), minlength=n_vertices)
    boundary_v = np.zeros(n_vertices, bool)
    bedges = edges[edge_faces[:, 1] < 0]
    boundary_v[bedges.ravel()] = True
    return Topology(faces, int(n_vertices), edges, face_edges, edge_faces, face_adj,
                    adj_corner, valence, boundary_v)


def one_rings(faces, n_vertices: int) -> list:
    """Counter-clockwise ordered one-ring of every interior vertex (list of (n,) arrays).

    For a face (v, x, y) the ring steps x -> y. Boundary vertices get an empty array.
    """
    faces = np.asarray(faces, dtype=np.int64)
    nxt = [dict() for _ in range(n_vertices)]
    for f in faces:
        for i in range(3):
            v, x, y = f[i], f[(i + 1) % 3], f[(i + 2) % 3]
            nxt[v][x] = y
    rings = []
    for v in range(n_vertices):
        d = nxt[v]
        if not d:
            rings.append(np.zeros(0, np.int64))
            continue
        start = next(iter(d))
        ring = [start]
        cur = d[start]
        closed = True
        while cur != start:
            ring.append(cur)
            if cur not in d or len(ring) > len(d):
                closed = False
                break
            cur = d[cur]
        rings.append(np.array(ring, np.int64) if closed and len(ring) == len(d)
                     else np.zeros(0, np.int64))
    return rings


def ring_from(ring, start: int):
    """The ring (an (n,) array, or a list: LoopSurface.build passes lists, 3x faster here
    than arrays) rotated so that it begins at vertex `start`; of the same kind."""
    if isinstance(ring, list):
        k = ring.index(start)
        return ring[k:] + ring[:k]
    k = int(np.flatnonzero(ring == start)[0])
    return np.concatenate((ring[k:], ring[:k]))


@dataclass(frozen=True, eq=False)
class Subdivision:
    """One level of Loop subdivision.

    S       : (M + E, M) sparse   new vertex positions = S @ old positions
    faces   : (4 T, 3) int        children of face t are rows 4t .. 4t+3:
                                  (a, m_ab, m_ca), (m_ab, b, m_bc), (m_ca, m_bc, c),
                                  (m_ab, m_bc, m_ca) for t = (a, b, c)
    edge_vertex : (E,) int        index of the new vertex on each old edge (= M + e)
    """

    S: sp.csr_matrix
    faces: np.ndarray
    n_vertices: int
    topology: Topology


def subdivide(faces, n_vertices: int, topo: Topology | None = None) -> Subdivision:
    """Loop subdivision matrix and 1-to-4 split (Loop 1987; beta as in `loop_beta`)."""
    faces = np.asarray(faces, dtype=np.int64)
    topo = topo or build_topology(faces, n_vertices)
    M, E = n_vertices, len(topo.edges)
    rows, cols, vals = [], [], []
    # vertex points: interior (1 - n beta) v + beta sum(neighbours); boundary 3/4, 1/8, 1/8
    n = topo.valence
    interior_e = topo.edge_faces[:, 1] >= 0
    ea, eb = topo.edges[:, 0], topo.edges[:, 1]
    beta = np.where(n > 0, loop_beta(np.maximum(n, 3)), 0.0)
    inner_v = ~topo.boundary_v
    # neighbour contributions from every edge, interior vertices
    for x, y in ((ea, eb), (eb, ea)):
        m = inner_v[x]
        rows.append(x[m]); cols.append(y[m]); vals.append(beta[x[m]])
        mb = topo.boundary_v[x] & ~interior_e
        rows.append(x[mb]); cols.append(y[mb]); vals.append(np.full(mb.sum(), 0.125))
    rows.append(np.arange(M)); cols.append(np.arange(M))
    vals.append(np.where(inner_v, 1.0 - n * beta, 0.75))
    # edge points: interior 3/8 (a + b) + 1/8 (c + d); boundary 1/2 (a + b)
    er = M + np.arange(E)
    w_end = np.where(interior_e, 0.375, 0.5)
    rows += [er, er]; cols += [ea, eb]; vals += [w_end, w_end]
    for s in (0, 1):
        f = topo.edge_faces[:, s]
        ok = (f >= 0) & interior_e
        # opposite corner: the corner of f not on the edge
        fv = faces[f[ok]]
        opp = fv[(fv != ea[ok, None]) & (fv != eb[ok, None])]
        rows.append(er[ok]); cols.append(opp); vals.append(np.full(ok.sum(), 0.125))
    S = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                      shape=(M + E, M))
    mid = M + topo.face_edges  # (T, 3) vertex on the edge opposite corner i
    a, b, c = faces[:, 0], faces[:, 1], faces[:, 2]
    m_bc, m_ca, m_ab = mid[:, 0], mid[:, 1], mid[:, 2]
    children = np.stack([
        np.stack([a, m_ab, m_ca], 1), np.stack([m_ab, b, m_bc], 1),
        np.stack([m_ca, m_bc, c], 1), np.stack([m_ab, m_bc, m_ca], 1)], axis=1)
    return Subdivision(S, children.reshape(-1, 3), M, topo)


def limit_matrix(faces, n_vertices: int) -> sp.csr_matrix:
    """Limit positions of the control vertices on the Loop surface: X = limit_matrix @ V.

    Interior vertex of valence n: centre weight 1 - n w, each neighbour w with
    w = 1 / (n + 3 / (8 beta_n)). Boundary vertices (not used for closed meshes): 2/3, 1/6, 1/6.
    Returns a (M, M) CSR matrix.
    """
    topo = build_topology(faces, n_vertices)
    n = topo.valence
    beta = loop_beta(np.maximum(n, 3))
    w = 1.0 / (n + 3.0 / (8.0 * beta))
    ea, eb = topo.edges[:, 0], topo.edges[:, 1]
    interior_e = topo.edge_faces[:, 1] >= 0
    rows, cols, vals = [np.arange(n_vertices)], [np.arange(n_vertices)], []
    vals.append(np.where(topo.boundary_v, 2.0 / 3.0, 1.0 - n * w))
    for x, y in ((ea, eb), (eb, ea)):
        m = ~topo.boundary_v[x]
        rows.append(x[m]); cols.append(y[m]); vals.append(w[x[m]])
        mb = topo.boundary_v[x] & ~interior_e
        rows.append(x[mb]); cols.append(y[mb]); vals.append(np.full(mb.sum(), 1.0 / 6.0))
    return sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                         shape=(n_vertices, n_vertices))
