"""The RealSense live source's own device path, through the SDK (no `device=` injected):
the device lookup in an SDK context, the serial-number filter and the unplug callback.

The SDK lists a device in a context when it is a camera on USB or a recording loaded
into that context (`context.load_device`: a playback device, the SDK's own stand-in for a
camera). A software_device added to a context (`software_device.add_to`) is not listed
by pyrealsense2 2.56+ (docs/sensors.md says why), so the devices here are recordings
of software cameras with their own serial numbers, loaded into one context; the source
is given that context by the module attribute it creates contexts with
(`pyrealsense2.context`). Everything else is the SDK's: query_devices, get_info,
set_devices_changed_callback, and the removal event that `context.unload_device` raises,
as it does when a camera is unplugged.
"""
from __future__ import annotations

import gc

import numpy as np
import pytest

from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.data.depth import DepthOptions
from handstudio.engine.data.realsense import (RealSenseSource, SoftwareCamera,
                                              import_pyrealsense2, list_devices,
                                              realsense_available)
from tests.engine.test_realsense import CAM, depth_frames

NO_SDK = realsense_available()
pytestmark = pytest.mark.skipif(NO_SDK is not None, reason=f"pyrealsense2 not usable: {NO_SDK}")

NAME = "Intel RealSense SR305"
OFFSET_M = {"SR305-A": 0.0, "SR305-B": 0.1}     # each recording's depth, told apart


def _record(rs, path, serial):
    """A .db3 of a software camera registered as NAME with `serial` (the SDK's recorder
    keeps the device's name and serial in the file)."""
    cam = SoftwareCamera(CAM, 30, name=NAME, serial=serial, module=rs)
    rec = rs.recorder(str(path), cam.device)
    sensor = rec.query_sensors()[0]
    sensor.open(sensor.get_stream_profiles()[0])
    sensor.start(lambda f: None)
    for i, z in enumerate(depth_frames(4)):
        cam.push(z + OFFSET_M[serial], i / 30)
    sensor.stop()
    sensor.close()
    del sensor, rec, cam
    gc.collect()                           # the SDK finishes the file when the recorder goes
    return str(path)


@pytest.fixture
def sdk(tmp_path, monkeypatch):
    """(pyrealsense2, the context, {serial: recording}) with two 'cameras' in the context;
    every context the source or list_devices makes is that one."""
    rs = import_pyrealsense2()
    files = {s: _record(rs, tmp_path / f"{s}.db3", s) for s in OFFSET_M}
    ctx = rs.context()
    devices = [ctx.load_device(f) for f in files.values()]   # kept: a device lives while held
    monkeypatch.setattr(rs, "context", lambda *a, **k: ctx)
    yield rs, ctx, files
    del devices


def _wait_first_frame(src):
    while src.frame_count == 0 and src.is_running:
        src.wait_for_frame(timeout=1.0, after=0)


def test_list_devices_reports_what_the_context_holds(sdk):
    devs = list_devices()
    assert [(d["name"], d["serial"]) for d in devs] == [(NAME, s) for s in OFFSET_M]


@pytest.mark.parametrize("serial", ["SR305-B", None])
def test_the_source_finds_its_camera_by_serial_and_ends_when_it_is_unplugged(sdk, serial):
    """serial: the second camera by its serial number; None: the first camera."""
    rs, ctx, files = sdk
    want = serial or "SR305-A"
    other = next(s for s in OFFSET_M if s != want)
    # no time-out: only the removal event can end the stream (the recording's 4 frames
    # come and then nothing)
    src = RealSenseSource(serial=serial, timeout_s=1e6,
                          options=DepthOptions(segmentation="none", max_points=100))
    try:
        src.start()
        _wait_first_frame(src)
        assert src.error is None and src.frame_count >= 1
        assert src.name == f"realsense {want}" and src.camera.name == f"{NAME} {want}"
        # the frames are that camera's: its depth (the plane + its offset, 0.1 m apart; the
        # recorded frames differ from each other by at most 6 mm), in metres
        z0 = depth_frames(1)[0]
        got = src.latest_depth()
        ok = z0 > 0
        assert abs(np.median(got[ok] - z0[ok]) - OFFSET_M[want]) < 0.01
        # the other camera unplugged: this source is not told it was removed
        ctx.unload_device(files[other])
        assert not src._removed.is_set() and src.error is None
        # this one unplugged: the SDK's callback ends the stream with the message
        ctx.unload_device(files[want])
        src._thread.join()
    finally:
        src.stop()
    assert not src.is_running
    assert src.error is not None and "the device was removed" in src.error
    assert f"{NAME} {want}" in src.error and "frame(s) received are kept" in src.error


def test_a_serial_no_camera_has_is_a_clear_error(sdk):
    src = RealSenseSource(serial="NOPE-1")
    src.start()
    src._thread.join()
    assert src.error is not None and "no RealSense camera with serial NOPE-1 found" in src.error


def test_no_camera_at_all_is_a_clear_error(sdk):
    rs, ctx, files = sdk
    for f in files.values():
        ctx.unload_device(f)
    assert list_devices() == []
    src = RealSenseSource()
    src.start()
    src._thread.join()
    assert src.error is not None and src.error.startswith("no RealSense camera found")
    with pytest.raises(HandStudioError, match="unknown RealSense filter"):
        RealSenseSource(filters=("sharpen",))
