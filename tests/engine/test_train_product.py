"""The joint LM's reduced product (engine.learn.reduced_system.frames_product): one compiled
pass per frame (engine.learn.reduced_kernels.frame_product) that equals forward_product,
schur_project and adjoint_into one after another, to the last bit, for every free set and
thread count."""
from dataclasses import replace

import numpy as np
import pytest

from handstudio.engine.data import synth
from handstudio.engine.data.frame import Frame
from handstudio.engine.fit.schedules import Stage
from handstudio.engine.fit.subject import default_options
from handstudio.engine.learn.reduced_kernels import schur_project
from handstudio.engine.learn.reduced_system import adjoint_into, forward_product, frame_px
from handstudio.engine.learn.trainer import Trainer, TrainOptions
from handstudio.engine.model.template import load_template


@pytest.fixture(scope="module")
def trainer():
    template = load_template()
    rng = np.random.default_rng(3)
    subjects, thetas = [], []
    for s in range(3):
        frames, th = [], []
        for f in range(2):
            t = synth.sample_pose(template, rng, gesture=("relaxed", "point", "pinch")[(s + f) % 3])
            d = synth.sample_3d(template, t, 150, rng)
            frames.append(Frame(d["points"], d["normals"]))
            th.append(t)
        subjects.append(frames)
        thetas.append(np.array(th))
    sched = (Stage(1, 1, "gm", ("theta", "beta", "model", "skin")),)
    opts = TrainOptions(K=3, fit=replace(default_options(template), schedule=sched),
                        schedule=sched, threads=2)
    tr = Trainer(template, subjects, opts)
    st = tr.initial_state(thetas=thetas)
    st.betas[:, 1:] = rng.normal(scale=0.3, size=st.betas[:, 1:].shape)
    st.V[1:] = rng.normal(scale=1e-3, size=st.V[1:].shape)
    return tr, st


def _three_calls(tr, lin, p):
    """frames_product as it was: per frame forward, projection and adjoint, in chunks."""
    lay = lin.layout
    out = np.zeros(lay.n)
    pV, pL, pw = lay.split(p)
    parts = []
    for c, (lo, hi) in enumerate(tr.pool.chunks(len(lin.frames))):
        o = out if c == 0 else np.zeros(lay.n)
        gV, gL, gw = lay.model_views(o)
        for i in range(lo, hi):
            fr = lin.frames[i]
            y = forward_product(fr, pV, pL, frame_px(fr, p), pw, tr.skin)
            schur_project(y, fr["Ju"], lin.invs[i])
            gx = adjoint_into(fr, y, gV, gL, gw, lay.model_free, lay.skin_free, tr.skin)
            o[fr["th_slice"]] += gx[:lay.Df]
            o[fr["b_slice"]] += gx[lay.Df:]
        parts.append(o)
    for o in parts[1:]:
        out += o
    return out


@pytest.mark.parametrize("model,skin", [(True, False), (True, True), (False, True),
                                        (False, False)])
def test_the_one_pass_product_equals_the_three_calls_bit_for_bit(trainer, model, skin):
    tr, st = trainer
    lay = tr.layout(model=model, skin=skin)
    lin = tr.linearize(st, "gm", lay)
    tr.frame_sums(lin, 1e-2)
    rng = np.random.default_rng(5)
    for threads in (1, 2):
        tr.opt = replace(tr.opt, threads=threads)
        for _ in range(2):
            p = rng.normal(size=lay.n)
            got = tr.frames_product(lin, p)
            want = _three_calls(tr, lin, p)
            assert np.array_equal(got, want), float(np.abs(got - want).max())
