"""The subjects' shape space (the paper's Fig. 6 and beyond): every subject with a shape
beta as a marker, on the axes chosen (app.state.ScatterAxes):

    beta_i against beta_j     two components (1-based, as the paper's beta_1..beta_K)
    principal directions      the first two principal directions of the subjects' betas
    scatter matrix            every pair beta_i, beta_j (i < j) in a grid, for K <= 5

Marker size grows with beta_1 (the subject's size), colour by group in the order the
dataset lists them; the legend is a row of its own under the plot, never on the data.
Hovering a marker names the subject; clicking one emits `subject_clicked(subject index)`
(the window's linked selection: app.controllers.dataset), and the selected subject is
ringed (set_selected). The axes' choice is emitted as `axes_changed(ScatterAxes)` (the app
state keeps it, and a project saves it); `enlarge_toggled(bool)` asks for the whole window.
"""
from __future__ import annotations

import html

import numpy as np
import pyqtgraph as pg
from PySide6 import QtCore, QtWidgets

from handstudio.app.state import ScatterAxes

GROUP_COLORS = [(230, 90, 90), (90, 160, 240), (120, 210, 120), (240, 190, 70),
                (190, 120, 230), (90, 210, 210), (240, 140, 190), (180, 180, 180)]
BACKGROUND = (40, 42, 50)
PCA = "principal directions"
PAIR = "beta_i against beta_j"
MATRIX = "scatter matrix (K <= 5)"
MODES = {"pair": PAIR, "pca": PCA, "matrix": MATRIX}
MATRIX_MAX_K = 5
NO_GROUP = "no group"
NAMES_UP_TO = 15           # subjects named beside their markers (more: the hover names them)
AXIS_STYLE = {"color": "#dddddd", "font-size": "12pt"}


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


def group_colors(groups) -> dict:
    """{label: (r, g, b)} for the groups in the order they first appear (as the dataset
    lists its subjects); subjects without a group are NO_GROUP, grey."""
    out = {}
    for g in groups:
        label = NO_GROUP if g in (None, "") else str(g)
        if label not in out:
            out[label] = (150, 150, 150) if label == NO_GROUP else \
                GROUP_COLORS[sum(k != NO_GROUP for k in out) % len(GROUP_COLORS)]
    return out


class ScatterPanel(QtWidgets.QWidget):
    subject_clicked = QtCore.Signal(int)
    axes_changed = QtCore.Signal(object)          # app.state.ScatterAxes
    enlarge_toggled = QtCore.Signal(bool)

    def __init__(self, parent=None):
        super().__init__(parent)
        layout = QtWidgets.QVBoxLayout(self)
        layout.setContentsMargins(4, 4, 4, 4)
        row = QtWidgets.QHBoxLayout()
        self.mode_combo = QtWidgets.QComboBox()
        for key, label in MODES.items():
            self.mode_combo.addItem(label, key)
        self.x_spin = QtWidgets.QSpinBox()
        self.x_spin.setPrefix("x: beta_")
        self.y_spin = QtWidgets.QSpinBox()
        self.y_spin.setPrefix("y: beta_")
        self.enlarge_button = QtWidgets.QToolButton()
        self.enlarge_button.setText("Enlarge")
        self.enlarge_button.setCheckable(True)
        self.enlarge_button.setToolTip("Show the plot over the whole window (again: back "
                                       "into its dock)")
        row.addWidget(QtWidgets.QLabel("Axes"))
        for w in (self.mode_combo, self.x_spin, self.y_spin):
            row.addWidget(w)
        row.addStretch(1)
        row.addWidget(self.enlarge_button)
        layout.addLayout(row)
        self.graphics = pg.GraphicsLayoutWidget()
        self.graphics.setBackground(BACKGROUND)
        layout.addWidget(self.graphics, 1)
        self.legend = QtWidgets.QLabel()
        self.legend.setTextFormat(QtCore.Qt.RichText)
        self.legend.setWordWrap(True)
        layout.addWidget(self.legend)
        self.note = QtWidgets.QLabel()
        self.note.setWordWrap(True)
        self.note.setStyleSheet("color: gray")
        layout.addWidget(self.note)
        self.mode_combo.currentIndexChanged.connect(self._controls_changed)
        self.x_spin.valueChanged.connect(self._controls_changed)
        self.y_spin.valueChanged.connect(self._controls_changed)
        self.enlarge_button.toggled.connect(self.enlarge_toggled)
        self._items: list = []                # the ScatterPlotItems (one per group and cell)
        self._plots: list = []                # the PlotItems (one, or the matrix's cells)
        self.subjects: list = []
        self.names: list = []
        self.betas = np.zeros((0, 1))
        self.groups: list = []
        self._coords = np.zeros((0, 2))
        self._stale = False                   # data changed while hidden: drawn when shown
        self.selected = None
        self._axes = ScatterAxes()
        self._K = 1
        self._quiet = False
        self._sync_controls()
        self._redraw()

    # ---- drawn when seen ---------------------------------------------------------------
    # (a hidden panel, a tab behind another, is redrawn when it shows: a fit's end or a
    # Fit all subject would otherwise rebuild plots nobody sees, tens of ms each time)
    def _ensure(self) -> None:
        if self._stale:
            self._redraw()

    def _request(self) -> None:
        if self.isVisible() and not self.visibleRegion().isEmpty():
            self._redraw()
        else:
            self._stale = True

    def showEvent(self, event) -> None:
        super().showEvent(event)
        self._ensure()

    def shown(self) -> None:
        """Its dock came to the front (a tab behind another is not hidden, only covered)."""
        QtCore.QTimer.singleShot(0, self._ensure)

    @property
    def items(self) -> list:
        self._ensure()
        return self._items

    @property
    def plots(self) -> list:
        self._ensure()
        return self._plots

    @property
    def coords(self) -> np.ndarray:
        """(n, 2) the subjects' places in the (first) plot."""
        self._ensure()
        return self._coords

    # ---- data and choices --------------------------------------------------------------
    @property
    def plot(self):
        """The (first) plot: a PlotItem (its axes, labels and items)."""
        return self.plots[0] if self.plots else None

    def set_data(self, subjects, betas, groups, names=None) -> None:
        """subjects: their indices in the session; betas (n, K); groups: labels or None;
        names: the subjects' names (the hover)."""
        self.subjects = [int(s) for s in subjects]
        b = np.asarray(betas, float)
        n = len(self.subjects)
        self.betas = b.reshape(n, -1) if n else np.zeros((0, max(b.shape[-1] if b.ndim else 1, 1)))
        self.groups = list(groups)
        self.names = list(names) if names is not None else [f"subject {s + 1}"
                                                          for s in self.subjects]
        self._K = self.betas.shape[1] if n else max(self.betas.shape[1], 1)
        self._sync_controls()
        self._request()

    def set_axes(self, axes: ScatterAxes) -> None:
        """Show `axes` (a project's, or the state's) without emitting axes_changed."""
        if axes == self._axes:
            return
        self._axes = axes
        self._sync_controls()
        self._request()

    def axes(self):
        """(x, y) of the plot: component numbers (1-based), or PCA for both."""
        if self._axes.mode == "pca":
            return PCA, PCA
        return self.x_spin.value(), self.y_spin.value()

    def set_selected(self, subject) -> None:
        """Ring the subject (a session index) selected elsewhere (None: none)."""
        if subject != self.selected:
            self.selected = subject
            self._draw_selection()

    def set_enlarged(self, on: bool) -> None:
        blocked = self.enlarge_button.blockSignals(True)
        self.enlarge_button.setChecked(bool(on))
        self.enlarge_button.setText("Back to the dock" if on else "Enlarge")
        self.enlarge_button.blockSignals(blocked)

    def _sync_controls(self) -> None:
        """The combo and spins show self._axes, within 1..K."""
        self._quiet = True
        try:
            K = self._K
            self.mode_combo.setCurrentIndex(self.mode_combo.findData(self._axes.mode))
            for spin, v in ((self.x_spin, self._axes.x), (self.y_spin, self._axes.y)):
                spin.setRange(1, max(1, K))
                spin.setValue(min(max(v, 1), K))
            pair = self._axes.mode == "pair"
            self.x_spin.setEnabled(pair and K >= 2)
            self.y_spin.setEnabled(pair and K >= 2)
        finally:
            self._quiet = False

    def _controls_changed(self, *_a) -> None:
        if self._quiet:
            return
        mode = self.mode_combo.currentData()
        x, y = self.x_spin.value(), self.y_spin.value()
        if mode == "pair" and self._K >= 2 and x == y:     # the same axis twice: the next one
            y = x % self._K + 1
        self._axes = ScatterAxes(mode, x, y)
        self._sync_controls()
        self._request()
        self.axes_changed.emit(self._axes)

    # ---- drawing ----------------------------------------------------------------------
    def _new_plot(self, row: int, col: int, xlabel: str, ylabel: str):
        from PySide6 import QtGui

        p = self.graphics.addPlot(row=row, col=col)
        p.showGrid(x=True, y=True, alpha=0.25)
        font = QtGui.QFont()
        font.setPointSize(10)
        for side in ("bottom", "left"):     # beta is unitless: no "(x0.001)" rescaling
            ax = p.getAxis(side)
            ax.enableAutoSIPrefix(False)
            ax.setStyle(tickFont=font)
            ax.setTextPen("#cccccc")
        p.setLabel("bottom", xlabel, **AXIS_STYLE)
        p.setLabel("left", ylabel, **AXIS_STYLE)
        p.getAxis("left").setWidth(64)
        p.setMenuEnabled(False)
        self._plots.append(p)
        return p

    def _message(self, text: str) -> None:
        p = self._new_plot(0, 0, "", "")
        p.hideAxis("bottom")
        p.hideAxis("left")
        p.showGrid(x=False, y=False)
        t = pg.TextItem(text, color=(210, 210, 210), anchor=(0.5, 0.5))
        p.addItem(t)
        t.setPos(0, 0)
        p.setXRange(-1, 1)
        p.setYRange(-1, 1)

    def _redraw(self) -> None:
        self._stale = False
        self.graphics.clear()
        self._items, self._plots = [], []
        self._rings = []
        n, K, mode = len(self.subjects), self._K, self._axes.mode
        self.note.setText("")
        self._legend()
        if n == 0:
            self._coords = np.zeros((0, 2))
            self._message("No subject has a shape yet.\nFit subjects (Fit all subjects) or "
                          "train a model:\neach subject's beta shows here.")
            return
        if K < 2:
            self._coords = np.zeros((0, 2))
            self._message("This model has one shape coefficient (K = 1, beta_1: the size)."
                          "\nOpen or train a model with K >= 2 to compare shapes.")
            return
        if mode == "pca":
            if n < 2:
                self._coords = np.zeros((0, 2))
                self._message("Principal directions need two or more subjects.")
                return
            self._coords = principal_axes(self.betas)
            p = self._new_plot(0, 0, "principal direction 1 of beta",
                               "principal direction 2 of beta")
            self._scatter(p, self._coords)
            self.note.setText("Principal directions of the subjects' betas (centred).")
        elif mode == "matrix" and K <= MATRIX_MAX_K:
            self._coords = self.betas[:, [0, 1]]
            for j in range(1, K):
                for i in range(j):
                    p = self._new_plot(j - 1, i, f"beta_{i + 1}" if j == K - 1 else "",
                                       f"beta_{j + 1}" if i == 0 else "")
                    self._scatter(p, self.betas[:, [i, j]], names=False)
        else:
            if mode == "matrix":
                self.note.setText(f"A scatter matrix shows K <= {MATRIX_MAX_K} components "
                                  f"(this model has K = {K}): two of them instead.")
            i, j = self.x_spin.value() - 1, self.y_spin.value() - 1
            self._coords = self.betas[:, [i, j]]
            p = self._new_plot(0, 0, f"beta_{i + 1}", f"beta_{j + 1}")
            self._scatter(p, self._coords)
        self._draw_selection()

    def _sizes(self) -> np.ndarray:
        b1 = self.betas[:, 0]
        span = float(np.ptp(b1)) if len(b1) else 0.0
        if span < 1e-9:
            return np.full(len(b1), 13.0)
        return 8.0 + 14.0 * (b1 - b1.min()) / span

    def _scatter(self, plot, xy, names: bool = True) -> None:
        sizes = self._sizes()
        colors = group_colors(self.groups)
        labels = [NO_GROUP if g in (None, "") else str(g) for g in self.groups]
        for label, color in colors.items():
            idx = [k for k, g in enumerate(labels) if g == label]
            item = pg.ScatterPlotItem(
                x=xy[idx, 0], y=xy[idx, 1], size=sizes[idx],
                brush=pg.mkBrush(*color, 220), pen=pg.mkPen(255, 255, 255, 120),
                data=[self.subjects[k] for k in idx], hoverable=True, tip=self._tip,
                hoverPen=pg.mkPen(255, 255, 255, 255, width=2))
            item.sigClicked.connect(self._on_click)
            plot.addItem(item)
            self._items.append(item)
        if names and len(self.subjects) <= NAMES_UP_TO:
            mid = 0.5 * (float(xy[:, 0].min()) + float(xy[:, 0].max()))
            for k in self._nameable(xy):
                name = self.names[k]
                # to the right of its marker, or to the left in the plot's right half (so
                # no name runs out of the plot)
                anchor = (1.15, 1.1) if xy[k, 0] > mid else (-0.15, 1.1)
                t = pg.TextItem(name, color=(225, 225, 225), anchor=anchor)
                t.setPos(float(xy[k, 0]), float(xy[k, 1]))
                plot.addItem(t)
        ring = pg.ScatterPlotItem(size=30, symbol="o", pen=pg.mkPen(255, 255, 255, width=2.5),
                                  brush=None)
        ring.setZValue(-1)
        plot.addItem(ring)
        self._rings.append((ring, xy))
        pad = np.maximum(0.12 * np.ptp(xy, axis=0), 0.05)        # room for the names
        lo, hi = xy.min(0) - pad, xy.max(0) + pad
        plot.setXRange(lo[0], hi[0], padding=0)
        plot.setYRange(lo[1], hi[1], padding=0)

    def _nameable(self, xy) -> list:
        """The markers whose names fit beside them at the plot's size: greedily, the
        selected one first, each name where no name placed before is within a label's
        width and height (the others are named by the hover)."""
        span = np.maximum(np.ptp(xy, axis=0), 1e-12) * 1.24        # the plot's range, padded
        w_px = max(self.graphics.width() - 90, 100)
        h_px = max(self.graphics.height() - 60, 80)
        u = xy / span * np.array([w_px, h_px])                     # pixels, roughly
        order = sorted(range(len(xy)), key=lambda k: self.subjects[k] != self.selected)
        placed = []
        for k in order:
            if all(abs(u[k, 0] - u[j, 0]) > 110 or abs(u[k, 1] - u[j, 1]) > 20
                   for j in placed):
                placed.append(k)
        return placed

    def resizeEvent(self, event) -> None:
        super().resizeEvent(event)
        if self.subjects and self.isVisible() and not self.visibleRegion().isEmpty() and \
                not getattr(self, "_resize_pending", False):
            self._resize_pending = True          # the names that fit change with the size
            QtCore.QTimer.singleShot(0, self._redraw_after_resize)

    def _redraw_after_resize(self) -> None:
        self._resize_pending = False
        self._redraw()

    def _draw_selection(self) -> None:
        k = self.subjects.index(self.selected) if self.selected in self.subjects else None
        for ring, xy in getattr(self, "_rings", []):
            if k is None:
                ring.setData([], [])
            else:
                ring.setData([xy[k, 0]], [xy[k, 1]])

    def _legend(self) -> None:
        colors = group_colors(self.groups)
        if not self.subjects:
            self.legend.setText("")
            return
        parts = [f'<span style="color: rgb{c}">&#9679;</span>&nbsp;{html.escape(label)}'
                 for label, c in colors.items()]
        self.legend.setText("Groups: " + " &nbsp;&nbsp; ".join(parts)
                            + " &nbsp;&nbsp; <span style='color: gray'>marker size: "
                              "beta_1 (the hand's size); hover a marker for its name</span>")

    def _tip(self, x=0.0, y=0.0, data=None) -> str:
        try:
            k = self.subjects.index(int(data))
        except (TypeError, ValueError):
            return ""
        group = self.groups[k] if self.groups[k] not in (None, "") else NO_GROUP
        betas = ", ".join(f"{v:.3f}" for v in self.betas[k])
        return f"{self.names[k]} ({group})\nbeta = ({betas})"

    def _on_click(self, _item, points, _ev=None) -> None:
        if len(points):
            self.selected = int(points[0].data())
            self._draw_selection()
            self.subject_clicked.emit(self.selected)
