"""Compiling the fit's numba kernels ahead, on a fresh install: when the window opens and
numba's on-disk cache lacks them (engine.fit.kernel_warmup.kernels_cached), a low-priority child
process compiles them (app.workers.WarmupWorker) while the status bar says so, so the first
fit does not sit in a silent compilation.

The app state's `kernels` says where it is ("compiling", "ready", "failed"). A fit started
while it compiles waits for it and says so (app.controllers.fit_selected), instead of compiling the
same kernels a second time beside it: two compilations of the same kernels at once on a
2-core machine made the window's cold first fit several times slower than the command
line's. A fit started after a failed compilation compiles what it needs itself
(app.fit_process)."""
from __future__ import annotations

from handstudio.app import workers
from handstudio.app.controllers.jobs import JobController

COMPILING = ("Compiling the fitting kernels in the background (the first run after an "
             "install; they are cached for the next runs)...")


class KernelWarmup(JobController):
    """The background compilation (a JobController, not exclusive: fits may start)."""

    title = "Compiling the fitting kernels"
    exclusive = False

    def __init__(self, state, jobs, warn, parent=None):
        super().__init__(state, jobs, warn, parent)
        self.seconds = None

    def start_if_needed(self) -> bool:
        """Start it when the kernels are not in the cache (False: not needed or cannot
        tell)."""
        from handstudio.engine.fit.kernel_warmup import kernels_cached

        if self.running:
            return False
        if kernels_cached() is not False:
            self.state.set_kernels("cached")
            return False
        return self.start()

    def make_worker(self):
        return workers.WarmupWorker()

    def on_started(self) -> None:
        self.state.set_kernels("compiling")
        self.status.set_background("compile", COMPILING)

    def on_returned(self, seconds) -> None:
        self.seconds = seconds
        self.status.record("", "Fitting kernels compiled" + (f" in {seconds:.0f} s"
                                                            if seconds else ""))
        self.state.set_kernels("ready")

    def on_errored(self, message: str) -> None:
        # not fatal: the first fit compiles them itself
        self.status.say(f"Compiling the fitting kernels failed "
                        f"({message.splitlines()[0]}); the first fit compiles them")
        self.state.set_kernels("failed")

    def on_aborted(self) -> None:
        self.state.set_kernels("unknown")

    def on_ended(self) -> None:
        self.status.set_background("compile", None)
        if self.state.kernels == "compiling":
            self.state.set_kernels("unknown")
