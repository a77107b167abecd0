"""The first window: the template's limit surface on screen, sliders re-pose it."""
from __future__ import annotations

import math

import numpy as np
import pytest

from handstudio.engine.model.kinematics import pose_vertices, posed_joints


def _first_joint_row(window):
    """A joint-DOF slider with a real range (flexion of some finger joint)."""
    rows = window.panel.theta_rows[6:]
    rows = [r for r in rows if r.hi - r.lo > math.radians(30)]
    assert rows, "the template has no joint DOF with a 30 degree range"
    names = [r.name for r in rows]
    pref = [r for r in rows if r.name == "index-mcp-flex"] or rows
    return pref[0], names


def test_window_shows_template_limit_surface(window):
    model = window.model
    assert "hand" in window.view.layers()
    pts = window.view.layer_points("hand")
    N = window.scene.surface_operator.shape[0]
    assert pts.shape == (N, 3) and N > 4 * model.n_vertices   # a subdivided mesh
    assert np.all(np.isfinite(pts))
    # The shown surface is the limit mesh of the rest pose: operator @ V_1.
    assert np.allclose(pts, window.scene.surface_operator @ model.V[0], atol=1e-9)
    extent = pts.max(0) - pts.min(0)
    assert 0.05 < extent.max() < 0.4          # a hand-sized object, in metres
    # One slider per DOF, limited to the DOF table; K beta sliders.
    assert len(window.panel.theta_rows) == model.n_dofs
    assert len(window.panel.beta_rows) == model.K
    for i, r in enumerate(window.panel.theta_rows[6:], start=6):
        assert r.lo == pytest.approx(model.theta_min[i]) and r.hi == pytest.approx(model.theta_max[i])
        assert r.name == model.dof_names[i]


def test_joint_slider_changes_surface(window, qtbot):
    before = window.view.layer_points("hand")
    row, _ = _first_joint_row(window)
    target = row.lo + 0.8 * (row.hi - row.lo)
    if abs(target) < math.radians(10):
        target = row.hi
    row.slider.setValue(row._to_int(target))          # as a user dragging it
    qtbot.waitUntil(lambda: not np.allclose(window.view.layer_points("hand"), before),
                    timeout=3000)
    after = window.view.layer_points("hand")
    moved = np.linalg.norm(after - before, axis=1)
    assert moved.max() > 0.005                          # a finger moved by millimetres
    assert np.median(moved) < moved.max()               # ... not the whole hand rigidly
    theta = window.panel.theta()
    assert theta[window.panel.theta_rows.index(row)] == pytest.approx(row.value())
    expect = window.scene.surface_operator @ pose_vertices(window.model, theta, window.panel.beta())
    assert np.allclose(after, expect, atol=1e-9)
    # the slider cannot leave the joint's anatomical range
    row.slider.setValue(row.slider.maximum() + 1000)
    assert row.value() <= row.hi + 1e-12


def test_beta_slider_scales_surface(window, qtbot):
    before = window.view.layer_points("hand")
    row = window.panel.beta_rows[0]
    row.slider.setValue(row._to_int(1.2))
    qtbot.waitUntil(lambda: not np.allclose(window.view.layer_points("hand"), before),
                    timeout=3000)
    after = window.view.layer_points("hand")
    # K = 1, zero pose: V(beta) = beta_1 V_1 and L = beta_1 L_1, so the hand scales by 1.2.
    assert window.panel.beta()[0] == pytest.approx(1.2, abs=1e-3)
    assert np.allclose(after, window.panel.beta()[0] * before, atol=1e-7)


def test_global_translation_slider_moves_hand(window, qtbot):
    before = window.view.layer_points("hand")
    row = window.panel.theta_rows[3]                    # translation x
    row.slider.setValue(row._to_int(0.05))
    qtbot.waitUntil(lambda: not np.allclose(window.view.layer_points("hand"), before),
                    timeout=3000)
    d = window.view.layer_points("hand") - before
    # the model's skin weights sum to 1 in every row, so a global translation moves every
    # vertex, and every limit-surface point, by the same vector
    assert np.allclose(np.asarray(window.model.weights).sum(1), 1.0)
    assert np.allclose(d, [0.05, 0.0, 0.0], atol=1e-6)


def test_toggle_control_mesh_and_skeleton(window, qtbot):
    view = window.view
    assert "control_mesh" not in view.layers() and "skeleton_bones" not in view.layers()
    n_actors = len(view.plotter.actors)
    window.panel.control_mesh_check.setChecked(True)    # the dock's check box
    assert window.act_control_mesh.isChecked()
    assert "control_mesh" in view.plotter.actors
    assert np.allclose(view.layer_points("control_mesh"), window.scene.posed_vertices)
    window.act_skeleton.setChecked(True)                # the View menu action
    assert window.panel.skeleton_check.isChecked()
    assert {"skeleton_bones", "skeleton_joints"} <= set(view.plotter.actors)
    assert len(view.plotter.actors) == n_actors + 3
    joints = posed_joints(window.model, window.panel.theta(), window.panel.beta())
    assert np.allclose(view.layer_points("skeleton_joints"), joints)
    # re-posing with both shown updates them in place
    row, _ = _first_joint_row(window)
    row.slider.setValue(row.slider.maximum())
    window.scene.update_now()
    assert np.allclose(view.layer_points("control_mesh"), window.scene.posed_vertices)
    assert len(view.plotter.actors) == n_actors + 3
    window.act_control_mesh.setChecked(False)
    window.panel.skeleton_check.setChecked(False)
    assert "control_mesh" not in view.plotter.actors
    assert "skeleton_bones" not in view.plotter.actors
    assert len(view.plotter.actors) == n_actors


def _skin_fraction(img: np.ndarray) -> float:
    r, g, b = (img[..., i].astype(int) for i in range(3))
    skin = (r > 120) & (r > g + 15) & (g > b + 5)
    return float(skin.mean())


def test_screenshot_is_not_blank(window, qtbot, tmp_path):
    from PIL import Image

    img = window.view.screenshot()
    assert img.ndim == 3 and img.shape[2] == 3 and img.shape[0] > 100
    Image.fromarray(img).save(tmp_path / "window.png")
    # background: the corner pixel colour (gradient): count pixels far from the
    # per-row background colour at the left edge
    bg = img[:, :3].astype(int).mean(1, keepdims=True)
    differs = np.abs(img.astype(int) - bg).sum(-1) > 40
    assert differs.mean() > 0.03, f"only {differs.mean():.1%} of pixels differ from background"
    assert _skin_fraction(img) > 0.02, "no skin-coloured hand in the render"
    # the whole window grab (Qt side) works too
    grab = window.grab()
    assert grab.width() > 0 and grab.height() > 0


def test_open_model_file_and_bad_file(window, qtbot, tmp_path, monkeypatch):
    from PySide6 import QtWidgets

    from handstudio.engine.model.hand_model import save_model

    shown = []
    monkeypatch.setattr(QtWidgets.QMessageBox, "warning",
                        lambda *a, **k: shown.append(a[2]) or QtWidgets.QMessageBox.Ok)
    old = window.model
    bad = tmp_path / "broken.npz"
    bad.write_bytes(b"not a zip file")
    assert window.files.open_path(bad) is False
    assert shown and "broken.npz" in shown[-1]
    assert window.model is old                          # unchanged
    assert window.files.open_path(tmp_path / "scan.abc") is False
    assert "scan.abc" in shown[-1]
    # a real model file: the template scaled by 1.1
    path = tmp_path / "bigger.npz"
    save_model(old.with_basis(old.V * 1.1, old.L * 1.1), path)
    assert window.files.open_path(path) is True
    assert window.model is not old
    pts = window.view.layer_points("hand")
    assert np.allclose(pts, window.scene.surface_operator @ (old.V[0] * 1.1), atol=1e-9)
    assert "bigger.npz" in window.source


def test_settings_keep_window_geometry(qtbot, tmp_path, monkeypatch):
    from handstudio.app.main_window import MainWindow

    monkeypatch.setenv("HANDSTUDIO_SETTINGS", str(tmp_path / "s.ini"))
    w = MainWindow()
    qtbot.addWidget(w)
    w.show()
    w.resize(1010, 707)
    qtbot.waitExposed(w)
    w.close()
    w2 = MainWindow()
    qtbot.addWidget(w2)
    assert (w2.width(), w2.height()) == (1010, 707)
    w2.close()


def test_open_point_cloud(window, tmp_path, monkeypatch):
    from PySide6 import QtWidgets

    from handstudio.engine.formats.clouds import save_points

    monkeypatch.setattr(QtWidgets.QMessageBox, "warning", lambda *a, **k: QtWidgets.QMessageBox.Ok)
    rng = np.random.default_rng(0)
    pts = rng.normal([0.0, 0.0, 0.5], 0.03, size=(500, 3))
    for name in ("cloud.ply", "cloud.npy", "cloud.xyz"):
        save_points(tmp_path / name, pts)
        assert window.files.open_path(tmp_path / name) is True, name
        assert "cloud" in window.view.layers()
        assert np.allclose(window.view.layer_points("cloud"), pts, atol=1e-6)
    assert "hand" in window.view.layers()                # the hand stays
    (tmp_path / "bad.ply").write_bytes(b"ply\nformat nonsense\n")
    assert window.files.open_path(tmp_path / "bad.ply") is False
    assert np.allclose(window.view.layer_points("cloud"), pts, atol=1e-6)   # unchanged


def test_cli_without_arguments_opens_the_window(qtbot, tmp_path, monkeypatch):
    from PySide6 import QtWidgets

    from handstudio.app import cli
    from handstudio.app.main_window import MainWindow
    from handstudio.engine.formats.clouds import save_points

    seen = []

    def fake_exec(*_a):
        wins = [w for w in QtWidgets.QApplication.topLevelWidgets()
                if isinstance(w, MainWindow) and w.isVisible()]
        seen.append([(sorted(w.view.layers()), w.windowTitle().replace("[*]", ""))
                     for w in wins])
        for w in wins:
            w.close()
        return 0

    monkeypatch.setattr(QtWidgets.QApplication, "exec", fake_exec)
    assert cli.main([]) == 0
    assert seen[-1] == [(["hand"], "HandStudio")]
    cloud = tmp_path / "c.ply"
    save_points(cloud, np.random.default_rng(1).normal(0, 0.05, (100, 3)))
    assert cli.main([str(cloud)]) == 0                   # `handstudio FILE`
    assert seen[-1] == [(["cloud", "hand"], "Untitled - HandStudio")]   # not saved yet


def test_slider_edits_are_undoable_and_a_drag_is_one_step(window, qtbot):
    view, stack = window.view, window.undo_stack
    assert stack.count() == 0
    rest = view.layer_points("hand")
    row, _ = _first_joint_row(window)
    # one drag: press, several moves, release -> one undo step
    row.slider.setSliderDown(True)
    for frac in (0.2, 0.4, 0.6, 0.8):
        row.slider.setValue(row._to_int(row.lo + frac * (row.hi - row.lo)))
    row.slider.setSliderDown(False)
    window.scene.update_now()
    dragged = view.layer_points("hand")
    assert not np.allclose(dragged, rest)
    assert stack.count() == 1
    # a different slider is a second step
    beta = window.panel.beta_rows[0]
    beta.slider.setValue(beta._to_int(1.1))
    window.scene.update_now()
    assert stack.count() == 2
    window.act_undo.trigger()
    window.scene.update_now()
    assert np.allclose(view.layer_points("hand"), dragged)
    window.act_undo.trigger()
    window.scene.update_now()
    assert np.allclose(view.layer_points("hand"), rest)
    start = min(max(0.0, row.lo), row.hi)                # the slider's rest value
    assert window.panel.theta()[window.panel.theta_rows.index(row)] == pytest.approx(start)
    window.act_redo.trigger()
    window.scene.update_now()
    assert np.allclose(view.layer_points("hand"), dragged)
    assert stack.count() == 2 and stack.index() == 1   # undo/redo recorded nothing new
    # reset is undoable too
    window.panel.reset_button.click()
    window.scene.update_now()
    assert np.allclose(view.layer_points("hand"), rest)
    window.act_undo.trigger()
    window.scene.update_now()
    assert np.allclose(view.layer_points("hand"), dragged)


def test_recent_files(window, tmp_path, monkeypatch):
    from handstudio.engine.formats.clouds import save_points

    monkeypatch.setenv("HANDSTUDIO_SETTINGS", str(tmp_path / "recent.ini"))
    window.files.clear_recent()
    a, b = tmp_path / "a.ply", tmp_path / "b.xyz"
    save_points(a, np.zeros((10, 3)) + [0, 0, 0.5])
    save_points(b, np.ones((20, 3)) * 0.1)
    assert window.files.open_path(a) and window.files.open_path(b)
    assert window.files.recent_files() == [str(b.resolve()), str(a.resolve())]
    window.files.fill_recent_menu()
    entries = [act for act in window.files.recent_menu.actions() if act.data()]
    assert [act.data() for act in entries] == window.files.recent_files()
    entries[1].trigger()                                  # reopen a.ply from the menu
    assert len(window.view.layer_points("cloud")) == 10
    assert window.files.recent_files()[0] == str(a.resolve())
    window.files.clear_recent()
    assert window.files.recent_files() == []
