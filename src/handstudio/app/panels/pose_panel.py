"""Pose and shape sliders: global rotation/translation, one slider per joint DOF (limited to
the model's theta_min..theta_max), and K shape coefficients beta.

The panel only holds numbers; it emits `changed` whenever theta or beta moved (by the user
or by set_theta/set_beta/reset) and `edited(name)` only for a user's edit (a slider row's
name, or "reset"), which the window turns into undoable commands (app.controllers.pose).
Posing is left to the window (app.scene). Its display check boxes emit
control_mesh_toggled, skeleton_toggled and handles_toggled (bool).
"""
from __future__ import annotations

import math

import numpy as np
from PySide6 import QtCore, QtWidgets

from handstudio.app.panels import set_checked_quietly

ROTATION_LIMIT_DEG = 180.0
TRANSLATION_LIMIT_M = 2.0          # depth cameras see hands up to a few metres away
BETA1_RANGE = (0.7, 1.3)
BETA_SIGMAS = 3.0


class SliderRow(QtWidgets.QWidget):
    """A labelled horizontal slider over a float range [lo, hi] with a given step.

    Values are in internal units (rad, m, 1); `unit_scale` converts them for display
    (e.g. 180/pi for degrees, 1000 for mm). A value set by program (set_value: a fit, undo,
    auto alignment) is kept exactly - not rounded to the slider's step or clipped to its
    range - until the user moves the slider.
    """

    valueChanged = QtCore.Signal(float)

    def __init__(self, name: str, lo: float, hi: float, step: float, value: float = 0.0,
                 unit: str = "", unit_scale: float = 1.0, decimals: int = 1, parent=None):
        super().__init__(parent)
        self.name, self.lo, self.hi, self.step = name, float(lo), float(hi), float(step)
        self.unit, self.unit_scale, self.decimals = unit, unit_scale, decimals
        self._exact = None
        self.slider = QtWidgets.QSlider(QtCore.Qt.Horizontal)
        self.slider.setObjectName(name)
        self.slider.setRange(0, max(1, int(round((self.hi - self.lo) / self.step))))
        self.label = QtWidgets.QLabel(name)
        self.label.setMinimumWidth(150)
        self.value_label = QtWidgets.QLabel()
        self.value_label.setMinimumWidth(70)
        self.value_label.setAlignment(QtCore.Qt.AlignRight | QtCore.Qt.AlignVCenter)
        lo_s, hi_s = self._fmt(self.lo), self._fmt(self.hi)
        self.slider.setToolTip(f"{name}: {lo_s} .. {hi_s}")
        layout = QtWidgets.QHBoxLayout(self)
        layout.setContentsMargins(0, 0, 0, 0)
        layout.addWidget(self.label)
        layout.addWidget(self.slider, 1)
        layout.addWidget(self.value_label)
        self.set_value(value)
        self.slider.valueChanged.connect(self._on_slider)

    def _fmt(self, v: float) -> str:
        return f"{v * self.unit_scale:.{self.decimals}f}{self.unit}"

    def _to_int(self, v: float) -> int:
        return int(round((min(max(v, self.lo), self.hi) - self.lo) / self.step))

    def value(self) -> float:
        if self._exact is not None:
            return self._exact
        return min(self.lo + self.slider.value() * self.step, self.hi)

    def set_value(self, v: float) -> None:
        """Set (exactly) without emitting valueChanged."""
        blocked = self.slider.blockSignals(True)
        self.slider.setValue(self._to_int(float(v)))
        self.slider.blockSignals(blocked)
        self._exact = float(v)
        self.value_label.setText(self._fmt(self.value()))

    def _on_slider(self, _i: int) -> None:
        self._exact = None                      # the user moved it: the slider's value
        self.value_label.setText(self._fmt(self.value()))
        self.valueChanged.emit(self.value())


class PosePanel(QtWidgets.QWidget):
    """Sliders for theta (D,) and beta (K,) of a HandModel; emits `changed` on any move."""

    changed = QtCore.Signal()
    edited = QtCore.Signal(str)
    control_mesh_toggled = QtCore.Signal(bool)
    skeleton_toggled = QtCore.Signal(bool)
    handles_toggled = QtCore.Signal(bool)

    def __init__(self, model, parent=None):
        super().__init__(parent)
        self._layout = QtWidgets.QVBoxLayout(self)
        self._layout.setContentsMargins(4, 4, 4, 4)
        self.display_box = QtWidgets.QGroupBox("Display")
        dl = QtWidgets.QVBoxLayout(self.display_box)
        self.control_mesh_check = QtWidgets.QCheckBox("Control mesh")
        self.skeleton_check = QtWidgets.QCheckBox("Skeleton")
        self.handles_check = QtWidgets.QCheckBox("Finger handles: drag a tip or joint")
        self.handles_check.setToolTip(
            "Spheres on the fingertips (pink) and finger joints (blue): drag one and its "
            "finger bends to follow (inverse kinematics within the joint limits; the wrist "
            "and the global pose stay). One drag is one undo step.")
        dl.addWidget(self.control_mesh_check)
        dl.addWidget(self.skeleton_check)
        dl.addWidget(self.handles_check)
        self._layout.addWidget(self.display_box)
        self.reset_button = QtWidgets.QPushButton("Reset pose and shape")
        self.reset_button.clicked.connect(self.user_reset)
        self._layout.addWidget(self.reset_button)
        self.control_mesh_check.toggled.connect(self.control_mesh_toggled)
        self.skeleton_check.toggled.connect(self.skeleton_toggled)
        self.handles_check.toggled.connect(self.handles_toggled)
        self._boxes: list = []
        self.set_model(model)

    # ---- building ------------------------------------------------------------------
    def set_model(self, model) -> None:
        """(Re)build the sliders for `model`'s DOF table and K."""
        for box in self._boxes:
            self._layout.removeWidget(box)
            box.hide()
            box.setParent(None)
            box.deleteLater()
        self._boxes = []
        self.model = model
        self.theta_rows: list[SliderRow] = []
        self.beta_rows: list[SliderRow] = []
        deg = 180.0 / math.pi
        tmin, tmax = np.asarray(model.theta_min, float), np.asarray(model.theta_max, float)
        glob = QtWidgets.QGroupBox("Global pose")
        gl = QtWidgets.QVBoxLayout(glob)
        joints = QtWidgets.QGroupBox("Joint angles")
        jl = QtWidgets.QVBoxLayout(joints)
        for i, name in enumerate(model.dof_names):
            lo, hi = tmin[i], tmax[i]
            if i < 3:      # global rotation vector components
                lo = max(lo, -math.radians(ROTATION_LIMIT_DEG)) if np.isfinite(lo) else -math.pi
                hi = min(hi, math.radians(ROTATION_LIMIT_DEG)) if np.isfinite(hi) else math.pi
                row = SliderRow(name, lo, hi, math.radians(0.5), 0.0, "°", deg, 1)
                gl.addWidget(row)
            elif i < 6:    # global translation
                lo = max(lo, -TRANSLATION_LIMIT_M) if np.isfinite(lo) else -TRANSLATION_LIMIT_M
                hi = min(hi, TRANSLATION_LIMIT_M) if np.isfinite(hi) else TRANSLATION_LIMIT_M
                row = SliderRow(name, lo, hi, 0.001, 0.0, " mm", 1000.0, 0)
                gl.addWidget(row)
            else:          # joint DOF, limited to the model's anatomical range
                row = SliderRow(name, lo, hi, math.radians(0.5), min(max(0.0, lo), hi),
                                "°", deg, 1)
                jl.addWidget(row)
            row.valueChanged.connect(self._emit)
            row.valueChanged.connect(lambda _v, n=row.name: self.edited.emit(n))
            self.theta_rows.append(row)
        shape = QtWidgets.QGroupBox("Shape (beta)")
        sl = QtWidgets.QVBoxLayout(shape)
        sigma = np.asarray(model.meta.get("beta_std", np.ones(model.K)), float).ravel()
        if sigma.shape != (model.K,):
            sigma = np.ones(model.K)
        for k in range(model.K):
            if k == 0:
                lo, hi, value = BETA1_RANGE[0], BETA1_RANGE[1], 1.0
            else:
                lo, hi, value = -BETA_SIGMAS * sigma[k], BETA_SIGMAS * sigma[k], 0.0
            row = SliderRow(f"beta_{k + 1}", lo, hi, (hi - lo) / 600.0, value, "", 1.0, 3)
            row.valueChanged.connect(self._emit)
            row.valueChanged.connect(lambda _v, n=row.name: self.edited.emit(n))
            sl.addWidget(row)
            self.beta_rows.append(row)
        for box in (glob, joints, shape):
            self._layout.addWidget(box)
            self._boxes.append(box)

    def _emit(self, _v=None) -> None:
        self.changed.emit()

    # ---- values --------------------------------------------------------------------
    def theta(self) -> np.ndarray:
        """The pose vector (D,), in the model's units (rad, m)."""
        return np.array([r.value() for r in self.theta_rows])

    def beta(self) -> np.ndarray:
        """The shape coefficients (K,)."""
        return np.array([r.value() for r in self.beta_rows])

    def set_theta(self, theta) -> None:
        for r, v in zip(self.theta_rows, np.asarray(theta, float)):
            r.set_value(v)
        self.changed.emit()

    def set_beta(self, beta) -> None:
        for r, v in zip(self.beta_rows, np.asarray(beta, float)):
            r.set_value(v)
        self.changed.emit()

    def user_reset(self) -> None:
        """Reset as the user's edit (undoable: `edited("reset")`)."""
        self.reset()
        self.edited.emit("reset")

    def set_control_mesh(self, on: bool) -> None:
        set_checked_quietly(self.control_mesh_check, on)

    def set_skeleton(self, on: bool) -> None:
        set_checked_quietly(self.skeleton_check, on)

    def reset(self) -> None:
        """Zero pose (joints clipped into their range) and beta = (1, 0, ..., 0)."""
        for r in self.theta_rows:
            r.set_value(min(max(0.0, r.lo), r.hi))
        for k, r in enumerate(self.beta_rows):
            r.set_value(1.0 if k == 0 else 0.0)
        self.changed.emit()

    def row(self, name: str) -> SliderRow:
        """The slider row of a DOF name or beta_k."""
        for r in self.theta_rows + self.beta_rows:
            if r.name == name:
                return r
        raise KeyError(name)

    def is_dragging(self, name: str) -> bool:
        """Is the slider of `name` (a DOF or beta_k) being dragged right now?"""
        try:
            return self.row(name).slider.isSliderDown()
        except KeyError:
            return False
