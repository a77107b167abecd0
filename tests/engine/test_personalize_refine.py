"""The solver's fused linearisation, the per-point correspondence refinement and their
derivatives (finite differences), and the LM loop built on them (issue 4, speed)."""
import numpy as np
import pytest

from handstudio.engine.fit.energy import (TermWeights, frame_blocks, frame_terms, ray_matrices,
                                          refine_correspondences)
from handstudio.engine.fit.data_term_kernels import KERNEL_ID, _u_terms
from handstudio.engine.fit.personalize import FitOptions, FitState, Personalizer, make_frames, point_blocks
from handstudio.engine.fit.schedules import Stage
from handstudio.engine.model.kinematics import pose_jacobians, pose_vertices
from handstudio.engine.surface.loop import surface_for
from tests.engine.test_fitting import _pose, model  # noqa: F401  (the same template and pose)


def _noisy_frame(model, th, beta, n, seed=1, noise=0.002):
    surf = surface_for(model)
    P = pose_vertices(model, th, beta)
    f, b = surf.sample(P, n, seed)
    ev = surf.evaluate(f, b, P)
    rng = np.random.default_rng(seed)
    pts = ev.points + rng.normal(scale=noise, size=ev.points.shape)
    nrm = ev.normals + rng.normal(scale=0.2, size=ev.normals.shape)
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    return surf, P, pts, nrm, f, 0.05 + 0.9 * b * 0.9


@pytest.mark.parametrize("kernel", ["l2", "cauchy", "gm"])
@pytest.mark.parametrize("camera", [False, True])
def test_frame_blocks_equal_frame_terms_then_point_blocks(model, kernel, camera):
    th, beta = _pose(model), np.array([1.02])
    surf, _, pts, nrm, f, b = _noisy_frame(model, th, beta, 150)
    tw = TermWeights(kernel=kernel, l_normal=3e-6, zeta=0.4 if camera else 1.0)
    Mn = ray_matrices(pts, camera, tw.zeta)
    jac = pose_jacobians(model, th, beta, wrt=("theta", "beta"))
    dP = np.concatenate([jac.dP_dtheta, jac.dP_dbeta], axis=2)
    t = frame_terms(surf, jac.P, f, b, pts, nrm, Mn, tw, dP_dx=dP)
    ref = point_blocks(t.Ju, t.Jx, t.r)
    e, blk = frame_blocks(surf, jac.P, f, b, pts, nrm, Mn, tw, dP)
    assert np.allclose(e, t.energy, rtol=1e-12, atol=0)
    for k in ("Huu", "Hux", "gu", "Hxx", "gx"):
        assert blk[k].shape == ref[k].shape
        assert np.allclose(blk[k], ref[k], rtol=1e-10, atol=1e-14 * np.abs(ref[k]).max()), k
    assert np.abs(blk["Hux"]).max() > 0 and np.abs(blk["Huu"]).max() > 0


def test_frame_blocks_gradient_matches_finite_differences(model):
    """gx = J_x^T r is half the gradient of the l2 energy in x (here theta's global
    rotation and a joint angle): checked against central differences of the energy."""
    th, beta = _pose(model), np.array([1.0])
    surf, _, pts, nrm, f, b = _noisy_frame(model, th, beta, 120, seed=3)
    tw = TermWeights(kernel="l2", l_normal=3e-6)
    Mn = ray_matrices(pts, False, 1.0)
    jac = pose_jacobians(model, th, beta, wrt=("theta",))
    _, blk = frame_blocks(surf, jac.P, f, b, pts, nrm, Mn, tw, jac.dP_dtheta)
    for j in (0, 2, 14, 22):
        h = 1e-6
        e = np.zeros(model.n_dofs)
        e[j] = h
        Ep = frame_terms(surf, pose_vertices(model, th + e, beta), f, b, pts, nrm, Mn, tw).energy
        Em = frame_terms(surf, pose_vertices(model, th - e, beta), f, b, pts, nrm, Mn, tw).energy
        Ep, Em = Ep.sum(), Em.sum()
        fd = (Ep - Em) / (2 * h)
        assert abs(2 * blk["gx"][j] - fd) <= 1e-5 * max(abs(fd), 1e-6), (j, 2 * blk["gx"][j], fd)


@pytest.mark.parametrize("kernel", ["l2", "cauchy"])
@pytest.mark.parametrize("camera", [False, True])
def test_u_terms_jacobian_matches_finite_differences(model, kernel, camera):
    """_u_terms (the refinement's per point evaluation): energy, residual and u-Jacobian
    equal frame_terms' (IRLS-weighted: sqrt(rho') M dS/du); for l2 the Jacobian also
    matches central differences of the residual in (v, w)."""
    th, beta = _pose(model), np.array([1.0])
    surf, P, pts, nrm, f, b = _noisy_frame(model, th, beta, 40, seed=5)
    tw = TermWeights(kernel=kernel, l_normal=3e-6, zeta=0.4 if camera else 1.0)
    Mn = ray_matrices(pts, camera, tw.zeta)
    P1 = np.ascontiguousarray(surf.refine(P))
    ka = surf._kernel_args()
    width = surf.patch_idx.shape[1]
    scratch = (np.empty(width, np.int64), np.empty(width), np.empty((width, 2)),
               np.empty((width, 3))) + tuple(np.empty(12) for _ in range(6)) + tuple(
                   np.empty(15) for _ in range(6))
    args = (P1,)
    e_ref = frame_terms(surf, P, f, b, pts, nrm, Mn, tw).energy
    t_ref = frame_terms(surf, P, f, b, pts, nrm, Mn, tw, dP_dx=np.zeros((len(P), 3, 1)))

    def ev(q, v, w):
        r, Ju = np.zeros(3), np.zeros((3, 2))
        e = _u_terms(int(f[q]), v, w, *ka, *args, q, pts, nrm, Mn, KERNEL_ID[kernel],
                     tw.sigma, tw.sigma_n, tw.l_normal, True, True, r, Ju, *scratch)
        return e, r, Ju

    h = 1e-7
    for q in range(len(f)):
        e, r, Ju = ev(q, b[q, 0], b[q, 1])
        assert np.isclose(e, e_ref[q], rtol=1e-12, atol=1e-20)
        assert np.allclose(r, t_ref.r[q, :3], rtol=1e-12, atol=1e-20)
        assert np.allclose(Ju, t_ref.Ju[q, :3], rtol=1e-10, atol=1e-16)
        for d in range(2 if kernel == "l2" else 0):
            dv = np.array([h, 0.0]) if d == 0 else np.array([0.0, h])
            rp = ev(q, b[q, 0] + dv[0], b[q, 1] + dv[1])[1]
            rm = ev(q, b[q, 0] - dv[0], b[q, 1] - dv[1])[1]
            fd = (rp - rm) / (2 * h)
            assert np.allclose(Ju[:, d], fd, rtol=1e-5, atol=1e-7 * np.abs(fd).max() + 1e-12)


@pytest.mark.parametrize("walk", [True, False])
def test_refine_correspondences_never_raises_a_points_energy(model, walk):
    th, beta = _pose(model), np.array([1.0])
    surf, P, pts, nrm, f, b = _noisy_frame(model, th, beta, 300, seed=7, noise=0.001)
    rng = np.random.default_rng(0)
    b0 = np.clip(b + rng.normal(scale=0.3, size=b.shape), 0.0, 1.0)     # u far from the best
    b0 /= np.maximum(b0.sum(1, keepdims=True), 1.0)
    tw = TermWeights(kernel="cauchy", l_normal=1e-6)
    Mn = ray_matrices(pts, True, 0.5)
    P1 = surf.refine(P)
    e0 = frame_terms(surf, P, f, b0, pts, nrm, Mn, tw).energy
    f0c, b0c, e_0 = refine_correspondences(surf, P1, f, b0, pts, nrm, Mn, tw, steps=0, walk=walk)
    assert np.allclose(e_0, e0, rtol=1e-12) and np.array_equal(f0c, f) and np.allclose(b0c, b0)
    f1, b1, e1 = refine_correspondences(surf, P1, f, b0, pts, nrm, Mn, tw, steps=3, walk=walk)
    assert np.all(e1 <= e0)
    assert e1.sum() < 0.5 * e0.sum()                     # and it does move them downhill
    assert np.allclose(frame_terms(surf, P, f1, b1, pts, nrm, Mn, tw).energy, e1, rtol=1e-12)
    if walk:
        assert np.any(f1 != f)                           # some walked into a neighbour face
    else:
        assert np.array_equal(f1, f)
        assert np.all(b1 >= 0) and np.all(b1.sum(1) <= 1 + 1e-12)
    assert np.array_equal(f, f0c) and np.allclose(b, b)  # inputs untouched


def test_nonlinear_energy_decreases_monotonically_and_reaches_the_pose(model):
    """Two frames, one shared beta: the LM loop with the refinement (u_steps = 1) from a
    perturbed start; every accepted energy is below the previous one and the fit is tight."""
    beta = np.array([1.04])
    th = [_pose(model), _pose(model)]
    th[1][[14, 15]] = [0.2, 0.1]
    frames = []
    for k in range(2):
        surf = surface_for(model)
        P = pose_vertices(model, th[k], beta)
        fc, bc = surf.sample(P, 500, 10 + k)
        ev = surf.evaluate(fc, bc, P)
        frames.append((ev.points, ev.normals, False))
    th0 = np.array(th)
    th0[:, 0:3] += 0.05
    th0[:, 3:6] += 0.005
    th0[:, 9:] += 0.05
    opts = FitOptions(fixed_dofs=(6, 7), u_steps=1)
    pz = Personalizer(model, opts)
    data = make_frames(frames, opts.zeta_camera)
    st = FitState(th0, model.default_beta(), [None, None], [None, None])
    pz.discrete_update(st, data, "l2", only_samples=True)
    seen = []
    st, E, it, why = pz.nonlinear(st, data, Stage(1, 40, "l2"), 0, [],
                                  progress=lambda i, n, info: seen.append(info["energy"]))
    assert len(seen) >= 3 and np.all(np.diff(seen) < 0)
    assert np.isclose(E, pz.energy(st, data, "l2")[0], rtol=1e-12)
    dists = pz.energy(st, data, "l2")[2]
    # (without a discrete update a few points keep a far correspondence: the plain lifted
    # LM, u_steps = 0, ends at the same optimum, 0.30 mm RMS, beta 1.03998)
    assert why == "converged"
    assert np.sqrt(np.mean(np.concatenate(dists) ** 2)) < 4e-4       # 0.4 mm
    assert abs(st.beta[0] - 1.04) < 1e-3
    assert np.abs(st.thetas - np.array(th)).max() < 0.02


def test_schur_point_kernel_matches_damped_inverse():
    from handstudio.engine.fit.data_term_kernels import schur_point_kernel
    from handstudio.engine.fit.personalize import damped_inverse
    from handstudio.engine.solve.lm import DAMPING_FLOOR
    rng = np.random.default_rng(4)
    N, X = 50, 7
    J = rng.normal(size=(N, 4, 2))
    J[:5, :, 1] *= 1e-5                                 # nearly flat in w: the floor acts
    Huu = np.stack([np.einsum("nk,nk->n", J[:, :, 0], J[:, :, 0]),
                    np.einsum("nk,nk->n", J[:, :, 0], J[:, :, 1]),
                    np.einsum("nk,nk->n", J[:, :, 1], J[:, :, 1])], axis=1)
    Hux, gu = rng.normal(size=(N, 2, X)), rng.normal(size=(N, 2))
    for mu in (0.0, 1e-3, 0.5):
        inv, L00, L10, L11 = damped_inverse(Huu, mu)
        Y0 = np.stack([L00[:, None] * Hux[:, 0] + L10[:, None] * Hux[:, 1],
                       L11[:, None] * Hux[:, 1]], axis=1).reshape(-1, X)
        z0 = np.stack([L00 * gu[:, 0] + L10 * gu[:, 1], L11 * gu[:, 1]], axis=1).ravel()
        inv1, Y1, z1 = np.empty((3, N)), np.empty((2 * N, X)), np.empty(2 * N)
        schur_point_kernel(Huu, Hux, gu, mu, 0.05 * np.median(Huu[:, 0] + Huu[:, 2]),
                           DAMPING_FLOOR, inv1, Y1, z1)
        assert np.allclose(inv1, inv, rtol=1e-13) and np.allclose(Y1, Y0, rtol=1e-12)
        assert np.allclose(z1, z0, rtol=1e-12)
        # and the Schur identity it exists for: Hux^T inv Hux = Y^T Y
        Hinv = np.zeros((N, 2, 2))
        Hinv[:, 0, 0], Hinv[:, 1, 1] = inv1[0], inv1[2]
        Hinv[:, 0, 1] = Hinv[:, 1, 0] = inv1[1]
        assert np.allclose(np.einsum("nix,nij,njy->xy", Hux, Hinv, Hux), Y1.T @ Y1, rtol=1e-10)
