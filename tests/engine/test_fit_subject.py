"""Fitting a subject end to end: real frames, synthetic frames with ground truth, the
result file, automatic initialisation and live tracking."""
import json
import zipfile
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from handstudio.app.cli import main
from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.data.camera import camera_preset
from handstudio.engine.data.depth import DepthOptions
from handstudio.engine.data.frame import Frame
from handstudio.engine.data.inputs import load_frames
from handstudio.engine.fit.auto_init import auto_initialize
from handstudio.engine.fit.closest import closest_points
from handstudio.engine.fit.result import load_result, save_result
from handstudio.engine.fit.subject import fit_subject
from handstudio.engine.fit.tracking import Tracker
from handstudio.engine.model.kinematics import pose_vertices
from handstudio.engine.model.template import load_template
from handstudio.engine.surface.loop import surface_for

ROOT = Path(__file__).resolve().parents[2]
REAL = ROOT / "examples" / "sr305-right-open-hand"


@pytest.fixture(scope="module")
def model():
    return load_template()


def test_real_frame_fit_meets_the_accuracy_goal(model):
    """Issue 4: MAE at most 4 mm, at least 75 % of the segmented points within 5 mm."""
    frames = load_frames([REAL / "110.png"], camera_preset("sr305"), DepthOptions(max_points=1000))
    res = fit_subject(model, frames)
    r = res.report
    assert r["mae_mm"] <= 4.0, r["mae_mm"]
    assert r["within_5mm"] >= 0.75, r["within_5mm"]
    assert r["init"] == "auto"
    assert 0.85 < res.beta[0] < 1.25


def test_fit_command_writes_a_result_and_report(tmp_path, capsys):
    out, rep = tmp_path / "r.npz", tmp_path / "r.json"
    code = main(["fit", str(REAL / "30.png"), "--camera", "sr305", "--points", "500",
                 "--out", str(out), "--report", str(rep), "--quiet"])
    assert code == 0
    res = load_result(out)
    report = json.loads(rep.read_text())
    for key in ("rmse_mm", "mae_mm", "within_2mm", "within_5mm", "within_10mm", "beta",
                "theta", "iterations", "seconds"):
        assert key in report
    assert res.n_frames == 1 and len(res.points[0]) == report["n_points"]
    assert np.allclose(res.thetas, np.array(report["theta"]))
    # the stored distances are to the closest surface point; the stored correspondences
    # are never closer and end within a small margin of them (the final global update)
    surf = surface_for(res.model.faces, res.model.n_vertices)
    P = pose_vertices(res.model, res.thetas[0], res.beta)
    S = surf.evaluate(res.faces[0], res.barys[0], P).points
    lifted = np.linalg.norm(res.points[0] - S, axis=1)
    near = closest_points(surf, P, res.points[0])[2]
    assert np.all(res.distances[0] <= near + 1e-9)
    assert np.mean(near - res.distances[0]) < 1e-6
    assert np.all(lifted >= res.distances[0] - 1e-9)
    assert np.median(lifted - res.distances[0]) < 1e-5
    assert report["lifted_excess_mm"]["mean"] == pytest.approx(
        1e3 * np.mean(lifted - res.distances[0]), abs=1e-6)
    assert "rmse" in capsys.readouterr().out


def test_fit_command_refuses_depth_without_camera(tmp_path, capsys):
    import shutil

    lone = tmp_path / "30.png"               # no camera.json beside it (in examples/ it has one)
    shutil.copy(REAL / "30.png", lone)
    assert main(["fit", str(lone), "--out", str(tmp_path / "r.npz")]) == 2
    assert "camera" in capsys.readouterr().err
    assert not (tmp_path / "r.npz").exists()


def test_synthetic_fit_is_scored_against_ground_truth(tmp_path):
    data = tmp_path / "syn"
    assert main(["synth", str(data), "--subjects", "1", "--frames", "1", "--kind", "2.5d",
                 "--noise", "0", "--seed", "11", "--write-true-models", "--quiet"]) == 0
    rec = data / "subject-000" / "recording"
    out = tmp_path / "fit.npz"
    assert main(["fit", str(rec), "--model", str(data / "subject-000" / "true_model.npz"),
                 "--out", str(out), "--quiet"]) == 0
    gt = load_result(out).report["ground_truth"]
    assert gt["frames_scored"] == 1
    for k in ("surface_rmse_mm", "mesh_rmse_mm", "joint_mae_deg"):
        assert np.isfinite(gt[k]) and gt[k] >= 0


def test_fit_command_searches_a_rough_pose_files_articulation(tmp_path, capsys):
    """--init POSE_FILE --search: the finger articulation is searched around the file's
    global pose (engine.fit.auto_init.articulation_search) before the fit; the report says so."""
    data = tmp_path / "syn"
    assert main(["synth", str(data), "--subjects", "1", "--frames", "1", "--kind", "2.5d",
                 "--noise", "0", "--seed", "5", "--write-true-models", "--quiet"]) == 0
    with np.load(data / "subject-000" / "truth" / "000000.npz", allow_pickle=False) as z:
        theta = np.array(z["theta"], float)
    theta[6:] = 0.0                                   # every joint at rest: a rough start
    pose = tmp_path / "pose.json"
    pose.write_text(json.dumps({"theta": theta.tolist()}))
    rec = data / "subject-000" / "recording"
    out, rep = tmp_path / "fit.npz", tmp_path / "fit.json"
    assert main(["fit", str(rec), "--init", str(pose), "--search", "--out", str(out),
                 "--report", str(rep), "--quiet"]) == 0
    report = json.loads(rep.read_text())
    assert report["init"] == f"file:{pose}+search"
    assert np.isfinite(report["rmse_mm"])
    # --search without a pose file is refused before anything is written
    assert main(["fit", str(rec), "--search", "--out", str(tmp_path / "x.npz")]) == 2
    assert "--search" in capsys.readouterr().err and not (tmp_path / "x.npz").exists()


def _synthetic_frame(model, theta, beta=1.0, n=800, seed=0, camera=None):
    surf = surface_for(model.faces, model.n_vertices)
    P = pose_vertices(model, theta, np.array([beta]))
    f, b = surf.sample(P, 3 * n, seed)
    ev = surf.evaluate(f, b, P)
    vis = np.einsum("ni,ni->n", ev.normals, ev.points) < 0      # facing a camera at 0
    idx = np.flatnonzero(vis)[:n]
    return Frame(ev.points[idx], ev.normals[idx], camera=camera)


def test_automatic_initialisation_finds_the_orientation(model):
    for seed in range(3):
        th = model.zero_pose()
        th[0:3] = Rotation.random(random_state=seed).as_rotvec()
        th[3:6] = [0.02, -0.01, 0.55]
        fr = _synthetic_frame(model, th, seed=seed)
        r = auto_initialize(model, fr.points, fr.normals)
        err = Rotation.from_rotvec(r.theta[:3]).inv() * Rotation.from_rotvec(th[:3])
        assert np.degrees(err.magnitude()) < 20
        assert np.linalg.norm(r.theta[3:6] - th[3:6]) < 0.03


def test_result_file_round_trip_and_corrupt_file(model, tmp_path):
    th = model.zero_pose()
    th[3:6] = [0, 0, 0.5]
    fr = _synthetic_frame(model, th, n=300)
    res = fit_subject(model, [fr], init=th)
    p = tmp_path / "r.npz"
    save_result(res, p)
    back = load_result(p)
    assert np.array_equal(back.thetas, res.thetas) and np.array_equal(back.points[0], res.points[0])
    assert back.init_method == "user" and back.report["rmse_mm"] == res.report["rmse_mm"]
    bad = tmp_path / "bad.npz"
    bad.write_bytes(p.read_bytes()[:2000])
    with pytest.raises(HandStudioError, match="bad.npz"):
        load_result(bad)
    # a result whose arrays disagree is refused
    with zipfile.ZipFile(p) as z, zipfile.ZipFile(tmp_path / "odd.npz", "w") as w:
        for name in z.namelist():
            data = z.read(name)
            if name == "thetas.npy":
                import io
                buf = io.BytesIO()
                np.save(buf, np.zeros((3, model.n_dofs)))
                data = buf.getvalue()
            w.writestr(name, data)
    with pytest.raises(HandStudioError, match="agree"):
        load_result(tmp_path / "odd.npz")


def test_tracker_follows_a_moving_hand_and_refines_beta(model):
    cam = camera_preset("kinect2")
    tr = Tracker(model, refine_beta=True, keyframe_every=3, max_keyframes=4)
    errs = []
    try:
        for i in range(18):
            th = model.zero_pose()
            th[0:3] = [np.pi, 0, 0.2 * np.sin(0.3 * i)]
            th[3:6] = [0.01 * np.sin(0.2 * i), 0, 0.5]
            for name in ("index-mcp-flex", "middle-mcp-flex", "ring-mcp-flex", "pinky-mcp-flex"):
                th[model.dof_names.index(name)] = 0.4 + 0.3 * np.sin(0.25 * i)
            s = tr.step(_synthetic_frame(model, th, beta=1.05, n=500, seed=i, camera=cam))
            errs.append(s.rmse_mm)
            if i == 12:  # give the background refinement time to finish once
                tr._worker is None or tr._worker.join(timeout=30)
        assert np.median(errs[-5:]) < 1.0
        assert tr.beta_version >= 1 and abs(tr.beta[0] - 1.05) < 0.02
    finally:
        tr.close()


def test_cancel_during_automatic_initialisation_returns_a_state(model):
    frames = load_frames([REAL / "30.png", REAL / "70.png"], camera_preset("sr305"),
                         DepthOptions(max_points=300))
    calls = []

    def cancel():
        calls.append(1)
        return len(calls) > 2          # cancelled early in the hypothesis search

    res = fit_subject(model, frames, cancel=cancel)
    assert res.report["stopped"] == "cancelled"
    assert np.all(np.isfinite(res.thetas)) and res.thetas.shape == (2, model.n_dofs)


def test_a_pose_given_for_one_frame_leaves_the_others_to_automatic_alignment(model):
    """initial_poses with gaps: the posed frame keeps its pose, a frame with None is aligned
    on its own (here it is turned 120 degrees away from the posed one)."""
    from handstudio.engine.fit.subject import initial_poses
    th0 = model.zero_pose()
    th0[0:3] = [np.pi, 0.0, 0.0]
    th0[3:6] = [0.0, 0.0, 0.5]
    th1 = th0.copy()
    th1[0:3] = (Rotation.from_rotvec([0.0, 0.0, np.radians(120)])
                * Rotation.from_rotvec(th0[0:3])).as_rotvec()
    th1[3:6] = [0.03, -0.02, 0.55]
    frames = [_synthetic_frame(model, th0, n=400, seed=1), _synthetic_frame(model, th1, n=400, seed=2)]
    thetas, beta, method = initial_poses(model, frames, [th0, None])
    assert method == "user+auto"
    np.testing.assert_array_equal(thetas[0], th0)
    err = Rotation.from_rotvec(thetas[1][:3]).inv() * Rotation.from_rotvec(th1[:3])
    assert np.degrees(err.magnitude()) < 20
    assert np.linalg.norm(thetas[1][3:6] - th1[3:6]) < 0.03
    # the one pose for every frame, as before, keeps frame 1 turned away
    thetas, _, method = initial_poses(model, frames, th0)
    assert method == "user" and np.array_equal(thetas[1], th0)
    with pytest.raises(HandStudioError):
        initial_poses(model, frames, [th0[:5], None])
