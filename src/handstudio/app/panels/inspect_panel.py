"""Fit inspection: every fitted subject's and frame's errors in one sortable table, and the
residual histogram of the selection.

The table has a row per frame (or, with "Rows: subjects", per subject) of every fitted
subject: RMSE, MAE and the share of points within 5 mm (the point count in the name's
tooltip and the histogram's caption) (engine.fit.result.error_stats over
the frame's point-to-surface distances, as the fit's report). Clicking a column header
sorts by it; "Worst frame" selects the frame with the largest RMSE. Clicking a row emits
`frame_clicked(subject, frame)` (frame -1: the subject's row), the window's linked
selection; set_selected() marks the row of the selection made elsewhere and shows its
residuals in the histogram (points per 0.5 mm bin, the 5 mm mark drawn).
"""
from __future__ import annotations

import numpy as np
import pyqtgraph as pg
from PySide6 import QtCore, QtWidgets

COLUMNS = ("Subject", "Frame", "RMSE\nmm", "MAE\nmm", "< 5 mm\n%")
COLUMN_TIPS = ("", "", "root mean square point-to-surface distance (mm)",
               "mean point-to-surface distance (mm)", "share of points within 5 mm (%)")
SUBJECT_ROLE = QtCore.Qt.UserRole
FRAME_ROLE = QtCore.Qt.UserRole + 1
BIN_MM = 0.5
MARK_MM = 5.0


def frame_errors(result) -> list:
    """[(frame, points, rmse_mm, mae_mm, within_5mm)] of a FitResult's frames."""
    from handstudio.engine.fit.result import error_stats

    out = []
    for f, d in enumerate(result.distances):
        st = error_stats([d])
        out.append((f, st["n_points"], st["rmse_mm"], st["mae_mm"],
                    st.get("within_5mm", float("nan"))))
    return out


class _Number(QtWidgets.QTableWidgetItem):
    """A table cell that sorts by its number and shows it rounded."""

    def __init__(self, value, digits: int = 2):
        super().__init__(f"{value:.{digits}f}" if isinstance(value, float) else str(value))
        self.value = float(value)
        self.setTextAlignment(QtCore.Qt.AlignRight | QtCore.Qt.AlignVCenter)

    def __lt__(self, other):
        if isinstance(other, _Number):
            return self.value < other.value
        return super().__lt__(other)


class InspectPanel(QtWidgets.QWidget):
    frame_clicked = QtCore.Signal(int, int)
    enlarge_toggled = QtCore.Signal(bool)

    def __init__(self, parent=None):
        super().__init__(parent)
        layout = QtWidgets.QVBoxLayout(self)
        layout.setContentsMargins(4, 4, 4, 4)
        row = QtWidgets.QHBoxLayout()
        self.rows_combo = QtWidgets.QComboBox()
        self.rows_combo.addItem("Rows: frames", "frames")
        self.rows_combo.addItem("Rows: subjects", "subjects")
        self.worst_button = QtWidgets.QPushButton("Worst frame")
        self.worst_button.setToolTip("Select the frame with the largest RMSE")
        self.enlarge_button = QtWidgets.QToolButton()
        self.enlarge_button.setText("Enlarge")
        self.enlarge_button.setCheckable(True)
        self.enlarge_button.setToolTip("Show the table and histogram over the whole window")
        row.addWidget(self.rows_combo)
        row.addWidget(self.worst_button)
        row.addStretch(1)
        row.addWidget(self.enlarge_button)
        layout.addLayout(row)
        split = QtWidgets.QSplitter(QtCore.Qt.Vertical)
        self.table = QtWidgets.QTableWidget(0, len(COLUMNS))
        self.table.setHorizontalHeaderLabels(COLUMNS)
        for c, tip in enumerate(COLUMN_TIPS):
            if tip:
                self.table.horizontalHeaderItem(c).setToolTip(tip)
        self.table.verticalHeader().setVisible(False)
        self.table.setSelectionBehavior(QtWidgets.QAbstractItemView.SelectRows)
        self.table.setSelectionMode(QtWidgets.QAbstractItemView.SingleSelection)
        self.table.setEditTriggers(QtWidgets.QAbstractItemView.NoEditTriggers)
        self.table.setSortingEnabled(True)
        # every number column as wide as its header, the name takes the rest (elided, its
        # full text the tooltip), so the errors show at the dock's width
        header = self.table.horizontalHeader()
        header.setMinimumSectionSize(36)
        header.setSectionResizeMode(0, QtWidgets.QHeaderView.Stretch)
        for c in range(1, len(COLUMNS)):
            header.setSectionResizeMode(c, QtWidgets.QHeaderView.ResizeToContents)
        self.table.setHorizontalScrollBarPolicy(QtCore.Qt.ScrollBarAlwaysOff)
        self.table.setTextElideMode(QtCore.Qt.ElideMiddle)
        self.table.setWordWrap(False)
        split.addWidget(self.table)
        from PySide6 import QtGui

        self.histogram = pg.PlotWidget(background=(40, 42, 50))
        style = {"color": "#dddddd", "font-size": "12pt"}
        self.histogram.setLabel("bottom", "residual: point to surface (mm)", **style)
        self.histogram.setLabel("left", "points", **style)
        self.histogram.showGrid(x=True, y=True, alpha=0.25)
        font = QtGui.QFont()
        font.setPointSize(10)
        for side in ("bottom", "left"):
            ax = self.histogram.getAxis(side)
            ax.enableAutoSIPrefix(False)
            ax.setStyle(tickFont=font)
            ax.setTextPen("#cccccc")
        self.histogram.setMenuEnabled(False)
        split.addWidget(self.histogram)
        split.setSizes([300, 260])
        layout.addWidget(split, 1)
        self.caption = QtWidgets.QLabel("No fitted subject yet.")
        self.caption.setWordWrap(True)
        layout.addWidget(self.caption)
        self.rows_combo.currentIndexChanged.connect(self._fill)
        self.worst_button.clicked.connect(self.select_worst)
        self.table.itemSelectionChanged.connect(self._on_row)
        self.enlarge_button.toggled.connect(self.enlarge_toggled)
        self.subjects: list = []
        self.rows: list = []             # (subject, frame or -1, name, points, rmse, mae, w5)
        self.selected = None
        self._quiet = False
        self._errors: dict = {}          # id(result) -> (result, frame_errors(result))
        self._drawn = None               # what the histogram shows: (selection, id(result))

    def set_enlarged(self, on: bool) -> None:
        blocked = self.enlarge_button.blockSignals(True)
        self.enlarge_button.setChecked(bool(on))
        self.enlarge_button.setText("Back to the dock" if on else "Enlarge")
        self.enlarge_button.blockSignals(blocked)

    # ---- data --------------------------------------------------------------------------
    def set_subjects(self, subjects) -> None:
        """The session's subjects (app.session.SubjectEntry); the fitted ones are listed."""
        self.subjects = list(subjects)
        self._fill()

    def _frame_errors(self, result) -> list:
        """frame_errors(result), computed once per result."""
        hit = self._errors.get(id(result))
        if hit is None or hit[0] is not result:
            hit = self._errors[id(result)] = (result, frame_errors(result))
        return hit[1]

    def _fill(self, *_a) -> None:
        by_frame = self.rows_combo.currentData() == "frames"
        self.rows = []
        live = {id(s.result) for s in self.subjects if s.result is not None}
        self._errors = {k: v for k, v in self._errors.items() if k in live}
        for si, s in enumerate(self.subjects):
            if s.result is None:
                continue
            if by_frame:
                for f, n, rmse, mae, w5 in self._frame_errors(s.result):
                    self.rows.append((si, f, s.name, n, rmse, mae, w5))
            else:
                r = s.result.report
                self.rows.append((si, -1, s.name, int(r.get("n_points", 0)),
                                  float(r.get("rmse_mm", float("nan"))),
                                  float(r.get("mae_mm", float("nan"))),
                                  float(r.get("within_5mm", float("nan")))))
        self._quiet = True
        header = self.table.horizontalHeader()
        try:
            self.table.setSortingEnabled(False)
            # (a column sized to its contents re-measures at every cell set: sized once)
            for c in range(1, len(COLUMNS)):
                header.setSectionResizeMode(c, QtWidgets.QHeaderView.Interactive)
            self.table.setRowCount(len(self.rows))
            for k, (si, f, name, n, rmse, mae, w5) in enumerate(self.rows):
                label = QtWidgets.QTableWidgetItem(name)
                label.setToolTip(f"{name}: {n} points")
                cells = [label,
                         _Number(f + 1) if f >= 0 else QtWidgets.QTableWidgetItem("all"),
                         _Number(rmse), _Number(mae), _Number(100.0 * w5, 1)]
                for c, item in enumerate(cells):
                    item.setData(SUBJECT_ROLE, si)
                    item.setData(FRAME_ROLE, f)
                    self.table.setItem(k, c, item)
            self.table.setSortingEnabled(True)
        finally:
            for c in range(1, len(COLUMNS)):
                header.setSectionResizeMode(c, QtWidgets.QHeaderView.ResizeToContents)
            self._quiet = False
        self.worst_button.setEnabled(bool(self.rows))
        self._mark_selected()
        self._drawn = None                              # (a result may have changed)
        self._draw_histogram()

    # ---- selection ---------------------------------------------------------------------
    def set_selected(self, selection) -> None:
        """(subject, frame) selected elsewhere (None: nothing)."""
        self.selected = selection
        self._mark_selected()
        self._draw_histogram()

    def _row_of(self, selection):
        if selection is None:
            return None
        si, fi = selection
        best = None
        for r in range(self.table.rowCount()):
            item = self.table.item(r, 0)
            s, f = item.data(SUBJECT_ROLE), item.data(FRAME_ROLE)
            if s == si and (f == fi or f == -1):
                return r
            if s == si and best is None:
                best = r
        return best

    def _mark_selected(self) -> None:
        r = self._row_of(self.selected)
        self._quiet = True
        try:
            if r is None:
                self.table.clearSelection()
            else:
                self.table.selectRow(r)
                self.table.scrollToItem(self.table.item(r, 0))
        finally:
            self._quiet = False

    def _on_row(self) -> None:
        if self._quiet:
            return
        items = self.table.selectedItems()
        if items:
            self.frame_clicked.emit(int(items[0].data(SUBJECT_ROLE)),
                                    int(items[0].data(FRAME_ROLE)))

    def worst(self):
        """(subject, frame) of the largest RMSE among the frames, or None."""
        best = None
        for s in range(len(self.subjects)):
            res = self.subjects[s].result
            if res is None:
                continue
            for f, _n, rmse, _m, _w in self._frame_errors(res):
                if np.isfinite(rmse) and (best is None or rmse > best[0]):
                    best = (rmse, s, f)
        return None if best is None else (best[1], best[2])

    def select_worst(self) -> None:
        w = self.worst()
        if w is not None:
            self.frame_clicked.emit(*w)

    # ---- the histogram -----------------------------------------------------------------
    def showEvent(self, event) -> None:
        super().showEvent(event)
        self._draw_histogram()              # (not drawn while hidden)

    def shown(self) -> None:
        """Its dock came to the front (a tab behind another is not hidden, only covered)."""
        QtCore.QTimer.singleShot(0, self._draw_histogram)

    def _draw_histogram(self) -> None:
        sel = self.selected
        entry = self.subjects[sel[0]] if sel is not None and 0 <= sel[0] < len(self.subjects) \
            else None
        res = None if entry is None else entry.result
        key = (sel, id(res), len(self.rows))
        if key == self._drawn or not self.isVisible() or self.visibleRegion().isEmpty():
            return                          # drawn already, or drawn when shown
        self._drawn = key
        p = self.histogram
        p.clear()
        if res is None:
            self.caption.setText("Select a fitted subject (the table, the Dataset dock or the "
                                 "shape-space plot) for its residuals." if self.rows else
                                 "No fitted subject yet: Fit (Ctrl+Return) or Fit all "
                                 "subjects.")
            return
        fi = sel[1]
        frames = [fi] if 0 <= fi < res.n_frames else list(range(res.n_frames))
        d = 1000.0 * np.concatenate([np.asarray(res.distances[f], float).ravel()
                                     for f in frames]) if frames else np.zeros(0)
        if not len(d):
            self.caption.setText(f"{entry.name}: no points.")
            return
        top = max(MARK_MM * 2, float(np.percentile(d, 99.5)))
        edges = np.arange(0.0, top + BIN_MM, BIN_MM)
        counts, edges = np.histogram(np.clip(d, 0, edges[-1]), bins=edges)
        p.addItem(pg.BarGraphItem(x0=edges[:-1], x1=edges[1:], height=counts,
                                  brush=(120, 200, 255, 200), pen=pg.mkPen(40, 42, 50)))
        p.addItem(pg.InfiniteLine(MARK_MM, angle=90, pen=pg.mkPen((240, 190, 70), width=2,
                                                                   style=QtCore.Qt.DashLine)))
        p.setXRange(0, edges[-1], padding=0.02)
        p.setYRange(0, max(1, counts.max()) * 1.08, padding=0)
        rmse = float(np.sqrt(np.mean(d ** 2)))
        over = int(np.sum(d >= edges[-2]))
        where = f"frame {fi + 1}" if len(frames) == 1 and res.n_frames > 1 or \
            (len(frames) == 1 and fi >= 0) else f"{len(frames)} frames"
        self.caption.setText(f"{entry.name}, {where}: {len(d)} points, RMSE {rmse:.2f} mm, "
                             f"MAE {np.mean(d):.2f} mm, {100 * np.mean(d <= MARK_MM):.0f}% "
                             f"within {MARK_MM:.0f} mm (dashed line); the last bar holds "
                             f"the {over} points at {edges[-2]:.1f} mm or more.")
