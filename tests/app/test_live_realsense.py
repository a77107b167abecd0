"""The window with RealSense recordings (no camera): `handstudio synth` depth made into a
.db3 by the SDK's recorder from a software_device, replayed through the Live dock and
recorded again; .bag/.db3 files open as subjects (File > Open, drop)."""
from __future__ import annotations

import numpy as np
import pytest

from handstudio.engine.data.camera import Camera
from handstudio.engine.data.realsense import SDKRecorder, realsense_available
from handstudio.engine.data.sources import ReplaySource
from handstudio.engine.formats.recording import open_recording

NO_SDK = realsense_available()
needs_sdk = pytest.mark.skipif(NO_SDK is not None, reason=f"pyrealsense2 not usable: {NO_SDK}")
CAM = Camera(640, 480, 476.0, 476.0, 313.5, 242.75, None, 1.25e-4, "sr305-like")


@pytest.fixture(scope="module")
def sdk_recording(tmp_path_factory):
    from handstudio.engine.data.synth import generate_dataset
    root = tmp_path_factory.mktemp("rs")
    generate_dataset(root / "ds", 1, 3, kind="2.5d", seed=2, camera=CAM, depth_format="png")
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


@needs_sdk
def test_live_dock_replays_an_sdk_recording_and_records_it_again(window, qtbot, warnings,
                                                                 sdk_recording, tmp_path):
    folder, db3 = sdk_recording
    out = tmp_path / "again.db3"
    window.live_panel.record_edit.setText(str(out))
    assert window.live.start("replay", path=db3)
    assert window.live.source.name == "replay take.db3"
    qtbot.waitUntil(lambda: window.live.frames_shown >= 2, timeout=60000)
    assert len(window.view.layer_points("cloud")) > 50
    assert window.live.last_frame.source.startswith(f"{db3}#")
    assert "replay take.db3" in window.live_panel.status.text()
    qtbot.waitUntil(lambda: len(window.live.recorder) >= 3, timeout=60000)
    window.live_panel.stop_button.click()
    assert window.live.source is None and window.live.recorder is None
    again, src = open_recording(out), open_recording(folder)
    assert len(again) >= 3                       # (the replay loops: at least one pass)
    for i in range(3):
        np.testing.assert_array_equal(again.depth(i), src.depth(i))
    assert not warnings


def test_bag_and_db3_files_open_as_subjects(window, warnings, tmp_path):
    from handstudio.engine.formats.realsense_file import write_bag
    cam = Camera(64, 48, 50.0, 50.0, 31.5, 23.5, None, 1e-3, "c")
    v, u = np.mgrid[0:48, 0:64]
    write_bag(tmp_path / "take.bag", cam, [0.4 + 0.001 * u + 0.002 * i * (v > 20) for i in range(3)])
    assert window.files.open_path(tmp_path / "take.bag")
    i = window.session.find("take")
    assert i is not None and len(window.session.subjects[i].frames) == 3
    assert window.session.subjects[i].frames[1].label == "take.bag#1"
    assert not warnings
    (tmp_path / "broken.db3").write_bytes(b"SQLite format 3\x00" + b"\x01" * 300)
    assert not window.files.open_path(tmp_path / "broken.db3")
    assert str(tmp_path / "broken.db3") in warnings[-1][1]


def test_realsense_list_and_missing_camera_message(window, warnings):
    devices = window.live.refresh_devices()
    if NO_SDK is not None:
        assert "not installed" in window.live_panel.device_combo.currentText()
        assert window.live.start("realsense") is False
        assert "pyrealsense2" in warnings[-1][1] and "libusb-1.0-0" in warnings[-1][1]
        return
    if devices:
        pytest.skip("a RealSense camera is connected here")
    assert window.live_panel.selected_serial() is None
    assert window.live_panel.device_combo.currentText() == "no RealSense camera connected"
    assert window.live.start("realsense")              # the source starts, then says why
    window.live.source._thread.join(60)
    window.live._poll()
    assert window.live.source is None and "no RealSense camera" in warnings[-1][1]
