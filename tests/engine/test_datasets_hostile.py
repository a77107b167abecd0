"""Public-dataset annotations checked when they are read (issue 20 items 10-12, 15) and
RealSense .db3 rows of the wrong type (item 7): one line naming the file (and the line),
only the frames asked for read, NYU's principal-point convention an option."""
from __future__ import annotations

import sqlite3

import numpy as np
import pytest

from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.data.depth import DepthOptions
from handstudio.engine.data.synth import make_subject, render_depth, sample_pose
from handstudio.engine.model.hand_joints import hand_joints
from handstudio.engine.formats.datasets import bighand, icvl, msra, nyu, open_dataset
from handstudio.engine.model.template import load_template


@pytest.fixture(scope="module")
def subject():
    _, model = make_subject(load_template(), 3, 0, "man")
    return model


def frames(model, camera, n):
    depths, joints = [], []
    for f in range(n):
        th = sample_pose(model, np.random.default_rng([1, f]), gesture="open")
        depths.append(render_depth(model, th, camera).depth)
        joints.append(hand_joints(model, th))
    return depths, np.stack(joints)


def one_line(e, *needles) -> str:
    msg = str(e.value)
    assert "\n" not in msg
    for n in needles:
        assert str(n) in msg, msg
    return msg


def _replace_number(path, line: int, value: str, field: int = 3):
    rows = path.read_text().splitlines()
    tok = rows[line - 1].split()
    tok[field] = value
    rows[line - 1] = " ".join(tok)
    path.write_text("\n".join(rows) + "\n")


@pytest.mark.parametrize("value", ["1e308", "-1e300", "inf", "nan"])
def test_implausible_annotations_name_the_file_and_line(subject, tmp_path, value):
    d, j = frames(subject, msra.CAMERA, 3)
    msra.write_msra(tmp_path / "m" / "TIP", d, j)
    jf = tmp_path / "m" / "TIP" / "joint.txt"
    _replace_number(jf, 3, value, 4)
    with pytest.raises(HandStudioError) as e:
        open_dataset(tmp_path / "m")
    one_line(e, jf, "line 3")

    d, j = frames(subject, icvl.CAMERA, 3)
    icvl.write_icvl(tmp_path / "i", d, j)
    lf = tmp_path / "i" / "labels.txt"
    _replace_number(lf, 2, value)
    with pytest.raises(HandStudioError) as e:
        open_dataset(lf)
    one_line(e, lf, "line 2")
    assert len(open_dataset(lf, select=[0, 2])[0]) == 2     # the bad frame not asked for

    d, j = frames(subject, bighand.CAMERA, 3)
    bighand.write_bighand(tmp_path / "b", d, j)
    af = tmp_path / "b" / "Training_Annotation.txt"
    _replace_number(af, 3, value)
    with pytest.raises(HandStudioError) as e:
        open_dataset(af)
    one_line(e, af, "line 3")
    assert len(open_dataset(af, select=slice(0, 2))[0]) == 2


def test_a_duplicated_bighand_line_is_refused(subject, tmp_path):
    d, j = frames(subject, bighand.CAMERA, 2)
    bighand.write_bighand(tmp_path, d, j)
    af = tmp_path / "Training_Annotation.txt"
    rows = af.read_text().splitlines()
    af.write_text("\n".join(rows + [rows[0]]) + "\n")
    with pytest.raises(HandStudioError) as e:
        open_dataset(af)
    one_line(e, af, "line 3", "annotated again (first on line 1)")


def test_only_the_frames_asked_for_are_read(subject, tmp_path):
    d, j = frames(subject, icvl.CAMERA, 4)
    icvl.write_icvl(tmp_path, d, j)
    lf = tmp_path / "labels.txt"
    (tmp_path / "Depth" / "seq01" / "image_0001.png").unlink()      # not asked for below
    seq, = open_dataset(lf, select=[3, 0])
    assert [f.name for f in seq.files] == ["image_0003.png", "image_0000.png"]
    got = seq.joints21(0)
    ok = np.isfinite(got[:, 0])                  # ICVL annotates 15 of the 21 joints
    assert ok.sum() == 15 and np.allclose(got[ok], j[3][ok], atol=1e-5)
    assert seq.meta["lines"] == [4, 1]
    with pytest.raises(HandStudioError) as e:
        open_dataset(lf)
    one_line(e, lf, "line 2", "image_0001.png is missing")
    with pytest.raises(HandStudioError, match="has 4 frames, no frame 9"):
        open_dataset(lf, select=[9])


def test_nyu_frames_and_annotations_must_match(subject, tmp_path):
    import scipy.io as sio

    d, j = frames(subject, nyu.CAMERA, 2)
    nyu.write_nyu(tmp_path, d, j)
    png2 = tmp_path / "depth_1_0000002.png"
    data = png2.read_bytes()
    png2.unlink()                                       # an annotated frame's PNG is missing
    with pytest.raises(HandStudioError) as e:
        open_dataset(tmp_path)
    one_line(e, png2, "missing", "1 of the 2 annotated frames")
    assert len(open_dataset(tmp_path, select=[0])[0]) == 1
    png2.write_bytes(data)
    (tmp_path / "depth_1_0000003.png").write_bytes(data)   # a PNG with no annotation
    with pytest.raises(HandStudioError) as e:
        open_dataset(tmp_path)
    one_line(e, "depth_1_0000003.png: has no annotation", "holds 2 frames")
    (tmp_path / "depth_1_0000003.png").unlink()
    mat = tmp_path / nyu.MAT_NAME
    doc = sio.loadmat(str(mat))
    xyz = doc["joint_xyz"]
    xyz[0, 1] = np.nan                                   # frame 2: no joint annotated
    sio.savemat(str(mat), {"joint_xyz": xyz, "joint_uvd": doc["joint_uvd"]})
    with pytest.raises(HandStudioError) as e:
        open_dataset(tmp_path)
    one_line(e, mat, "frame 2 has no annotated joint")
    xyz[:] = 1e308
    sio.savemat(str(mat), {"joint_xyz": xyz, "joint_uvd": doc["joint_uvd"]})
    with pytest.raises(HandStudioError) as e:
        open_dataset(tmp_path)
    one_line(e, mat, "frame 1", "no annotation")


def test_nyu_principal_point_convention_is_an_option(subject, tmp_path):
    d, j = frames(subject, nyu.CAMERA, 1)
    nyu.write_nyu(tmp_path, d, j)
    ours, = open_dataset(tmp_path)
    theirs, = open_dataset(tmp_path, nyu_center="python")
    assert (ours.camera.cx, ours.camera.cy) == (319.0, 239.0)
    assert (theirs.camera.cx, theirs.camera.cy) == (320.0, 240.0)
    assert np.array_equal(ours.joints_m, theirs.joints_m)          # metric either way
    a = ours.frame(0, DepthOptions(max_points=None))
    b = theirs.frame(0, DepthOptions(max_points=None))
    assert np.array_equal(a.pixels, b.pixels)
    z = a.points[:, 2]
    assert np.allclose(a.points[:, 0] - b.points[:, 0], z / nyu.CAMERA.fx, atol=1e-9)
    assert np.allclose(a.points[:, 1] - b.points[:, 1], z / nyu.CAMERA.fy, atol=1e-9)
    with pytest.raises(HandStudioError, match="'matlab' .* or 'python'"):
        open_dataset(tmp_path, nyu_center="centre")


def _loose_copy(src, dst, **topic_1):
    """A copy of a .db3 whose tables take any value in any column (as a damaged file's
    schema may), with topic 1's columns set to `topic_1`."""
    c = sqlite3.connect(dst)
    c.execute("CREATE TABLE topics(id, name, type, serialization_format, offered_qos_profiles)")
    c.execute("CREATE TABLE messages(id, topic_id, timestamp, data)")
    c.execute(f"ATTACH '{src}' AS s")
    c.execute("INSERT INTO topics SELECT * FROM s.topics")
    c.execute("INSERT INTO messages SELECT * FROM s.messages")
    for col, v in topic_1.items():
        c.execute(f"UPDATE topics SET {col} = ? WHERE rowid = 1", (v,))
    c.commit()
    c.close()


@pytest.mark.parametrize("column, value, word", [("id", None, "NULL"), ("id", "abc", "text"),
                                                 ("name", 7, "an integer")])
def test_db3_rows_of_the_wrong_type_are_one_line(tmp_path, column, value, word):
    from handstudio.engine.data.realsense import realsense_available
    from handstudio.engine.formats.realsense_file import read_realsense

    if realsense_available() is not None:
        pytest.skip("pyrealsense2 not usable: no SDK recording to damage")
    from tests.engine.test_realsense import depth_frames, record_with_sdk

    good = record_with_sdk(tmp_path / "c.db3", depth_frames(2))
    bad = tmp_path / "bad.db3"
    _loose_copy(good, bad, **{column: value})
    with pytest.raises(HandStudioError) as e:
        read_realsense(bad)
    one_line(e, bad, f"a topics row's {column} is {word}")
