"""The fitting energy's Jacobians (finite differences) and the personalisation solver."""
import numpy as np
import pytest

from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.fit.energy import TermWeights, frame_terms, ray_matrices
from handstudio.engine.fit.personalize import FitOptions, Personalizer
from handstudio.engine.fit.schedules import Stage
from handstudio.engine.fit.robust import rho, rho_prime
from handstudio.engine.model.kinematics import pose_jacobians, pose_vertices
from handstudio.engine.model.template import load_template
from handstudio.engine.surface.loop import surface_for


@pytest.fixture(scope="module")
def model():
    return load_template()


def _pose(model):
    th = np.zeros(model.n_dofs)
    th[0:3] = [0.3, -0.2, 0.1]
    th[3:6] = [0.01, -0.02, 0.5]
    th[[14, 15, 18, 22, 23, 9]] = [0.6, 0.5, 0.3, 0.8, 0.9, 0.3]
    return th


def _frame(model, th, beta, n=600, seed=1):
    surf = surface_for(model)
    P = pose_vertices(model, th, beta)
    f, b = surf.sample(P, n, seed)
    ev = surf.evaluate(f, b, P)
    return surf, ev.points, ev.normals, f, b


@pytest.mark.parametrize("kernel", ["l2", "cauchy", "gm"])
def test_robust_kernel_derivative(kernel):
    s = np.linspace(0, 4e-4, 50)
    h = 1e-10
    fd = (rho(s + h, kernel, 0.005) - rho(s - h + 2 * h * (s == 0), kernel, 0.005)) / (2 * h)
    fd[0] = (rho(s[0] + h, kernel, 0.005) - rho(s[0], kernel, 0.005)) / h
    assert np.allclose(fd, rho_prime(s, kernel, 0.005), rtol=1e-4, atol=1e-8)


@pytest.mark.parametrize("camera", [False, True])
def test_frame_term_jacobians_match_finite_differences(model, camera):
    """Unweighted (l2) residuals r = [M (x - S); sqrt(l_n) (1 - n.S_perp)]: d/du, d/dtheta, d/dbeta."""
    th = _pose(model)
    beta = np.array([1.03])
    surf, pts, nrm, f, b = _frame(model, th, beta, n=200)
    rng = np.random.default_rng(2)
    pts = pts + rng.normal(scale=0.002, size=pts.shape)      # points off the surface
    nrm = nrm + rng.normal(scale=0.2, size=nrm.shape)
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    b = 0.05 + 0.9 * b * 0.9                                  # keep u inside its face
    tw = TermWeights(kernel="l2", l_normal=3e-6, zeta=0.4 if camera else 1.0)
    Mn = ray_matrices(pts, camera, tw.zeta)
    jac = pose_jacobians(model, th, beta, wrt=("theta", "beta"))
    dP = np.concatenate([jac.dP_dtheta, jac.dP_dbeta], axis=2)
    t = frame_terms(surf, jac.P, f, b, pts, nrm, Mn, tw, dP_dx=dP)
    assert t.r.shape == (200, 4)

    def resid(th_, beta_, b_):
        P = pose_vertices(model, th_, beta_)
        return frame_terms(surf, P, f, b_, pts, nrm, Mn, tw).r

    h = 1e-6
    for d in range(2):
        e = np.zeros(2); e[d] = h
        fd = (resid(th, beta, b + e) - resid(th, beta, b - e)) / (2 * h)
        assert np.abs(fd - t.Ju[:, :, d]).max() <= 1e-5 * np.abs(t.Ju[:, :, d]).max()
    for x in [0, 2, 4, 9, 14, 15, 22]:
        e = np.zeros(model.n_dofs); e[x] = h
        fd = (resid(th + e, beta, b) - resid(th - e, beta, b)) / (2 * h)
        an = t.Jx[:, :, x]
        assert np.abs(fd - an).max() <= 1e-5 * max(np.abs(an).max(), 1e-12), x
    e = np.array([h])
    fd = (resid(th, beta + e, b) - resid(th, beta - e, b)) / (2 * h)
    assert np.abs(fd - t.Jx[:, :, -1]).max() <= 1e-5 * np.abs(t.Jx[:, :, -1]).max()
    # energies: the l2 energy of a point is |r|^2
    assert np.allclose(t.energy, (t.r ** 2).sum(1))


def test_irls_weighting_gives_the_robust_gradient(model):
    th = _pose(model)
    surf, pts, nrm, f, b = _frame(model, th, np.ones(1), n=100)
    pts = pts + np.random.default_rng(3).normal(scale=0.01, size=pts.shape)
    tw = TermWeights(kernel="cauchy", l_normal=0.0)
    Mn = ray_matrices(pts, False, 1.0)
    jac = pose_jacobians(model, th, np.ones(1), wrt=("theta",))
    t = frame_terms(surf, jac.P, f, b, pts, None, Mn, tw, dP_dx=jac.dP_dtheta)
    grad = 2 * np.einsum("nrx,nr->x", t.Jx, t.r)
    h = 1e-6
    for x in [0, 4, 14]:
        e = np.zeros(model.n_dofs); e[x] = h
        Ep = frame_terms(surf, pose_vertices(model, th + e, np.ones(1)), f, b, pts, None, Mn, tw).energy.sum()
        Em = frame_terms(surf, pose_vertices(model, th - e, np.ones(1)), f, b, pts, None, Mn, tw).energy.sum()
        assert abs((Ep - Em) / (2 * h) - grad[x]) <= 1e-5 * abs(grad[x]) + 1e-12


def test_fit_recovers_pose_and_shape_from_a_rough_start(model):
    th = _pose(model)
    beta = np.array([1.05])
    _, pts, nrm, _, _ = _frame(model, th, beta, n=800)
    th0 = th.copy()
    th0[6:] = 0.0
    th0[0:3] += 0.1
    th0[3:6] += 0.01
    pz = Personalizer(model, FitOptions(fixed_dofs=(6, 7)))
    seen, steps = [], []

    def progress(i, n, info):
        seen.append(info["energy"])
        steps.append((i, n, info["iteration"], info["stage"]))

    rep = pz.fit([(pts, nrm, False)], th0, progress=progress)
    d = rep.distances[0]
    assert np.sqrt(np.mean(d ** 2)) < 1e-5          # < 0.01 mm
    assert abs(rep.state.beta[0] - 1.05) < 1e-3
    assert np.abs(rep.state.thetas[0] - th).max() < 1e-2
    assert seen and all(np.diff(seen) <= 1e-18)    # energy never increases within a stage
    # the steps count over the whole schedule (each LocalOpt goes on from the last), and the
    # info's iteration is the step; the history holds every accepted step
    total = sum(s.repeats * s.iterations for s in pz.opt.schedule)
    assert [i for i, _, _, _ in steps] == sorted({i for i, _, _, _ in steps})
    assert all(i == it and n == total for i, n, it, _ in steps)
    assert len({stage for *_, stage in steps}) > 1 and steps[-1][0] <= rep.iterations
    assert [h[0] for h in rep.history[1:]] == [i for i, _, _, _ in steps]


def test_fit_can_be_cancelled_and_returns_a_state(model):
    th = _pose(model)
    _, pts, nrm, _, _ = _frame(model, th, np.ones(1), n=300)
    pz = Personalizer(model)
    calls = []

    def cancel():
        calls.append(1)
        return len(calls) > 3

    seen = []
    rep = pz.fit([(pts, nrm, False)], np.zeros(model.n_dofs) + np.r_[np.zeros(5), 0.5, np.zeros(model.n_dofs - 6)],
                 cancel=cancel, progress=lambda i, n, info: seen.append(info["energy"]))
    assert rep.reason == "cancelled"
    assert np.all(np.isfinite(rep.state.thetas))
    # cancelled inside the first LocalOpt: the fit keeps its newest accepted iterate, not
    # the LocalOpt's start
    assert seen and rep.iterations >= len(seen)
    assert rep.energy == pytest.approx(seen[-1], rel=1e-9)
    assert rep.energy < rep.history[0][1]


def test_a_token_set_at_a_known_iteration_stops_the_fit_there(model):
    """Cancellation by step, not by time: the token is set when the third accepted
    iteration is reported; the fit checks it before the next one, so it returns that
    iterate, cancelled, after exactly three iterations, however fast the machine is."""
    from handstudio.engine.core.cancel import CancelToken

    th = _pose(model)
    _, pts, nrm, _, _ = _frame(model, th, np.ones(1), n=300)
    token, seen = CancelToken(), []

    def progress(i, n, info):
        seen.append((info["iteration"], info["energy"]))
        if len(seen) == 3:
            token.cancel()

    start = np.zeros(model.n_dofs)
    start[5] = 0.5
    rep = Personalizer(model).fit([(pts, nrm, False)], start, cancel=token, progress=progress)
    assert rep.reason == "cancelled" and len(seen) == 3
    assert rep.iterations == seen[-1][0]
    assert rep.energy == pytest.approx(seen[-1][1], rel=1e-9)


def test_bad_frames_are_refused(model):
    pz = Personalizer(model)
    with pytest.raises(HandStudioError):
        pz.fit([(np.zeros((0, 3)), None, False)], model.zero_pose())
    bad = np.ones((10, 3)); bad[3, 1] = np.nan
    with pytest.raises(HandStudioError):
        pz.fit([(bad, None, False)], model.zero_pose())
    with pytest.raises(HandStudioError):
        pz.fit([(np.ones((10, 3)), None, False)], np.zeros(3))


def test_the_kernels_see_one_argument_type_whoever_made_the_frame(model):
    """A frame's points and normals reach the compiled kernels read-only whether the frame's
    arrays are (a file reader's) or not (the window's): the same results and no second
    compiled signature beside the one the first-run warm-up compiles (a writable variant
    made the window's first fit compile four kernels again)."""
    from handstudio.engine.fit.data_term_kernels import terms_kernel

    th = _pose(model)
    surf, pts, nrm, f, b = _frame(model, th, np.array([1.0]), n=100)
    tw = TermWeights(kernel="cauchy", l_normal=3e-6, zeta=0.5)
    Mn = ray_matrices(pts, True, tw.zeta)
    P = pose_vertices(model, th, np.array([1.0]))
    writable = frame_terms(surf, P, f, b, pts.copy(), nrm.copy(), Mn, tw)
    ro_pts, ro_nrm = pts.copy(), nrm.copy()
    ro_pts.setflags(write=False)
    ro_nrm.setflags(write=False)
    ro = frame_terms(surf, P, f, b, ro_pts, ro_nrm, Mn, tw)
    assert np.array_equal(writable.energy, ro.energy)
    for sig in terms_kernel.signatures:                    # points, normals: args 12, 13
        assert not sig[12].mutable and not sig[13].mutable, sig[12:14]
