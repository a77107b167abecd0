"""Fitting the selected subject (engine.fit.subject.fit_subject on app.workers.FitWorker),
with the live energy curve and hand, and an end in a fixed order.

While it runs, progress is recorded as it comes and shown by a timer every LIVE_MS: the
progress bar, the label, the energy curve and the hand (the latest iterate, at the scene's
lighter live level) repaint together, once per tick. When it ends, three event-loop passes
follow one another (`_then`): the result's bookkeeping (subject, panels, the fitted pose as
an undoable edit), then the result's one draw, then the end (buttons back, the full level).
In software GL the bookkeeping's repaints and the draw back to back held the loop > 100 ms.
"""
from __future__ import annotations

import time

import numpy as np
from PySide6 import QtCore

from handstudio.app import workers
from handstudio.app.controllers.jobs import JobController
from handstudio.app.progress_text import describe

LIVE_MS = 100              # a running fit's hand is redrawn at most this often (10 per second)


class FitController(JobController):
    """Fit > Fit subject. `options_override` (tests, scripts): the FitOptions to use;
    `in_process`: fit in a child process (app.fit_process), else on the worker thread."""

    title = "Fit"

    def __init__(self, window):
        super().__init__(window)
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
        self.shown_texts: list = []      # every progress text the status bar showed

    def options(self, model):
        if self.options_override is not None:
            return self.options_override
        from handstudio.engine.fit.schedules import fit_schedule
        from handstudio.engine.fit.subject import default_options

        return default_options(model, schedule=fit_schedule(self.window.fit_panel.schedule()))

    def make_worker(self):
        w = self.window
        si = w.dataset.current_subject()
        if si is None or not w.session.subjects[si].frames:
            w.warn("Nothing to fit", "Open frames of a subject first (File > Open Folder, "
                                     "or point clouds / depth images).")
            return None
        entry = w.session.subjects[si]
        self.subject_index, self.frame_index = si, w.dataset.shown_frame_index(si)
        init = w.fit_panel.initial_poses(w.panel.theta(), len(entry.frames), self.frame_index)
        beta = None if isinstance(init, str) else w.panel.beta()
        return workers.FitWorker(w.model, entry.frames, init, beta, self.options(w.model),
                                 process=self.in_process, search=w.fit_panel.search_fingers())

    def status_text(self) -> tuple:
        """At once on Fit: the first frame the initialisation works on (the child's own
        messages, stage by stage, follow as it runs)."""
        name = self.window.session.subjects[self.subject_index].name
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
            return f"Fitting {name}: starting...", True
        return f"Fitting {name}: {describe({'phase': 'initialising', 'frame': first, 'frames': n, 'stage': 'starting'})}", True

    def on_started(self) -> None:
        self.window.energy_plot.clear_curve()
        self.progress_count = 0
        self.shown_texts = [self.window.jobs.label.text()]
        self.started_time = time.perf_counter()
        self.live_timer.start()

    def on_progress(self, info: dict) -> None:
        """Recorded here, shown by _draw_live (every LIVE_MS)."""
        self.progress_count += 1
        self._info = info
        if "energy" in info:
            self.window.energy_plot.add_point(info.get("iteration", info.get("step", 0)),
                                              info["energy"], draw=False)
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
            self.shown_texts.append(describe(info))
            self.window.jobs.show(self.shown_texts[-1], info.get("step", 0),
                                  info.get("total", 0))
        self.window.energy_plot.flush()
        if self._live_pending is None:
            return
        theta, beta = self._live_pending
        self._live_pending = None
        self.live_draws += 1
        self.window.scene.set_override("fit", theta, beta)

    def on_returned(self, res) -> None:
        """The result's bookkeeping; its draw in the next pass."""
        w, si = self.window, self.subject_index
        self._live_pending = None
        w.scene.clear_override("fit", draw=False)
        entry = w.session.subjects[si]
        entry.result, entry.beta = res, res.beta
        w.session.modified = True
        self.last_seconds = time.perf_counter() - self.started_time
        if w.dataset.current_subject() == si:
            w.dataset.show_fit_report(si)
        w.dataset.refresh()
        f = self.frame_index if w.current and w.current[0] == si else 0
        w.edits.edit(res.thetas[min(f, res.n_frames - 1)], res.beta, "fit")
        w.scene.cancel_scheduled_update()      # the edit's scheduled redraw: the draw is it
        self._then(lambda: self._draw_result(si, res.report))

    def _draw_result(self, si: int, r: dict) -> None:
        w = self.window
        if w.current is not None and w.current[0] == si:
            w.scene.frame_on_points(render=False)                # the draw below renders it
            w.dataset.select_frame(si, max(w.current[1], 0))    # draws (once)
        else:
            w.scene.update_now()
        warn = (r.get("warnings") or [None])[0]
        w.statusBar().showMessage(f"Fit {r.get('stopped', '')}: RMSE "
                                  f"{r.get('rmse_mm', float('nan')):.2f} mm"
                                  + (f"; warning: {warn['message']}" if warn else ""), 10000)

    def on_errored(self, message: str) -> None:
        self.window.scene.clear_override("fit", draw=False)
        super().on_errored(message)

    def on_aborted(self) -> None:
        """Cancelled before the fit had a pose (during the automatic initialisation)."""
        self.window.scene.clear_override("fit", draw=False)
        self.window.statusBar().showMessage("Fit cancelled", 10000)

    def on_finished(self) -> None:
        self.live_timer.stop()
        self._info = None
        self._then(self.end)                   # after the result's draw, if there is one

    def on_ended(self) -> None:
        scene = self.window.scene
        self.window.energy_plot.flush()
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
