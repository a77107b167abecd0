"""Tracking a recording (engine.fit.tracking.track_recording), the pose sequence file
(engine.files.animation: POSES.npz) and its animated glTF / CSV, the tracker's own pose-only
solve and how it reports a lost hand. Correctness only: nothing here depends on timing."""
from __future__ import annotations

import io
import json
import zipfile

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from handstudio.engine.core.cancel import CancelToken
from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.data.depth import DepthOptions
from handstudio.engine.data.frame import Frame
from handstudio.engine.files import animation as anim
from handstudio.engine.fit.tracking import Tracker, track_recording
from handstudio.engine.formats.recording import open_recording
from handstudio.engine.model.template import load_template

N_FRAMES = 16
OPTS = DepthOptions(max_points=400)


def make_recording(folder, n_frames: int = N_FRAMES, seed: int = 0):
    """A depth recording folder of the synthetic live hand (engine.data.synth, the 'man' of
    `seed`), `n_frames` frames at 30 frames/s of its smooth motion; returns the source (its
    .params: the subject's shape)."""
    from handstudio.engine.data.sources import Recorder
    from handstudio.engine.data.synth import SyntheticLiveSource

    src = SyntheticLiveSource(seed=seed, frame_rate=0, n_frames=n_frames, options=OPTS)
    rec = Recorder(folder, src, kind="depth", frame_rate=30.0)
    src.start()
    src._thread.join(300)
    rec.close()
    assert src.error is None and len(rec) == n_frames
    return src


@pytest.fixture(scope="module")
def model():
    return load_template()


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    folder = tmp_path_factory.mktemp("track") / "take"
    make_recording(folder)
    return folder


@pytest.fixture(scope="module")
def tracked(model, recording):
    return track_recording(model, recording, options=OPTS, max_points=300)


# ---- the tracker --------------------------------------------------------------------------
def _moved(frame, angle=np.pi / 2, shift=(0.06, 0.0, 0.0)):
    R = Rotation.from_rotvec([0.0, 0.0, angle]).as_matrix()
    c = frame.points.mean(0)
    return Frame(points=(frame.points - c) @ R.T + c + shift, normals=frame.normals @ R.T,
                 camera=frame.camera, source="moved")


def test_a_lost_hand_says_when_why_and_after_how_many_frames_it_was_found(model, recording):
    rec = open_recording(recording)
    a = rec.frame(0, OPTS)
    rng = np.random.default_rng(0)
    noise = Frame(points=a.points.mean(0) + rng.uniform(-0.15, 0.15, (300, 3)), source="noise")
    tr = Tracker(model, max_points=300)
    try:
        first = tr.step(a, index=10)
        assert first.reinitialised and first.reinit_cause == "first frame" and not first.lost
        assert first.found_after == 0 and first.index == 10
        again = tr.step(a, index=11)
        assert not again.reinitialised and again.reinit_cause is None and again.found_after is None
        gone = tr.step(noise, index=12)              # no hand: lost, and stays lost
        assert gone.reinitialised and gone.lost and gone.reinit_cause.startswith("lost: MAE ")
        assert tr.lost_since["frame"] == 12 and tr.lost_since["found_after"] is None
        still = tr.step(noise, index=13)
        assert still.lost and still.found_after is None and tr.lost_since["frame"] == 12
        back = tr.step(_moved(a), index=15)          # the hand, turned and moved
        assert back.reinitialised and not back.lost and back.found_after == 3
    finally:
        tr.close()
    assert tr.lost_since is None
    assert [(e["frame"], e["found_after"]) for e in tr.events] == [(10, 0), (12, 3)]
    assert tr.events[1]["cause"] == gone.reinit_cause


# ---- a recording ---------------------------------------------------------------------------
def test_every_frame_of_the_recording_is_tracked_in_order(tracked, recording):
    seq = tracked
    rec = open_recording(recording)
    assert seq.n_frames == N_FRAMES and seq.complete
    assert list(seq.indices) == list(range(N_FRAMES))
    np.testing.assert_allclose(seq.timestamps, rec.timestamps - rec.timestamps[0])
    assert np.all(np.isfinite(seq.thetas)) and seq.thetas.shape == (N_FRAMES, seq.model.n_dofs)
    r = seq.report
    assert r["frames_tracked"] == N_FRAMES and r["frames_dropped"] == 0
    assert r["frames_tracked"] + r["frames_dropped"] + r["frames_without_hand"] == r["frames_selected"]
    assert r["initialised_frame"] == 0 and seq.reinitialised[0] and seq.causes[0] == "first frame"
    assert r["rmse_mm"]["median"] == pytest.approx(float(np.median(seq.rmse_mm)))
    assert r["mae_mm"]["p90"] == pytest.approx(float(np.percentile(seq.mae_mm, 90)))
    assert np.median(seq.mae_mm) < 3.0                 # on the hand
    assert [p["frame"] for p in r["per_frame"]] == list(range(N_FRAMES))


def test_frames_decoded_in_a_process_a_thread_or_here_give_the_same_poses(model, recording,
                                                                            tracked):
    sel = [1, 3, 4, 8]
    seqs = {p: track_recording(model, recording, indices=sel, options=OPTS, max_points=300,
                               prefetch=p) for p in ("process", "thread", "none")}
    for p, seq in seqs.items():
        assert list(seq.indices) == sel, p
        np.testing.assert_array_equal(seq.thetas, seqs["none"].thetas)
    assert seqs["process"].timestamps[0] == 0.0


def test_realtime_tracked_dropped_and_without_hand_add_up(model, recording):
    seq = track_recording(model, recording, options=OPTS, max_points=300, realtime=True)
    r = seq.report
    assert r["frames_tracked"] + r["frames_dropped"] + r["frames_without_hand"] == N_FRAMES
    assert seq.n_frames == r["frames_tracked"] >= 1 and r["realtime"]
    assert np.all(np.diff(seq.indices) > 0) and seq.indices[-1] == N_FRAMES - 1


def test_a_cancelled_track_keeps_a_valid_partial_sequence(model, recording, tmp_path):
    token = CancelToken()

    def progress(step, total, info):
        if step == 5:
            token.cancel()

    seq = track_recording(model, recording, options=OPTS, max_points=300, progress=progress,
                          cancel=token)
    assert seq.n_frames == 5 and not seq.complete and seq.report["stopped"] == "cancelled"
    out = anim.save_poses(seq, tmp_path / "part.npz")
    back = anim.load_poses(out)
    assert back.n_frames == 5 and not back.complete
    np.testing.assert_array_equal(back.thetas, seq.thetas)


def test_the_pose_file_round_trips(tracked, tmp_path):
    p = anim.save_poses(tracked, tmp_path / "poses.npz")
    assert anim.is_pose_file(p)
    back = anim.load_poses(p)
    for k in ("thetas", "betas", "beta", "indices", "timestamps", "rmse_mm", "mae_mm",
              "iterations", "reinitialised"):
        np.testing.assert_array_equal(getattr(back, k), getattr(tracked, k), err_msg=k)
    assert back.causes == tracked.causes and back.events == tracked.events
    assert back.report["frames_tracked"] == N_FRAMES and back.complete
    assert back.model.n_dofs == tracked.model.n_dofs
    with zipfile.ZipFile(p) as z:                   # plain arrays, nothing pickled
        for name in z.namelist():
            np.load(io.BytesIO(z.read(name)), allow_pickle=False)


# ---- hostile pose files ----------------------------------------------------------------------
def _rewrite(src, dst, change: dict):
    """Copy the .npz `src` to `dst` with members replaced (name -> array) or removed (None)."""
    with zipfile.ZipFile(src) as z, zipfile.ZipFile(dst, "w") as w:
        for name in z.namelist():
            key = name[:-4]
            if key in change:
                if change[key] is None:
                    continue
                if isinstance(change[key], bytes):
                    w.writestr(name, change[key])
                    continue
                buf = io.BytesIO()
                np.save(buf, change[key])
                w.writestr(name, buf.getvalue())
            else:
                w.writestr(name, z.read(name))
    return dst


def _npy_header(shape) -> bytes:
    """A .npy header declaring float64 `shape`, with no data after it."""
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": "<f8", "fortran_order": False,
                                               "shape": tuple(shape)})
    return buf.getvalue()


@pytest.fixture(scope="module")
def pose_file(tracked, tmp_path_factory):
    return anim.save_poses(tracked, tmp_path_factory.mktemp("poses") / "poses.npz")


@pytest.mark.parametrize("case, words", [
    ("thetas_wide", "expected (frames, "),
    ("betas_short", "shape"),
    ("nan_theta", "NaN or infinite"),
    ("inf_timestamp", "NaN or infinite"),
    ("time_backwards", "timestamps must increase"),
    ("missing", "incomplete"),
    ("kind", "not a pose sequence"),
    ("huge", "frames (limit"),
    ("version", "version 7 is not supported"),
])
def test_a_hostile_pose_file_says_what_is_wrong(pose_file, tracked, tmp_path, case, words):
    F, D = tracked.n_frames, tracked.model.n_dofs
    th = np.asarray(tracked.thetas)
    change = {
        "thetas_wide": {"thetas": np.zeros((F, D + 3))},
        "betas_short": {"betas": np.zeros((F - 1, tracked.model.K))},
        "nan_theta": {"thetas": np.where(np.arange(D) == 4, np.nan, th)},
        "inf_timestamp": {"timestamps": np.r_[tracked.timestamps[:-1], np.inf]},
        "time_backwards": {"timestamps": tracked.timestamps[::-1].copy()},
        "missing": {"causes": None},
        "kind": {"kind": np.array("handstudio-zebra")},
        "huge": {"thetas": _npy_header((anim.MAX_FRAMES + 1, D))},
        "version": {"format_version": np.array(7)},
    }[case]
    bad = _rewrite(pose_file, tmp_path / "bad.npz", change)
    with pytest.raises(HandStudioError) as exc:
        anim.load_poses(bad)
    text = str(exc.value)
    assert words in text and str(bad) in text and "\n" not in text


def test_a_fit_result_or_garbage_is_not_a_pose_file(tmp_path):
    g = tmp_path / "junk.npz"
    g.write_bytes(b"not a zip at all")
    assert not anim.is_pose_file(g)
    with pytest.raises(HandStudioError, match="junk.npz"):
        anim.load_poses(g)


# ---- the animated glTF and the CSV -----------------------------------------------------------
def _animation(data: bytes):
    import pygltflib as g

    from tests.glb_reader import accessor_array

    doc = g.GLTF2.load_from_bytes(data)
    blob = doc.binary_blob()
    return doc, (lambda i: accessor_array(doc, blob, i))


def test_the_animated_glb_has_one_key_per_tracked_frame_at_its_timestamp(tracked):
    data = anim.animated_glb_bytes(tracked, level=1)
    doc, acc = _animation(data)
    assert len(doc.animations) == 1 and doc.animations[0].name == anim.ANIMATION_NAME
    a = doc.animations[0]
    B = tracked.model.n_bones
    assert len(a.channels) == 2 + B
    targets = {(c.target.node, c.target.path) for c in a.channels}
    assert {(j, "rotation") for j in doc.skins[0].joints} <= targets
    for s in a.samplers:
        t = acc(s.input)
        assert len(t) == tracked.n_frames and s.interpolation == "LINEAR"
        np.testing.assert_allclose(t, tracked.timestamps - tracked.timestamps[0], atol=1e-6)
        assert len(acc(s.output)) == tracked.n_frames


def test_the_animated_glb_plays_each_frames_tracked_pose(tracked):
    """Skinning the GLB's own arrays at key k puts the vertices on the engine's posed limit
    mesh of frame k (tracked theta_k, final beta)."""
    from handstudio.engine.files.export import GLTF_FROM_ENGINE, posed_limit_mesh
    from tests.glb_reader import read_glb_arrays, skin_glb_vertices

    data = anim.animated_glb_bytes(tracked, level=1)
    doc, acc = _animation(data)
    arr = read_glb_arrays(data)
    for k in (0, tracked.n_frames // 2, tracked.n_frames - 1):
        keyed = {}
        for ch in doc.animations[0].channels:
            vals = acc(doc.animations[0].samplers[ch.sampler].output).astype(float)
            keyed.setdefault(ch.target.node, {})[ch.target.path] = vals[k]
        X = skin_glb_vertices(dict(arr, animation=keyed))
        P, _, _ = posed_limit_mesh(tracked.model, tracked.thetas[k], tracked.beta, 1)
        assert np.linalg.norm(X @ GLTF_FROM_ENGINE - P, axis=1).max() < 2e-3, k


def test_rotation_keys_turn_the_short_way(model):
    """A hand turning a full circle about the camera axis: each key's quaternion is the one
    of its two signs nearest the key before (a glTF player interpolates the 4 numbers), and
    every key is a unit quaternion of the frame's rotation."""
    F = 37
    thetas = np.tile(model.zero_pose(), (F, 1))
    angles = np.linspace(0.0, 2 * np.pi * 35 / 36, F)
    thetas[:, :3] = np.outer(angles, [0.0, 0.0, 1.0])
    tracks = anim.pose_tracks(model, thetas, model.default_beta())
    q = tracks["rotation"]
    assert np.all(np.sum(q[1:] * q[:-1], axis=1) > 0.9)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-12)
    R = Rotation.from_quat(q).as_matrix()
    np.testing.assert_allclose(R, Rotation.from_rotvec(thetas[:, :3]).as_matrix(), atol=1e-9)
    assert np.all(np.sum(tracks["bones"][1:] * tracks["bones"][:-1], axis=-1) > 0.9)


def test_the_khronos_validator_accepts_the_animated_glb(tracked, tmp_path):
    from tests.engine.test_export import validate_glbs

    out = anim.write_animated_glb(tmp_path / "hand.glb", tracked, level=1)
    rep = validate_glbs([out])[0]
    assert rep["issues"]["numErrors"] == 0, rep["issues"]["messages"]
    assert rep["issues"]["numWarnings"] == 0, rep["issues"]["messages"]
    assert rep["issues"]["numInfos"] == 0 and rep["issues"]["numHints"] == 0, \
        rep["issues"]["messages"]
    assert rep["info"]["animationCount"] == 1 and rep["info"]["hasSkins"]


def test_the_csv_has_a_row_per_tracked_frame_with_the_poses_by_dof_name(tracked):
    import csv

    rows = list(csv.DictReader(io.StringIO(anim.poses_csv(tracked))))
    assert len(rows) == tracked.n_frames
    m = tracked.model
    for f in (0, tracked.n_frames - 1):
        assert int(rows[f]["frame"]) == tracked.indices[f]
        got = [float(rows[f][n]) for n in m.dof_names]
        np.testing.assert_array_equal(got, tracked.thetas[f])
        assert float(rows[f]["timestamp_s"]) == tracked.timestamps[f]
    assert rows[0]["cause"] == "first frame" and rows[0]["reinitialised"] == "1"


def test_the_report_is_json(tracked):
    text = json.dumps(tracked.report, allow_nan=False, default=float)
    assert json.loads(text)["frames_tracked"] == N_FRAMES
