"""File > Open evaluation report: a folder written by `handstudio eval --out` (a real tiny
evaluation: engine.jobs.evaluation.evaluate on 4 synthetic subjects, save_evaluation) shown in a
dock with the RMSE/MAE table, the claims and the figures; bad folders name themselves."""
from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

pytest.importorskip("distributed")


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    from handstudio.engine.data.synth import generate_dataset
    from handstudio.engine.core.cluster import Cluster
    from handstudio.engine.evaluate.protocol import EvalOptions, save_evaluation
    from handstudio.engine.jobs.evaluation import evaluate

    root = tmp_path_factory.mktemp("report")
    generate_dataset(root / "ds", 4, 1, kind="3d", n_points=150, seed=1)
    tiny = EvalOptions(points=120, iterations=2, repeats=1, init="rigid",
                       noise_sweep=(0.0, 3.0), noise_K=2, pcg_iterations=10)
    with Cluster(None, 2, False) as c:          # threads only: fast to start
        ev = evaluate(root / "ds", components=(1, 2), train_fraction=0.5, seed=3,
                      options=tiny, scheduler=c)
    save_evaluation(ev, root / "REPORT", surface_level=1)
    return root / "REPORT"




def test_open_report_shows_table_claims_and_figures(window, report, warnings):
    from handstudio.engine.evaluate.protocol import claims_text

    rep = json.loads((report / "report.json").read_text())
    assert window.files.open_report(report)
    assert not warnings
    panel = window.report_panel
    assert window.report_dock.isVisible()
    t = panel.table
    assert t.rowCount() == len(rep["components"]) == 2
    for r, K in enumerate(rep["components"]):
        assert t.item(r, 0).text() == str(K)
        assert float(t.item(r, 1).text()) == pytest.approx(rep["ours"][str(K)]["rmse_mm"], abs=0.006)
        assert float(t.item(r, 2).text()) == pytest.approx(rep["ours"][str(K)]["mae_mm"], abs=0.006)
        assert float(t.item(r, 3).text()) == pytest.approx(rep["baseline"][str(K)]["rmse_mm"], abs=0.006)
        assert float(t.item(r, 4).text()) == pytest.approx(rep["baseline"][str(K)]["mae_mm"], abs=0.006)
    text = panel.claims.toPlainText()
    for line in claims_text(rep):
        assert line in text
    # every figure of the report, as a non-empty pixmap of the PNG's size
    assert set(panel.figure_labels) == set(rep["figures"]) == \
        {"error_vs_k", "threshold", "noise", "beta_scatter", "offsets"}
    for key, label in panel.figure_labels.items():
        pix = label.pixmap()
        assert not pix.isNull() and pix.width() > 100 and pix.height() > 100
        img = pix.toImage()
        px = {img.pixel(x, y) for x in range(0, img.width(), 17) for y in range(0, img.height(), 17)}
        assert len(px) > 3, key                      # not a blank image
    # the session is untouched (a report is not a dataset)
    assert len(window.session.subjects) == 0


def test_open_path_routes_report_folders_and_keeps_datasets(window, report, warnings, tmp_path):
    assert window.files.open_path(report)
    assert window.report_panel.folder == report and len(window.session.subjects) == 0
    # a dataset folder still opens as a dataset
    from handstudio.app.demo import demo_dataset

    demo_dataset(tmp_path / "ds", n_subjects=2, n_frames=1, n_points=100, seed=1)
    assert window.files.open_path(tmp_path / "ds")
    assert len(window.session.subjects) == 2
    assert not warnings


def test_bad_report_folders_name_themselves(window, report, warnings, tmp_path):
    empty = tmp_path / "not-a-report"
    empty.mkdir()
    assert not window.files.open_report(empty)
    assert len(warnings) == 1 and str(empty) in warnings[0][1]
    assert getattr(window, "report_dock", None) is None
    broken = tmp_path / "broken"
    shutil.copytree(report, broken)
    (broken / "report.json").write_text("{not json")
    assert not window.files.open_path(broken)           # has report.json: routed to the report
    assert str(broken / "report.json") in warnings[1][1]
    rep = json.loads((report / "report.json").read_text())
    del rep["ours"]["2"]
    (broken / "report.json").write_text(json.dumps(rep))
    assert not window.files.open_report(broken)
    assert "K=" in warnings[2][1] and str(broken) in warnings[2][1]


def test_handstudio_report_folder_opens_it_in_the_window(report, monkeypatch):
    import handstudio.app.main_window as mw
    from handstudio.app.cli import main

    opened = []
    monkeypatch.setattr(mw, "run_app", lambda path=None, argv=None: opened.append(path) or 0)
    monkeypatch.setenv("DISPLAY", __import__("os").environ.get("DISPLAY", ":0"))
    assert main([str(report)]) == 0
    assert opened == [str(report)]
