"""The one worker life cycle on the GUI side, and the status bar's progress and Cancel.

A `JobController` runs one kind of job (a fit, a training, an auto alignment) through
app.workers' life cycle: start() asks the subclass for a worker (make_worker), connects

    progress(info)   -> on_progress(info)
    returned(result) -> on_returned(result)
    errored(message) -> on_errored(message)   (default: a warning "<title> failed")
    aborted()        -> on_aborted()
    finished()       -> on_finished()          (default: end())

and starts it; cancel() asks it to stop; end() frees the controller for the next job. An
"exclusive" job (fit, training) also holds the status bar (JobStatus): its progress label
and bar and a Cancel button; only one exclusive job runs at a time.
"""
from __future__ import annotations

from PySide6 import QtCore, QtWidgets

from handstudio.app import workers


class JobStatus(QtCore.QObject):
    """The status bar's progress label, bar and Cancel button, and which exclusive job
    holds them. `running_changed(bool)` when one starts or ends."""

    running_changed = QtCore.Signal(bool)

    def __init__(self, window: QtWidgets.QMainWindow):
        super().__init__(window)
        self.job = None                      # the JobController running, or None
        self.label = QtWidgets.QLabel()
        self.progress_bar = QtWidgets.QProgressBar()
        self.progress_bar.setMaximumWidth(220)
        self.progress_bar.setVisible(False)
        self.cancel_button = QtWidgets.QPushButton("Cancel")
        self.cancel_button.setVisible(False)
        self.cancel_button.clicked.connect(self.cancel)
        self._status_bar = window.statusBar()
        for w in (self.label, self.progress_bar, self.cancel_button):
            self._status_bar.addPermanentWidget(w)

    @property
    def busy(self) -> bool:
        return self.job is not None

    def begin(self, job, text: str, steps: bool) -> None:
        """Show `text` and the bar: at 0 of 1 when the job reports steps, else Qt's busy
        animation (each of its frames recomposes the window in software GL: fits report
        steps). A passing message ("995 points from ...") is cleared: it would run into the
        job's text, which grows into its space."""
        self.job = job
        self._status_bar.clearMessage()
        self.progress_bar.setRange(0, 1 if steps else 0)
        self.progress_bar.setValue(0)
        self.progress_bar.setVisible(True)
        self.cancel_button.setVisible(True)
        self.label.setText(text)
        self.running_changed.emit(True)

    def show(self, text: str, step: int = 0, total: int = 0) -> None:
        if total:
            self.progress_bar.setRange(0, total)
            self.progress_bar.setValue(min(step, total))
        self.label.setText(text)

    def set_bar_format(self, text: str) -> None:
        """The bar's text while this job runs (QProgressBar.setFormat: %v of %m)."""
        self.progress_bar.setFormat(text)

    def end(self, job) -> None:
        if self.job is not job:
            return
        self.job = None
        self.progress_bar.setFormat("%p%")
        self.progress_bar.setVisible(False)
        self.cancel_button.setVisible(False)
        self.label.setText("")
        self.running_changed.emit(False)

    def cancel(self) -> None:
        """Cancel the running exclusive job (Esc, the Cancel button)."""
        if self.job is not None and self.job.cancel():
            self.label.setText("Cancelling...")


class JobController(QtCore.QObject):
    """One kind of background job and its life cycle (module docstring). Subclasses set
    `title` and implement make_worker() (None: nothing started; it says why) and the
    hooks they need."""

    title = "Job"
    exclusive = True

    def __init__(self, window):
        super().__init__(window)
        self.window = window
        self.worker = None                   # the running worker, or None

    @property
    def running(self) -> bool:
        return self.worker is not None

    def start(self) -> bool:
        """Start a job; False when one runs (of this kind, or any exclusive one) or
        make_worker() declined."""
        if self.worker is not None or (self.exclusive and self.window.jobs.busy):
            return False
        w = self.make_worker()
        if w is None:
            return False
        self.worker = w
        w.progress.connect(self.on_progress)
        w.returned.connect(self.on_returned)
        w.errored.connect(self.on_errored)
        w.aborted.connect(self.on_aborted)
        w.finished.connect(self.on_finished)
        if self.exclusive:
            self.window.jobs.begin(self, *self.status_text())
        self.on_started()
        workers.start(w)
        return True

    def cancel(self) -> bool:
        """Ask the running job to stop (it answers with aborted or its best result)."""
        if self.worker is None:
            return False
        self.worker.cancel()
        return True

    def stop(self) -> None:
        """Cancel and wait for the worker's thread (the window closing)."""
        if self.worker is not None:
            workers.stop(self.worker)

    def end(self) -> None:
        """The job is over: the controller takes the next one."""
        self.worker = None
        if self.exclusive:
            self.window.jobs.end(self)
        self.on_ended()

    # ---- hooks --------------------------------------------------------------------
    def make_worker(self):
        raise NotImplementedError

    def status_text(self) -> tuple:
        """(status bar text, whether the job reports steps) at the start."""
        return f"{self.title}: starting...", True

    def on_started(self) -> None:
        pass

    def on_progress(self, info: dict) -> None:
        pass

    def on_returned(self, result) -> None:
        pass

    def on_errored(self, message: str) -> None:
        self.window.warn(f"{self.title} failed", message)

    def on_aborted(self) -> None:
        pass

    def on_finished(self) -> None:
        self.end()

    def on_ended(self) -> None:
        pass
