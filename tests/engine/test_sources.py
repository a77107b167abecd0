"""Frame sources: replay, recording live frames, failure and restart, the Kinect v2 adapter
against a stand-in for pylibfreenect2 (the real driver does not install here)."""
import shutil
import sys
import threading
import types
from pathlib import Path

import numpy as np
import pytest

from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.data.camera import camera_preset
from handstudio.engine.data.depth import DepthOptions
from handstudio.engine.data.sources import (Kinect2Source, Recorder, ReplaySource, Sample,
                                            ThreadedSource, kinect_available)
from handstudio.engine.formats.recording import RecordingWriter, read_recording

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "sr305-right-open-hand"
FAST = DepthOptions(max_points=200)


def _collect(src):
    """Every sample of a source that ends by itself (the thread is awaited, not raced
    against a time limit: a hang is pytest's timeout)."""
    got = []
    src.add_listener(lambda s: got.append(s))
    src.start()
    src._thread.join()
    return got


def _wait_frames(src, n):
    """Block until the source has delivered n frames or stopped (no time limit)."""
    while src.frame_count < n and src.is_running:
        src.wait_for_frame(timeout=1.0, after=src.frame_count)
    return src.frame_count


def test_replay_delivers_every_frame_in_order_and_finishes():
    src = ReplaySource(EXAMPLE, options=FAST, speed=50.0)
    got = _collect(src)
    assert not src.is_running and src.finished and src.error is None
    assert [Path(s.frame.source).name for s in got] == ["30.png", "70.png", "110.png", "150.png"]
    assert [s.timestamp for s in got] == pytest.approx([0, 0.5, 1.0, 1.5])
    assert all(s.depth.shape == (480, 640) and s.frame.n_points <= 200 for s in got)
    assert src.frame_count == 4 and src.latest() is got[-1].frame
    assert src.latest_depth() is got[-1].depth


def test_replay_loops_and_stops_on_request():
    src = ReplaySource(EXAMPLE, options=FAST, loop=True, speed=0)
    src.start()
    _wait_frames(src, 6)
    src.stop()
    assert not src.is_running and src.error is None and not src.finished
    assert src.frame_count >= 6
    assert src.latest().timestamp > 1.5          # time keeps running across the loop


def test_replay_mid_stream_failure_is_reported_and_restartable(tmp_path):
    folder = tmp_path / "rec"
    shutil.copytree(EXAMPLE, folder)
    rec = read_recording(folder)                  # lists 4 frames ...
    (folder / "110.png").unlink()                 # ... one vanishes before it is replayed
    src = ReplaySource(rec, options=FAST, speed=0)
    got = _collect(src)
    assert len(got) == 2 and not src.is_running
    assert src.error is not None and "110.png" in src.error
    shutil.copy(EXAMPLE / "110.png", folder / "110.png")
    got2 = _collect(src)
    assert len(got2) == 4 and src.error is None and src.finished


def test_frames_without_a_hand_keep_the_source_alive(tmp_path):
    cam = camera_preset("kinect2")
    with RecordingWriter(tmp_path / "r", "depth", cam, frame_rate=100) as w:
        w.add_depth(np.full(cam.shape, 0.7, np.float32))          # a wall: valid depth
        w.add_depth(np.full(cam.shape, 0.08, np.float32))         # nearer than min_depth everywhere
    src = ReplaySource(tmp_path / "r", options=FAST.with_(segmentation="seed", seed_pixel=(5000, 5000)), speed=0)
    got = _collect(src)
    assert len(got) == 2 and src.error is None
    assert all(s.frame is None and s.frame_error for s in got)


def test_recorder_writes_what_the_source_delivers(tmp_path):
    src = ReplaySource(EXAMPLE, options=FAST, speed=0)
    recorder = Recorder(tmp_path / "out", src, frame_rate=2.0)
    got = _collect(src)
    recorder.close()
    rec = read_recording(tmp_path / "out")
    assert len(rec) == 4 and rec.camera == camera_preset("sr305")
    for i, s in enumerate(got):
        assert np.abs(rec.depth(i) - s.depth).max() < 1e-4


class _Counting(ThreadedSource):
    """A minimal custom source: what a synthetic live source looks like."""

    def __init__(self, fail_at=None):
        super().__init__("counting")
        self.fail_at, self.i, self.closed = fail_at, 0, 0

    def _grab(self):
        self.i += 1
        if self.i == self.fail_at:
            raise RuntimeError("sensor fell over")
        if self.i > 5:
            return None
        if self._stop.wait(0.001):
            return None
        from handstudio.engine.data.frame import Frame
        return Sample(None, Frame(np.full((3, 3), float(self.i))), float(self.i))

    def _close(self):
        self.closed += 1


def test_custom_source_errors_and_listener_failures():
    src = _Counting(fail_at=3)
    got = _collect(src)
    assert len(got) == 2 and "sensor fell over" in src.error and src.closed == 1
    src2 = _Counting()
    src2.add_listener(lambda s: 1 / 0)
    _collect(src2)
    assert "listener failed" in src2.error and src2.frame_count == 1


def test_missing_pylibfreenect2_gives_a_clear_message(monkeypatch):
    monkeypatch.setitem(sys.modules, "pylibfreenect2", None)     # import fails
    msg = kinect_available()
    assert msg and "pylibfreenect2" in msg and "libfreenect2" in msg and "handstudio[kinect]" in msg
    src = Kinect2Source()
    src.start()
    src._thread.join()
    assert not src.is_running and "pylibfreenect2" in src.error


# -- a stand-in for pylibfreenect2 following its API ------------------------------------
def _fake_freenect(n_devices=1, stop_after=None):
    lib = types.SimpleNamespace()
    calls = []

    class FrameType:
        Color, Ir, Depth = 1, 2, 4

    class Frame:
        def __init__(self, w, h, bpp, data=None):
            self.width, self.height, self.bytes_per_pixel = w, h, bpp
            self.data = np.zeros((h, w), np.float32) if data is None else data

        def asarray(self, dtype=np.float32):
            return self.data

    class Params:
        fx, fy, cx, cy = 366.0, 366.0, 256.0, 207.0
        k1, k2, k3, p1, p2 = 0.09, -0.27, 0.095, 0.0, 0.0

    class Listener:
        def __init__(self, types_):
            calls.append(("listener", types_))
            self.n = 0

        def hasNewFrame(self):
            return stop_after is None or self.n < stop_after

        def waitForNewFrame(self):
            self.n += 1
            z = np.full((424, 512), 1000.0, np.float32)
            z[150:260, 200:300] = 550.0 + self.n
            return {"depth": Frame(512, 424, 4, z), "ir": Frame(512, 424, 4)}

        def release(self, frames):
            calls.append(("release",))

    class Device:
        def setIrAndDepthFrameListener(self, listener):
            calls.append(("set_listener",))

        def startStreams(self, rgb, depth):
            calls.append(("start", rgb, depth))
            return True

        def getIrCameraParams(self):
            return Params()

        def getColorCameraParams(self):
            return Params()

        def stop(self):
            calls.append(("stop",))

        def close(self):
            calls.append(("close",))

    class Freenect2:
        def enumerateDevices(self):
            return n_devices

        def getDeviceSerialNumber(self, i):
            return "000123"

        def openDevice(self, serial, pipeline=None):
            calls.append(("open", serial, type(pipeline).__name__))
            return Device()

    class Registration:
        def __init__(self, ir, color):
            calls.append(("registration",))

        def undistortDepth(self, depth, out):
            out.data = depth.data.copy()

    class CpuPacketPipeline:
        pass

    lib.FrameType, lib.Frame, lib.Freenect2, lib.Registration = FrameType, Frame, Freenect2, Registration
    lib.SyncMultiFrameListener, lib.CpuPacketPipeline = Listener, CpuPacketPipeline
    return lib, calls


def test_kinect_adapter_streams_and_closes():
    lib, calls = _fake_freenect()
    src = Kinect2Source(module=lib, options=FAST)
    src.start()
    _wait_frames(src, 3)
    src.stop()
    assert src.error is None and src.frame_count >= 3
    fr = src.latest()
    assert fr.camera.fx == 366.0 and fr.camera.distortion is None      # undistorted by Registration
    assert 0.54 < np.median(fr.points[:, 2]) < 0.58                     # mm -> m, the near box
    assert ("open", "000123", "CpuPacketPipeline") in calls             # auto fell back to CPU
    assert ("listener", 2 | 4) in calls and ("start", False, True) in calls
    assert calls.count(("release",)) >= 3 and calls[-2:] == [("stop",), ("close",)]


def test_kinect_without_device_or_dying_midstream():
    lib, _ = _fake_freenect(n_devices=0)
    src = Kinect2Source(module=lib)
    src.start()
    src._thread.join()
    assert "no Kinect v2 found" in src.error
    lib, calls = _fake_freenect(stop_after=2)
    src = Kinect2Source(module=lib, options=FAST, timeout_s=0.2, undistort=False)
    src.start()
    src._thread.join()
    assert not src.is_running and "stopped sending" in src.error and src.frame_count == 2
    assert src.latest().camera.distortion is not None                    # raw depth + device distortion
    assert calls[-2:] == [("stop",), ("close",)]
    with pytest.raises(HandStudioError, match="pipeline"):
        Kinect2Source(pipeline="vulkan")


def test_callback_source_generates_paced_frames_and_records(tmp_path):
    """The pattern of the synthetic live source: a render function, paced at a frame rate."""
    from handstudio.engine.data.sources import CallbackSource
    cam = camera_preset("kinect2")
    v, u = np.mgrid[0:cam.height, 0:cam.width]

    def render(i, t):
        z = np.full(cam.shape, 1.2, np.float32)
        blob = ((u - 200 - 10 * i) / 50.0) ** 2 + ((v - 212) / 40.0) ** 2 < 1
        z[blob] = 0.6
        return z

    src = CallbackSource(render, cam, frame_rate=200, options=FAST, n_frames=5, name="moving blob")
    rec = Recorder(tmp_path / "gen", src, frame_rate=200)
    got = _collect(src)
    rec.close()
    assert len(got) == 5 and src.finished and src.error is None
    xs = [s.frame.points[:, 0].mean() for s in got]
    assert np.all(np.diff(xs) > 0)                            # the blob moves right
    assert [s.timestamp for s in got] == pytest.approx([0, 0.005, 0.01, 0.015, 0.02])
    assert len(read_recording(tmp_path / "gen")) == 5
