"""Live input controls: pick a source, start/stop, capture frames, track the hand."""
from __future__ import annotations

from PySide6 import QtCore, QtWidgets

SOURCES = {"synthetic": "Synthetic live hand", "replay": "Recorded folder (replay)...",
           "kinect2": "Kinect v2"}


class LivePanel(QtWidgets.QWidget):
    """Signals: start_requested(source key), stop_requested, capture_requested,
    track_toggled(bool)."""

    start_requested = QtCore.Signal(str)
    stop_requested = QtCore.Signal()
    capture_requested = QtCore.Signal()
    track_toggled = QtCore.Signal(bool)

    def __init__(self, parent=None):
        super().__init__(parent)
        layout = QtWidgets.QFormLayout(self)
        self.source_combo = QtWidgets.QComboBox()
        for key, label in SOURCES.items():
            self.source_combo.addItem(label, key)
        self.start_button = QtWidgets.QPushButton("Start")
        self.stop_button = QtWidgets.QPushButton("Stop")
        self.capture_button = QtWidgets.QPushButton("Capture frame")
        self.capture_button.setToolTip("Add the current live frame to the current subject")
        self.track_check = QtWidgets.QCheckBox("Track the hand (pose per frame)")
        self.status = QtWidgets.QLabel("Stopped.")
        self.status.setWordWrap(True)
        buttons = QtWidgets.QHBoxLayout()
        for b in (self.start_button, self.stop_button, self.capture_button):
            buttons.addWidget(b)
        layout.addRow("Source", self.source_combo)
        layout.addRow(buttons)
        layout.addRow(self.track_check)
        layout.addRow(self.status)
        self.start_button.clicked.connect(
            lambda: self.start_requested.emit(self.source_combo.currentData()))
        self.stop_button.clicked.connect(self.stop_requested.emit)
        self.capture_button.clicked.connect(self.capture_requested.emit)
        self.track_check.toggled.connect(self.track_toggled)
        self.set_running(False)

    def tracking(self) -> bool:
        """Is "Track the hand" on?"""
        return self.track_check.isChecked()

    def set_status(self, text: str) -> None:
        self.status.setText(text)

    def select_source(self, key: str) -> None:
        self.source_combo.setCurrentIndex(self.source_combo.findData(key))

    def set_running(self, running: bool) -> None:
        self.start_button.setEnabled(not running)
        self.source_combo.setEnabled(not running)
        self.stop_button.setEnabled(running)
        self.capture_button.setEnabled(running)
