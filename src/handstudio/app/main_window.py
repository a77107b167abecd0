"""The HandStudio main window: the shell. It builds the 3D view, the docks (dataset, pose and
shape, fit, energy, live, basis, shape scatter, evaluation report), the menus and the
status bar, and wires them to the parts that do the work:

    scene     app.scene.Scene                          what the 3D view shows (update_now)
    edits     app.controllers.pose.PoseEdits           undoable pose edits (undo_stack)
    files     app.controllers.files.FilesController    open, save, autosave, recent, export
    dataset   app.controllers.dataset.DatasetController the subject and frame shown
    fit       app.controllers.fit.FitController        Fit (a job)
    fit_all   app.controllers.fit_all.FitAllController Fit all subjects on Dask (a job)
    train     app.controllers.train.TrainController    Train model on dataset (a job)
    align     app.controllers.align.AlignController    auto align (a job), handles
    live      app.controllers.live.LiveController      live sources and tracking
    jobs      app.controllers.jobs.JobStatus           the status bar's progress and Cancel
    warmup    app.controllers.warmup.KernelWarmup      compiling the fit's kernels ahead

The window holds what they share: the model shown (`model`, `source`), the session
(app.session.Session), the subject and frame shown (`current`, `frame`).
"""
from __future__ import annotations

import sys

import numpy as np
from PySide6 import QtCore, QtGui, QtWidgets

from handstudio.app import main_thread_gc
from handstudio.app import session as sess
from handstudio.app.controllers.align import AlignController
from handstudio.app.controllers.dataset import DatasetController
from handstudio.app.controllers.files import FilesController
from handstudio.app.controllers.fit import FitController
from handstudio.app.controllers.fit_all import FitAllController
from handstudio.app.controllers.jobs import JobStatus
from handstudio.app.controllers.live import LiveController
from handstudio.app.controllers.pose import PoseEdits
from handstudio.app.controllers.train import TrainController
from handstudio.app.controllers.warmup import KernelWarmup
from handstudio.app.panels.basis_panel import BasisPanel
from handstudio.app.panels.dataset_panel import DatasetPanel
from handstudio.app.panels.fit_panel import EnergyPlot, FitPanel
from handstudio.app.panels.live_panel import LivePanel
from handstudio.app.panels.pose_panel import PosePanel
from handstudio.app.panels.scatter_panel import ScatterPanel
from handstudio.app.scene import SURFACE_LEVEL, Scene
from handstudio.app.settings import settings
from handstudio.app.view3d import HandView

ABOUT = ("<b>HandStudio</b><br>A parametric hand model (shape basis, skeleton, linear "
         "blend skinning, Loop subdivision limit surface) after Khamis et al., "
         "<i>Learning an Efficient Model of Hand Shape Variation from Depth Images</i>, "
         "CVPR 2015.<br><br>Template hand derived from the WebXR generic-hand asset "
         "(MIT licence, Copyright (c) 2019 Amazon).")
LEFT, RIGHT, BOTTOM = (QtCore.Qt.LeftDockWidgetArea, QtCore.Qt.RightDockWidgetArea,
                       QtCore.Qt.BottomDockWidgetArea)


class MainWindow(QtWidgets.QMainWindow):
    """The window. `model` defaults to the shipped model (else the right-hand template)."""

    def __init__(self, model=None, level: int = SURFACE_LEVEL, parent=None):
        super().__init__(parent)
        self.setWindowTitle("HandStudio")
        self.setAcceptDrops(True)
        source = "model"
        if model is None:
            from handstudio.engine.model.store import default_model, shipped_model_path

            model = default_model()
            source = "model" if shipped_model_path() is not None else "template (right)"
        self.model, self.source = model, source
        self.session = sess.Session()
        self.current = None                 # (subject, frame) shown, or None
        self.frame = None                   # the engine Frame shown
        self.save_settings_on_close = True  # False: a throwaway window (handstudio screenshot)
        self.report_dock = self.report_panel = None
        self.view = HandView(self)
        self.setCentralWidget(self.view)
        self._build_docks(model)
        self.status_label = QtWidgets.QLabel()
        self.jobs = JobStatus(self)
        self.statusBar().addPermanentWidget(self.status_label)
        self.scene = Scene(self, level)
        self.edits = PoseEdits(self)
        self.undo_stack = self.edits.undo_stack
        self.align = AlignController(self)
        self.dataset = DatasetController(self)
        self.files = FilesController(self, QtWidgets.QMenu("Open &Recent", self))
        self.fit = FitController(self)
        self.fit_all = FitAllController(self)
        self.train = TrainController(self)
        self.live = LiveController(self)
        self.warmup = KernelWarmup(self)
        self._build_actions()
        self._wire()
        self.set_model(model, source=source)
        self._restore_settings()

    # ---- docks ---------------------------------------------------------------------
    def _build_docks(self, model) -> None:
        self.panel = PosePanel(model)
        self.dock = self._dock("Pose and shape", "pose_dock", self.panel, RIGHT, scroll=True)
        self.dataset_panel = DatasetPanel(self.session)
        self.dataset_dock = self._dock("Dataset", "dataset_dock", self.dataset_panel, LEFT)
        self.fit_panel = FitPanel()
        self.fit_dock = self._dock("Align and fit", "fit_dock", self.fit_panel, LEFT, scroll=True)
        self.energy_plot = EnergyPlot()
        self.energy_dock = self._dock("Energy", "energy_dock", self.energy_plot, BOTTOM)
        self.live_panel = LivePanel()
        self.live_dock = self._dock("Live", "live_dock", self.live_panel, LEFT)
        self.basis_panel = BasisPanel()
        self.basis_dock = self._dock("Basis components", "basis_dock", self.basis_panel, RIGHT)
        self.scatter_panel = ScatterPanel()
        self.scatter_dock = self._dock("Shape space (beta)", "scatter_dock",
                                       self.scatter_panel, BOTTOM)
        for first, second in ((self.dock, self.basis_dock), (self.dataset_dock, self.live_dock),
                              (self.energy_dock, self.scatter_dock)):
            self.tabifyDockWidget(first, second)
            first.raise_()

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

    def show_report(self, path, report) -> None:
        """Show an evaluation report (app.panels.report_panel) in its dock, made on first use
        as a tab of the right column, its whole height (below the Pose dock it got a strip:
        the table 1.5 rows high, the figures hidden)."""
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
        self.statusBar().showMessage(f"Opened evaluation report {path}", 5000)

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
        menu.addAction(act)
        return act

    def _build_actions(self) -> None:
        KS, A, f = QtGui.QKeySequence, self._action, self.files
        m = self.menuBar().addMenu("&File")
        self.act_open = A(m, "&Open...", f.open_dialog, KS.Open, "Open a project, model, fit "
                          "result, point cloud or depth image")
        self.act_open_folder = A(m, "Open &Folder...", f.open_folder_dialog, "Ctrl+Shift+O",
                                 "Open a recording folder or a dataset folder")
        self.act_open_report = A(m, "Open &evaluation report...", f.open_report_dialog,
                                 tip="Open a folder written by `handstudio eval --out REPORT` "
                                     "(error table, claims, figures)")
        m.addMenu(f.recent_menu)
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
        m.addSeparator()
        self.act_reset_camera = A(m, "Reset &camera", self.scene.view_hand, "Ctrl+R")
        self.act_camera_view = A(m, "View from the &depth camera", self.scene.view_from_camera,
                                 "Ctrl+D")
        self.act_reset_pose = A(m, "Reset &pose and shape", self.panel.user_reset)
        m.addSeparator()
        for d in (self.dataset_dock, self.dock, self.fit_dock, self.energy_dock,
                  self.live_dock, self.basis_dock, self.scatter_dock):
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
        self.act_about = A(m, "&About HandStudio",
                           lambda: QtWidgets.QMessageBox.about(self, "About HandStudio", ABOUT))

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
        self.jobs.running_changed.connect(self._set_busy)

    def _set_busy(self, running: bool) -> None:
        """A fit or a training started (or ended): one at a time."""
        self.fit_panel.set_running(running)
        self.dataset_panel.set_running(running)
        for act in (self.act_fit, self.act_fit_all, self.act_train):
            act.setEnabled(not running)
        self.act_cancel.setEnabled(running)

    def warn(self, title: str, text: str) -> None:
        self.statusBar().showMessage(text.splitlines()[0] if text else title, 10000)
        QtWidgets.QMessageBox.warning(self, title, text)

    # ---- the model -----------------------------------------------------------------
    def set_model(self, model, source: str = "model") -> None:
        """Show a HandModel: rebuild the sliders and the limit-mesh operator."""
        self.scene.set_model(model)
        self.model, self.source = model, source
        if self.panel.model is not model:
            self.panel.set_model(model)
        self.edits.reset()                       # edits of another model's DOFs
        std = np.asarray(model.meta.get("beta_std", np.ones(model.K)), float).ravel()
        self.basis_panel.set_K(model.K, float(np.max(std[1:])) if model.K > 1 and
                               std.shape == (model.K,) else 1.0)
        self.view.clear("hand")
        self.scene.update_now()
        self.scene.view_hand()
        self.statusBar().showMessage(f"Loaded {source}", 5000)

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
        if state is not None:
            self.restoreState(state)
        else:                    # first start: most of the window for the 3D view
            self.resizeDocks([self.energy_dock], [220], QtCore.Qt.Vertical)
            self.resizeDocks([self.dataset_dock, self.fit_dock], [420, 380], QtCore.Qt.Vertical)

    def closeEvent(self, event: QtGui.QCloseEvent) -> None:
        if not self.files.may_close():
            event.ignore()
            return
        if self.save_settings_on_close:
            s = settings()
            s.setValue("window/geometry", self.saveGeometry())
            s.setValue("window/state", self.saveState())
            s.sync()
        self.scene.closing = True
        self.fit.live_timer.stop()
        self.live.stop()
        for job in (self.fit, self.fit_all, self.train, self.align, self.warmup):
            job.stop()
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
