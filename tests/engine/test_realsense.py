"""RealSense without a camera: the SDK's software_device and recorder make the frames, the
SDK's playback checks what HandStudio reads (engine.formats.realsense_file, engine.data.realsense)."""
from __future__ import annotations

import sqlite3
import threading

import numpy as np
import pytest

from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.data.camera import Camera, camera_preset
from handstudio.engine.data.depth import DepthOptions
from handstudio.engine.data.inputs import load_frame
from handstudio.engine.data.realsense import (INSTALL_HINT, RealSenseSource, SDKRecorder,
                                              SoftwareCamera, import_pyrealsense2, list_devices,
                                              realsense_available)
from handstudio.engine.data.sources import CallbackSource, Recorder, ReplaySource
from handstudio.engine.formats.realsense_file import read_realsense, write_bag
from handstudio.engine.formats.recording import open_recording, read_dataset, read_subject

NO_SDK = realsense_available()
needs_sdk = pytest.mark.skipif(NO_SDK is not None, reason=f"pyrealsense2 not usable: {NO_SDK}")
CAM = Camera(64, 48, 50.0, 51.0, 31.5, 23.5, (0.1, -0.05, 0.001, 0.002, 0.01), 1.25e-4, "test",
             "inverse_brown_conrady")


def depth_frames(n=6, cam=CAM):
    """n depth images in metres: a tilted plane with a bump, changing over time."""
    v, u = np.mgrid[0:cam.height, 0:cam.width]
    out = []
    for i in range(n):
        z = 0.45 + 0.0008 * u + 0.0005 * v + 0.002 * i
        z = z - 0.03 * np.exp(-((u - 30 - i) ** 2 + (v - 24) ** 2) / 60.0)
        z[:3, :5] = 0                                  # some pixels without a reading
        out.append(z)
    return out


def counts(z, unit):
    return np.rint(np.where(z > 0, z, 0) / unit).astype(np.uint16)


def sdk_playback(rs, path):
    """Every depth frame of a recording as the SDK plays it back: (intrinsics, scale,
    [(uint16 array, timestamp ms)])."""
    ctx = rs.context()
    dev = ctx.load_device(str(path))
    dev.as_playback().set_real_time(False)
    sensor = dev.query_sensors()[0]
    prof = sensor.get_stream_profiles()[0]
    intr = prof.as_video_stream_profile().get_intrinsics()
    scale = sensor.as_depth_sensor().get_depth_scale()
    q = rs.frame_queue(1000, keep_frames=True)
    sensor.open(prof)
    sensor.start(q)
    frames = []
    try:
        while True:
            try:
                f = q.wait_for_frame(3000)
            except RuntimeError:
                break
            frames.append((np.asanyarray(f.get_data()).copy(), f.get_timestamp()))
    finally:
        sensor.stop()
        sensor.close()
    return intr, scale, frames


def record_with_sdk(path, depths, cam=CAM, dt=1 / 30):
    src = CallbackSource(lambda i, t: depths[i].astype(np.float32) if i < len(depths) else None,
                         cam, 1 / dt, speed=0, name="test frames")
    rec = SDKRecorder(path, src)
    src.start()
    src._thread.join()
    rec.close()
    assert src.error is None and rec.written == len(depths)
    return path


# ---- cameras ------------------------------------------------------------------------------
@needs_sdk
@pytest.mark.parametrize("model", ["brown_conrady", "inverse_brown_conrady", "modified_brown_conrady"])
def test_distortion_models_project_and_deproject_as_librealsense(model):
    rs = import_pyrealsense2()
    from handstudio.engine.data.realsense import rs_intrinsics
    cam = Camera(640, 480, 475.0, 476.0, 313.0, 245.0, (0.14, 0.12, 0.004, 0.003, 0.05), 1e-3,
                 "x", model)
    intr = rs_intrinsics(rs, cam)
    rng = np.random.default_rng(0)
    pts = np.c_[rng.uniform(-0.25, 0.25, (20, 2)), rng.uniform(0.4, 0.8, 20)]
    ours = cam.project(pts)
    sdk = np.array([rs.rs2_project_point_to_pixel(intr, list(p)) for p in pts])
    np.testing.assert_allclose(ours, sdk, atol=2e-3)           # pixels (the SDK works in float32)
    if model != "modified_brown_conrady":                       # the SDK refuses to deproject it
        px = rng.uniform([0, 0], [640, 480], (20, 2))
        ours = cam.undistort_pixels(px)
        sdk = np.array([rs.rs2_deproject_pixel_to_point(intr, list(p), 1.0)[:2] for p in px])
        np.testing.assert_allclose(ours, sdk, atol=2e-5)


# ---- recordings ---------------------------------------------------------------------------
@needs_sdk
def test_sdk_recording_reads_the_same_as_the_sdk_plays_it(tmp_path):
    rs = import_pyrealsense2()
    depths = depth_frames()
    path = record_with_sdk(tmp_path / "capture.db3", depths)
    rec = read_realsense(path)
    intr, scale, played = sdk_playback(rs, path)
    assert rec.container == "ros2" and len(rec) == len(played) == len(depths)
    c = rec.camera
    assert (c.width, c.height) == (intr.width, intr.height) == (64, 48)
    np.testing.assert_allclose([c.fx, c.fy, c.cx, c.cy], [intr.fx, intr.fy, intr.ppx, intr.ppy])
    np.testing.assert_allclose(c.distortion, intr.coeffs, rtol=1e-6)
    assert c.distortion_model == "inverse_brown_conrady" and "inverse" in str(intr.model).lower()
    assert c.depth_unit_m == pytest.approx(scale, rel=1e-6)
    for i, (z, (sdk, t_ms)) in enumerate(zip(depths, played)):
        np.testing.assert_array_equal(sdk, counts(z, CAM.depth_unit_m))
        np.testing.assert_array_equal(np.rint(rec.depth(i) / c.depth_unit_m), sdk)
        assert rec.timestamps[i] == pytest.approx((t_ms - played[0][1]) * 1e-3, abs=1e-6)
    assert rec.meta["timestamps"] == "frame timestamps"
    np.testing.assert_allclose(np.diff(rec.timestamps), 1 / 30, atol=1e-6)


@needs_sdk
def test_ros1_bag_written_by_rosbags_plays_in_the_sdk_and_reads_the_same(tmp_path):
    rs = import_pyrealsense2()
    depths = depth_frames(5)
    times = [0.0, 0.04, 0.07, 0.1, 0.2]
    path = write_bag(tmp_path / "viewer.bag", CAM, depths, times, device_name="Intel RealSense SR305",
                     serial="123")
    rec = read_realsense(path)
    intr, scale, played = sdk_playback(rs, path)
    assert rec.container == "ros1" and len(rec) == len(played) == 5
    assert rec.device["Name"] == "Intel RealSense SR305" and rec.device["Serial Number"] == "123"
    np.testing.assert_allclose([rec.camera.fx, rec.camera.cx], [intr.fx, intr.ppx])
    assert "inverse" in str(intr.model).lower() and rec.camera.distortion_model == "inverse_brown_conrady"
    assert rec.camera.depth_unit_m == pytest.approx(scale, rel=1e-6)
    for i, (sdk, t_ms) in enumerate(played):
        np.testing.assert_array_equal(np.rint(rec.depth(i) / rec.camera.depth_unit_m), sdk)
        assert t_ms == pytest.approx(1000 * times[i], abs=1e-3)
    np.testing.assert_allclose(rec.timestamps, times, atol=1e-6)


@pytest.mark.parametrize("compression", ["lz4", "bz2"])
def test_compressed_bag_reads_like_the_uncompressed_one(tmp_path, compression):
    """Compressed chunks decompress (bounded) to the same frames; their timestamps come from
    the message times. (Not compared with the SDK: its reader refuses rosbags' lz4 chunks
    and crashes on bz2 ones; RealSense itself writes lz4.)"""
    depths = depth_frames(3)
    plain = read_realsense(write_bag(tmp_path / "a.bag", CAM, depths, [0, 0.1, 0.3]))
    packed = read_realsense(write_bag(tmp_path / "b.bag", CAM, depths, [0, 0.1, 0.3],
                                      compression=compression))
    assert plain.meta["timestamps"] == "frame timestamps" and packed.meta["timestamps"] == "message times"
    np.testing.assert_allclose(packed.timestamps, plain.timestamps, atol=1e-6)
    for i in range(3):
        np.testing.assert_array_equal(packed.depth(i), plain.depth(i))


def test_a_chunk_that_decompresses_too_far_is_refused(tmp_path, monkeypatch):
    import handstudio.engine.formats.realsense_file as rsbag
    path = write_bag(tmp_path / "z.bag", CAM, depth_frames(2), compression="bz2")
    monkeypatch.setattr(rsbag, "MAX_CHUNK_BYTES", 1000)
    with pytest.raises(HandStudioError, match="decompresses to more than") as e:
        rsbag.read_realsense(path).depth(0)
    assert str(path) in str(e.value)


def test_recordings_open_everywhere_a_recording_folder_does(tmp_path):
    depths = depth_frames(4)
    sub = tmp_path / "dataset" / "alice"
    sub.mkdir(parents=True)
    write_bag(sub / "take1.bag", CAM, depths)
    write_bag(tmp_path / "dataset" / "bob.bag", CAM, depths[:2])
    ds = read_dataset(tmp_path / "dataset")
    assert [(s.name, s.n_frames) for s in ds] == [("alice", 4), ("bob", 2)]
    assert read_subject(sub).recordings[0].path == sub / "take1.bag"
    rec = open_recording(sub / "take1.bag")
    every2 = rec.subset(range(0, 4, 2))
    assert len(every2) == 2 and every2.frame_ref(1).endswith("take1.bag#2")
    fr = load_frame(every2.frame_ref(1), options=DepthOptions(segmentation="none", max_points=None))
    ref = rec.frame(2, DepthOptions(segmentation="none", max_points=None))
    np.testing.assert_array_equal(fr.points, ref.points)
    assert fr.source == rec.frame_ref(2)
    # replay at the recording's own timestamps, as fast as frames load
    src = ReplaySource(sub / "take1.bag", speed=0, options=DepthOptions(segmentation="none"))
    got = []
    src.add_listener(lambda s: got.append(s.timestamp))
    src.start()
    src._thread.join()
    assert src.error is None and src.finished
    np.testing.assert_allclose(got, rec.timestamps)


def test_bad_recording_files_say_what_is_wrong(tmp_path):
    write_bag(tmp_path / "good.bag", CAM, depth_frames(2))
    good = (tmp_path / "good.bag").read_bytes()
    cases = {"empty.bag": b"", "text.bag": b"hello world, not a bag", "cut.bag": good[: len(good) // 2],
             "noise.db3": b"SQLite format 3\x00" + bytes(range(256)) * 8}
    for name, data in cases.items():
        p = tmp_path / name
        p.write_bytes(data)
        with pytest.raises(HandStudioError) as e:
            read_realsense(p)
        assert str(p) in str(e.value) and "\n" not in str(e.value), str(e.value)
    # a valid SQLite file without RealSense topics
    p = tmp_path / "other.db3"
    con = sqlite3.connect(p)
    con.execute("CREATE TABLE topics(id INTEGER PRIMARY KEY, name TEXT, type TEXT)")
    con.execute("CREATE TABLE messages(id INTEGER PRIMARY KEY, topic_id INTEGER, timestamp INTEGER, data BLOB)")
    con.execute("INSERT INTO topics VALUES (1, '/chatter', 'std_msgs/msg/String')")
    con.commit()
    con.close()
    with pytest.raises(HandStudioError, match="no depth stream"):
        read_realsense(p)
    with pytest.raises(HandStudioError, match="no such file"):
        read_realsense(tmp_path / "missing.db3")


@needs_sdk
def test_a_frame_of_the_wrong_size_is_refused(tmp_path):
    """A recording whose frames do not match its stream's size (hand-edited) says so."""
    path = record_with_sdk(tmp_path / "c.db3", depth_frames(2))
    con = sqlite3.connect(path)
    con.execute("UPDATE topics SET name = name")          # (the file is writable SQLite)
    tid = con.execute("SELECT id FROM topics WHERE name LIKE '%compressedDepth'").fetchone()[0]
    other = record_with_sdk(tmp_path / "small.db3", depth_frames(1, CAM.with_(width=32, height=24,
                                                                              cx=15.5, cy=11.5)),
                            cam=CAM.with_(width=32, height=24, cx=15.5, cy=11.5))
    small = sqlite3.connect(other).execute(
        "SELECT m.data FROM messages m JOIN topics t ON m.topic_id = t.id "
        "WHERE t.name LIKE '%compressedDepth' LIMIT 1").fetchone()[0]
    con.execute("UPDATE messages SET data = ? WHERE topic_id = ? AND id = (SELECT MIN(id) FROM "
                "messages WHERE topic_id = ?)", (small, tid, tid))
    con.commit()
    con.close()
    rec = read_realsense(path)
    with pytest.raises(HandStudioError, match="32 x 24"):
        rec.depth(0)
    rec.depth(1)


# ---- the live source ------------------------------------------------------------------------
@needs_sdk
def test_devices_lists_what_the_sdk_sees():
    devs = list_devices()
    assert isinstance(devs, list)
    for d in devs:                                    # (no camera on CI: usually empty)
        assert {"name", "serial", "product_line", "firmware", "usb"} <= set(d)


@needs_sdk
def test_live_source_streams_the_device_camera_and_ends_with_a_message_when_frames_stop(tmp_path):
    cam = camera_preset("sr305").with_(distortion=(0.1, 0.05, 0.001, 0.001, 0.02),
                                       distortion_model="inverse_brown_conrady")
    fake = SoftwareCamera(cam, name="Intel RealSense SR305", serial="SR305-1")
    src = RealSenseSource(device=fake.device, filters=("decimation",), timeout_s=3.0,
                          options=DepthOptions(segmentation="none", max_points=500))
    folder = Recorder(tmp_path / "folder", src)
    rec = SDKRecorder(tmp_path / "live.db3", src)
    src.start()
    depths = depth_frames(5, cam)
    for i, z in enumerate(depths):
        fake.push(z, i / 30)
        while src.frame_count < i + 1 and src.is_running:
            src.wait_for_frame(timeout=1.0, after=i)
        assert src.frame_count == i + 1, src.error
    fr = src.latest()
    # decimation by 2: the SDK's intrinsics of the decimated stream, the device's model
    assert fr.camera.shape == (240, 320) and src.camera.name == "Intel RealSense SR305 SR305-1"
    assert fr.camera.distortion_model == "inverse_brown_conrady"
    assert fr.camera.depth_unit_m == pytest.approx(cam.depth_unit_m, rel=1e-6)
    src._thread.join()                              # no more frames: the source gives up
    assert not src.is_running
    assert "stopped sending depth frames" in src.error and "5 frame(s)" in src.error
    folder.close()
    rec.close()
    assert len(folder) == 5 and rec.written == 5      # everything captured is kept
    back = read_realsense(tmp_path / "live.db3")
    assert len(back) == 5 and back.camera.shape == (240, 320)
    assert len(open_recording(tmp_path / "folder")) == 5


def test_missing_sdk_names_the_package_and_the_library(monkeypatch):
    import builtins
    real = builtins.__import__

    def fake(name, *a, **k):
        if name == "pyrealsense2":
            raise ImportError("libusb-1.0.so.0: cannot open shared object file: No such file")
        return real(name, *a, **k)

    monkeypatch.setattr(builtins, "__import__", fake)
    with pytest.raises(HandStudioError) as e:
        import_pyrealsense2()
    msg = str(e.value)
    assert "pyrealsense2" in msg and "libusb-1.0-0" in msg and "libusb-1.0 is missing" in msg
    assert realsense_available() == msg
    src = RealSenseSource()
    src.start()
    src._thread.join()
    assert src.error.startswith(INSTALL_HINT)


def test_recorder_refuses_to_overwrite(tmp_path):
    p = tmp_path / "x.db3"
    p.write_bytes(b"keep me")
    with pytest.raises(HandStudioError, match="exists"):
        SDKRecorder(p)
    with pytest.raises(HandStudioError, match=".db3"):
        SDKRecorder(tmp_path / "x.bag")
    assert p.read_bytes() == b"keep me"


def test_threads_share_one_open_recording(tmp_path):
    path = write_bag(tmp_path / "t.bag", CAM, depth_frames(6))
    rec = read_realsense(path)
    out, errs = {}, []

    def work(k):
        try:
            out[k] = [rec.depth(i).sum() for i in range(len(rec))]
        except Exception as e:  # noqa: BLE001
            errs.append(e)
    ts = [threading.Thread(target=work, args=(k,)) for k in range(3)]
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    assert not errs and out[0] == out[1] == out[2]


def test_compressed_depth_png_from_another_encoder_decodes_the_same():
    """PNGs the SDK did not write (row filters, other chunking) go through Pillow and give
    the same pixels; a PNG of the wrong size is refused before decoding."""
    import io
    from types import SimpleNamespace

    from PIL import Image

    from handstudio.engine.formats.realsense_file import _decode_compressed
    cam = CAM
    counts16 = counts(depth_frames(1)[0], cam.depth_unit_m)
    buf = io.BytesIO()
    Image.fromarray(counts16).save(buf, format="PNG", optimize=True)
    msg = SimpleNamespace(format="16UC1; compressedDepth png",
                          data=np.frombuffer(b"\0" * 12 + buf.getvalue(), np.uint8))
    np.testing.assert_array_equal(_decode_compressed(msg, cam, "x"), counts16)
    small = io.BytesIO()
    Image.fromarray(counts16[:20, :30]).save(small, format="PNG")
    msg.data = np.frombuffer(b"\0" * 12 + small.getvalue(), np.uint8)
    with pytest.raises(HandStudioError, match="PNG is 30 x 20"):
        _decode_compressed(msg, cam, "x")
