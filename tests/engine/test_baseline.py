"""engine.learn.baseline: per-subject personalisation + PCA, eq. (25)-(26)."""
from __future__ import annotations

import numpy as np
import pytest

from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.learn.baseline import choose_k, pca_model, project_subjects, reconstruct
from handstudio.engine.model.hand_model import validate_model
from handstudio.engine.model.template import load_template

SIG = np.array([3.0, 2.0, 1.0, 0.5]) * 1e-3     # known standard deviations (m)


@pytest.fixture(scope="module")
def tmpl():
    return load_template("right")


def synthetic(tmpl, S=12, seed=0, sig=SIG):
    """Subjects built from the template mean and len(sig) known orthonormal directions with
    exactly the given sample standard deviations; returns (Vs, Ls, scales, dirs)."""
    rng = np.random.default_rng(seed)
    M, B = tmpl.n_vertices, tmpl.n_bones
    mean = np.concatenate([tmpl.V[0].ravel(), tmpl.L[0].ravel()])
    D = mean.size
    dirs, _ = np.linalg.qr(rng.normal(size=(D, len(sig))))
    dirs = dirs.T                                                  # (k, D) orthonormal
    Z = rng.normal(size=(S, len(sig)))
    Z -= Z.mean(axis=0)
    Zq, _ = np.linalg.qr(Z)                                         # orthonormal, zero-mean
    coef = Zq * sig * np.sqrt(S - 1)                                # sample std = sig exactly
    P = mean + coef @ dirs
    scales = rng.uniform(0.8, 1.25, size=S)
    X = P * scales[:, None]
    return X[:, :3 * M].reshape(S, M, 3), X[:, 3 * M:].reshape(S, B, 3), scales, dirs


def test_variance_rule_picks_known_k(tmpl):
    Vs, Ls, scales, dirs = synthetic(tmpl)
    model, info = pca_model(tmpl, Vs, Ls, scales)
    var = SIG ** 2
    assert np.allclose(info.variance_fraction, var / var.sum(), atol=1e-9)
    assert info.variance_fraction.sum() == pytest.approx(1.0, abs=1e-12)
    # 9/14.25 = 0.63 < 0.9 <= 13/14.25 = 0.912: mean + 2 directions
    assert info.K == 3 and model.K == 3
    assert info.explained == pytest.approx(13 / 14.25)
    assert pca_model(tmpl, Vs, Ls, scales, variance=0.95)[1].K == 4      # 14/14.25 = 0.98
    assert pca_model(tmpl, Vs, Ls, scales, variance=0.6)[1].K == 2
    assert np.allclose(info.sigma, SIG, rtol=1e-9)
    # recovered directions are the true ones up to sign
    assert np.allclose(np.abs(np.sum(info.directions * dirs, axis=1)), 1.0, atol=1e-9)
    # the mean is the template (the synthetic coefficients have zero mean)
    assert np.allclose(model.V[0], tmpl.V[0], atol=1e-12)
    assert np.allclose(model.L[0], tmpl.L[0], atol=1e-12)
    # offsets scaled to one standard deviation
    norms = np.sqrt(np.sum(model.V[1:] ** 2, axis=(1, 2)) + np.sum(model.L[1:] ** 2, axis=(1, 2)))
    assert np.allclose(norms, SIG[:2], rtol=1e-9)
    validate_model(model)
    assert model.meta["kind"] == "pca-baseline"
    assert np.array_equal(model.weights, tmpl.weights) and model.faces is tmpl.faces


def test_choose_k_counts_the_mean():
    assert choose_k([0.5, 0.3, 0.15, 0.05]) == 4       # 0.5 + 0.3 + 0.15 = 0.95 >= 0.9
    assert choose_k([0.95, 0.05]) == 2
    assert choose_k([0.9, 0.1]) == 2                   # exactly 90 % is enough
    assert choose_k([0.5, 0.3, 0.15, 0.05], variance=1.0) == 5
    assert choose_k([]) == 1
    with pytest.raises(HandStudioError):
        choose_k([1.0], variance=0.0)


def test_all_components_reconstruct_exactly(tmpl):
    rng = np.random.default_rng(1)
    S = 8
    Vs = tmpl.V[0] * rng.uniform(0.8, 1.2, (S, 1, 1)) + rng.normal(scale=2e-3, size=(S, tmpl.n_vertices, 3))
    Ls = tmpl.L[0] + rng.normal(scale=2e-3, size=(S, tmpl.n_bones, 3))
    scales = rng.uniform(0.8, 1.2, S)
    model, info = pca_model(tmpl, Vs, Ls, scales, K=S)       # mean + S - 1 directions
    assert len(info.sigma) == S - 1 and model.K == S
    assert info.variance_fraction.sum() == pytest.approx(1.0, abs=1e-12)
    assert info.cumulative[-1] == pytest.approx(1.0) and info.cumulative[0] == 0.0
    betas = project_subjects(model, Vs, Ls, scales)
    assert np.array_equal(betas[:, 0], scales)
    V, L = reconstruct(model, betas)
    assert np.abs(V - Vs).max() < 1e-12 and np.abs(L - Ls).max() < 1e-12
    # the offset coefficients of training subjects have unit sample variance and zero mean
    b = betas[:, 1:] / scales[:, None]
    assert np.allclose(b.mean(axis=0), 0, atol=1e-9)
    assert np.allclose(b.std(axis=0, ddof=1), 1, atol=1e-9)
    # fitting beta_1 too recovers the scales
    assert np.allclose(project_subjects(model, Vs, Ls)[:, 0], scales, rtol=1e-9)
    # fewer components: a strictly worse, but still best-in-span, reconstruction
    m3, _ = pca_model(tmpl, Vs, Ls, scales, K=3)
    V3, L3 = reconstruct(m3, project_subjects(m3, Vs, Ls, scales))
    err3 = np.sum((V3 - Vs) ** 2) + np.sum((L3 - Ls) ** 2)
    assert err3 > 1e-8
    m2, _ = pca_model(tmpl, Vs, Ls, scales, K=2)
    V2, L2 = reconstruct(m2, project_subjects(m2, Vs, Ls, scales))
    assert np.sum((V2 - Vs) ** 2) + np.sum((L2 - Ls) ** 2) > err3


def test_scale_is_divided_out(tmpl):
    """The same shape at two sizes is one point in the normalised space: no variance."""
    Vs = np.stack([tmpl.V[0], 1.3 * tmpl.V[0]])
    Ls = np.stack([tmpl.L[0], 1.3 * tmpl.L[0]])
    model, info = pca_model(tmpl, Vs, Ls, [1.0, 1.3])
    assert info.K == 1 and len(info.sigma) == 0
    assert np.allclose(model.V[0], tmpl.V[0])
    assert np.allclose(project_subjects(model, Vs, Ls)[:, 0], [1.0, 1.3])


def test_bad_input_raises(tmpl):
    Vs, Ls, scales, _ = synthetic(tmpl, S=6)
    with pytest.raises(HandStudioError):
        pca_model(tmpl, Vs, Ls, scales, K=6)              # only 4 directions
    with pytest.raises(HandStudioError):
        pca_model(tmpl, Vs, Ls[:5], scales)
    with pytest.raises(HandStudioError):
        pca_model(tmpl, Vs, Ls, -scales)
    with pytest.raises(HandStudioError):
        pca_model(tmpl, Vs[:, :10], Ls, scales)
    bad = Vs.copy()
    bad[0, 0, 0] = np.nan
    with pytest.raises(HandStudioError):
        pca_model(tmpl, bad, Ls, scales)
    model, _ = pca_model(tmpl, Vs, Ls, scales)
    with pytest.raises(HandStudioError):
        project_subjects(model, Vs, Ls, scales[:2])
    with pytest.raises(HandStudioError):
        reconstruct(model, np.ones((2, model.K + 1)))
