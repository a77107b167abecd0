"""The basis explorer's controls (the paper's Fig. 7 and beyond): each component k shown
as V_1 + t V_k coloured by |V_k| on one shared scale, side by side as small multiples
(app.basis_view.BasisGrid, placed here by the window: set_grid) or one at a time in the 3D
view ("Show component k in the 3D view"), with the t slider driving both.

The panel holds the controls; app.controllers.basis poses the small multiples and
app.scene the 3D view (its surface operator maps per-control-vertex magnitudes to the
shown limit mesh; the points are hidden while a component is shown).
"""
from __future__ import annotations

from PySide6 import QtCore, QtWidgets

T_RANGE = 3.0          # t in [-T_RANGE, T_RANGE] (units of the model's beta_k spread)


class BasisPanel(QtWidgets.QWidget):
    changed = QtCore.Signal()
    enlarge_toggled = QtCore.Signal(bool)

    def __init__(self, parent=None):
        super().__init__(parent)
        layout = QtWidgets.QVBoxLayout(self)
        layout.setContentsMargins(4, 4, 4, 4)
        top = QtWidgets.QHBoxLayout()
        self.show_check = QtWidgets.QCheckBox("Show component k in the 3D view")
        self.enlarge_button = QtWidgets.QToolButton()
        self.enlarge_button.setText("Enlarge")
        self.enlarge_button.setCheckable(True)
        self.enlarge_button.setToolTip("Show the small multiples over the whole window")
        top.addWidget(self.show_check)
        top.addStretch(1)
        top.addWidget(self.enlarge_button)
        self.k_spin = QtWidgets.QSpinBox()
        self.k_spin.setPrefix("k = ")
        self.k_spin.setToolTip("The component shown in the 3D view (with the box above)")
        self.t_slider = QtWidgets.QSlider(QtCore.Qt.Horizontal)
        self.t_slider.setRange(-300, 300)
        self.t_slider.setValue(150)
        self.t_label = QtWidgets.QLabel()
        self.t_label.setMinimumWidth(60)
        self.info = QtWidgets.QLabel()
        self.info.setWordWrap(True)
        layout.addLayout(top)
        self.k_spin.setMaximumWidth(90)
        row = QtWidgets.QHBoxLayout()
        row.addWidget(QtWidgets.QLabel("k"))
        row.addWidget(self.k_spin)
        row.addSpacing(12)
        row.addWidget(QtWidgets.QLabel("t"))
        row.addWidget(self.t_slider, 1)
        row.addWidget(self.t_label)
        layout.addLayout(row)
        layout.addWidget(self.info)
        self.grid_box = QtWidgets.QVBoxLayout()
        layout.addLayout(self.grid_box, 1)
        self.show_check.toggled.connect(self._emit)
        self.k_spin.valueChanged.connect(self._emit)
        self.t_slider.valueChanged.connect(self._emit)
        self.enlarge_button.toggled.connect(self.enlarge_toggled)
        self.grid = None
        self.set_K(1)

    def set_grid(self, widget) -> None:
        """The small multiples' view (made by the window: it is a VTK view)."""
        self.grid = widget
        self.grid_box.addWidget(widget, 1)

    def set_model(self, model, scale: float = 1.0) -> None:
        self.set_K(model.K, scale)

    def set_K(self, K: int, scale: float = 1.0) -> None:
        """Components 2..K are offered (k = 1 is the mean shape V_1)."""
        self.K = int(K)
        self.scale = float(scale)
        blocked = [w.blockSignals(True) for w in (self.k_spin, self.show_check)]
        self.k_spin.setRange(2, max(2, self.K))
        if self.K < 2:
            self.show_check.setChecked(False)
        for w in (self.show_check, self.k_spin, self.t_slider):
            w.setEnabled(self.K >= 2)
        for w, b in zip((self.k_spin, self.show_check), blocked):
            w.blockSignals(b)
        self.info.setText(
            "Each component k as V_1 + t V_k and V_1 - t V_k, coloured by its offset |V_k| "
            "per vertex, all on one scale; t in units of the subjects' beta_k spread."
            if self.K >= 2 else
            "This model has one shape component (K = 1): open or train a learned model to "
            "see its basis.")
        if self.grid is not None:
            self.grid.setVisible(self.K >= 2)
        self._update_label()

    def active(self) -> bool:
        """Is a component shown in the 3D view (instead of the subject)?"""
        return self.K >= 2 and self.show_check.isChecked()

    def k(self) -> int:
        """The component, 1-based as in the paper (V_k)."""
        return int(self.k_spin.value())

    def t(self) -> float:
        return self.t_slider.value() / 100.0 * self.scale

    def set_t(self, t: float) -> None:
        self.t_slider.setValue(int(round(t / self.scale * 100.0)))

    def set_enlarged(self, on: bool) -> None:
        blocked = self.enlarge_button.blockSignals(True)
        self.enlarge_button.setChecked(bool(on))
        self.enlarge_button.setText("Back to the dock" if on else "Enlarge")
        self.enlarge_button.blockSignals(blocked)

    def _update_label(self) -> None:
        self.t_label.setText(f"{self.t():+.3f}")

    def _emit(self, *_a) -> None:
        self._update_label()
        self.changed.emit()
