"""The basis explorer's small multiples (app.basis_view.BasisGrid): every component k of
the model as V_1 + t V_k and V_1 - t V_k (the basis panel's t), at the rest pose, placed
side by side across the view and coloured by |V_k| on one shared scale (the largest
offset of any component), each labelled. Drawn when the panel or the model changes and
the grid is on screen (refresh(), also when its dock is shown)."""
from __future__ import annotations

import numpy as np
from PySide6 import QtCore

from handstudio.app.scene import (HAND_VIEW_DIRECTION, HAND_VIEW_UP, LIVE_LEVEL,
                                  basis_scale_mm, limit_operator)

GAP = 0.25                 # the space between two hands, in hand widths


class BasisController(QtCore.QObject):
    """Draws `grid` from `state`'s model and `panel`'s t."""

    def __init__(self, state, *, panel, grid, parent=None):
        super().__init__(parent)
        self.state, self.panel, self.grid = state, panel, grid
        self.draws = 0
        self._pending = False
        panel.changed.connect(self.schedule)
        state.model_changed.connect(self.schedule)

    def schedule(self) -> None:
        if not self._pending:
            self._pending = True
            QtCore.QTimer.singleShot(0, self.refresh)

    def refresh(self, force: bool = False) -> bool:
        """Draw the grid (when it is on screen, or `force`); False: nothing drawn."""
        self._pending = False
        model = self.state.model
        if model.K < 2 or not (force or self.grid.isVisible()):
            return False
        from handstudio.engine.model.kinematics import pose_vertices

        operator, faces = limit_operator(model, LIVE_LEVEL + 1)
        theta = model.zero_pose()
        t = self.panel.t()
        d = np.asarray(HAND_VIEW_DIRECTION, float)
        d /= np.linalg.norm(d)
        up = np.asarray(HAND_VIEW_UP, float)
        up = up - d * (up @ d)
        up /= np.linalg.norm(up)
        right = np.cross(up, d)
        right /= np.linalg.norm(right)
        hands, labels = [], []
        rest = operator @ pose_vertices(model, theta, model.default_beta())
        width = float(np.ptp(rest @ right)) * (1.0 + GAP)
        height = float(np.ptp(rest @ up)) * (1.0 + GAP)
        # a wide view: each component's pair side by side in one row; else two rows
        wide = self.grid.width() > 1.6 * max(self.grid.height(), 1)
        cells = []
        for k in range(1, model.K):
            for n, sign in enumerate((1.0, -1.0)):
                col, row = (2 * (k - 1) + n, 0) if wide else (k - 1, n)
                cells.append((k, sign, col, row))
        posed = []
        for k, sign, col, row in cells:
            beta = model.default_beta()
            beta[k] = sign * t
            S = operator @ pose_vertices(model, theta, beta)
            S = S - S.mean(0) + col * width * right - row * height * up
            posed.append((k, sign, row, S))
        top = {}
        for _k, _s, row, S in posed:
            top[row] = max(top.get(row, -np.inf), float((S @ up).max()))
        for k, sign, row, S in posed:
            mag = operator @ (1000.0 * np.linalg.norm(model.V[k], axis=1))
            hands.append((S, mag))
            c = S.mean(0)
            labels.append((c + (top[row] - c @ up + 0.05 * height) * up,
                           f"V_1 {'+' if sign > 0 else '-'} {abs(t):.2f} V_{k + 1}"))
        self.grid.show_hands(hands, faces, (0.0, basis_scale_mm(model)), labels, d, HAND_VIEW_UP)
        self.draws += 1
        return True
