"""engine.learn.arap: the ARAP regulariser, eq. (12)-(16), and its closed-form rotations."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.learn.arap import (arap_energy, arap_operator_for_model,
                                          arap_residual_jacobian, arap_rhs, arap_rotations,
                                          arap_terms, build_arap_operator, identity_rotations,
                                          pack, unpack)
from handstudio.engine.model.template import load_template

K = 3


@pytest.fixture(scope="module")
def tmpl():
    return load_template("right")


@pytest.fixture(scope="module")
def op(tmpl):
    return arap_operator_for_model(tmpl, K)


def rest(tmpl, op):
    V = np.zeros((op.K, op.M, 3))
    L = np.zeros((op.K, op.B, 3))
    V[0], L[0] = tmpl.V[0], tmpl.L[0]
    return V, L


def test_shapes_and_layout(op, tmpl):
    M, B = tmpl.n_vertices, tmpl.n_bones
    E = len(op.edges)
    Q = sum(len(tmpl.ring(b)) for b in range(B))
    assert op.n_x == 3 * K * (M + B)
    assert op.n_residuals == 3 * (2 * E + Q) + (K - 1) * 3 * (E + Q)
    assert op.A.shape == (op.n_residuals, op.n_x)
    # every row has exactly one +s and one -s entry
    A = op.A.tocsr()
    assert np.all(np.diff(A.indptr) == 2)
    assert np.allclose(A.sum(axis=1), 0)
    V = np.random.default_rng(0).normal(size=(K, M, 3))
    L = np.random.default_rng(1).normal(size=(K, B, 3))
    V2, L2 = unpack(op, pack(V, L))
    assert np.array_equal(V, V2) and np.array_equal(L, L2)
    # the layout the solver relies on: x[(k M + m) 3 + i] = V[k, m, i]
    x = pack(V, L)
    assert x[(2 * M + 7) * 3 + 1] == V[2, 7, 1]
    assert x[3 * K * M + (1 * B + 4) * 3 + 2] == L[1, 4, 2]


def test_energy_zero_at_template(op, tmpl):
    V, L = rest(tmpl, op)
    Rv, Rb = identity_rotations(op)
    assert arap_energy(op, V, L, Rv, Rb) < 1e-24
    Rv2, Rb2 = arap_rotations(op, V[0], L[0])
    assert np.allclose(Rv2, np.eye(3), atol=1e-8) and np.allclose(Rb2, np.eye(3), atol=1e-8)
    # something non-zero in any block makes it positive
    V[2, 10] += 0.01
    t = arap_terms(op, V, L, Rv, Rb)
    assert t["D14"] > 0 and t["D16"] >= 0 and t["D13"] < 1e-24
    L[0, 3, 0] += 0.01
    assert arap_terms(op, V, L, Rv, Rb)["D15"] == pytest.approx(
        0.01 ** 2 * len(tmpl.ring(3)), rel=1e-9)


def test_rigid_motion_of_mean_hand_is_free(op, tmpl):
    V, L = rest(tmpl, op)
    G = Rotation.from_rotvec([0.4, -1.1, 0.7]).as_matrix()
    tr = np.array([0.1, -0.2, 0.5])
    V[0] = V[0] @ G.T + tr
    L[0] = L[0] @ G.T + tr
    V[1] = np.random.default_rng(2).normal(scale=1e-3, size=V[1].shape)  # offsets: own terms
    Rv0, Rb0 = identity_rotations(op)
    assert arap_terms(op, V, L, Rv0, Rb0)["D13"] > 1e-3       # at identity it costs
    Rv, Rb = arap_rotations(op, V, L)
    t = arap_terms(op, V, L, Rv, Rb)
    assert t["D13"] < 1e-20 and t["D15"] < 1e-20
    assert np.allclose(Rv, G, atol=1e-8) and np.allclose(Rb, G, atol=1e-8)
    assert np.allclose(np.linalg.det(Rv), 1.0)


def _finger_set(tmpl, root_bone):
    bones = {root_bone}
    for b in range(tmpl.n_bones):
        if tmpl.parents[b] in bones:
            bones.add(b)
    moved = np.isin(tmpl.weights.argmax(axis=1), sorted(bones))
    return sorted(bones), moved


def test_bent_finger_costs_only_near_the_joint(op, tmpl):
    bone = tmpl.bone_names.index("index-finger-phalanx-proximal")
    bones, moved = _finger_set(tmpl, bone)
    V, L = rest(tmpl, op)
    G = Rotation.from_rotvec(np.deg2rad(40) * tmpl.Q[bone][:, 0]).as_matrix()
    pivot = tmpl.L[0, bone]
    V[0, moved] = (V[0, moved] - pivot) @ G.T + pivot
    child = [b for b in bones if b != bone]
    L[0, child] = (L[0, child] - pivot) @ G.T + pivot
    Rv, Rb = arap_rotations(op, V, L)
    t = arap_terms(op, V, L, Rv, Rb)
    per_v = t["per_vertex_D13"]
    # vertices whose one-ring lies on one side of the cut are rigidly moved: zero energy
    e = op.edges
    cut = moved[e[:, 0]] != moved[e[:, 1]]
    near = np.zeros(op.M, bool)
    near[e[cut].ravel()] = True
    assert near.sum() > 5
    assert np.all(per_v[~near] < 1e-20)
    assert per_v[near].sum() == pytest.approx(t["D13"], rel=1e-9)
    # the bent hand costs far less than the same displacement applied without rigidity
    disp = V[0] - tmpl.V[0]
    Vn, Ln = rest(tmpl, op)
    Vn[0] = tmpl.V[0] + np.random.default_rng(3).permutation(disp)
    Rvn, Rbn = arap_rotations(op, Vn, Ln)
    assert t["D13"] < 0.05 * arap_terms(op, Vn, Ln, Rvn, Rbn)["D13"]
    # rigidly carried bones whose whole ring moved with them cost nothing either
    for b in child:
        ring = tmpl.ring(b)
        if moved[ring].all():
            rows = np.flatnonzero(op.ring_bone == b)
            r, _ = arap_residual_jacobian(op, V, L, Rv, Rb)
            rb = r[op.rows_mean_bone].reshape(-1, 3)[rows]
            assert np.sum(rb ** 2) < 1e-20


def test_rotation_update_never_increases_energy(op, tmpl):
    rng = np.random.default_rng(4)
    for trial in range(5):
        V, L = rest(tmpl, op)
        V = V + rng.normal(scale=0.005, size=V.shape)
        L = L + rng.normal(scale=0.005, size=L.shape)
        Rv = Rotation.random(op.M, random_state=trial).as_matrix()
        Rb = Rotation.random(op.B, random_state=100 + trial).as_matrix()
        e0 = arap_energy(op, V, L, Rv, Rb)
        Rv2, Rb2 = arap_rotations(op, V, L)
        e1 = arap_energy(op, V, L, Rv2, Rb2)
        assert e1 <= e0
        # and is a local minimum in every vertex's rotation: small perturbations cost more
        for _ in range(3):
            dR = Rotation.from_rotvec(rng.normal(scale=0.05, size=(op.M, 3))).as_matrix()
            dB = Rotation.from_rotvec(rng.normal(scale=0.05, size=(op.B, 3))).as_matrix()
            assert arap_energy(op, V, L, dR @ Rv2, dB @ Rb2) > e1
        Rid = identity_rotations(op)
        assert e1 <= arap_energy(op, V, L, *Rid)


def test_procrustes_per_vertex_beats_random_rotations(op, tmpl):
    rng = np.random.default_rng(5)
    V, L = rest(tmpl, op)
    V[0] += rng.normal(scale=0.01, size=V[0].shape)
    Rv, Rb = arap_rotations(op, V, L)
    base = arap_terms(op, V, L, Rv, Rb)["per_vertex_D13"]
    for seed in range(3):
        Rr = Rotation.random(op.M, random_state=seed).as_matrix()
        other = arap_terms(op, V, L, Rr, Rb)["per_vertex_D13"]
        assert np.all(base <= other + 1e-15)
    assert np.all(np.linalg.det(Rv) > 0.999) and np.all(np.linalg.det(Rb) > 0.999)
    assert np.allclose(np.einsum("mji,mjk->mik", Rv, Rv), np.eye(3), atol=1e-10)


def test_jacobian_matches_finite_differences(op, tmpl):
    rng = np.random.default_rng(6)
    V, L = rest(tmpl, op)
    V = V + rng.normal(scale=0.003, size=V.shape)
    L = L + rng.normal(scale=0.003, size=L.shape)
    Rv, Rb = arap_rotations(op, V, L)
    r0, A = arap_residual_jacobian(op, V, L, Rv, Rb)
    x0 = pack(V, L)
    cols = rng.choice(op.n_x, size=40, replace=False)
    h = 1e-6
    for j in cols:
        x = x0.copy()
        x[j] += h
        r1, _ = arap_residual_jacobian(op, *unpack(op, x), Rv, Rb)
        x[j] -= 2 * h
        r2, _ = arap_residual_jacobian(op, *unpack(op, x), Rv, Rb)
        fd = (r1 - r2) / (2 * h)
        assert np.allclose(fd, A[:, j].toarray().ravel(), atol=1e-7)
    # the gradient of E at optimal rotations equals 2 A^T r (envelope theorem): directional FD
    d = rng.normal(size=op.n_x)
    d /= np.linalg.norm(d)
    g = 2 * A.T @ r0

    def E_opt(x):
        Vx, Lx = unpack(op, x)
        return arap_energy(op, Vx, Lx, *arap_rotations(op, Vx, Lx))

    eps = 1e-6
    fd = (E_opt(x0 + eps * d) - E_opt(x0 - eps * d)) / (2 * eps)
    assert fd == pytest.approx(g @ d, rel=1e-5)


def test_offset_terms_match_the_paper_sums(tmpl):
    op = arap_operator_for_model(tmpl, 2, w_mean=1.0, w_offset=0.5)
    rng = np.random.default_rng(7)
    V, L = rest(tmpl, op)
    V[1] = rng.normal(size=V[1].shape)
    L[1] = rng.normal(size=L[1].shape)
    t = arap_terms(op, V, L, *identity_rotations(op))
    # (14): sum over m, n in N(m) of |v_n - v_m|^2 (each edge twice)
    d14 = 2 * np.sum((V[1, op.edges[:, 1]] - V[1, op.edges[:, 0]]) ** 2)
    d16 = sum(np.sum((V[1, tmpl.ring(b)] - L[1, b]) ** 2) for b in range(tmpl.n_bones))
    assert t["D14"] == pytest.approx(0.5 * d14, rel=1e-12)
    assert t["D16"] == pytest.approx(0.5 * d16, rel=1e-12)


def test_rhs_is_zero_in_offset_rows(op):
    Rv = Rotation.random(op.M, random_state=1).as_matrix()
    Rb = Rotation.random(op.B, random_state=2).as_matrix()
    c = arap_rhs(op, Rv, Rb)
    assert np.all(c[op.rows_mean_bone.stop:] == 0)
    assert np.abs(c[op.rows_mean_mesh]).max() > 0


def test_bad_input_raises(op, tmpl):
    V, L = rest(tmpl, op)
    Rv, Rb = identity_rotations(op)
    with pytest.raises(HandStudioError):
        arap_energy(op, V[:2], L, Rv, Rb)
    with pytest.raises(HandStudioError):
        arap_rhs(op, Rv[:5], Rb)
    with pytest.raises(HandStudioError):
        arap_rotations(op, V[0, :10], L[0])
    with pytest.raises(HandStudioError):
        build_arap_operator(tmpl.faces, tmpl.V[0], tmpl.L[0], [np.array([0])], 2)
    with pytest.raises(HandStudioError):
        build_arap_operator(tmpl.faces, tmpl.V[0], tmpl.L[0],
                            [np.array([10 ** 6])] * tmpl.n_bones, 2)
    with pytest.raises(HandStudioError):
        build_arap_operator(tmpl.faces, tmpl.V[0], tmpl.L[0], [tmpl.ring(b) for b in
                                                                 range(tmpl.n_bones)], 0)
    with pytest.raises(HandStudioError):
        op.rows_offset(0)
