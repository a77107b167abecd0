"""Training (Algorithm 1): the matrix-free model Jacobian, the joint LM, checkpoints."""
import re
from dataclasses import replace

import numpy as np
import pytest

from handstudio.engine.core.cancel import Cancelled
from handstudio.engine.data.frame import Frame
from handstudio.engine.fit.energy import TermWeights, frame_terms
from handstudio.engine.fit.schedules import Stage
from handstudio.engine.fit.subject import default_options
from handstudio.engine.learn.reduced_system import adjoint_product, forward_product
from handstudio.engine.learn.trainer import (Trainer, TrainOptions, initial_model, load_checkpoint,
                                             save_checkpoint)
from handstudio.engine.learn.training import train_model
from handstudio.engine.model.kinematics import pose_jacobians, pose_vertices
from handstudio.engine.model.template import load_template
from handstudio.engine.surface.loop import surface_for


@pytest.fixture(scope="module")
def template():
    return load_template()


def _subjects(template, S=3, F=2, n=200, seed=0):
    """Visible-side samples of scaled, posed templates (a tiny dataset)."""
    surf = surface_for(template)
    rng = np.random.default_rng(seed)
    out = []
    for s in range(S):
        frames = []
        for f in range(F):
            th = template.zero_pose()
            th[0:3] = [np.pi + rng.normal(scale=0.2), rng.normal(scale=0.2), rng.normal(scale=0.3)]
            th[3:6] = [0, 0, 0.5]
            th[template.dof_names.index("index-mcp-flex")] = rng.uniform(0, 0.6)
            P = pose_vertices(template, th, np.array([0.95 + 0.05 * s]))
            fb, bb = surf.sample(P, 3 * n, int(rng.integers(1 << 30)))
            ev = surf.evaluate(fb, bb, P)
            vis = np.flatnonzero(np.einsum("ni,ni->n", ev.normals, ev.points) < 0)[:n]
            frames.append(Frame(ev.points[vis], ev.normals[vis]))
        out.append(frames)
    return out


def _options(template, K=2):
    sched = (Stage(1, 4, "cauchy", ("theta", "beta")), Stage(2, 4, "gm", ("theta", "beta", "model")))
    return TrainOptions(K=K, fit=replace(default_options(template), schedule=sched),
                        schedule=sched, pcg_iterations=15)


def test_model_jacobian_operator_matches_finite_differences(template):
    subjects = _subjects(template, S=1, F=1, n=150)
    opts = _options(template)
    opts = replace(opts, fit=replace(opts.fit, terms=TermWeights(kernel="l2", l_normal=2e-6)))
    tr = Trainer(template, subjects, opts)
    st = tr.initial_state("rigid")
    rng = np.random.default_rng(1)
    st.V[1] = rng.normal(scale=1e-3, size=st.V[1].shape)
    st.L[1] = rng.normal(scale=1e-3, size=st.L[1].shape)
    st.betas[0] = [1.02, 0.7]
    lin = tr.linearize(st, "l2")
    frames, lay = lin.frames, lin.layout
    fr = frames[0]
    pV = rng.normal(size=st.V.shape)
    pL = rng.normal(size=st.L.shape)
    px = np.zeros(lay.Df + lay.K)
    J = forward_product(fr, pV, pL, px, None, tr.skin)

    def resid(V, L):
        m = template.with_basis(V, L)
        d = tr.data[0]
        P = pose_vertices(m, st.thetas[0][0], st.betas[0])
        return frame_terms(tr.surf, P, st.faces[0][0], st.barys[0][0], d.points[0],
                           d.normals[0], d.rays[0], replace(opts.fit.terms, kernel="l2"),
                           use_normals=True).r

    h = 1e-7
    fd = (resid(st.V + h * pV, st.L + h * pL) - resid(st.V - h * pV, st.L - h * pL)) / (2 * h)
    assert np.abs(fd - J).max() <= 1e-5 * np.abs(J).max()
    # the adjoint is the transpose: <z, J p> = <J^T z, p>
    z = rng.normal(size=J.shape)
    gV, gL, gx, _ = adjoint_product(fr, z, template.n_bones, tr.skin)
    assert np.isclose(np.sum(z * J), np.sum(gV * pV) + np.sum(gL * pL), rtol=1e-9)


def _planted_population(template, coef, n=300, seed=0):
    """One frame per subject of a population made from a known K = 2 basis: subject s is the
    template plus coef[s] x D, D a planted offset (palm and fingers 8 % wider, along the
    template's z; at most 3.6 mm per unit), posed (global rotation, index flexion) and
    sampled all over its limit surface. Returns (subjects, D (M, 3))."""
    surf = surface_for(template)
    V0 = template.V[0]
    D = np.zeros_like(V0)
    D[:, 2] = 0.08 * (V0[:, 2] - V0[:, 2].mean())
    rng = np.random.default_rng(seed)
    subjects = []
    for c in coef:
        m = template.with_basis((V0 + c * D)[None], template.L[:1].copy())
        th = template.zero_pose()
        th[0:3] = [np.pi + rng.normal(scale=0.2), rng.normal(scale=0.2), rng.normal(scale=0.3)]
        th[3:6] = [0, 0, 0.5]
        th[template.dof_names.index("index-mcp-flex")] = rng.uniform(0, 0.6)
        P = pose_vertices(m, th, np.array([1.0]))
        ev = surf.evaluate(*surf.sample(P, n, int(rng.integers(1 << 30))), P)
        subjects.append([Frame(ev.points, ev.normals)])
    return subjects, D


def _angle_modulo_pose_deg(model, a, b) -> float:
    """The angle between two offsets of the model's rest vertices (M, 3) once what a pose
    change can do (the columns of dP/dtheta at the rest pose: the hand moved, turned, its
    joints bent) and a change of size (V_1) are projected out: the part of an offset the
    data can tell from pose and size."""
    J = np.asarray(pose_jacobians(model, model.zero_pose(), wrt=("theta",)).dP_dtheta)
    Q, _ = np.linalg.qr(np.column_stack([J.reshape(a.size, -1), model.V[0].ravel()]))
    a, b = (x.ravel() - Q @ (Q.T @ x.ravel()) for x in (a, b))
    return float(np.degrees(np.arccos(min(abs(a @ b) / np.linalg.norm(a) / np.linalg.norm(b), 1.0))))


def test_training_recovers_a_planted_shape_basis(template):
    """A population made from a known basis (the template and a planted offset D): the
    learned K = 2 model's offset V_2 spans D (angle modulo pose and size < 25 deg; measured
    14-17 deg with the shortened schedules, 90 deg for any offset unrelated to D) and the
    subjects' learned beta_2 follow their planted coefficients (|correlation| > 0.99)."""
    coef = np.linspace(-1.0, 1.0, 4)
    subjects, D = _planted_population(template, coef)
    model, state = train_model(template, subjects, _options(template), init="rigid")
    energies = [h["energy"] for h in state.history]
    assert energies[-1] < energies[0]
    assert model.meta["trained"] and model.K == 2
    assert np.all(np.isfinite(model.V)) and np.all(np.isfinite(model.L))
    angle = _angle_modulo_pose_deg(template, model.V[1], D)
    assert angle < 25.0, angle
    r = np.corrcoef(state.betas[:, 1], coef)[0, 1]
    assert abs(r) > 0.99, state.betas


def test_interrupted_training_resumes_from_its_checkpoint(template, tmp_path):
    subjects = _subjects(template, S=2, F=1, n=150)
    opts = _options(template)
    ck = tmp_path / "ck.npz"
    calls = {"n": 0}

    def cancel_after_first():
        return calls["n"] >= 1

    def progress(*a):
        calls["n"] += 1

    with pytest.raises(Cancelled):
        train_model(template, subjects, opts, init="rigid", checkpoint_path=ck,
                    progress=progress, cancel=cancel_after_first)
    assert ck.is_file()
    told = []
    resumed, st = train_model(template, subjects, opts, init="rigid", checkpoint_path=ck,
                              notice=told.append)
    assert resumed.meta["resumed"] is True
    # how many LocalOpts the checkpoint holds depends on where the cancel landed
    assert len(told) == 1 and re.match(rf"resuming from {re.escape(str(ck))}: [0-2] of 3 "
                                       r"LocalOpts done", told[0]), told
    straight, _ = train_model(template, subjects, opts, init="rigid")
    assert np.allclose(resumed.V, straight.V, atol=1e-9)


def test_checkpoint_round_trip(template, tmp_path):
    subjects = _subjects(template, S=2, F=1, n=100)
    tr = Trainer(template, subjects, _options(template))
    st = tr.initial_state("rigid")
    save_checkpoint(st, tmp_path / "c.npz", "abc")
    back = load_checkpoint(tmp_path / "c.npz", "abc")
    assert np.array_equal(back.betas, st.betas) and np.array_equal(back.faces[1][0], st.faces[1][0])
    assert load_checkpoint(tmp_path / "c.npz", "other") is None
    assert initial_model(template, 3).V[1:].any() == False  # noqa: E712


def test_joint_lm_weighs_the_shape_prior_as_the_energy_does(template):
    """The joint LM's shape prior weights (Trainer.shape_weights, used by Trainer.priors for
    the reduced system's gradient and curvature) are the prior the energy evaluates, subject
    by subject (a weight from the total point count was S times too stiff)."""
    subjects = _subjects(template, S=2, F=1, n=120)
    subjects[1] = [Frame(f.points[:60], f.normals[:60]) for f in subjects[1]]   # unequal
    tr = Trainer(template, subjects, _options(template, K=2))
    st = tr.initial_state(init="rigid")
    st.betas = st.betas + np.array([[0.03, 0.02], [-0.04, 0.01]])
    ls = tr.shape_weights()
    assert ls.shape == (4,) and ls[0] == pytest.approx(2 * ls[2])
    _, terms, _ = tr.energy(st, "l2")
    res = st.betas.copy()
    res[:, 0] -= 1.0
    assert float(np.sum(ls * res.ravel() ** 2)) == pytest.approx(terms["shape"], rel=1e-12)
