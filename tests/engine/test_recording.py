"""Recordings and datasets on disk."""
import json
from pathlib import Path

import numpy as np
import pytest

from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.data.camera import camera_preset
from handstudio.engine.data.depth import DepthOptions
from handstudio.engine.data.frame import Frame
from handstudio.engine.formats.recording import (RecordingWriter, natural_key, read_dataset,
                                                 read_recording, read_subject,
                                                 write_recording_meta, write_subject_meta)

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "sr305-right-open-hand"


def _depth(cam, zc=0.6, seed=0):
    """A plane at 1 m with a hand-sized blob in front of it."""
    rng = np.random.default_rng(seed)
    z = np.full(cam.shape, 1.0, np.float32)
    v, u = np.mgrid[0:cam.height, 0:cam.width]
    blob = ((u - 256) / 60.0) ** 2 + ((v - 212) / 45.0) ** 2 < 1
    z[blob] = zc
    z += rng.normal(0, 0.0005, z.shape).astype(np.float32)
    return z


def test_example_folder_is_a_recording():
    rec = read_recording(EXAMPLE)
    assert rec.kind == "depth" and rec.camera == camera_preset("sr305")
    assert [f.name for f in rec.files] == ["30.png", "70.png", "110.png", "150.png"]
    assert rec.side == "right" and len(rec) == 4
    fr = rec.frame(2)
    assert fr.camera.name == "sr305" and fr.timestamp == pytest.approx(1.0)
    assert 1000 < fr.n_points <= 2000


@pytest.mark.parametrize("fmt", ["png", "npy"])
def test_depth_recording_round_trip(tmp_path, fmt):
    cam = camera_preset("kinect2")
    depths = [_depth(cam, 0.55 + 0.02 * i, i) for i in range(3)]
    with RecordingWriter(tmp_path / "rec", "depth", cam, frame_rate=15, side="left", group="child",
                         depth_format=fmt) as w:
        for i, z in enumerate(depths):
            w.add_depth(z, timestamp=0.1 * i)
    rec = read_recording(tmp_path / "rec")
    assert (rec.kind, rec.frame_rate, rec.side, rec.group, len(rec)) == ("depth", 15, "left", "child", 3)
    assert np.allclose(rec.timestamps, [0, 0.1, 0.2])
    for i, z in enumerate(depths):
        assert np.abs(rec.depth(i) - z).max() <= 0.0005 + 1e-6
    frames = list(rec.frames(DepthOptions(max_points=300)))
    assert [f.n_points <= 300 for f in frames] == [True] * 3
    assert abs(np.median(frames[1].points[:, 2]) - 0.57) < 0.01


def test_points_recording_and_natural_order(tmp_path):
    rng = np.random.default_rng(0)
    w = RecordingWriter(tmp_path / "pts", "points", None, frame_rate=10)
    clouds = [rng.normal(size=(50, 3)) * 0.05 for _ in range(12)]
    for c in clouds:
        w.add_points(Frame(c))
    w.close()
    rec = read_recording(tmp_path / "pts")
    assert rec.kind == "points" and rec.camera is None and len(rec) == 12
    assert np.allclose(rec.frame(11).points, clouds[11], atol=1e-6)
    assert sorted(["10.png", "9.png", "100.png"], key=natural_key) == ["9.png", "10.png", "100.png"]


def test_dataset_of_subjects(tmp_path):
    cam = camera_preset("kinect2")
    root = tmp_path / "data"
    for s, group in (("s1", "woman"), ("s2", "man"), ("s10", None)):
        for r in ("seq_a", "seq_b"):
            with RecordingWriter(root / s / r, "depth", cam) as w:
                w.add_depth(_depth(cam))
        if group:
            write_subject_meta(root / s, group)
    # a subject folder that is itself a recording
    with RecordingWriter(root / "s3", "depth", cam, group="child") as w:
        w.add_depth(_depth(cam))
    (root / "notes.txt").write_text("ignored")
    (root / "empty").mkdir()
    ds = read_dataset(root)
    assert [s.name for s in ds] == ["s1", "s2", "s3", "s10"]
    assert ds.groups() == {"woman": ["s1"], "man": ["s2"], "child": ["s3"], None: ["s10"]}
    assert [s.n_frames for s in ds] == [2, 2, 1, 2]
    assert len(list(ds.subjects[0].frames(DepthOptions(max_points=100)))) == 2
    with pytest.raises(HandStudioError, match="no recordings"):
        read_subject(root / "empty")


def test_bad_recordings(tmp_path):
    cam = camera_preset("kinect2")
    f = tmp_path / "r"
    f.mkdir()
    with pytest.raises(HandStudioError, match="no camera.json"):
        read_recording(f)
    (f / "camera.json").write_text("{not json")
    with pytest.raises(HandStudioError, match="not valid JSON"):
        read_recording(f)
    (f / "camera.json").write_text("[1, 2]")
    with pytest.raises(HandStudioError, match="JSON object"):
        read_recording(f)
    write_recording_meta(f, "depth", None)
    with pytest.raises(HandStudioError, match="needs a camera"):
        read_recording(f)
    write_recording_meta(f, "depth", cam)
    with pytest.raises(HandStudioError, match="no frame files"):
        read_recording(f)
    write_recording_meta(f, "depth", cam, frames=["../../etc/passwd"])
    with pytest.raises(HandStudioError, match="outside"):
        read_recording(f)
    write_recording_meta(f, "depth", cam, frames=["gone.png"])
    with pytest.raises(HandStudioError, match="missing"):
        read_recording(f)
    meta = json.loads((f / "camera.json").read_text())
    meta.update(frames=None)
    del meta["frames"]
    meta["camera"]["fx"] = "fast"
    (f / "camera.json").write_text(json.dumps(meta))
    with pytest.raises(HandStudioError, match="fx"):
        read_recording(f)
    write_recording_meta(f, "depth", cam, frame_rate=-3)
    with pytest.raises(HandStudioError, match="frame_rate"):
        read_recording(f)
    write_recording_meta(f, "depth", cam, extra={"version": 99})
    with pytest.raises(HandStudioError, match="newer"):
        read_recording(f)
    (f / "camera.json").write_text('{"kind": "depth", "frame_rate": NaN}')
    with pytest.raises(HandStudioError, match="JSON"):
        read_recording(f)
    with pytest.raises(HandStudioError, match="does not match"):
        RecordingWriter(tmp_path / "w", "depth", cam).add_depth(np.zeros((3, 3)))


def test_load_frame_dispatches_and_uses_the_folder_camera(tmp_path):
    from handstudio.engine.data.inputs import load_frame
    fr = load_frame(EXAMPLE / "70.png")                       # camera.json beside it: SR305
    assert fr.camera.name == "sr305" and 1000 < fr.n_points <= 2000
    cam = camera_preset("kinect2")
    np.save(tmp_path / "d.npy", (_depth(cam) * 1000).astype(np.uint16))
    fr = load_frame(tmp_path / "d.npy", options=DepthOptions(max_points=100))
    assert fr.camera.name == "kinect2" and fr.n_points <= 100
    np.save(tmp_path / "c.npy", np.random.default_rng(0).normal(size=(30, 3)) * 0.1)
    fr = load_frame(tmp_path / "c.npy")
    assert fr.n_points == 30 and fr.camera is None
    with pytest.raises(HandStudioError, match="camera intrinsics"):
        np.save(tmp_path / "e.npy", np.full((10, 20), 700, np.uint16))
        load_frame(tmp_path / "e.npy")
