"""The format table (engine.formats.table, completed by engine.files.catalog): every file
finds its reader by suffix and kind, a format registered once is known to every reader
and dialog, the one PLY writer writes clouds and meshes, and every recorded sequence
(recording folders, RealSense files, the public datasets) is one FrameSequence."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.data.camera import camera_preset
from handstudio.engine.data.frame import Frame
from handstudio.engine.files.catalog import TABLE, Format
from handstudio.engine.formats.clouds import load_points, save_points
from handstudio.engine.formats.sequence import FrameSequence

CAM = camera_preset("kinect2")


def _depth(cam=CAM, zc=0.6):
    """A plane at 1 m with a hand-sized blob in front of it (metres)."""
    z = np.full(cam.shape, 1.0, np.float32)
    v, u = np.mgrid[0:cam.height, 0:cam.width]
    z[((u - cam.width / 2) / 60.0) ** 2 + ((v - cam.height / 2) / 45.0) ** 2 < 1] = zc
    return z


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """One file (or folder) of each format HandStudio reads, with the (kind, name) of the
    row that should read it."""
    from handstudio.engine.files.animation import save_poses
    from handstudio.engine.files.project import Project, save_project
    from handstudio.engine.fit.result import save_result
    from handstudio.engine.formats.depth_image import save_depth_image
    from handstudio.engine.formats.realsense_file import write_bag
    from handstudio.engine.formats.recording import RecordingWriter
    from handstudio.engine.model.hand_model import save_model
    from handstudio.engine.model.template import load_template
    from handstudio.engine.fit.tracking import TrackedSequence
    from tests.engine.test_export import make_result

    d = tmp_path_factory.mktemp("formats")
    pts = np.random.default_rng(0).normal(0, 0.05, (40, 3)) + [0, 0, 0.5]
    out = {}
    for name, kind_name in ((".ply", "ply"), (".xyz", "xyz"), (".txt", "xyz"), (".npy", "npy")):
        save_points(d / f"cloud{name}", pts)
        out[d / f"cloud{name}"] = ("cloud", kind_name)
    (d / "cloud.csv").write_text("\n".join(",".join(map(str, p)) for p in pts))
    out[d / "cloud.csv"] = ("cloud", "csv")
    np.savez(d / "cloud.npz", points=pts)
    out[d / "cloud.npz"] = ("cloud", "npz")
    (d / "cloud.obj").write_text("".join(f"v {x} {y} {z}\n" for x, y, z in pts))
    out[d / "cloud.obj"] = ("cloud", "obj")
    (d / "cloud.pcd").write_text("FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n"
                                 f"WIDTH {len(pts)}\nHEIGHT 1\nPOINTS {len(pts)}\nDATA ascii\n"
                                 + "".join(f"{x} {y} {z}\n" for x, y, z in pts))
    out[d / "cloud.pcd"] = ("cloud", "pcd")
    for suffix in (".png", ".npy"):
        save_depth_image(d / f"depth{suffix}", _depth(), CAM.depth_unit_m)
        out[d / f"depth{suffix}"] = ("depth", suffix[1:])
    with RecordingWriter(d / "rec", "depth", CAM) as w:
        w.add_depth(_depth())
    out[d / "rec"] = ("recording", "recording")
    write_bag(d / "take.bag", CAM, [_depth()])
    out[d / "take.bag"] = ("recording", "realsense")
    model = load_template()
    save_model(model, d / "model.npz")
    out[d / "model.npz"] = ("model", "model")
    res = make_result(model, n_frames=1, n_points=20)
    save_result(res, d / "fit.npz")
    out[d / "fit.npz"] = ("result", "result")
    F, D, K = 2, model.n_dofs, model.K
    save_poses(TrackedSequence(model, np.ones(K), np.zeros((F, D)), np.ones((F, K)),
                               np.arange(F), np.arange(F) / 30.0, np.ones(F), np.ones(F),
                               np.ones(F, int), np.ones(F), np.zeros(F, bool), ("",) * F),
               d / "poses.npz")
    out[d / "poses.npz"] = ("poses", "poses")
    save_project(d / "p.hsproj", Project(model=model))
    out[d / "p.hsproj"] = ("project", "project")
    (d / "pose.json").write_text(json.dumps({"theta": [0.0] * model.n_dofs}))
    out[d / "pose.json"] = ("pose", "pose")
    return out


READ_KINDS = ("cloud", "depth", "recording", "model", "result", "poses", "project", "pose")


def test_every_file_finds_its_reader_by_suffix_and_kind(files):
    """Each file is found by the row of its format among all the kinds it could be (an
    .npz by its kind tag, a 2-D .npy as a depth image, an (N, 3) one as a cloud), and
    that row reads it. Planted defect: the model row without its detect (an .npz by its
    kind tag) -> the model file is found as a cloud .npz."""
    for path, (kind, name) in files.items():
        row = TABLE.find(path, READ_KINDS if kind != "pose" else ("pose",))
        if kind == "depth" and path.suffix == ".png":
            row = TABLE.find(path, ("depth",))
        assert row is not None and (row.kind, row.name) == (kind, name), (path, row)
    for path in files:
        if files[path][0] == "cloud":
            fr = TABLE.find(path, "cloud").read(path)
            assert isinstance(fr, Frame) and fr.n_points == 40, path


def test_what_is_no_format_is_said_with_what_is(tmp_path):
    """A suffix no format has: None from find, and the reader's error names the file and
    the suffixes it reads; a writer's error the suffixes it writes."""
    assert TABLE.find(tmp_path / "a.abc", READ_KINDS) is None
    with pytest.raises(HandStudioError, match=r"a\.abc: unsupported point-cloud type '\.abc' "
                                              r"\(supported: \.ply, \.xyz"):
        load_points(tmp_path / "a.abc")
    with pytest.raises(HandStudioError, match=r"b\.pcd: can save \.ply, \.xyz, \.txt or \.npy"):
        save_points(tmp_path / "b.pcd", np.zeros((3, 3)))


def test_a_format_registered_once_is_read_and_offered_everywhere(tmp_path):
    """A new cloud format is one row: load_points, the command line's inputs, the window's
    open (app.session.read_file) and its Open dialog's filter all know it. Planted defect:
    read_file's suffixes as a list of its own (the old OPENED_SUFFIXES) -> '.zzc' refused."""
    from handstudio.app import session as sess
    from handstudio.engine.data.inputs import load_frames
    from handstudio.engine.formats.clouds import cloud_reader

    def decode(data, path):
        a = np.frombuffer(data, "<f8").reshape(-1, 3)
        return a, None

    row = TABLE.register(Format("zzc", "cloud", "test cloud", (".zzc",),
                                read=cloud_reader(decode)))
    try:
        pts = np.random.default_rng(1).normal(0, 0.05, (30, 3)) + [0, 0, 0.5]
        f = tmp_path / "c.zzc"
        f.write_bytes(pts.astype("<f8").tobytes())
        np.testing.assert_allclose(load_points(f).points, pts)
        np.testing.assert_allclose(load_frames([f])[0].points, pts)
        kind, ref = sess.read_file(f)
        assert kind == "frame" and np.allclose(ref.load().points, pts)
        assert ".zzc" in sess.format_table().suffixes(sess.OPENED_KINDS)
    finally:
        TABLE.unregister(row)
    assert TABLE.find(f, "cloud") is None
    with pytest.raises(HandStudioError, match="cannot open '.zzc' files"):
        sess.read_file(f)


def test_the_export_command_and_dialog_offer_the_tables_exports(tmp_path):
    """`handstudio export --format` and the Export dialog's formats are the table's export
    rows (a new one is offered by both); an unknown one is refused by argparse. Planted
    defect: export.py's FORMATS as a tuple of its own -> 'zzx' is an invalid choice."""
    from handstudio.app.cli import build_parser

    written = []
    row = TABLE.register(Format("zzx", "export", "test export", (".zzx",),
                                write=lambda out, src, **kw: written.append((out, kw)) or out))
    try:
        p = build_parser()
        assert p.parse_args(["export", "r.npz", "--format", "zzx", "--out", "o"]).format == "zzx"
        from handstudio.engine.files.export import export, load_export_source
        from handstudio.engine.model.hand_model import save_model
        from handstudio.engine.model.template import load_template
        save_model(load_template(), tmp_path / "m.npz")
        export(load_export_source(tmp_path / "m.npz"), "zzx", tmp_path / "o.zzx", level=1)
        assert written and written[0][0] == tmp_path / "o.zzx" and written[0][1]["level"] == 1
    finally:
        TABLE.unregister(row)
    with pytest.raises(SystemExit):
        build_parser().parse_args(["export", "r.npz", "--format", "zzx", "--out", "o"])
    names = {r.name for r in TABLE.rows("export")}
    assert names == {"glb", "obj", "ply", "json", "csv", "model"}


def test_building_the_command_line_reads_no_format_module():
    """`handstudio --help` stays light: building the parser imports neither the format
    table nor numba (the export command's --format choices are looked up when asked).
    Planted defect: app/commands/export.py importing engine.files.catalog at its top."""
    code = ("import sys; from handstudio.app.cli import build_parser; build_parser(); "
            "print(sorted(m for m in sys.modules if m.startswith(('handstudio.engine.formats', "
            "'handstudio.engine.files', 'numba'))))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120, check=True).stdout.strip()
    assert out == "[]"


def test_one_ply_writer_writes_clouds_and_meshes(tmp_path):
    """The one PLY writer (engine.formats.ply): a mesh with normals is read back by trimesh
    (faces and vertices) and by HandStudio's own reader (vertices and normals), and a cloud
    is the same file without the face element. Planted defect: a face count of 4 in the
    face element -> trimesh's faces differ (and the file runs past its end)."""
    import trimesh

    from handstudio.engine.formats.ply import ply_bytes

    rng = np.random.default_rng(3)
    V = rng.normal(0, 0.05, (50, 3)) + [0, 0, 0.5]
    N = rng.normal(size=(50, 3))
    N /= np.linalg.norm(N, axis=1, keepdims=True)
    F = rng.integers(0, 50, (70, 3))
    TABLE.named("ply", "mesh").write(tmp_path / "m.ply", V, F, N, "a test mesh")
    tm = trimesh.load(tmp_path / "m.ply", process=False)
    np.testing.assert_array_equal(np.asarray(tm.faces), F)
    np.testing.assert_allclose(np.asarray(tm.vertices), V, atol=1e-6)
    own = load_points(tmp_path / "m.ply")
    np.testing.assert_allclose(own.points, V, atol=1e-6)
    np.testing.assert_allclose(own.normals, N, atol=1e-6)
    save_points(tmp_path / "c.ply", V, N)
    cloud = (tmp_path / "c.ply").read_bytes()
    assert cloud == ply_bytes(V, None, N, "written by HandStudio (metres)")
    mesh = (tmp_path / "m.ply").read_bytes()
    assert mesh.startswith(b"ply\nformat binary_little_endian 1.0\ncomment a test mesh\n")
    assert b"element face 70\nproperty list uchar int vertex_indices\nend_header\n" in mesh
    assert len(mesh) == mesh.index(b"end_header\n") + 11 + 50 * 24 + 70 * 13


def _dataset_sequences(tmp_path):
    from handstudio.engine.formats.datasets import FORMATS, open_dataset
    from handstudio.engine.model.template import load_template
    from tests.engine.test_datasets import synthetic_frames

    model = load_template()
    out = []
    for fmt, mod in sorted(FORMATS.items()):
        depths, joints = synthetic_frames(model, mod.CAMERA, n=3)
        folder = tmp_path / fmt
        getattr(mod, f"write_{fmt}")(folder, depths, joints)
        out.append(open_dataset(folder, fmt)[0])
    return out


def _sequences(tmp_path):
    """A recording folder of depth and one of points, a RealSense file and a sequence of
    every public dataset: each with three frames."""
    from handstudio.engine.formats.realsense_file import read_realsense, write_bag
    from handstudio.engine.formats.recording import RecordingWriter, read_recording

    with RecordingWriter(tmp_path / "depth", "depth", CAM) as w:
        for k in range(3):
            w.add_depth(_depth(zc=0.55 + 0.02 * k))
    with RecordingWriter(tmp_path / "points", "points", None) as w:
        for k in range(3):
            w.add_points(Frame(np.random.default_rng(k).normal(0, 0.05, (30, 3)) + [0, 0, 0.5]))
    write_bag(tmp_path / "take.bag", CAM, [_depth(zc=0.55 + 0.02 * k) for k in range(3)])
    return ([read_recording(tmp_path / "depth"), read_recording(tmp_path / "points"),
             read_realsense(tmp_path / "take.bag")] + _dataset_sequences(tmp_path))


def test_every_recorded_sequence_is_one_frame_sequence(tmp_path):
    """Recording folders, RealSense files and every dataset's sequences are FrameSequences:
    iteration gives frame(i) in order at the sequence's timestamps, subset keeps each
    frame's reference, label and timestamp, and out-of-range selections are refused.
    Planted defect: a FrameSequence.__iter__ that starts at frame 1 (or a _take that keeps
    the old timestamps) -> the frames or timestamps differ."""
    from handstudio.engine.data.depth import DepthOptions

    opts = DepthOptions(max_points=300)
    for seq in _sequences(tmp_path):
        where = type(seq).__name__ + " " + str(seq.path)
        assert isinstance(seq, FrameSequence) and len(seq) == 3, where
        assert seq.name and seq.kind in ("depth", "points") and seq.frame_rate > 0, where
        ts = np.asarray(seq.timestamps, float)
        assert ts.shape == (3,), where
        by_index = [seq.frame(i, opts) for i in range(3)]
        for i, (a, b) in enumerate(zip(seq.frames(opts), by_index)):
            np.testing.assert_array_equal(a.points, b.points, err_msg=where)
            assert a.timestamp == pytest.approx(ts[i]) and a.source == seq.frame_ref(i)
        assert [f.n_points for f in seq] == [f.n_points for f in seq.frames()], where
        sub = seq.subset([2, 0])
        assert isinstance(sub, type(seq)) and len(sub) == 2
        assert [sub.frame_ref(0), sub.frame_ref(1)] == [seq.frame_ref(2), seq.frame_ref(0)]
        assert sub.frame_label(0) == Path(seq.frame_ref(2)).name == seq.frame_label(2)
        np.testing.assert_allclose(sub.timestamps, ts[[2, 0]], err_msg=where)
        np.testing.assert_array_equal(sub.frame(0, opts).points, by_index[2].points)
        with pytest.raises(HandStudioError, match="outside 0..2"):
            seq.subset([3])


def test_the_replay_source_plays_a_dataset_sequence(tmp_path):
    """The window's replay source takes any FrameSequence: a dataset's sequence plays its
    frames in order, named by the sequence."""
    from handstudio.engine.data.depth import DepthOptions
    from handstudio.engine.data.sources import ReplaySource

    seq = _dataset_sequences(tmp_path)[0]
    opts = DepthOptions(max_points=200)
    src = ReplaySource(seq, options=opts, speed=0, queue_size=4)
    assert src.name == f"replay {seq.name}"
    src.start()
    got = []
    while True:
        s = src.next_sample(timeout=60)
        if s is None:
            break
        got.append(s)
    src.stop()
    assert src.error is None
    assert [s.index for s in got] == [0, 1, 2]
    for s in got:
        np.testing.assert_array_equal(s.frame.points, seq.frame(s.index, opts).points)
