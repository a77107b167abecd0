"""The pose and shape shown, as undoable edits.

The pose panel (app.panels.pose_panel) holds theta (D,) and beta (K,); every change a user
makes there, or a drag of a handle, a fit's result or an auto alignment, is one PoseEdit
on the pose edits' QUndoStack (consecutive moves of one slider merge while a drag lasts), and
isClean() of that stack is half of "unsaved changes" (app.controllers.files).
"""
from __future__ import annotations

import time

import numpy as np
from PySide6 import QtCore, QtGui

NO_MERGE = ("reset", "auto align", "fit", "select")


class PoseEdit(QtGui.QUndoCommand):
    """An undoable change of (theta, beta); consecutive moves of one slider merge while a
    drag lasts (or within MERGE_SECONDS), so one drag is one undo step."""

    MERGE_SECONDS = 0.8

    def __init__(self, edits: PoseEdits, old, new, key: str, text: str | None = None):
        super().__init__(text or (f"Change {key}" if key != "reset" else "Reset pose and shape"))
        self.edits, self.old, self.new, self.key = edits, old, new, key
        self.time = time.monotonic()
        self._first = True

    def id(self) -> int:
        return 1001

    def mergeWith(self, other) -> bool:
        if other.key != self.key or self.key in NO_MERGE:
            return False
        dragging = self.edits.dragging(self.key)
        if not dragging and other.time - self.time > self.MERGE_SECONDS:
            return False
        self.new, self.time = other.new, other.time
        if all(np.array_equal(a, b) for a, b in zip(self.old, self.new)):
            self.setObsolete(True)
        return True

    def redo(self) -> None:
        if self._first:           # the panel already shows the new state
            self._first = False
            return
        self.edits.apply(*self.new)

    def undo(self) -> None:
        self.edits.apply(*self.old)


class PoseEdits(QtCore.QObject):
    """The pose panel's edits: its user edits and edit() become PoseEdits on `undo_stack`;
    apply() sets a pose without recording one (undo, redo, selection). `applied` (callbacks
    without arguments) run after every pose set here; `drag_checks` (callbacks key -> bool)
    say whether a handle is being dragged (app.controllers.align)."""

    def __init__(self, panel, parent=None):
        super().__init__(parent)
        self.panel = panel
        self.undo_stack = QtGui.QUndoStack(self)
        self.applied: list = []
        self.drag_checks: list = []
        self._applying = False
        self._state = None
        panel.edited.connect(self._on_edited)

    def reset(self) -> None:
        """A new model: the stack's edits were of another model's DOFs."""
        self.undo_stack.clear()
        self._state = (self.panel.theta(), self.panel.beta())

    def _on_edited(self, key: str) -> None:
        if self._applying:
            return
        panel = self.panel
        new = (panel.theta(), panel.beta())
        old, self._state = self._state, new
        self.undo_stack.push(PoseEdit(self, old, new, key))

    def edit(self, theta, beta, key: str, text: str | None = None) -> None:
        """Set (theta, beta) as one undoable edit named `key` (handle drags merge); `text`
        is the undo menu's label (default "Change <key>")."""
        old = self._state
        self.apply(theta, beta)
        self.undo_stack.push(PoseEdit(self, old, self._state, key, text))

    def apply(self, theta, beta) -> None:
        """Set the panel to (theta, beta) without recording an edit (undo/redo)."""
        panel = self.panel
        self._applying = True
        try:
            panel.set_theta(theta)
            panel.set_beta(beta)
        finally:
            self._applying = False
        self._state = (panel.theta(), panel.beta())
        for callback in self.applied:
            callback()

    def dragging(self, key: str) -> bool:
        """Is the edit `key` being dragged right now (a slider or a handle)?"""
        return self.panel.is_dragging(key) or any(check(key) for check in self.drag_checks)
