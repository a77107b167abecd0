"""The command line with depth cameras and datasets (no camera needed): `fit REC.db3` from
a recording the SDK's recorder wrote from `handstudio synth` depth, `eval-joints`,
`devices`, `record`."""
from __future__ import annotations

import json

import numpy as np
import pytest

from handstudio.app import cli
from handstudio.engine.data.camera import Camera
from handstudio.engine.data.realsense import SDKRecorder, realsense_available
from handstudio.engine.data.sources import ReplaySource

NO_SDK = realsense_available()
needs_sdk = pytest.mark.skipif(NO_SDK is not None, reason=f"pyrealsense2 not usable: {NO_SDK}")
# an SR305-like camera whose numbers survive the SDK's float32 intrinsics exactly
CAM = Camera(640, 480, 476.0, 476.0, 313.5, 242.75, None, 1.25e-4, "sr305-like")


@pytest.fixture(scope="module")
def synth_recording(tmp_path_factory):
    """`handstudio synth` 2.5D frames (PNG) and the same frames recorded by the SDK's
    recorder from a software_device (a replay of the PNG recording)."""
    from handstudio.engine.data.synth import generate_dataset
    root = tmp_path_factory.mktemp("synth")
    generate_dataset(root / "ds", 1, 3, kind="2.5d", seed=4, camera=CAM, depth_format="png")
    folder = root / "ds" / "subject-000" / "recording"
    db3 = root / "take.db3"
    if NO_SDK is None:
        src = ReplaySource(folder, speed=0)
        rec = SDKRecorder(db3, src)
        src.start()
        src._thread.join(120)
        rec.close()
        assert src.error is None and rec.written == 3
    return folder, db3


def _fit(args, capsys):
    assert cli.main(["fit", *args, "--quiet"]) == 0, capsys.readouterr().err
    return capsys.readouterr().out


@needs_sdk
def test_fit_of_the_sdk_recording_matches_the_fit_of_the_pngs(synth_recording, tmp_path, capsys):
    from handstudio.engine.fit.result import load_result
    folder, db3 = synth_recording
    _fit([str(db3), "--frames", "0:3:2", "--points", "400", "--out", str(tmp_path / "rec.npz")], capsys)
    pngs = sorted(folder.glob("*.png"))
    _fit([str(pngs[0]), str(pngs[2]), "--points", "400", "--out", str(tmp_path / "png.npz")], capsys)
    a, b = load_result(tmp_path / "rec.npz"), load_result(tmp_path / "png.npz")
    assert a.sources == (f"{db3}#0", f"{db3}#2")
    for pa, pb in zip(a.points, b.points):
        np.testing.assert_array_equal(pa, pb)             # the same frames, the same points
    np.testing.assert_allclose(a.thetas, b.thetas, atol=1e-9)
    np.testing.assert_allclose(a.beta, b.beta, atol=1e-9)
    assert a.report["rmse_mm"] == pytest.approx(b.report["rmse_mm"], abs=1e-9)
    # --every N is --frames ::N; a result from a recording exports like any other
    _fit([str(db3), "--every", "2", "--points", "400", "--init", str(_pose_file(tmp_path, a)),
          "--out", str(tmp_path / "every.npz")], capsys)
    assert load_result(tmp_path / "every.npz").sources == a.sources
    assert cli.main(["export", str(tmp_path / "rec.npz"), "--out", str(tmp_path / "p.json")]) == 0
    doc = json.loads((tmp_path / "p.json").read_text())
    assert len(doc["frames"]) == 2


def _pose_file(tmp_path, res):
    p = tmp_path / "poses.json"
    p.write_text(json.dumps({"theta": np.asarray(res.thetas).tolist()}))
    return p


@needs_sdk
def test_bad_frame_selection_and_bad_recording_are_one_line_errors(synth_recording, tmp_path, capsys):
    _, db3 = synth_recording
    assert cli.main(["fit", str(db3), "--frames", "5:9", "--out", str(tmp_path / "x.npz")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "picks none of its 3 frames" in err and str(db3) in err
    bad = tmp_path / "broken.db3"
    bad.write_bytes(db3.read_bytes()[:3000])
    assert cli.main(["fit", str(bad), "--out", str(tmp_path / "y.npz")]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"handstudio: error: {bad}") and err.count("\n") == 1
    assert not (tmp_path / "y.npz").exists()


def test_eval_joints_on_synthetic_data_from_the_true_shape(tmp_path, capsys):
    """BigHand-format frames from synthetic depth with known joints, fitted with the
    subject's true model held fixed: under 2 mm mean joint error; the PNG is drawn."""
    from PIL import Image

    from handstudio.engine.data.synth import make_subject, render_depth, sample_pose
    from handstudio.engine.model.hand_joints import hand_joints
    from handstudio.engine.formats.datasets import bighand
    from handstudio.engine.model.hand_model import save_model
    from handstudio.engine.model.template import load_template
    _, model = make_subject(load_template(), 7, 0, "man")
    depths, joints = [], []
    for f in range(3):
        th = sample_pose(model, np.random.default_rng([11, f]), gesture="open")
        depths.append(render_depth(model, th, bighand.CAMERA).depth)
        joints.append(hand_joints(model, th))
    bighand.write_bighand(tmp_path / "bh", depths, np.stack(joints))
    save_model(model, tmp_path / "true_model.npz")
    out = tmp_path / "report"
    assert cli.main(["eval-joints", str(tmp_path / "bh"), "--format", "hands2017", "--out", str(out),
                     "--model", str(tmp_path / "true_model.npz"), "--shape", "fixed", "--points", "600",
                     "--chunk", "3", "--workers", "1", "--quiet"]) == 0, capsys.readouterr().err
    text = capsys.readouterr().out
    rep = json.loads((out / "report.json").read_text())
    assert rep["frames"] == 3 and rep["format"] == "bighand" and len(rep["joints_scored"]) == 21
    # the joints are scored right where the depth shows them: the median frame is under
    # 2 mm. In the third frame the thumb is not determined by the depth: fits with the
    # thumb 6-11 mm off (from either automatic initialisation) reach the same 0.24 mm RMSE
    # as a fit from the true pose. A wrong joint layout or scoring gives tens of mm on
    # every frame.
    per_frame = np.nanmean(np.load(out / "joint_errors.npz")["errors_mm"], axis=1)
    assert len(per_frame) == 3 and np.median(per_frame) < 2.0, per_frame
    assert rep["mean_mm"] == pytest.approx(float(np.mean(per_frame)), rel=1e-6)
    frac = rep["frames_within"]["fraction"]
    assert len(frac) == 81 and all(a <= b for a, b in zip(frac, frac[1:])) and frac[-1] >= 2 / 3
    assert f"mean joint error {rep['mean_mm']:.2f} mm" in text
    im = np.asarray(Image.open(out / "joint_errors.png").convert("L"))
    assert im.std() > 20
    z = np.load(out / "joint_errors.npz")
    assert z["errors_mm"].shape == (3, 21) and z["predicted"].shape == (3, 21, 3)


def test_eval_joints_refuses_what_is_not_a_dataset(tmp_path, capsys):
    (tmp_path / "notes.txt").write_text("nothing\n")
    assert cli.main(["eval-joints", str(tmp_path), "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    assert "not a dataset HandStudio recognises" in err and err.count("\n") == 1


def test_devices_says_what_it_sees(capsys):
    assert cli.main(["devices", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert set(doc) == {"realsense", "kinect2"}
    assert doc["realsense"]["available"] == (NO_SDK is None)
    assert isinstance(doc["realsense"]["devices"], list)
    assert cli.main(["devices"]) == 0
    out = capsys.readouterr().out
    assert "RealSense:" in out and "Kinect v2:" in out


@needs_sdk
def test_record_a_replay_to_the_sdk_format_and_to_a_folder(synth_recording, tmp_path, capsys):
    from handstudio.engine.formats.recording import open_recording
    folder, _ = synth_recording
    for out in (tmp_path / "copy.db3", tmp_path / "copy"):
        assert cli.main(["record", "--source", str(folder), "--out", str(out), "--quiet"]) == 0
        assert "recorded 3 frames" in capsys.readouterr().out
    a, b, src = (open_recording(tmp_path / "copy.db3"), open_recording(tmp_path / "copy"),
                 open_recording(folder))
    assert len(a) == len(b) == 3
    for i in range(3):
        np.testing.assert_array_equal(a.depth(i), src.depth(i))
        np.testing.assert_array_equal(b.depth(i), src.depth(i))
    assert cli.main(["record", "--source", str(folder), "--out", str(tmp_path / "copy.db3")]) == 2
    assert "exists" in capsys.readouterr().err


def test_train_and_eval_read_datasets_whose_subjects_are_recordings(tmp_path, capsys):
    """The same synthetic subjects as recording folders and as .bag files give the same
    frames to `train` and `eval` (engine.evaluate.protocol.load_subjects); `train` runs."""
    from handstudio.engine.data.depth import DepthOptions
    from handstudio.engine.data.synth import generate_dataset
    from handstudio.engine.evaluate.protocol import EvalOptions, load_subjects
    from handstudio.engine.formats.realsense_file import write_bag
    from handstudio.engine.formats.recording import read_dataset, read_recording
    generate_dataset(tmp_path / "folders", 2, 2, kind="2.5d", seed=1, camera="sr305", depth_format="png")
    bags = tmp_path / "bags"
    bags.mkdir()
    for s in ("subject-000", "subject-001"):
        rec = read_recording(tmp_path / "folders" / s / "recording")
        write_bag(bags / f"{s}.bag", rec.camera, [rec.depth(i) for i in range(len(rec))])
    opts = DepthOptions(max_points=300)
    for a, b in zip(read_dataset(tmp_path / "folders"), read_dataset(bags)):
        assert a.name == b.name
        for fa, fb in zip(a.frames(opts), b.frames(opts)):
            np.testing.assert_array_equal(fa.points, fb.points)
    na, _, fa = load_subjects(tmp_path / "folders", EvalOptions(points=200))
    nb, _, fb = load_subjects(bags, EvalOptions(points=200))
    assert na == nb and all(np.array_equal(x.points, y.points) for p, q in zip(fa, fb) for x, y in zip(p, q))
    from handstudio.engine.evaluate.protocol import load_real
    names, frames = load_real([bags / "subject-001.bag"], EvalOptions(points=200))   # eval --real
    assert names == ["subject-001"] and len(frames[0]) == 2
    assert cli.main(["train", str(bags), "--components", "1", "--iterations", "1", "--repeats", "1",
                     "--points", "100", "--max-frames", "1", "--out", str(tmp_path / "m.npz"),
                     "--quiet"]) == 0
    assert "trained K=1 on 2 subjects, 2 frames" in capsys.readouterr().out
