"""Project files: round trips, relative references, refusal of damaged or hostile files
(truncation, path traversal, pickles, zip bombs, newer schema), atomic saves, autosave."""
from __future__ import annotations

import io
import json
import os
import shutil
import zipfile
from pathlib import Path

import numpy as np
import pytest

import handstudio.engine.files.project as pj
from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.data.camera import camera_preset
from handstudio.engine.data.frame import Frame
from handstudio.engine.files.export import load_export_source
from handstudio.engine.files.project import (FrameEntry, Project, SubjectEntry, autosave_path,
                                             discard_autosave, find_autosave, load_project,
                                             project_from_result, recover_project, save_autosave,
                                             save_project, subject_frames)
from handstudio.engine.model.hand_model import save_model
from handstudio.engine.model.template import load_template, mirror_model
from tests.engine.test_export import make_result

ARRAY_FIELDS = ("faces", "V", "L", "weights", "parents", "Q", "dof_bone", "dof_axis",
                "theta_min", "theta_max", "ring_index", "ring_offsets")


# ---- building and comparing --------------------------------------------------------------
@pytest.fixture(scope="module")
def model():
    return load_template()


@pytest.fixture(scope="module")
def results(model):
    return make_result(model, n_frames=2, n_points=80, seed=1), \
        make_result(mirror_model(model), n_frames=1, n_points=50, seed=2)


def build_project(root: Path, model, results) -> Project:
    data = root / "data"
    (data / "subject-a").mkdir(parents=True)
    rng = np.random.default_rng(0)
    refs = []
    for i in range(2):
        p = data / "subject-a" / f"{i:06d}.npy"
        np.save(p, rng.normal(size=(30, 3)) * 0.05 + [0, 0, 0.5])
        refs.append(FrameEntry(path=str(p)))
    # a RealSense-style model, not the default: the field must survive the round trip
    cam = camera_preset("kinect2").with_(distortion=(0.1, -0.05, 0.0, 0.0, 0.01),
                                         distortion_model="inverse_brown_conrady")
    emb = FrameEntry(frame=Frame(points=rng.normal(size=(40, 3)), normals=rng.normal(size=(40, 3)),
                                 camera=cam, pixels=rng.integers(0, 400, size=(40, 2)),
                                 timestamp=1.25, source="live #3"))
    emb2 = FrameEntry(frame=Frame(points=rng.normal(size=(10, 3)), source="cloud.ply"))
    D = model.n_dofs
    a = SubjectEntry(name="subject-a", frames=tuple(refs), group="man",
                     init_thetas=rng.normal(size=(2, D)), thetas=rng.normal(size=(2, D)),
                     beta=np.array([1.02]), result=results[0], meta={"note": "ref frames"})
    b = SubjectEntry(name="subject b", frames=(emb, emb2), group="", beta=None,
                     result=results[1], meta={})
    c = SubjectEntry(name="empty")
    return Project(model=model, datasets=(str(data),), subjects=(a, b, c),
                   settings={"l_shape": 0.05, "schedule": [["NonLinear", 10]], "fixed_dofs": [6, 7]},
                   meta={"title": "test project", "nested": {"x": [1, 2.5, None]}})


def same_model(a, b):
    assert all(np.array_equal(getattr(a, k), getattr(b, k)) for k in ARRAY_FIELDS)
    assert a.bone_names == b.bone_names and a.dof_names == b.dof_names
    assert a.side == b.side and a.meta == b.meta


def same_result(a, b):
    same_model(a.model, b.model)
    for k in ("beta", "thetas", "init_thetas"):
        assert np.array_equal(getattr(a, k), getattr(b, k))
    for k in ("points", "faces", "barys", "distances"):
        assert all(np.array_equal(x, y) for x, y in zip(getattr(a, k), getattr(b, k)))
    assert all((x is None and y is None) or np.array_equal(x, y) for x, y in zip(a.normals, b.normals))
    assert a.sources == b.sources and a.report == b.report and a.init_method == b.init_method


def same_project(a: Project, b: Project):
    assert (a.model is None) == (b.model is None)
    if a.model is not None:
        same_model(a.model, b.model)
    assert a.model_path == b.model_path
    assert a.datasets == b.datasets and a.settings == b.settings and a.meta == b.meta
    assert len(a.subjects) == len(b.subjects)
    for s, t in zip(a.subjects, b.subjects):
        assert (s.name, s.group, s.meta) == (t.name, t.group, t.meta)
        for k in ("init_thetas", "thetas", "beta"):
            x, y = getattr(s, k), getattr(t, k)
            assert (x is None and y is None) or np.array_equal(x, y), k
        assert len(s.frames) == len(t.frames)
        for f, g in zip(s.frames, t.frames):
            assert f.path == g.path
            if f.frame is not None:
                for k in ("points", "normals", "pixels"):
                    x, y = getattr(f.frame, k), getattr(g.frame, k)
                    assert (x is None and y is None) or np.array_equal(x, y), k
                assert f.frame.camera == g.frame.camera
                assert (f.frame.source, f.frame.timestamp) == (g.frame.source, g.frame.timestamp)
        assert (s.result is None) == (t.result is None)
        if s.result is not None:
            same_result(s.result, t.result)


@pytest.fixture
def proj(tmp_path, model, results):
    return build_project(tmp_path, model, results)


# ---- round trips -------------------------------------------------------------------------
def test_round_trip(tmp_path, proj):
    p = tmp_path / "work.hsproj"
    save_project(p, proj)
    back = load_project(p)
    same_project(proj, back)
    # the result fitted with the project's model shares it; the mirrored one embeds its own
    assert back.subjects[0].result.model is back.model
    assert back.subjects[1].result.model.side == "left"
    # saving what was loaded gives the same content
    save_project(tmp_path / "again.hsproj", back)
    same_project(back, load_project(tmp_path / "again.hsproj"))
    assert sorted(x.name for x in tmp_path.iterdir()) == ["again.hsproj", "data", "work.hsproj"]


def test_references_are_relative_to_the_project(tmp_path, proj):
    p = tmp_path / "work.hsproj"
    save_project(p, proj)
    with zipfile.ZipFile(p) as zf:
        doc = json.loads(zf.read("project.json"))
    assert doc["datasets"][0]["relative"] == "data"
    assert doc["subjects"][0]["frames"][0]["path"]["relative"] == "data/subject-a/000000.npy"
    # move the project together with its data: references follow
    moved = tmp_path / "moved"
    moved.mkdir()
    shutil.move(str(p), moved / "work.hsproj")
    shutil.move(str(tmp_path / "data"), moved / "data")
    back = load_project(moved / "work.hsproj")
    assert back.datasets == (str(moved / "data"),)
    fr = subject_frames(back.subjects[0])
    assert len(fr) == 2 and fr[0].points.shape == (30, 3)
    assert np.array_equal(fr[0].points, np.load(moved / "data" / "subject-a" / "000000.npy"))


def test_model_reference_and_minimal_project(tmp_path, model):
    save_model(model, tmp_path / "m.npz")
    p = Project(model_path=str(tmp_path / "m.npz"))
    save_project(tmp_path / "p.hsproj", p)
    back = load_project(tmp_path / "p.hsproj")
    assert back.model is None and back.model_path == str(tmp_path / "m.npz")
    assert pj.project_model(back).n_vertices == model.n_vertices
    save_project(tmp_path / "e.hsproj", Project())
    assert load_project(tmp_path / "e.hsproj").subjects == ()


def test_project_from_result_exports(tmp_path, results):
    p = tmp_path / "r.hsproj"
    save_project(p, project_from_result(results[0], "alice"))
    src = load_export_source(p)
    assert src.n_frames == 2 and np.array_equal(src.thetas, results[0].thetas)
    from handstudio.app.cli import main
    assert main(["export", str(p), "--out", str(tmp_path / "a.glb"), "--frame", "1"]) == 0


def test_export_source_needs_a_subject_when_ambiguous(tmp_path, proj):
    p = tmp_path / "work.hsproj"
    save_project(p, proj)
    with pytest.raises(HandStudioError, match="--subject"):
        load_export_source(p)
    src = load_export_source(p, subject="subject b")
    assert src.model.side == "left" and src.n_frames == 1
    with pytest.raises(HandStudioError, match="no subject 'nobody'"):
        load_export_source(p, subject="nobody")


def test_save_refuses_inconsistent_projects(tmp_path, model):
    bad = Project(model=model, subjects=(SubjectEntry(name="x", thetas=np.zeros((1, 5))),))
    with pytest.raises(HandStudioError, match="thetas has shape"):
        save_project(tmp_path / "x.hsproj", bad)
    dup = Project(subjects=(SubjectEntry(name="x"), SubjectEntry(name="x")))
    with pytest.raises(HandStudioError, match="unique"):
        save_project(tmp_path / "x.hsproj", dup)
    assert not any(tmp_path.iterdir())
    with pytest.raises(HandStudioError, match="is a folder"):
        save_project(tmp_path, Project())
    with pytest.raises(HandStudioError, match="does not exist"):
        save_project(tmp_path / "no" / "x.hsproj", Project())


# ---- damaged and hostile files -----------------------------------------------------------
def _rewrite(src: Path, dst: Path, edit=None, extra=()):
    """Copy the archive src to dst, editing the manifest (edit(doc) -> doc) and adding
    extra (name, bytes) members."""
    with zipfile.ZipFile(src) as zi, zipfile.ZipFile(dst, "w", zipfile.ZIP_DEFLATED) as zo:
        for info in zi.infolist():
            data = zi.read(info)
            if info.filename == "project.json" and edit is not None:
                data = json.dumps(edit(json.loads(data))).encode()
            zo.writestr(info.filename, data)
        for name, data in extra:
            zo.writestr(name, data)


@pytest.fixture
def saved(tmp_path, proj):
    p = tmp_path / "work.hsproj"
    save_project(p, proj)
    return p


def _listing(root: Path):
    return sorted(str(p.relative_to(root)) for p in root.rglob("*"))


def test_truncated_and_corrupt_files_are_refused(tmp_path, saved):
    data = saved.read_bytes()
    cases = {"empty": b"", "garbage": os.urandom(2000), "text": b"hello world\n"}
    for frac in (0.1, 0.5, 0.9, 0.999):
        cases[f"trunc{frac}"] = data[:int(len(data) * frac)]
    flipped = bytearray(data)
    flipped[len(data) // 3: len(data) // 3 + 64] = os.urandom(64)
    cases["flipped"] = bytes(flipped)
    for name, blob in cases.items():
        p = tmp_path / f"{name}.hsproj"
        p.write_bytes(blob)
        with pytest.raises(HandStudioError) as ei:
            load_project(p)
        assert str(p) in str(ei.value), name


@pytest.mark.parametrize("edit, msg", [
    (lambda d: {**d, "schema_version": 99}, "newer"),
    (lambda d: {**d, "kind": "something-else"}, "not a HandStudio project"),
    (lambda d: {k: v for k, v in d.items() if k != "schema_version"}, "schema_version"),
    (lambda d: {**d, "subjects": "nope"}, "subjects must be a list"),
    (lambda d: {**d, "subjects": [{**d["subjects"][0], "beta": "subjects/0/thetas.npy"}] + d["subjects"][1:]},
     "beta has shape"),
    (lambda d: {**d, "subjects": [{**d["subjects"][0], "thetas": "missing.npy"}]}, "missing"),
    (lambda d: {**d, "model": {"embedded": {**d["model"]["embedded"], "bone_names": ["a"]}}},
     "bone_names"),
    (lambda d: {**d, "subjects": [{**d["subjects"][0], "name": 5}]}, "subject name"),
    (lambda d: {**d, "subjects": [d["subjects"][0], {**d["subjects"][1], "frames": [
        {**d["subjects"][1]["frames"][0],
         "camera": {**d["subjects"][1]["frames"][0]["camera"], "lens": 1}}]}]},
     r"camera has unknown fields \['lens'\]"),
    (lambda d: {**d, "subjects": [d["subjects"][0], {**d["subjects"][1], "frames": [
        {**d["subjects"][1]["frames"][0],
         "camera": {**d["subjects"][1]["frames"][0]["camera"], "distortion_model": "fisheye9"}}]}]},
     "distortion_model must be one of"),
])
def test_bad_manifests_are_refused(tmp_path, saved, edit, msg):
    bad = tmp_path / "bad.hsproj"
    _rewrite(saved, bad, edit)
    with pytest.raises(HandStudioError, match=msg) as ei:
        load_project(bad)
    assert str(bad) in str(ei.value)


def test_invalid_json_and_nan_arrays(tmp_path, saved):
    bad = tmp_path / "bad.hsproj"
    with zipfile.ZipFile(saved) as zi, zipfile.ZipFile(bad, "w") as zo:
        for info in zi.infolist():
            data = zi.read(info)
            if info.filename == "project.json":
                data = data[:-20]
            zo.writestr(info.filename, data)
    with pytest.raises(HandStudioError, match="not valid JSON"):
        load_project(bad)
    buf = io.BytesIO()
    np.save(buf, np.array([np.nan]))
    nan = tmp_path / "nan.hsproj"
    with zipfile.ZipFile(saved) as zi, zipfile.ZipFile(nan, "w") as zo:
        for info in zi.infolist():
            data = buf.getvalue() if info.filename == "subjects/0/beta.npy" else zi.read(info)
            zo.writestr(info.filename, data)
    with pytest.raises(HandStudioError, match="NaN"):
        load_project(nan)


def test_pickled_member_is_refused(tmp_path, saved):
    buf = io.BytesIO()
    np.save(buf, np.array([{"evil": 1}], dtype=object), allow_pickle=True)
    bad = tmp_path / "pickle.hsproj"
    with zipfile.ZipFile(saved) as zi, zipfile.ZipFile(bad, "w") as zo:
        for info in zi.infolist():
            data = buf.getvalue() if info.filename == "subjects/0/beta.npy" else zi.read(info)
            zo.writestr(info.filename, data)
    with pytest.raises(HandStudioError, match="not a numeric .npy"):
        load_project(bad)


@pytest.mark.parametrize("name", ["../evil", "../../evil.txt", "/tmp/evil_abs", "a/../../evil",
                                  "C:/evil", "a\\..\\evil", "./x"])
def test_path_traversal_member_is_refused_and_nothing_written(tmp_path, saved, name):
    bad = tmp_path / "inner" / "evil.hsproj"
    bad.parent.mkdir()
    _rewrite(saved, bad, extra=[(name, b"owned")])
    before = _listing(tmp_path)
    with pytest.raises(HandStudioError, match="unsafe member name"):
        load_project(bad)
    assert _listing(tmp_path) == before
    assert not (tmp_path / "evil").exists() and not Path("/tmp/evil_abs").exists()


def test_size_limits_against_zip_bombs(tmp_path, saved, monkeypatch):
    # a highly compressible member beyond the per-member limit
    bomb = tmp_path / "bomb.hsproj"
    _rewrite(saved, bomb, extra=[("junk.bin", b"\0" * (4 << 20))])
    monkeypatch.setattr(pj, "MAX_MEMBER_BYTES", 1 << 20)
    load_project(saved)                        # real members are small: still fine
    with pytest.raises(HandStudioError, match="limit"):
        load_project(bomb)                     # checked from the entry, before reading
    monkeypatch.setattr(pj, "MAX_TOTAL_BYTES", 1 << 20)
    with pytest.raises(HandStudioError, match="unpack"):
        load_project(bomb)
    monkeypatch.setattr(pj, "MAX_TOTAL_BYTES", 8 << 30)
    # only stored / deflated members (deflate inflates at most ~1032 times)
    lz = tmp_path / "lzma.hsproj"
    with zipfile.ZipFile(saved) as zi, zipfile.ZipFile(lz, "w", zipfile.ZIP_LZMA) as zo:
        for info in zi.infolist():
            zo.writestr(info.filename, zi.read(info))
    with pytest.raises(HandStudioError, match="compression method"):
        load_project(lz)
    monkeypatch.setattr(pj, "MAX_MEMBERS", 5)
    with pytest.raises(HandStudioError, match="members"):
        load_project(saved)


def test_duplicate_members_are_refused(tmp_path, saved):
    bad = tmp_path / "dup.hsproj"
    import warnings
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")            # zipfile warns about the duplicate name
        _rewrite(saved, bad, extra=[("project.json", b"{}")])
    with pytest.raises(HandStudioError, match="duplicate"):
        load_project(bad)


def test_file_kind(tmp_path, saved, model, results):
    from handstudio.engine.fit.result import save_result
    save_model(model, tmp_path / "m.npz")
    save_result(results[0], tmp_path / "r.npz")
    (tmp_path / "junk.bin").write_bytes(b"junk")
    np.savez(tmp_path / "other.npz", a=np.zeros(3))
    assert pj.file_kind(saved) == "project"
    assert pj.file_kind(tmp_path / "m.npz") == "model"
    assert pj.file_kind(tmp_path / "r.npz") == "result"
    for name in ("junk.bin", "other.npz", "missing.npz", "data"):
        assert pj.file_kind(tmp_path / name) is None


def test_not_a_project(tmp_path, model):
    save_model(model, tmp_path / "m.npz")        # a zip, but no manifest
    with pytest.raises(HandStudioError, match="no project.json"):
        load_project(tmp_path / "m.npz")
    with pytest.raises(HandStudioError, match="no such project"):
        load_project(tmp_path / "missing.hsproj")
    with pytest.raises(HandStudioError, match="folder"):
        load_project(tmp_path)


# ---- atomic save -------------------------------------------------------------------------
def test_crash_mid_save_keeps_the_last_good_file(tmp_path, proj, monkeypatch):
    p = tmp_path / "work.hsproj"
    save_project(p, proj)
    good = p.read_bytes()
    real_put = pj._put
    calls = []

    def failing_put(zf, name, data):
        calls.append(name)
        if len(calls) == 12:
            raise OSError(28, "No space left on device")
        real_put(zf, name, data)

    monkeypatch.setattr(pj, "_put", failing_put)
    changed = Project(model=proj.model, subjects=proj.subjects[:1], meta={"title": "changed"})
    with pytest.raises(HandStudioError, match="cannot write"):
        save_project(p, changed)
    assert len(calls) == 12
    assert p.read_bytes() == good
    same_project(proj, load_project(p))
    assert sorted(x.name for x in tmp_path.iterdir()) == ["data", "work.hsproj"]   # no temp left

    class Crash(BaseException):
        pass

    def crash_put(zf, name, data):
        raise Crash()
    monkeypatch.setattr(pj, "_put", crash_put)
    with pytest.raises(Crash):
        save_project(p, changed)
    assert p.read_bytes() == good
    assert sorted(x.name for x in tmp_path.iterdir()) == ["data", "work.hsproj"]


# ---- autosave ----------------------------------------------------------------------------
def test_autosave_and_recovery(tmp_path, proj):
    p = tmp_path / "work.hsproj"
    save_project(p, proj)
    assert autosave_path(p) == tmp_path / ".work.hsproj.autosave"
    assert find_autosave(p) is None and recover_project(p) is None
    edited = Project(model=proj.model, datasets=proj.datasets, subjects=proj.subjects[:2],
                     settings=proj.settings, meta={"title": "edited"})
    a = save_autosave(edited, p)
    st = p.stat()
    os.utime(p, ns=(st.st_atime_ns, st.st_mtime_ns - 10_000_000_000))    # project older
    assert find_autosave(p) == a
    rec = recover_project(p)
    same_project(edited, rec)
    # the user saves: the project is newer again, nothing to recover
    save_project(p, rec)
    os.utime(a, ns=(st.st_atime_ns, p.stat().st_mtime_ns - 10_000_000_000))
    assert find_autosave(p) is None
    discard_autosave(p)
    assert not a.exists()
    discard_autosave(p)                          # no autosave: no error
    # an autosave of a project that was never saved (or is gone) is offered
    q = tmp_path / "never.hsproj"
    save_autosave(edited, q)
    assert find_autosave(q) == autosave_path(q)
    # a damaged autosave raises an error naming it
    autosave_path(q).write_bytes(b"junk")
    with pytest.raises(HandStudioError, match=r"\.never\.hsproj\.autosave"):
        recover_project(q)


# ---- fuzzing -----------------------------------------------------------------------------
def test_fuzz_mutated_projects_load_or_raise_handstudio_error(tmp_path_factory):
    """Random byte edits and truncations of a small project: load_project either returns a
    Project or raises HandStudioError, never another exception."""
    from hypothesis import HealthCheck, given, settings
    from hypothesis import strategies as st

    root = tmp_path_factory.mktemp("fuzz")
    small = Project(subjects=(SubjectEntry(
        name="s", frames=(FrameEntry(frame=Frame(points=np.arange(15.0).reshape(5, 3))),),
        beta=np.array([1.0]), init_thetas=np.zeros((1, 29))),), settings={"a": 1})
    save_project(root / "ok.hsproj", small)
    good = (root / "ok.hsproj").read_bytes()
    target = root / "m.hsproj"

    @settings(max_examples=150, suppress_health_check=list(HealthCheck))
    @given(st.lists(st.tuples(st.integers(0, len(good) - 1), st.integers(0, 255)), max_size=8),
           st.integers(1, len(good)))
    def check(edits, cut):
        data = bytearray(good[:cut])
        for pos, val in edits:
            if pos < len(data):
                data[pos] = val
        target.write_bytes(bytes(data))
        try:
            p = load_project(target)
        except HandStudioError as exc:
            assert str(target) in str(exc)
        else:
            assert isinstance(p, Project)

    check()


def test_fuzz_manifest_values(tmp_path_factory, model):
    """Any JSON value put anywhere in a valid manifest (CRCs intact): a Project or a
    HandStudioError, never another exception."""
    from hypothesis import HealthCheck, given, settings
    from hypothesis import strategies as st

    root = tmp_path_factory.mktemp("fuzzjson")
    res = make_result(model, n_frames=1, n_points=10, seed=3)
    p0 = project_from_result(res, "s")
    p0 = Project(model=p0.model, datasets=(str(root),), subjects=p0.subjects,
                 settings={"k": [1, 2]})
    save_project(root / "ok.hsproj", p0)
    with zipfile.ZipFile(root / "ok.hsproj") as zf:
        members = {i.filename: zf.read(i) for i in zf.infolist()}
    doc0 = json.loads(members["project.json"])

    def paths(x, pre=()):
        yield pre
        if isinstance(x, dict):
            for k, v in x.items():
                yield from paths(v, pre + (k,))
        elif isinstance(x, list):
            for i, v in enumerate(x):
                yield from paths(v, pre + (i,))
    all_paths = [p for p in paths(doc0) if p]
    names = sorted(members)
    json_values = st.recursive(
        st.none() | st.booleans() | st.integers(-3, 10**6) | st.floats(allow_nan=True)
        | st.text(max_size=12) | st.sampled_from(names),
        lambda c: st.lists(c, max_size=3) | st.dictionaries(st.text(max_size=8), c, max_size=3),
        max_leaves=6)
    target = root / "m.hsproj"

    @settings(max_examples=200, suppress_health_check=list(HealthCheck))
    @given(st.lists(st.tuples(st.sampled_from(all_paths), json_values), min_size=1, max_size=3))
    def check(edits):
        doc = json.loads(members["project.json"])
        for path, value in edits:
            node = doc
            try:
                for k in path[:-1]:
                    node = node[k]
                node[path[-1]] = value
            except (KeyError, IndexError, TypeError):
                pass
        with zipfile.ZipFile(target, "w") as zo:
            for n, data in members.items():
                zo.writestr(n, json.dumps(doc) if n == "project.json" else data)
        try:
            p = load_project(target)
        except HandStudioError as exc:
            assert str(target) in str(exc)
        else:
            assert isinstance(p, Project)

    check()
