"""Shape coefficients of every subject as a clickable scatter (the paper's Fig. 6).

Points: one per subject with a beta; axes: two chosen beta components or the first two
principal directions of the betas; marker size grows with beta_1 (the subject's size);
colour by group. Clicking a point emits `subject_clicked(subject index)`.
"""
from __future__ import annotations

import numpy as np
import pyqtgraph as pg
from PySide6 import QtCore, QtWidgets

GROUP_COLORS = [(230, 90, 90), (90, 160, 240), (120, 210, 120), (240, 190, 70),
                (190, 120, 230), (90, 210, 210), (240, 140, 190), (180, 180, 180)]
PCA = "principal directions"


def principal_axes(B: np.ndarray) -> np.ndarray:
    """(n, 2) coordinates of the rows of B (n, K) on their first two principal directions
    (centred; fewer than 2 directions give zeros)."""
    B = np.asarray(B, float)
    C = B - B.mean(0)
    out = np.zeros((len(B), 2))
    if len(B) >= 2 and np.any(C):
        _u, _s, vt = np.linalg.svd(C, full_matrices=False)
        n = min(2, vt.shape[0])
        out[:, :n] = C @ vt[:n].T
    return out


class ScatterPanel(QtWidgets.QWidget):
    subject_clicked = QtCore.Signal(int)

    def __init__(self, parent=None):
        super().__init__(parent)
        layout = QtWidgets.QVBoxLayout(self)
        layout.setContentsMargins(4, 4, 4, 4)
        row = QtWidgets.QHBoxLayout()
        self.mode_combo = QtWidgets.QComboBox()
        self.mode_combo.addItems([PCA, "two components"])
        self.x_spin = QtWidgets.QSpinBox()
        self.x_spin.setPrefix("x: beta_")
        self.y_spin = QtWidgets.QSpinBox()
        self.y_spin.setPrefix("y: beta_")
        for w in (self.mode_combo, self.x_spin, self.y_spin):
            row.addWidget(w)
        layout.addLayout(row)
        self.plot = pg.PlotWidget(background=(40, 42, 50))
        self.plot.showGrid(x=True, y=True, alpha=0.25)
        for side in ("bottom", "left"):     # beta is unitless: no "(x0.001)" rescaling
            self.plot.getAxis(side).enableAutoSIPrefix(False)
        self.plot.addLegend(offset=(10, 10))
        layout.addWidget(self.plot, 1)
        self.mode_combo.currentIndexChanged.connect(self._mode_changed)
        self.x_spin.valueChanged.connect(self._redraw)
        self.y_spin.valueChanged.connect(self._redraw)
        self.items: list = []
        self.subjects: list = []
        self.betas = np.zeros((0, 1))
        self.groups: list = []
        self.coords = np.zeros((0, 2))
        self.selected = None
        self._mode_changed()

    def _mode_changed(self, *_a) -> None:
        """The component spins apply only to "two components" (greyed out otherwise)."""
        on = self.mode_combo.currentText() != PCA
        self.x_spin.setEnabled(on)
        self.y_spin.setEnabled(on)
        self._redraw()

    def set_data(self, subjects, betas, groups) -> None:
        """subjects: their indices in the session; betas (n, K); groups: labels or None."""
        self.subjects = [int(s) for s in subjects]
        b = np.asarray(betas, float)
        self.betas = b.reshape(len(self.subjects), -1) if len(self.subjects) else np.zeros((0, 1))
        self.groups = list(groups)
        K = self.betas.shape[1] if len(self.betas) else 1
        for spin, v in ((self.x_spin, 2), (self.y_spin, 3)):
            blocked = spin.blockSignals(True)
            spin.setRange(1, max(1, K))
            spin.setValue(min(v, K))
            spin.blockSignals(blocked)
        self._redraw()

    def axes(self):
        if self.mode_combo.currentText() == PCA:
            return PCA, PCA
        return self.x_spin.value(), self.y_spin.value()

    def _redraw(self, *_a) -> None:
        self.plot.clear()
        self.items = []
        n = len(self.subjects)
        if n == 0:
            self.coords = np.zeros((0, 2))
            return
        if self.mode_combo.currentText() == PCA:
            self.coords = principal_axes(self.betas)
            self.plot.setLabel("bottom", "principal direction 1")
            self.plot.setLabel("left", "principal direction 2")
        else:
            i, j = self.x_spin.value() - 1, self.y_spin.value() - 1
            self.coords = self.betas[:, [i, j]]
            self.plot.setLabel("bottom", f"beta_{i + 1}")
            self.plot.setLabel("left", f"beta_{j + 1}")
        b1 = self.betas[:, 0]
        span = max(float(np.ptp(b1)), 1e-9)
        sizes = 8.0 + 14.0 * (b1 - b1.min()) / span
        labels = sorted({str(g) for g in self.groups})
        for gi, label in enumerate(labels):
            idx = [k for k, g in enumerate(self.groups) if str(g) == label]
            color = GROUP_COLORS[gi % len(GROUP_COLORS)]
            item = pg.ScatterPlotItem(
                x=self.coords[idx, 0], y=self.coords[idx, 1], size=sizes[idx],
                brush=pg.mkBrush(*color, 220), pen=pg.mkPen(255, 255, 255, 120),
                data=[self.subjects[k] for k in idx], name="no group" if label == "None" else label,
                hoverable=True, tip=None)
            item.sigClicked.connect(self._on_click)
            self.plot.addItem(item)
            self.items.append(item)

    def _on_click(self, _item, points, _ev=None) -> None:
        if len(points):
            self.selected = int(points[0].data())
            self.subject_clicked.emit(self.selected)
