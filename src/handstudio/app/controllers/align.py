"""Aligning the template to the points: automatically (engine.fit.auto_init on a worker),
by the move/rotate handle around the hand, and by dragging fingertips and joints
(app.handle_drags.FingerHandles). Each is one undoable pose edit, and each makes the pose the
fit's start (the fit panel's "Start the fit from this pose")."""
from __future__ import annotations

from PySide6 import QtCore

from handstudio.app import workers
from handstudio.app.handle_drags import FingerHandles, apply_rigid
from handstudio.app.controllers.jobs import JobController

ALIGNING = "Aligning the template to the points..."


class AlignController(JobController):
    """Auto align (a JobController, not exclusive: it runs beside a fit), the handle
    (`set_handle`) and the finger handles (`handles`). It uses the pose panel (`pose`),
    the fit panel (`fit_panel`: "start from this pose"), the pose edits, the scene and the
    3D view."""

    title = "Auto align"
    exclusive = False

    def __init__(self, state, jobs, warn, *, pose, fit_panel, edits, scene, view, parent=None):
        super().__init__(state, jobs, warn, parent)
        self.pose, self.fit_panel, self.edits = pose, fit_panel, edits
        self.scene, self.view = scene, view
        self.handles = FingerHandles(state, view, scene, pose, edits,
                                     on_pose_set=fit_panel.use_this_pose,
                                     say=state.status.say)
        scene.handles = self.handles
        edits.applied.append(self.pose_applied)
        edits.drag_checks.append(self.dragging)
        self.handle_on = False
        self._handle_drag = None             # (theta, beta) at the start of a handle drag
        self.aligned_count = 0

    # ---- auto align ----------------------------------------------------------------
    def make_worker(self):
        frame = self.state.frame
        if frame is None:
            self.warn("Nothing to align to", "Select a frame first.")
            return None
        from handstudio.engine.fit.auto_init import auto_initialize

        model, beta = self.state.model, self.pose.beta()
        return workers.CallWorker(
            lambda: auto_initialize(model, frame.points, frame.normals, beta))

    def on_started(self) -> None:
        self.fit_panel.set_align_enabled(False)
        self.status.set_background("align", ALIGNING)

    def on_returned(self, r) -> None:
        beta = self.pose.beta()
        beta[0] = r.beta[0]
        self.edits.edit(r.theta, beta, "auto align")
        self.fit_panel.use_this_pose()
        self.aligned_count += 1
        self.status.say(f"Auto aligned ({r.candidates} orientations tried)")

    def on_errored(self, message: str) -> None:
        self.status.say(f"Auto align failed: {message.splitlines()[0] if message else ''}")
        self.warn("Auto align failed", message)

    def on_ended(self) -> None:
        self.status.set_background("align", None)
        self.fit_panel.set_align_enabled(not self.jobs.busy)

    # ---- the move/rotate handle ----------------------------------------------------
    def set_handle(self, on: bool) -> None:
        self.handle_on = bool(on)
        if on:
            self.place_handle()
        else:
            self.view.hide_gizmo()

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
        if not self.handle_on or self.scene.closing:
            return
        if self.view.gizmo() is None:
            self.view.show_gizmo(self.scene.hand_bounds(), on_start=self._handle_start,
                                 on_move=self._handle_move, on_end=self._handle_end)
        else:
            self.view.move_gizmo(self.scene.hand_bounds())

    def _handle_start(self) -> None:
        self._handle_drag = (self.pose.theta(), self.pose.beta())

    def _handle_move(self, M) -> None:
        if self._handle_drag is None:
            return
        theta0, beta = self._handle_drag
        self.edits.edit(apply_rigid(theta0, M), beta, "handle")
        self.fit_panel.use_this_pose()
        self.scene.update_now()

    def _handle_end(self, M) -> None:
        self._handle_move(M)
        self._handle_drag = None
