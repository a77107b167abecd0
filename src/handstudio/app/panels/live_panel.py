"""Live input controls: pick a source, start/stop, capture frames, track the hand."""
from __future__ import annotations

from PySide6 import QtCore, QtWidgets

SOURCES = {"synthetic": "Synthetic live hand", "realsense": "RealSense camera",
           "replay": "Recording (folder, .bag, .db3; replay)...", "kinect2": "Kinect v2"}


class LivePanel(QtWidgets.QWidget):
    """Signals: start_requested(source key), stop_requested, capture_requested,
    track_toggled(bool), refresh_requested (list the RealSense cameras again)."""

    start_requested = QtCore.Signal(str)
    stop_requested = QtCore.Signal()
    capture_requested = QtCore.Signal()
    track_toggled = QtCore.Signal(bool)
    refresh_requested = QtCore.Signal()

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
        self.track_status = QtWidgets.QLabel("")
        self.track_status.setWordWrap(True)
        self.track_status.setToolTip("Frames shown, tracked and dropped per second (the "
                                     "tracker takes the newest frame whenever it is free), "
                                     "the current fit's RMSE, and when the hand was last "
                                     "(re-)initialised: the frame, why, and the frames "
                                     "until it was found again")
        self.device_combo = QtWidgets.QComboBox()
        self.device_combo.setToolTip("RealSense cameras the SDK sees (pyrealsense2)")
        self.refresh_button = QtWidgets.QPushButton("Refresh")
        self.refresh_button.setToolTip("List the connected RealSense cameras again")
        devices = QtWidgets.QHBoxLayout()
        devices.addWidget(self.device_combo, 1)
        devices.addWidget(self.refresh_button)
        self.record_edit = QtWidgets.QLineEdit()
        self.record_edit.setPlaceholderText("optional: a new .db3 (RealSense SDK) or folder")
        self.record_edit.setToolTip("Record the source while it runs: to a .db3 file in the "
                                    "RealSense SDK's format, or to a recording folder")
        buttons = QtWidgets.QHBoxLayout()
        for b in (self.start_button, self.stop_button, self.capture_button):
            buttons.addWidget(b)
        layout.addRow("Source", self.source_combo)
        layout.addRow("RealSense", devices)
        layout.addRow("Record to", self.record_edit)
        layout.addRow(buttons)
        layout.addRow(self.track_check)
        layout.addRow(self.status)
        layout.addRow(self.track_status)
        self.start_button.clicked.connect(
            lambda: self.start_requested.emit(self.source_combo.currentData()))
        self.stop_button.clicked.connect(self.stop_requested.emit)
        self.capture_button.clicked.connect(self.capture_requested.emit)
        self.track_check.toggled.connect(self.track_toggled)
        self.refresh_button.clicked.connect(self.refresh_requested.emit)
        self.set_devices([], "press Refresh to list cameras")
        self.set_running(False)

    def set_devices(self, devices: list, message: str | None = None) -> None:
        """RealSense cameras as list_devices() gives them; `message` when there are none."""
        self.device_combo.clear()
        for d in devices:
            self.device_combo.addItem(f"{d['name']}  {d['serial']}", d["serial"])
        if not devices:
            self.device_combo.addItem(message or "no RealSense camera connected", None)

    def selected_serial(self) -> str | None:
        """The serial of the RealSense camera picked (None: the first one)."""
        return self.device_combo.currentData()

    def record_path(self) -> str | None:
        """Where to record the source to ("Record to"), or None."""
        text = self.record_edit.text().strip()
        return text or None

    def tracking(self) -> bool:
        """Is "Track the hand" on?"""
        return self.track_check.isChecked()

    def set_status(self, text: str) -> None:
        self.status.setText(text)

    def set_track_status(self, text: str) -> None:
        """The tracking lines (rates, RMSE, the last re-initialisation); "" hides them."""
        self.track_status.setText(text)
        self.track_status.setVisible(bool(text))

    def select_source(self, key: str) -> None:
        self.source_combo.setCurrentIndex(self.source_combo.findData(key))

    def set_running(self, running: bool) -> None:
        self.start_button.setEnabled(not running)
        self.source_combo.setEnabled(not running)
        self.device_combo.setEnabled(not running)
        self.record_edit.setEnabled(not running)
        self.stop_button.setEnabled(running)
        self.capture_button.setEnabled(running)
