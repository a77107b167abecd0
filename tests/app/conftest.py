"""GUI test set-up: Qt's xcb platform (Qt's offscreen platform cannot render an embedded
VTK view) and a MainWindow fixture showing the template."""
from __future__ import annotations

import os

os.environ.setdefault("QT_QPA_PLATFORM", "xcb")
os.environ.setdefault("QT_API", "pyside6")

import pytest  # noqa: E402


@pytest.fixture(scope="package", autouse=True)
def gui_thread_gc(qapp):
    """As in the app (app.main_thread_gc): the cyclic collector runs only in the GUI
    thread, so no test's Qt garbage is freed by a worker or Dask thread (a deadlock)."""
    from handstudio.app import main_thread_gc

    collector = main_thread_gc.install()
    yield collector
    main_thread_gc.uninstall()


@pytest.fixture(autouse=True)
def collect_after_test():
    """Each test's cyclic garbage (closed windows) freed here, in the GUI thread."""
    yield
    import gc

    gc.collect()


@pytest.fixture
def window(qtbot):
    """The main window with the right-hand template, shown and exposed."""
    from handstudio.app.main_window import MainWindow

    w = MainWindow()
    qtbot.addWidget(w)
    w.resize(1200, 800)
    w.show()
    qtbot.waitExposed(w)
    w.scene.update_now()
    yield w
    w.close()


@pytest.fixture(autouse=True)
def answers(monkeypatch):
    """QMessageBox.question answered without a dialog: `answers.append(button)` sets the
    next answers (default Discard/No); app.panels.job_dialogs.choose likewise (a str
    answer, default the dialog's default: "Add"); the questions asked are in answers.asked."""
    from PySide6 import QtWidgets

    class Answers(list):
        asked: list

    a = Answers()
    a.asked = []

    def question(parent, title, text, buttons=None, default=None):
        a.asked.append((title, text))
        if a:
            return a.pop(0)
        B = QtWidgets.QMessageBox
        return B.Discard if buttons is not None and buttons & B.Discard else B.No

    monkeypatch.setattr(QtWidgets.QMessageBox, "question", question)

    def choose(parent, title, text, choices, default):
        """app.panels.job_dialogs.choose (add or replace...): a str queued in answers, else
        the dialog's default."""
        a.asked.append((title, text))
        if a and isinstance(a[0], str):
            return a.pop(0)
        return default

    from handstudio.app.panels import job_dialogs

    monkeypatch.setattr(job_dialogs, "choose", choose)
    return a


@pytest.fixture
def warnings(monkeypatch):
    """Message boxes that would block: recorded instead as (title, text)."""
    from PySide6 import QtWidgets

    shown = []
    monkeypatch.setattr(QtWidgets.QMessageBox, "warning",
                        lambda *a, **k: shown.append((a[1], a[2])) or QtWidgets.QMessageBox.Ok)
    return shown
