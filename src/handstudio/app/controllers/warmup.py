"""Compiling the fit's numba kernels ahead, on a fresh install: when the window opens and
numba's on-disk cache lacks them (engine.fit.warmup.kernels_cached), a low-priority child
process compiles them (app.workers.WarmupWorker) while the status bar says so, so the first
fit does not sit in a silent compilation. A fit started before it is done compiles what it
still needs itself, and says so too (app.fit_process)."""
from __future__ import annotations

from handstudio.app import workers
from handstudio.app.controllers.jobs import JobController

COMPILING = ("Compiling the fitting kernels in the background (the first run after an "
             "install; they are cached for the next runs)...")


class KernelWarmup(JobController):
    """The background compilation (a JobController, not exclusive: fits may start)."""

    title = "Compiling the fitting kernels"
    exclusive = False

    def __init__(self, window):
        super().__init__(window)
        self.state = None          # None, "running", "done", "failed" or "not needed"
        self.seconds = None

    def start_if_needed(self) -> bool:
        """Start it when the kernels are not in the cache (False: not needed or cannot
        tell)."""
        from handstudio.engine.fit.warmup import kernels_cached

        if self.running or kernels_cached() is not False:
            if not self.running:
                self.state = "not needed"
            return False
        return self.start()

    def make_worker(self):
        return workers.WarmupWorker()

    def on_started(self) -> None:
        self.state = "running"
        self.window.status_label.setText(COMPILING)

    def on_returned(self, seconds) -> None:
        self.state, self.seconds = "done", seconds
        text = "Fitting kernels compiled" + (f" in {seconds:.0f} s" if seconds else "")
        self.window.statusBar().showMessage(text, 10000)

    def on_errored(self, message: str) -> None:
        # not fatal: the first fit compiles them itself
        self.state = "failed"
        self.window.statusBar().showMessage(
            f"Compiling the fitting kernels failed ({message.splitlines()[0]}); the first "
            f"fit compiles them", 10000)

    def on_aborted(self) -> None:
        self.state = None

    def on_ended(self) -> None:
        if self.window.status_label.text() == COMPILING:
            self.window.status_label.setText("")
