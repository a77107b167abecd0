"""Issue 15: each hostile or mistaken input the red-team pass found, as a named test.

Loaders that could exhaust memory or hang run in a child process under a memory cap
(tests/hostile.py: RLIMIT_AS, a generous timeout), so a regression fails the test instead of
the machine. Every case must end in one line naming the file (HandStudioError), or load.
"""
from __future__ import annotations

import io
import json
import os
import zipfile
from pathlib import Path

import numpy as np
import pytest

from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.model.hand_model import FORMAT_VERSION, load_model, model_arrays
from handstudio.engine.model.template import load_template
from tests.hostile import run_capped

LOAD_POINTS = "handstudio.engine.formats.clouds:load_points"
LOAD_PROJECT = "handstudio.engine.files.project:load_project"
LOAD_MODEL = "handstudio.engine.model.hand_model:load_model"
LOAD_RESULT = "handstudio.engine.fit.result:load_result"


@pytest.fixture(scope="module")
def template():
    return load_template()


def _npy_header(shape, dtype="<f8") -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": dtype, "fortran_order": False,
                                                "shape": tuple(shape)})
    return buf.getvalue()


def _zeros_member(zf: zipfile.ZipFile, name: str, shape, chunk=1 << 24) -> None:
    """A deflated .npy member of zeros declaring `shape` (float64), streamed."""
    nbytes = int(np.prod(shape)) * 8
    info = zipfile.ZipInfo(name, (1980, 1, 1, 0, 0, 0))
    info.compress_type = zipfile.ZIP_DEFLATED
    with zf.open(info, "w", force_zip64=True) as fh:
        fh.write(_npy_header(shape))
        zero = bytes(chunk)
        left = nbytes
        while left > 0:
            fh.write(zero[:min(chunk, left)])
            left -= chunk


def _deflated_zip(path, members: dict, huge: dict = ()):
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED, compresslevel=9) as zf:
        for name, data in members.items():
            zf.writestr(zipfile.ZipInfo(name, (1980, 1, 1, 0, 0, 0)), data,
                        compress_type=zipfile.ZIP_DEFLATED)
        for name, shape in dict(huge).items():
            _zeros_member(zf, name, shape)


def _npy_bytes(a) -> bytes:
    buf = io.BytesIO()
    np.save(buf, np.asarray(a), allow_pickle=False)
    return buf.getvalue()


def _model_members(m, **changes) -> dict:
    arrays = model_arrays(m)
    arrays["format_version"] = np.array(FORMAT_VERSION, np.int64)
    arrays["kind"] = np.array("handstudio-model", dtype="U32")
    arrays.update(changes)
    return {k + ".npy": _npy_bytes(v) for k, v in arrays.items() if v is not None}


def _write_model(path, m, **changes):
    _deflated_zip(path, _model_members(m, **changes))
    return path


def _one_line_naming(outcome, path):
    assert outcome.kind == "error", (outcome.kind, outcome.message)
    assert str(path) in outcome.message and "\n" not in outcome.message.strip()


# ---------------------------------------------------------------------------------------
# data lost
# ---------------------------------------------------------------------------------------
def test_fit_refuses_out_that_is_its_input_cloud(tmp_path):
    from handstudio.app.cli import main
    from handstudio.engine.formats.clouds import save_points

    cloud = tmp_path / "in.npz"
    np.savez(cloud, points=np.random.default_rng(0).normal(size=(50, 3)) * 0.03 + [0, 0, 0.5])
    pose = tmp_path / "pose.json"
    pose.write_text(json.dumps({"theta": [0.0] * load_template().n_dofs}))
    before = cloud.read_bytes()
    assert main(["fit", str(cloud), "--init", str(pose), "--out", str(cloud), "--quiet"]) == 2
    assert cloud.read_bytes() == before
    ply = tmp_path / "in.ply"
    save_points(ply, np.random.default_rng(1).normal(size=(50, 3)) * 0.03 + [0, 0, 0.5])
    before = ply.read_bytes()
    assert main(["fit", str(ply), "--out", str(tmp_path / "r.npz"), "--report", str(ply),
                 "--quiet"]) == 2
    assert ply.read_bytes() == before
    link = tmp_path / "alias.ply"                       # another name of the same file
    os.link(ply, link)
    assert main(["fit", str(ply), "--out", str(tmp_path / "r.npz"), "--report", str(link),
                 "--quiet"]) == 2
    assert ply.read_bytes() == before and not (tmp_path / "r.npz").exists()


def test_outputs_inside_an_input_folder_are_refused(tmp_path):
    from handstudio.engine.core.atomic_file import check_outputs

    (tmp_path / "rec").mkdir()
    (tmp_path / "rec" / "000000.ply").write_bytes(b"x")
    with pytest.raises(HandStudioError, match="inside the input folder"):
        check_outputs([tmp_path / "rec" / "000000.ply"], [tmp_path / "rec"])
    check_outputs([tmp_path / "rec" / "new.npz"], [tmp_path / "rec"])      # a new file is fine
    with pytest.raises(HandStudioError, match="same file"):
        (tmp_path / "x").mkdir()
        check_outputs([tmp_path / "a.npz", tmp_path / "x" / ".." / "a.npz"])


# ---------------------------------------------------------------------------------------
# memory and time exhausted by small files
# ---------------------------------------------------------------------------------------
def test_project_member_declaring_a_huge_zero_array(tmp_path):
    from handstudio.engine.data.frame import Frame
    from handstudio.engine.files.project import FrameEntry, Project, SubjectEntry, save_project

    good = tmp_path / "good.hsproj"
    fr = Frame(points=np.random.default_rng(0).normal(size=(20, 3)))
    save_project(good, Project(subjects=(SubjectEntry("s", frames=(FrameEntry(frame=fr),)),)))
    bad = tmp_path / "bad.hsproj"
    with zipfile.ZipFile(good) as zi:
        members = {i.filename: zi.read(i) for i in zi.infolist()
                   if i.filename != "subjects/0/frames/0/points.npy"}
    _deflated_zip(bad, members, {"subjects/0/frames/0/points.npy": (40_000_000, 3)})  # ~1 GB
    assert bad.stat().st_size < 2 << 20
    out = run_capped(LOAD_PROJECT, bad)
    _one_line_naming(out, bad)
    assert out.peak_mb - out.base_mb < 200, out


def test_model_with_an_unused_huge_member(tmp_path, template):
    bad = tmp_path / "m.npz"
    _deflated_zip(bad, _model_members(template), {"junk.npy": (40_000_000, 3)})
    out = run_capped(LOAD_MODEL, bad)
    assert out.kind in ("ok", "error") and out.peak_mb - out.base_mb < 200, out
    plain = tmp_path / "plain.npz"                      # a plausible unused member: loaded past
    _deflated_zip(plain, {**_model_members(template),
                          "extra.npy": _npy_bytes(np.random.default_rng(0).normal(size=20000))})
    assert load_model(plain).n_vertices == template.n_vertices


def test_cloud_npz_declaring_a_huge_zero_array(tmp_path):
    bad = tmp_path / "c.npz"
    _deflated_zip(bad, {}, {"points.npy": (60_000_000, 3)})
    out = run_capped(LOAD_POINTS, bad)
    _one_line_naming(out, bad)
    assert out.peak_mb - out.base_mb < 200, out


def test_memory_error_becomes_one_line(tmp_path, monkeypatch):
    from handstudio.engine.core import guard
    from handstudio.engine.formats.clouds import load_points, save_points

    f = tmp_path / "a.npy"
    save_points(f, np.zeros((10, 3)) + [0, 0, 0.5])

    def boom(*a, **k):
        raise MemoryError

    monkeypatch.setattr(guard.np, "empty", boom)
    with pytest.raises(HandStudioError, match="not enough memory") as e:
        load_points(f)
    assert str(f) in str(e.value)


def test_ply_with_a_huge_face_element_before_the_vertices(tmp_path):
    n_faces = 1_000_000
    head = (b"ply\nformat binary_little_endian 1.0\n"
            + f"element face {n_faces}\n".encode() + b"property list uchar int vertex_indices\n"
            b"element vertex 3\nproperty float x\nproperty float y\nproperty float z\nend_header\n")
    face = np.zeros(n_faces, dtype=[("n", "u1"), ("i", "<i4", (3,))])
    face["n"] = 3
    verts = np.array([[0, 0, 0.5], [0.01, 0, 0.5], [0, 0.01, 0.5]], "<f4")
    f = tmp_path / "faces_first.ply"
    f.write_bytes(head + face.tobytes() + verts.tobytes())
    out = run_capped(LOAD_POINTS, f)
    assert out.kind == "ok", out
    from handstudio.engine.formats.clouds import load_points
    assert np.allclose(load_points(f).points, verts, atol=1e-7)


def test_pcd_lzf_of_overlapping_back_references(tmp_path):
    """A tiny LZF block of back references declaring far more data than LZF's ratio bound
    is refused from its header; a legal overlapping one decompresses like the reference."""
    from handstudio.engine.formats import cloud_kernels as ck
    from handstudio.engine.formats.pcd import lzf_decompress
    from tests.engine.reference_numpy import lzf_reference

    refs = bytes([0x00, 0x41]) + bytes([0xE0, 0xFF, 0x00]) * 200_000    # 'A' then 264-byte copies
    usize = 1 + 264 * 200_000
    npts = usize // 12
    hdr = (f"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH {npts}\n"
           f"HEIGHT 1\nPOINTS {npts}\nDATA binary_compressed\n").encode()
    import struct
    f = tmp_path / "bomb.pcd"
    f.write_bytes(hdr + struct.pack("<II", len(refs), npts * 12) + refs)
    out = run_capped(LOAD_POINTS, f)
    _one_line_naming(out, f)
    assert "refusing" in out.message or "decompresses" in out.message
    data = lzf_decompress(refs[:2 + 3 * 1000], 1 + 264 * 1000)
    status, ref = lzf_reference(refs[:2 + 3 * 1000], 1 + 264 * 1000)
    assert status == ck.LZF_OK and bytes(data) == ref == b"A" * (1 + 264 * 1000)


@pytest.mark.parametrize("reader", ["points", "project", "model", "export", "fit", "info"])
def test_a_fifo_is_refused_not_read(tmp_path, reader):
    suffix = {"points": ".ply", "project": ".hsproj", "model": ".npz", "export": ".npz",
              "fit": ".ply", "info": ".npz"}[reader]
    fifo = tmp_path / f"pipe{suffix}"
    os.mkfifo(fifo)
    target, args = {
        "points": (LOAD_POINTS, [fifo]), "project": (LOAD_PROJECT, [fifo]),
        "model": (LOAD_MODEL, [fifo]),
        "export": ("tests.engine.test_hostile_inputs:_cli", ["export", fifo, "--out", tmp_path / "x.obj"]),
        "fit": ("tests.engine.test_hostile_inputs:_cli", ["fit", fifo, "--out", tmp_path / "r.npz", "--quiet"]),
        "info": ("tests.engine.test_hostile_inputs:_cli", ["info", fifo]),
    }[reader]
    out = run_capped(target, *args, timeout=60)
    assert out.kind == "error", out
    assert "FIFO" in out.message and str(fifo) in out.message


def _cli(*argv):
    """The CLI in a child: a HandStudioError is what it prints and exits 2 with."""
    import contextlib

    from handstudio.app.cli import main

    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        code = main(list(argv))
    if code == 2:
        raise HandStudioError(err.getvalue().strip().splitlines()[-1])
    if code:
        raise RuntimeError(f"exit {code}: {err.getvalue()}")


@pytest.mark.parametrize("name, target", [("zero.hsproj", LOAD_PROJECT), ("zero.ply", LOAD_POINTS),
                                          ("zero.npz", LOAD_MODEL)])
def test_a_symlink_to_dev_zero_is_refused(tmp_path, name, target):
    link = tmp_path / name
    os.symlink("/dev/zero", link)
    out = run_capped(target, link, timeout=60)
    _one_line_naming(out, link)
    assert "character device" in out.message


@pytest.mark.parametrize("name, size", [("sparse.xyz", 2 << 30), ("big.ply", 6 << 30)])
def test_huge_sparse_files_are_refused_by_size(tmp_path, name, size):
    f = tmp_path / name
    with open(f, "wb") as fh:
        fh.truncate(size)
    out = run_capped(LOAD_POINTS, f, timeout=60)
    _one_line_naming(out, f)
    assert "is not read" in out.message
    assert out.peak_mb - out.base_mb < 100


def test_a_cloud_over_the_budget_is_subsampled():
    from handstudio.engine.data.frame import Frame, limit_points

    rng = np.random.default_rng(0)
    big = Frame(points=rng.normal(size=(50_000, 3)), source="big.ply")
    small = Frame(points=rng.normal(size=(100, 3)), source="small.ply")
    (a, b), notes = limit_points([big, small], 5000)
    assert a.n_points == 5000 and b is small
    assert notes == ["big.ply: 50000 points subsampled to 5000"]
    idx = np.flatnonzero((big.points[:, None, 0] == a.points[None, :, 0]).any(axis=1))
    assert len(idx) == 5000                               # a subset, in the original order
    assert np.array_equal(big.points[idx], a.points)
    (a2, _), _ = limit_points([big, small], 5000)
    assert np.array_equal(a.points, a2.points)            # deterministic


@pytest.mark.parametrize("argv, words", [
    (["train", "DATA", "--components", "1000000000", "--out", "OUT/m.npz"], "--components must be"),
    (["synth", "OUT/s", "--points", str(10 ** 12)], "--points must be"),
    (["synth", "OUT/s", "--subjects", str(10 ** 9)], "--subjects must be"),
    (["synth", "OUT/s", "--frames", str(10 ** 9)], "--frames must be"),
    (["synth", "OUT/s", "--subjects", "5000", "--frames", "5000"], "at most"),
    (["fit", "DATA", "--points", str(10 ** 9), "--out", "OUT/r.npz"], "--points must be"),
    (["eval", "DATA", "--components", "1..1000000000", "--out", "OUT/e"], "components must be"),
])
def test_counts_are_bounded_before_any_work(tmp_path, capsys, argv, words):
    from handstudio.app.cli import main

    argv = [a.replace("DATA", str(tmp_path / "data")).replace("OUT", str(tmp_path / "out"))
            for a in argv]
    assert main(argv) == 2
    assert words in capsys.readouterr().err
    assert not (tmp_path / "out").exists()                # nothing written, no folder made


# ---------------------------------------------------------------------------------------
# tracebacks instead of the one-line error
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("case", ["text_version", "array_version", "nested_meta", "zero_d_dofs",
                                  "corrupt_magic", "zip_version"])
def test_bad_model_files_give_one_line(tmp_path, template, case):
    f = tmp_path / f"{case}.npz"
    if case == "text_version":
        _write_model(f, template, format_version=np.array("one"))
    elif case == "array_version":
        _write_model(f, template, format_version=np.array([1, 1]))
    elif case == "nested_meta":
        _write_model(f, template, meta_json=np.array("[" * 100_000 + "]" * 100_000))
    elif case == "zero_d_dofs":
        _write_model(f, template, dof_axis=np.array(3), theta_min=np.array(0.0))
    elif case == "corrupt_magic":
        members = _model_members(template)
        members["V.npy"] = b"\x93NUMPX" + members["V.npy"][6:]
        _deflated_zip(f, members)
    elif case == "zip_version":
        _write_model(f, template)
        data = bytearray(f.read_bytes())
        i = data.find(b"PK\x01\x02")                      # first central directory entry
        data[i + 6:i + 8] = (255).to_bytes(2, "little")   # "version needed to extract" 25.5
        j = data.find(b"PK\x03\x04")
        data[j + 4:j + 6] = (255).to_bytes(2, "little")
        f.write_bytes(bytes(data))
    with pytest.raises(HandStudioError) as e:
        load_model(f)
    assert str(f) in str(e.value) and "\n" not in str(e.value)


@pytest.mark.parametrize("change, words", [
    ("zero_q", "not a rotation"), ("dof_axis_5", "dof_axis"), ("nan_limits", "NaN"),
    ("swapped_limits", "swapped"), ("float_faces", "integers"), ("negative_weights", "negative"),
])
def test_invalid_models_are_refused(tmp_path, template, change, words):
    f = tmp_path / f"{change}.npz"
    a = model_arrays(template)
    if change == "zero_q":
        _write_model(f, template, Q=np.zeros_like(a["Q"]))
    elif change == "dof_axis_5":
        ax = a["dof_axis"].copy()
        ax[10] = 5
        _write_model(f, template, dof_axis=ax)
    elif change == "nan_limits":
        lo = a["theta_min"].copy()
        lo[8] = np.nan
        _write_model(f, template, theta_min=lo)
    elif change == "swapped_limits":
        _write_model(f, template, theta_min=a["theta_max"], theta_max=a["theta_min"])
    elif change == "float_faces":
        _write_model(f, template, faces=a["faces"].astype(float) + 0.5)
    elif change == "negative_weights":
        w = a["weights"].copy()
        w[0, 0] -= 0.5
        w[0, 1] += 0.5
        _write_model(f, template, weights=w)
    with pytest.raises(HandStudioError, match=words) as e:
        load_model(f)
    assert str(f) in str(e.value)


@pytest.fixture(scope="module")
def result_file(tmp_path_factory, template):
    from handstudio.engine.fit.result import FitResult, save_result

    d = tmp_path_factory.mktemp("res")
    rng = np.random.default_rng(0)
    n, D = 30, template.n_dofs
    res = FitResult(model=template, beta=template.default_beta(), thetas=np.zeros((2, D)),
                    init_thetas=np.zeros((2, D)), init_method="auto",
                    points=[rng.normal(size=(n, 3)), rng.normal(size=(n, 3))], normals=[None, None],
                    faces=[np.zeros(n, np.int64)] * 2, barys=[np.full((n, 2), 0.3)] * 2,
                    distances=[np.zeros(n)] * 2, sources=("a", "b"), report={"rmse_mm": 0.0})
    save_result(res, d / "r.npz")
    return d / "r.npz"


def _rewrite_result(src, dst, **changes):
    with zipfile.ZipFile(src) as zi:
        members = {i.filename: zi.read(i) for i in zi.infolist()}
    for k, v in changes.items():
        members[k + ".npy"] = v if isinstance(v, bytes) else _npy_bytes(v)
    _deflated_zip(dst, members)
    return dst


@pytest.mark.parametrize("change, words", [
    ("nested_report", "nested"), ("short_has_normals", "agree"), ("nan_points", "NaN"),
    ("init_shape", "agree"), ("version_text", "format_version"),
])
def test_bad_fit_results_give_one_line_and_export_refuses_them(tmp_path, result_file, change, words, capsys):
    from handstudio.app.cli import main
    from handstudio.engine.fit.result import load_result

    good = load_result(result_file)
    pts = np.concatenate(good.points)
    changes = {
        "nested_report": {"report_json": np.array("[" * 5000 + "]" * 5000)},
        "short_has_normals": {"has_normals": np.array([False])},
        "nan_points": {"points": np.where(np.arange(len(pts))[:, None] == 3, np.nan, pts)},
        "init_shape": {"init_thetas": np.zeros((2, 5))},
        "version_text": {"format_version": np.array("1")},
    }[change]
    f = _rewrite_result(result_file, tmp_path / f"{change}.npz", **changes)
    with pytest.raises(HandStudioError, match=words) as e:
        load_result(f)
    assert str(f) in str(e.value)
    assert main(["export", str(f), "--out", str(tmp_path / "x.json")]) == 2
    assert str(f) in capsys.readouterr().err and not (tmp_path / "x.json").exists()


@pytest.mark.parametrize("content, words", [
    ('{"theta": 5}', "list"), ("[" * 50 + "]" * 50, "nested"), ('{"pose": [1]}', "no 'theta'"),
    ('{"theta": [[1, 2], [3]]}', "lengths"), ('{"theta": [1, NaN]}', "not valid JSON"),
    ('{"theta": ["a", 1]}', "numbers only"), ("NPZ", "not a readable NumPy"),
    ('{"theta": [1, 2, 3]}', "numbers, the model"),
    ("[" + "[]," * 20000 + "[]]", "arrays/objects"),
])
def test_pose_files_are_parsed_with_care(tmp_path, template, content, words):
    from handstudio.engine.formats.pose_file import load_pose_file

    f = tmp_path / ("p.npy" if content == "NPZ" else "p.json")
    if content == "NPZ":
        np.savez(tmp_path / "p.npz", theta=np.zeros(template.n_dofs))
        (tmp_path / "p.npz").rename(f)
    else:
        f.write_text(content)
    with pytest.raises(HandStudioError, match=words) as e:
        load_pose_file(f, template.n_dofs)
    assert str(f) in str(e.value)
    if f.suffix == ".npy":                           # the same names with good contents load
        np.save(f, np.zeros((2, template.n_dofs)))
        assert load_pose_file(f, template.n_dofs).shape == (2, template.n_dofs)
    else:
        f.write_text(json.dumps({"theta": [0.1] * template.n_dofs}))
        assert load_pose_file(f, template.n_dofs).shape == (template.n_dofs,)


# ---------------------------------------------------------------------------------------
# projects: references, timestamps, cameras
# ---------------------------------------------------------------------------------------
def _project_with(tmp_path, frames_doc, extra_members=None):
    manifest = {"kind": "handstudio-project", "schema_version": 1, "model": None,
                "subjects": [{"name": "s", "frames": frames_doc}]}
    members = {"project.json": json.dumps(manifest).encode()}
    members.update(extra_members or {})
    f = tmp_path / "p.hsproj"
    _deflated_zip(f, members)
    return f


@pytest.mark.parametrize("ref", ["/etc/passwd", "../../etc/passwd", "LINK"])
def test_project_references_outside_its_folder_are_refused(tmp_path, ref):
    from handstudio.engine.files.project import load_project

    (tmp_path / "proj").mkdir()
    if ref == "LINK":                                  # a symlink inside pointing outside
        os.symlink("/etc/passwd", tmp_path / "proj" / "frame.ply")
        ref = "frame.ply"
    doc = [{"path": {"relative": ref, "absolute": ref if ref.startswith("/") else None}}]
    f = _project_with(tmp_path / "proj", doc)
    with pytest.raises(HandStudioError, match="outside the project.*not a HandStudio data file") as e:
        load_project(f)
    assert str(f) in str(e.value)
    assert len(load_project(f, allow_outside=True).subjects[0].frames) == 1


def test_project_beside_its_dataset_opens_strict_mode_refuses(tmp_path):
    """A project saved beside its data (../data/0.ply) opens by default; allow_outside=False
    refuses every outside reference."""
    from handstudio.engine.files.project import load_project

    (tmp_path / "proj").mkdir()
    (tmp_path / "data").mkdir()
    (tmp_path / "data" / "0.ply").write_bytes(b"")
    f = _project_with(tmp_path / "proj", [{"path": {"relative": "../data/0.ply", "absolute": None}}])
    assert load_project(f).subjects[0].frames[0].path == str(tmp_path / "data" / "0.ply")
    with pytest.raises(HandStudioError, match="outside the project"):
        load_project(f, allow_outside=False)


def test_project_inside_references_still_load(tmp_path):
    from handstudio.engine.files.project import load_project

    (tmp_path / "data").mkdir()
    (tmp_path / "data" / "0.ply").write_bytes(b"")
    f = _project_with(tmp_path, [{"path": {"relative": "data/0.ply", "absolute": None}}])
    assert load_project(f).subjects[0].frames[0].path == str(tmp_path / "data" / "0.ply")


@pytest.mark.parametrize("field, value, words", [
    ("timestamp", "Infinity", "timestamp"), ("camera", {"width": 64, "height": 48, "fx": 1e-300,
                                                        "fy": 50.0, "cx": 32, "cy": 24}, "focal"),
])
def test_project_frames_with_impossible_values(tmp_path, field, value, words):
    from handstudio.engine.files.project import load_project

    fd = {"embedded": "f/", "source": "", "normals": False, "pixels": False}
    fd[field] = value
    text = json.dumps({"kind": "handstudio-project", "schema_version": 1, "model": None,
                       "subjects": [{"name": "s", "frames": [fd]}]})
    text = text.replace('"Infinity"', "Infinity")
    f = tmp_path / "p.hsproj"
    _deflated_zip(f, {"project.json": text.encode(), "f/points.npy": _npy_bytes(np.zeros((5, 3)))})
    with pytest.raises(HandStudioError, match=words) as e:
        load_project(f)
    assert str(f) in str(e.value)


# ---------------------------------------------------------------------------------------
# smaller
# ---------------------------------------------------------------------------------------
def test_fit_needs_ten_points_names_the_frame():
    from handstudio.engine.data.frame import Frame
    from handstudio.engine.fit.subject import fit_subject

    with pytest.raises(HandStudioError, match="few.ply: a fit needs at least 10 points"):
        fit_subject(load_template(), [Frame(points=np.zeros((5, 3)) + [0, 0, 0.5], source="few.ply")])


def test_camera_json_errors_name_the_file(tmp_path):
    from handstudio.engine.formats.recording import read_recording

    (tmp_path / "camera.json").write_text(json.dumps(
        {"kind": "depth", "camera": {"width": 64, "height": 48, "fx": -1, "fy": 50, "cx": 3, "cy": 3}}))
    with pytest.raises(HandStudioError) as e:
        read_recording(tmp_path)
    assert str(tmp_path / "camera.json") in str(e.value)


def _unprivileged(fn):
    """Run fn() in a forked child as user nobody; its exception text or None."""
    import traceback

    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:                                         # child
        os.close(r)
        msg = b""
        try:
            os.setgid(65534)
            os.setuid(65534)
            fn()
        except BaseException as e:   # noqa: BLE001
            msg = (str(e) if isinstance(e, HandStudioError) else traceback.format_exc()).encode()
        os.write(w, msg or b"OK")
        os._exit(0)
    os.close(w)
    with os.fdopen(r, "rb") as fh:
        text = fh.read().decode()
    os.waitpid(pid, 0)
    return text


@pytest.mark.skipif(os.geteuid() != 0, reason="needs root to drop to another user")
def test_an_unwritable_output_folder_is_found_before_the_work():
    import shutil
    import tempfile

    from handstudio.engine.core.atomic_file import check_outputs

    tmp_path = Path(tempfile.mkdtemp(prefix="handstudio-ro-"))   # /tmp: nobody may enter it
    os.chmod(tmp_path, 0o777)
    ro = tmp_path / "ro"
    ro.mkdir()
    os.chmod(ro, 0o555)
    try:
        _check_unwritable(tmp_path, ro, check_outputs)
    finally:
        shutil.rmtree(tmp_path, ignore_errors=True)


def _check_unwritable(tmp_path, ro, check_outputs):
    text = _unprivileged(lambda: check_outputs([ro / "r.npz"]))
    assert "cannot write in" in text and str(ro) in text
    text = _unprivileged(lambda: check_outputs([(tmp_path / "w" / "r.npz", {"make_parents": True}),
                                                 ro / "report.json"]))
    assert "cannot write in" in text and "report.json" in text
