"""One status model owns the status bar (issue 23 item 4): a fit's bar only moves forward
through its named phases and ends at 100 %; a fit started while the kernels compile in
the background waits for them (it does not compile them a second time) and says so; texts
from concurrent sources are never joined; the last job's outcome stays and the job log
reopens it. Orders and values are checked, never times."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from tests.app.test_workflow import dataset, open_subject, quick_options  # noqa: F401

PHASE_ORDER = ("waiting", "starting", "compiling", "initialising", "iterating", "checking")


class BarLog:
    """Every state of the status model's job and of the bar, as they were drawn."""

    def __init__(self, window):
        self.window, self.rows = window, []
        window.state.status.changed.connect(self.record)

    def record(self):
        st, bar = self.window.state.status, self.window.jobs.progress_bar
        if st.job is not None:
            self.rows.append((st.job.fraction, st.job.phase, bar.value(), bar.maximum(),
                              self.window.jobs.label.text()))


def test_a_fit_bar_only_moves_forward_through_named_phases_and_ends_at_100(
        window, qtbot, dataset, warnings):  # noqa: F811
    open_subject(window, dataset)
    window.fit.options_override = quick_options(window.model, iterations=4)
    log = BarLog(window)
    assert window.fit.start()                      # automatic initialisation, in a child
    qtbot.waitUntil(lambda: window.fit.worker is None, timeout=400_000)
    assert not warnings
    st = window.state.status
    values = [f for f in st.fractions if f is not None]
    assert values and values[-1] == 1.0
    assert np.all(np.diff(values) >= 0), values    # never back (it went 98 % -> 1 %)
    drawn = [v for f, _p, v, m, _t in log.rows if f is not None and m > 0]
    assert np.all(np.diff(drawn) >= 0), drawn      # the bar drawn: the same
    phases = [p for _f, p, *_ in log.rows]
    seen = [p for i, p in enumerate(phases) if i == 0 or p != phases[i - 1]]
    assert {"initialising", "iterating"} <= set(seen), seen
    assert seen == sorted(seen, key=PHASE_ORDER.index), seen     # in order, each once
    # the outcome stays when the job has ended, with the bar gone
    title, text, ok = st.outcome
    assert ok and title == "Fit" and "RMSE" in text and "%" in text
    assert not window.jobs.progress_bar.isVisible()
    assert window.jobs.outcome_button.isVisible()
    window.dataset.select_frame(1, 0)              # passing notes do not replace it
    assert window.jobs.outcome_button.toolTip().startswith(text)
    window.jobs.show_log()                          # and the log reopens it
    log_text = window.jobs.log_dialog.text.toPlainText()
    assert text in log_text and "initialising" in log_text


def test_a_fit_started_while_the_kernels_compile_waits_for_them(window, qtbot, dataset,  # noqa: F811
                                                                 warnings):
    open_subject(window, dataset)
    window.fit.options_override = quick_options(window.model, iterations=2)
    window.state.set_kernels("compiling")          # as the background compile says
    assert window.fit.start()
    w = window.fit.worker
    assert window.fit.held and not hasattr(w, "thread_")     # no child compiling beside it
    bar = window.jobs.progress_bar
    assert bar.isVisible() and bar.maximum() == 0            # busy: no fraction known
    assert "waiting for the fitting kernels compiled in the background" in \
        window.jobs.label.text()
    assert window.state.status.job.phase == "waiting"
    window.state.set_kernels("ready")              # the compile ended: the fit starts
    assert hasattr(w, "thread_") and not window.fit.held
    qtbot.waitUntil(lambda: window.fit.worker is None, timeout=400_000)
    assert not warnings and window.session.subjects[0].result is not None
    assert window.state.status.fractions[-1] == 1.0
    # cancelled while it waits: it ends at once, no child was started
    window.state.set_kernels("compiling")
    assert window.fit.start()
    w = window.fit.worker
    window.jobs.cancel_button.click()
    qtbot.waitUntil(lambda: window.fit.worker is None, timeout=10_000)   # (its end: a pass)
    assert not hasattr(w, "thread_")
    assert window.state.status.outcome == ("Fit", "Fit cancelled", False)
    assert window.act_fit.isEnabled()


def test_status_texts_from_concurrent_sources_are_never_joined(window, qtbot, dataset):  # noqa: F811
    """The background compile, a job and passing notes (a frame selected during Fit all:
    "997 points from dsFit all: subject 2 of 3 ...") each own the one status line in turn;
    the line is always exactly one source's text."""
    from handstudio.app.controllers.background_compile import COMPILING

    st, label = window.state.status, window.jobs.label
    shown = []
    st.changed.connect(lambda: shown.append(label.text()))
    open_subject(window, dataset)
    note = st.note
    assert note == f"{len(window.frame.points)} points from {Path(window.frame.source).name}"
    assert label.text() == note
    st.set_background("compile", COMPILING)
    window.dataset.select_frame(1, 0)              # a note while the compile runs
    assert label.text() == COMPILING
    st.begin("Fit all subjects", "Fit all: subject 2 of 3: subject-001 (rmse 1.20 mm)", 0.5)
    window.dataset.select_frame(2, 1)              # a note while the job runs
    assert label.text() == "Fit all: subject 2 of 3: subject-001 (rmse 1.20 mm)"
    st.finish("Fitted 3 of 3 subjects")
    assert label.text() == COMPILING               # back to what still runs
    st.set_background("compile", None)
    window.dataset.select_frame(0, 1)
    assert label.text() == st.note
    sources = {COMPILING, "Fit all: subject 2 of 3: subject-001 (rmse 1.20 mm)", ""}
    notes = {f"{len(s.frames[f].load().points)} points from "
             f"{Path(s.frames[f].load().source).name}"
             for s in window.session.subjects for f in range(len(s.frames))}
    assert shown and all(t in sources | notes for t in shown), shown
    assert window.statusBar().currentMessage() == ""        # no second text beside it
