"""Basis components (the paper's Fig. 7): choose k, show V_1 + t V_k coloured by |V_k|.

The panel holds the controls; the main window poses and draws (its surface operator maps
per-control-vertex magnitudes to the shown limit mesh).
"""
from __future__ import annotations

from PySide6 import QtCore, QtWidgets

T_RANGE = 3.0          # t in [-T_RANGE, T_RANGE] (units of the model's beta_k spread)


class BasisPanel(QtWidgets.QWidget):
    changed = QtCore.Signal()

    def __init__(self, parent=None):
        super().__init__(parent)
        layout = QtWidgets.QFormLayout(self)
        self.show_check = QtWidgets.QCheckBox("Show basis component")
        self.k_spin = QtWidgets.QSpinBox()
        self.k_spin.setPrefix("k = ")
        self.t_slider = QtWidgets.QSlider(QtCore.Qt.Horizontal)
        self.t_slider.setRange(-300, 300)
        self.t_label = QtWidgets.QLabel()
        self.info = QtWidgets.QLabel()
        self.info.setWordWrap(True)
        layout.addRow(self.show_check)
        layout.addRow("Component", self.k_spin)
        row = QtWidgets.QHBoxLayout()
        row.addWidget(self.t_slider, 1)
        row.addWidget(self.t_label)
        layout.addRow("t", row)
        layout.addRow(self.info)
        self.show_check.toggled.connect(self._emit)
        self.k_spin.valueChanged.connect(self._emit)
        self.t_slider.valueChanged.connect(self._emit)
        self.set_K(1)

    def set_K(self, K: int, scale: float = 1.0) -> None:
        """Components 2..K are offered (k = 1 is the mean shape V_1)."""
        self.K = int(K)
        self.scale = float(scale)
        blocked = [w.blockSignals(True) for w in (self.k_spin, self.show_check)]
        self.k_spin.setRange(2, max(2, self.K))
        if self.K < 2:
            self.show_check.setChecked(False)
        self.show_check.setEnabled(self.K >= 2)
        self.k_spin.setEnabled(self.K >= 2)
        self.t_slider.setEnabled(self.K >= 2)
        for w, b in zip((self.k_spin, self.show_check), blocked):
            w.blockSignals(b)
        self.info.setText("V_1 + t V_k on the limit surface, coloured by |V_k| per vertex."
                          if self.K >= 2 else
                          "This model has one shape component (K = 1): open a learned "
                          "model to see its basis.")
        self._update_label()

    def active(self) -> bool:
        return self.K >= 2 and self.show_check.isChecked()

    def k(self) -> int:
        """The component, 1-based as in the paper (V_k)."""
        return int(self.k_spin.value())

    def t(self) -> float:
        return self.t_slider.value() / 100.0 * self.scale

    def set_t(self, t: float) -> None:
        self.t_slider.setValue(int(round(t / self.scale * 100.0)))

    def _update_label(self) -> None:
        self.t_label.setText(f"{self.t():+.3f}")

    def _emit(self, *_a) -> None:
        self._update_label()
        self.changed.emit()
