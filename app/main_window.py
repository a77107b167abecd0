"""The HandStudio main window: the 3D view, docks (dataset, pose and shape, fit, energy,
live, basis, shape scatter), menus and status bar.

Thin by design: posing is engine.model.kinematics.pose_vertices / posed_joints, the smooth surface
is the engine's limit-mesh operator (engine.surface.loop) applied to the posed control
vertices (one sparse product), fitting/tracking/auto alignment are engine calls on worker
threads (app.workers), and everything shown goes through app.view3d.HandView.

What the view shows (update_now): the hand in the pose panel's theta/beta - or, while a fit
runs, its latest iterate (redrawn at most every LIVE_MS), while tracking, the tracked pose,
and with the basis view on, V_1 + t V_k coloured by |V_k| - plus the selected frame's
points, coloured by the fit residual when the subject has been fitted, and on demand each
point's correspondence S(u) on the current surface as a blue segment (the paper's Fig. 5).
"""
from __future__ import annotations

import functools
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
from PySide6 import QtCore, QtGui, QtWidgets

from handstudio.app import main_thread_gc, workers
from handstudio.app import session as sess
from handstudio.app.align import FingerHandles
from handstudio.app.panels.basis_panel import BasisPanel
from handstudio.app.panels.dataset_panel import DatasetPanel
from handstudio.app.panels.fit_panel import EnergyPlot, FitPanel
from handstudio.app.panels.live_panel import LivePanel
from handstudio.app.panels.pose_panel import PosePanel
from handstudio.app.panels.scatter_panel import ScatterPanel
from handstudio.app.settings import settings
from handstudio.app.view3d import SKELETON_SURFACE_OPACITY, HandView
from handstudio.engine.core.errors import HandStudioError

# The first view of a hand: from the palm side (the template's palm faces -x), a little from
# the front and above; image up is -y (OpenCV camera frame: y down).
HAND_VIEW_DIRECTION = (-1.0, -0.35, -0.75)
HAND_VIEW_UP = (0.0, -1.0, 0.0)
CAMERA_VIEW = ((0.0, 0.0, -1.0), (0.0, -1.0, 0.0))   # from the depth camera: direction, up
MAX_RECENT = 10
SURFACE_LEVEL = 2          # subdivision level of the displayed limit mesh (16x the triangles)
LIVE_MS = 100              # a running fit's hand is redrawn at most this often (10 per second)
LIVE_LEVEL = 1             # ...and drawn at this (lighter) level while a fit or tracking runs
POLL_MS = 30               # live sources are polled this often (they run at up to ~30 Hz)
RESIDUAL_TITLE = "residual (mm)"
BASIS_TITLE = "|V_k| (mm)"
NO_MERGE = ("reset", "auto align", "fit", "select")
AUTOSAVE_MS = 60_000       # a saved project with unsaved changes is autosaved this often


def _open_model(window: "MainWindow", path: Path) -> None:
    from handstudio.engine.model.hand_model import load_model

    window.set_model(load_model(path), source=str(path))


@functools.lru_cache(maxsize=4)
def _limit_operator(faces_bytes: bytes, n_vertices: int, level: int):
    """The engine's limit-mesh operator (N, M) csr and faces (F, 3), cached per topology."""
    from handstudio.engine.surface.loop import surface_for

    faces = np.frombuffer(faces_bytes, np.int64).reshape(-1, 3)
    operator, fine_faces = surface_for(faces, n_vertices).limit_mesh_operator(level)[:2]
    return operator.tocsr(), np.asarray(fine_faces, np.int64)


def _open_cloud(window: "MainWindow", path: Path) -> None:
    """A point cloud or depth image file: a frame of the "Opened files" subject."""
    window.add_file_frame(sess.frame_ref_for_file(path))


def _open_result(window: "MainWindow", path: Path) -> None:
    entry, _res = sess.entry_for_result(path)
    window.open_result_entry(entry)


def _open_project(window: "MainWindow", path: Path) -> None:
    """A project; if a newer autosave exists (a crash), offer to recover it."""
    from handstudio.engine.files.project import discard_autosave, find_autosave, load_project

    project = load_project(path)
    auto = find_autosave(path)
    recovered = False
    if auto is not None:
        answer = QtWidgets.QMessageBox.question(
            window, "Recover unsaved changes?",
            f"{path} has an autosave newer than the file ({auto.name}), left by a session "
            "that did not save. Recover it?",
            QtWidgets.QMessageBox.Yes | QtWidgets.QMessageBox.No, QtWidgets.QMessageBox.Yes)
        if answer == QtWidgets.QMessageBox.Yes:
            project, recovered = load_project(auto), True
        else:
            discard_autosave(path)
    window.set_project(project, path)
    if recovered:
        window._session_dirty = True        # recovered changes are not in the file yet


def _open_npz(window: "MainWindow", path: Path) -> None:
    """.npz is a HandStudio model or fit result (kind tag) or else a point cloud."""
    try:
        with np.load(path, allow_pickle=False) as z:
            kind = str(z["kind"]) if "kind" in z.files else ""
    except Exception as exc:  # noqa: BLE001 - any unreadable file is the file's fault
        from handstudio.engine.core.npz import npz_problem

        raise HandStudioError(f"{path}: not a readable .npz file ({npz_problem(path, exc)})") from None
    opener = {"handstudio-model": _open_model, "handstudio-fit": _open_result}.get(kind, _open_cloud)
    opener(window, path)


# File openers by suffix: OPENERS[".suffix"] = function(window, path). Folders (recordings
# and datasets) open through MainWindow.open_folder.
CLOUD_SUFFIXES = (".ply", ".xyz", ".txt", ".csv", ".pts", ".npy", ".obj", ".pcd")
DEPTH_SUFFIXES = (".png",)
PROJECT_SUFFIX = ".hsproj"
OPENERS = {".npz": _open_npz, PROJECT_SUFFIX: _open_project,
           **{s: _open_cloud for s in CLOUD_SUFFIXES + DEPTH_SUFFIXES}}
OPEN_FILTER = ("HandStudio files (*.hsproj *.npz *.png " + " ".join(f"*{s}" for s in CLOUD_SUFFIXES) + ");;"
               "HandStudio project (*.hsproj);;"
               "HandStudio model or fit result (*.npz);;"
               "Point clouds (" + " ".join(f"*{s}" for s in CLOUD_SUFFIXES + (".npz",)) + ");;"
               "Depth images (*.png *.npy)")


class PoseEdit(QtGui.QUndoCommand):
    """An undoable change of (theta, beta); consecutive moves of one slider merge while a
    drag lasts (or within MERGE_SECONDS), so one drag is one undo step."""

    MERGE_SECONDS = 0.8

    def __init__(self, window: "MainWindow", old, new, key: str, text: str | None = None):
        super().__init__(text or (f"Change {key}" if key != "reset" else "Reset pose and shape"))
        self.window, self.old, self.new, self.key = window, old, new, key
        self.time = time.monotonic()
        self._first = True

    def id(self) -> int:  # noqa: A003 (Qt API)
        return 1001

    def mergeWith(self, other) -> bool:  # noqa: N802 (Qt API)
        if other.key != self.key or self.key in NO_MERGE:
            return False
        dragging = self.window.dragging(self.key)
        if not dragging and other.time - self.time > self.MERGE_SECONDS:
            return False
        self.new, self.time = other.new, other.time
        if all(np.array_equal(a, b) for a, b in zip(self.old, self.new)):
            self.setObsolete(True)
        return True

    def redo(self) -> None:
        if self._first:           # the panel already shows the new state
            self._first = False
            return
        self.window.apply_pose(*self.new)

    def undo(self) -> None:
        self.window.apply_pose(*self.old)


class MainWindow(QtWidgets.QMainWindow):
    """The window. `model` defaults to the shipped model (else the right-hand template)."""

    def __init__(self, model=None, level: int = SURFACE_LEVEL, parent=None):
        super().__init__(parent)
        self.setWindowTitle("HandStudio")
        self.setAcceptDrops(True)
        self.level = level
        if model is None:
            from handstudio.engine.model.store import default_model, shipped_model_path

            model = default_model()
            source = "model" if shipped_model_path() is not None else "template (right)"
        else:
            source = "model"
        self.view = HandView(self)
        self.setCentralWidget(self.view)
        self.model = model
        self.session = sess.Session()
        self.project_path: Path | None = None
        self.current = None                 # (subject, frame) shown, or None
        self.frame = None                   # the engine Frame shown
        self.fit_worker = None
        self._result_draw_pending = False   # a fit result's draw is queued (the end waits)
        self.fit_options_override = None    # tests / scripts: FitOptions to use for Fit
        self.fit_in_process = True          # fit in a child process (app.fit_process)
        self.train_worker = None
        self.train_options_override = None  # tests / scripts: TrainOptions (K replaced)
        self.train_checkpoint_override = None
        self.track_worker = None
        self.live_source = None             # a running engine.data.sources source
        self._aux_workers: list = []
        self._override = None               # ("fit"|"track", theta (D,), beta (K,))
        self._live_pending = None
        self.live_draws = 0
        self._track_busy = False
        self._gizmo_drag = None             # theta at the start of a handle drag
        self._last_live = None
        self.live_frames_shown = 0
        self.tracked_count = 0
        self._closing = False
        self.save_settings_on_close = True  # False: a throwaway window (handstudio screenshot)

        self.panel = PosePanel(model)
        self.finger_handles = FingerHandles(self)   # fingertip / joint drags (app.align)
        self.dock = self._dock("Pose and shape", "pose_dock", self.panel, scroll=True,
                               area=QtCore.Qt.RightDockWidgetArea)
        self.dataset_panel = DatasetPanel(self.session)
        self.dataset_dock = self._dock("Dataset", "dataset_dock", self.dataset_panel,
                                       area=QtCore.Qt.LeftDockWidgetArea)
        self.fit_panel = FitPanel()
        self.fit_dock = self._dock("Align and fit", "fit_dock", self.fit_panel, scroll=True,
                                   area=QtCore.Qt.LeftDockWidgetArea)
        self.energy_plot = EnergyPlot()
        self.energy_dock = self._dock("Energy", "energy_dock", self.energy_plot,
                                      area=QtCore.Qt.BottomDockWidgetArea)
        self.live_panel = LivePanel()
        self.live_dock = self._dock("Live", "live_dock", self.live_panel,
                                    area=QtCore.Qt.LeftDockWidgetArea)
        self.basis_panel = BasisPanel()
        self.basis_dock = self._dock("Basis components", "basis_dock", self.basis_panel,
                                     area=QtCore.Qt.RightDockWidgetArea)
        self.scatter_panel = ScatterPanel()
        self.scatter_dock = self._dock("Shape space (beta)", "scatter_dock", self.scatter_panel,
                                       area=QtCore.Qt.BottomDockWidgetArea)
        self._tabify_docks()

        self.panel.changed.connect(self.schedule_update)
        self.panel.edited.connect(self._on_edited)
        self.undo_stack = QtGui.QUndoStack(self)
        self._applying = False
        self._update_pending = False
        self.last_update_ms = float("nan")
        self._build_actions()
        self.panel.control_mesh_check.toggled.connect(self.act_control_mesh.setChecked)
        self.panel.skeleton_check.toggled.connect(self.act_skeleton.setChecked)
        self.panel.handles_check.toggled.connect(self.finger_handles.set_enabled)
        self.dataset_panel.frame_selected.connect(self.select_frame)
        self.dataset_panel.subject_selected.connect(self.select_subject)
        fp = self.fit_panel
        fp.fit_button.clicked.connect(self.start_fit)
        fp.cancel_button.clicked.connect(self.cancel_fit)
        fp.auto_button.clicked.connect(self.auto_align)
        fp.gizmo_check.toggled.connect(self.act_gizmo.setChecked)
        fp.residuals_check.toggled.connect(lambda _on: self.update_now())
        fp.correspondences_check.toggled.connect(self.act_correspondences.setChecked)
        self.basis_panel.changed.connect(self.schedule_update)
        self.scatter_panel.subject_clicked.connect(self.show_subject_hand)
        self.live_panel.start_requested.connect(lambda key: self.start_live(key))
        self.live_panel.stop_requested.connect(self.stop_live)
        self.live_panel.capture_requested.connect(self.capture_frame)
        self.live_panel.track_check.toggled.connect(self._on_track_toggled)

        self.status_label = QtWidgets.QLabel()
        self.progress_label = QtWidgets.QLabel()
        self.progress_bar = QtWidgets.QProgressBar()
        self.progress_bar.setMaximumWidth(220)
        self.progress_bar.setVisible(False)
        self.status_cancel = QtWidgets.QPushButton("Cancel")
        self.status_cancel.setVisible(False)
        self.status_cancel.clicked.connect(self.cancel_fit)
        sb = self.statusBar()
        sb.addPermanentWidget(self.progress_label)
        sb.addPermanentWidget(self.progress_bar)
        sb.addPermanentWidget(self.status_cancel)
        sb.addPermanentWidget(self.status_label)
        self.live_timer = QtCore.QTimer(self, interval=LIVE_MS, timeout=self._draw_live)
        self.poll_timer = QtCore.QTimer(self, interval=POLL_MS, timeout=self._poll_source)
        self._session_dirty = False
        self.autosave_timer = QtCore.QTimer(self, interval=AUTOSAVE_MS, timeout=self.autosave)
        self.autosave_timer.start()
        self.set_model(model, source=source)
        self._restore_settings()

    def _tabify_docks(self) -> None:
        self.tabifyDockWidget(self.dock, self.basis_dock)
        self.tabifyDockWidget(self.dataset_dock, self.live_dock)
        self.tabifyDockWidget(self.energy_dock, self.scatter_dock)
        self.dock.raise_()
        self.dataset_dock.raise_()
        self.energy_dock.raise_()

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

    def _dock(self, title, name, widget, scroll=False, area=QtCore.Qt.RightDockWidgetArea):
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

    # ---- actions and menus ---------------------------------------------------------
    def _build_actions(self) -> None:
        A = QtGui.QAction
        KS = QtGui.QKeySequence
        file_menu = self.menuBar().addMenu("&File")
        self.act_open = A("&Open...", self, shortcut=KS.Open, triggered=self.open_dialog)
        self.act_open.setStatusTip("Open a project, model, fit result, point cloud or depth image")
        self.act_open_folder = A("Open &Folder...", self, shortcut="Ctrl+Shift+O",
                                 triggered=self.open_folder_dialog)
        self.act_open_folder.setStatusTip("Open a recording folder or a dataset folder")
        self.act_save = A("&Save Project", self, shortcut=KS.Save, triggered=self.save_project)
        self.act_save_as = A("Save Project &As...", self, shortcut=KS.SaveAs,
                             triggered=self.save_project_as)
        self.act_export = A("&Export...", self, shortcut="Ctrl+E", triggered=self.export_dialog)
        self.act_export.setStatusTip("Export the subject's hand (GLB, OBJ, PLY), its parameters "
                                     "(JSON, CSV) or the model")
        self.act_quit = A("&Quit", self, shortcut=KS.Quit, triggered=self.close)
        self.act_open_report = A("Open &evaluation report...", self,
                                 triggered=self.open_report_dialog)
        self.act_open_report.setStatusTip("Open a folder written by `handstudio eval --out "
                                          "REPORT` (error table, claims, figures)")
        file_menu.addAction(self.act_open)
        file_menu.addAction(self.act_open_folder)
        file_menu.addAction(self.act_open_report)
        self.recent_menu = file_menu.addMenu("Open &Recent")
        self.recent_menu.aboutToShow.connect(self._fill_recent_menu)
        self._fill_recent_menu()
        file_menu.addSeparator()
        file_menu.addAction(self.act_save)
        file_menu.addAction(self.act_save_as)
        file_menu.addAction(self.act_export)
        file_menu.addSeparator()
        file_menu.addAction(self.act_quit)

        edit_menu = self.menuBar().addMenu("&Edit")
        self.act_undo = self.undo_stack.createUndoAction(self, "&Undo")
        self.act_undo.setShortcut(KS.Undo)
        self.act_redo = self.undo_stack.createRedoAction(self, "&Redo")
        self.act_redo.setShortcut(KS.Redo)
        edit_menu.addAction(self.act_undo)
        edit_menu.addAction(self.act_redo)

        view_menu = self.menuBar().addMenu("&View")
        self.view_menu = view_menu
        self.act_control_mesh = A("&Control mesh", self, checkable=True, shortcut="Ctrl+M")
        self.act_control_mesh.toggled.connect(self._on_control_mesh)
        self.act_skeleton = A("&Skeleton", self, checkable=True, shortcut="Ctrl+K")
        self.act_skeleton.toggled.connect(self._on_skeleton)
        self.act_correspondences = A("C&orrespondences", self, checkable=True, shortcut="Ctrl+L")
        self.act_correspondences.toggled.connect(self._on_correspondences)
        self.act_reset_camera = A(
            "Reset &camera", self, shortcut="Ctrl+R",
            triggered=lambda: self.view.view_from(HAND_VIEW_DIRECTION, HAND_VIEW_UP))
        self.act_camera_view = A("View from the &depth camera", self, shortcut="Ctrl+D",
                                 triggered=lambda: self.view.view_from(*CAMERA_VIEW))
        self.act_reset_pose = A("Reset &pose and shape", self,
                                triggered=lambda: self.panel._user_reset())
        for a in (self.act_control_mesh, self.act_skeleton, self.act_correspondences):
            view_menu.addAction(a)
        view_menu.addSeparator()
        view_menu.addAction(self.act_reset_camera)
        view_menu.addAction(self.act_camera_view)
        view_menu.addAction(self.act_reset_pose)
        view_menu.addSeparator()
        for d in (self.dataset_dock, self.dock, self.fit_dock, self.energy_dock,
                  self.live_dock, self.basis_dock, self.scatter_dock):
            view_menu.addAction(d.toggleViewAction())

        fit_menu = self.menuBar().addMenu("F&it")
        self.act_gizmo = A("&Align handle", self, checkable=True, shortcut="Ctrl+G")
        self.act_gizmo.toggled.connect(self._on_gizmo)
        self.act_auto_align = A("A&uto align", self, shortcut="Ctrl+Shift+A",
                                triggered=self.auto_align)
        self.act_fit = A("&Fit subject", self, shortcut="Ctrl+Return", triggered=self.start_fit)
        self.act_cancel = A("&Cancel fit", self, shortcut="Esc", triggered=self.cancel_fit)
        self.act_cancel.setEnabled(False)
        for a in (self.act_gizmo, self.act_auto_align, self.act_fit, self.act_cancel):
            fit_menu.addAction(a)
        fit_menu.addSeparator()
        self.act_train = A("&Train model on dataset...", self, triggered=self.train_dialog)
        self.act_train.setStatusTip("Learn a shape model (K basis meshes) from every subject "
                                    "in the dataset panel (Algorithm 1), in the background")
        fit_menu.addAction(self.act_train)

        help_menu = self.menuBar().addMenu("&Help")
        self.act_about = A("&About HandStudio", self, triggered=self.about)
        help_menu.addAction(self.act_about)

    def _on_control_mesh(self, on: bool) -> None:
        blocked = self.panel.control_mesh_check.blockSignals(True)
        self.panel.control_mesh_check.setChecked(on)
        self.panel.control_mesh_check.blockSignals(blocked)
        self.update_now()

    def _on_skeleton(self, on: bool) -> None:
        blocked = self.panel.skeleton_check.blockSignals(True)
        self.panel.skeleton_check.setChecked(on)
        self.panel.skeleton_check.blockSignals(blocked)
        self.view.set_hand_opacity(SKELETON_SURFACE_OPACITY if on else 1.0)
        self.update_now()

    def _on_correspondences(self, on: bool) -> None:
        check = self.fit_panel.correspondences_check
        blocked = check.blockSignals(True)
        check.setChecked(on)
        check.blockSignals(blocked)
        self.update_now()

    def about(self) -> None:
        QtWidgets.QMessageBox.about(
            self, "About HandStudio",
            "<b>HandStudio</b><br>A parametric hand model (shape basis, skeleton, linear "
            "blend skinning, Loop subdivision limit surface) after Khamis et al., "
            "<i>Learning an Efficient Model of Hand Shape Variation from Depth Images</i>, "
            "CVPR 2015.<br><br>Template hand derived from the WebXR generic-hand asset "
            "(MIT licence, Copyright (c) 2019 Amazon).")

    def _warn(self, title: str, text: str) -> None:
        self.statusBar().showMessage(text.splitlines()[0] if text else title, 10000)
        QtWidgets.QMessageBox.warning(self, title, text)

    # ---- model and posing ----------------------------------------------------------
    def set_model(self, model, source: str = "model") -> None:
        """Show a HandModel: rebuild the sliders and the limit-mesh operator."""
        operator, faces = _limit_operator(np.ascontiguousarray(model.faces, np.int64).tobytes(),
                                          model.n_vertices, self.level)
        self.model = model
        self.source = source
        self.surface_operator = operator
        self.surface_faces = faces
        if self.level > LIVE_LEVEL:              # the live-draw level, ready before a fit
            _limit_operator(np.ascontiguousarray(model.faces, np.int64).tobytes(),
                            model.n_vertices, LIVE_LEVEL)
        if self.panel.model is not model:
            self.panel.set_model(model)
        self.undo_stack.clear()                  # edits of another model's DOFs
        self._state = (self.panel.theta(), self.panel.beta())
        std = np.asarray(model.meta.get("beta_std", np.ones(model.K)), float).ravel()
        self.basis_panel.set_K(model.K, float(np.max(std[1:])) if model.K > 1 and
                               std.shape == (model.K,) else 1.0)
        self.view.clear("hand")
        self.update_now()
        self.view.view_from(HAND_VIEW_DIRECTION, HAND_VIEW_UP)
        self.statusBar().showMessage(f"Loaded {source}", 5000)

    # ---- undoable edits -------------------------------------------------------------
    def _on_edited(self, key: str) -> None:
        if self._applying:
            return
        new = (self.panel.theta(), self.panel.beta())
        old = self._state
        self._state = new
        self.undo_stack.push(PoseEdit(self, old, new, key))

    def edit_pose(self, theta, beta, key: str, text: str | None = None) -> None:
        """Set (theta, beta) as one undoable edit named `key` (handle drags merge); `text`
        is the undo menu's label (default "Change <key>")."""
        old = self._state
        self.apply_pose(theta, beta)
        self.undo_stack.push(PoseEdit(self, old, self._state, key, text))

    def dragging(self, key: str) -> bool:
        """Is the edit `key` being dragged right now (a slider, or the align handle)?"""
        if key == "handle":
            return self._gizmo_drag is not None
        if self.finger_handles.is_dragging(key):     # a fingertip / joint handle (app.align)
            return True
        return self.panel_row_down(key)

    def panel_row_down(self, key: str) -> bool:
        """Is the slider `key` being dragged right now?"""
        try:
            return self.panel.row(key).slider.isSliderDown()
        except KeyError:
            return False

    def apply_pose(self, theta, beta) -> None:
        """Set the panel to (theta, beta) without recording an edit (undo/redo)."""
        self._applying = True
        try:
            self.panel.set_theta(theta)
            self.panel.set_beta(beta)
        finally:
            self._applying = False
        self._state = (self.panel.theta(), self.panel.beta())
        if self.act_gizmo.isChecked() and self._gizmo_drag is None:
            QtCore.QTimer.singleShot(0, self._place_gizmo)

    def schedule_update(self) -> None:
        """Coalesce slider moves: re-pose once per event-loop turn."""
        if not self._update_pending:
            self._update_pending = True
            QtCore.QTimer.singleShot(0, self._scheduled_update)

    def _scheduled_update(self) -> None:
        if self._update_pending:          # not already drawn by a direct update_now()
            self.update_now()

    def _shown_params(self):
        """(theta, beta, surface scalars or None) of the hand to draw now."""
        if self.basis_panel.active():
            k = self.basis_panel.k() - 1
            beta = self.model.default_beta()
            beta[k] = self.basis_panel.t()
            magnitude = 1000.0 * np.linalg.norm(self.model.V[k], axis=1)     # (M,) mm
            return self.panel.theta(), beta, self.surface_operator @ magnitude
        if self._override is not None:
            return self._override[1], self._override[2], None
        return self.panel.theta(), self.panel.beta(), None

    def _draw_surface(self, scalars):
        """(operator (N, M), faces (F, 3), level) of the limit mesh to draw now: while a fit's
        live iterate or the tracked pose is shown (redrawn ~10 times a second), the lighter
        level LIVE_LEVEL (9k triangles instead of 37k: a software-OpenGL render of level 2
        takes 50-130 ms and would stall the event loop); otherwise self.level."""
        if self._override is not None and scalars is None and self.level > LIVE_LEVEL:
            operator, faces = _limit_operator(
                np.ascontiguousarray(self.model.faces, np.int64).tobytes(),
                self.model.n_vertices, LIVE_LEVEL)
            return operator, faces, LIVE_LEVEL
        return self.surface_operator, self.surface_faces, self.level

    def update_now(self) -> None:
        """Pose the model and refresh every shown layer (hand, points, correspondences)."""
        from handstudio.engine.model.kinematics import pose_vertices, posed_joints

        self._update_pending = False
        if self._closing:
            return
        t0 = time.perf_counter()
        theta, beta, scalars = self._shown_params()
        P = pose_vertices(self.model, theta, beta)               # (M, 3)
        operator, faces, level = self._draw_surface(scalars)
        S = operator @ P                                         # (N, 3) limit mesh
        self.posed_vertices, self.surface_vertices = P, S
        self.shown_theta, self.shown_beta, self.shown_level = theta, beta, level
        self.view.set_fast(self._override is not None and scalars is None)   # live frames
        if scalars is None:
            self.view.show_hand(S, faces, render=False)
        else:
            self.view.show_hand(S, faces, scalars=scalars,
                                clim=(0.0, max(float(scalars.max()), 1e-6)), cmap="viridis",
                                scalar_title=BASIS_TITLE, render=False)
        self.view.show_control_mesh(P, self.model.faces, self.act_control_mesh.isChecked(),
                                    render=False)
        if self.act_skeleton.isChecked():
            joints = posed_joints(self.model, theta, beta)
            self.view.show_skeleton(joints, self.model.parents, True, render=False)
        else:
            self.view.show_skeleton(None, None, False, render=False)
        self._show_data_layers(P)
        self.finger_handles.refresh(theta, beta)                 # drag handles on the joints
        self.last_compute_ms = 1000.0 * (time.perf_counter() - t0)
        self.view.render()
        self.last_update_ms = 1000.0 * (time.perf_counter() - t0)
        self.status_label.setText(
            f"{self.source}: {self.model.n_vertices} control vertices, "
            f"{len(faces)} surface triangles (level {level}), "
            f"pose {self.last_compute_ms:.1f} ms + render "
            f"{self.last_update_ms - self.last_compute_ms:.1f} ms")

    def _current_result(self):
        """(FitResult, frame index) when the shown frame's subject was fitted with a model of
        this topology, else (None, None)."""
        if self.current is None or self.live_source is not None:
            return None, None
        si, fi = self.current
        if not 0 <= si < len(self.session.subjects):
            return None, None
        res = self.session.subjects[si].result
        if res is None or fi < 0 or fi >= res.n_frames:
            return None, None
        if res.model.n_vertices != self.model.n_vertices or \
                not np.array_equal(res.model.faces, self.model.faces):
            return None, None
        return res, fi

    def _show_data_layers(self, P) -> None:
        if self.frame is None:
            self.view.show_segments("correspondences", None, None, render=False)
            return
        res, fi = self._current_result()
        pts = self.frame.points
        if res is not None and len(res.points[fi]) == len(pts) and \
                self.fit_panel.residuals_check.isChecked():
            d = 1000.0 * np.asarray(res.distances[fi], float)
            hi = max(5.0, float(np.percentile(d, 95))) if len(d) else 5.0
            self.view.show_cloud(pts, scalars=d, clim=(0.0, hi), cmap="plasma",
                                 scalar_title=RESIDUAL_TITLE, render=False)
        else:
            self.view.show_cloud(pts, render=False)
        if res is not None and self.act_correspondences.isChecked() and \
                len(res.points[fi]) == len(pts):
            from handstudio.engine.surface.loop import surface_for

            surf = surface_for(self.model.faces, self.model.n_vertices)
            on_surface = surf.evaluate(res.faces[fi], res.barys[fi], P).points
            self.view.show_segments("correspondences", pts, on_surface, render=False)
        else:
            self.view.show_segments("correspondences", None, None, render=False)

    # ---- frames, subjects, files ---------------------------------------------------
    def show_frame(self, frame) -> None:
        """Show an engine Frame's points (camera frame, metres) and look from the camera."""
        first = self.frame is None
        self.frame = frame
        self.update_now()
        if first:
            self.view.view_from(*CAMERA_VIEW)
        self.statusBar().showMessage(f"{len(frame.points)} points from {frame.source}", 10000)

    def select_frame(self, subject: int, frame: int) -> bool:
        """Show frame `frame` of subject `subject` (and its fitted pose, if fitted)."""
        entry = self.session.subjects[subject]
        try:
            fr = entry.frames[frame].load()
        except HandStudioError as exc:
            self._warn("Could not load frame", str(exc))
            return False
        other_subject = self.current is not None and self.current[0] != subject
        self.current = (subject, frame)
        self.dataset_panel.select(subject, frame, emit=False)
        self._show_fit_report(subject)
        res = entry.result
        fitted = res is not None and frame < res.n_frames
        if fitted and self._override is None:
            self.apply_pose(res.thetas[frame], res.beta)
        if other_subject and self.frame is not None and len(fr.points):
            # another subject's points may be elsewhere: frame them (with the hand, unless
            # it is fitted to them), set before show_frame's one draw
            pts = fr.points if fitted or self.surface_vertices is None else np.vstack(
                [fr.points, self.surface_vertices])
            self.frame_on_points(render=False, points=pts)
        self.show_frame(fr)
        return True

    def select_subject(self, subject: int) -> None:
        entry = self.session.subjects[subject]
        if entry.frames:
            self.select_frame(subject, 0)
        else:
            self.current = (subject, -1)
            self._show_fit_report(subject)

    def current_subject(self):
        """Index of the subject that Fit/Capture act on, or None."""
        if self.current is not None and 0 <= self.current[0] < len(self.session.subjects):
            return self.current[0]
        return self.dataset_panel.current_subject()

    def is_modified(self) -> bool:
        """Unsaved changes: edits since the last save/open, or new subjects/frames/results."""
        return self._session_dirty or not self.undo_stack.isClean()

    def autosave(self) -> bool:
        """Write the project's autosave (engine.files.project.save_autosave) if it has a file and
        unsaved changes; a crash then leaves them for recovery on the next open."""
        from handstudio.engine.files.project import save_autosave

        if self.project_path is None or not self.is_modified() or self.fit_worker is not None:
            return False
        try:
            save_autosave(self.to_project(), self.project_path)
        except (HandStudioError, OSError) as exc:
            self.statusBar().showMessage(f"Autosave failed: {exc}", 10000)
            return False
        return True

    def _added(self, indices, select_frame: int = 0) -> None:
        self._session_dirty = True
        self.dataset_panel.refresh()
        self._refresh_scatter()
        if indices:
            si = indices[0]
            if self.session.subjects[si].frames:
                self.select_frame(si, min(select_frame, len(self.session.subjects[si].frames) - 1))

    def add_file_frame(self, ref) -> None:
        """Add a loaded frame to the "Opened files" subject and show it."""
        si = self.session.subject_named(sess.LOOSE_SUBJECT)
        self.session.subjects[si].frames.append(ref)
        self._added([si], len(self.session.subjects[si].frames) - 1)

    def open_result_entry(self, entry) -> None:
        """A fitted subject from a result file: its model, frames, residuals, pose."""
        res = entry.result
        if res.model is not self.model:
            self.set_model(res.model, source=f"model of {Path(entry.path).name}")
        idx = self.session.add([entry])
        self.current = None
        self._added(idx)
        self.view.view_from(*CAMERA_VIEW)

    def open_folder(self, path) -> bool:
        """Open a recording folder (one subject) or a dataset folder (its subjects)."""
        path = Path(path)
        try:
            entries = sess.entries_for_folder(path)
        except HandStudioError as exc:
            self._warn("Could not open folder", str(exc))
            return False
        self._added(self.session.add(entries))
        self._add_recent(path)
        return True

    def open_report(self, path) -> bool:
        """Show an evaluation report folder (`handstudio eval --out`) in the "Evaluation
        report" dock; a bad folder shows a message naming it."""
        from handstudio.app.panels.report_panel import ReportPanel, load_report

        path = Path(path)
        try:
            rep = load_report(path)
        except HandStudioError as exc:
            self._warn("Could not open evaluation report", str(exc))
            return False
        if getattr(self, "report_dock", None) is None:
            self.report_panel = ReportPanel()
            self.report_dock = self._dock("Evaluation report", "report_dock", self.report_panel,
                                          area=QtCore.Qt.RightDockWidgetArea)
            self.report_dock.setFloating(False)
            # a tab of the right column, its whole height (below the Pose dock it got a
            # strip: the table 1.5 rows high, the figures hidden)
            self.tabifyDockWidget(self.dock, self.report_dock)
            self.view_menu.addAction(self.report_dock.toggleViewAction())
        self.report_panel.set_report(path, rep)
        self.report_dock.show()
        self.report_dock.raise_()
        self._add_recent(path)
        self.statusBar().showMessage(f"Opened evaluation report {path}", 5000)
        return True

    def open_report_dialog(self) -> None:
        path = QtWidgets.QFileDialog.getExistingDirectory(
            self, "Open evaluation report folder (handstudio eval --out)")
        if path:
            self.open_report(path)

    def open_dialog(self) -> None:
        path, _ = QtWidgets.QFileDialog.getOpenFileName(self, "Open", "", OPEN_FILTER)
        if path:
            self.open_path(path)

    def open_folder_dialog(self) -> None:
        path = QtWidgets.QFileDialog.getExistingDirectory(self, "Open recording or dataset folder")
        if path:
            self.open_folder(path)

    def open_path(self, path) -> bool:
        """Open a file by its suffix (a folder as a recording/dataset); on failure show a
        message naming it and keep the state."""
        path = Path(path)
        if path.is_dir():
            from handstudio.app.panels.report_panel import is_report_folder

            if is_report_folder(path):
                return self.open_report(path)
            return self.open_folder(path)
        try:
            opener = OPENERS.get(path.suffix.lower())
            if opener is None:
                raise HandStudioError(f"{path}: HandStudio cannot open '{path.suffix}' files "
                                      f"(it opens: {', '.join(sorted(OPENERS))} and folders)")
            if not path.exists():
                raise HandStudioError(f"{path}: no such file")
            opener(self, path)
        except HandStudioError as exc:
            self._warn("Could not open file", str(exc))
            return False
        self._add_recent(path)
        return True

    # ---- projects and export (engine.files.project, engine.files.export) ------------------------
    def to_project(self):
        """The session as an engine.files.project.Project (model embedded)."""
        from handstudio.engine.files.project import FrameEntry, Project, SubjectEntry

        subjects = []
        for s in self.session.subjects:
            frames = []
            for ref in s.frames:
                if getattr(ref, "path", None):
                    frames.append(FrameEntry(path=ref.path))
                else:
                    frames.append(FrameEntry(frame=ref.load()))
            res = s.result
            subjects.append(SubjectEntry(
                name=s.name, frames=frames, group=s.group or "",
                init_thetas=None if res is None else res.init_thetas,
                thetas=None if res is None else res.thetas,
                beta=s.fitted_beta, result=res))
        settings_ = {"pose": self.panel.theta().tolist(), "beta": self.panel.beta().tolist(),
                     "schedule": self.fit_panel.schedule(),
                     "start_from_pose": self.fit_panel.use_pose_check.isChecked(),
                     "search_fingers": self.fit_panel.search_check.isChecked(),
                     "pose_every_frame": self.fit_panel.every_frame_check.isChecked()}
        return Project(model=self.model, subjects=tuple(subjects), settings=settings_)

    def set_project(self, project, path=None) -> None:
        """Replace the session by a loaded project (its model, subjects, pose)."""
        from handstudio.engine.files.project import project_model

        model = project_model(project) or self.model
        entries = []
        for s in project.subjects:
            refs = []
            for fe in s.frames:
                if fe.path is not None:
                    from handstudio.engine.data.recording import load_frame

                    ref = sess.FrameRef(Path(fe.path).name,
                                        loader=(lambda p=fe.path: load_frame(
                                            p, options=sess.DEFAULT_DEPTH_OPTIONS)),
                                        path=fe.path)
                else:
                    ref = sess.FrameRef(Path(fe.frame.source).name or "embedded frame",
                                        frame=fe.frame)
                refs.append(ref)
            entries.append(sess.SubjectEntry(s.name, refs, s.group or None, result=s.result,
                                             beta=s.beta))
        self.session.subjects[:] = entries
        self.current, self.frame = None, None
        self.view.clear("cloud")
        self.set_model(model, source=f"project {Path(path).name}" if path else "project")
        st = project.settings or {}
        pose, beta = st.get("pose"), st.get("beta")
        if pose is not None and len(pose) == model.n_dofs and beta is not None \
                and len(beta) == model.K:
            self.apply_pose(np.array(pose, float), np.array(beta, float))
        if st.get("start_from_pose") is not None:
            self.fit_panel.use_pose_check.setChecked(bool(st["start_from_pose"]))
        if st.get("search_fingers") is not None:
            self.fit_panel.search_check.setChecked(bool(st["search_fingers"]))
        if st.get("pose_every_frame") is not None:
            self.fit_panel.every_frame_check.setChecked(bool(st["pose_every_frame"]))
        self.project_path = Path(path) if path else None
        self.undo_stack.setClean()
        self._session_dirty = False
        self.dataset_panel.refresh()
        self._refresh_scatter()
        if entries and entries[0].frames:
            self.select_frame(0, 0)
        else:
            self._show_fit_report(0 if entries else None)
        self.update_now()

    def save_project(self) -> bool:
        if self.project_path is None:
            return self.save_project_as()
        return self.save_project_to(self.project_path)

    def save_project_as(self) -> bool:
        path, _ = QtWidgets.QFileDialog.getSaveFileName(
            self, "Save project", str(self.project_path or "hand.hsproj"),
            "HandStudio project (*.hsproj)")
        if not path:
            return False
        if not path.endswith(PROJECT_SUFFIX):
            path += PROJECT_SUFFIX
        return self.save_project_to(path)

    def save_project_to(self, path) -> bool:
        from handstudio.engine.files.project import discard_autosave, save_project

        try:
            save_project(path, self.to_project())
        except (HandStudioError, OSError) as exc:
            self._warn("Could not save project", f"{path}: {exc}")
            return False
        self.project_path = Path(path)
        discard_autosave(path)
        self.undo_stack.setClean()
        self._session_dirty = False
        self._add_recent(path)
        self.statusBar().showMessage(f"Saved {path}", 5000)
        return True

    def export_source(self):
        """engine.files.export.ExportSource of the current subject's fit, else the shown hand."""
        from handstudio.engine.files.source import ExportSource, source_from_result

        si = self.current_subject()
        if si is not None and self.session.subjects[si].result is not None:
            s = self.session.subjects[si]
            return source_from_result(s.result, name=s.name)
        return ExportSource(model=self.model, beta=self.panel.beta(),
                            thetas=self.panel.theta()[None], name="shown hand")

    def export_to(self, path, fmt=None, frame: int | None = None) -> bool:
        from handstudio.engine.files.export import export

        path = Path(path)
        fmt = fmt or {".glb": "glb", ".obj": "obj", ".ply": "ply", ".json": "json",
                      ".csv": "csv", ".npz": "model"}.get(path.suffix.lower())
        if frame is None:
            frame = self.current[1] if self.current is not None and self.current[1] >= 0 else 0
        try:
            src = self.export_source()
            export(src, fmt or "glb", path, frame=min(frame, max(src.n_frames - 1, 0)))
        except (HandStudioError, OSError) as exc:
            self._warn("Could not export", f"{path}: {exc}")
            return False
        self.statusBar().showMessage(f"Exported {path}", 5000)
        return True

    def export_dialog(self) -> None:
        path, _ = QtWidgets.QFileDialog.getSaveFileName(
            self, "Export", "hand.glb",
            "Rigged hand glTF (*.glb);;Posed mesh OBJ (*.obj);;Posed mesh PLY (*.ply);;"
            "Parameters JSON (*.json);;Parameters CSV (*.csv);;Model file (*.npz)")
        if path:
            self.export_to(path)

    # ---- fitting on a worker --------------------------------------------------------
    def fit_options(self, model):
        if self.fit_options_override is not None:
            return self.fit_options_override
        from handstudio.engine.fit.schedules import fit_schedule
        from handstudio.engine.fit.subject import default_options

        return default_options(model, schedule=fit_schedule(self.fit_panel.schedule()))

    def start_fit(self) -> bool:
        """Fit the current subject's frames on a worker thread."""
        if self.fit_worker is not None or self.train_worker is not None:
            return False
        si = self.current_subject()
        if si is None or not self.session.subjects[si].frames:
            self._warn("Nothing to fit", "Open frames of a subject first (File > Open Folder, "
                                         "or point clouds / depth images).")
            return False
        entry = self.session.subjects[si]
        posed = self.current[1] if self.current and self.current[0] == si else 0
        init = self.fit_panel.initial_poses(self.panel.theta(), len(entry.frames), posed)
        beta = None if isinstance(init, str) else self.panel.beta()
        w = workers.FitWorker(self.model, entry.frames, init, beta, self.fit_options(self.model),
                              process=self.fit_in_process,
                              search=self.fit_panel.search_fingers())
        w.progress.connect(self._on_fit_progress)
        w.finished.connect(self._on_fit_result)
        w.failed.connect(self._on_fit_failed)
        w.cancelled.connect(self._on_fit_cancelled)
        w.done.connect(self._on_fit_done)
        self.fit_worker = w
        self.fit_subject_index = si
        self.fit_frame_index = self.current[1] if self.current and self.current[0] == si else 0
        self.energy_plot.clear_curve()
        self.fit_panel.set_running(True)
        self.act_fit.setEnabled(False)
        self.act_cancel.setEnabled(True)
        self.progress_bar.setRange(0, 1)         # not the busy animation: each of its frames
        self.progress_bar.setValue(0)            # recomposes the window in software GL
        self.progress_bar.setVisible(True)
        self.status_cancel.setVisible(True)
        self.progress_label.setText(f"Fitting {entry.name}: starting...")
        self.fit_progress_count = 0
        self.fit_started = time.perf_counter()
        self.live_timer.start()
        workers.start(w)
        return True

    def cancel_fit(self) -> None:
        """Cancel the running fit or training (Esc, the status bar's Cancel)."""
        for w in (self.fit_worker, getattr(self, "train_worker", None)):
            if w is not None:
                w.cancel()
                self.progress_label.setText("Cancelling...")

    # ---- training over the dataset (engine.learn.trainer, on a worker) ---------------------

    def train_options(self, template, K: int, schedule: str):
        """TrainOptions for K and a schedule name: "small" (Algorithm 1 with one LocalOpt
        of 8 iterations per stage, minutes) or "standard" (Algorithm 1, 4 x 25)."""
        if self.train_options_override is not None:
            return replace(self.train_options_override, K=int(K))
        from handstudio.engine.fit.schedules import train_schedule
        from handstudio.engine.fit.subject import default_options
        from handstudio.engine.learn.trainer import TrainOptions

        sched = train_schedule(schedule)
        fit = replace(default_options(template), schedule=sched)
        return TrainOptions(K=int(K), fit=fit, schedule=sched)

    def train_dialog(self) -> bool:
        """Fit > Train model on dataset...: ask K and the schedule, then start_training."""
        K, ok = QtWidgets.QInputDialog.getInt(
            self, "Train model on dataset", "Number of basis components K:", 3, 1, 12)
        if not ok:
            return False
        sched, ok = QtWidgets.QInputDialog.getItem(
            self, "Train model on dataset", "Schedule:",
            ["small (quick, 1 x 8 iterations per stage)", "standard (Algorithm 1, 4 x 25)"],
            0, False)
        if not ok:
            return False
        return self.start_training(K, sched.split()[0])

    def train_checkpoint(self) -> Path:
        """Where training checkpoints (and so resumes after a cancel): beside the saved
        project, else in the temporary folder."""
        if self.train_checkpoint_override is not None:
            return Path(self.train_checkpoint_override)
        if self.project_path is not None:
            return Path(str(self.project_path) + ".train-checkpoint.npz")
        import tempfile

        return Path(tempfile.gettempdir()) / "handstudio-train-checkpoint.npz"

    def start_training(self, K: int = 3, schedule: str = "small") -> bool:
        """Learn a model with K components over every subject with frames in the dataset
        panel (engine.learn.trainer.train_model, init "rigid") in a child process."""
        if self.fit_worker is not None or self.train_worker is not None:
            return False
        idx = [i for i, s in enumerate(self.session.subjects) if s.frames]
        if not idx:
            self._warn("Nothing to train on", "Open a dataset first (File > Open Folder).")
            return False
        from handstudio.engine.model.template import load_template

        template = load_template()
        try:
            options = self.train_options(template, K, schedule)
        except HandStudioError as exc:
            self._warn("Could not train", str(exc))
            return False
        subs = [self.session.subjects[i] for i in idx]
        w = workers.TrainWorker(template, [s.frames for s in subs], options,
                                [s.group or "" for s in subs], [s.name for s in subs],
                                init="rigid", checkpoint_path=self.train_checkpoint())
        w.progress.connect(self._on_train_progress)
        w.finished.connect(self._on_train_result)
        w.cancelled.connect(self._on_train_cancelled)
        w.failed.connect(self._on_train_failed)
        w.done.connect(self._on_train_done)
        self.train_worker, self.train_subjects, self.train_K = w, idx, int(K)
        self.train_progress_count = 0
        self.energy_plot.clear_curve()
        self.fit_panel.set_running(True)
        for a in (self.act_fit, self.act_train):
            a.setEnabled(False)
        self.act_cancel.setEnabled(True)
        self.progress_bar.setRange(0, 0)
        self.progress_bar.setVisible(True)
        self.status_cancel.setVisible(True)
        self.progress_label.setText(f"Training K={K} on {len(idx)} subjects: starting...")
        self.train_started = time.perf_counter()
        workers.start(w)
        return True

    def _on_train_progress(self, info: dict) -> None:
        self.train_progress_count += 1
        total, step = info.get("total", 0), info.get("step", 0)
        if total:
            self.progress_bar.setRange(0, total)
            self.progress_bar.setValue(min(step, total))
        e = info.get("energy")
        self.progress_label.setText(f"Training: {info.get('stage', '')}  iteration "
                                    f"{info.get('iteration', step)}"
                                    + (f"  E={e:.4g}" if e is not None else ""))
        if e is not None:
            self.energy_plot.add_point(self.train_progress_count, e)

    def _on_train_result(self, model) -> None:
        """The learned model becomes the session's model; each trained subject's beta is
        its TrainState.betas row (its old fit result, of the previous model, is dropped)."""
        betas = np.asarray(model.meta.get("betas", []), float).reshape(-1, model.K)
        self.set_model(model, source=f"trained model (K={model.K})")
        for row, si in zip(betas, self.train_subjects):
            entry = self.session.subjects[si]
            entry.result = None
            entry.beta = row
        self._session_dirty = True
        self.dataset_panel.refresh()
        self._refresh_scatter()
        te = model.meta.get("train_error", {})
        self.last_train_seconds = time.perf_counter() - self.train_started
        self.statusBar().showMessage(
            f"Trained K={model.K} on {len(betas)} subjects: train RMSE "
            f"{te.get('rmse_mm', float('nan')):.2f} mm, MAE {te.get('mae_mm', float('nan')):.2f} mm"
            f" ({self.last_train_seconds:.0f} s)", 15000)

    def _on_train_cancelled(self) -> None:
        self.statusBar().showMessage(f"Training cancelled; run it again to resume from "
                                     f"{self.train_checkpoint()}", 15000)

    def _on_train_failed(self, message: str) -> None:
        self._warn("Training failed", message)

    def _on_train_done(self) -> None:
        self.train_worker = None
        self.fit_panel.set_running(False)
        for a in (self.act_fit, self.act_train):
            a.setEnabled(True)
        self.act_cancel.setEnabled(False)
        self.progress_bar.setVisible(False)
        self.status_cancel.setVisible(False)
        self.progress_label.setText("")

    def _on_fit_progress(self, info: dict) -> None:
        """A progress message: recorded here, shown by _draw_live (every LIVE_MS) so the
        progress bar, label, energy curve and hand repaint together, once per tick."""
        self.fit_progress_count += 1
        self._fit_info = info
        if "energy" in info:
            self.energy_plot.add_point(info.get("iteration", info.get("step", 0)),
                                       info["energy"], draw=False)
        th, beta = info.get("theta"), info.get("beta")
        if th is not None and beta is not None:
            th = np.asarray(th, float)
            f = min(self.fit_frame_index, len(th) - 1) if th.ndim == 2 else 0
            self._live_pending = (th[f] if th.ndim == 2 else th, np.asarray(beta, float))

    def _show_fit_info(self) -> None:
        info, self._fit_info = getattr(self, "_fit_info", None), None
        if info is not None:
            total, step = info.get("total", 0), info.get("step", 0)
            if total:
                self.progress_bar.setRange(0, total)
                self.progress_bar.setValue(min(step, total))
            self.progress_label.setText(f"{info.get('stage', '')}  iteration "
                                        f"{info.get('iteration', 0)}")
        self.energy_plot.flush()

    def _draw_live(self) -> None:
        """Timer (every LIVE_MS): show the newest progress and draw the newest fit iterate,
        if a new one came."""
        self._show_fit_info()
        if self._live_pending is None:
            return
        theta, beta = self._live_pending
        self._live_pending = None
        self._override = ("fit", theta, beta)
        self.live_draws += 1
        self.update_now()

    def _on_fit_result(self, res) -> None:
        self._on_fit_finished(self.fit_subject_index, res)

    def _on_fit_finished(self, si: int, res) -> None:
        self._live_pending = None
        self._override = None
        entry = self.session.subjects[si]
        entry.result = res
        self._session_dirty = True
        entry.beta = res.beta
        r = res.report
        self.last_fit_seconds = time.perf_counter() - self.fit_started
        if self.current_subject() == si:
            self._show_fit_report(si)
        self.dataset_panel.refresh()
        self._refresh_scatter()
        f = self.fit_frame_index if self.current and self.current[0] == si else 0
        self.edit_pose(res.thetas[min(f, res.n_frames - 1)], res.beta, "fit")
        # the result's draw in the next event-loop pass: the bookkeeping above repaints the
        # panels, and in software GL the two back to back held the loop > 100 ms
        self._update_pending = False          # the edit's scheduled redraw: this draw is it
        self._result_draw_pending = True
        QtCore.QTimer.singleShot(0, lambda: self._draw_fit_result(si, r))

    def _show_fit_report(self, si) -> None:
        """The fit panel's report line: the fit of subject `si` (the selected one)."""
        entry = self.session.subjects[si] if si is not None and 0 <= si < len(self.session.subjects) else None
        if entry is None or entry.result is None:
            self.fit_panel.report_label.setText("No fit yet." if entry is None else
                                                f"{entry.name}: no fit yet.")
            return
        r = entry.result.report
        self.fit_panel.report_label.setText(
            f"{entry.name}: {r.get('frames', 0)} frame(s), {r.get('n_points', 0)} points: "
            f"RMSE {r.get('rmse_mm', float('nan')):.2f} mm, MAE {r.get('mae_mm', float('nan')):.2f} mm, "
            f"{100 * r.get('within_5mm', 0):.0f}% within 5 mm; {r.get('iterations', 0)} iterations, "
            f"{r.get('seconds', 0):.1f} s ({r.get('stopped', '')}, init {r.get('init', '')})")

    def frame_on_points(self, render: bool = True, points=None) -> None:
        """Look from the depth camera at the shown frame's points (or `points` (N, 3); their
        bounds, a quarter wider each side): the fitted hand fills the view instead of the
        first view's, which also held the template wherever it started."""
        pts = self.frame.points if points is None and self.frame is not None else points
        if pts is None or not len(pts):
            return
        lo, hi = pts.min(0), pts.max(0)
        pad = np.maximum(0.25 * (hi - lo), 0.01)
        lo, hi = lo - pad, hi + pad
        self.view.view_from(*CAMERA_VIEW, bounds=(lo[0], hi[0], lo[1], hi[1], lo[2], hi[2]),
                            render=render)

    def _draw_fit_result(self, si: int, r: dict) -> None:
        self._result_draw_pending = False
        if self.current is not None and self.current[0] == si:
            self.frame_on_points(render=False)                   # the draw below renders it
            self.select_frame(si, max(self.current[1], 0))      # draws (once)
        else:
            self.update_now()
        self.statusBar().showMessage(f"Fit {r.get('stopped', '')}: RMSE "
                                     f"{r.get('rmse_mm', float('nan')):.2f} mm", 10000)

    def _on_fit_failed(self, message: str) -> None:
        self._override = None
        self._warn("Fit failed", message)

    def _on_fit_cancelled(self) -> None:
        """Cancelled before the fit had a pose (during the automatic initialisation)."""
        self._override = None
        self.statusBar().showMessage("Fit cancelled", 10000)

    def _on_fit_done(self) -> None:
        self.live_timer.stop()
        self._fit_info = None
        # after the result's draw (queued by _on_fit_finished), in a pass of its own
        QtCore.QTimer.singleShot(1, self._fit_done_ui)

    def _fit_done_ui(self) -> None:
        if self._result_draw_pending:   # the timers alone did not order the two (a
            QtCore.QTimer.singleShot(1, self._fit_done_ui)   # fresh-clone run ended undrawn)
            return
        self.energy_plot.flush()
        self.fit_worker = None
        self.fit_panel.set_running(False)
        self.act_fit.setEnabled(True)
        self.act_cancel.setEnabled(False)
        self.progress_bar.setVisible(False)
        self.status_cancel.setVisible(False)
        self.progress_label.setText("")
        if self._override is not None and self._override[0] == "fit":
            self._override = None
            self.update_now()
        elif getattr(self, "shown_level", self.level) != self.level:
            self.update_now()                    # (a failed fit) the full level again

    # ---- alignment -------------------------------------------------------------------
    def auto_align(self) -> bool:
        """engine.fit.auto_init.auto_initialize on the shown frame (on a worker); undoable."""
        if self.frame is None:
            self._warn("Nothing to align to", "Select a frame first.")
            return False
        from handstudio.engine.fit.auto_init import auto_initialize

        frame, model, beta = self.frame, self.model, self.panel.beta()
        w = workers.CallWorker(lambda: auto_initialize(model, frame.points, frame.normals, beta))
        w.finished.connect(self._on_auto_aligned)
        w.failed.connect(self._on_auto_align_failed)
        w.done.connect(self._on_aux_done)
        self._aux_workers.append(w)
        self.fit_panel.auto_button.setEnabled(False)
        self.statusBar().showMessage("Aligning the template to the points...")
        workers.start(w)
        return True

    def _on_auto_align_failed(self, message: str) -> None:
        self._warn("Auto align failed", message)

    def _on_aux_done(self) -> None:
        self._aux_workers = [w for w in self._aux_workers
                             if getattr(w, "thread_", None) is not None and w.thread_.isRunning()
                             and w is not self.sender()]
        self.fit_panel.auto_button.setEnabled(self.fit_worker is None)

    def _on_auto_aligned(self, r) -> None:
        beta = self.panel.beta()
        beta[0] = r.beta[0]
        self.edit_pose(r.theta, beta, "auto align")
        self.fit_panel.use_pose_check.setChecked(True)
        self.aligned_count = getattr(self, "aligned_count", 0) + 1
        self.statusBar().showMessage(f"Auto aligned ({r.candidates} orientations tried)", 5000)

    def _on_gizmo(self, on: bool) -> None:
        check = self.fit_panel.gizmo_check
        blocked = check.blockSignals(True)
        check.setChecked(on)
        check.blockSignals(blocked)
        if on:
            self._place_gizmo()
        else:
            self.view.hide_gizmo()

    def _hand_bounds(self):
        S = self.surface_vertices
        lo, hi = S.min(0), S.max(0)
        return (lo[0], hi[0], lo[1], hi[1], lo[2], hi[2])

    def _place_gizmo(self) -> None:
        if not self.act_gizmo.isChecked() or self._closing:
            return
        if self.view.gizmo() is None:
            self.view.show_gizmo(self._hand_bounds(), on_start=self._gizmo_start,
                                 on_move=self._gizmo_move, on_end=self._gizmo_end)
        else:
            self.view.move_gizmo(self._hand_bounds())

    def _gizmo_start(self) -> None:
        self._gizmo_drag = (self.panel.theta(), self.panel.beta())

    def _gizmo_move(self, M) -> None:
        from handstudio.app.align import apply_rigid

        if self._gizmo_drag is None:
            return
        theta0, beta = self._gizmo_drag
        self.edit_pose(apply_rigid(theta0, M), beta, "handle")
        self.fit_panel.use_pose_check.setChecked(True)
        self.update_now()

    def _gizmo_end(self, M) -> None:
        self._gizmo_move(M)
        self._gizmo_drag = None

    # ---- live sources and tracking ---------------------------------------------------
    def make_source(self, key: str, path=None):
        """An engine source for `key` ("synthetic", "replay" with a folder, "kinect2")."""
        from handstudio.engine.data.depth import DepthOptions

        options = DepthOptions(max_points=1000)
        if key == "kinect2":
            from handstudio.engine.data.sources import Kinect2Source, kinect_available

            missing = kinect_available()
            if missing is not None:
                raise HandStudioError(missing)
            return Kinect2Source(options=options)
        if key == "replay":
            from handstudio.engine.data.sources import ReplaySource

            if path is None:
                path = QtWidgets.QFileDialog.getExistingDirectory(self, "Recording to replay")
                if not path:
                    return None
            from handstudio.engine.data.recording import read_recording

            return ReplaySource(read_recording(path), options=options, loop=True)
        if key == "synthetic":
            from handstudio.engine.data.synth import SyntheticLiveSource

            return SyntheticLiveSource(frame_rate=15.0, options=options)
        raise HandStudioError(f"unknown live source {key!r}")

    def start_live(self, key: str, path=None) -> bool:
        """Start a live source and show its segmented cloud as it comes."""
        self.stop_live()
        try:
            src = self.make_source(key, path)
            if src is None:
                return False
            src.start()
        except HandStudioError as exc:
            self._warn("Could not start the live source", str(exc))
            self.live_panel.status.setText(str(exc))
            return False
        self.live_source = src
        self._last_live = None
        self.live_frames_shown = 0
        self.live_started = time.perf_counter()
        self.live_panel.select_source(key)
        self.live_panel.set_running(True)
        self.live_panel.status.setText(f"{src.name}: starting...")
        self.poll_timer.start()
        if self.live_panel.track_check.isChecked():
            self._start_tracker()
        return True

    def stop_live(self) -> None:
        self.poll_timer.stop()
        self._stop_tracker()
        if self.live_source is not None:
            self.live_source.stop()
            self.live_source = None
        self.live_panel.set_running(False)
        if self._override is not None and self._override[0] == "track":
            self._override = None
            self.update_now()

    def _poll_source(self) -> None:
        src = self.live_source
        if src is None:
            return
        if src.error:
            msg = src.error
            self.stop_live()
            self.live_panel.status.setText(f"Stopped: {msg}")
            self._warn("Live source stopped", msg)
            return
        fr = src.latest()
        if fr is None or fr is self._last_live:
            return
        self._last_live = fr
        self.live_frames_shown += 1
        self.frame = fr
        self.current = None
        self.view.show_cloud(fr.points, render=False)
        self.view.show_segments("correspondences", None, None, render=False)
        if self.live_frames_shown == 1:
            # the source's first frame: look at it from the camera (the view was on the
            # template at the origin; the live cloud, 0.5 m or more away, was out of it)
            self.frame_on_points(points=fr.points)
        if self.track_worker is not None and not self._track_busy and len(fr.points) >= 10:
            self._track_busy = True
            self.track_worker.request.emit(fr)
        self.view.render()
        rate = self.live_frames_shown / max(time.perf_counter() - self.live_started, 1e-6)
        self.live_panel.status.setText(f"{src.name}: {len(fr.points)} points, {rate:.1f} fps shown"
                                       + (f", tracked {self.tracked_count}" if self.track_worker else ""))

    def capture_frame(self) -> bool:
        """Add the newest live frame to the current subject (or "Live capture")."""
        if self.live_source is None or self._last_live is None:
            return False
        si = self.current_subject()
        if si is None:
            si = self.session.subject_named(sess.LIVE_SUBJECT)
        entry = self.session.subjects[si]
        fr = self._last_live
        entry.frames.append(sess.FrameRef(f"capture {len(entry.frames) + 1}", frame=fr))
        self._session_dirty = True
        self.dataset_panel.refresh()
        self.dataset_panel.select(si, len(entry.frames) - 1, emit=False)
        self.statusBar().showMessage(f"Captured a frame into {entry.name} "
                                     f"({len(entry.frames)} frames)", 5000)
        return True

    def _on_track_toggled(self, on: bool) -> None:
        if on and self.live_source is not None:
            self._start_tracker()
        elif not on:
            self._stop_tracker()

    def _start_tracker(self) -> None:
        if self.track_worker is not None:
            return
        si = self.current_subject()
        beta = None
        if si is not None and self.session.subjects[si].fitted_beta is not None:
            beta = self.session.subjects[si].fitted_beta
        w = workers.TrackWorker(self.model, beta)
        w.tracked.connect(self._on_tracked)
        w.failed.connect(self._on_track_failed)
        self.track_worker = w
        self._track_busy = False
        self.tracked_count = 0
        workers.start(w, run=False)

    def _stop_tracker(self) -> None:
        if self.track_worker is not None:
            workers.stop(self.track_worker)
            self.track_worker = None
        self._track_busy = False
        if self._override is not None and self._override[0] == "track":
            self._override = None
            self.update_now()                    # the full level again

    def _on_tracked(self, d: dict) -> None:
        self._track_busy = False
        if self.track_worker is None:
            return
        self.tracked_count += 1
        self.last_track = d
        self._override = ("track", np.asarray(d["theta"]), np.asarray(d["beta"]))
        self.update_now()

    def _on_track_failed(self, message: str) -> None:
        self._track_busy = False
        self.live_panel.status.setText(f"Tracking: {message.splitlines()[0]}")

    # ---- shape space -----------------------------------------------------------------
    def _refresh_scatter(self) -> None:
        idx, betas, groups = [], [], []
        for i, s in enumerate(self.session.subjects):
            b = s.fitted_beta
            if b is not None and len(b) == self.model.K:
                idx.append(i)
                betas.append(np.asarray(b, float))
                groups.append(s.group)
        self.scatter_panel.set_data(idx, np.array(betas).reshape(len(idx), self.model.K), groups)

    def show_subject_hand(self, subject: int) -> None:
        """Select a subject (from the scatter) and show its hand: its beta, its pose."""
        entry = self.session.subjects[subject]
        beta = entry.fitted_beta
        if entry.frames:
            self.select_frame(subject, 0)
        else:
            self.current = (subject, -1)
            self.dataset_panel.select(subject, -1, emit=False)
            self._show_fit_report(subject)
        if beta is not None:
            theta = entry.result.thetas[0] if entry.result is not None else self.panel.theta()
            self.edit_pose(theta, beta, "select")
        self.update_now()

    # ---- recent files (QSettings) --------------------------------------------------
    def recent_files(self) -> list:
        value = settings().value("files/recent", [])
        if isinstance(value, str):          # QSettings gives a str for one-element lists
            value = [value]
        return [str(v) for v in (value or [])]

    def _add_recent(self, path: Path) -> None:
        p = str(Path(path).resolve())
        files = [p] + [f for f in self.recent_files() if f != p]
        s = settings()
        s.setValue("files/recent", files[:MAX_RECENT])
        s.sync()
        self._fill_recent_menu()

    def clear_recent(self) -> None:
        s = settings()
        s.setValue("files/recent", [])
        s.sync()
        self._fill_recent_menu()

    def _fill_recent_menu(self) -> None:
        self.recent_menu.clear()
        files = self.recent_files()
        for i, f in enumerate(files):
            label = f"&{i + 1} {Path(f).name}" if i < 9 else Path(f).name
            act = self.recent_menu.addAction(label)
            act.setToolTip(f)
            act.setData(f)
            act.triggered.connect(lambda _c=False, f=f: self.open_path(f))
        if files:
            self.recent_menu.addSeparator()
        self.recent_menu.addAction("Clear list", self.clear_recent).setEnabled(bool(files))

    def dragEnterEvent(self, event: QtGui.QDragEnterEvent) -> None:
        if event.mimeData().hasUrls():
            event.acceptProposedAction()

    def dropEvent(self, event: QtGui.QDropEvent) -> None:
        for url in event.mimeData().urls():
            if url.isLocalFile():
                self.open_path(url.toLocalFile())
        event.acceptProposedAction()

    # ---- settings ------------------------------------------------------------------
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
        if self.is_modified() and (self.session.subjects or self.project_path is not None):
            answer = QtWidgets.QMessageBox.question(
                self, "Unsaved changes",
                "Save the project before closing?" if self.project_path is None else
                f"Save the changes to {self.project_path.name} before closing?",
                QtWidgets.QMessageBox.Save | QtWidgets.QMessageBox.Discard
                | QtWidgets.QMessageBox.Cancel, QtWidgets.QMessageBox.Save)
            if answer == QtWidgets.QMessageBox.Cancel or (
                    answer == QtWidgets.QMessageBox.Save and not self.save_project()):
                event.ignore()
                return
        if self.save_settings_on_close:
            s = settings()
            s.setValue("window/geometry", self.saveGeometry())
            s.setValue("window/state", self.saveState())
            s.sync()
        self._closing = True
        self.live_timer.stop()
        self.stop_live()
        if self.fit_worker is not None:
            workers.stop(self.fit_worker)
        if self.train_worker is not None:
            workers.stop(self.train_worker)
        for w in list(self._aux_workers):
            workers.stop(w)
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
    if path is not None:
        window.open_path(path)
    return app.exec()
