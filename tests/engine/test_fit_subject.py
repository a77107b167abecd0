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


# ---- accuracy: what docs/benchmarks.md reports, with a margin ---------------------------------
# Accuracy does not depend on the machine's speed (the automatic initialisation has no time
# budget, and the articulation search is run here without its wall-time budget), so these
# bounds hold on a slow, busy machine as on a quiet one.
UNSEEN = ROOT / "benchmarks" / "data" / "sr305-unseen"
REAL_MAE_MM = 2.5            # docs: MAE 1.82-2.21 mm on the eight real frames (1,000 points)
REAL_WITHIN_5MM = 0.85       # docs: >= 91 % of the segmented hand points within 5 mm
# the initialisation alone (initial_poses, before the closing LM fit) against the fitted
# pose, on the unseen frames (measured: mean vertex distance 2.1-4.9 mm, rotation 2.5-5.4
# deg, translation 1.4-3.4 mm)
INIT_MEAN_VERTEX_MM, INIT_ROTATION_DEG, INIT_TRANSLATION_MM = 8.0, 10.0, 8.0


def _rotation_deg(a, b) -> float:
    turn = Rotation.from_rotvec(a[:3]).inv() * Rotation.from_rotvec(b[:3])
    return float(np.degrees(turn.magnitude()))


@pytest.fixture(scope="module")
def shipped():
    from handstudio.engine.model.store import default_model
    return default_model()


@pytest.mark.parametrize("name", ["50.png", "90.png", "130.png", "170.png"])
def test_real_unseen_frames_meet_the_documented_accuracy(shipped, name):
    """The held-out SR305 frames (never used for tuning), each fitted alone with the shipped
    model from the automatic initialisation, as benchmarks.fit_accuracy does: MAE <= 2.5 mm
    and >= 85 % of the points within 5 mm; the initialisation alone is within the stated
    distance of the final pose."""
    frames = load_frames([UNSEEN / name], camera_preset("sr305"), DepthOptions(max_points=1000))
    res = fit_subject(shipped, frames)
    r = res.report
    assert r["init"] == "auto" and r["stopped"] != "cancelled"
    assert r["mae_mm"] <= REAL_MAE_MM, r["mae_mm"]
    assert r["within_5mm"] >= REAL_WITHIN_5MM, r["within_5mm"]
    assert 0.85 < res.beta[0] < 1.25
    init, final = res.init_thetas[0], res.thetas[0]
    d = 1000 * np.linalg.norm(pose_vertices(shipped, init, res.beta)
                              - pose_vertices(shipped, final, res.beta), axis=1)
    assert d.mean() < INIT_MEAN_VERTEX_MM, d.mean()
    assert _rotation_deg(init, final) < INIT_ROTATION_DEG
    assert 1000 * np.linalg.norm(init[3:6] - final[3:6]) < INIT_TRANSLATION_MM


def _open_hand_frame(points: int):
    """A noise-free 2.5D frame (engine.data.synth.render_depth, a virtual Kinect v2, through
    the depth pipeline) of a synthetic subject's open hand, and (true model, true pose). Every
    finger is in view (the seed is one where none hides behind the palm: 2.5D data cannot tell
    a hidden finger's angles), and the two wrist DOFs are 0, since the fit holds them fixed
    (with no forearm they turn the same rigid palm as the global rotation)."""
    from handstudio.engine.data.depth import depth_to_frame
    from handstudio.engine.data.synth import make_subject, render_depth, sample_pose

    _, true = make_subject(load_template(), 0, 0, "man")
    theta = sample_pose(true, 0, gesture="open")
    for n in ("wrist-dev", "wrist-flex"):
        theta[true.dof_names.index(n)] = 0.0
    cam = camera_preset("kinect2")
    depth = render_depth(true, theta, cam).depth
    frame = depth_to_frame(depth, cam, DepthOptions(max_points=points))
    return frame, true, theta


def test_noise_free_fit_with_the_true_shape_finds_the_pose():
    """docs/benchmarks.md (fit_accuracy): noise-free frames fitted with the true shape from
    the automatic initialisation, RMSE about 0.1 mm. Here: RMSE < 0.1 mm, every joint angle
    within 1 deg, the 21 hand joints within 1 mm, the global pose within 0.5 deg and 0.5 mm,
    the size within 0.2 % (measured: 0.002 mm, 0.09 deg, 0.01 mm, 0.00 deg, 0.00 mm); and
    the initialisation alone within 10 mm of the fitted joints (measured: 5.5 mm)."""
    from handstudio.engine.model.hand_joints import hand_joints

    frame, true, theta = _open_hand_frame(400)
    res = fit_subject(true, [frame])
    fit = res.thetas[0]
    assert res.report["rmse_mm"] < 0.1, res.report["rmse_mm"]
    assert np.degrees(np.abs(fit[6:] - theta[6:])).max() < 1.0
    joints = np.linalg.norm(hand_joints(true, fit) - hand_joints(true, theta), axis=1)
    assert 1000 * joints.max() < 1.0
    assert _rotation_deg(fit, theta) < 0.5 and 1000 * np.linalg.norm(fit[3:6] - theta[3:6]) < 0.5
    assert abs(res.beta[0] - 1.0) < 2e-3
    init = np.linalg.norm(hand_joints(true, res.init_thetas[0]) - hand_joints(true, fit), axis=1)
    assert 1000 * init.max() < 10.0, 1000 * init.max()


def test_the_articulation_search_finds_the_pose_from_joints_at_zero(tmp_path):
    """The --search path (fit_subject(search_articulation=True), the window's "Search the
    fingers from this pose"): a noise-free frame of `handstudio synth` (seed 4: every finger
    in view, the wrist near 0), the true shape, a start with the true global pose and every
    joint at 0. With the search the pose is found (RMSE < 0.1 mm, finger joint angles within
    1 deg; measured 0.003 mm, 0.2 deg); the plain fit from that start is not (RMSE 1.9 mm).
    The search runs without its wall-time budget (search_budget_s=None), so how far it gets
    does not depend on the machine's speed."""
    from handstudio.engine.data.synth import generate_dataset
    from handstudio.engine.formats.recording import read_recording
    from handstudio.engine.model.hand_model import load_model

    generate_dataset(tmp_path, 1, 1, kind="2.5d", noise_mm=0.0, seed=4, write_true_models=True)
    sub = tmp_path / "subject-000"
    true = load_model(sub / "true_model.npz")
    frame = read_recording(sub / "recording").frame(0, DepthOptions(max_points=500))
    with np.load(sub / "truth" / "000000.npz", allow_pickle=False) as z:
        theta = np.array(z["theta"], float)
    rough = theta.copy()
    rough[6:] = 0.0
    wrist = [true.dof_names.index(n) for n in ("wrist-dev", "wrist-flex")]
    fingers = [i for i in range(6, true.n_dofs) if i not in wrist]
    res = fit_subject(true, [frame], init=rough, search_articulation=True, search_budget_s=None)
    assert res.report["init"] == "user+search"
    assert res.report["rmse_mm"] < 0.1, res.report["rmse_mm"]
    assert np.degrees(np.abs(res.thetas[0][fingers] - theta[fingers])).max() < 1.0
    plain = fit_subject(true, [frame], init=rough)
    assert plain.report["rmse_mm"] > 1.0          # the search is what finds it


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
    surf = surface_for(res.model)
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
    """`handstudio fit --model TRUE` of a noise-free synthetic frame: the fit meets the
    documented accuracy (RMSE < 0.1 mm; measured 0.03 mm) and the report's ground-truth
    scores are those of its pose: the joint error recomputed here from the truth file is
    the reported one, and the true pose scores 0."""
    from dataclasses import replace

    from handstudio.engine.data.ground_truth import score_result

    data = tmp_path / "syn"
    assert main(["synth", str(data), "--subjects", "1", "--frames", "1", "--kind", "2.5d",
                 "--noise", "0", "--seed", "5", "--write-true-models", "--quiet"]) == 0
    rec = data / "subject-000" / "recording"
    out = tmp_path / "fit.npz"
    assert main(["fit", str(rec), "--model", str(data / "subject-000" / "true_model.npz"),
                 "--points", "500", "--out", str(out), "--quiet"]) == 0
    res = load_result(out)
    assert res.report["rmse_mm"] < 0.1, res.report["rmse_mm"]
    gt = res.report["ground_truth"]
    assert gt["frames_scored"] == 1
    with np.load(data / "subject-000" / "truth" / "000000.npz", allow_pickle=False) as z:
        theta = np.array(z["theta"], float)
    joints = res.model.dof_bone >= 0
    assert gt["joint_mae_deg"] == pytest.approx(
        np.degrees(np.abs(res.thetas[0][joints] - theta[joints])).mean(), rel=1e-9)
    assert gt["joint_mae_deg"] > 0 and gt["mesh_rmse_mm"] > 0
    exact = score_result(replace(res, thetas=theta[None], beta=res.model.default_beta()))
    for k in ("mesh_rmse_mm", "mesh_max_mm", "joint_mae_deg"):
        assert exact[k] < 1e-6, (k, exact[k])
    # the true surface points against the level-3 limit mesh: its flat triangles (~0.01 mm)
    assert exact["surface_rmse_mm"] < 0.05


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
    surf = surface_for(model)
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
    """Each background refinement is awaited before the next frame (its thread joined, no
    time limit), so which keyframes it used and when its beta is adopted do not depend on
    the machine's scheduling: the same run on every machine."""
    cam = camera_preset("kinect2")
    tr = Tracker(model, refine_beta=True, keyframe_every=3, max_keyframes=4)
    errs, versions = [], []
    try:
        for i in range(18):
            th = model.zero_pose()
            th[0:3] = [np.pi, 0, 0.2 * np.sin(0.3 * i)]
            th[3:6] = [0.01 * np.sin(0.2 * i), 0, 0.5]
            for name in ("index-mcp-flex", "middle-mcp-flex", "ring-mcp-flex", "pinky-mcp-flex"):
                th[model.dof_names.index(name)] = 0.4 + 0.3 * np.sin(0.25 * i)
            s = tr.step(_synthetic_frame(model, th, beta=1.05, n=500, seed=i, camera=cam))
            errs.append(s.rmse_mm)
            versions.append(s.beta_version)
            if tr._worker is not None:
                tr._worker.join()           # the refinement this frame started, if any
        assert np.median(errs[-5:]) < 1.0
        assert tr.refine_error is None
        # keyframes at frames 3, 6, 9, ...: the first refinement needs two, so the first
        # new beta is adopted at the step after frame 6, then one after every keyframe
        assert versions[6] == 1 and versions[-1] == 4, versions
        assert abs(tr.beta[0] - 1.05) < 0.02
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
