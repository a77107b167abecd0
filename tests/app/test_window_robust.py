"""Issue 15 in the window: a fit that is not a hand says so in the fit panel and the status
bar, a depth image read with a unit 8x off names the depth unit, and a project whose main
file does not load offers its newer autosave."""
from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np

from handstudio.engine.fit.schedules import Stage
from handstudio.engine.fit.subject import default_options

REAL = Path(__file__).resolve().parents[2] / "examples" / "sr305-right-open-hand"


def _quick(model):
    return default_options(model, schedule=(Stage(repeats=1, iterations=6),))


def test_a_wall_fitted_in_the_window_is_not_a_hand(window, qtbot, tmp_path, warnings):
    from handstudio.engine.formats.clouds import save_points

    rng = np.random.default_rng(0)
    xy = rng.uniform(-0.4, 0.4, size=(600, 2))
    wall = tmp_path / "wall.ply"
    save_points(wall, np.c_[xy, np.full(len(xy), 0.8)])
    assert window.files.open_path(wall)
    window.dataset_panel.select(0, 0)
    window.fit.options_override = _quick(window.model)
    assert window.fit.start()
    qtbot.waitUntil(lambda: window.fit.worker is None, timeout=600000)
    text = window.fit_panel.report_label.text()
    assert "Warning: this does not look like a hand" in text, text
    assert "nothing was segmented" in text
    assert "does not look like a hand" in window.state.status.outcome[1]
    assert not warnings


def test_depth_read_with_a_unit_8x_off_names_the_depth_unit_in_the_window(window, qtbot, tmp_path,
                                                                          warnings):
    rec = tmp_path / "rec"
    rec.mkdir()
    shutil.copy(REAL / "30.png", rec / "30.png")
    meta = json.loads((REAL / "camera.json").read_text())
    meta["camera"]["depth_unit_m"] = 0.001                 # the SR305 stores 0.125 mm counts
    meta.pop("frames", None)
    (rec / "camera.json").write_text(json.dumps(meta))
    opened = window.files.open_folder(rec)
    if opened:
        window.dataset_panel.select(0, 0)
        window.fit.options_override = _quick(window.model)
        if window.fit.start():
            qtbot.waitUntil(lambda: window.fit.worker is None, timeout=600000)
    said = " ".join(text for _title, text in warnings) + " " + window.fit_panel.report_label.text()
    assert "depth unit" in said, said


def test_a_broken_project_offers_its_newer_autosave(window, qtbot, tmp_path, answers, warnings):
    from PySide6 import QtWidgets

    from handstudio.app.main_window import MainWindow
    from handstudio.engine.files.project import autosave_path

    B = QtWidgets.QMessageBox
    path = tmp_path / "p.hsproj"
    assert window.files.save_to(path)
    row = window.panel.beta_rows[0]
    row.slider.setValue(row._to_int(1.1))
    assert window.files.autosave() and autosave_path(path).is_file()
    path.write_bytes(b"PK\x03\x04 broken by a crash")     # the main file no longer loads
    t = os.stat(path).st_mtime
    os.utime(autosave_path(path), (t + 10, t + 10))        # the autosave is the newer one
    w2 = MainWindow()
    qtbot.addWidget(w2)
    answers.append(B.Yes)
    assert w2.files.open_path(path)
    title, text = answers.asked[-1]
    assert title == "Open the autosave?" and str(path) in text
    assert abs(w2.panel.beta()[0] - window.panel.beta()[0]) < 1e-9
    assert w2.files.is_modified()
    # declined: the one-line error, nothing opened
    w3 = MainWindow()
    qtbot.addWidget(w3)
    answers.append(B.No)
    assert not w3.files.open_path(path)
    assert warnings and str(path) in warnings[-1][1]
    w2.close()
    w3.close()


def test_a_left_hand_fitted_in_the_window_names_the_side(window, qtbot, tmp_path, warnings):
    from handstudio.engine.data.synth import sample_3d, sample_pose
    from handstudio.engine.formats.clouds import save_points
    from handstudio.engine.model.template import mirror_model

    left = mirror_model(window.model)
    rng = np.random.default_rng(0)
    d = sample_3d(left, sample_pose(left, rng), 500, rng)
    cloud = tmp_path / "left.ply"
    save_points(cloud, d["points"], d["normals"])
    assert window.files.open_path(cloud)
    window.dataset_panel.select(0, 0)
    window.fit.options_override = _quick(window.model)
    assert window.fit.start()
    qtbot.waitUntil(lambda: window.fit.worker is None, timeout=600000)
    text = window.fit_panel.report_label.text()
    assert "probably a left hand" in text and "--left" in text, text
    assert not warnings
