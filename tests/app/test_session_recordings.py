"""What the window opens (app.session, Qt-free): RealSense files and public datasets as
subjects whose frames load on first use and are named so a project can load them again."""
from __future__ import annotations

import numpy as np

from handstudio.app import session as sess
from handstudio.engine.data.camera import Camera
from handstudio.engine.data.depth import DepthOptions
from handstudio.engine.data.inputs import load_frame
from handstudio.engine.formats.datasets import msra
from handstudio.engine.formats.realsense_file import write_bag

OPTS = DepthOptions(segmentation="none", max_points=200)


def plane(cam, i):
    v, u = np.mgrid[0:cam.height, 0:cam.width]
    return 0.4 + 0.001 * u + 0.0005 * v + 0.003 * i


def test_a_bag_opens_as_one_subject_with_loadable_frame_references(tmp_path):
    cam = Camera(64, 48, 50.0, 50.0, 31.5, 23.5, None, 1e-3, "c")
    write_bag(tmp_path / "take.bag", cam, [plane(cam, i) for i in range(3)])
    assert sess.is_recording_file(tmp_path / "take.bag")
    (entry,) = sess.entries_for_folder(tmp_path / "take.bag", OPTS)
    assert entry.name == "take" and len(entry.frames) == 3
    ref = entry.frames[2]
    assert ref.label == "take.bag#2" and ref.path == f"{(tmp_path / 'take.bag').resolve()}#2"
    np.testing.assert_array_equal(ref.load().points, load_frame(ref.path, options=OPTS).points)


def test_a_bag_in_a_dataset_folder_is_a_subject(tmp_path):
    cam = Camera(64, 48, 50.0, 50.0, 31.5, 23.5, None, 1e-3, "c")
    (tmp_path / "ds" / "alice").mkdir(parents=True)
    write_bag(tmp_path / "ds" / "alice" / "a.bag", cam, [plane(cam, 0)])
    write_bag(tmp_path / "ds" / "bob.bag", cam, [plane(cam, 1), plane(cam, 2)])
    entries = sess.entries_for_folder(tmp_path / "ds", OPTS)
    assert [(e.name, len(e.frames)) for e in entries] == [("alice", 1), ("bob", 2)]


def test_an_msra_subject_opens_with_its_gestures(tmp_path):
    cam = msra.CAMERA
    v, u = np.mgrid[0:cam.height, 0:cam.width]
    z = np.where((abs(u - 160) < 40) & (abs(v - 120) < 50), 0.35, 0.0)
    joints = np.zeros((1, 21, 3)) + [0.0, 0.0, 0.35]
    for g in ("1", "TIP"):
        msra.write_msra(tmp_path / "P4" / g, [z], joints)
    (entry,) = sess.entries_for_folder(tmp_path / "P4", OPTS)
    assert entry.name == "P4" and [r.label for r in entry.frames] == ["1/000000_depth.bin",
                                                                      "TIP/000000_depth.bin"]
    fr = entry.frames[1].load()
    assert fr.camera == cam and abs(float(np.median(fr.points[:, 2])) - 0.35) < 1e-6
    np.testing.assert_array_equal(load_frame(entry.frames[1].path, options=OPTS).points, fr.points)
