"""Fitting the selected subject (engine.fit.subject.fit_subject on app.workers.FitWorker),
with one progress bar through named phases, the live energy curve and hand, and an end in
a fixed order.

Progress: the fit's messages (app.fit_process) map to phases (app.progress_text.fit_phase):
waiting for the kernels compiled in the background (the fit is held until they are: it
does not compile them a second time beside them), compiling (a fresh install without the
background compile), initialising frame i of n, iterating, checking the fit; the bar is
busy while the fraction is not known, only moves forward, and a finished fit ends at 100 %
with its outcome kept in the status bar (app.state.StatusModel).

While it runs, progress is recorded as it comes and shown by a timer every LIVE_MS: the
status line, the energy curve and the hand (the latest iterate, at the scene's lighter
live level) repaint together, once per tick. When it ends, three event-loop passes follow
one another (`_then`): the result's bookkeeping (subject, panels, the fitted pose as an
undoable edit), then the result's one draw, then the end (buttons back, the full level).
In software GL the bookkeeping's repaints and the draw back to back held the loop > 100 ms.
"""
from __future__ import annotations

import time

import numpy as np
from PySide6 import QtCore

from handstudio.app import workers
from handstudio.app.controllers.jobs import JobController
from handstudio.app.progress_text import describe, fit_phase

LIVE_MS = 100              # a running fit's hand is redrawn at most this often (10 per second)


# the robust kernels (engine.fit.robust) as the Energy dock names them
KERNEL_NAMES = {"cauchy": "Cauchy", "gm": "Geman-McClure", "l2": "squared distance"}


def energy_measure(info: dict) -> str | None:
    """What a progress report's energy is of, for the Energy dock: the stage's robust kernel,
    or the fit's final step (the plain distance after the global discrete update)."""
    stage, kernel = str(info.get("stage", "")), info.get("kernel")
    if stage.startswith("final"):
        return "final step: plain distance"
    return KERNEL_NAMES.get(kernel, str(kernel)) if kernel else None

class FitController(JobController):
    """Fit > Fit subject. `options_override` (tests, scripts): the FitOptions to use;
    `in_process`: fit in a child process (app.fit_process), else on the worker thread.
    It uses the fit panel (schedule, start pose), the pose panel (`pose`), the dataset
    controller (which frame is shown; the result's draw), the scene, the energy plot and
    the pose edits."""

    title = "Fit"
    waits_for_kernels = True

    def __init__(self, state, jobs, warn, *, fit_panel, pose, dataset, scene, energy_plot,
                 edits, parent=None):
        super().__init__(state, jobs, warn, parent)
        self.fit_panel, self.pose, self.dataset = fit_panel, pose, dataset
        self.scene, self.energy_plot, self.edits = scene, energy_plot, edits
        self.options_override = None
        self.in_process = True
        self.subject_index = self.frame_index = None
        self.progress_count = 0
        self.live_draws = 0
        self.started_time = self.last_seconds = None
        self.live_timer = QtCore.QTimer(self, interval=LIVE_MS, timeout=self._draw_live)
        self._info = None                # the newest progress not shown yet
        self._live_pending = None        # the newest iterate (theta (D,), beta (K,)) not drawn
        self._steps: list = []           # the end's passes still to run, in order
        self._phase = None
        self.shown_texts: list = []      # every progress text the status line showed (after
                                         # "Fitting NAME: ")

    def options(self, model):
        if self.options_override is not None:
            return self.options_override
        from handstudio.engine.fit.schedules import fit_schedule
        from handstudio.engine.fit.subject import default_options

        return default_options(model, schedule=fit_schedule(self.fit_panel.schedule()))

    def make_worker(self):
        st = self.state
        si = self.dataset.current_subject()
        if si is None or not st.subjects[si].frames:
            self.warn("Nothing to fit", "Open frames of a subject first (File > Open Folder, "
                                        "or point clouds / depth images).")
            return None
        entry = st.subjects[si]
        self.subject_index, self.frame_index = si, self.dataset.shown_frame_index(si)
        init = self.fit_panel.initial_poses(self.pose.theta(), len(entry.frames),
                                            self.frame_index)
        beta = None if isinstance(init, str) else self.pose.beta()
        return workers.FitWorker(st.model, entry.frames, init, beta, self.options(st.model),
                                 process=self.in_process, search=self.fit_panel.search_fingers())

    def ready(self) -> bool:
        """Held while the kernels compile in the background (then started when they are
        done); a fit on the worker thread (in_process False) is not held."""
        return not self.in_process or super().ready()

    def _kernels_changed(self) -> None:
        if self.held and self.ready():
            self._phase = None
            self.status.progress(f"{self._name()}: starting...", 0.0, phase="starting")
            self.run_when_ready()

    def _name(self) -> str:
        return f"Fitting {self.state.subjects[self.subject_index].name}"

    def status_text(self) -> tuple:
        """At once on Fit: waiting for the background compile, or the first frame the
        initialisation works on (the child's own messages, stage by stage, follow)."""
        if not self.ready():
            return f"{self._name()}: {self.WAITING}", False
        w = self.worker
        n = len(w.refs)
        init = w.init
        if isinstance(init, str):
            first = 1
        elif isinstance(init, (list, tuple)) and any(t is None for t in init):
            first = 1 + next(i for i, t in enumerate(init) if t is None)
        else:
            first = 1 if w.search else None
        if first is None:
            return f"{self._name()}: starting...", True
        return (f"{self._name()}: " + describe({'phase': 'initialising', 'frame': first,
                                                'frames': n, 'stage': 'starting'}), True)

    def on_started(self) -> None:
        self.energy_plot.clear_curve()
        self.progress_count = 0
        self._phase = "waiting" if self.held or not self.ready() else None
        self.shown_texts = [self.status.line()]
        self.started_time = time.perf_counter()
        self.live_timer.start()

    def on_progress(self, info: dict) -> None:
        """Recorded here, shown by _draw_live (every LIVE_MS)."""
        self.progress_count += 1
        self._info = info
        if "energy" in info:
            self.energy_plot.add_point(info.get("iteration", info.get("step", 0)),
                                       info["energy"], draw=False, measure=energy_measure(info))
        th, beta = info.get("theta"), info.get("beta")
        if th is not None and beta is not None:
            th = np.asarray(th, float)
            f = min(self.frame_index, len(th) - 1) if th.ndim == 2 else 0
            self._live_pending = (th[f] if th.ndim == 2 else th, np.asarray(beta, float))

    def _draw_live(self) -> None:
        """Timer (every LIVE_MS): show the newest progress and draw the newest iterate,
        if a new one came."""
        info, self._info = self._info, None
        if info is not None:
            phase, fraction = fit_phase(info)
            self._phase = phase
            self.shown_texts.append(describe(info))
            self.status.progress(f"{self._name()}: {self.shown_texts[-1]}", fraction,
                                 phase=phase,
                                 busy=fraction is None and phase == "compiling")
        self.energy_plot.flush()
        if self._live_pending is None:
            return
        theta, beta = self._live_pending
        self._live_pending = None
        self.live_draws += 1
        self.scene.set_override("fit", theta, beta)

    def on_returned(self, res) -> None:
        """The result's bookkeeping; its draw in the next pass."""
        st, si = self.state, self.subject_index
        self._live_pending = None
        self.scene.clear_override("fit", draw=False)
        self.last_seconds = time.perf_counter() - self.started_time
        sel = st.selection
        f = self.frame_index if sel and sel[0] == si else 0
        st.set_result(si, res)                     # the tree, the plots, the fit report
        self.edits.edit(res.thetas[min(f, res.n_frames - 1)], res.beta, "fit")
        self.scene.cancel_scheduled_update()      # the edit's scheduled redraw: the draw is it
        r = res.report
        warn = (r.get("warnings") or [None])[0]
        stopped = r.get("stopped", "")
        self.conclude(f"Fit {st.subjects[si].name} {stopped}: RMSE "
                      f"{r.get('rmse_mm', float('nan')):.2f} mm, "
                      f"{100 * r.get('within_5mm', 0):.0f}% within 5 mm "
                      f"({self.last_seconds:.1f} s)"
                      + (f"; warning: {warn['message']}" if warn else ""),
                      ok=stopped != "cancelled")
        self._then(lambda: self._draw_result(si))

    def _draw_result(self, si: int) -> None:
        sel = self.state.selection
        if sel is not None and sel[0] == si:
            self.scene.frame_on_points(render=False)                # the draw below renders it
            self.dataset.select_frame(si, max(sel[1], 0))           # draws (once)
        else:
            self.scene.update_now()

    def on_errored(self, message: str) -> None:
        self.scene.clear_override("fit", draw=False)
        super().on_errored(message)

    def on_aborted(self) -> None:
        """Cancelled before the fit had a pose (during the automatic initialisation)."""
        self.scene.clear_override("fit", draw=False)
        self.conclude("Fit cancelled", ok=False)

    def on_finished(self) -> None:
        self.live_timer.stop()
        self._info = None
        self._then(self.end)                   # after the result's draw, if there is one

    def on_ended(self) -> None:
        scene = self.scene
        self.energy_plot.flush()
        if not scene.clear_override("fit") and scene.shown_level != scene.level:
            scene.update_now()                 # (a failed fit) the full level again

    def _then(self, step) -> None:
        """Run `step` in an event-loop pass of its own, after the steps queued before it."""
        self._steps.append(step)
        if len(self._steps) == 1:
            QtCore.QTimer.singleShot(0, self._next_step)

    def _next_step(self) -> None:
        step = self._steps[0]
        try:
            step()
        finally:
            self._steps.pop(0)
            if self._steps:
                QtCore.QTimer.singleShot(0, self._next_step)
