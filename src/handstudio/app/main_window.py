"""The HandStudio main window: the shell. It lays out the 3D view, the docks (dataset, align
and fit, live; pose and shape, shape space, fit inspection, basis explorer; energy;
evaluation report), the menus and the status bar, and hands each part what it uses:

    state     app.state.AppState                       the session's state (Qt-free)
    scene     app.scene.Scene                          what the 3D view shows (update_now)
    edits     app.controllers.pose.PoseEdits           undoable pose edits (undo_stack)
    dataset   app.controllers.dataset.DatasetController the model, subject and frame shown;
                                                       linked selection
    files     app.controllers.files.FilesController    new, open, save, autosave, recent, export
    fit       app.controllers.fit_selected.FitController Fit the selected subject (a job)
    fit_all   app.controllers.fit_all.FitAllController Fit all subjects on Dask (a job)
    train     app.controllers.train_model.TrainController Train model on dataset (a job)
    align     app.controllers.align.AlignController    auto align (a job), handles
    live      app.controllers.live.LiveController      live sources and tracking
    basis     app.controllers.basis.BasisController    the basis explorer's small multiples
    jobs      app.controllers.jobs.JobStatus           the status bar drawn from state.status
    warmup    app.controllers.background_compile.KernelWarmup
                                                       compiling the fit's kernels ahead

No controller is handed the window: each gets the state and the panels and parts it uses.
"""
from __future__ import annotations

import sys

from PySide6 import QtCore, QtGui, QtWidgets

from handstudio.app import main_thread_gc
from handstudio.app.basis_view import BasisGrid
from handstudio.app.controllers.align import AlignController
from handstudio.app.controllers.basis import BasisController
from handstudio.app.controllers.dataset import DatasetController
from handstudio.app.controllers.files import FilesController
from handstudio.app.controllers.fit_selected import FitController
from handstudio.app.controllers.fit_all import FitAllController
from handstudio.app.controllers.jobs import JobStatus
from handstudio.app.controllers.live import LiveController
from handstudio.app.controllers.pose import PoseEdits
from handstudio.app.controllers.train_model import TrainController
from handstudio.app.controllers.background_compile import KernelWarmup
from handstudio.app.panels import wrap_tooltips
from handstudio.app.panels.basis_panel import BasisPanel
from handstudio.app.panels.dataset_panel import DatasetPanel
from handstudio.app.panels.fit_panel import EnergyPlot, FitPanel
from handstudio.app.panels.inspect_panel import InspectPanel
from handstudio.app.panels.live_panel import LivePanel
from handstudio.app.panels.pose_panel import PosePanel
from handstudio.app.panels.scatter_panel import ScatterPanel
from handstudio.app.scene import SURFACE_LEVEL, Scene
from handstudio.app.settings import settings
from handstudio.app.state import AppState
from handstudio.app.view3d import HandView

ABOUT = ("<b>HandStudio</b><br>A parametric hand model (shape basis, skeleton, linear "
         "blend skinning, Loop subdivision limit surface) after Khamis et al., "
         "<i>Learning an Efficient Model of Hand Shape Variation from Depth Images</i>, "
         "CVPR 2015.<br><br>Template hand derived from the WebXR generic-hand asset "
         "(MIT licence, Copyright (c) 2019 Amazon).")
GUIDE_MISSING = ("The guide is docs/guide.md in HandStudio's source tree (this install "
                 "has no copy of it). In short: open a dataset folder (Ctrl+Shift+O), fit "
                 "a subject (Ctrl+Return) or all of them (Fit > Fit all subjects), then "
                 "look at the Fit inspection and Shape space docks; Help > Keyboard "
                 "shortcuts lists the rest.")
LEFT, RIGHT, BOTTOM = (QtCore.Qt.LeftDockWidgetArea, QtCore.Qt.RightDockWidgetArea,
                       QtCore.Qt.BottomDockWidgetArea)
# the dock raised when a job of this title ends with its results
RESULT_DOCKS = {"Fit": "inspect_dock", "Fit all subjects": "scatter_dock",
                "Training": "scatter_dock"}


class MainWindow(QtWidgets.QMainWindow):
    """The window. `model` defaults to the shipped model (else the right-hand template)."""

    def __init__(self, model=None, level: int = SURFACE_LEVEL, parent=None):
        super().__init__(parent)
        self.setAcceptDrops(True)
        source = "model"
        if model is None:
            from handstudio.engine.model.store import default_model, shipped_model_path

            model = default_model()
            source = "model" if shipped_model_path() is not None else "template (right)"
        self.state = st = AppState(model, source)
        self.save_settings_on_close = True  # False: a throwaway window (handstudio screenshot)
        self.quiet_warnings = None          # a list: warnings kept there, no message box
        self.report_dock = self.report_panel = None
        self.view = HandView(self)
        self.setCentralWidget(self.view)
        self._build_docks(model)
        self.jobs = JobStatus(self.statusBar(), st.status, self)
        warn = self.warn
        self.scene = Scene(st, self.view, self.panel, self.basis_panel, level)
        self.scene.on_info = self.jobs.info_label.setText
        self.edits = PoseEdits(self.panel, self)
        self.undo_stack = self.edits.undo_stack
        self.align = AlignController(st, self.jobs, warn, pose=self.panel,
                                     fit_panel=self.fit_panel, edits=self.edits,
                                     scene=self.scene, view=self.view, parent=self)
        self.dataset = DatasetController(
            st, dataset_panel=self.dataset_panel, scatter_panel=self.scatter_panel,
            inspect_panel=self.inspect_panel, fit_panel=self.fit_panel, pose=self.panel,
            basis_panel=self.basis_panel, edits=self.edits, scene=self.scene,
            view=self.view, warn=warn, parent=self)
        self.files = FilesController(st, dataset=self.dataset, edits=self.edits, pose=self.panel,
                                     fit_panel=self.fit_panel, scene=self.scene, warn=warn,
                                     recent_menu=QtWidgets.QMenu("Open &Recent", self),
                                     parent=self)
        self.fit = FitController(st, self.jobs, warn, fit_panel=self.fit_panel, pose=self.panel,
                                 dataset=self.dataset, scene=self.scene,
                                 energy_plot=self.energy_plot, edits=self.edits, parent=self)
        self.fit_all = FitAllController(st, self.jobs, warn, fit_panel=self.fit_panel,
                                        dataset=self.dataset, scene=self.scene, parent=self)
        self.train = TrainController(st, self.jobs, warn, dataset=self.dataset,
                                     pose=self.panel, scene=self.scene,
                                     energy_plot=self.energy_plot, parent=self)
        self.live = LiveController(st, panel=self.live_panel, scene=self.scene, view=self.view,
                                   dataset=self.dataset, warn=warn, parent=self)
        self.warmup = KernelWarmup(st, self.jobs, warn, parent=self)
        self.basis = BasisController(st, panel=self.basis_panel, grid=self.basis_grid,
                                     parent=self)
        self.files.busy = lambda: self.fit.running
        self._build_actions()
        self._wire()
        self.dataset._model_changed()
        self.dataset.refresh()
        self.files.mark_saved()
        wrap_tooltips(self)
        self._restore_settings()

    # ---- the window's compatibility names for what the state holds ---------------------
    model = property(lambda self: self.state.model)
    source = property(lambda self: self.state.source)
    session = property(lambda self: self.state.session)
    frame = property(lambda self: self.state.frame)
    current = property(lambda self: self.state.selection)

    # ---- docks ---------------------------------------------------------------------
    def _build_docks(self, model) -> None:
        self.panel = PosePanel(model)
        self.dock = self._dock("Pose and shape", "pose_dock", self.panel, RIGHT, scroll=True)
        self.dataset_panel = DatasetPanel(self.state.session)
        self.dataset_dock = self._dock("Dataset", "dataset_dock", self.dataset_panel, LEFT)
        self.fit_panel = FitPanel()
        self.fit_dock = self._dock("Align and fit", "fit_dock", self.fit_panel, LEFT, scroll=True)
        self.energy_plot = EnergyPlot()
        self.energy_dock = self._dock("Energy", "energy_dock", self.energy_plot, BOTTOM)
        self.live_panel = LivePanel()
        self.live_dock = self._dock("Live", "live_dock", self.live_panel, LEFT)
        self.scatter_panel = ScatterPanel()
        self.scatter_dock = self._dock("Shape space", "scatter_dock", self.scatter_panel, RIGHT)
        self.inspect_panel = InspectPanel()
        self.inspect_dock = self._dock("Fit inspection", "inspect_dock", self.inspect_panel,
                                       RIGHT)
        self.basis_panel = BasisPanel()
        self.basis_grid = BasisGrid()
        self.basis_panel.set_grid(self.basis_grid)
        self.basis_dock = self._dock("Basis", "basis_dock", self.basis_panel, RIGHT)
        for first, second in ((self.dock, self.scatter_dock), (self.dock, self.inspect_dock),
                              (self.dock, self.basis_dock), (self.dataset_dock, self.live_dock)):
            self.tabifyDockWidget(first, second)
        self.dock.raise_()
        self.dataset_dock.raise_()
        for dock, panel in ((self.scatter_dock, self.scatter_panel),
                            (self.inspect_dock, self.inspect_panel),
                            (self.basis_dock, self.basis_panel)):
            panel.enlarge_toggled.connect(lambda on, d=dock: self.enlarge(d, on))
            dock.topLevelChanged.connect(lambda floating, p=panel: p.set_enlarged(floating))

    def _dock(self, title, name, widget, area, scroll=False):
        if scroll:
            sc = QtWidgets.QScrollArea()
            sc.setWidget(widget)
            sc.setWidgetResizable(True)
            sc.setMinimumWidth(380 if name == "pose_dock" else 300)
            widget = sc
        dock = QtWidgets.QDockWidget(title, self)
        dock.setObjectName(name)
        dock.setWidget(widget)
        self.addDockWidget(area, dock)
        return dock

    def enlarge(self, dock, on: bool = True) -> None:
        """A view over the whole window (floating, the window's size), or back in its dock."""
        if on:
            dock.setFloating(True)
            dock.setGeometry(self.geometry())
            dock.show()
            dock.raise_()
        else:
            dock.setFloating(False)
            dock.raise_()

    def show_report(self, path, report) -> None:
        """Show an evaluation report (app.panels.report_panel) in its dock, made on first use
        as a tab of the right column, its whole height."""
        if self.report_dock is None:
            from handstudio.app.panels.report_panel import ReportPanel

            self.report_panel = ReportPanel()
            self.report_dock = self._dock("Evaluation report", "report_dock",
                                          self.report_panel, RIGHT)
            self.report_dock.setFloating(False)
            self.tabifyDockWidget(self.dock, self.report_dock)
            self.view_menu.addAction(self.report_dock.toggleViewAction())
        self.report_panel.set_report(path, report)
        self.report_dock.show()
        self.report_dock.raise_()
        self.state.status.say(f"Opened evaluation report {path}")

    def showEvent(self, event) -> None:
        super().showEvent(event)
        # Qt leaves stale duplicate tab bars of tabified docks on screen after the first
        # layout passes; hide every tab bar that is not the one of its dock group.
        QtCore.QTimer.singleShot(0, self._hide_stale_tab_bars)

    def _hide_stale_tab_bars(self) -> None:
        seen = set()
        for bar in reversed(self.findChildren(QtWidgets.QTabBar)):
            if bar.parent() is not self:
                continue
            key = tuple(bar.tabText(i) for i in range(bar.count()))
            if key in seen:
                bar.hide()
            seen.add(key)

    # ---- actions and menus ---------------------------------------------------------
    def _action(self, menu, text, triggered=None, shortcut=None, tip=None, checkable=False):
        act = QtGui.QAction(text, self, checkable=checkable)
        if shortcut is not None:
            act.setShortcut(QtGui.QKeySequence(shortcut))
        if triggered is not None:
            act.triggered.connect(triggered)
        if tip:
            act.setStatusTip(tip)
            act.setToolTip(tip)
        menu.addAction(act)
        return act

    def _build_actions(self) -> None:
        KS, A, f = QtGui.QKeySequence, self._action, self.files
        m = self.menuBar().addMenu("&File")
        self.act_new = A(m, "&New", f.new, KS.New, "Start over: an empty session (the model "
                                                    "stays)")
        self.act_open = A(m, "&Open...", f.open_dialog, KS.Open, "Open a project, model, fit "
                          "result, point cloud or depth image")
        self.act_open_folder = A(m, "Open &Folder...", f.open_folder_dialog, "Ctrl+Shift+O",
                                 "Open a recording folder or a dataset folder")
        self.act_open_report = A(m, "Open &evaluation report...", f.open_report_dialog,
                                 tip="Open a folder written by `handstudio eval --out REPORT` "
                                     "(error table, claims, figures)")
        m.addMenu(f.recent_menu)
        self.act_close_subject = A(m, "&Close subject", lambda: self.dataset.close_subject(),
                                   "Ctrl+W",
                                   "Remove the selected subject or recording from the session")
        m.addSeparator()
        self.act_save = A(m, "&Save Project", f.save, KS.Save)
        self.act_save_as = A(m, "Save Project &As...", f.save_as, KS.SaveAs)
        self.act_export = A(m, "&Export...", f.export_dialog, "Ctrl+E", "Export the subject's "
                            "hand (GLB, OBJ, PLY), its parameters (JSON, CSV) or the model")
        m.addSeparator()
        self.act_quit = A(m, "&Quit", self.close, KS.Quit)

        m = self.menuBar().addMenu("&Edit")
        self.act_undo = self.undo_stack.createUndoAction(self, "&Undo")
        self.act_undo.setShortcut(KS.Undo)
        self.act_redo = self.undo_stack.createRedoAction(self, "&Redo")
        self.act_redo.setShortcut(KS.Redo)
        m.addAction(self.act_undo)
        m.addAction(self.act_redo)

        m = self.view_menu = self.menuBar().addMenu("&View")
        self.act_control_mesh = A(m, "&Control mesh", shortcut="Ctrl+M", checkable=True)
        self.act_skeleton = A(m, "&Skeleton", shortcut="Ctrl+K", checkable=True)
        self.act_correspondences = A(m, "C&orrespondences", shortcut="Ctrl+L", checkable=True)
        self.act_gallery = A(m, "All subjects' &hands", shortcut="Ctrl+Shift+G",
                             checkable=True, tip="Every subject with a shape side by side in "
                             "the 3D view, coloured by group; click one to select it")
        m.addSeparator()
        self.act_reset_camera = A(m, "Reset &camera", self.scene.view_hand, "Ctrl+R")
        self.act_camera_view = A(m, "View from the &depth camera", self.scene.view_from_camera,
                                 "Ctrl+D")
        self.act_reset_pose = A(m, "Reset &pose and shape", self.panel.user_reset)
        self.act_job_log = A(m, "&Job log...", self.jobs.show_log, "Ctrl+J",
                             "Every job's start, phases and outcome")
        m.addSeparator()
        for d in (self.dataset_dock, self.dock, self.fit_dock, self.energy_dock,
                  self.live_dock, self.scatter_dock, self.inspect_dock, self.basis_dock):
            m.addAction(d.toggleViewAction())

        m = self.menuBar().addMenu("F&it")
        self.act_gizmo = A(m, "&Align handle", shortcut="Ctrl+G", checkable=True)
        self.act_auto_align = A(m, "A&uto align", self.align.start, "Ctrl+Shift+A")
        self.act_fit = A(m, "&Fit subject", self.fit.start, "Ctrl+Return")
        self.act_cancel = A(m, "&Cancel fit", self.jobs.cancel, "Esc")
        self.act_cancel.setEnabled(False)
        m.addSeparator()
        self.act_fit_all = A(m, "Fit &all subjects...", self.fit_all.dialog,
                             tip="Personalise every subject in the dataset panel, each as a "
                                 "task on a Dask cluster, into a results folder")
        self.act_train = A(m, "&Train model on dataset...", self.train.dialog,
                           tip="Learn a shape model (K basis meshes) from every subject in "
                               "the dataset panel (Algorithm 1), in the background")

        m = self.menuBar().addMenu("&Help")
        self.act_guide = A(m, "HandStudio &guide", self.open_guide, KS.HelpContents,
                           "The window, fitting, tracking and learning, step by step")
        self.act_shortcuts = A(m, "&Keyboard shortcuts", self.show_shortcuts)
        self.act_about = A(m, "&About HandStudio",
                           lambda: QtWidgets.QMessageBox.about(self, "About HandStudio", ABOUT))

    def guide_path(self):
        """docs/guide.md of the source tree this runs from, or None (an installed wheel)."""
        from pathlib import Path

        local = Path(__file__).resolve().parents[3] / "docs" / "guide.md"
        return local if local.is_file() else None

    def open_guide(self) -> None:
        """Help > HandStudio guide: docs/guide.md in the desktop's viewer, else where it is."""
        local = self.guide_path()
        if local is None or not QtGui.QDesktopServices.openUrl(
                QtCore.QUrl.fromLocalFile(str(local))):
            QtWidgets.QMessageBox.information(self, "HandStudio guide", GUIDE_MISSING if
                                              local is None else f"The guide is {local}.")

    def shortcuts(self) -> list:
        """[(menu, command, shortcut)] of every menu command that has a shortcut."""
        rows = []
        for menu_action in self.menuBar().actions():
            menu = menu_action.menu()
            for act in menu.actions() if menu is not None else []:
                keys = act.shortcut().toString(QtGui.QKeySequence.NativeText)
                if keys:
                    rows.append((menu_action.text().replace("&", ""),
                                 act.text().replace("&", ""), keys))
        return rows

    def show_shortcuts(self) -> None:
        from handstudio.app.panels.job_dialogs import ShortcutsDialog

        ShortcutsDialog(self.shortcuts(), self).exec()

    def _wire(self) -> None:
        """Panels' signals to the actions and controllers; each toggle's state has one home
        (the scene's layers, the align controller's handle) that its action sets and
        its panel check box mirrors."""
        p, fp, scene = self.panel, self.fit_panel, self.scene
        p.changed.connect(scene.schedule_update)
        self.basis_panel.changed.connect(scene.schedule_update)
        p.control_mesh_toggled.connect(self.act_control_mesh.setChecked)
        p.skeleton_toggled.connect(self.act_skeleton.setChecked)
        p.handles_toggled.connect(self.align.handles.set_enabled)
        fp.correspondences_toggled.connect(self.act_correspondences.setChecked)
        fp.handle_toggled.connect(self.act_gizmo.setChecked)
        fp.residuals_toggled.connect(lambda on: scene.set_layer("residuals", on))
        fp.fit_requested.connect(self.fit.start)
        fp.cancel_requested.connect(self.jobs.cancel)
        fp.auto_align_requested.connect(self.align.start)
        self.dataset_panel.fit_all_requested.connect(self.fit_all.dialog)
        for act, layer, mirror in ((self.act_control_mesh, "control_mesh", p.set_control_mesh),
                                   (self.act_skeleton, "skeleton", p.set_skeleton),
                                   (self.act_correspondences, "correspondences",
                                    fp.set_correspondences)):
            act.toggled.connect(lambda on, layer=layer, mirror=mirror:
                                (mirror(on), scene.set_layer(layer, on)))
        self.act_gizmo.toggled.connect(lambda on: (fp.set_handle(on), self.align.set_handle(on)))
        self.act_gallery.toggled.connect(scene.set_gallery)
        scene.on_pick = self._picked
        self.jobs.running_changed.connect(self._set_busy)
        self.jobs.ended.connect(self._job_ended)
        self.files.title_changed.connect(self._set_title)
        self.files.report_opened.connect(self.show_report)
        self.basis_dock.visibilityChanged.connect(lambda on: on and self.basis.schedule())
        for dock, panel in ((self.scatter_dock, self.scatter_panel),
                            (self.inspect_dock, self.inspect_panel)):
            dock.visibilityChanged.connect(lambda on, p=panel: on and p.shown())
        self.state.subjects_changed.connect(
            lambda: self.act_close_subject.setEnabled(bool(self.state.subjects)))

    def _picked(self, subject: int) -> None:
        """A hand picked in the 3D view's gallery: that subject, shown with its fit."""
        self.act_gallery.setChecked(False)
        self.dataset.select_subject(subject)

    def _set_title(self, title: str) -> None:
        self.setWindowTitle(title)
        self.setWindowModified(self.files.is_modified())

    def _set_busy(self, running: bool) -> None:
        """A fit or a training started (or ended): one at a time."""
        self.fit_panel.set_running(running)
        self.dataset_panel.set_running(running)
        for act in (self.act_fit, self.act_fit_all, self.act_train):
            act.setEnabled(not running)
        self.act_cancel.setEnabled(running)

    def _job_ended(self, title: str, ok: bool) -> None:
        """A job ended with results: the dock that shows them comes to the front."""
        name = RESULT_DOCKS.get(title)
        if ok and name is not None:
            getattr(self, name).raise_()

    def warn(self, title: str, text: str) -> None:
        self.state.status.say(text.splitlines()[0] if text else title)
        if self.quiet_warnings is not None:
            self.quiet_warnings.append((title, text))
            return
        QtWidgets.QMessageBox.warning(self, title, text)

    def set_model(self, model, source: str = "model") -> None:
        """Show a HandModel (the state's model: its sliders, limit surface, basis)."""
        self.state.set_model(model, source)

    # ---- drops, settings, closing --------------------------------------------------
    def dragEnterEvent(self, event: QtGui.QDragEnterEvent) -> None:
        if event.mimeData().hasUrls():
            event.acceptProposedAction()

    def dropEvent(self, event: QtGui.QDropEvent) -> None:
        for url in event.mimeData().urls():
            if url.isLocalFile():
                self.files.open_path(url.toLocalFile())
        event.acceptProposedAction()

    def _restore_settings(self) -> None:
        s = settings()
        geometry = s.value("window/geometry")
        if geometry is not None:
            self.restoreGeometry(geometry)
        else:
            self.resize(1400, 900)
        state = s.value("window/state")
        if state is None or not self.restoreState(state, 2):
            # first start: the 3D view in the middle, the right column wide enough for the
            # shape-space plot and the fit table, the energy a strip under the view
            # (the fit dock tall enough for its report under the Fit button: at 900 px the
            # report was cut off behind the dock's scroll bar)
            self.resizeDocks([self.energy_dock], [160], QtCore.Qt.Vertical)
            self.resizeDocks([self.dataset_dock, self.fit_dock], [230, 470], QtCore.Qt.Vertical)
            self.resizeDocks([self.dataset_dock, self.dock], [330, 470], QtCore.Qt.Horizontal)

    def closeEvent(self, event: QtGui.QCloseEvent) -> None:
        if not self.files.may_close():
            event.ignore()
            return
        if self.save_settings_on_close:
            s = settings()
            s.setValue("window/geometry", self.saveGeometry())
            s.setValue("window/state", self.saveState(2))
            s.sync()
        self.scene.closing = True
        self.fit.live_timer.stop()
        self.live.stop()
        for job in (self.fit, self.fit_all, self.train, self.align, self.warmup):
            job.stop()
        for dock in (self.scatter_dock, self.inspect_dock, self.basis_dock):
            dock.setFloating(False)
        self.basis_grid.close_view()
        self.view.close_view()
        super().closeEvent(event)


def run_app(path=None, argv=None) -> int:
    """Start the Qt application with a MainWindow (opening `path` if given)."""
    app = QtWidgets.QApplication.instance() or QtWidgets.QApplication(
        list(argv) if argv is not None else sys.argv[:1])
    app.setOrganizationName("HandStudio")
    app.setApplicationName("HandStudio")
    main_thread_gc.install()             # Qt garbage freed in the GUI thread only
    window = MainWindow()
    window.show()
    # a fresh install: the fit's kernels compiled in the background from the start
    QtCore.QTimer.singleShot(0, window.warmup.start_if_needed)
    if path is not None:
        window.files.open_path(path)
    return app.exec()
