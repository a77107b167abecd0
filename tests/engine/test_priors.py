"""engine.solve.priors: the shape prior (17), the joint-limit barrier (18) and the skin-weight
prior, their residuals against their energies and their Jacobians against finite
differences."""
import numpy as np
import pytest
import scipy.sparse as sp

from handstudio.engine.model.template import load_template
from handstudio.engine.solve import priors

H = 1e-6


def _fd(fun, x):
    """Central finite-difference Jacobian (m, n) of fun at x (n,)."""
    cols = []
    for i in range(len(x)):
        e = np.zeros_like(x)
        e[i] = H
        cols.append((fun(x + e) - fun(x - e)) / (2 * H))
    return np.stack(cols, axis=1)


@pytest.fixture(scope="module")
def model():
    return load_template()


def test_joint_limits_leave_the_global_dofs_free(model):
    lo, hi = priors.joint_limits(model)
    joint = np.asarray(model.dof_bone) >= 0
    assert np.all(np.isinf(lo[~joint])) and np.all(np.isinf(hi[~joint]))
    assert np.array_equal(lo[joint], model.theta_min[joint])
    assert np.array_equal(hi[joint], model.theta_max[joint])
    assert (~joint).sum() == 6


def _pose_outside(model, rng):
    """A pose with joint DOFs below, inside and above their limits (and global DOFs far out)."""
    lo, hi = priors.joint_limits(model)
    th = model.zero_pose() + rng.normal(scale=3.0, size=model.n_dofs)
    joint = np.flatnonzero(np.asarray(model.dof_bone) >= 0)
    th[joint[0::3]] = lo[joint[0::3]] - rng.uniform(0.05, 0.4, size=len(joint[0::3]))
    th[joint[1::3]] = hi[joint[1::3]] + rng.uniform(0.05, 0.4, size=len(joint[1::3]))
    th[joint[2::3]] = 0.5 * (lo[joint[2::3]] + hi[joint[2::3]])
    return th, lo, hi


def test_pose_barrier_residuals_and_jacobian(model):
    rng = np.random.default_rng(0)
    th, lo, hi = _pose_outside(model, rng)
    w = 0.37
    p = priors.pose_prior(th, lo, hi, w)
    viol = priors.limit_violation(th, lo, hi)
    assert np.count_nonzero(viol < 0) > 3 and np.count_nonzero(viol > 0) > 3
    assert np.all(viol[np.asarray(model.dof_bone) < 0] == 0)      # no limits on the globals
    assert p.energy == pytest.approx(float(p.r @ p.r), rel=1e-12)
    assert p.energy == pytest.approx(w * np.sum(viol ** 4), rel=1e-12)
    J = _fd(lambda t: priors.pose_prior(t, lo, hi, w).r, th)
    assert np.abs(J - np.diag(p.J)).max() <= 1e-6 * np.abs(p.J).max()
    assert np.allclose(p.g, p.J * p.r) and np.allclose(p.h, p.J ** 2)
    # the energy's own derivative is 2 g (E = r . r)
    dE = _fd(lambda t: np.array([priors.pose_prior(t, lo, hi, w).energy]), th)[0]
    assert np.allclose(dE, 2 * p.g, rtol=1e-6, atol=1e-9 * np.abs(p.g).max())


def test_pose_barrier_of_several_frames_weighs_each_frame(model):
    rng = np.random.default_rng(1)
    (a, lo, hi), (b, _, _) = _pose_outside(model, rng), _pose_outside(model, rng)
    one = [priors.pose_prior(t, lo, hi, w) for t, w in ((a, 0.2), (b, 3.0))]
    both = priors.pose_prior(np.stack([a, b]), lo, hi, np.array([0.2, 3.0]))
    assert both.energy == pytest.approx(one[0].energy + one[1].energy, rel=1e-12)
    assert np.array_equal(both.r, np.stack([one[0].r, one[1].r]))
    assert np.array_equal(both.J, np.stack([one[0].J, one[1].J]))


def test_shape_prior_residuals_and_jacobian():
    rng = np.random.default_rng(2)
    beta = np.array([1.07, 0.3, -0.2])
    w = 0.8
    p = priors.shape_prior(beta, w)
    assert p.energy == pytest.approx(w * ((1 - 1.07) ** 2 + 0.3 ** 2 + 0.2 ** 2), rel=1e-12)
    assert p.energy == pytest.approx(float(p.r @ p.r), rel=1e-12)
    J = _fd(lambda b: priors.shape_prior(b, w).r, beta)
    assert np.allclose(J, np.diag(p.J), atol=1e-8)
    assert np.allclose(p.g, p.J * p.r) and np.allclose(p.h, p.J ** 2)
    assert priors.shape_prior(np.array([1.0, 0.0, 0.0]), w).energy == 0.0
    # several subjects, one weight each
    betas = 1.0 + rng.normal(scale=0.1, size=(4, 3))
    ws = np.array([0.1, 1.0, 2.0, 5.0])
    many = priors.shape_prior(betas, ws)
    singles = [priors.shape_prior(b, x) for b, x in zip(betas, ws)]
    assert many.energy == pytest.approx(sum(s.energy for s in singles), rel=1e-12)
    assert np.allclose(many.g, np.stack([s.g for s in singles]))
    assert np.allclose(many.h, np.stack([s.h for s in singles]))


def test_skin_prior_residuals_and_jacobian():
    rng = np.random.default_rng(3)
    M, B = 6, 4
    mask = rng.random((M, B)) < 0.6
    mask[np.arange(M), rng.integers(0, B, M)] = True
    sup_m, sup_b = np.nonzero(mask)
    rows = sp.csr_matrix((np.ones(len(sup_m)), (sup_m, np.arange(len(sup_m)))),
                         shape=(M, len(sup_m)))
    a = rng.normal(scale=0.5, size=len(sup_m)) - 1.0
    w = 2.5
    r, J = priors.skin_prior(np.exp(a), rows, w)
    weights = np.zeros((M, B))
    weights[sup_m, sup_b] = np.exp(a)
    assert priors.skin_prior_energy(weights, w) == pytest.approx(float(r @ r), rel=1e-12)
    fd = _fd(lambda x: priors.skin_prior(np.exp(x), rows, w)[0], a)
    assert np.abs(fd - J.toarray()).max() <= 1e-6 * np.abs(fd).max()


def test_prior_weight_is_per_point_per_square_millimetre():
    assert priors.prior_weight(2.0, 500) == pytest.approx(2.0 * 500 * 1e-6)
    assert priors.MM2 == 1e-6


def test_collision_prior_residuals_and_jacobians(model):
    """Overlapping collision spheres (sample_pose's fist puts the thumb into the ring
    finger): residuals against the energy and the overlaps, the theta and beta Jacobians
    against finite differences of the residuals (the same active pairs)."""
    from handstudio.engine.data.synth import sample_pose
    from handstudio.engine.model.kinematics import pose_jacobians, posed_joints
    from handstudio.engine.model.spheres import collision_spheres

    sph = collision_spheres(model)
    th = sample_pose(model, np.random.default_rng(0), gesture="fist")
    beta = np.array([1.03])
    w = 0.7
    jac = pose_jacobians(model, th, beta, wrt=("theta", "beta"))
    c = priors.collision_prior(sph, jac.J, beta, w, jac.dJ_dtheta, jac.dJ_dbeta)
    assert len(c.pairs) > 3 and c.depth.max() > 5e-3
    assert c.energy == pytest.approx(float(c.r @ c.r), rel=1e-12)
    assert c.energy == pytest.approx(w * np.sum((c.depth / 1e-3) ** 2), rel=1e-12)
    np.testing.assert_allclose(c.depth, sph.penetrations(jac.J, beta)[c.pairs], rtol=1e-12)

    def res_theta(t):
        return priors.collision_prior(sph, posed_joints(model, t, beta), beta, w).r

    def res_beta(b):
        r = np.sqrt(w) / 1e-3 * sph.penetrations(posed_joints(model, th, b), b)
        return r[c.pairs]

    Jt = _fd(res_theta, th)
    assert np.abs(Jt - c.J).max() <= 1e-5 * np.abs(c.J).max()
    Jb = _fd(res_beta, beta)
    assert np.abs(Jb - c.Jb).max() <= 1e-5 * np.abs(c.Jb).max()
    # apart: no residuals, no energy
    open_hand = priors.collision_prior(sph, posed_joints(model, model.zero_pose(), beta), beta, w)
    assert open_hand.energy == 0.0 and len(open_hand.r) == 0


def test_a_fit_with_the_collision_prior_takes_touching_fingers_apart(model):
    """Data of a pose whose thumb is inside the ring finger (sample_pose's fist), fitted
    from that pose: without the prior the fit keeps the overlap the data show; with it
    (FitOptions.l_collision, through the fit's normal equations and its energy) the
    fitted pose's largest overlap falls to well under half, and the energy reports it."""
    from dataclasses import replace

    from handstudio.engine.data.frame import Frame
    from handstudio.engine.data.synth import sample_3d, sample_pose
    from handstudio.engine.fit.personalize import Personalizer
    from handstudio.engine.fit.subject import default_options
    from handstudio.engine.model.kinematics import posed_joints
    from handstudio.engine.model.spheres import collision_spheres

    rng = np.random.default_rng(0)
    th = sample_pose(model, rng, gesture="fist")
    o = sample_3d(model, th, 400, rng)
    frame = Frame(points=o["points"], normals=o["normals"], source="touching fingers")
    sph = collision_spheres(model)
    beta = model.default_beta()

    def overlap(opts):
        rep = Personalizer(model, opts).fit([frame], th, beta)
        st = rep.state
        return max(sph.penetrations(posed_joints(model, st.thetas[0], st.beta),
                                    st.beta).max(), 0.0), rep

    base = default_options(model)
    off, rep_off = overlap(base)
    on, rep_on = overlap(replace(base, l_collision=1.0))
    assert off > 5e-3, off
    assert on < 0.4 * off, (on, off)
    assert "collision" not in rep_off.terms and rep_on.terms["collision"] > 0
