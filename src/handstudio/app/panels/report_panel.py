"""The evaluation report (a folder written by `handstudio eval --out REPORT`, see
engine.evaluate.protocol.save_evaluation and docs/evaluation.md) shown in the app: the table of test
RMSE/MAE vs K for ours and the PCA baseline, the claims, and the figures (Fig. 3, 4, 6, 7)."""
from __future__ import annotations

import json
from pathlib import Path

from PySide6 import QtCore, QtGui, QtWidgets

from handstudio.engine.core.errors import HandStudioError

FIGURE_FILES = (("error_vs_k", "fig3_error_vs_k.png", "Fig. 3: test error vs K"),
                ("threshold", "fig4_threshold.png", "Fig. 4: points under the error threshold"),
                ("noise", "fig4_noise.png", "Fig. 4 right: training noise"),
                ("beta_scatter", "fig6_beta_scatter.png", "Fig. 6: training subjects' beta"),
                ("offsets", "fig7_offsets.png", "Fig. 7: basis offsets"),
                ("error_vs_k_real", "fig3_error_vs_k_real.png",
                 "Fig. 3 on the real recordings: point-to-surface error vs K"))


def is_report_folder(path) -> bool:
    """Does `path` look like an evaluation report (a folder with report.json)?"""
    p = Path(path)
    return p.is_dir() and (p / "report.json").is_file()


def load_report(folder) -> dict:
    """report.json of a report folder, checked; HandStudioError naming the folder if bad."""
    folder = Path(folder)
    f = folder / "report.json"
    if not f.is_file():
        raise HandStudioError(f"{folder}: not an evaluation report (no report.json; write one "
                              f"with `handstudio eval DATASET --out {folder}`)")
    try:
        rep = json.loads(f.read_text())
    except (OSError, ValueError) as exc:
        raise HandStudioError(f"{f}: not readable JSON ({exc})") from None
    if not isinstance(rep, dict) or not isinstance(rep.get("components"), list) or \
            not isinstance(rep.get("ours"), dict):
        raise HandStudioError(f"{f}: not an evaluation report (no 'components'/'ours' table)")
    try:
        for K in rep["components"]:
            float(rep["ours"][str(K)]["rmse_mm"]), float(rep["ours"][str(K)]["mae_mm"])
    except (KeyError, TypeError, ValueError) as exc:
        raise HandStudioError(f"{f}: the 'ours' table misses K={exc}") from None
    return rep


def table_rows(rep: dict) -> list:
    """[(K, ours RMSE, ours MAE, baseline RMSE or None, baseline MAE or None)] in mm."""
    base = rep.get("baseline") or {}
    ks = sorted({int(k) for k in rep["ours"]} |
                {int(k) for k in base if k != "90%"})
    rows = []
    for K in ks:
        o, b = rep["ours"].get(str(K), {}), base.get(str(K), {})
        rows.append((K, o.get("rmse_mm"), o.get("mae_mm"), b.get("rmse_mm"), b.get("mae_mm")))
    return rows


class FitWidthImage(QtWidgets.QLabel):
    """A figure scaled down to the label's width (never up), keeping its aspect ratio; the
    panel's width decides, not the PNG's (full-size figures hid behind scroll bars)."""

    def __init__(self, pixmap: QtGui.QPixmap, parent=None):
        super().__init__(parent)
        self.full = pixmap
        self.setSizePolicy(QtWidgets.QSizePolicy.Ignored, QtWidgets.QSizePolicy.Fixed)
        self.setMinimumWidth(120)
        self._fit(max(self.width(), 120))

    def _fit(self, width: int) -> None:
        w = max(1, min(int(width), self.full.width()))
        if self.pixmap().isNull() or self.pixmap().width() != w:
            scaled = self.full.scaledToWidth(w, QtCore.Qt.SmoothTransformation)
            self.setPixmap(scaled)
            self.setFixedHeight(scaled.height())

    def resizeEvent(self, event) -> None:
        super().resizeEvent(event)
        self._fit(event.size().width())


class ReportPanel(QtWidgets.QWidget):
    """The shown report: a header, the error table, the claims and the figures."""

    COLUMNS = ("K", "ours RMSE (mm)", "ours MAE (mm)", "baseline RMSE (mm)", "baseline MAE (mm)")

    def __init__(self, parent=None):
        super().__init__(parent)
        layout = QtWidgets.QVBoxLayout(self)
        self.header = QtWidgets.QLabel("No evaluation report open (File > Open evaluation "
                                       "report...).")
        self.header.setWordWrap(True)
        self.header.setTextInteractionFlags(QtCore.Qt.TextSelectableByMouse)
        self.table = QtWidgets.QTableWidget(0, len(self.COLUMNS))
        self.table.setHorizontalHeaderLabels(list(self.COLUMNS))
        self.table.verticalHeader().setVisible(False)
        self.table.setEditTriggers(QtWidgets.QAbstractItemView.NoEditTriggers)
        self.table.horizontalHeader().setSectionResizeMode(QtWidgets.QHeaderView.ResizeToContents)
        self.claims = QtWidgets.QPlainTextEdit()
        self.claims.setReadOnly(True)
        self.claims.setMaximumHeight(140)
        self.figures_box = QtWidgets.QWidget()
        self.figures_layout = QtWidgets.QVBoxLayout(self.figures_box)
        scroll = QtWidgets.QScrollArea()
        scroll.setWidgetResizable(True)
        scroll.setWidget(self.figures_box)
        self.scroll = scroll
        layout.addWidget(self.header)
        layout.addWidget(self.table)
        layout.addWidget(QtWidgets.QLabel("Claims"))
        layout.addWidget(self.claims)
        layout.addWidget(scroll, 1)
        self.folder = None
        self.report = None
        self.figure_labels: dict = {}

    def set_report(self, folder, rep: dict) -> None:
        from handstudio.engine.evaluate.protocol import claims_text

        self.folder, self.report = Path(folder), rep
        ds = rep.get("dataset", {})
        split = rep.get("split", {})
        where = ds.get("path", "") if isinstance(ds, dict) else str(ds)
        self.header.setText(f"<b>{self.folder.name}</b>: dataset {where}; "
                            f"{len(split.get('train', []) or [])} training / "
                            f"{len(split.get('test', []) or [])} test subjects"
                            if isinstance(split, dict) else f"<b>{self.folder.name}</b>")
        real = rep.get("real")
        if isinstance(real, dict) and isinstance(real.get("subjects"), list):
            self.header.setText(self.header.text() + f"; {len(real['subjects'])} real "
                                f"recording subject(s) also tested (see the claims and the "
                                f"real-data figure)")
        rows = table_rows(rep)
        self.table.setRowCount(len(rows))
        for r, row in enumerate(rows):
            for c, v in enumerate(row):
                text = "" if v is None else (str(v) if c == 0 else f"{float(v):.2f}")
                item = QtWidgets.QTableWidgetItem(text)
                item.setTextAlignment(QtCore.Qt.AlignRight | QtCore.Qt.AlignVCenter)
                self.table.setItem(r, c, item)
        self.table.resizeRowsToContents()
        h = self.table.horizontalHeader().height() + 2 * self.table.frameWidth() + \
            sum(self.table.rowHeight(r) for r in range(len(rows)))
        h += self.table.horizontalScrollBar().sizeHint().height()   # columns wider than a dock
        self.table.setFixedHeight(h + 2)               # every row shows (not 1.5 of them)
        b90 = (rep.get("baseline") or {}).get("90%")
        try:
            lines = claims_text(rep) if rep.get("claims") else []
        except (KeyError, TypeError):
            lines = [str(c) for c in rep.get("claims", [])]
        if isinstance(b90, dict) and "K" in b90:
            lines.insert(0, f"baseline at 90% explained variance: K={b90['K']}")
        self.claims.setPlainText("\n".join(lines) if lines else "(no claims in this report)")
        while self.figures_layout.count():
            w = self.figures_layout.takeAt(0).widget()
            if w is not None:
                w.deleteLater()
        self.figure_labels = {}
        names = rep.get("figures", {}) if isinstance(rep.get("figures"), dict) else {}
        for key, default, title in FIGURE_FILES:
            f = self.folder / Path(names.get(key, default)).name     # no paths out of the folder
            if not f.is_file():
                continue
            pix = QtGui.QPixmap(str(f))
            if pix.isNull():
                continue
            cap = QtWidgets.QLabel(f"<b>{title}</b> ({f.name})")
            cap.setWordWrap(True)
            img = FitWidthImage(pix)
            self.figures_layout.addWidget(cap)
            self.figures_layout.addWidget(img)
            self.figure_labels[key] = img
        self.figures_layout.addStretch(1)
