"""engine.evaluate.figures: the paper's Fig. 3, 4, 6, 7 as PNG files."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.evaluate import figures as ef
from handstudio.engine.model.template import load_template

ROOT = Path(__file__).resolve().parents[2]


def _png_facts(path):
    from PIL import Image
    assert path.is_file() and path.stat().st_size > 2000
    with Image.open(path) as im:
        assert im.format == "PNG"
        a = np.asarray(im.convert("RGB"))
    colours = np.unique(a.reshape(-1, 3), axis=0)
    non_white = np.mean(np.any(a < 245, axis=2))
    return a, len(colours), non_white


def _colour_share(a, rgb, tol=40):
    return np.mean(np.all(np.abs(a.astype(int) - np.array(rgb)) < tol, axis=2))


def fig3_curves():
    Ks = [1, 2, 3, 4, 5]
    return {"ours/3D": (Ks, [3.0, 1.6, 1.1, 1.05, 1.0]),
            "baseline/3D": (Ks, [3.0, 2.6, 2.2, 1.9, 1.7]),
            "ours/2.5D": (Ks, [3.4, 2.0, 1.5, 1.4, 1.4]),
            "baseline/2.5D": (Ks, [3.4, 3.0, 2.6, 2.4, 2.3])}


def fig7_items():
    t = load_template("right")
    V = t.V[0]
    y = V[:, 1]
    lengths = 1e3 * 0.01 * (y.max() - y) / np.ptp(y)         # finger-length like (mm)
    thumb = V[t.ring(4)].mean(axis=0)
    spread = 1e3 * 0.01 * np.exp(-np.linalg.norm(V - thumb, axis=1) / 0.04)
    return [(V, t.faces, lengths), (V, t.faces, spread)], ["k = 2", "k = 3"]


def test_error_vs_k(tmp_path):
    p = ef.plot_error_vs_k(fig3_curves(), "test RMSE (mm)", tmp_path / "a" / "fig3.png")
    a, n, ink = _png_facts(p)
    assert n > 20 and 0.01 < ink < 0.6
    assert a.shape[1] > a.shape[0]                 # two dataset panels side by side
    p2 = ef.plot_error_vs_k({"ours": ([1, 2, 3], [2, 1, 0.5])}, "MAE (mm)", tmp_path / "b.png")
    assert _png_facts(p2)[1] > 10


def test_threshold_and_noise(tmp_path):
    rng = np.random.default_rng(0)
    curves = {"ours K=1": np.abs(rng.normal(0, 3, 2000)),
              "ours K=2": np.abs(rng.normal(0, 2, 2000)),
              "baseline K=4": np.abs(rng.normal(0, 4, 2000))}
    p = ef.plot_threshold_curves(curves, tmp_path / "fig4.png", max_mm=15)
    _, n, ink = _png_facts(p)
    assert n > 20 and ink > 0.01
    assert ef.threshold_fraction([1, 2, 3, 4], [0, 2, 10]).tolist() == [0.0, 0.5, 1.0]
    p = ef.plot_noise_sweep([0, 1, 2, 4], {"ours K=4": [1.0, 1.2, 1.6, 2.5],
                                           "baseline K=4": [1.8, 2.0, 2.5, 3.4]},
                            tmp_path / "fig4r.png")
    assert _png_facts(p)[1] > 20


def test_beta_scatter(tmp_path):
    rng = np.random.default_rng(1)
    groups = ["woman"] * 17 + ["man"] * 31 + ["child"] * 2
    b1 = np.r_[rng.normal(0.95, 0.03, 17), rng.normal(1.07, 0.04, 31), [0.75, 0.78]]
    betas = np.c_[b1, rng.normal(size=(50, 3))]
    p = ef.plot_beta_scatter(betas, groups, tmp_path / "fig6.png")
    a, n, _ = _png_facts(p)
    assert n > 20
    # the three groups are visible in their colours (men blue, women red, children green)
    assert _colour_share(a, (31, 119, 180)) > 1e-3
    assert _colour_share(a, (214, 39, 40)) > 1e-4
    assert _colour_share(a, (44, 160, 44)) > 1e-5
    # a fixed projection and small K also work; the projection is the PCA of beta_2..K
    xy, axes, cols = ef.beta_projection(betas)
    assert cols == slice(1, 4) and axes.shape == (2, 3)
    assert np.allclose(axes @ axes.T, np.eye(2), atol=1e-10)
    assert abs(np.corrcoef(xy.T)[0, 1]) < 1e-8
    assert np.var(xy[:, 0]) >= np.var(xy[:, 1])
    ef.plot_beta_scatter(betas, groups, tmp_path / "f6b.png", axes=axes)
    ef.plot_beta_scatter(betas[:, :2], groups, tmp_path / "f6c.png")
    ef.plot_beta_scatter(betas[:, :1], ["x"] * 50, tmp_path / "f6d.png")


def test_offset_components(tmp_path):
    items, titles = fig7_items()
    p = ef.plot_offset_components(items, titles, tmp_path / "fig7.png")
    a, n, ink = _png_facts(p)
    assert n > 50 and ink > 0.05
    # both ends of the green-to-red scale appear on the surface
    assert _colour_share(a, (0, 104, 55), tol=60) > 1e-3 or _colour_share(a, (26, 152, 80), tol=60) > 1e-3
    assert _colour_share(a, (165, 0, 38), tol=60) > 1e-3 or _colour_share(a, (215, 48, 39), tol=60) > 1e-3


def test_offset_items_from_model(tmp_path):
    t = load_template("right")
    rng = np.random.default_rng(3)
    V = np.concatenate([t.V[:1], rng.normal(scale=1e-3, size=(2,) + t.V.shape[1:])])
    L = np.concatenate([t.L[:1], np.zeros((2,) + t.L.shape[1:])])
    model = t.with_basis(V, L)
    items, titles = ef.offset_items(model, ks=(1, 2), levels=1)
    assert titles == ["k = 2", "k = 3"]
    verts, faces, mag = items[0]
    assert len(faces) == 4 * len(t.faces) and mag.shape == (len(verts),)
    # control-vertex magnitudes carry over to the subdivided vertices (mm)
    assert 0 < mag.max() <= 1e3 * np.linalg.norm(V[1], axis=1).max() + 1e-9
    p = ef.plot_offset_components(items, titles, tmp_path / "f7.png")
    assert _png_facts(p)[1] > 50
    with pytest.raises(HandStudioError):
        ef.offset_items(model, ks=(0,))
    with pytest.raises(HandStudioError):
        ef.offset_items(model, ks=(3,))


def test_no_pyplot_state_leaks(tmp_path):
    """The figure functions never import pyplot (no global figures, backend untouched)."""
    # (matplotlib.get_backend() itself imports pyplot, so it is not called here)
    code = ("import sys; "
            "from handstudio.engine.evaluate import figures as ef; "
            f"ef.plot_noise_sweep([0, 1], {{'a': [1, 2]}}, {str(tmp_path / 'n.png')!r}); "
            "print('matplotlib.pyplot' in sys.modules, 'matplotlib.figure' in sys.modules)")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=ROOT, timeout=120)
    assert res.returncode == 0, res.stderr
    assert res.stdout.split() == ["False", "True"]
    assert (tmp_path / "n.png").stat().st_size > 1000


def test_bad_input_raises(tmp_path):
    out = tmp_path / "x.png"
    with pytest.raises(HandStudioError):
        ef.plot_error_vs_k({}, "RMSE", out)
    with pytest.raises(HandStudioError):
        ef.plot_error_vs_k({"ours": ([1, 2, 3], [1, 2])}, "RMSE", out)
    with pytest.raises(HandStudioError):
        ef.plot_error_vs_k({"ours": ([1, 2], [1, np.nan])}, "RMSE", out)
    with pytest.raises(HandStudioError):
        ef.plot_error_vs_k({"ours": [1, 2, 3]}, "RMSE", out)
    with pytest.raises(HandStudioError):
        ef.plot_threshold_curves({"a": []}, out)
    with pytest.raises(HandStudioError):
        ef.plot_threshold_curves({"a": [1.0]}, out, max_mm=0)
    with pytest.raises(HandStudioError):
        ef.plot_noise_sweep([0, 1, 2], {"a": [1, 2]}, out)
    with pytest.raises(HandStudioError):
        ef.plot_beta_scatter(np.ones((3, 2)), ["a", "b"], out)
    with pytest.raises(HandStudioError):
        ef.plot_beta_scatter(np.ones(3), ["a", "b", "c"], out)
    with pytest.raises(HandStudioError):
        ef.plot_beta_scatter(np.ones((3, 3)), ["a"] * 3, out, axes=np.eye(3))
    V = np.eye(3)
    with pytest.raises(HandStudioError):
        ef.plot_offset_components([(V, [[0, 1, 5]], np.ones(3))], ["k"], out)
    with pytest.raises(HandStudioError):
        ef.plot_offset_components([(V, [[0, 1, 2]], np.ones(4))], ["k"], out)
    with pytest.raises(HandStudioError):
        ef.plot_offset_components([(V, [[0, 1, 2]], np.ones(3))], [], out)
    with pytest.raises(HandStudioError):
        ef.plot_offset_components([], [], out)
    assert not out.exists()
