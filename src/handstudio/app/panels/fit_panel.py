"""Fit controls (align, fit, cancel, what to show) and the live energy curve.

`FitPanel` holds buttons and check boxes only and says what was asked for by its signals;
the fit and align controllers run the work and read the choices (`choices()`,
`initial_poses`, `search_fingers`).
`EnergyPlot` is a pyqtgraph PlotWidget whose curve grows as the fit reports iterations.
"""
from __future__ import annotations

import numpy as np
import pyqtgraph as pg
from PySide6 import QtCore, QtWidgets

from handstudio.app.panels import set_checked_quietly
from handstudio.app.session import RESTORED_CHOICES, FitChoices
from handstudio.engine.fit.schedules import FIT_LABELS, WINDOW_FIT


class FitPanel(QtWidgets.QWidget):
    """Signals: fit_requested, cancel_requested, auto_align_requested (the buttons);
    handle_toggled, residuals_toggled, correspondences_toggled (bool; the check boxes)."""

    fit_requested = QtCore.Signal()
    cancel_requested = QtCore.Signal()
    auto_align_requested = QtCore.Signal()
    handle_toggled = QtCore.Signal(bool)
    residuals_toggled = QtCore.Signal(bool)
    correspondences_toggled = QtCore.Signal(bool)

    def __init__(self, parent=None):
        super().__init__(parent)
        layout = QtWidgets.QVBoxLayout(self)
        layout.setContentsMargins(4, 4, 4, 4)
        align = QtWidgets.QGroupBox("Align the template")
        al = QtWidgets.QVBoxLayout(align)
        self.gizmo_check = QtWidgets.QCheckBox("Move/rotate handle in the view")
        self.gizmo_check.setToolTip("A box around the hand: drag its centre sphere to move "
                                    "the hand, drag a face to rotate it (middle button "
                                    "moves too). Joint angles: the pose sliders.")
        self.auto_button = QtWidgets.QPushButton("Auto align on this frame")
        self.use_pose_check = QtWidgets.QCheckBox("Start the fit from this pose")
        self.use_pose_check.setToolTip("Use the pose and shape set here as the fit's initial "
                                       "pose on the frame shown; the subject's other frames "
                                       "start from automatic alignment unless 'for every "
                                       "frame' is ticked (without this: automatic alignment "
                                       "on every frame)")
        self.every_frame_check = QtWidgets.QCheckBox("Use this pose for every frame")
        self.every_frame_check.setToolTip(
            "Start every frame of the subject from this pose (a hand that hardly moves "
            "between frames; faster than aligning each frame)")
        self.every_frame_check.setEnabled(False)
        self.use_pose_check.toggled.connect(self.every_frame_check.setEnabled)
        self.search_check = QtWidgets.QCheckBox("Search the fingers from this pose")
        self.search_check.setToolTip(
            "Before the fit, keep this pose's placement and try finger articulations "
            "(presets, each finger curled and straightened) with short fits, ~0.25 s per "
            "frame; the pose set here is one of them. Use it when the fingers were not "
            "matched by hand.")
        self.search_check.setChecked(True)
        self.search_check.setEnabled(False)
        self.use_pose_check.toggled.connect(self.search_check.setEnabled)
        al.addWidget(self.gizmo_check)
        al.addWidget(self.auto_button)
        al.addWidget(self.use_pose_check)
        al.addWidget(self.every_frame_check)
        al.addWidget(self.search_check)
        layout.addWidget(align)

        fit = QtWidgets.QGroupBox("Fit the selected subject")
        fl = QtWidgets.QGridLayout(fit)
        self.schedule_combo = QtWidgets.QComboBox()
        for name in ("quick", "standard", "fast", "paper"):
            self.schedule_combo.addItem(FIT_LABELS[name], name)
        self.schedule_combo.setCurrentIndex(self.schedule_combo.findData(WINDOW_FIT))
        self.fit_button = QtWidgets.QPushButton("Fit")
        self.fit_button.setToolTip("Personalise: per-frame poses, the shape beta and every "
                                   "point's correspondence (on a worker thread)")
        self.cancel_button = QtWidgets.QPushButton("Cancel")
        self.cancel_button.setEnabled(False)
        # the combo on a row of its own, not sized by its longest item: with the label
        # beside it the panel was wider than its dock (Cancel and the report cut off)
        self.schedule_combo.setSizeAdjustPolicy(
            QtWidgets.QComboBox.AdjustToMinimumContentsLengthWithIcon)
        self.schedule_combo.setMinimumContentsLength(16)
        fl.addWidget(QtWidgets.QLabel("Schedule"), 0, 0, 1, 3)
        fl.addWidget(self.schedule_combo, 1, 0, 1, 3)
        fl.addWidget(self.fit_button, 2, 1)
        fl.addWidget(self.cancel_button, 2, 2)
        self.report_label = QtWidgets.QLabel("No fit yet.")
        self.report_label.setWordWrap(True)
        self.report_label.setTextInteractionFlags(QtCore.Qt.TextSelectableByMouse)
        fl.addWidget(self.report_label, 3, 0, 1, 3)
        layout.addWidget(fit)

        show = QtWidgets.QGroupBox("Inspect")
        sl = QtWidgets.QVBoxLayout(show)
        self.residuals_check = QtWidgets.QCheckBox("Residuals on the points (mm)")
        self.residuals_check.setChecked(True)
        self.correspondences_check = QtWidgets.QCheckBox("Correspondences (point -> surface)")
        sl.addWidget(self.residuals_check)
        sl.addWidget(self.correspondences_check)
        layout.addWidget(show)
        layout.addStretch(1)
        self.fit_button.clicked.connect(self.fit_requested)
        self.cancel_button.clicked.connect(self.cancel_requested)
        self.auto_button.clicked.connect(self.auto_align_requested)
        self.gizmo_check.toggled.connect(self.handle_toggled)
        self.residuals_check.toggled.connect(self.residuals_toggled)
        self.correspondences_check.toggled.connect(self.correspondences_toggled)
        self._choice_boxes = {"start_from_pose": self.use_pose_check,
                              "search_fingers": self.search_check,
                              "pose_every_frame": self.every_frame_check}

    def schedule(self) -> str:
        return self.schedule_combo.currentData()

    def choices(self) -> FitChoices:
        """What is chosen here (saved with a project)."""
        return FitChoices(self.schedule(), **{k: b.isChecked()
                                              for k, b in self._choice_boxes.items()})

    def restore_choices(self, choices: dict) -> None:
        """Set the choices a project saved (a dict of app.session.RESTORED_CHOICES)."""
        for key in RESTORED_CHOICES:
            if key in choices:
                self._choice_boxes[key].setChecked(bool(choices[key]))

    def reset_subject_choices(self) -> None:
        """Another subject is selected: the pose set by hand was for the one before, so
        the fit starts from the automatic alignment again."""
        self.use_pose_check.setChecked(False)
        self.every_frame_check.setChecked(False)

    def use_this_pose(self) -> None:
        """The pose was set by hand (a handle, auto align): the fit starts from it."""
        self.use_pose_check.setChecked(True)

    def set_handle(self, on: bool) -> None:
        set_checked_quietly(self.gizmo_check, on)

    def set_correspondences(self, on: bool) -> None:
        set_checked_quietly(self.correspondences_check, on)

    def set_report(self, text: str) -> None:
        """The report line of the selected subject's fit."""
        self.report_label.setText(text)

    def set_align_enabled(self, on: bool) -> None:
        self.auto_button.setEnabled(on)

    def search_fingers(self) -> bool:
        """Whether a fit from the pose set here searches the finger articulation first."""
        return self.use_pose_check.isChecked() and self.search_check.isChecked()

    def initial_poses(self, theta, n_frames: int, posed_frame: int):
        """The fit's `init` for a subject of n_frames: "auto" (the pose not used), the pose
        theta (D,) for every frame, or a list with theta on posed_frame and None elsewhere
        (those frames aligned automatically; engine.fit.subject.initial_poses)."""
        if not self.use_pose_check.isChecked():
            return "auto"
        if self.every_frame_check.isChecked() or n_frames <= 1:
            return theta
        posed = min(max(int(posed_frame), 0), n_frames - 1)
        return [theta if i == posed else None for i in range(n_frames)]

    def set_running(self, running: bool) -> None:
        self.fit_button.setEnabled(not running)
        self.auto_button.setEnabled(not running)
        self.cancel_button.setEnabled(running)


class _LogAxis(pg.AxisItem):
    """A log axis that labels only the 1, 2 and 5 multiples of each decade (the rest keep
    their grid line): all nine labels of a decade overlap in the Energy dock's height. A
    narrow range with fewer than two of those keeps every label."""

    def logTickStrings(self, values, scale, spacing):
        strings = super().logTickStrings(values, scale, spacing)
        out = []
        for v, text in zip(values, strings):
            mantissa = 10.0 ** (float(v) - np.floor(float(v) + 1e-9))
            keep = min(abs(mantissa - m) for m in (1.0, 2.0, 5.0, 10.0)) < 1e-3
            out.append(text if keep else "")
        return out if sum(bool(t) for t in out) >= 2 else strings


class EnergyPlot(pg.PlotWidget):
    """Energy per accepted LM iteration (log scale), one curve per fit.

    Points carry the energy they are of (`measure`: the robust kernel, or the fit's final
    step with the plain distance): where it changes the curve breaks and the new part is
    labelled, so that a jump between two energies of different definitions is not read as
    the fit getting worse.

    add_point(..., draw=False) only records the point; flush() then draws every recorded
    point at once. The main window flushes on its live-draw timer, so the plot repaints
    with the 3D view (one window composition per tick: with a QOpenGLWidget in the window
    every repaint of any widget recomposes the whole window, 20+ ms in software OpenGL).
    """

    def __init__(self, parent=None):
        super().__init__(parent, background=(40, 42, 50), axisItems={"left": _LogAxis("left")})
        self.setLabel("bottom", "iteration")
        self.setLabel("left", "energy")
        self.setLogMode(x=False, y=True)
        for side in ("bottom", "left"):     # the energy's own values, no "(x0.001)"
            self.getAxis(side).enableAutoSIPrefix(False)
        self.showGrid(x=True, y=True, alpha=0.25)
        self.curve = self.plot([], [], pen=pg.mkPen((120, 200, 255), width=2), symbol="o",
                               symbolSize=4, symbolBrush=(120, 200, 255))
        self.iterations: list = []
        self.energies: list = []
        self.measures: list = []        # what each point's energy is of (None: unnamed)
        self._labels: list = []         # the pg.TextItems naming the curve's parts
        self._drawn = 0
        self._titled = None
        self._title()

    EMPTY = "The energy of each accepted LM iteration of a Fit (Ctrl+Return) shows here"

    def _title(self) -> None:
        """A plot with no points says what it will show (not an empty log axis)."""
        empty = not self.energies
        if empty != self._titled:
            self._titled = empty
            self.setTitle(self.EMPTY if empty else None, color="#bbbbbb", size="10pt")
            for side in ("left", "bottom"):       # (an empty log axis shows stray labels)
                self.getPlotItem().showAxis(side, not empty)

    def clear_curve(self) -> None:
        self.iterations, self.energies, self.measures = [], [], []
        self._drawn = 0
        self.curve.setData([], [])
        self._clear_labels()
        self._title()

    def _clear_labels(self) -> None:
        for item in self._labels:
            self.removeItem(item)
        self._labels = []

    def add_point(self, iteration: int, energy: float, draw: bool = True,
                  measure: str | None = None) -> None:
        if not np.isfinite(energy) or energy <= 0:
            return
        self.iterations.append(int(iteration))
        self.energies.append(float(energy))
        self.measures.append(measure)
        if draw:
            self.flush()

    def parts(self) -> list:
        """[(measure, first index, end index)] of the recorded points, one per stretch of
        the same measure."""
        out = []
        for i, m in enumerate(self.measures):
            if out and out[-1][0] == m:
                out[-1] = (m, out[-1][1], i + 1)
            else:
                out.append((m, i, i + 1))
        return out

    def pending(self) -> bool:
        """Are there recorded points not drawn yet?"""
        return self._drawn != len(self.energies)

    def flush(self) -> None:
        """Draw the recorded points (if any are new)."""
        if self.pending():
            self._drawn = len(self.energies)
            parts = self.parts()
            x, y = [], []
            for k, (_, a, b) in enumerate(parts):
                if k:                           # a gap: the parts are not joined
                    x.append(np.nan)
                    y.append(np.nan)
                x += self.iterations[a:b]
                y += self.energies[a:b]
            self.curve.setData(np.array(x, float), np.array(y, float), connect="finite")
            self._clear_labels()
            if len(parts) > 1:
                lowest = min(self.energies)
                for m, _, b in parts:
                    if m:
                        # left of the part's last point, where a falling curve is not:
                        # below it, or above it for the lowest part (the plot's bottom
                        # edge would cut it); the view of a log axis holds log10 values
                        below = self.energies[b - 1] > lowest
                        label = pg.TextItem(m, color=(200, 200, 200),
                                            anchor=(1, 0) if below else (1, 1))
                        self.addItem(label)
                        label.setPos(self.iterations[b - 1], np.log10(self.energies[b - 1]))
                        self._labels.append(label)
            self._title()
