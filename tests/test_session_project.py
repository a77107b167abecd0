"""The window's session <-> project conversion and file reading (app.session), without a
display: this module imports no Qt and sits outside tests/app (whose conftest gives every
test a QApplication), so it runs, and is not skipped, where there is no display."""
from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from handstudio.app import session as sess
from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.data.frame import Frame
from handstudio.engine.files.project import load_project, save_project
from handstudio.engine.fit.result import save_result
from handstudio.engine.model.hand_model import save_model
from handstudio.engine.model.template import load_template
from tests.engine.test_export import make_result


@pytest.fixture(scope="module")
def model():
    return load_template()


def _session(tmp_path, model):
    """Three subjects: frames from files (one fitted), embedded live frames with a beta, and
    one without frames."""
    rng = np.random.default_rng(0)
    files = []
    for i in range(2):
        p = tmp_path / f"{i:06d}.npy"
        np.save(p, rng.normal(size=(30, 3)) * 0.05 + [0, 0, 0.5])
        files.append(p)
    a = sess.SubjectEntry("subject-a", [sess.frame_ref_for_file(p) for p in files], "man",
                          result=make_result(model, n_frames=2, n_points=60, seed=1))
    live = Frame(points=rng.normal(size=(40, 3)), normals=rng.normal(size=(40, 3)),
                 source="live #3")
    b = sess.SubjectEntry(sess.LIVE_SUBJECT, [sess.FrameRef("capture 1", frame=live)],
                          beta=np.array([1.05]))
    return sess.Session([a, b, sess.SubjectEntry("empty", [])]), files


def test_session_project_round_trip(tmp_path, model):
    session, files = _session(tmp_path, model)
    theta = np.linspace(-0.2, 0.2, model.n_dofs)
    choices = sess.FitChoices("quick", start_from_pose=True, search_fingers=False,
                              pose_every_frame=True)
    project = sess.session_to_project(session, model, theta, np.array([1.1]), choices)
    assert project.settings == {"pose": theta.tolist(), "beta": [1.1], "schedule": "quick",
                                "start_from_pose": True, "search_fingers": False,
                                "pose_every_frame": True}
    path = tmp_path / "p.hsproj"
    save_project(path, project)
    state = sess.session_from_project(load_project(path), None)

    assert [s.name for s in state.subjects] == ["subject-a", sess.LIVE_SUBJECT, "empty"]
    assert [s.group for s in state.subjects] == ["man", None, None]
    a, b, c = state.subjects
    # file frames stay references (loaded on first use), embedded frames come back whole
    assert [r.path for r in a.frames] == [str(p.resolve()) for p in files]
    assert not any(r.loaded for r in a.frames)
    assert np.allclose(a.frames[1].load().points, np.load(files[1]))
    assert b.frames[0].loaded and b.frames[0].label == "live #3"
    assert np.allclose(b.frames[0].load().points, session.subjects[1].frames[0].load().points)
    assert c.frames == [] and c.result is None and c.fitted_beta is None
    # the fit result and the betas
    res = session.subjects[0].result
    assert np.allclose(a.result.thetas, res.thetas) and np.allclose(a.result.beta, res.beta)
    assert np.allclose(a.fitted_beta, res.beta) and np.allclose(b.fitted_beta, [1.05])
    # the model, the pose shown and the choices the window restores (not the schedule)
    assert state.model.n_dofs == model.n_dofs and np.array_equal(state.model.faces, model.faces)
    assert np.allclose(state.theta, theta) and np.allclose(state.beta, [1.1])
    assert state.choices == {"start_from_pose": True, "search_fingers": False,
                             "pose_every_frame": True}


def test_project_pose_of_another_model_and_missing_settings(model):
    other = sess.session_to_project(sess.Session(), model, np.zeros(model.n_dofs - 1),
                                    np.array([1.0]), sess.FitChoices())
    state = sess.session_from_project(other, model)
    assert state.theta is None and state.beta is None      # not this model's DOFs: dropped
    bare = sess.session_from_project(type(other)(model=None, settings={}), model)
    assert bare.model is model                            # no model in the file: the window's
    assert bare.subjects == [] and bare.choices == {} and bare.theta is None


def test_read_file_by_suffix_and_kind(tmp_path, model):
    save_model(model, tmp_path / "m.npz")
    kind, what = sess.read_file(tmp_path / "m.npz")
    assert kind == "model" and what.n_vertices == model.n_vertices
    res = make_result(model, n_frames=2, n_points=40, seed=3)
    save_result(res, tmp_path / "fit.npz")
    kind, entry = sess.read_file(tmp_path / "fit.npz")
    assert kind == "result" and entry.name == "fit" and len(entry.frames) == 2
    assert np.allclose(entry.frames[1].load().points, res.points[1])
    pts = np.random.default_rng(2).normal(size=(25, 3))
    np.savez(tmp_path / "cloud.npz", points=pts)            # no kind tag: a point cloud
    np.save(tmp_path / "cloud.npy", pts)
    for name in ("cloud.npz", "cloud.npy"):
        kind, ref = sess.read_file(tmp_path / name)
        assert kind == "frame" and ref.label == name and np.allclose(ref.load().points, pts)
    save_project(tmp_path / "p.hsproj", sess.session_to_project(
        sess.Session(), model, np.zeros(model.n_dofs), np.ones(1), sess.FitChoices()))
    assert sess.read_file(tmp_path / "p.hsproj")[0] == "project"


@pytest.mark.parametrize("name, content, says", [
    ("scan.abc", b"x", "cannot open '.abc' files"),
    ("missing.ply", None, "no such file"),
    ("broken.npz", b"not a zip file", "not a readable .npz file"),
    ("bad.ply", b"ply\nformat nonsense\n", "bad.ply"),
])
def test_read_file_errors_name_the_file(tmp_path, name, content, says):
    path = tmp_path / name
    if content is not None:
        path.write_bytes(content)
    with pytest.raises(HandStudioError) as err:
        sess.read_file(path)
    assert name in str(err.value) and says in str(err.value)


def test_the_session_module_imports_no_qt():
    code = ("import sys; import handstudio.app.session; "
            "print(sorted(m for m in sys.modules if m.split('.')[0] in "
            "('PySide6', 'shiboken6', 'vtk', 'vtkmodules', 'pyvista', 'pyvistaqt')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120, check=True).stdout.strip()
    assert out == "[]"
