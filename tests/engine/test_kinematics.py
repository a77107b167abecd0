"""Tests of engine.model.kinematics: eq. (1)-(7) and every analytic derivative against central
finite differences, on a small random skeleton and (when committed) the real template."""
from __future__ import annotations

import numpy as np
import pytest

from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.model import kinematics as kin
from handstudio.engine.model.hand_model import HandModel
from tests.engine import reference_numpy

FD_STEP = 1e-6
FD_TOL = 1e-6       # relative error (max abs difference / max abs value of the FD block)


# ---------------------------------------------------------------------------------------
# fixtures
# ---------------------------------------------------------------------------------------
def _random_rotation(rng):
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


# root 0; chain 0-1-2-3; branch 0-4-5-6; branch 1-7; branch 0-8
PARENTS = np.array([-1, 0, 1, 2, 0, 4, 5, 1, 0])
# (bone, axis): several DOFs on one bone, DOFs on the root, a bone (8) with none,
# and a repeated axis; deliberately not grouped by bone
DOFS = [(0, 0), (0, 2), (1, 2), (1, 0), (2, 2), (3, 0), (4, 2), (4, 1), (1, 1),
        (4, 0), (5, 1), (6, 0), (7, 2), (7, 2)]


def make_model(rng, M=40, K=3, sparse=True, parents=PARENTS, dofs=DOFS) -> HandModel:
    parents = np.asarray(parents, np.int64)
    B = len(parents)
    Q = np.stack([_random_rotation(rng) for _ in range(B)])
    L = rng.normal(size=(K, B, 3)) * 0.04
    L[0] += np.cumsum(rng.normal(size=(B, 3)) * 0.02, axis=0)
    V = rng.normal(size=(K, M, 3)) * 0.03
    w = rng.uniform(0.1, 1.0, size=(M, B))
    if sparse:
        for m in range(M):
            keep = rng.choice(B, size=3, replace=False)
            mask = np.zeros(B, bool)
            mask[keep] = True
            w[m, ~mask] = 0.0
    w /= w.sum(axis=1, keepdims=True)
    dof_bone = np.array([-1] * 6 + [b for b, _ in dofs], np.int64)
    dof_axis = np.array([0, 1, 2, 3, 4, 5] + [a for _, a in dofs], np.int64)
    D = len(dof_bone)
    return HandModel(
        faces=np.array([[0, 1, 2]], np.int64), V=V, L=L, weights=w,
        bone_names=tuple(f"bone{i}" for i in range(B)), parents=parents, Q=Q,
        dof_names=tuple(f"dof{i}" for i in range(D)), dof_bone=dof_bone, dof_axis=dof_axis,
        theta_min=-3.0 * np.ones(D), theta_max=3.0 * np.ones(D),
        ring_index=np.zeros(0, np.int64), ring_offsets=np.zeros(B + 1, np.int64))


@pytest.fixture(params=["sparse", "dense"])
def model(request):
    return make_model(np.random.default_rng(7), sparse=request.param == "sparse")


def _template():
    tm = pytest.importorskip("handstudio.engine.model.template")
    try:
        return tm.load_template()
    except (FileNotFoundError, OSError, HandStudioError) as exc:
        pytest.skip(f"template not available: {exc}")


def _theta(model, rng, rot=None, scale=0.6):
    th = rng.normal(size=model.n_dofs) * scale
    th[3:6] = rng.normal(size=3) * 0.05
    if rot is not None:
        th[0:3] = rot
    return th


def _beta(model, rng):
    b = model.default_beta() + rng.normal(size=model.K) * 0.3
    return b


def _fd(f, x, h=FD_STEP):
    """Central differences of f at x, stacked on a new last axis."""
    x = np.asarray(x, float)
    cols = []
    for i in range(x.size):
        e = np.zeros_like(x)
        e.flat[i] = h
        cols.append((f(x + e) - f(x - e)) / (2 * h))
    return np.stack(cols, axis=-1)


def _rel(analytic, numeric):
    scale = max(np.abs(numeric).max(), 1e-12)
    return np.abs(analytic - numeric).max() / scale


# ---------------------------------------------------------------------------------------
# an independent, loop-based reference implementation of eq. (3)-(7)
# ---------------------------------------------------------------------------------------
def _reference_pose(model, theta, beta):
    Ls = np.tensordot(beta, model.L, axes=(0, 0))
    Vs = np.tensordot(beta, model.V, axes=(0, 0))
    B = model.n_bones
    H = []
    for b in range(B):
        h = np.eye(4)
        h[:3, :3] = model.Q[b]
        h[:3, 3] = Ls[b]
        H.append(h)
    Rg = np.eye(4)
    Rg[:3, :3] = kin.rodrigues(theta[0:3])
    Rg[:3, 3] = theta[3:6]
    G = []
    for b in range(B):
        Rl = np.eye(4)
        for i in range(6, model.n_dofs):          # table order
            if model.dof_bone[i] == b:
                Rl[:3, :3] = Rl[:3, :3] @ kin.axis_rotation(int(model.dof_axis[i]), theta[i])
        p = model.parents[b]
        if p < 0:
            G.append(Rg @ H[b] @ Rl)
        else:
            G.append(G[p] @ (np.linalg.inv(H[p]) @ H[b]) @ Rl)
    P = np.zeros_like(Vs)
    for m in range(Vs.shape[0]):
        vh = np.append(Vs[m], 1.0)
        for b in range(B):
            P[m] += model.weights[m, b] * (G[b] @ np.linalg.inv(H[b]) @ vh)[:3]
    return P, np.array([g[:3, 3] for g in G])


def test_matches_loop_reference(model):
    rng = np.random.default_rng(1)
    th, be = _theta(model, rng), _beta(model, rng)
    P_ref, J_ref = _reference_pose(model, th, be)
    np.testing.assert_allclose(kin.pose_vertices(model, th, be), P_ref, atol=1e-12)
    np.testing.assert_allclose(kin.posed_joints(model, th, be), J_ref, atol=1e-12)
    jac = kin.pose_jacobians(model, th, be, wrt=())
    np.testing.assert_allclose(jac.P, P_ref, atol=1e-12)
    np.testing.assert_allclose(jac.J, J_ref, atol=1e-12)


# ---------------------------------------------------------------------------------------
# rotation helpers
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("r", [np.zeros(3), np.array([1e-9, -2e-9, 5e-10]),
                               np.array([1e-3, 2e-3, -1e-3]), np.array([0.03, -0.035, 0.0]),
                               np.array([0.0289, 0.0289, 0.0289]),   # |r| just above 0.05
                               np.array([0.4, -1.1, 0.7]), np.array([1.6, 1.2, -1.9])])    # |r| < pi
def test_rodrigues_and_derivative(r):
    R, dR = kin.rodrigues_derivative(r)
    np.testing.assert_allclose(R, kin.rodrigues(r), atol=1e-15)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-14)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-14)
    np.testing.assert_allclose(R @ r, r, atol=1e-14)            # the axis is fixed
    theta = np.linalg.norm(r)
    if theta > 0:                                               # rotation angle = |r|
        assert np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)) == pytest.approx(theta, abs=1e-7)
    num = np.moveaxis(_fd(kin.rodrigues, r), -1, 0)             # (3, 3, 3), [k] = dR/dr_k
    assert np.abs(dR - num).max() < 1e-9
    assert _rel(dR, num) < FD_TOL


def test_rodrigues_derivative_at_zero_is_hat():
    _, dR = kin.rodrigues_derivative(np.zeros(3))
    for k in range(3):
        e = np.zeros(3)
        e[k] = 1.0
        np.testing.assert_allclose(dR[k] @ np.array([0.3, -0.2, 0.5]),
                                   np.cross(e, [0.3, -0.2, 0.5]), atol=1e-15)


def test_rodrigues_continuous_across_series_switch():
    d = np.array([0.3, -0.5, 0.81])
    d /= np.linalg.norm(d)
    a, b = kin.rodrigues_derivative(d * (0.05 - 1e-12)), kin.rodrigues_derivative(d * (0.05 + 1e-12))
    assert np.abs(a[0] - b[0]).max() < 1e-11
    assert np.abs(a[1] - b[1]).max() < 1e-11


@pytest.mark.parametrize("axis", [0, 1, 2])
@pytest.mark.parametrize("angle", [0.0, 0.3, -2.4])
def test_axis_rotation(axis, angle):
    e = np.zeros(3)
    e[axis] = 1.0
    np.testing.assert_allclose(kin.axis_rotation(axis, angle), kin.rodrigues(angle * e), atol=1e-15)
    num = _fd(lambda x: kin.axis_rotation(axis, x[0]), np.array([angle]))[..., 0]
    assert _rel(kin.axis_rotation_derivative(axis, angle), num) < FD_TOL


def test_axis_rotation_rejects_bad_axis():
    with pytest.raises(HandStudioError):
        kin.axis_rotation(3, 0.1)


# ---------------------------------------------------------------------------------------
# shape and rest transforms, eq. (1)-(3)
# ---------------------------------------------------------------------------------------
def test_shape_linear(model):
    beta = np.array([0.9, -0.4, 1.7])
    np.testing.assert_allclose(kin.shape_mesh(model, beta),
                               0.9 * model.V[0] - 0.4 * model.V[1] + 1.7 * model.V[2])
    np.testing.assert_allclose(kin.shape_skeleton(model, beta),
                               0.9 * model.L[0] - 0.4 * model.L[1] + 1.7 * model.L[2])
    with pytest.raises(HandStudioError):
        kin.shape_mesh(model, [1.0, 0.0])


def test_rest_transforms_chain(model):
    beta = np.array([1.1, 0.2, -0.3])
    H, T = kin.rest_transforms(model, beta)
    Ls = kin.shape_skeleton(model, beta)
    for b in range(model.n_bones):
        np.testing.assert_allclose(H[b][:3, :3], model.Q[b])
        np.testing.assert_allclose(H[b][:3, 3], Ls[b])
        np.testing.assert_allclose(H[b][3], [0, 0, 0, 1])
        chain, c = [], b
        while c >= 0:
            chain.append(c)
            c = model.parents[c]
        prod = np.eye(4)
        for c in reversed(chain):                   # T_root ... T_{pi_b} T_b
            prod = prod @ T[c]
        np.testing.assert_allclose(prod, H[b], atol=1e-13)


def test_zero_pose_reproduces_mean(model):
    pose = kin.forward_kinematics(model, model.zero_pose(), model.default_beta())
    P = kin.pose_vertices(model, model.zero_pose(), model.default_beta())
    np.testing.assert_allclose(P, model.V[0], atol=1e-14)
    np.testing.assert_allclose(pose.joints, model.L[0], atol=1e-14)
    np.testing.assert_allclose(pose.G, pose.H, atol=1e-14)
    np.testing.assert_allclose(pose.A, np.broadcast_to(np.eye(3, 4), pose.A.shape), atol=1e-14)


def test_bad_theta_length(model):
    with pytest.raises(HandStudioError, match="theta"):
        kin.pose_vertices(model, np.zeros(model.n_dofs + 1))
    with pytest.raises(HandStudioError, match="wrt"):
        kin.pose_jacobians(model, model.zero_pose(), wrt=("nonsense",))


# ---------------------------------------------------------------------------------------
# properties of the posed hand
# ---------------------------------------------------------------------------------------
def test_pose_unpose_round_trip(model):
    rng = np.random.default_rng(3)
    for _ in range(3):
        th, be = _theta(model, rng), _beta(model, rng)
        P = kin.pose_vertices(model, th, be)
        assert np.abs(P - kin.shape_mesh(model, be)).max() > 1e-3   # really posed
        np.testing.assert_allclose(kin.unpose_vertices(model, th, be, P),
                                   kin.shape_mesh(model, be), atol=1e-11)


def test_translation_moves_everything(model):
    rng = np.random.default_rng(4)
    th, be = _theta(model, rng), _beta(model, rng)
    t = np.array([0.1, -0.25, 0.7])
    th2 = th.copy()
    th2[3:6] += t
    np.testing.assert_allclose(kin.pose_vertices(model, th2, be),
                               kin.pose_vertices(model, th, be) + t, atol=1e-14)
    np.testing.assert_allclose(kin.posed_joints(model, th2, be),
                               kin.posed_joints(model, th, be) + t, atol=1e-14)


def test_global_rotation_is_rigid(model):
    rng = np.random.default_rng(5)
    th, be = _theta(model, rng), _beta(model, rng)
    th[0:3] = 0.0
    th[3:6] = 0.0
    r = np.array([0.3, -0.9, 0.4])
    th2 = th.copy()
    th2[0:3] = r
    np.testing.assert_allclose(kin.pose_vertices(model, th2, be),
                               kin.pose_vertices(model, th, be) @ kin.rodrigues(r).T, atol=1e-14)


def test_joint_rotation_leaves_other_branches(model):
    """Rotating bone c's DOF moves exactly the vertices with weight on c's subtree."""
    rng = np.random.default_rng(6)
    M, B = model.weights.shape
    w = np.zeros((M, B))                      # like real skinning: a bone and its parent
    for m in range(M):
        b = m % B
        w[m, b] = 0.7
        w[m, max(model.parents[b], 0)] += 0.3
    mdl = model.with_basis(model.V, model.L, w)
    th, be = _theta(mdl, rng), _beta(mdl, rng)
    desc = kin._chain(mdl).desc
    for i in range(6, mdl.n_dofs):
        c = int(mdl.dof_bone[i])
        th2 = th.copy()
        th2[i] += 0.7
        moved = np.abs(kin.pose_vertices(mdl, th2, be) - kin.pose_vertices(mdl, th, be)).max(1)
        untouched = w[:, desc[c] > 0].sum(1) == 0
        assert untouched.any() == (c != 0)
        assert np.all(moved[untouched] < 1e-14)
        assert np.all(moved[~untouched] > 1e-6)
        J = np.abs(kin.posed_joints(mdl, th2, be) - kin.posed_joints(mdl, th, be)).max(1)
        assert np.all(J[desc[c] == 0] < 1e-14)          # joints outside the subtree
        assert J[c] < 1e-14                             # the bone's own joint is the pivot
        assert np.all(J[(desc[c] > 0) & (np.arange(B) != c)] > 1e-6)


def test_rigid_single_bone_vertex(model):
    rng = np.random.default_rng(8)
    w = model.weights.copy()
    for m in range(model.n_bones):                      # vertex m fully on bone m
        w[m] = 0.0
        w[m, m] = 1.0
    mdl = model.with_basis(model.V, model.L, w)
    th, be = _theta(mdl, rng), _beta(mdl, rng)
    P0, L0 = kin.shape_mesh(mdl, be), kin.shape_skeleton(mdl, be)
    P, J = kin.pose_vertices(mdl, th, be), kin.posed_joints(mdl, th, be)
    for b in range(mdl.n_bones):
        assert np.linalg.norm(P[b] - J[b]) == pytest.approx(np.linalg.norm(P0[b] - L0[b]), abs=1e-14)
        # the whole bone frame moves rigidly: its child joints keep their distance too
        for c in np.nonzero(mdl.parents == b)[0]:
            assert np.linalg.norm(J[c] - J[b]) == pytest.approx(np.linalg.norm(L0[c] - L0[b]),
                                                                abs=1e-14)


def test_mesh_override(model):
    rng = np.random.default_rng(9)
    th, be = _theta(model, rng), _beta(model, rng)
    Vx = rng.normal(size=(model.n_vertices, 3)) * 0.03
    P = kin.pose_vertices(model, th, be, V=Vx)
    np.testing.assert_allclose(kin.unpose_vertices(model, th, be, P), Vx, atol=1e-11)
    with pytest.raises(HandStudioError):
        kin.pose_vertices(model, th, be, V=Vx[:-1])


# ---------------------------------------------------------------------------------------
# derivatives against central finite differences
# ---------------------------------------------------------------------------------------
ROTATIONS = {"zero": np.zeros(3), "tiny": np.array([2e-7, -1e-7, 3e-7]),
             "small": np.array([0.01, 0.02, -0.015]), "generic": np.array([0.7, -1.2, 0.5])}


@pytest.mark.parametrize("rot", list(ROTATIONS))
def test_dtheta(model, rot):
    rng = np.random.default_rng(10)
    th, be = _theta(model, rng, rot=ROTATIONS[rot]), _beta(model, rng)
    jac = kin.pose_jacobians(model, th, be, wrt=("theta",))
    assert jac.dP_dtheta.shape == (model.n_vertices, 3, model.n_dofs)
    assert jac.dJ_dtheta.shape == (model.n_bones, 3, model.n_dofs)
    assert _rel(jac.dP_dtheta, _fd(lambda t: kin.pose_vertices(model, t, be), th)) < FD_TOL
    assert _rel(jac.dJ_dtheta, _fd(lambda t: kin.posed_joints(model, t, be), th)) < FD_TOL


def test_dtheta_unnormalised_weights(model):
    """LBS does not renormalise: derivatives hold for weights not summing to 1."""
    rng = np.random.default_rng(11)
    mdl = model.with_basis(model.V, model.L, model.weights * rng.uniform(0.5, 1.5, (model.n_vertices, 1)))
    th, be = _theta(mdl, rng), _beta(mdl, rng)
    jac = kin.pose_jacobians(mdl, th, be, wrt=("theta", "beta"))
    assert _rel(jac.dP_dtheta, _fd(lambda t: kin.pose_vertices(mdl, t, be), th)) < FD_TOL
    assert _rel(jac.dP_dbeta, _fd(lambda b: kin.pose_vertices(mdl, th, b), be)) < FD_TOL


@pytest.mark.parametrize("rot", ["zero", "generic"])
def test_dbeta(model, rot):
    rng = np.random.default_rng(12)
    th, be = _theta(model, rng, rot=ROTATIONS[rot]), _beta(model, rng)
    jac = kin.pose_jacobians(model, th, be, wrt=("beta",))
    assert jac.dP_dbeta.shape == (model.n_vertices, 3, model.K)
    assert _rel(jac.dP_dbeta, _fd(lambda b: kin.pose_vertices(model, th, b), be)) < FD_TOL
    assert _rel(jac.dJ_dbeta, _fd(lambda b: kin.posed_joints(model, th, b), be)) < FD_TOL
    # with a mesh override only the skeleton path remains
    Vx = kin.shape_mesh(model, be)
    jx = kin.pose_jacobians(model, th, be, wrt=("beta",), V=Vx)
    assert _rel(jx.dP_dbeta, _fd(lambda b: kin.pose_vertices(model, th, b, V=Vx), be)) < FD_TOL


def test_dL(model):
    """Derivative wrt the shaped skeleton L(beta): perturb L_1 by h / beta_1."""
    rng = np.random.default_rng(13)
    th, be = _theta(model, rng), _beta(model, rng)
    jac = kin.pose_jacobians(model, th, be, wrt=("L",))
    B, M = model.n_bones, model.n_vertices

    def posed(Ls_flat, what):
        L = model.L.copy()
        L[0] += (Ls_flat.reshape(B, 3) - kin.shape_skeleton(model, be)) / be[0]
        mdl = model.with_basis(model.V, L)
        return kin.pose_vertices(mdl, th, be) if what == "P" else kin.posed_joints(mdl, th, be)

    Ls = kin.shape_skeleton(model, be).ravel()
    numP = _fd(lambda x: posed(x, "P"), Ls).reshape(M, 3, B, 3)
    numJ = _fd(lambda x: posed(x, "J"), Ls).reshape(B, 3, B, 3)
    assert jac.dP_dL.shape == (M, 3, B, 3)
    assert _rel(jac.dP_dL, numP) < FD_TOL
    assert _rel(jac.dJ_dL, numJ) < FD_TOL
    # the compact form: dp_m/dl_c = W_mc (N_{pi_c} - N_c)
    np.testing.assert_allclose(jac.dP_dL, jac.dP_dL_w[:, None, :, None]
                               * np.moveaxis(jac.dP_dL_R, 0, 1)[None], atol=1e-15)


def test_dL_k_and_dV_k(model):
    """dp/dL_{k} = beta_k dP_dL and dp/dV_{k,m} = beta_k R_m (the blend)."""
    rng = np.random.default_rng(14)
    th, be = _theta(model, rng), _beta(model, rng)
    jac = kin.pose_jacobians(model, th, be, wrt=("L",))
    k = 1
    B, M = model.n_bones, model.n_vertices

    def with_Lk(x):
        L = model.L.copy()
        L[k] = x.reshape(B, 3)
        return kin.pose_vertices(model.with_basis(model.V, L), th, be)

    num = _fd(with_Lk, model.L[k].ravel()).reshape(M, 3, B, 3)
    assert _rel(be[k] * jac.dP_dL, num) < FD_TOL

    def with_Vk(x):
        V = model.V.copy()
        V[k] = x.reshape(M, 3)
        return kin.pose_vertices(model.with_basis(V, model.L), th, be)

    num = _fd(with_Vk, model.V[k].ravel()).reshape(M, 3, M, 3)
    dense = np.zeros((M, 3, M, 3))
    dense[np.arange(M), :, np.arange(M), :] = be[k] * jac.blend
    assert _rel(dense, num) < FD_TOL


def test_dlogw(model):
    rng = np.random.default_rng(15)
    th, be = _theta(model, rng), _beta(model, rng)
    jac = kin.pose_jacobians(model, th, be, wrt=("logw",))
    M, B = model.weights.shape
    logw = np.log(np.maximum(model.weights, 1e-300))
    nz = model.weights > 0

    def posed(x):
        w = np.where(nz, np.exp(x.reshape(M, B)), 0.0)
        return kin.pose_vertices(model.with_basis(model.V, model.L, w), th, be)

    x0 = logw.ravel()
    num = _fd(posed, x0).reshape(M, 3, M, B)                  # [m, i, m', b]
    assert jac.dP_dlogw.shape == (M, B, 3)
    dense = np.zeros((M, 3, M, B))
    dense[np.arange(M), :, np.arange(M), :] = np.swapaxes(jac.dP_dlogw, 1, 2)
    dense[:, :, ~nz] = 0.0
    num[:, :, ~nz] = 0.0
    assert _rel(dense, num) < FD_TOL


def test_jacobian_values_consistent(model):
    """All wrt at once give the same P, J and blocks as separately."""
    rng = np.random.default_rng(16)
    th, be = _theta(model, rng), _beta(model, rng)
    full = kin.pose_jacobians(model, th, be, wrt=("theta", "beta", "L", "logw"))
    np.testing.assert_allclose(full.P, kin.pose_vertices(model, th, be), atol=1e-15)
    only = kin.pose_jacobians(model, th, be, wrt=("theta",))
    np.testing.assert_array_equal(full.dP_dtheta, only.dP_dtheta)
    assert only.dP_dbeta is None and only.dP_dL is None and only.dP_dlogw is None
    # blend is the rotation block of the per-vertex transform, and is dP/dV
    np.testing.assert_allclose(full.blend, kin.blend_transforms(model.weights, full.pose.A)[:, :, :3])


# ---------------------------------------------------------------------------------------
# the real template (skipped until engine.model.template and its resource exist)
# ---------------------------------------------------------------------------------------
def test_template_zero_pose_and_jacobian():
    mdl = _template()
    P = kin.pose_vertices(mdl, mdl.zero_pose(), mdl.default_beta())
    np.testing.assert_allclose(P, mdl.V[0], atol=1e-12)
    np.testing.assert_allclose(kin.posed_joints(mdl, mdl.zero_pose()), mdl.L[0], atol=1e-12)
    rng = np.random.default_rng(17)
    th = np.clip(rng.normal(size=mdl.n_dofs) * 0.3, mdl.theta_min, mdl.theta_max)
    th[0:3] = [0.2, -0.4, 0.1]
    th[3:6] = [0.01, 0.02, 0.4]
    be = mdl.default_beta()
    jac = kin.pose_jacobians(mdl, th, be, wrt=("theta", "beta", "L"))
    assert _rel(jac.dP_dtheta, _fd(lambda t: kin.pose_vertices(mdl, t, be), th)) < FD_TOL
    assert _rel(jac.dJ_dtheta, _fd(lambda t: kin.posed_joints(mdl, t, be), th)) < FD_TOL
    assert _rel(jac.dP_dbeta, _fd(lambda b: kin.pose_vertices(mdl, th, b), be)) < FD_TOL
    P = kin.pose_vertices(mdl, th, be)
    np.testing.assert_allclose(kin.unpose_vertices(mdl, th, be, P), mdl.V[0], atol=1e-10)


@pytest.mark.parametrize("rot", ["zero", "generic"])
def test_dtheta_kernel_matches_array_reference(model, rot):
    """The compiled sparse kernel and the dense matrix-product formulation agree."""
    rng = np.random.default_rng(18)
    th, be = _theta(model, rng, rot=ROTATIONS[rot]), _beta(model, rng)
    jac = kin.pose_jacobians(model, th, be, wrt=("theta",))
    ref = reference_numpy.dP_dtheta_dense(model, jac.pose, kin.shape_mesh(model, be))
    np.testing.assert_allclose(jac.dP_dtheta, ref, atol=1e-14)
    np.testing.assert_allclose(jac.P, kin.pose_vertices(model, th, be), atol=1e-15)


@pytest.mark.parametrize("rot", ["zero", "generic"])
def test_fk_kernel_matches_array_reference(model, rot):
    rng = np.random.default_rng(19)
    th, be = _theta(model, rng, rot=ROTATIONS[rot]), _beta(model, rng)
    Ls = kin.shape_skeleton(model, be)
    a, b = kin.forward_kinematics(model, th, be), reference_numpy.forward_numpy(model, th, Ls)
    for name in ("G", "A", "joints", "H", "T", "R_global", "dR_global", "t_global",
                 "dof_axes", "dof_origins"):
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), atol=1e-14, err_msg=name)
    H, T = kin.rest_transforms(model, be)
    np.testing.assert_allclose(a.H, H, atol=1e-15)
    np.testing.assert_allclose(a.T, T, atol=1e-15)


def test_template_skeleton_and_weight_derivatives():
    mdl = _template()
    rng = np.random.default_rng(20)
    th = np.clip(rng.normal(size=mdl.n_dofs) * 0.3, mdl.theta_min, mdl.theta_max)
    th[0:3] = [-0.3, 0.5, 0.2]
    be = mdl.default_beta() * 1.05
    jac = kin.pose_jacobians(mdl, th, be, wrt=("L", "logw"))
    B, M = mdl.n_bones, mdl.n_vertices

    def posed_L(x):
        L = mdl.L.copy()
        L[0] += (x.reshape(B, 3) - kin.shape_skeleton(mdl, be)) / be[0]
        return kin.pose_vertices(mdl.with_basis(mdl.V, L), th, be)

    num = _fd(posed_L, kin.shape_skeleton(mdl, be).ravel()).reshape(M, 3, B, 3)
    assert _rel(jac.dP_dL, num) < FD_TOL
    # log weights: a random subset of the nonzero entries
    mm, bb = np.nonzero(mdl.weights > 0)
    pick = rng.choice(len(mm), size=40, replace=False)
    for m, b in zip(mm[pick], bb[pick]):
        def posed_w(x, m=m, b=b):
            w = mdl.weights.copy()
            w[m, b] *= np.exp(x[0])
            return kin.pose_vertices(mdl.with_basis(mdl.V, mdl.L, w), th, be)[m]
        num = _fd(posed_w, np.zeros(1))[:, 0]
        assert np.abs(jac.dP_dlogw[m, b] - num).max() <= FD_TOL * max(np.abs(num).max(), 1e-9)


def test_template_finger_dofs_move_only_their_finger():
    mdl = _template()
    th = mdl.zero_pose()
    desc = kin._chain(mdl).desc
    P0 = kin.pose_vertices(mdl, th)
    for i in range(6, mdl.n_dofs):
        c = int(mdl.dof_bone[i])
        th2 = th.copy()
        th2[i] = 0.5 * (mdl.theta_min[i] + mdl.theta_max[i]) + 0.2
        moved = np.abs(kin.pose_vertices(mdl, th2) - P0).max(1)
        untouched = mdl.weights[:, desc[c] > 0].sum(1) == 0
        if c != 0:
            assert untouched.sum() > mdl.n_vertices // 2     # a finger is a small part
        assert np.all(moved[untouched] < 1e-14)
