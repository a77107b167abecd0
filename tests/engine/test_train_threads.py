"""Training on worker threads (TrainOptions.threads): threaded results against serial ones
(reduced gradient, H products, a joint stage, the per-subject stages), deterministic for a
given thread count; the compiled stencil matrix against the sparse product."""
from dataclasses import replace

import numpy as np
import pytest

from handstudio.engine.data import synth
from handstudio.engine.data.frame import Frame
from handstudio.engine.fit.schedules import Stage
from handstudio.engine.fit.subject import default_options
from handstudio.engine.learn.executor import chunks
from handstudio.engine.learn.reduced_system import product, reduced_system
from handstudio.engine.learn.trainer import Trainer, TrainOptions, fingerprint
from tests.engine.train_reference import stencil_matrix_numpy
from handstudio.engine.model.template import load_template

FREE = ("theta", "beta", "model", "skin")


@pytest.fixture(scope="module")
def template():
    return load_template()


@pytest.fixture(scope="module")
def problem(template):
    """3 subjects x 3 frames of full 3D samples, K = 3, a perturbed start."""
    rng = np.random.default_rng(7)
    subjects, thetas = [], []
    for s in range(3):
        frames, th = [], []
        for f in range(3):
            t = synth.sample_pose(template, rng, gesture=("relaxed", "point", "pinch")[f])
            d = synth.sample_3d(template, t, 150, rng)
            frames.append(Frame(d["points"], d["normals"]))
            th.append(t)
        subjects.append(frames)
        thetas.append(np.array(th))
    sched = (Stage(1, 3, "gm", ("theta", "beta")), Stage(1, 3, "gm", FREE))
    opts = TrainOptions(K=3, fit=replace(default_options(template), schedule=sched),
                        schedule=sched, pcg_iterations=10, threads=1)
    tr = Trainer(template, subjects, opts)
    st = tr.initial_state(thetas=thetas)
    st.V[1] = rng.normal(scale=1e-3, size=st.V[1].shape)
    st.L[1] = rng.normal(scale=1e-3, size=st.L[1].shape)
    w = template.weights * np.exp(rng.normal(scale=0.2, size=template.weights.shape))
    st.weights = w / w.sum(axis=1, keepdims=True)
    return tr, st


def _with_threads(tr, n):
    tr.opt = replace(tr.opt, threads=n)
    return tr


def _system(tr, st, model=True, skin=True):
    """The joint LM's steps at mu = 1e-3: (linearisation, reduced system, the step)."""
    lin = tr.linearize(st, "gm", tr.layout(model=model, skin=skin))
    priors = tr.priors(st, lin.layout)
    system = reduced_system(lin, tr.frame_sums(lin, 1e-3), *priors, tr.skin)
    step = tr.joint_step(lin, 1e-3, priors, [1.0])
    return lin, system, step


def test_threaded_gradient_and_hessian_products_equal_the_serial_ones(problem):
    tr, st = problem
    rng = np.random.default_rng(5)
    lin1, s1, step1 = _system(_with_threads(tr, 1), st)
    lin2, s2, step2 = _system(_with_threads(tr, 2), st)
    lin2b, s2b, step2b = _system(_with_threads(tr, 2), st)
    lay = lin1.layout
    g1, g2 = s1.g, s2.g
    assert np.abs(g1).max() > 0
    assert np.abs(g2 - g1).max() <= 1e-12 * np.abs(g1).max()
    assert np.abs(s2.diag - s1.diag).max() <= 1e-12 * np.abs(s1.diag).max()
    assert np.array_equal(g2, s2b.g)                             # deterministic
    for _ in range(3):
        p = rng.normal(size=lay.n)
        _with_threads(tr, 1)
        h1 = product(lin1, s1, p, tr)
        _with_threads(tr, 2)
        h2, h2b = product(lin2, s2, p, tr), product(lin2b, s2b, p, tr)
        assert np.abs(h1).max() > 0
        assert np.abs(h2 - h1).max() <= 1e-12 * np.abs(h1).max()
        assert np.array_equal(h2, h2b)
    # the PCG step itself: deterministic per thread count, equal to the serial one to rounding
    x1, x2 = step1[0], step2[0]
    assert np.array_equal(x2, step2b[0])
    assert np.abs(x2 - x1).max() <= 1e-8 * np.abs(x1).max()
    assert abs(step2[2] - step1[2]) <= 1e-8 * abs(step1[2])


def test_threaded_joint_stage_matches_the_serial_one(problem):
    tr, st = problem
    stage = Stage(1, 3, "gm", FREE)
    E = {}
    for n in (1, 2, 2):
        out = _with_threads(tr, n).nonlinear(st.copy(), stage, None, None, 0, 3, "t")
        E.setdefault(n, []).append((tr.energy(out, "gm")[0], out.V.copy(), out.weights.copy()))
    E0 = tr.energy(st, "gm")[0]
    (e1, V1, w1), (e2, V2, w2), (e2b, V2b, w2b) = E[1][0], E[2][0], E[2][1]
    assert e1 < 0.9 * E0                          # the stage did work
    assert e2 == e2b and np.array_equal(V2, V2b) and np.array_equal(w2, w2b)
    assert abs(e2 - e1) <= 1e-8 * e1
    assert np.abs(V2 - V1).max() <= 1e-7 * np.abs(V1).max()


def test_threaded_subject_stage_energy_and_discrete_update_equal_the_serial_ones(problem):
    tr, st = problem
    stage = Stage(1, 3, "gm", ("theta", "beta"))
    outs = []
    for n in (1, 2):
        _with_threads(tr, n)
        s = st.copy()
        s = tr.nonlinear(s, stage, None, None, 0, 3, "t")
        changed = tr.discrete_update(s, "gm")
        outs.append((tr.energy(s, "gm"), s, changed))
    (E1, t1, d1), s1, c1 = outs[0]
    (E2, t2, d2), s2, c2 = outs[1]
    # independent subjects: the same numbers whatever the thread count
    assert E1 == E2 and t1 == t2 and c1 == c2
    assert all(np.array_equal(a, b) for a, b in zip(s1.thetas, s2.thetas))
    assert np.array_equal(s1.betas, s2.betas)
    assert all(np.array_equal(a, b) for fa, fb in zip(s1.faces, s2.faces) for a, b in zip(fa, fb))
    assert E1 < tr.energy(st, "gm")[0]


def test_thread_count_is_not_part_of_the_run_identity(problem, template):
    tr, st = problem
    a = replace(tr.opt, threads=1)
    b = replace(tr.opt, threads=2)
    assert repr(a) == repr(b) and a == b
    subjects = [[Frame(np.zeros((3, 3)) + s, np.tile([0.0, 0.0, -1.0], (3, 1)))] for s in range(2)]
    assert fingerprint(subjects, a) == fingerprint(subjects, b)
    assert _with_threads(tr, 3).n_threads == 3
    assert _with_threads(tr, 0).n_threads >= 1
    assert _with_threads(tr, 3).pool.chunks(10) == [(0, 3), (3, 6), (6, 10)]
    assert _with_threads(tr, 4).pool.chunks(2) == [(0, 1), (1, 2)]
    assert chunks(5, 1) == [(0, 5)] and chunks(0, 3) == [(0, 0)]


def test_compiled_stencil_rows_equal_the_sparse_product(problem):
    tr, st = problem
    stc = tr.surf.stencils(st.faces[1][2], st.barys[1][2])
    fr = tr.linearize(st, "gm", tr.layout()).frames[5]
    ref = stencil_matrix_numpy(tr.surf, stc).toarray()
    got = fr["C9"].toarray()
    assert got.shape == ref.shape and np.abs(ref).max() > 0
    assert np.allclose(got, ref, rtol=1e-12, atol=1e-14)
    # each point's three rows share one column pattern without duplicates
    C9 = fr["C9"]
    for r in range(0, C9.shape[0], 3):
        cols = [C9.indices[C9.indptr[r + t]:C9.indptr[r + t + 1]] for t in range(3)]
        assert len(set(cols[0])) == len(cols[0])
        assert np.array_equal(cols[0], cols[1]) and np.array_equal(cols[0], cols[2])
