"""The ARAP regulariser E_arap of docs/method.md section 3.1.2, eq. (12)-(16), as linear residuals.

With the lifted rotations (docs/method.md 4.1) held fixed, every term of (12) is a linear function
of the model parameters, so the whole regulariser is one constant sparse matrix A and a
rotation-dependent right-hand side c(R):

    x = concatenate([V.ravel(), L.ravel()])      V (K, M, 3), L (K, B, 3), C order, so
        x[(k M + m) 3 + i] = V[k, m, i]          and
        x[K M 3 + (k B + b) 3 + i] = L[k, b, i]
    r(x; R) = A @ x - c(R),     E_arap = |r|^2

Row blocks of r, in this order (3 rows per pair, coordinates i = 0, 1, 2 innermost):

    mean_mesh  (13)  D(V_1, V_template): for every directed pair (m, n), n in N(m):
                     sqrt(w_mean) [ (v1_n - v1_m) - R_m (t_n - t_m) ]
    mean_bone  (15)  D_dag(L_1, V_1, L_template, V_template): for every bone b, m in C_b:
                     sqrt(w_mean) [ (v1_m - l1_b) - R_b (t_m - lt_b) ]
    offset k = 2..K, for each k in turn:
      (14)  D(V_k, 0): for every undirected edge {m, n}: sqrt(2 w_offset) (v_k,n - v_k,m)
            (the sum over m and n in N(m) visits every edge twice with the same squared
            length, so one row per edge with weight sqrt(2) gives exactly (14) in half
            the rows)
      (16)  D_dag(L_k, V_k, 0, 0): for every bone b, m in C_b: sqrt(w_offset) (v_k,m - l_k,b)

t are the template's control vertices, lt its joint positions; N(m) is the mesh one-ring
(from the edges), C_b the model's vertex ring of bone b (`HandModel.ring`). The weights
w_mean (for (13), (15)) and w_offset (for (14), (16)) default to 1, which is eq. (12)
as written; they let a solver balance "the mean hand stays locally rigid" against "the
offsets stay smooth" if one of them dominates. The overall lambda_arap of eq. (9) is the
caller's.

Rotations (the min over SO(3) in (13) and (15)) are lifted variables. Given V_1, L_1 they
have a closed form, the orthogonal Procrustes solution (`arap_rotations`); a solver
alternates that exact update with a Levenberg-Marquardt step on (V, L) at fixed rotations,
whose gradient equals the gradient of E_arap with optimal rotations (envelope theorem).
The offset terms (14), (16) have no rotations: their part of c is zero.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.surface.topology import build_topology


@dataclass(frozen=True, eq=False)
class ArapOperator:
    """Constant sparse structure of E_arap, eq. (12)-(16), for a model with K components.

    K, M, B        : number of basis components, control vertices, bones
    template_V     : (M, 3) template control vertices t
    template_L     : (B, 3) template joint positions lt
    pair_src, pair_dst : (P,) int   directed neighbour pairs (m, n), n in N(m); P = 2 E
    edges          : (E, 2) int     undirected mesh edges
    ring_bone, ring_vertex : (Q,) int   (b, m) for every m in C_b
    dt_pair        : (P, 3)  t_n - t_m        (rotated by R_m in (13))
    dt_ring        : (Q, 3)  t_m - lt_b       (rotated by R_b in (15))
    A              : (n_residuals, n_x) CSR, the constant Jacobian dr/dx
    w_mean, w_offset : term weights (see module docstring)
    pair_sum       : (M, P) CSR, sums per-pair quantities onto the pair's source vertex m
    ring_sum       : (B, Q) CSR, sums per-ring-entry quantities onto the bone
    """

    K: int
    M: int
    B: int
    template_V: np.ndarray
    template_L: np.ndarray
    pair_src: np.ndarray
    pair_dst: np.ndarray
    edges: np.ndarray
    ring_bone: np.ndarray
    ring_vertex: np.ndarray
    dt_pair: np.ndarray
    dt_ring: np.ndarray
    A: sp.csr_matrix
    w_mean: float
    w_offset: float
    pair_sum: sp.csr_matrix
    ring_sum: sp.csr_matrix

    @property
    def n_x(self) -> int:
        """Length of x = [V.ravel(), L.ravel()]: K M 3 + K B 3."""
        return 3 * self.K * (self.M + self.B)

    @property
    def n_residuals(self) -> int:
        return int(self.A.shape[0])

    @property
    def n_pairs(self) -> int:
        return int(len(self.pair_src))

    @property
    def n_ring(self) -> int:
        return int(len(self.ring_bone))

    @property
    def rows_mean_mesh(self) -> slice:
        """Rows of term (13): 3 per directed pair."""
        return slice(0, 3 * self.n_pairs)

    @property
    def rows_mean_bone(self) -> slice:
        """Rows of term (15): 3 per (b, m in C_b)."""
        s = 3 * self.n_pairs
        return slice(s, s + 3 * self.n_ring)

    def rows_offset(self, k: int) -> tuple:
        """(rows of (14), rows of (16)) for 0-based component k >= 1 (the paper's k + 1)."""
        if not 1 <= k < self.K:
            raise HandStudioError(f"ARAP: offset component index {k} outside 1..{self.K - 1}")
        E, Q = len(self.edges), self.n_ring
        s = 3 * (self.n_pairs + Q) + (k - 1) * 3 * (E + Q)
        return slice(s, s + 3 * E), slice(s + 3 * E, s + 3 * (E + Q))


def _as_rings(rings, B: int, M: int):
    rings = [np.asarray(r, dtype=np.int64).ravel() for r in rings]
    if len(rings) != B:
        raise HandStudioError(f"ARAP: need one vertex ring per bone ({B}), got {len(rings)}")
    bone = np.concatenate([np.full(len(r), b, np.int64) for b, r in enumerate(rings)]
                          + [np.zeros(0, np.int64)])
    vert = np.concatenate(rings + [np.zeros(0, np.int64)])
    if vert.size and (vert.min() < 0 or vert.max() >= M):
        raise HandStudioError(f"ARAP: ring vertex index outside 0..{M - 1}")
    return bone, vert


def build_arap_operator(faces, template_V, template_L, rings, K: int,
                        w_mean: float = 1.0, w_offset: float = 1.0) -> ArapOperator:
    """Build the E_arap operator, eq. (12)-(16), once per topology and K.

    faces      : (T, 3) int   control-mesh triangles (gives the one-rings N(m))
    template_V : (M, 3)       template control vertices (V_template of (13))
    template_L : (B, 3)       template joint positions (L_template of (15))
    rings      : sequence of B int arrays, the vertex rings C_b
    K          : number of basis components of the model being regularised (>= 1)
    """
    tV = np.asarray(template_V, float)
    tL = np.asarray(template_L, float)
    if tV.ndim != 2 or tV.shape[1] != 3 or tL.ndim != 2 or tL.shape[1] != 3:
        raise HandStudioError(f"ARAP: template vertices must be (M, 3) and joints (B, 3), got "
                              f"{tV.shape} and {tL.shape}")
    K = int(K)
    if K < 1:
        raise HandStudioError(f"ARAP: K must be >= 1, got {K}")
    if not (np.isfinite(w_mean) and np.isfinite(w_offset) and w_mean >= 0 and w_offset >= 0):
        raise HandStudioError("ARAP: term weights must be finite and non-negative")
    M, B = len(tV), len(tL)
    topo = build_topology(faces, M)
    edges = topo.edges
    E = len(edges)
    src = np.concatenate([edges[:, 0], edges[:, 1]])
    dst = np.concatenate([edges[:, 1], edges[:, 0]])
    P = len(src)
    rb, rv = _as_rings(rings, B, M)
    Q = len(rb)
    xyz = np.arange(3)

    def vcol(k, m):  # (n,) vertex indices -> (n, 3) columns of V[k, m, :]
        return (k * M + m)[:, None] * 3 + xyz

    def lcol(k, b):
        return 3 * K * M + (k * B + b)[:, None] * 3 + xyz

    rows, cols, vals = [], [], []
    row0 = 0

    def add(n, col_pos, col_neg, scale):
        nonlocal row0
        r = row0 + np.arange(n)[:, None] * 3 + xyz
        rows.extend([r.ravel(), r.ravel()])
        cols.extend([col_pos.ravel(), col_neg.ravel()])
        vals.extend([np.full(3 * n, scale), np.full(3 * n, -scale)])
        row0 += 3 * n

    sm, so = np.sqrt(w_mean), np.sqrt(w_offset)
    add(P, vcol(0, dst), vcol(0, src), sm)                    # (13)
    add(Q, vcol(0, rv), lcol(0, rb), sm)                      # (15)
    for k in range(1, K):
        add(E, vcol(k, edges[:, 1]), vcol(k, edges[:, 0]), np.sqrt(2.0) * so)   # (14)
        add(Q, vcol(k, rv), lcol(k, rb), so)                                      # (16)
    n_x = 3 * K * (M + B)
    A = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                      shape=(row0, n_x))
    A.eliminate_zeros()
    pair_sum = sp.csr_matrix((np.ones(P), (src, np.arange(P))), shape=(M, P))
    ring_sum = sp.csr_matrix((np.ones(Q), (rb, np.arange(Q))), shape=(B, Q))
    return ArapOperator(K=K, M=M, B=B, template_V=tV.copy(), template_L=tL.copy(),
                        pair_src=src, pair_dst=dst, edges=edges, ring_bone=rb,
                        ring_vertex=rv, dt_pair=tV[dst] - tV[src], dt_ring=tV[rv] - tL[rb],
                        A=A, w_mean=float(w_mean), w_offset=float(w_offset),
                        pair_sum=pair_sum, ring_sum=ring_sum)


def arap_operator_for_model(template, K: int, w_mean: float = 1.0,
                            w_offset: float = 1.0) -> ArapOperator:
    """`build_arap_operator` from a template HandModel (its faces, V[0], L[0], rings)."""
    rings = [template.ring(b) for b in range(template.n_bones)]
    return build_arap_operator(template.faces, template.V[0], template.L[0], rings, K,
                               w_mean=w_mean, w_offset=w_offset)


def pack(V, L) -> np.ndarray:
    """x = [V.ravel(), L.ravel()] for V (K, M, 3), L (K, B, 3)."""
    return np.concatenate([np.asarray(V, float).ravel(), np.asarray(L, float).ravel()])


def unpack(op: ArapOperator, x) -> tuple:
    """Inverse of `pack`: (V (K, M, 3), L (K, B, 3))."""
    x = np.asarray(x, float)
    n = 3 * op.K * op.M
    return x[:n].reshape(op.K, op.M, 3), x[n:].reshape(op.K, op.B, 3)


def _check_VL(op: ArapOperator, V, L) -> tuple:
    V = np.asarray(V, float)
    L = np.asarray(L, float)
    if V.shape != (op.K, op.M, 3) or L.shape != (op.K, op.B, 3):
        raise HandStudioError(f"ARAP: expected V {(op.K, op.M, 3)} and L {(op.K, op.B, 3)}, "
                              f"got {V.shape} and {L.shape}")
    return V, L


def _procrustes(S: np.ndarray) -> np.ndarray:
    """argmax_{R in SO(3)} tr(R S) for a stack of 3x3 matrices S (N, 3, 3).

    With S = U diag(s) W^T the maximiser is R = W diag(1, 1, det(W U^T)) U^T.
    """
    U, _, Wt = np.linalg.svd(S)
    W = np.swapaxes(Wt, 1, 2)
    Ut = np.swapaxes(U, 1, 2)
    d = np.sign(np.linalg.det(W @ Ut))
    d[d == 0] = 1.0
    W = W.copy()
    W[:, :, 2] *= d[:, None]
    return W @ Ut


def arap_rotations(op: ArapOperator, V1, L1) -> tuple:
    """Exact minimising rotations of (13) and (15) for the mean hand V_1 (M, 3), L_1 (B, 3).

    R_m = argmin_R sum_{n in N(m)} |(v_n - v_m) - R (t_n - t_m)|^2 and
    R_b = argmin_R sum_{m in C_b} |(v_m - l_b) - R (t_m - lt_b)|^2: orthogonal Procrustes on
    the covariance S = sum dt e^T (SVD, reflection removed so det R = +1). A full V (K, M, 3)
    / L (K, B, 3) may be passed; its first component is used.
    Returns (R_vertex (M, 3, 3), R_bone (B, 3, 3)).
    """
    V1 = np.asarray(V1, float)
    L1 = np.asarray(L1, float)
    if V1.ndim == 3:
        V1 = V1[0]
    if L1.ndim == 3:
        L1 = L1[0]
    if V1.shape != (op.M, 3) or L1.shape != (op.B, 3):
        raise HandStudioError(f"ARAP: expected V_1 {(op.M, 3)} and L_1 {(op.B, 3)}, got "
                              f"{V1.shape} and {L1.shape}")
    e = V1[op.pair_dst] - V1[op.pair_src]                          # (P, 3)
    # S_m[i, j] = sum_n dt[i] e[j]   (pair p: dt_p outer e_p)
    Sv = op.pair_sum @ np.einsum("pi,pj->pij", op.dt_pair, e).reshape(-1, 9)
    f = V1[op.ring_vertex] - L1[op.ring_bone]                      # (Q, 3)
    Sb = op.ring_sum @ np.einsum("qi,qj->qij", op.dt_ring, f).reshape(-1, 9)
    return _procrustes(Sv.reshape(-1, 3, 3)), _procrustes(Sb.reshape(-1, 3, 3))


def identity_rotations(op: ArapOperator) -> tuple:
    """R_m = R_b = I, the initialisation of docs/method.md 4.4: ((M, 3, 3), (B, 3, 3))."""
    return np.tile(np.eye(3), (op.M, 1, 1)), np.tile(np.eye(3), (op.B, 1, 1))


def arap_rhs(op: ArapOperator, R_vertex, R_bone) -> np.ndarray:
    """c(R), (n_residuals,): the rotated template differences; zero in the offset rows."""
    Rv = np.asarray(R_vertex, float)
    Rb = np.asarray(R_bone, float)
    if Rv.shape != (op.M, 3, 3) or Rb.shape != (op.B, 3, 3):
        raise HandStudioError(f"ARAP: rotations must be ({op.M}, 3, 3) and ({op.B}, 3, 3), got "
                              f"{Rv.shape} and {Rb.shape}")
    c = np.zeros(op.n_residuals)
    sm = np.sqrt(op.w_mean)
    # pair p: R_{src p} @ dt_p
    c[op.rows_mean_mesh] = sm * np.einsum("pij,pj->pi", Rv[op.pair_src], op.dt_pair).ravel()
    c[op.rows_mean_bone] = sm * np.einsum("qij,qj->qi", Rb[op.ring_bone], op.dt_ring).ravel()
    return c


def arap_residual_jacobian(op: ArapOperator, V, L, R_vertex, R_bone) -> tuple:
    """r = A x - c(R) and its Jacobian A = dr/dx at fixed rotations.

    V (K, M, 3), L (K, B, 3); returns (r (n_residuals,), A sparse (n_residuals, n_x)).
    A is the operator's own constant matrix (do not modify it in place).
    """
    V, L = _check_VL(op, V, L)
    return op.A @ pack(V, L) - arap_rhs(op, R_vertex, R_bone), op.A


def arap_energy(op: ArapOperator, V, L, R_vertex, R_bone) -> float:
    """E_arap = |A x - c(R)|^2, eq. (12) (with the operator's term weights)."""
    r, _ = arap_residual_jacobian(op, V, L, R_vertex, R_bone)
    return float(r @ r)


def arap_terms(op: ArapOperator, V, L, R_vertex, R_bone) -> dict:
    """The weighted terms of (12) separately: {"D13", "D15", "D14", "D16"} (floats; the
    offset terms summed over k >= 2) and "per_vertex_D13" (M,), each vertex m's share
    sum_{n in N(m)} |...|^2 of (13), for diagnostics and tests."""
    r, _ = arap_residual_jacobian(op, V, L, R_vertex, R_bone)
    r13 = r[op.rows_mean_mesh].reshape(-1, 3)
    per_pair = np.einsum("pi,pi->p", r13, r13)
    out = {"D13": float(per_pair.sum()),
           "D15": float(np.sum(r[op.rows_mean_bone] ** 2)),
           "D14": 0.0, "D16": 0.0,
           "per_vertex_D13": op.pair_sum @ per_pair}
    for k in range(1, op.K):
        s14, s16 = op.rows_offset(k)
        out["D14"] += float(np.sum(r[s14] ** 2))
        out["D16"] += float(np.sum(r[s16] ** 2))
    return out
