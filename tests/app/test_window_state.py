"""The window's state (issue 23): linked selection from every place that lists subjects,
starting over (New, Close subject, add or replace), Discard without an autosave left, the
title, per-subject choices, the shape-space axes and selection in a project, the basis
explorer, Help and Open Recent. Fit results come from real short fits made once per
module (engine.fit.subject.fit_subject); nothing here depends on how fast anything runs."""
from __future__ import annotations

import numpy as np
import pytest
from PySide6 import QtCore, QtWidgets

from handstudio.engine.fit.schedules import Stage

N_POINTS = 300


@pytest.fixture(scope="module")
def grouped(tmp_path_factory):
    """3 synthetic subjects (two groups) x 2 frames, in the dataset layout."""
    from handstudio.app.demo import demo_dataset

    folder = tmp_path_factory.mktemp("state") / "dataset"
    demo_dataset(folder, n_subjects=3, n_frames=2, n_points=N_POINTS, seed=4)
    return folder


@pytest.fixture(scope="module")
def results(grouped):
    """A short real fit of each subject of `grouped` (name -> FitResult)."""
    from handstudio.app import session as sess
    from handstudio.engine.fit.subject import default_options, fit_subject
    from handstudio.engine.model.store import default_model

    model = default_model()
    opts = default_options(model, schedule=(Stage(repeats=1, iterations=3),))
    out = {}
    for e in sess.entries_for_folder(grouped):
        out[e.name] = fit_subject(model, [r.load() for r in e.frames], init="auto",
                                  options=opts, score_truth=False)
    return out


def open_fitted(window, folder, results):
    """Open `folder` and attach each subject's result (as a fit does: state.set_result)."""
    assert window.files.open_folder(folder)
    for i, s in enumerate(window.session.subjects):
        window.state.set_result(i, results[s.name])
    return window.session.subjects


def assert_shows(window, si, fi):
    """Every place shows subject si's frame fi, and the 3D view its points, its fitted
    hand and its residual colours."""
    st, res = window.state, window.session.subjects[si].result
    assert st.selection == (si, fi)
    assert window.dataset_panel.current() == (si, fi)
    assert window.scatter_panel.selected == si
    sel = window.inspect_panel.table.selectedItems()
    assert sel and int(sel[0].data(QtCore.Qt.UserRole)) == si
    frame = window.session.subjects[si].frames[fi].load()
    assert np.allclose(window.view.layer_points("cloud"), frame.points)
    expect = window.scene.surface_operator @ __import__(
        "handstudio.engine.model.kinematics", fromlist=["pose_vertices"]).pose_vertices(
        window.model, res.thetas[fi], res.beta)
    assert np.allclose(window.view.layer_points("hand"), expect, atol=1e-9)
    assert np.allclose(window.view.layer_scalars("cloud"), 1000.0 * res.distances[fi])
    assert window.fit_panel.report_label.text().startswith(window.session.subjects[si].name)


# ---- linked selection ---------------------------------------------------------------------
def test_selecting_in_the_dataset_tree_shows_everywhere(window, grouped, results, warnings):
    open_fitted(window, grouped, results)
    tree = window.dataset_panel.tree
    tree.setCurrentItem(tree.topLevelItem(2).child(1))          # as a click there
    assert_shows(window, 2, 1)
    assert not warnings


def test_clicking_a_marker_in_the_shape_space_shows_everywhere(window, grouped, results):
    open_fitted(window, grouped, results)
    window.dataset_panel.select(0, 0)
    sp = window.scatter_panel
    target = 1
    item = next(it for it in sp.items if target in [int(p.data()) for p in it.points()])
    hit = item.pointsAt(QtCore.QPointF(*sp.coords[sp.subjects.index(target)]))
    assert int(hit[0].data()) == target                   # the marker under the cursor
    item.sigClicked.emit(item, hit, None)                 # pyqtgraph's click there
    assert_shows(window, 1, 0)


def test_clicking_a_row_of_the_fit_table_shows_everywhere(window, grouped, results):
    open_fitted(window, grouped, results)
    table = window.inspect_panel.table
    row = next(r for r in range(table.rowCount())
               if table.item(r, 0).text() == window.session.subjects[2].name
               and table.item(r, 1).text() == "2")
    table.selectRow(row)
    assert_shows(window, 2, 1)


def test_clicking_a_hand_in_the_3d_view_shows_everywhere(window, qtbot, grouped, results):
    open_fitted(window, grouped, results)
    window.dataset_panel.select(0, 0)
    window.act_gallery.setChecked(True)                   # View > All subjects' hands
    assert window.scene.gallery_subjects == [0, 1, 2]
    assert "hand" not in window.view.layers()
    x, y = window.scene.gallery_position(2)
    iren = window.view.plotter.iren.interactor
    iren.SetEventInformation(int(x), int(y), 0, 0, "\0", 0, None)
    iren.LeftButtonPressEvent()                           # a click (no drag) on its hand
    iren.LeftButtonReleaseEvent()
    assert not window.act_gallery.isChecked()             # back to the subject's fit
    assert_shows(window, 2, 0)


def test_the_fit_table_sorts_by_error_and_finds_the_worst_frame(window, grouped, results):
    subjects = open_fitted(window, grouped, results)
    window.inspect_dock.raise_()                           # (its histogram: drawn when seen)
    table = window.inspect_panel.table
    assert table.rowCount() == sum(len(s.frames) for s in subjects)
    table.sortItems(2, QtCore.Qt.DescendingOrder)          # RMSE, worst first
    rmse = [float(table.item(r, 2).text()) for r in range(table.rowCount())]
    assert rmse == sorted(rmse, reverse=True)
    window.inspect_panel.worst_button.click()
    si, fi = window.state.selection
    from handstudio.engine.fit.result import error_stats

    worst = max(error_stats([subjects[s].result.distances[f]])["rmse_mm"]
                for s in range(len(subjects)) for f in range(len(subjects[s].frames)))
    got = error_stats([subjects[si].result.distances[fi]])["rmse_mm"]
    assert got == pytest.approx(worst)
    assert abs(float(table.item(0, 2).text()) - worst) < 0.006
    # the histogram counts every point of the frame
    bars = [it for it in window.inspect_panel.histogram.getPlotItem().items
            if hasattr(it, "opts") and "height" in it.opts]
    assert int(np.sum(bars[0].opts["height"])) == len(subjects[si].result.distances[fi])


# ---- starting over ------------------------------------------------------------------------
def test_new_empties_the_session_and_the_views(window, grouped, results):
    open_fitted(window, grouped, results)
    window.dataset_panel.select(1, 0)
    window.fit_panel.use_pose_check.setChecked(True)
    assert window.files.new()                          # unsaved: the default answer Discard
    st = window.state
    assert st.subjects == [] and st.selection is None and st.frame is None
    assert st.project_path is None and not window.files.is_modified()
    assert "cloud" not in window.view.layers()
    assert window.dataset_panel.tree.topLevelItemCount() == 0
    assert window.scatter_panel.subjects == [] and window.inspect_panel.table.rowCount() == 0
    assert not window.fit_panel.use_pose_check.isChecked()
    assert window.windowTitle().replace("[*]", "") == "HandStudio"


def test_close_subject_removes_it_and_keeps_the_others(window, grouped, results):
    subjects = open_fitted(window, grouped, results)
    names = [s.name for s in subjects]
    window.dataset_panel.select(2, 0)
    window.dataset.select_frame(1, 1)
    window.act_close_subject.trigger()                 # File > Close subject (the selected)
    assert [s.name for s in window.session.subjects] == [names[0], names[2]]
    assert window.state.selection is None and "cloud" not in window.view.layers()
    window.dataset.select_frame(1, 0)                  # the third, now second
    assert window.session.subjects[1].name == names[2]
    assert window.dataset_panel.current() == (1, 0)


@pytest.mark.parametrize("answer", ["Add", "Replace", None])
def test_opening_a_dataset_asks_to_add_or_replace(window, grouped, tmp_path, monkeypatch,
                                                  answer):
    from handstudio.app.demo import demo_dataset
    from handstudio.app.panels import job_dialogs

    other = tmp_path / "other"
    demo_dataset(other, n_subjects=2, n_frames=1, n_points=100, seed=9)
    asked = []
    monkeypatch.setattr(job_dialogs, "choose", lambda *a: asked.append(a) or answer)
    assert window.files.open_folder(grouped)
    assert not asked                                   # nothing open: nothing to ask
    before = [s.name for s in window.session.subjects]
    opened = window.files.open_folder(other)
    assert len(asked) == 1 and asked[0][3] == ["Add", "Replace"]
    names = [s.name for s in window.session.subjects]
    new = [e.name for e in __import__("handstudio.app.session", fromlist=["x"])
           .entries_for_folder(other)]
    if answer == "Add":
        assert opened and names == before + new
    elif answer == "Replace":
        assert opened and names == new and window.state.selection[0] == 0
    else:
        assert not opened and names == before


def test_discard_leaves_no_autosave(window, qtbot, grouped, tmp_path, answers):
    from PySide6 import QtWidgets

    from handstudio.app.main_window import MainWindow
    from handstudio.engine.files.project import autosave_path

    B = QtWidgets.QMessageBox
    assert window.files.open_folder(grouped)
    path = tmp_path / "d.hsproj"
    assert window.files.save_to(path)
    row = window.panel.beta_rows[0]
    row.slider.setValue(row._to_int(1.1))              # an unsaved edit
    assert window.files.autosave() and autosave_path(path).is_file()
    answers.append(B.Discard)
    window.close()
    assert not window.isVisible()
    assert not autosave_path(path).exists()            # the changes are not wanted
    w2 = MainWindow()
    qtbot.addWidget(w2)
    n = len(answers.asked)
    assert w2.files.open_path(path)
    assert not any("Recover" in t for t, _ in answers.asked[n:])
    w2.close()


def test_title_names_the_project_and_marks_unsaved_changes(window, grouped, tmp_path):
    assert window.files.open_folder(grouped)
    assert window.windowTitle() == "Untitled[*] - HandStudio" and window.isWindowModified()
    assert window.files.save_to(tmp_path / "t.hsproj")
    assert window.windowTitle() == "t.hsproj[*] - HandStudio"
    assert not window.isWindowModified()
    row = window.panel.beta_rows[0]
    row.slider.setValue(row._to_int(1.1))
    assert window.isWindowModified()


def test_the_start_pose_choice_resets_when_the_subject_changes(window, grouped):
    assert window.files.open_folder(grouped)
    window.dataset_panel.select(0, 0)
    window.fit_panel.use_pose_check.setChecked(True)
    window.dataset.select_frame(0, 1)                  # another frame of the same subject
    assert window.fit_panel.use_pose_check.isChecked()
    window.dataset.select_frame(1, 0)                  # another subject
    assert not window.fit_panel.use_pose_check.isChecked()


# ---- the shape space in a project -----------------------------------------------------------
def test_shape_space_axes_and_selection_round_trip_through_a_project(window, qtbot, grouped,
                                                                     results, tmp_path):
    from handstudio.app.main_window import MainWindow
    from handstudio.app.state import ScatterAxes

    open_fitted(window, grouped, results)
    sp = window.scatter_panel
    sp.mode_combo.setCurrentIndex(sp.mode_combo.findData("pair"))
    sp.x_spin.setValue(1)
    sp.y_spin.setValue(3)
    assert window.state.scatter == ScatterAxes("pair", 1, 3)
    window.dataset.select_frame(2, 1)
    path = tmp_path / "axes.hsproj"
    assert window.files.save_to(path)
    w2 = MainWindow()
    qtbot.addWidget(w2)
    assert w2.files.open_path(path)
    assert w2.state.scatter == ScatterAxes("pair", 1, 3)
    assert w2.scatter_panel.axes() == (1, 3)
    assert w2.state.selection == (2, 1) and w2.scatter_panel.selected == 2
    B = np.array([s.result.beta for s in w2.session.subjects])
    assert np.allclose(w2.scatter_panel.coords, B[:, [0, 2]])
    w2.scatter_panel.mode_combo.setCurrentIndex(w2.scatter_panel.mode_combo.findData("matrix"))
    assert w2.state.scatter.mode == "matrix"
    assert len(w2.scatter_panel.plots) == 3            # K = 3: beta_1-2, 1-3, 2-3
    w2.files.mark_saved()
    w2.close()


def test_a_project_without_view_settings_opens_with_the_default_axes(window, grouped, tmp_path):
    from handstudio.app import session as sess
    from handstudio.app.state import ScatterAxes
    from handstudio.engine.files.project import save_project

    window.state.set_scatter(ScatterAxes("pca"))
    entries = sess.entries_for_folder(grouped)
    s = sess.Session(entries)
    old = sess.session_to_project(s, window.model, window.panel.theta(), window.panel.beta(),
                                  window.fit_panel.choices())      # as before: no "view"
    assert "view" not in old.settings
    save_project(tmp_path / "old.hsproj", old)
    assert window.files.open_path(tmp_path / "old.hsproj")
    assert window.state.scatter == ScatterAxes()
    assert window.state.selection == (0, 0)


def test_the_shape_space_says_what_is_missing_instead_of_a_point_at_zero(window, grouped,
                                                                          results):
    sp = window.scatter_panel
    texts = lambda: [it.textItem.toPlainText() for p in sp.plots for it in p.items  # noqa: E731
                     if hasattr(it, "textItem")]
    assert any("No subject has a shape yet" in t for t in texts())
    assert window.files.open_folder(grouped)
    window.state.set_result(0, results[window.session.subjects[0].name])
    sp.mode_combo.setCurrentIndex(sp.mode_combo.findData("pca"))
    assert any("two or more subjects" in t for t in texts()) and not sp.items
    sp.mode_combo.setCurrentIndex(sp.mode_combo.findData("pair"))
    assert sp.items and sp.plot.getAxis("bottom").labelText == "beta_2"
    assert "Groups:" in sp.legend.text()               # the legend is off the plot


# ---- the basis explorer --------------------------------------------------------------------
def test_basis_hides_the_points_and_the_multiples_share_one_scale(window, grouped, results):
    open_fitted(window, grouped, results)
    window.dataset_panel.select(0, 0)
    assert "cloud" in window.view.layers()
    bp = window.basis_panel
    bp.show_check.setChecked(True)
    window.scene.update_now()
    assert "cloud" not in window.view.layers()         # V_1 + t V_k is no subject's fit
    assert "residual (mm)" not in window.view.scalar_bars()
    assert window.basis.refresh(force=True)
    grid = window.basis_grid
    K = window.model.K
    assert len(grid.shown) == 2 * (K - 1)
    from handstudio.app.scene import basis_scale_mm

    assert grid.clim == (0.0, basis_scale_mm(window.model))
    ranges = {tuple(np.round(grid.plotter.actors[n].mapper.scalar_range, 9))
              for n in grid.shown}
    assert len(ranges) == 1
    bp.show_check.setChecked(False)
    window.scene.update_now()
    assert "cloud" in window.view.layers()


# ---- the rest of starting over ---------------------------------------------------------------
def test_recent_files_show_full_paths_of_files_that_exist(window, grouped, tmp_path,
                                                         monkeypatch):
    monkeypatch.setenv("HANDSTUDIO_SETTINGS", str(tmp_path / "recent.ini"))
    gone = tmp_path / "gone"
    gone.mkdir()
    window.files.add_recent(gone)
    assert window.files.open_folder(grouped)
    gone.rmdir()
    window.files.fill_recent_menu()
    texts = [a.text() for a in window.files.recent_menu.actions() if a.data()]
    assert texts == [f"&1 {grouped.resolve()}"]
    assert window.files.last_dir() == str(grouped.resolve().parent)


def test_help_lists_the_shortcuts_and_long_tooltips_wrap(window):
    rows = window.shortcuts()
    assert ("Fit", "Fit subject", "Ctrl+Return") in rows
    assert ("File", "New", "Ctrl+N") in rows
    assert window.act_guide in window.menuBar().actions()[-1].menu().actions()
    tip = window.panel.handles_check.toolTip()
    assert tip.startswith("<p>") and "inverse kinematics" in tip


def test_the_live_dock_says_stopped_after_stop(window, qtbot, warnings):
    assert window.live.start("synthetic")
    qtbot.waitUntil(lambda: window.live.frames_shown >= 1, timeout=60_000)
    qtbot.waitUntil(lambda: "shown/s" in window.live_panel.status.text(), timeout=60_000)
    window.live_panel.stop_button.click()
    text = window.live_panel.status.text()
    assert "shown/s" not in text and text.startswith("Stopped")
    assert not warnings


def test_the_state_is_qt_free_and_says_what_changed():
    """app.state runs headless: a selection, a result and a start over each say so."""
    from handstudio.app.session import SubjectEntry
    from handstudio.app.state import AppState
    from handstudio.engine.model.template import load_template

    st = AppState(load_template())
    seen = []
    for name in ("subjects_changed", "selection_changed", "result_changed", "modified_changed"):
        getattr(st, name).connect(lambda *a, name=name: seen.append(name))
    st.add_subjects([SubjectEntry("a", []), SubjectEntry("b", [])])
    st.select(1)
    st.remove_subject(0)
    assert st.selection == (0, -1) and [s.name for s in st.subjects] == ["b"]
    st.set_result(0, None, beta=np.ones(1))
    st.clear()
    assert st.subjects == [] and st.selection is None and not st.modified
    assert seen.count("subjects_changed") == 3 and "result_changed" in seen
