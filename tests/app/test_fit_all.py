"""The Dataset dock's "Fit all subjects" (app.controllers.fit_all): every subject fitted by
engine.jobs.dataset_fit.fit_dataset on a LocalCluster of 2 worker processes, from a child
process; per-subject progress in the status bar, each result attached to the session's
subject as it ends (the dock's RMSE, the shape scatter) and written to the results folder;
Cancel keeps what finished, and the same folder resumes the rest."""
from __future__ import annotations

import numpy as np
import pytest
from PySide6 import QtCore

from handstudio.app.session import ClusterChoice
from handstudio.engine.jobs.dataset_fit import SUMMARY_JSON, read_summary
from handstudio.engine.fit.result import load_result

N_POINTS = 150
LONG_MS = 600_000            # a slow, busy machine: generous


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """4 synthetic subjects x 1 frame x 150 points (`handstudio synth`'s generator)."""
    from handstudio.engine.data.synth import generate_dataset

    folder = tmp_path_factory.mktemp("fitall") / "dataset"
    generate_dataset(folder, 4, 1, kind="3d", n_points=N_POINTS, seed=11)
    return folder


class Recorder(QtCore.QObject):
    """Records each progress message with the status bar's text and the bar as they are
    once the controller has shown it (a slot of a GUI-thread object, connected after the
    controller's: queued, it runs after the controller's slot)."""

    def __init__(self, window):
        super().__init__()
        self.window = window
        self.seen = []

    @QtCore.Slot(object)
    def record(self, info):
        bar = self.window.jobs.progress_bar
        self.seen.append((info, self.window.jobs.label.text(), bar.value(), bar.maximum(),
                          bar.text()))


def outcome(window) -> str:
    """The last job's outcome, as the status bar keeps it (its button's full text)."""
    out = window.state.status.outcome
    assert out is not None and window.jobs.outcome_button.toolTip().startswith(out[1])
    return out[1]


def open_quick(window, folder):
    assert window.files.open_folder(folder)
    combo = window.fit_panel.schedule_combo
    combo.setCurrentIndex(combo.findData("quick"))


def start(window, out, choice=None) -> Recorder:
    rec = Recorder(window)
    assert window.fit_all.start(out, choice or ClusterChoice("local", 2))
    window.fit_all.worker.progress.connect(rec.record)
    return rec


def test_fit_all_subjects_attaches_each_result_and_writes_the_folder(window, qtbot, dataset,
                                                                     tmp_path, warnings):
    open_quick(window, dataset)
    names = [s.name for s in window.session.subjects]
    assert len(names) == 4 and window.dataset_panel.fit_all_button.isVisible()
    out = tmp_path / "results"
    rec = start(window, out)
    assert window.jobs.progress_bar.isVisible() and window.jobs.cancel_button.isVisible()
    assert not window.act_fit_all.isEnabled() and not window.act_train.isEnabled()
    assert not window.dataset_panel.fit_all_button.isEnabled() and not window.fit.start()
    assert "Fitting 4 subjects on 2 local Dask workers" in window.jobs.label.text()
    qtbot.waitUntil(lambda: window.fit_all.worker is None, timeout=LONG_MS)
    assert not warnings, warnings

    # per subject, as it ended: "subject i of n: NAME (rmse ...)", the bar at i of n
    assert [i["step"] for i, *_ in rec.seen] == [1, 2, 3, 4]
    assert sorted(i["subject"] for i, *_ in rec.seen) == names
    for info, label, value, maximum, bar in rec.seen:
        assert info["status"] == "done"
        assert label == (f"Fit all: subject {info['step']} of 4: {info['subject']} "
                         f"(rmse {info['rmse_mm']:.2f} mm)")
        assert (value, maximum, bar) == (round(1000 * info["step"] / 4), 1000,
                                         f"{info['step']} of 4 subjects")
    assert window.fit_all.attached == [i["subject"] for i, *_ in rec.seen]

    # each subject's result in the session: the dock's RMSE column, the scatter
    summary = window.fit_all.summary
    assert summary["done"] == 4 and not summary["cancelled"]
    for si, s in enumerate(window.session.subjects):
        res = s.result
        assert res is not None and res.model is window.model
        assert res.report["dataset_fit"]["subject"] == s.name
        assert res.report["rmse_mm"] < 3.0 and res.n_frames == 1
        assert window.dataset_panel.tree.topLevelItem(si).text(3) == \
            f"{res.report['rmse_mm']:.2f} mm"
        # the same as the results folder's file
        disk = load_result(out / f"{s.name}.npz")
        assert np.array_equal(disk.thetas, res.thetas) and np.array_equal(disk.beta, res.beta)
    assert window.scatter_panel.subjects == [0, 1, 2, 3]
    assert np.allclose(window.scatter_panel.betas,
                       [s.result.beta for s in window.session.subjects])
    doc = read_summary(out)
    assert [r["subject"] for r in doc["subjects"]] == names
    assert all(r["status"] == "done" for r in doc["subjects"])
    assert doc["settings"]["schedule"] == "quick" and doc["settings"]["points"] == 1000
    assert doc["dataset"] == str(dataset.resolve())
    assert window.session.modified
    assert not window.jobs.progress_bar.isVisible() and window.act_fit_all.isEnabled()
    assert window.dataset_panel.fit_all_button.isEnabled()
    msg = outcome(window)
    assert msg.startswith("Fitted 4 of 4 subjects, pooled RMSE") and SUMMARY_JSON in msg
    # the subject shown is drawn with its fitted pose
    si, fi = window.current
    assert np.allclose(window.panel.theta(), window.session.subjects[si].result.thetas[fi])

    # the same folder again: every subject found done, nothing fitted (no cluster); here
    # with fit_dataset on the worker's thread (in_process False) instead of a child
    for s in window.session.subjects:
        s.result = None
    window.fit_all.in_process = False
    rec = start(window, out)
    qtbot.waitUntil(lambda: window.fit_all.worker is None, timeout=LONG_MS)
    assert [i["status"] for i, *_ in rec.seen] == ["resumed"] * 4
    assert rec.seen[0][1].endswith("mm, from an earlier run)")
    assert all(s.result is not None for s in window.session.subjects)
    assert "(4 from an earlier run)" in outcome(window)

    # and the command line resumes the window's folder (same frames, same settings)
    from handstudio.app import cli

    assert cli.main(["fit", str(dataset), "--out", str(out), "--schedule", "quick",
                     "--quiet"]) == 0
    assert all(r["resumed"] for r in read_summary(out)["subjects"])


def test_cancel_keeps_the_finished_subjects_and_the_folder_resumes(window, qtbot, dataset,
                                                                   tmp_path, warnings):
    open_quick(window, dataset)
    names = [s.name for s in window.session.subjects]
    out = tmp_path / "results"
    rec = start(window, out)
    qtbot.waitUntil(lambda: window.fit_all.worker is None or bool(rec.seen), timeout=LONG_MS)
    assert window.fit_all.worker is not None, "every subject ended before the cancel"
    window.jobs.cancel_button.click()
    qtbot.waitUntil(lambda: window.fit_all.worker is None, timeout=LONG_MS)
    assert not warnings, warnings
    summary = window.fit_all.summary
    assert summary["cancelled"]
    done = [i["subject"] for i, *_ in rec.seen if i["status"] == "done"]
    assert 1 <= len(done) < len(names) and summary["done"] == len(done)
    assert window.fit_all.attached == done
    for s in window.session.subjects:          # what finished: in the session, on disk
        assert (s.result is not None) == (s.name in done)
        assert (out / f"{s.name}.npz").is_file() == (s.name in done)
    rows = {r["subject"]: r["status"] for r in read_summary(out)["subjects"]}
    assert rows == {n: "done" if n in done else "pending" for n in names}
    assert outcome(window).startswith(
        f"Fit all cancelled: {len(done)} of {len(names)} subjects done")
    assert not window.jobs.progress_bar.isVisible() and window.act_fit_all.isEnabled()

    # the same folder: the finished subjects first, found done, then the rest fitted
    rec = start(window, out)
    qtbot.waitUntil(lambda: window.fit_all.worker is None, timeout=LONG_MS)
    assert not warnings, warnings
    statuses = [(i["subject"], i["status"]) for i, *_ in rec.seen]
    assert statuses[:len(done)] == [(n, "resumed") for n in names if n in done]
    assert sorted(statuses[len(done):]) == [(n, "done") for n in names if n not in done]
    assert all(s.result is not None for s in window.session.subjects)
    assert read_summary(out)["done"] == len(names)


def test_fit_all_dialog_picks_the_folder_and_keeps_the_cluster_choice(window, dataset,
                                                                      tmp_path, monkeypatch):
    """The dialog (bypassed: its exec replaced) offers a results folder (Browse... is a
    QFileDialog) and where to run; the choice starts the job and is the next default."""
    from PySide6 import QtWidgets

    from handstudio.app.controllers import fit_all

    monkeypatch.setenv("HANDSTUDIO_SETTINGS", str(tmp_path / "settings.ini"))
    assert window.files.open_folder(dataset)
    picked = str(tmp_path / "picked")
    monkeypatch.setattr(QtWidgets.QFileDialog, "getExistingDirectory",
                        lambda *a, **k: picked)
    shown, started = [], []

    def accept(dlg):
        shown.append((dlg.folder(), dlg.choice()))
        dlg.browse()                                     # the Browse... button's slot
        dlg.set_values(choice=ClusterChoice("scheduler", 3, "tcp://lab:8786"))
        return True

    monkeypatch.setattr(fit_all, "dialog_accepted", accept)
    monkeypatch.setattr(window.fit_all, "start",
                        lambda out, choice=None: started.append((out, choice)) or True)
    assert window.fit_all.dialog()
    # first time: beside the dataset folder, a local cluster of 2 workers
    assert shown[0] == (str(dataset.resolve().parent / "dataset-results"),
                        ClusterChoice("local", 2))
    assert started == [(picked, ClusterChoice("scheduler", 3, "tcp://lab:8786"))]
    window.dataset_panel.fit_all_button.click()       # the dock's button: the same dialog
    # the cluster choice is kept; the folder is again the dataset's (not the last one: a
    # folder resumes by subject name, another dataset's subjects would take its results)
    assert shown[1] == (str(dataset.resolve().parent / "dataset-results"),
                        ClusterChoice("scheduler", 3, "tcp://lab:8786"))


def test_a_scheduler_without_an_address_keeps_the_dialog_open(qtbot):
    from PySide6 import QtWidgets

    from handstudio.app.panels.job_dialogs import FitAllDialog

    dlg = FitAllDialog(ClusterChoice("local", 2), "/tmp/x", 3, "Quick")
    qtbot.addWidget(dlg)
    dlg.cluster.buttons["scheduler"].setChecked(True)
    assert not dlg.cluster.workers_spin.isEnabled() and dlg.cluster.address_edit.isEnabled()
    dlg.accept()
    assert dlg.result() != QtWidgets.QDialog.Accepted and "scheduler's address" in dlg.error.text()
    dlg.cluster.address_edit.setText("tcp://lab:8786")
    dlg.accept()
    assert dlg.result() == QtWidgets.QDialog.Accepted


def test_subjects_of_one_name_are_refused_with_a_message(window, dataset, tmp_path, warnings):
    assert window.files.open_folder(dataset)
    assert window.files.open_folder(dataset / "subject-000")   # a second "subject-000"
    assert not window.fit_all.start(tmp_path / "r")
    assert warnings and "two subjects are named 'subject-000'" in warnings[-1][1]
    assert window.fit_all.worker is None and not (tmp_path / "r").exists()
