"""Public datasets as they ship (engine.formats.datasets): files written in each format from
synthetic depth and joints read back to the same points and joints; bad files get one-line
errors naming the file."""
from __future__ import annotations

import struct

import numpy as np
import pytest

from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.data.depth import DepthOptions, depth_to_frame
from handstudio.engine.data.inputs import load_frame
from handstudio.engine.data.synth import make_subject, render_depth, sample_pose
from handstudio.engine.model.hand_joints import hand_joints
from handstudio.engine.formats.datasets import (FORMATS, detect_format, group_by_subject,
                                                load_dataset_frame, open_dataset)
from handstudio.engine.formats.datasets import bighand, icvl, msra, nyu
from handstudio.engine.model.joint_layout import JOINT_NAMES, N_JOINTS
from handstudio.engine.model.template import load_template

OPTS = DepthOptions(max_points=400)
WRITERS = {"nyu": nyu.write_nyu, "icvl": icvl.write_icvl, "msra": msra.write_msra,
           "bighand": bighand.write_bighand}


@pytest.fixture(scope="module")
def subject():
    t = load_template()
    _, model = make_subject(t, 3, 0, "man")
    return model


def synthetic_frames(model, camera, n=2, seed=0):
    """n depth images (metres) of `model` seen by `camera`, and their (n, 21, 3) joints."""
    depths, joints = [], []
    for f in range(n):
        th = sample_pose(model, np.random.default_rng([seed, f]), gesture="open")
        depths.append(render_depth(model, th, camera).depth)
        joints.append(hand_joints(model, th))
    return depths, np.stack(joints)


def quantised(z, fmt="nyu"):
    """What a reader gives back for depth z written in `fmt`: whole millimetres (16-bit
    formats) or float32 millimetres (MSRA15), converted as every reader converts counts."""
    from handstudio.engine.data.depth import depth_counts_to_metres
    mm = np.where(z > 0, z, 0) * 1e3
    raw = mm.astype(np.float32) if fmt == "msra" else np.rint(mm).astype(np.uint16)
    return depth_counts_to_metres(raw, 1e-3)


@pytest.fixture(scope="module", params=sorted(FORMATS))
def written(request, subject, tmp_path_factory):
    fmt = request.param
    cam = FORMATS[fmt].CAMERA
    depths, joints = synthetic_frames(subject, cam)
    folder = tmp_path_factory.mktemp(fmt)
    root = folder / ("P1" if fmt == "msra" else "data")
    target = root / "TIP" if fmt == "msra" else root
    WRITERS[fmt](target, depths, joints)
    return fmt, root, depths, joints


def test_each_format_reads_back_the_same_points_and_joints(written):
    fmt, root, depths, joints = written
    assert detect_format(root) == fmt
    for seqs in (open_dataset(root), open_dataset(root, format=fmt)):
        assert len(seqs) == 1
        s = seqs[0]
        assert s.format == fmt and len(s) == len(depths)
        assert s.camera == FORMATS[fmt].CAMERA
        for i, z in enumerate(depths):
            np.testing.assert_array_equal(s.depth(i), quantised(z, fmt))
            ref = depth_to_frame(quantised(z, fmt), s.camera, OPTS)
            fr = s.frame(i, OPTS)
            np.testing.assert_array_equal(fr.points, ref.points)
            j = s.joints21(i)
            mapped = np.array(s.layout) >= 0
            np.testing.assert_allclose(j[mapped], joints[i][mapped], atol=1e-6)
            assert np.isnan(j[~mapped]).all()
            # one frame file alone opens with its dataset's camera and encoding
            single = load_frame(s.frame_ref(i), options=OPTS)
            np.testing.assert_array_equal(single.points, fr.points)


def test_layouts_cover_what_each_dataset_annotates():
    count = {f: int(np.sum(np.array(FORMATS[f].LAYOUT) >= 0)) for f in FORMATS}
    assert count == {"bighand": 21, "msra": 21, "nyu": 20, "icvl": 15}
    assert len(JOINT_NAMES) == N_JOINTS == 21
    # every mapped dataset joint is used once
    for f in FORMATS:
        used = [i for i in FORMATS[f].LAYOUT if i >= 0]
        assert len(used) == len(set(used))


def test_msra_file_conventions_match_the_readme(subject, tmp_path):
    """joint.txt is millimetres with y up and z < 0: the readme's projection puts the
    (visible) fingertips on the hand's pixels."""
    cam = msra.CAMERA
    depths, joints = synthetic_frames(subject, cam, n=1)
    msra.write_msra(tmp_path / "1", depths, joints)
    raw = np.loadtxt(tmp_path / "1" / "joint.txt", skiprows=1).reshape(-1, 3)
    assert (raw[:, 2] < 0).all()
    u = cam.cx + cam.fx * raw[:, 0] / -raw[:, 2]
    v = cam.cy - cam.fy * raw[:, 1] / -raw[:, 2]
    z = -raw[:, 2] * 1e-3
    hit = depths[0][np.round(v).astype(int), np.round(u).astype(int)]
    near = np.abs(hit - z) < 0.01                          # tips on the visible surface
    assert near.sum() >= 5
    with open(tmp_path / "1" / "000000_depth.bin", "rb") as fh:
        w, h, left, top, right, bottom = struct.unpack("<6I", fh.read(24))
    assert (w, h) == (320, 240) and left < right and top < bottom


def test_nyu_file_conventions_match_the_dataset_scripts(subject, tmp_path):
    """joint_xyz is millimetres with y up, and uvd -> xyz as convert_uvd_to_xyz.m (pixels
    counted from 1) matches it; depth is packed G (high byte), B (low byte)."""
    import scipy.io as sio
    from PIL import Image
    depths, joints = synthetic_frames(subject, nyu.CAMERA, n=1)
    nyu.write_nyu(tmp_path, depths, joints)
    m = sio.loadmat(str(tmp_path / "joint_data.mat"))
    xyz, uvd = m["joint_xyz"][0], m["joint_uvd"][0]
    ok = np.isfinite(xyz).all(axis=-1)
    x = (uvd[..., 0] / 640 - 0.5) * uvd[..., 2] * 1.08836710
    y = (0.5 - uvd[..., 1] / 480) * uvd[..., 2] * 0.817612648
    np.testing.assert_allclose(x[ok], xyz[..., 0][ok], atol=1e-6)
    np.testing.assert_allclose(y[ok], xyz[..., 1][ok], atol=1e-6)
    # the depth pixels back-projected with the dataset's formula (u counted from 1) are
    # where the reader's camera puts them
    fr = open_dataset(tmp_path)[0].frame(0, OPTS)
    u1, v1 = fr.pixels[:, 0] + 1.0, fr.pixels[:, 1] + 1.0
    zmm = fr.points[:, 2] * 1e3
    np.testing.assert_allclose((u1 / 640 - 0.5) * zmm * 1.08836710, fr.points[:, 0] * 1e3, atol=1e-6)
    np.testing.assert_allclose((0.5 - v1 / 480) * zmm * 0.817612648, -fr.points[:, 1] * 1e3, atol=1e-6)
    # y up: the written joints are the camera-frame (y down) joints with y negated
    src = nyu.LAYOUT[JOINT_NAMES.index("middle_tip")]
    np.testing.assert_allclose(xyz[0, src], joints[0, JOINT_NAMES.index("middle_tip")] * [1e3, -1e3, 1e3],
                               atol=1e-6)
    rgb = np.array(Image.open(tmp_path / "depth_1_0000001.png"))
    mm = rgb[..., 2].astype(int) + (rgb[..., 1].astype(int) << 8)
    np.testing.assert_array_equal(mm, np.rint(np.where(depths[0] > 0, depths[0], 0) * 1e3))


def test_msra_dataset_folder_groups_gestures_by_subject(subject, tmp_path):
    depths, joints = synthetic_frames(subject, msra.CAMERA, n=1)
    for p in ("P0", "P1"):
        for g in ("1", "TIP"):
            msra.write_msra(tmp_path / p / g, depths, joints)
    seqs = open_dataset(tmp_path)
    assert [s.name for s in seqs] == ["P0/1", "P0/TIP", "P1/1", "P1/TIP"]
    groups = group_by_subject(seqs)
    assert [(n, len(s)) for n, s in groups] == [("P0", 2), ("P1", 2)]
    assert [s.name for s in open_dataset(tmp_path / "P1")] == ["P1/1", "P1/TIP"]


def test_subset_keeps_frames_and_joints_together(written):
    fmt, root, depths, joints = written
    s = open_dataset(root)[0].subset([1])
    assert len(s) == 1
    np.testing.assert_array_equal(s.depth(0), quantised(depths[1], fmt))
    m = np.array(s.layout) >= 0
    np.testing.assert_allclose(s.joints21(0)[m], joints[1][m], atol=1e-6)


# ---- bad files ----------------------------------------------------------------------------
def one_line(exc, path):
    text = str(exc.value)
    assert "\n" not in text and str(path) in text, text
    return text


def test_msra_bad_depth_files(tmp_path, subject):
    depths, joints = synthetic_frames(subject, msra.CAMERA, n=1)
    msra.write_msra(tmp_path / "P0" / "TIP", depths, joints)
    good = tmp_path / "P0" / "TIP" / "000000_depth.bin"
    data = good.read_bytes()
    cases = {"truncated": data[:-10], "header": data[:10],
             "wrong size": struct.pack("<6I", 640, 480, 0, 0, 10, 10) + data[24:],
             "bad box": struct.pack("<6I", 320, 240, 50, 50, 40, 60) + data[24:]}
    for name, content in cases.items():
        p = tmp_path / f"{name.replace(' ', '_')}_depth.bin"
        p.write_bytes(content)
        with pytest.raises(HandStudioError) as e:
            msra.decode(p)
        one_line(e, p)


def test_msra_bad_joint_file(tmp_path, subject):
    depths, joints = synthetic_frames(subject, msra.CAMERA, n=1)
    g = tmp_path / "P0" / "1"
    msra.write_msra(g, depths, joints)
    jf = g / "joint.txt"
    lines = jf.read_text().splitlines()
    for content in ("", "2\n" + lines[1] + "\n", lines[0] + "\n" + lines[1][:-40] + "\n",
                    "x\n" + lines[1] + "\n"):
        jf.write_text(content)
        with pytest.raises(HandStudioError) as e:
            open_dataset(g, format="msra")
        one_line(e, jf)


def test_nyu_bad_files(tmp_path, subject):
    from PIL import Image
    depths, joints = synthetic_frames(subject, nyu.CAMERA, n=1)
    nyu.write_nyu(tmp_path, depths, joints)
    png = tmp_path / "depth_1_0000001.png"
    Image.fromarray(np.zeros((480, 640), np.uint16)).save(png)          # 16-bit grey, not RGB
    with pytest.raises(HandStudioError) as e:
        nyu.decode(png)
    assert "RGB" in one_line(e, png)
    Image.fromarray(np.zeros((240, 320, 3), np.uint8)).save(png)        # wrong size
    with pytest.raises(HandStudioError) as e:
        nyu.decode(png)
    assert "640 x 480" in one_line(e, png)
    mat = tmp_path / "joint_data.mat"
    mat.write_bytes(mat.read_bytes()[:200])                              # truncated
    with pytest.raises(HandStudioError) as e:
        open_dataset(tmp_path)
    one_line(e, mat)
    mat.write_bytes(b"MATLAB 5.0 MAT-file, nonsense" + b"\0" * 100)
    with pytest.raises(HandStudioError) as e:
        open_dataset(tmp_path)
    one_line(e, mat)


def test_icvl_and_bighand_bad_text(tmp_path, subject):
    depths, joints = synthetic_frames(subject, icvl.CAMERA, n=1)
    icvl.write_icvl(tmp_path / "icvl", depths, joints)
    lf = tmp_path / "icvl" / "labels.txt"
    good = lf.read_text().split()
    for content in (" ".join(good[:-3]), " ".join(good[:5] + ["nan"] + good[6:]),
                    " ".join(["../../etc/passwd"] + good[1:]), " ".join(["seq01/missing.png"] + good[1:])):
        lf.write_text(content + "\n")
        with pytest.raises(HandStudioError) as e:
            icvl.read_icvl(lf)
        one_line(e, lf)
    depths, joints = synthetic_frames(subject, bighand.CAMERA, n=1)
    bighand.write_bighand(tmp_path / "bh", depths, joints)
    af = tmp_path / "bh" / "Training_Annotation.txt"
    good = af.read_text().split()
    for content in (" ".join(good[:10]), " ".join(good[:3] + ["abc"] + good[4:]),
                    " ".join(["image_D99999999.png"] + good[1:])):
        af.write_text(content + "\n")
        with pytest.raises(HandStudioError) as e:
            bighand.read_bighand(af)
        one_line(e, af)


def test_not_a_dataset(tmp_path):
    (tmp_path / "x.txt").write_text("hello\n")
    assert detect_format(tmp_path) is None
    with pytest.raises(HandStudioError) as e:
        open_dataset(tmp_path)
    assert "--format" in one_line(e, tmp_path)
    with pytest.raises(HandStudioError):
        open_dataset(tmp_path, format="kinect")
    assert load_dataset_frame(tmp_path / "x.txt") is None
