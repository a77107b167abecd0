"""engine.fit.auto_init.articulation_search: the finger articulation for a rough start whose
global pose is about right (issue 4, "one frame from a rough initialisation"), and the
fit_subject option that runs it before the fit."""
import numpy as np
import pytest

from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.data.camera import camera_preset
from handstudio.engine.data.frame import Frame
from handstudio.engine.data.synth import render_depth, sample_pose
from handstudio.engine.fit.auto_init import (articulation_search, finger_moves,
                                             free_space_fraction, free_space_mask)
from handstudio.engine.fit.personalize import Personalizer
from handstudio.engine.fit.result import error_stats
from handstudio.engine.fit.subject import default_options, fit_subject, initial_poses
from handstudio.engine.model.hand_model import N_GLOBAL
from handstudio.engine.model.template import load_template


@pytest.fixture(scope="module")
def model():
    return load_template()


def _frame(model, gesture, seed, n=600):
    """A noise-free 2.5D frame of the template itself in a `gesture` (wrist at 0: the fit
    holds it fixed), and the true pose."""
    rng = np.random.default_rng(seed)
    th = sample_pose(model, rng, gesture=gesture)
    for name in ("wrist-dev", "wrist-flex"):
        th[list(model.dof_names).index(name)] = 0.0
    cam = camera_preset("kinect2")
    r = render_depth(model, th, cam, 0.0, rng)
    keep = np.sort(rng.choice(len(r.points), min(n, len(r.points)), replace=False))
    return Frame(points=r.points[keep], normals=r.normals[keep], camera=cam,
                 pixels=r.pixels[keep], source="test fist"), th


def _rough(theta):
    """The true global pose moved by 1 cm, every joint angle reset to 0."""
    th = np.array(theta, float)
    th[N_GLOBAL:] = 0.0
    th[3:6] += np.array([0.006, -0.005, 0.006])
    return th


@pytest.fixture(scope="module")
def fist(model):
    return _frame(model, "fist", 3)


def _rmse(model, frame, theta0):
    rep = Personalizer(model, default_options(model)).fit([frame], theta0, None)
    return error_stats(rep.distances)["rmse_mm"]


def test_search_finds_a_closed_hand_from_joints_at_zero(model, fist):
    frame, th_true = fist
    th0 = _rough(th_true)
    # without the search the fit from the open-hand start falls into a wrong minimum
    assert _rmse(model, frame, th0) > 2.0
    theta, info = articulation_search(model, frame, th0, None, default_options(model),
                                      budget_s=None)
    assert info["stopped"] == "finished"
    assert info["hypotheses"] >= 4 and info["preset"] in ("fist", "point", "relaxed")
    # within the joint limits up to the pose prior's soft barrier (18)
    assert np.all(theta >= model.theta_min - 0.05) and np.all(theta <= model.theta_max + 0.05)
    assert _rmse(model, frame, theta) < 2.0
    # the fingers are curled (the flexion DOFs moved well away from the open start)
    flex = [i for i, n in enumerate(model.dof_names) if n.endswith("-flex") and "wrist" not in n]
    assert np.mean(theta[flex]) > 0.4


def test_fit_subject_option_runs_the_search_and_says_so(model, fist):
    frame, th_true = fist
    th0 = _rough(th_true)
    res = fit_subject(model, [frame], init=th0, search_articulation=True, search_budget_s=None,
                      score_truth=False)
    assert res.report["init"] == "user+search" and res.init_method == "user+search"
    assert res.report["rmse_mm"] < 2.0
    assert not np.allclose(res.init_thetas[0], th0)       # the search's start was used
    plain = fit_subject(model, [frame], init=th0, score_truth=False)
    assert plain.report["init"] == "user" and np.allclose(plain.init_thetas[0], th0)


def test_search_respects_cancel(model, fist):
    frame, th_true = fist
    th0 = _rough(th_true)

    class Token:
        cancelled = True

    theta, info = articulation_search(model, frame, th0, cancel=Token(), budget_s=None)
    assert info["stopped"] == "cancelled" and info["hypotheses"] == 1   # the start only
    assert np.all(np.isfinite(theta))
    calls = []

    def later():                     # cancelled after a few checks: the search stops there
        calls.append(1)
        return len(calls) > 6

    _, info = articulation_search(model, frame, th0, cancel=later, budget_s=None)
    assert info["stopped"] == "cancelled" and 1 < info["hypotheses"] <= 8
    # initial_poses with a set token: the frames keep the poses given
    th, _, method = initial_poses(model, [frame], th0, search_articulation=True, cancel=Token())
    assert method == "user+search" and np.allclose(th[0], th0)


def test_search_budget_stops_early(model, fist):
    frame, th_true = fist
    _, info = articulation_search(model, frame, _rough(th_true), budget_s=0.0)
    assert info["stopped"] == "budget" and info["hypotheses"] == 1


def test_search_rejects_bad_starts(model, fist):
    frame, th_true = fist
    bad = _rough(th_true)
    bad[7] = np.nan
    with pytest.raises(HandStudioError, match="NaN"):
        articulation_search(model, frame, bad)
    with pytest.raises(HandStudioError, match="at least 10 points"):
        articulation_search(model, frame.subset(np.arange(5)), _rough(th_true))


def test_finger_moves_orders_and_free_space_mask(model, fist):
    frame, th_true = fist
    fm = finger_moves(model, (-0.8, 0.8, -0.35, 0.35), finger_major=False)
    assert [d for _, _, d in fm[:10]] == [-0.8, 0.8] * 5 and len(fm) == 20
    fj = finger_moves(model)
    assert [f for f, _, _ in fj[:4]] == ["thumb"] * 4
    assert all(len(idx) >= 2 for _, idx, _ in fm)
    mask = free_space_mask(frame)
    a = free_space_fraction(model, th_true, model.default_beta(), frame)
    b = free_space_fraction(model, th_true, model.default_beta(), frame, mask=mask)
    assert a == b and a < 0.1
    # the open hand where the fist was seen shows surface where the sensor saw none
    assert free_space_fraction(model, _rough(th_true), model.default_beta(), frame, mask=mask) > a + 0.05


def test_realign_undoes_a_rigid_offset_with_the_articulation_held(model, fist):
    """_Scorer.realign: the start's global pose refined by a rigid ICP onto the frame (the
    step articulation_search takes before each preset's short fit)."""
    from scipy.spatial.transform import Rotation

    from handstudio.engine.fit.auto_init import _Scorer
    from handstudio.engine.model.kinematics import pose_vertices

    frame, th_true = fist
    beta = model.default_beta()
    true_v = pose_vertices(model, th_true, beta)
    c = true_v.mean(axis=0)
    dR = Rotation.from_rotvec(np.deg2rad(8.0) * np.array([0.6, -0.8, 0.0])).as_matrix()
    off = np.array(th_true, float)
    off[:3] = Rotation.from_matrix(dR @ Rotation.from_rotvec(th_true[:3]).as_matrix()).as_rotvec()
    off[3:6] = dR @ (th_true[3:6] - c) + c + np.array([0.008, -0.006, 0.005])
    err = lambda th: 1e3 * np.linalg.norm(pose_vertices(model, th, beta) - true_v, axis=1).mean()
    assert err(off) > 10.0
    scorer = _Scorer(model, frame, beta, default_options(model), cloud_score=True)
    th = scorer.realign(off)
    assert err(th) < 1.5
    # the articulation is untouched: only the six global DOFs move
    np.testing.assert_array_equal(th[N_GLOBAL:], off[N_GLOBAL:])


def test_search_estimates_the_hand_size_and_the_fit_starts_from_it(model):
    """A hand 12 % smaller than the model's mean: the search's short fit with beta free
    (fit_size) finds its size, and initial_poses hands it to the fit."""
    small = model.with_basis(0.88 * model.V, 0.88 * model.L)
    rng = np.random.default_rng(5)
    th = sample_pose(model, rng, gesture="relaxed")
    for name in ("wrist-dev", "wrist-flex"):
        th[list(model.dof_names).index(name)] = 0.0
    cam = camera_preset("kinect2")
    r = render_depth(small, th, cam, 0.0, rng)
    keep = np.sort(rng.choice(len(r.points), min(600, len(r.points)), replace=False))
    frame = Frame(points=r.points[keep], normals=r.normals[keep], camera=cam,
                  pixels=r.pixels[keep], source="test small hand")
    th0 = _rough(th)
    _, info = articulation_search(model, frame, th0, None, default_options(model), budget_s=None)
    assert abs(info["beta"][0] - 0.88) < 0.04
    _, off = articulation_search(model, frame, th0, None, default_options(model), budget_s=None,
                                 fit_size=False)
    np.testing.assert_array_equal(off["beta"], model.default_beta())
    # no time budget: on a busy machine the default 0.25 s ends the search before its size fit
    _, b, method = initial_poses(model, [frame], th0, search_articulation=True,
                                 options=default_options(model), search_budget_s=None)
    assert method == "user+search" and abs(b[0] - 0.88) < 0.04


def test_free_space_of_a_hand_behind_the_camera_is_all_free(model, fist):
    """A pose with the whole hand behind the camera: every camera-facing face is in free
    space (1.0), not a 0 / 0 NaN that would make the hypothesis unbeatable."""
    frame, th_true = fist
    th = np.array(th_true, float)
    th[5] = -abs(th[5]) - 0.5
    f = free_space_fraction(model, th, model.default_beta(), frame)
    assert f == 1.0
    assert free_space_fraction(model, th_true, model.default_beta(), frame) < 0.2
