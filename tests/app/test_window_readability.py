"""What a new user sees at the window's default size: no control or column cut off in the
left docks, the fit report of the subject that is selected (also after reopening a project
or a result file), and plot axes in the values' own units (no "(x0.001)" prefixes)."""
from __future__ import annotations

import numpy as np
import pytest
from PySide6 import QtWidgets

from handstudio.engine.fit.schedules import Stage
from tests.app.test_report_app import report  # noqa: F401 (the module-scoped fixture)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    from handstudio.app.demo import demo_dataset

    folder = tmp_path_factory.mktemp("ds") / "dataset"
    demo_dataset(folder, n_subjects=2, n_frames=1, n_points=300, seed=5)
    return folder


def _quick_fit(window, qtbot, subject):
    from handstudio.engine.fit.subject import default_options

    window.fit.in_process = False
    window.fit.options_override = default_options(window.model, schedule=(Stage(1, 3),))
    window.dataset_panel.select(subject, 0)
    theta = window.panel.theta()
    theta[3:6] += window.frame.points.mean(0) - window.scene.surface_vertices.mean(0)
    window.edits.edit(theta, window.panel.beta(), "test")
    window.fit_panel.use_pose_check.setChecked(True)
    window.fit_panel.search_check.setChecked(False)
    assert window.fit.start()
    qtbot.waitUntil(lambda: window.fit.worker is None, timeout=60000)
    return window.session.subjects[subject].result


def _inside(widget, viewport) -> bool:
    """Is widget's whole rectangle inside viewport (both on screen)?"""
    tl = widget.mapTo(viewport, widget.rect().topLeft())
    br = widget.mapTo(viewport, widget.rect().bottomRight())
    return 0 <= tl.x() and br.x() < viewport.width()


def test_left_docks_show_their_controls_and_columns(window, qtbot, dataset, warnings):
    window.scene.update_now()
    sc = window.fit_dock.widget()
    assert isinstance(sc, QtWidgets.QScrollArea)
    qtbot.wait(50)
    assert not sc.horizontalScrollBar().isVisible()
    fp = window.fit_panel
    for w in (fp.fit_button, fp.cancel_button, fp.schedule_combo, fp.search_check):
        assert _inside(w, sc.viewport()), w
    assert window.files.open_folder(dataset) and not warnings
    _quick_fit(window, qtbot, 0)
    tree = window.dataset_panel.tree
    qtbot.wait(50)
    last = tree.header().sectionViewportPosition(3) + tree.columnWidth(3)
    assert last <= tree.viewport().width(), (last, tree.viewport().width())
    assert tree.topLevelItem(0).text(3).endswith("mm")


def test_fit_report_follows_the_selected_subject(window, qtbot, dataset, tmp_path, warnings):
    from handstudio.app.main_window import MainWindow

    assert window.files.open_folder(dataset)
    label = window.fit_panel.report_label
    res = _quick_fit(window, qtbot, 0)
    text0 = label.text()
    assert text0.startswith("subject-000") and f"{res.report['rmse_mm']:.2f}" in text0
    window.dataset_panel.select(1, 0, emit=True)           # a click on the other subject
    assert window.current == (1, 0)
    assert "subject-000" not in label.text() and "no fit yet" in label.text().lower()
    window.dataset_panel.select(0, 0, emit=True)
    assert label.text() == text0
    # a saved project, reopened in a new window: the selected subject's report is shown
    path = tmp_path / "p.hsproj"
    assert window.files.save_to(path)
    w2 = MainWindow()
    qtbot.addWidget(w2)
    w2.show()
    assert w2.files.open_path(path) and not warnings
    assert w2.current[0] == 0 and w2.fit_panel.report_label.text() == text0
    w2.close()


def test_plot_axes_have_no_si_prefix_scaling(window, qtbot):
    from handstudio.app import session as sess
    from handstudio.app.demo import demo_basis_model

    window.set_model(demo_basis_model(window.model), source="demo basis")
    rng = np.random.default_rng(2)
    window.session.add([sess.SubjectEntry(f"s{i}", [], "man",
                                          beta=np.array([1.0, *rng.normal(0, 0.2, 2)]))
                        for i in range(4)])
    window.dataset.refresh_scatter()
    sp = window.scatter_panel
    sp.mode_combo.setCurrentIndex(1)
    for energy in (0.02, 0.015, 0.011, 0.009):
        window.energy_plot.add_point(len(window.energy_plot.energies) + 1, energy)
    window.scatter_dock.raise_()
    qtbot.wait(100)
    for plot in (sp.plot, window.energy_plot):
        for side in ("bottom", "left"):
            ax = plot.getAxis(side)
            ax.resizeEvent()                       # as a repaint does: updates the label
            assert "(x0.001)" not in ax.labelString() and "x0." not in ax.labelString(), \
                (side, ax.labelString())


def test_energy_curve_breaks_where_the_energy_changes_definition(qtbot):
    """A fit's stages minimise different energies (Cauchy, Geman-McClure, the final step's
    plain distance): the Energy dock does not join them into one line (a jump up at the
    final step read as the fit getting worse) and names each part."""
    from handstudio.app.controllers.fit_selected import energy_measure
    from handstudio.app.panels.fit_panel import EnergyPlot

    plot = EnergyPlot()
    qtbot.addWidget(plot)
    reports = [{"stage": "stage 1/2 (cauchy) LocalOpt 1/2", "kernel": "cauchy", "energy": e}
               for e in (0.010, 0.008, 0.007)]
    reports += [{"stage": "final (cauchy): global discrete update", "kernel": "cauchy",
                 "energy": e} for e in (0.012, 0.011)]
    for i, d in enumerate(reports):
        plot.add_point(i + 1, d["energy"], draw=False, measure=energy_measure(d))
    plot.flush()
    y = plot.curve.yData
    assert np.isfinite(y).sum() == 5 and np.isnan(y).sum() == 1      # one gap, no join
    assert np.isnan(y[3]) and np.isclose(y[4], 0.012)
    assert [p[0] for p in plot.parts()] == ["Cauchy", "final step: plain distance"]
    assert [lab.toPlainText() for lab in plot._labels] == ["Cauchy", "final step: plain distance"]
    plot.clear_curve()
    assert plot._labels == [] and plot.parts() == []
    for i, e in enumerate((0.02, 0.01)):            # one measure: one part, no label
        plot.add_point(i + 1, e, measure="cauchy")
    assert plot._labels == [] and not np.isnan(plot.curve.yData).any()


def test_energy_axis_labels_only_1_2_5_per_decade(qtbot):
    """A log axis labels every 1..9 multiple; in the Energy dock's height the labels between
    0.03 and 0.09 were drawn over each other. Only 1, 2 and 5 per decade keep a label."""
    from handstudio.app.panels.fit_panel import EnergyPlot

    plot = EnergyPlot()
    qtbot.addWidget(plot)
    ax = plot.getAxis("left")
    values = np.log10([0.02, 0.03, 0.04, 0.05, 0.06, 0.07, 0.08, 0.09, 0.1, 0.2, 0.3, 1.0, 5.0])
    labels = dict(zip([0.02, 0.03, 0.04, 0.05, 0.06, 0.07, 0.08, 0.09, 0.1, 0.2, 0.3, 1.0, 5.0],
                      ax.tickStrings(list(values), 1.0, 1.0)))
    assert [k for k, s in labels.items() if s] == [0.02, 0.05, 0.1, 0.2, 1.0, 5.0], labels
    assert labels[0.02] == "0.02" and labels[0.1] == "0.1"
    # a range inside one decade with no 1/2/5 multiple: its own labels stay
    assert ax.tickStrings(list(np.log10([0.008, 0.009])), 1.0, 1.0) == ["0.008", "0.009"]


def test_evaluation_report_gets_the_right_column_and_figures_fit_it(window, qtbot, warnings,
                                                                   report):
    """The report dock opened squeezed under the Pose dock (its table 1.5 rows high, the
    figures a strip at full size behind scroll bars); now it is a tab of the right column
    and each figure is scaled to the panel's width."""
    assert window.files.open_report(report) and not warnings
    qtbot.wait(100)
    dock = window.report_dock
    assert dock in window.tabifiedDockWidgets(window.dock)
    assert dock.height() > 0.7 * window.centralWidget().height()
    panel = window.report_panel
    view = panel.scroll.viewport()
    assert panel.figure_labels
    for key, label in panel.figure_labels.items():
        pix = label.pixmap()
        assert not pix.isNull() and 100 < pix.width() <= view.width(), (key, pix.width(), view.width())
    assert not panel.scroll.horizontalScrollBar().isVisible()
    t = panel.table                                   # every row of the table shows
    assert t.viewport().height() >= sum(t.rowHeight(r) for r in range(t.rowCount()))


def test_live_source_is_in_view_when_it_starts(window, qtbot, warnings):
    """Starting the synthetic live hand in a fresh window showed an empty view: the camera
    stayed on the template at the origin and the live cloud (0.5-0.7 m away) was out of it."""
    assert window.live.start("synthetic")
    qtbot.waitUntil(lambda: window.live.frames_shown >= 2, timeout=30000)
    pts = window.frame.points
    shown = [window.view.display_position(p) for p in (pts.mean(0), pts.min(0), pts.max(0))]
    size = window.view.plotter.render_window.GetSize()
    window.live.stop()
    assert not warnings
    for x, y in shown:
        assert 0 <= x < size[0] and 0 <= y < size[1], (shown, size)


def test_screenshot_view_only_is_the_size_asked_for(tmp_path, monkeypatch):
    """`handstudio screenshot OUT --view-only --size 800x600` wrote a 108 x 328 image: the
    size was the window's, and the docks took all but a sliver of it."""
    from PIL import Image

    from handstudio.app import cli
    from handstudio.app.settings import settings

    before = (settings().value("window/geometry"), settings().value("window/state"))
    out = tmp_path / "v.png"
    assert cli.main(["screenshot", str(out), "--view-only", "--size", "640x480"]) == 0
    # the screenshot's window (docks hidden, 640 x 480) is not the user's next window
    after = (settings().value("window/geometry"), settings().value("window/state"))
    assert after == before
    img = Image.open(out)
    assert img.size == (640, 480), img.size
    arr = np.asarray(img.convert("RGB")).astype(int)
    assert (np.abs(arr - np.median(arr, axis=(0, 1))).sum(-1) > 40).mean() > 0.05   # a hand


def test_scatter_component_spins_only_in_two_component_mode(window):
    sp = window.scatter_panel
    for mode in ("pca", "matrix"):                # the spins do nothing there
        sp.mode_combo.setCurrentIndex(sp.mode_combo.findData(mode))
        assert not sp.x_spin.isEnabled() and not sp.y_spin.isEnabled()
    sp.mode_combo.setCurrentIndex(sp.mode_combo.findData("pair"))
    assert sp.x_spin.isEnabled() and sp.y_spin.isEnabled()
