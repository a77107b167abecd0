"""Learning the skin weights (the paper's last stage, Algorithm 1's LocalOpt(4, {})):
log-parameterised weights on the template's support, the skin prior (docs/method.md 3.1.5), their
Jacobian in the joint LM, checkpoints, and a subject made with perturbed weights."""
from dataclasses import replace

import numpy as np
import pytest

from handstudio.engine.data import synth
from handstudio.engine.data.frame import Frame
from handstudio.engine.fit.energy import TermWeights, frame_terms
from handstudio.engine.fit.schedules import Stage
from handstudio.engine.fit.subject import default_options
from handstudio.engine.learn.reduced_system import adjoint_product, forward_product, project_out_u
from handstudio.engine.learn.trainer import Trainer, TrainOptions, load_checkpoint, save_checkpoint
from handstudio.engine.learn.training import train_model
from tests.engine.train_reference import adjoint_numpy, forward_numpy
from handstudio.engine.fit.schedules import ALGORITHM_1
from handstudio.engine.model.kinematics import pose_vertices
from handstudio.engine.model.template import load_template


@pytest.fixture(scope="module")
def template():
    return load_template()


def _perturbed_weights(template, scale=0.6, seed=3):
    """Template weights times exp(N(0, scale)) on their support, rows renormalised."""
    rng = np.random.default_rng(seed)
    w = template.weights * np.exp(rng.normal(scale=scale, size=template.weights.shape))
    return w / w.sum(axis=1, keepdims=True)


def _dataset(model, S=2, F=3, n=300, seed=0):
    """Full 3D samples (engine.data.synth.sample_3d) of `model` in random plausible poses;
    returns (subjects, true thetas)."""
    rng = np.random.default_rng(seed)
    subjects, thetas = [], []
    for s in range(S):
        frames, th = [], []
        for f in range(F):
            gesture = ("relaxed", "point", "pinch", "fist")[(s + f) % 4]
            t = synth.sample_pose(model, rng, gesture=gesture)
            d = synth.sample_3d(model, t, n, rng)
            frames.append(Frame(d["points"], d["normals"]))
            th.append(t)
        subjects.append(frames)
        thetas.append(np.array(th))
    return subjects, thetas


def _options(template, sched, K=1, **kw):
    return TrainOptions(K=K, fit=replace(default_options(template), schedule=sched),
                        schedule=sched, pcg_iterations=kw.pop("pcg", 15), **kw)


def test_algorithm_1_frees_the_skin_weights_in_its_last_stage():
    assert "skin" in ALGORITHM_1[-1].free and "model" in ALGORITHM_1[-1].free
    assert all("skin" not in s.free for s in ALGORITHM_1[:-1])


def test_skin_jacobian_matches_finite_differences(template):
    subjects, thetas = _dataset(template, S=1, F=1, n=150)
    sched = (Stage(1, 2, "gm", ("theta", "beta", "model", "skin")),)
    opts = _options(template, sched, K=2)
    opts = replace(opts, fit=replace(opts.fit, terms=TermWeights(kernel="l2", l_normal=2e-6)))
    tr = Trainer(template, subjects, opts)
    st = tr.initial_state(thetas=thetas)
    rng = np.random.default_rng(1)
    st.V[1] = rng.normal(scale=1e-3, size=st.V[1].shape)
    st.betas[0] = [1.02, 0.7]
    st.weights = _perturbed_weights(template, 0.3, 5)
    lay = tr.layout(model=True, skin=True)
    assert lay.nw == int((template.weights > 0).sum()) and lay.n == lay.o_w + lay.nw
    frames = tr.linearize(st, "l2", lay).frames
    fr = frames[0]
    pw = rng.normal(size=lay.nw)
    px = np.zeros(lay.Df + lay.K)
    J = forward_product(fr, None, None, px, pw, tr.skin)
    sm, sb = tr.skin.m, tr.skin.b
    a0 = np.log(st.weights[sm, sb])

    def resid(a):
        w = np.zeros_like(st.weights)
        w[sm, sb] = np.exp(a)
        m = template.with_basis(st.V, st.L, weights=w)
        d = tr.data[0]
        P = pose_vertices(m, st.thetas[0][0], st.betas[0])
        return frame_terms(tr.surf, P, st.faces[0][0], st.barys[0][0], d.points[0],
                           d.normals[0], d.rays[0], replace(opts.fit.terms, kernel="l2"),
                           use_normals=True).r

    h = 1e-6
    fd = (resid(a0 + h * pw) - resid(a0 - h * pw)) / (2 * h)
    assert np.abs(J).max() > 1e-4
    assert np.abs(fd - J).max() <= 1e-5 * np.abs(J).max()
    # the adjoint is the transpose, model and skin parts together
    z = rng.normal(size=J.shape)
    pV = rng.normal(size=st.V.shape)
    pL = rng.normal(size=st.L.shape)
    Jall = forward_product(fr, pV, pL, px, pw, tr.skin)
    gV, gL, gx, gw = adjoint_product(fr, z, template.n_bones, tr.skin, model=True, skin_free=True)
    assert np.isclose(np.sum(z * Jall), np.sum(gV * pV) + np.sum(gL * pL) + np.sum(gw * pw),
                      rtol=1e-9)
    # the pose and shape columns (frame_terms' own J_x) against finite differences
    px = rng.normal(size=lay.Df + lay.K)
    Jx = forward_product(fr, None, None, px, None, tr.skin)

    def resid_x(q):
        th = st.thetas[0][0].copy()
        th[tr.free] += q[:lay.Df]
        m = template.with_basis(st.V, st.L, weights=st.weights)
        d = tr.data[0]
        P = pose_vertices(m, th, st.betas[0] + q[lay.Df:])
        return frame_terms(tr.surf, P, st.faces[0][0], st.barys[0][0], d.points[0],
                           d.normals[0], d.rays[0], replace(opts.fit.terms, kernel="l2"),
                           use_normals=True).r

    fd = (resid_x(h * px) - resid_x(-h * px)) / (2 * h)
    assert np.abs(fd - Jx).max() <= 1e-5 * np.abs(Jx).max()
    # the skin prior's residuals and Jacobian: r_m = sqrt(w) (sum_b exp(a_bm) - 1)
    rs, Js = tr.skin_jacobian(st)
    assert np.isclose(np.sum(rs ** 2), tr.skin_energy(st), rtol=1e-12)

    def prior(a):
        return np.sqrt(tr.skin.weight) * (tr.skin.rows @ np.exp(a) - 1.0)

    fd = (prior(a0 + h * pw) - prior(a0 - h * pw)) / (2 * h)
    assert np.allclose(Js @ pw, fd, rtol=1e-7, atol=1e-9 * np.abs(fd).max())


def test_training_with_free_skin_weights_lowers_the_energy_and_keeps_them_valid(template):
    w_true = _perturbed_weights(template)
    subjects, thetas = _dataset(template.with_basis(template.V, template.L, weights=w_true),
                                S=2, F=2, n=250)
    sched = (Stage(1, 3, "gm", ("theta", "beta")),
             Stage(2, 4, "gm", ("theta", "beta", "model", "skin")))     # all of Upsilon free
    tr = Trainer(template, subjects, _options(template, sched, K=2))
    st = tr.initial_state(thetas=thetas)
    E0 = tr.energy(st, "gm")[0]
    st = tr.run(st)
    E1, terms, _ = tr.energy(st, "gm")
    assert E1 < 0.8 * E0
    assert [h["energy"] for h in st.history][-1] < st.history[0]["energy"]
    w = st.weights
    sup = template.weights > 0
    assert np.all(w[sup] > 0) and np.all(w[~sup] == 0)           # positive, same support
    assert np.abs(w - template.weights).max() > 1e-3              # they did move
    assert np.abs(w.sum(axis=1) - 1).max() < 0.05                 # rows near sum 1
    assert terms["skin"] < 0.05 * E1                               # the prior holds the sums
    assert np.abs(st.V[1]).max() > 1e-6                            # the offsets moved too
    assert "model and skin weights free" in st.history[-1]["name"]


def test_a_subject_with_perturbed_skin_weights_is_fitted_better_after_learning_them(template):
    """Data rendered from the template with perturbed weights: the same schedule with the
    weights free ends nearer the data and nearer the true weights than with them fixed."""
    w_true = _perturbed_weights(template)
    truth = template.with_basis(template.V, template.L, weights=w_true)
    subjects, thetas = _dataset(truth, S=2, F=3, n=300, seed=4)
    fixed = (Stage(1, 3, "gm", ("theta", "beta")), Stage(2, 6, "gm", ("theta", "beta")))
    free = (fixed[0], Stage(2, 6, "gm", ("theta", "beta", "skin")))
    init = thetas_init(thetas)
    m_fixed, _ = train_model(template, subjects, _options(template, fixed), init=init)
    m_free, _ = train_model(template, subjects, _options(template, free), init=init)
    e_fixed = m_fixed.meta["train_error"]["rmse_mm"]
    e_free = m_free.meta["train_error"]["rmse_mm"]
    assert e_free < 0.8 * e_fixed, (e_free, e_fixed)                 # measured 0.15 vs 0.23 mm
    err_tpl = np.abs(template.weights - w_true).sum()
    err_learned = np.abs(m_free.weights - w_true).sum()
    assert err_learned < 0.95 * err_tpl, (err_learned, err_tpl)
    # held-out poses: the learned weights pose the mesh nearer the truth than the template's
    rng = np.random.default_rng(11)
    d_tpl, d_learned = [], []
    for _ in range(6):
        th = synth.sample_pose(truth, rng)
        P = pose_vertices(truth, th)
        d_tpl.append(np.linalg.norm(pose_vertices(template, th) - P, axis=1).mean())
        d_learned.append(np.linalg.norm(pose_vertices(m_free, th) - P, axis=1).mean())
    assert np.mean(d_learned) < 0.8 * np.mean(d_tpl), (d_learned, d_tpl)  # 0.36 vs 0.54 mm
    assert m_free.meta["skin_learned"] is True and m_fixed.meta["skin_learned"] is False
    assert m_free.meta["skin_training"]["n_free"] == int((template.weights > 0).sum())
    assert np.array_equal(m_fixed.weights, template.weights)


def thetas_init(thetas):
    """train_model's init: a list of (F_s, D) pose arrays."""
    return [np.asarray(t) for t in thetas]


def test_skin_weights_survive_checkpoint_and_model_file(template, tmp_path):
    from handstudio.engine.model.hand_model import load_model, save_model

    subjects, thetas = _dataset(template, S=1, F=1, n=100)
    sched = (Stage(1, 2, "gm", ("theta", "beta", "skin")),)
    tr = Trainer(template, subjects, _options(template, sched))
    st = tr.initial_state(thetas=thetas)
    st.weights = _perturbed_weights(template, 0.2, 9)
    save_checkpoint(st, tmp_path / "c.npz", "fp")
    back = load_checkpoint(tmp_path / "c.npz", "fp")
    assert np.array_equal(back.weights, st.weights)
    m = tr.model_of(back)
    save_model(m, tmp_path / "m.npz")
    assert np.array_equal(load_model(tmp_path / "m.npz").weights, st.weights)


def test_dilated_support_adds_the_neighbours_bones(template):
    subjects, _ = _dataset(template, S=1, F=1, n=100)
    sched = (Stage(1, 2, "gm", ("theta", "beta", "skin")),)
    t0 = Trainer(template, subjects, _options(template, sched))
    t1 = Trainer(template, subjects, _options(template, sched, skin_dilate=1))
    assert t1.skin.n > t0.skin.n
    assert np.allclose(t1.skin.w0.sum(axis=1), 1.0)
    assert np.all(t1.skin.alpha(t1.skin.w0) > 0)


def test_interrupted_skin_training_resumes_to_the_same_weights(template, tmp_path):
    from handstudio.engine.core.cancel import Cancelled

    subjects, thetas = _dataset(template.with_basis(template.V, template.L,
                                                    weights=_perturbed_weights(template)),
                                S=1, F=2, n=200, seed=7)
    sched = (Stage(1, 2, "gm", ("theta", "beta")), Stage(2, 3, "gm", ("theta", "beta", "skin")))
    opts = _options(template, sched)
    ck = tmp_path / "ck.npz"
    seen = {"n": 0}

    def progress(step, total, info):
        if "skin" in info["stage"]:
            seen["n"] += 1

    with pytest.raises(Cancelled):     # cancelled inside the skin stage's first LocalOpt
        train_model(template, subjects, opts, init=thetas_init(thetas), checkpoint_path=ck,
                    progress=progress, cancel=lambda: seen["n"] >= 1)
    resumed, _ = train_model(template, subjects, opts, init=thetas_init(thetas),
                             checkpoint_path=ck)
    straight, _ = train_model(template, subjects, opts, init=thetas_init(thetas))
    assert resumed.meta["resumed"] is True
    assert np.abs(straight.weights - template.weights).max() > 1e-4
    assert np.allclose(resumed.weights, straight.weights, atol=1e-9)


def test_compiled_frame_products_match_the_array_code(template):
    """engine.learn.reduced_kernels (forward, adjoint, Schur projection) against the numpy version."""
    subjects, thetas = _dataset(template, S=1, F=1, n=120, seed=2)
    sched = (Stage(1, 2, "gm", ("theta", "beta", "model", "skin")),)
    tr = Trainer(template, subjects, _options(template, sched, K=3))
    st = tr.initial_state(thetas=thetas)
    st.betas[0] = [1.01, 0.3, -0.2]
    st.weights = _perturbed_weights(template, 0.3, 1)
    rng = np.random.default_rng(4)
    for model, skin in ((True, True), (True, False), (False, True), (False, False)):
        lay = tr.layout(model=model, skin=skin)
        fr = tr.linearize(st, "gm", lay).frames[0]
        pV = rng.normal(size=st.V.shape) if model else None
        pL = rng.normal(size=st.L.shape) if model else None
        pw = rng.normal(size=tr.skin.n) if skin else None
        px = rng.normal(size=lay.Df + lay.K)
        y = forward_product(fr, pV, pL, px, pw, tr.skin)
        y0 = forward_numpy(fr, pV, pL, px, pw, tr.skin)
        assert np.allclose(y, y0, rtol=1e-10, atol=1e-12 * np.abs(y0).max())
        z = rng.normal(size=y.shape)
        for a, b in zip(adjoint_product(fr, z, template.n_bones, tr.skin, model, skin),
                        adjoint_numpy(fr, z, tr.skin, model, skin)):
            assert (a is None) == (b is None)
            if a is not None:
                assert np.allclose(a, b, rtol=1e-10, atol=1e-12 * np.abs(b).max())
    from handstudio.engine.fit.personalize import damped_inverse
    from handstudio.engine.learn.reduced_kernels import schur_project

    inv = np.ascontiguousarray(damped_inverse(fr["blocks"]["Huu"], 1e-2)[0])
    ref = project_out_u(fr, z, inv)
    schur_project(z, fr["Ju"], inv)
    assert np.allclose(z, ref, rtol=1e-12, atol=1e-14)
