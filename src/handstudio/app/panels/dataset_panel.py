"""The dataset panel: subjects (name, group, frames, fit error) and their frames as a tree.

It shows an app.session.Session and emits `frame_selected(subject, frame)` /
`subject_selected(subject)` (indices): a click here is one of the linked selection's
places (app.controllers.dataset), which loads and shows the frame. Its
"Fit all subjects..." button emits `fit_all_requested` (app.controllers.fit_all).
"""
from __future__ import annotations

from PySide6 import QtCore, QtWidgets

SUBJECT_ROLE = QtCore.Qt.UserRole
FRAME_ROLE = QtCore.Qt.UserRole + 1


class DatasetPanel(QtWidgets.QWidget):
    frame_selected = QtCore.Signal(int, int)
    subject_selected = QtCore.Signal(int)
    fit_all_requested = QtCore.Signal()

    def __init__(self, session, parent=None):
        super().__init__(parent)
        self.session = session
        layout = QtWidgets.QVBoxLayout(self)
        layout.setContentsMargins(4, 4, 4, 4)
        self.tree = QtWidgets.QTreeWidget()
        self.tree.setHeaderLabels(["Subject / frame", "Group", "Frames", "Fit RMSE"])
        # the name takes what the other columns leave (elided; the path is its tooltip), so
        # the fit RMSE shows at the dock's width (a fixed 190 px pushed it out of view)
        header = self.tree.header()
        header.setStretchLastSection(False)
        header.setMinimumSectionSize(40)
        header.setSectionResizeMode(0, QtWidgets.QHeaderView.Stretch)
        for col in (1, 2, 3):
            header.setSectionResizeMode(col, QtWidgets.QHeaderView.ResizeToContents)
        self.tree.setSelectionMode(QtWidgets.QAbstractItemView.SingleSelection)
        self.tree.currentItemChanged.connect(self._on_current)
        layout.addWidget(self.tree)
        self.hint = QtWidgets.QLabel("Open a recording or dataset folder (Ctrl+Shift+O), "
                                     "point clouds or depth images (Ctrl+O), or drop them here.")
        self.hint.setWordWrap(True)
        layout.addWidget(self.hint)
        self.fit_all_button = QtWidgets.QPushButton("Fit all subjects...")
        self.fit_all_button.setToolTip(
            "Personalise every subject with frames, each as a task on a Dask cluster (local "
            "worker processes or a scheduler), into a results folder; Cancel keeps what "
            "finished, and the same folder resumes the rest")
        self.fit_all_button.clicked.connect(self.fit_all_requested)
        layout.addWidget(self.fit_all_button)
        self._quiet = False
        self.refresh()

    def refresh(self, select=None) -> None:
        """Rebuild the tree from the session; select (subject, frame) if given."""
        cur = self.current() if select is None else select
        self._quiet = True
        try:
            self.tree.clear()
            for si, s in enumerate(self.session.subjects):
                rmse = ""
                if s.result is not None:
                    rmse = f"{s.result.report.get('rmse_mm', float('nan')):.2f} mm"
                item = QtWidgets.QTreeWidgetItem([s.name, s.group or "", str(len(s.frames)),
                                                  rmse])
                item.setData(0, SUBJECT_ROLE, si)
                item.setData(0, FRAME_ROLE, -1)
                if s.path:
                    item.setToolTip(0, s.path)
                for fi, ref in enumerate(s.frames):
                    child = QtWidgets.QTreeWidgetItem([ref.label])
                    child.setData(0, SUBJECT_ROLE, si)
                    child.setData(0, FRAME_ROLE, fi)
                    item.addChild(child)
                self.tree.addTopLevelItem(item)
            self.hint.setVisible(not self.session.subjects)
            self.fit_all_button.setVisible(bool(self.session.subjects))
        finally:
            self._quiet = False
        if cur is not None and cur[0] is not None:
            self.select(*cur, emit=select is not None)

    def set_running(self, running: bool) -> None:
        """A fit or a training runs: no second job from here."""
        self.fit_all_button.setEnabled(not running)

    def _item(self, subject: int, frame: int = -1):
        if not 0 <= subject < self.tree.topLevelItemCount():
            return None
        item = self.tree.topLevelItem(subject)
        if frame is not None and 0 <= frame < item.childCount():
            return item.child(frame)
        return item

    def select(self, subject, frame: int = -1, emit: bool = True) -> None:
        """Make (subject, frame) current (frame -1: the subject row; subject None: none)."""
        item = None if subject is None else self._item(subject, frame)
        if item is None:
            if subject is None:
                self._quiet = True
                try:
                    self.tree.setCurrentItem(None)
                    self.tree.clearSelection()
                finally:
                    self._quiet = False
            return
        self._quiet = not emit
        try:
            item.parent() and item.parent().setExpanded(True)
            self.tree.setCurrentItem(item)
        finally:
            self._quiet = False

    def current(self):
        """(subject index, frame index or -1), or None."""
        item = self.tree.currentItem()
        if item is None:
            return None
        return int(item.data(0, SUBJECT_ROLE)), int(item.data(0, FRAME_ROLE))

    def current_subject(self):
        cur = self.current()
        if cur is None:
            return 0 if self.session.subjects else None
        return cur[0]

    def _on_current(self, item, _previous) -> None:
        if self._quiet or item is None:
            return
        si, fi = int(item.data(0, SUBJECT_ROLE)), int(item.data(0, FRAME_ROLE))
        if fi >= 0:
            self.frame_selected.emit(si, fi)
        else:
            self.subject_selected.emit(si)
