"""engine.fit.fast_init (the coarse-to-fine automatic initialisation) and its compiled parts
(engine.fit.init_kernels): kernels against numpy references and finite differences, the
search finding poses, progress in stage order, cancel."""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from handstudio.engine.core.cancel import CancelToken
from handstudio.engine.data.camera import camera_preset
from handstudio.engine.data.frame import Frame
from handstudio.engine.data.synth import render_depth, sample_pose
from handstudio.engine.fit import fast_init as fi
from handstudio.engine.fit.init_kernels import icp_kernel, icp_system_kernel
from handstudio.engine.fit.personalize import Personalizer
from handstudio.engine.fit.result import error_stats
from handstudio.engine.fit.subject import default_options, initial_poses
from handstudio.engine.model.kinematics import pose_vertices
from handstudio.engine.model.template import load_template
from handstudio.engine.surface.loop import surface_for, vertex_normals
from tests.engine.reference_numpy import icp_system_reference, scores_reference


@pytest.fixture(scope="module")
def model():
    return load_template()


def _frame(model, gesture, seed, n=800, rot=None):
    """A noise-free 2.5D Kinect v2 frame of the template in `gesture` (wrist at 0), and the
    true pose; rot (3,) rotation vector composed onto the sampled global rotation."""
    rng = np.random.default_rng(seed)
    th = sample_pose(model, rng, gesture=gesture)
    for name in ("wrist-dev", "wrist-flex"):
        th[list(model.dof_names).index(name)] = 0.0
    if rot is not None:
        th[:3] = (Rotation.from_rotvec(rot) * Rotation.from_rotvec(th[:3])).as_rotvec()
    cam = camera_preset("kinect2")
    r = render_depth(model, th, cam, 0.0, rng)
    keep = np.sort(rng.choice(len(r.points), min(n, len(r.points)), replace=False))
    return Frame(points=r.points[keep], normals=r.normals[keep], camera=cam,
                 pixels=r.pixels[keep], source=f"test {gesture}"), th


@pytest.fixture(scope="module")
def relaxed(model):
    return _frame(model, "relaxed", 2)


def test_posed_samples_are_the_limit_surface_and_their_jacobian_matches_differences(model):
    beta = model.default_beta()
    ps = fi.PosedSamples(model, beta, 128)
    rng = np.random.default_rng(0)
    th = sample_pose(model, rng, gesture="relaxed")
    th[3:6] = [0.02, -0.01, 0.5]
    Y, N, dY = ps(th, jac=True)
    W, Wu, Wv = fi._stencils(model, 128)
    P = pose_vertices(model, th, beta)
    np.testing.assert_allclose(Y, W @ P, atol=1e-12)
    n_ref = np.cross(Wu @ P, Wv @ P)
    n_ref /= np.linalg.norm(n_ref, axis=1, keepdims=True)
    np.testing.assert_allclose(N, n_ref, atol=1e-10)
    # outward, as the limit mesh's vertex normals (each sample sits at a limit vertex)
    surf = surface_for(model)
    A0, F0, _, _ = surf.limit_mesh_operator(0)
    X0 = A0 @ P
    j = np.argmin(np.linalg.norm(Y[:, None] - X0[None], axis=2), axis=1)
    assert np.einsum("si,si->s", N, vertex_normals(X0, F0)[j]).min() > 0.5
    eps = 1e-6
    for d in range(model.n_dofs):
        tp, tm = th.copy(), th.copy()
        tp[d] += eps
        tm[d] -= eps
        num = (ps(tp)[0] - ps(tm)[0]) / (2 * eps)
        np.testing.assert_allclose(dY[:, :, d], num, atol=1e-7, err_msg=model.dof_names[d])


@pytest.mark.parametrize("vis_cloud", [True, False])
def test_scores_kernel_matches_the_numpy_reference(model, relaxed, vis_cloud):
    frame, th = relaxed
    o = fi.FastInitOptions(fine_points=60, vis_cloud=vis_cloud)
    data = fi._Data(frame, o)
    ps = fi.PosedSamples(model, model.default_beta(), 80)
    art = th.copy()
    art[:6] = 0.0
    Y, NY, _ = ps(art)
    R0 = Rotation.from_rotvec(th[:3]).as_matrix()
    Rs = np.stack([R0, Rotation.from_rotvec([0.3, -0.2, 0.1]).as_matrix() @ R0,
                   Rotation.from_rotvec([np.pi, 0, 0]).as_matrix() @ R0])
    ts = np.stack([th[3:6], th[3:6] + [0.01, 0, 0], th[3:6] + [0, 0, 0.05]])
    X, NX = data.fine
    got = data.scores(Rs, ts, np.zeros(3), Y[None], NY[None])
    ref = scores_reference(Rs, ts, np.zeros(3, int), Y[None], NY[None], X, NX, True, o.sigma,
                           o.cap, o.w_normal, frame.camera, data.depth, data.u0, data.v0,
                           o.depth_tol, o.w_free, vis_cloud)
    np.testing.assert_allclose(got, ref, rtol=1e-12)
    if vis_cloud:      # the wrong placements show the cloud hidden samples: scored apart
        other = scores_reference(Rs, ts, np.zeros(3, int), Y[None], NY[None], X, NX, True,
                                 o.sigma, o.cap, o.w_normal, frame.camera, data.depth, data.u0,
                                 data.v0, o.depth_tol, o.w_free, False)
        assert np.any(np.abs(other - ref) > 1e-9)
    assert got[0] < got[1] < got[2]          # the true placement scores best


def test_icp_kernel_recovers_a_rigid_motion(model):
    ps = fi.PosedSamples(model, model.default_beta(), 256)
    Y, NY, _ = ps(model.zero_pose())
    R = Rotation.from_rotvec([0.05, -0.08, 0.04]).as_matrix()
    t = np.array([0.004, -0.006, 0.003])
    X = Y[::2] @ R.T + t                    # cloud = the samples moved
    Ro, to = np.empty((3, 3)), np.empty(3)
    icp_kernel(np.eye(3), np.zeros(3), Y, NY, X, NY[::2] @ R.T, True, 20, 0.01 ** 2, Ro, to)
    np.testing.assert_allclose(Ro, R, atol=1e-6)
    np.testing.assert_allclose(to, t, atol=1e-6)


@pytest.mark.parametrize("normals,vis_cloud", [(True, True), (False, True), (True, False)])
def test_icp_system_kernel_matches_the_numpy_reference(model, relaxed, normals, vis_cloud):
    """The articulated ICP's normal equations, compiled, against the numpy original, with
    and without the cloud's normals, some samples hidden (and with vis_cloud not matched by
    cloud points) and some DOFs held."""
    frame, th = relaxed
    data = fi._Data(frame, fi.FastInitOptions(fine_points=90))
    X, NX = data.fine
    if not normals:
        NX = np.zeros_like(NX)
    ps = fi.PosedSamples(model, model.default_beta(), 120)
    start = th.copy()
    start[6:] += 0.1                          # off the true articulation: real residuals
    Y, NY, dY = ps(start, jac=True)
    vis = data.visible(Y, NY)
    assert 0 < vis.sum() < len(vis)
    fi_ = np.flatnonzero(np.arange(model.n_dofs) % 5 != 4).astype(np.int64)
    H, g = np.empty((len(fi_), len(fi_))), np.empty(len(fi_))
    icp_system_kernel(X, NX, normals, Y, NY, dY, fi_, vis, 0.01 ** 2, 0.7, vis_cloud, H, g)
    H_ref, g_ref = icp_system_reference(X, NX, normals, Y, NY, dY, fi_, vis, 0.01 ** 2, 0.7,
                                            vis_cloud)
    scale = np.abs(H_ref).max()
    if vis_cloud:      # the hidden samples matter here: some points' nearest is one of them
        H_all, _ = icp_system_reference(X, NX, normals, Y, NY, dY, fi_, vis, 0.01 ** 2,
                                            0.7, False)
        assert np.abs(H_all - H_ref).max() > 1e-6 * scale
    np.testing.assert_allclose(H, H_ref, rtol=1e-10, atol=1e-13 * scale)
    np.testing.assert_allclose(g, g_ref, rtol=1e-10, atol=1e-13 * np.abs(g_ref).max())
    assert np.abs(g).max() > 0


def test_farthest_points_spread():
    X = np.random.default_rng(1).random((500, 3))
    idx = fi.farthest_points(X, 50)
    assert len(set(idx.tolist())) == 50
    d = np.linalg.norm(X[idx][:, None] - X[idx][None], axis=2) + np.eye(50)
    dr = np.linalg.norm(X[:50][:, None] - X[:50][None], axis=2) + np.eye(50)
    assert d.min() > dr.min()               # farther apart than an arbitrary 50


@pytest.mark.parametrize("gesture,seed", [("open", 1), ("fist", 3), ("point", 4)])
def test_the_search_finds_the_pose(model, gesture, seed):
    """From nothing but the frame: the fit after the search reaches the true surface."""
    frame, th = _frame(model, gesture, seed, rot=[0.4, -0.6, 1.2])
    opts = default_options(model)
    theta, beta, info = fi.fast_initial_pose(model, frame, options=opts)
    assert info["stopped"] == "finished"
    rep = Personalizer(model, opts).fit([frame], theta, beta)
    assert error_stats(rep.distances)["rmse_mm"] < 1.0, info


def test_several_hypotheses_are_kept_to_the_end_and_the_best_scored_wins(model):
    """A closed hand: the search keeps FastInitOptions.refine distinct hypotheses (another
    preset, or turned more than 30 degrees from every other) through to their short fits,
    scores each, and returns the one with the lowest score; more kept when asked."""
    frame, _ = _frame(model, "fist", 3, rot=[0.4, -0.6, 1.2])
    for n in (3, 5):
        cfg = fi.FastInitOptions(refine=n)
        theta, _, info = fi.fast_initial_pose(model, frame, config=cfg)
        kept = info["refined"]
        assert len(kept) == n
        assert all(np.isfinite(h["score"]) for h in kept)
        for a in range(n):
            for b in range(a):
                assert (kept[a]["preset"] != kept[b]["preset"]
                        or fi._apart(fi._rotation(kept[a]["start"]),
                                     fi._rotation(kept[b]["start"])))
        win = min(range(n), key=lambda k: kept[k]["score"])
        np.testing.assert_array_equal(theta, kept[win]["theta"])
        assert info["preset"] == kept[win]["preset"]
        assert info["score"] == kept[win]["score"]


def test_a_hand_turned_away_is_not_preferred(model, relaxed):
    """The true pose scores better than the same hand flipped (its back shown where the
    sensor saw the palm, and the other way round)."""
    frame, th = relaxed
    data = fi._Data(frame, fi.FastInitOptions())
    ps = fi.PosedSamples(model, model.default_beta(), 256)
    flip = th.copy()
    c = ps(th)[0].mean(0)
    F = Rotation.from_rotvec(np.pi * np.array([0.0, 1.0, 0.0]))
    flip[:3] = (F * Rotation.from_rotvec(th[:3])).as_rotvec()
    flip[3:6] = F.apply(th[3:6] - c) + c
    assert data.score_posed(*ps(th)[:2]) < data.score_posed(*ps(flip)[:2])


def test_progress_comes_in_stage_order_and_cancel_stops_early(model, relaxed):
    frame, _ = relaxed
    seen = []
    theta, _, info = fi.fast_initial_pose(model, frame, progress=lambda s, n, i: seen.append(
        (s, n, i["stage"])))
    stages = [st for _, _, st in seen]
    assert stages[0] == "orienting" and "articulating" in stages and stages[-1] == "refining"
    order = [fi.STAGES.index(st) for st in stages]
    assert order == sorted(order)
    steps = [s for s, _, _ in seen]
    assert steps == sorted(steps) and steps[-1] == seen[-1][1]
    # a token set at the first report: the search returns the best it has, a finite pose
    tok = CancelToken()
    calls = []

    def cancel_at_first(s, n, i):
        calls.append(i["stage"])
        tok.cancel()

    th2, _, info2 = fi.fast_initial_pose(model, frame, progress=cancel_at_first, cancel=tok)
    assert info2["stopped"] == "cancelled"
    assert np.all(np.isfinite(th2)) and th2.shape == (model.n_dofs,)
    assert len(calls) < len(seen) and "refining" not in calls


def test_initial_poses_reports_every_frame(model, relaxed):
    frame, _ = relaxed
    seen = []
    th, b, method = initial_poses(model, [frame, frame], "auto",
                                  progress=lambda s, n, i: seen.append((s, n, dict(i))))
    assert method == "auto" and th.shape == (2, model.n_dofs)
    frames = [i["frame"] for _, _, i in seen]
    assert frames[0] == 1 and frames[-1] == 2 and frames == sorted(frames)
    assert all(i["phase"] == "initialising" and i["frames"] == 2 for _, _, i in seen)
    steps = [s for s, _, _ in seen]
    assert steps == sorted(steps) and steps[-1] == seen[-1][1]


def test_frames_searched_on_threads_give_the_same_poses(model, relaxed):
    """initial_poses(threads=2) searches frames side by side: the same poses and shape as
    one after another, and a progress bar that only moves forward over every frame."""
    a, _ = relaxed
    b, _ = _frame(model, "point", 5)
    frames = [a, b, a]
    th1, b1, _ = initial_poses(model, frames, "auto", threads=1)
    seen = []
    th2, b2, _ = initial_poses(model, frames, "auto", threads=2,
                               progress=lambda s, n, i: seen.append((s, n, i["frame"])))
    np.testing.assert_array_equal(th2, th1)
    np.testing.assert_array_equal(b2, b1)
    steps = [s for s, _, _ in seen]
    assert steps == sorted(steps) and steps[-1] == seen[-1][1]
    assert {f for _, _, f in seen} == {1, 2, 3}


def test_the_tracker_finds_the_hand_again_on_the_frame_it_lost_it(model):
    """A cut in the motion (the hand turned and moved): the warm-started fit fails, the
    tracker re-initialises on that frame (engine.fit.fast_init) and is back on the hand;
    today's rigid open-hand re-initialisation stays off it on this frame."""
    from handstudio.engine.fit.tracking import Tracker

    a, _ = _frame(model, "relaxed", 11)
    b, _ = _frame(model, "point", 12, rot=[0.0, 0.0, np.pi / 2])
    b = Frame(points=b.points + [0.06, 0.0, 0.0], normals=b.normals, camera=b.camera,
              pixels=None, source="moved")
    out = {}
    for reinit in ("fast", "rigid"):
        tr = Tracker(model, reinit=reinit)
        try:
            first = tr.step(a)
            lost = tr.step(b)
        finally:
            tr.close()
        out[reinit] = (first, lost)
        assert first.reinitialised and lost.reinitialised
    first, lost = out["fast"]
    assert first.mae_mm < 2.5 and lost.mae_mm < 2.5, (first.mae_mm, lost.mae_mm)
    assert out["rigid"][1].mae_mm > lost.mae_mm, (out["rigid"][1].mae_mm, lost.mae_mm)
