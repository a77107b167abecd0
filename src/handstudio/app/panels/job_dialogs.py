"""The dialogs that start a dataset job: Fit all subjects (a results folder, where to run)
and Train model on dataset (K, the schedule, where to run, the model file and its
checkpoint); and the window's small dialogs: `choose` (a question with named answers:
add or replace), the job log (`LogDialog`) and the keyboard shortcuts (`ShortcutsDialog`).

`ClusterBox` is the one "where to run" choice both show (app.session.ClusterChoice): the
threads of this machine (training only), a local Dask cluster of N worker processes, or a
Dask scheduler's address. The dialogs hold widgets only; the controllers read `choice()`,
`folder()` and `values()` after exec() and keep the choice (app.settings).
"""
from __future__ import annotations

from pathlib import Path

from PySide6 import QtWidgets

from handstudio.app.session import ClusterChoice
from handstudio.engine.core.errors import HandStudioError


class ClusterBox(QtWidgets.QGroupBox):
    """Where the job runs: radio buttons, the local workers' spin box, the address."""

    def __init__(self, choice: ClusterChoice, threads: bool, parent=None):
        super().__init__("Run on", parent)
        grid = QtWidgets.QGridLayout(self)
        self.buttons = {}
        if threads:
            self.buttons["threads"] = QtWidgets.QRadioButton("This machine's threads (one process)")
            grid.addWidget(self.buttons["threads"], 0, 0, 1, 2)
        self.buttons["local"] = QtWidgets.QRadioButton("A local Dask cluster of")
        self.workers_spin = QtWidgets.QSpinBox()
        self.workers_spin.setRange(1, 1024)
        self.workers_spin.setSuffix(" worker processes")
        self.workers_spin.setToolTip("One thread each; about one per CPU core")
        grid.addWidget(self.buttons["local"], 1, 0)
        grid.addWidget(self.workers_spin, 1, 1)
        self.buttons["scheduler"] = QtWidgets.QRadioButton("The Dask scheduler at")
        self.address_edit = QtWidgets.QLineEdit()
        self.address_edit.setPlaceholderText("tcp://host:8786")
        self.address_edit.setToolTip("A running scheduler (dask scheduler); its workers need "
                                     "HandStudio installed, not the data (docs/cluster.md)")
        grid.addWidget(self.buttons["scheduler"], 2, 0)
        grid.addWidget(self.address_edit, 2, 1)
        for b in self.buttons.values():
            b.toggled.connect(self._enable)
        self.set_choice(choice)

    def set_choice(self, choice: ClusterChoice) -> None:
        mode = choice.mode if choice.mode in self.buttons else "local"
        self.buttons[mode].setChecked(True)
        self.workers_spin.setValue(int(choice.workers))
        self.address_edit.setText(choice.address)
        self._enable()

    def _enable(self, *_):
        self.workers_spin.setEnabled(self.buttons["local"].isChecked())
        self.address_edit.setEnabled(self.buttons["scheduler"].isChecked())

    def mode(self) -> str:
        return next(m for m, b in self.buttons.items() if b.isChecked())

    def choice(self) -> ClusterChoice:
        """The choice made (HandStudioError: a scheduler without an address)."""
        return ClusterChoice(self.mode(), self.workers_spin.value(),
                             self.address_edit.text().strip())


class _JobDialog(QtWidgets.QDialog):
    """OK checks the choice first (a message in the dialog, which stays open)."""

    def __init__(self, title: str, parent=None):
        super().__init__(parent)
        self.setWindowTitle(title)
        self.form = QtWidgets.QFormLayout()
        self.error = QtWidgets.QLabel()
        self.error.setStyleSheet("color: #b00020")
        self.error.setWordWrap(True)
        self.error.setVisible(False)
        self.button_box = QtWidgets.QDialogButtonBox(QtWidgets.QDialogButtonBox.Ok
                                                     | QtWidgets.QDialogButtonBox.Cancel)
        self.button_box.accepted.connect(self.accept)
        self.button_box.rejected.connect(self.reject)
        layout = QtWidgets.QVBoxLayout(self)
        layout.addLayout(self.form)

    def finish_layout(self, *widgets) -> None:
        for w in widgets:
            self.layout().addWidget(w)
        self.layout().addWidget(self.error)
        self.layout().addWidget(self.button_box)

    def check(self) -> None:
        """Raise HandStudioError for a choice that cannot start."""

    def accept(self) -> None:
        try:
            self.check()
        except HandStudioError as exc:
            self.error.setText(str(exc))
            self.error.setVisible(True)
            return
        super().accept()


class FitAllDialog(_JobDialog):
    """Fit all subjects: the results folder (Browse... opens a QFileDialog) and where to
    run. `n_subjects` and `schedule_label` say what will be fitted."""

    def __init__(self, choice: ClusterChoice, folder: str, n_subjects: int,
                 schedule_label: str, parent=None):
        super().__init__("Fit all subjects", parent)
        intro = QtWidgets.QLabel(
            f"Fit each of the {n_subjects} subject{'s' if n_subjects != 1 else ''} with "
            f"frames, each from the automatic alignment, with the schedule {schedule_label}, "
            f"as a Dask task. Each result is written to the results folder as it finishes, "
            f"with summary.json and summary.csv; a folder with results of the same "
            f"settings resumes (its finished subjects are not fitted again).")
        intro.setWordWrap(True)
        self.form.addRow(intro)
        self.folder_edit = QtWidgets.QLineEdit(folder)
        self.folder_edit.setPlaceholderText("a folder of its own (made if missing)")
        browse = QtWidgets.QPushButton("Browse...")
        browse.clicked.connect(self.browse)
        row = QtWidgets.QHBoxLayout()
        row.addWidget(self.folder_edit, 1)
        row.addWidget(browse)
        self.form.addRow("Results folder:", row)
        self.cluster = ClusterBox(choice, threads=False)
        self.finish_layout(self.cluster)
        self.resize(560, self.sizeHint().height())

    def browse(self) -> None:
        path = QtWidgets.QFileDialog.getExistingDirectory(self, "Results folder",
                                                          self.folder_edit.text())
        if path:
            self.folder_edit.setText(path)

    def folder(self) -> str:
        return self.folder_edit.text().strip()

    def set_values(self, folder=None, choice=None) -> None:
        if folder is not None:
            self.folder_edit.setText(str(folder))
        if choice is not None:
            self.cluster.set_choice(choice)

    def choice(self) -> ClusterChoice:
        return self.cluster.choice()

    def check(self) -> None:
        if not self.folder():
            raise HandStudioError("choose a results folder")
        if Path(self.folder()).exists() and not Path(self.folder()).is_dir():
            raise HandStudioError(f"{self.folder()}: is a file; choose a folder")
        self.choice()


def _file_row(edit: QtWidgets.QLineEdit, browse) -> QtWidgets.QHBoxLayout:
    button = QtWidgets.QPushButton("Browse...")
    button.clicked.connect(browse)
    row = QtWidgets.QHBoxLayout()
    row.addWidget(edit, 1)
    row.addWidget(button)
    return row


class TrainDialog(_JobDialog):
    """Train model on dataset: K, a schedule of `schedules` ({name: label}), where to run,
    the file the learned model is saved to (`out`) and the checkpoint it resumes from."""

    def __init__(self, choice: ClusterChoice, schedules: dict, K: int = 3, out: str = "",
                 checkpoint: str = "", parent=None):
        super().__init__("Train model on dataset", parent)
        self.k_spin = QtWidgets.QSpinBox()
        self.k_spin.setRange(1, 12)
        self.k_spin.setValue(int(K))
        self.form.addRow("Number of basis components K:", self.k_spin)
        self.schedule_combo = QtWidgets.QComboBox()
        for name, label in schedules.items():
            self.schedule_combo.addItem(label, name)
        self.form.addRow("Schedule:", self.schedule_combo)
        self.out_edit = QtWidgets.QLineEdit(out)
        self.out_edit.setPlaceholderText("MODEL.npz (the learned model is also the session's)")
        self.form.addRow("Save the model to:", _file_row(self.out_edit, self.browse_out))
        self.checkpoint_edit = QtWidgets.QLineEdit(checkpoint)
        self.checkpoint_edit.setPlaceholderText("written after every LocalOpt; a cancelled "
                                                "training resumes from it")
        self.form.addRow("Checkpoint:", _file_row(self.checkpoint_edit, self.browse_checkpoint))
        self.out_edit.textEdited.connect(self._out_edited)
        self._checkpoint_follows = True
        self.checkpoint_edit.textEdited.connect(self._checkpoint_edited)
        self.cluster = ClusterBox(choice, threads=True)
        self.finish_layout(self.cluster)
        self.resize(620, self.sizeHint().height())

    def _out_edited(self, text: str) -> None:
        if self._checkpoint_follows and text.strip():
            self.checkpoint_edit.setText(text.strip() + ".checkpoint.npz")

    def _checkpoint_edited(self, _text: str) -> None:
        self._checkpoint_follows = False

    def browse_out(self) -> None:
        path, _ = QtWidgets.QFileDialog.getSaveFileName(self, "Save the learned model",
                                                        self.out_edit.text(),
                                                        "Model file (*.npz)")
        if path:
            self.out_edit.setText(path)
            self._out_edited(path)

    def browse_checkpoint(self) -> None:
        path, _ = QtWidgets.QFileDialog.getSaveFileName(self, "Checkpoint",
                                                        self.checkpoint_edit.text(),
                                                        "Checkpoint (*.npz)")
        if path:
            self.checkpoint_edit.setText(path)
            self._checkpoint_follows = False

    def schedules(self) -> list:
        return [self.schedule_combo.itemData(i) for i in range(self.schedule_combo.count())]

    def set_values(self, K=None, schedule=None, choice=None) -> None:
        if K is not None:
            self.k_spin.setValue(int(K))
        if schedule is not None:
            self.schedule_combo.setCurrentIndex(self.schedule_combo.findData(schedule))
        if choice is not None:
            self.cluster.set_choice(choice)

    def values(self) -> dict:
        """{"K", "schedule", "choice", "out", "checkpoint"} as chosen ("": none)."""
        return {"K": self.k_spin.value(), "schedule": self.schedule_combo.currentData(),
                "choice": self.cluster.choice(), "out": self.out_edit.text().strip(),
                "checkpoint": self.checkpoint_edit.text().strip()}

    def check(self) -> None:
        self.cluster.choice()
        out = self.out_edit.text().strip()
        if out and not out.lower().endswith(".npz"):
            raise HandStudioError(f"{out}: a model file is a .npz file")
        if out and Path(out).is_dir():
            raise HandStudioError(f"{out}: is a folder; name a .npz file")


def dialog_accepted(dialog: QtWidgets.QDialog) -> bool:
    """exec() the dialog (modal); True when OK was pressed (tests replace exec)."""
    return dialog.exec() == QtWidgets.QDialog.Accepted



ADD, REPLACE = "Add", "Replace"


def choose(parent, title: str, text: str, answers: list, default: str):
    """Ask a question whose answers are named (buttons `answers`, plus Cancel); the answer
    chosen, or None for Cancel. (Tests replace it.)"""
    box = QtWidgets.QMessageBox(QtWidgets.QMessageBox.Question, title, text,
                                QtWidgets.QMessageBox.Cancel, parent)
    buttons = {box.addButton(a, QtWidgets.QMessageBox.AcceptRole): a for a in answers}
    for b, a in buttons.items():
        if a == default:
            box.setDefaultButton(b)
    box.exec()
    return buttons.get(box.clickedButton())


class LogDialog(QtWidgets.QDialog):
    """The job log: every job's start, phases and outcome (app.state.StatusModel.log)."""

    def __init__(self, parent=None):
        super().__init__(parent)
        self.setWindowTitle("Job log")
        self.text = QtWidgets.QPlainTextEdit()
        self.text.setReadOnly(True)
        self.text.setLineWrapMode(QtWidgets.QPlainTextEdit.NoWrap)
        box = QtWidgets.QDialogButtonBox(QtWidgets.QDialogButtonBox.Close)
        box.rejected.connect(self.reject)
        layout = QtWidgets.QVBoxLayout(self)
        layout.addWidget(self.text)
        layout.addWidget(box)
        self.resize(760, 420)

    def set_text(self, text: str) -> None:
        self.text.setPlainText(text)
        self.text.verticalScrollBar().setValue(self.text.verticalScrollBar().maximum())


class ShortcutsDialog(QtWidgets.QDialog):
    """Help > Keyboard shortcuts: [(menu, action text, shortcut)] in a table."""

    def __init__(self, rows, parent=None):
        super().__init__(parent)
        self.setWindowTitle("Keyboard shortcuts")
        table = QtWidgets.QTableWidget(len(rows), 3)
        table.setHorizontalHeaderLabels(["Menu", "Command", "Shortcut"])
        table.verticalHeader().setVisible(False)
        table.setEditTriggers(QtWidgets.QAbstractItemView.NoEditTriggers)
        for r, row in enumerate(rows):
            for c, text in enumerate(row):
                table.setItem(r, c, QtWidgets.QTableWidgetItem(text))
        table.resizeColumnsToContents()
        table.horizontalHeader().setStretchLastSection(True)
        self.table = table
        box = QtWidgets.QDialogButtonBox(QtWidgets.QDialogButtonBox.Close)
        box.rejected.connect(self.reject)
        layout = QtWidgets.QVBoxLayout(self)
        layout.addWidget(table)
        layout.addWidget(box)
        self.resize(520, 560)
