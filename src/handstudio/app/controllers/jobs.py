"""The one worker life cycle on the GUI side, and the status bar drawn from the status model.

A `JobController` runs one kind of job (a fit, a training, an auto alignment) through
app.workers' life cycle: start() asks the subclass for a worker (make_worker), connects

    progress(info)   -> on_progress(info)
    returned(result) -> on_returned(result)
    errored(message) -> on_errored(message)   (default: a warning "<title> failed")
    aborted()        -> on_aborted()
    finished()       -> on_finished()          (default: end())

and starts it (or, when ready() says no, holds it until run_when_ready(): a fit waiting
for the kernels compiled in the background); cancel() asks it to stop; end() frees the
controller for the next job. An "exclusive" job (fit, training, Fit all) holds the status
model's job (app.state.StatusModel): its one bar, its text and Cancel; only one exclusive
job runs at a time, and its outcome (conclude()) stays in the status bar when it ends.

`JobStatus` draws the StatusModel in the status bar: the status line (one label: the
job's text, else the background work's, else the last note), the bar (busy when the
fraction is not known), Cancel, the last job's outcome (a button that opens the job log)
and the 3D view's figures (`info_label`).
"""
from __future__ import annotations

from PySide6 import QtCore, QtWidgets

from handstudio.app import workers

BAR_STEPS = 1000


class JobStatus(QtCore.QObject):
    """The status bar's widgets, drawn from `status` (app.state.StatusModel), and which
    exclusive job holds it. `running_changed(bool)` when one starts or ends."""

    running_changed = QtCore.Signal(bool)
    ended = QtCore.Signal(str, bool)             # (the job's title, it succeeded)

    def __init__(self, status_bar: QtWidgets.QStatusBar, status, parent=None):
        super().__init__(parent)
        self.status = status
        self.job = None                      # the JobController running, or None
        self.label = QtWidgets.QLabel()
        self.label.setMinimumWidth(200)
        self.label.setTextFormat(QtCore.Qt.PlainText)
        self.progress_bar = QtWidgets.QProgressBar()
        self.progress_bar.setMaximumWidth(220)
        self.progress_bar.setRange(0, BAR_STEPS)
        self.progress_bar.setVisible(False)
        self.cancel_button = QtWidgets.QPushButton("Cancel")
        self.cancel_button.setVisible(False)
        self.cancel_button.clicked.connect(self.cancel)
        self.outcome_button = QtWidgets.QToolButton()
        self.outcome_button.setAutoRaise(True)
        self.outcome_button.setVisible(False)
        self.outcome_button.setToolTip("The last job's outcome; click for the job log")
        self.outcome_button.clicked.connect(self.show_log)
        self.info_label = QtWidgets.QLabel()
        self.info_label.setStyleSheet("color: gray")
        status_bar.addWidget(self.label, 1)
        for w in (self.progress_bar, self.cancel_button, self.outcome_button, self.info_label):
            status_bar.addPermanentWidget(w)
        self._parent_widget = status_bar.window()
        self.log_dialog = None
        self.tick = QtCore.QTimer(self, interval=1000, timeout=self.refresh)  # busy: seconds
        status.changed.connect(self.refresh)
        self.refresh()

    @property
    def busy(self) -> bool:
        return self.job is not None

    def refresh(self) -> None:
        """Draw the status model."""
        st = self.status
        text = st.line()
        job = st.job
        busy = job is not None and job.fraction is None
        if busy:
            text += f"  ({st.elapsed():.0f} s)"
        if busy != self.tick.isActive():
            self.tick.start() if busy else self.tick.stop()
        self.label.setText(text)
        self.label.setToolTip(text)
        self.progress_bar.setVisible(job is not None)
        self.cancel_button.setVisible(job is not None)
        if job is not None:
            if job.fraction is None:
                self.progress_bar.setRange(0, 0)             # busy
            else:
                self.progress_bar.setRange(0, BAR_STEPS)
                self.progress_bar.setValue(int(round(BAR_STEPS * job.fraction)))
            self.progress_bar.setFormat(job.counter or "%p%")
        if st.outcome is not None:
            title, out, ok = st.outcome
            short = out if len(out) <= 90 else out[:87] + "..."
            self.outcome_button.setText(("" if ok else "\u26a0 ") + short)
            self.outcome_button.setToolTip(out + "\n(click for the job log)")
            self.outcome_button.setVisible(job is None)
        if self.log_dialog is not None and self.log_dialog.isVisible():
            self.log_dialog.set_text(st.log_text())

    def begin(self, job, text: str = "", steps: bool = True) -> None:
        """`job` holds the bar (the status model's job is begun by the controller)."""
        self.job = job
        if self.status.job is None:
            self.status.begin(getattr(job, "title", "Job"), text, 0.0 if steps else None)
        self.running_changed.emit(True)

    def end(self, job) -> None:
        if self.job is not job:
            return
        self.job = None
        self.running_changed.emit(False)
        out = self.status.outcome
        self.ended.emit(getattr(job, "title", ""), bool(out and out[2]))

    def cancel(self) -> None:
        """Cancel the running exclusive job (Esc, the Cancel button)."""
        if self.job is not None and self.job.cancel():
            self.status.progress("Cancelling...")

    def show_log(self) -> None:
        """The job log (every job's start, phases and outcome) in a dialog."""
        if self.log_dialog is None:
            from handstudio.app.panels.job_dialogs import LogDialog

            self.log_dialog = LogDialog(self._parent_widget)
        self.log_dialog.set_text(self.status.log_text())
        self.log_dialog.show()
        self.log_dialog.raise_()


class JobController(QtCore.QObject):
    """One kind of background job and its life cycle (module docstring). Subclasses set
    `title` and implement make_worker() (None: nothing started; it says why) and the
    hooks they need. `state` is the app state (app.state.AppState), `jobs` the status
    bar's JobStatus, `warn(title, text)` shows a warning."""

    title = "Job"
    exclusive = True
    # held while the fit's kernels compile in the background
    # (app.controllers.background_compile): it would compile the same kernels a second time
    # beside them
    waits_for_kernels = False
    WAITING = ("waiting for the fitting kernels compiled in the background (the first run "
               "after an install)")

    def __init__(self, state, jobs: JobStatus, warn, parent=None):
        super().__init__(parent)
        self.state, self.jobs, self.warn = state, jobs, warn
        self.status = state.status
        self.worker = None                   # the running (or held) worker, or None
        self.held = False                    # started, waiting for ready()
        self._outcome = None
        if self.waits_for_kernels:
            state.kernels_changed.connect(self._kernels_changed)

    def _kernels_changed(self) -> None:
        if self.held and self.ready():
            self.status.progress(f"{self.title}: starting...", 0.0, phase="starting")
            self.run_when_ready()

    @property
    def running(self) -> bool:
        return self.worker is not None

    def start(self) -> bool:
        """Start a job; False when one runs (of this kind, or any exclusive one) or
        make_worker() declined."""
        if self.worker is not None or (self.exclusive and self.jobs.busy):
            return False
        w = self.make_worker()
        if w is None:
            return False
        self.worker, self._outcome = w, None
        w.progress.connect(self.on_progress)
        w.returned.connect(self.on_returned)
        w.errored.connect(self.on_errored)
        w.aborted.connect(self.on_aborted)
        w.finished.connect(self.on_finished)
        if self.exclusive:
            text, steps = self.status_text()
            self.status.begin(self.title, text, 0.0 if steps else None,
                              phase="starting" if self.ready() else "waiting")
            self.jobs.begin(self, text, steps)
        self.on_started()
        if self.ready():
            workers.start(w)
        else:
            self.held = True
        return True

    def run_when_ready(self) -> None:
        """Start the held worker (ready() now says yes), or end it if it was cancelled."""
        if not self.held or self.worker is None:
            return
        self.held = False
        if self.worker.token.cancelled:
            self.on_aborted()
            self.on_finished()
        else:
            workers.start(self.worker)

    def cancel(self) -> bool:
        """Ask the running job to stop (it answers with aborted or its best result)."""
        if self.worker is None:
            return False
        self.worker.cancel()
        if self.held:
            self.run_when_ready()
        return True

    def stop(self) -> None:
        """Cancel and wait for the worker's thread (the window closing)."""
        if self.worker is not None:
            if self.held:
                self.worker.cancel()
                self.held = False
                return
            workers.stop(self.worker)

    def conclude(self, text: str, ok: bool = True) -> None:
        """The job's outcome: it stays in the status bar (and the log) when the job ends;
        a job that does not succeed (ok False) leaves its bar where it was."""
        self._outcome = (text, ok)

    def end(self) -> None:
        """The job is over: the controller takes the next one."""
        self.worker = None
        self.held = False
        if self.exclusive:
            text, ok = self._outcome or (f"{self.title} ended", True)
            if self.status.job is not None:
                self.status.finish(text, ok)
            self.jobs.end(self)
        self.on_ended()

    # ---- hooks --------------------------------------------------------------------
    def make_worker(self):
        raise NotImplementedError

    def ready(self) -> bool:
        """May the worker start now? (False: it is held until run_when_ready(): while the
        kernels compile in the background, for a job that waits_for_kernels.)"""
        return not (self.waits_for_kernels and self.state.kernels == "compiling")

    def status_text(self) -> tuple:
        """(status bar text, whether the job reports steps) at the start."""
        if not self.ready():
            return f"{self.title}: {self.WAITING}", False
        return f"{self.title}: starting...", True

    def on_started(self) -> None:
        pass

    def on_progress(self, info: dict) -> None:
        pass

    def on_returned(self, result) -> None:
        pass

    def on_errored(self, message: str) -> None:
        self.conclude(f"{self.title} failed: {message.splitlines()[0] if message else ''}",
                      ok=False)
        self.warn(f"{self.title} failed", message)

    def on_aborted(self) -> None:
        self.conclude(f"{self.title} cancelled", ok=False)

    def on_finished(self) -> None:
        self.end()

    def on_ended(self) -> None:
        pass
