"""Aligning the template to the points: automatically (engine.fit.auto_init on a worker),
by the move/rotate handle around the hand, and by dragging fingertips and joints
(app.align.FingerHandles). Each is one undoable pose edit, and each makes the pose the
fit's start (the fit panel's "Start the fit from this pose")."""
from __future__ import annotations

from PySide6 import QtCore

from handstudio.app import workers
from handstudio.app.align import FingerHandles, apply_rigid
from handstudio.app.controllers.jobs import JobController


class AlignController(JobController):
    """Auto align (a JobController, not exclusive: it runs beside a fit), the handle
    (`set_handle`) and the finger handles (`handles`)."""

    title = "Auto align"
    exclusive = False

    def __init__(self, window):
        super().__init__(window)
        self.handles = FingerHandles(window)
        self.handle_on = False
        self._handle_drag = None             # (theta, beta) at the start of a handle drag
        self.aligned_count = 0

    # ---- auto align ----------------------------------------------------------------
    def make_worker(self):
        w = self.window
        if w.frame is None:
            w.warn("Nothing to align to", "Select a frame first.")
            return None
        from handstudio.engine.fit.auto_init import auto_initialize

        frame, model, beta = w.frame, w.model, w.panel.beta()
        return workers.CallWorker(
            lambda: auto_initialize(model, frame.points, frame.normals, beta))

    def on_started(self) -> None:
        self.window.fit_panel.set_align_enabled(False)
        self.window.statusBar().showMessage("Aligning the template to the points...")

    def on_returned(self, r) -> None:
        w = self.window
        beta = w.panel.beta()
        beta[0] = r.beta[0]
        w.edits.edit(r.theta, beta, "auto align")
        w.fit_panel.use_this_pose()
        self.aligned_count += 1
        w.statusBar().showMessage(f"Auto aligned ({r.candidates} orientations tried)", 5000)

    def on_ended(self) -> None:
        self.window.fit_panel.set_align_enabled(not self.window.jobs.busy)

    # ---- the move/rotate handle ----------------------------------------------------
    def set_handle(self, on: bool) -> None:
        self.handle_on = bool(on)
        if on:
            self.place_handle()
        else:
            self.window.view.hide_gizmo()

    def dragging(self, key: str) -> bool:
        """Is the edit `key` a handle being dragged right now?"""
        if key == "handle":
            return self._handle_drag is not None
        return self.handles.is_dragging(key)          # a fingertip / joint handle

    def pose_applied(self) -> None:
        """The pose changed (not by the handle): the handle follows, in the next pass."""
        if self.handle_on and self._handle_drag is None:
            QtCore.QTimer.singleShot(0, self.place_handle)

    def place_handle(self) -> None:
        w = self.window
        if not self.handle_on or w.scene.closing:
            return
        if w.view.gizmo() is None:
            w.view.show_gizmo(w.scene.hand_bounds(), on_start=self._handle_start,
                              on_move=self._handle_move, on_end=self._handle_end)
        else:
            w.view.move_gizmo(w.scene.hand_bounds())

    def _handle_start(self) -> None:
        self._handle_drag = (self.window.panel.theta(), self.window.panel.beta())

    def _handle_move(self, M) -> None:
        if self._handle_drag is None:
            return
        theta0, beta = self._handle_drag
        w = self.window
        w.edits.edit(apply_rigid(theta0, M), beta, "handle")
        w.fit_panel.use_this_pose()
        w.scene.update_now()

    def _handle_end(self, M) -> None:
        self._handle_move(M)
        self._handle_drag = None
