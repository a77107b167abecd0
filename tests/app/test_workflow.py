"""The app's workflow driven through the real window: open a dataset, fit on a worker
(live curve and hand, responsive window, cancel), inspect residuals and correspondences,
open a fit result, align by handle and automatically, live sources and tracking, basis
view, shape scatter, projects and export. Small synthetic data (400 points, short fits)."""
from __future__ import annotations

import time

import numpy as np
import pytest
from PySide6 import QtCore, QtWidgets

from handstudio.engine.fit.schedules import Stage

N_POINTS = 400
# the qtbot waits of the fit and cancel tests guard against a hang only (not a speed
# check): far above any wait on a slow, busy machine, below pytest's 600 s timeout
WAIT_MS = 400_000


@pytest.fixture(scope="session")
def dataset(tmp_path_factory):
    """3 synthetic subjects x 2 frames of 400 points (engine.data.synth), in the dataset layout."""
    from handstudio.app.demo import demo_dataset

    folder = tmp_path_factory.mktemp("ds") / "dataset"
    demo_dataset(folder, n_subjects=3, n_frames=2, n_points=N_POINTS, seed=3)
    return folder




def quick_options(model, iterations=6, repeats=1):
    from handstudio.engine.fit.subject import default_options

    return default_options(model, schedule=(Stage(repeats=repeats, iterations=iterations),))


def open_subject(window, dataset, subject=0):
    assert window.files.open_folder(dataset)
    window.dataset_panel.select(subject, 0)
    return window.session.subjects[subject]


def start_near_points(window, search=False):
    """Start the fit from the template moved onto the frame's centroid (no automatic
    initialisation and, unless asked, no finger search: keeps the plumbing tests fast)."""
    theta = window.panel.theta()
    theta[3:6] += window.frame.points.mean(0) - window.scene.surface_vertices.mean(0)
    window.edits.edit(theta, window.panel.beta(), "test")
    window.fit_panel.use_pose_check.setChecked(True)
    window.fit_panel.every_frame_check.setChecked(True)     # no automatic alignment either
    window.fit_panel.search_check.setChecked(search)


def test_the_pose_starts_the_frame_it_was_set_on(window, qtbot, dataset):
    """'Start the fit from this pose' gives the pose to the frame shown and leaves the
    subject's other frames to automatic alignment, unless 'for every frame' is ticked."""
    entry = open_subject(window, dataset)
    assert len(entry.frames) == 2
    window.dataset_panel.select(0, 1)                      # pose set on the second frame
    panel = window.fit_panel
    assert not panel.every_frame_check.isEnabled()
    theta = window.panel.theta()
    theta[3:6] += window.frame.points.mean(0) - window.scene.surface_vertices.mean(0)
    window.edits.edit(theta, window.panel.beta(), "test")
    panel.use_pose_check.setChecked(True)
    assert panel.every_frame_check.isEnabled() and not panel.every_frame_check.isChecked()
    window.fit.in_process = False
    assert window.fit.start()
    init = window.fit.worker.init
    assert isinstance(init, list) and init[0] is None and np.allclose(init[1], theta)
    window.fit.cancel()
    qtbot.waitUntil(lambda: window.fit.worker is None, timeout=60000)
    panel.every_frame_check.setChecked(True)
    assert np.allclose(panel.initial_poses(theta, 2, 1), theta)
    panel.use_pose_check.setChecked(False)
    assert panel.initial_poses(theta, 2, 1) == "auto"
    # saved with the project
    panel.use_pose_check.setChecked(True)
    assert window.files.to_project().settings["pose_every_frame"] is True


def run_fit(window, qtbot, timeout=90000):
    """A short fit for the tests that need a result: on a worker thread of this process
    (the app's default, a child process, is what the fit and cancel tests use)."""
    window.fit.in_process = False
    start_near_points(window)
    assert window.fit.start()
    qtbot.waitUntil(lambda: window.fit.worker is None, timeout=timeout)


def test_fit_in_a_child_draws_the_live_curve_and_hand(window, qtbot, dataset, warnings):
    """A fit in the default child process: the window shows its energy curve and hand while
    it runs (the live timer draws during the fit), then the result. How long the event loop
    may stall during a fit (goal 100 ms) is a timing: benchmarks/app_responsiveness.py
    measures it; no test asserts it."""
    entry = open_subject(window, dataset)
    window.fit.in_process = True
    window.fit.options_override = quick_options(window.model, iterations=8)
    seen = []
    assert window.fit.start()
    w = window.fit.worker
    w.progress.connect(lambda d: seen.append(d))
    assert window.jobs.progress_bar.isVisible() and window.fit_panel.cancel_button.isEnabled()
    # automatic initialisation in a child at nice 10: minutes on a busy 2-core machine
    qtbot.waitUntil(lambda: window.fit.worker is None, timeout=WAIT_MS)
    assert not warnings
    res = entry.result
    assert res is not None and res.n_frames == 2
    assert res.report["stopped"] != "cancelled"
    # the curve grew with every accepted iteration and goes down
    E = np.array(window.energy_plot.energies)
    assert len(E) >= 2 and E[-1] < E[0] and np.all(np.diff(E) <= 1e-12 * E[0])
    its = [d for d in seen if "energy" in d]
    assert len(its) == len(E)
    assert np.isfinite(window.energy_plot.curve.yData).sum() == len(E)   # all drawn by the end
    assert all(d["stage"] for d in its)
    # the hand moved on screen while fitting (state in the progress info)
    assert window.fit.live_draws >= 1
    # after the fit: the panel holds the fitted pose; residuals coloured on the points
    assert np.allclose(window.panel.theta(), res.thetas[0], atol=2e-3)
    scal = window.view.layer_scalars("cloud")
    assert scal is not None and np.allclose(scal, 1000.0 * res.distances[0])
    assert "residual (mm)" in window.view.scalar_bars()
    assert window.dataset_panel.tree.topLevelItem(0).text(3).endswith("mm")
    assert "RMSE" in window.fit_panel.report_label.text()
    assert not window.jobs.progress_bar.isVisible()


def test_dataset_panel_lists_subjects_and_frames(window, dataset, warnings):
    assert window.files.open_folder(dataset)
    s = window.session.subjects
    assert [x.name for x in s] == ["subject-000", "subject-001", "subject-002"]
    assert all(len(x.frames) == 2 for x in s) and all(x.group for x in s)
    tree = window.dataset_panel.tree
    assert tree.topLevelItemCount() == 3
    top = tree.topLevelItem(1)
    assert top.childCount() == 2 and top.text(1) == s[1].group and top.text(2) == "2"
    tree.setCurrentItem(top.child(1))               # as a click on the frame
    fr = s[1].frames[1].load()
    assert window.current == (1, 1) and len(fr.points) == N_POINTS
    assert np.allclose(window.view.layer_points("cloud"), fr.points)
    # a single recording folder is one subject; it goes into the recent list
    rec = dataset / "subject-002" / "recording"
    assert window.files.open_folder(rec)
    assert len(s) == 4 and s[3].name == "recording" and len(s[3].frames) == 2
    assert str(rec.resolve()) in window.files.recent_files()


def test_bad_folder_and_file_leave_the_session_unchanged(window, tmp_path, dataset, warnings):
    assert window.files.open_folder(dataset)
    before = [(x.name, len(x.frames)) for x in window.session.subjects]
    empty = tmp_path / "empty"
    empty.mkdir()
    assert window.files.open_folder(empty) is False
    assert warnings and "empty" in warnings[-1][1]
    bad = tmp_path / "broken.ply"
    bad.write_bytes(b"ply\nformat nonsense\n")
    assert window.files.open_path(bad) is False and "broken.ply" in warnings[-1][1]
    bad_rec = tmp_path / "rec"
    bad_rec.mkdir()
    (bad_rec / "camera.json").write_text("{not json")
    assert window.files.open_path(bad_rec) is False and "camera.json" in warnings[-1][1]
    assert [(x.name, len(x.frames)) for x in window.session.subjects] == before


def test_drop_a_folder_and_a_cloud(window, dataset, tmp_path, warnings):
    from PySide6 import QtGui

    from handstudio.engine.formats.clouds import save_points

    cloud = tmp_path / "c.ply"
    save_points(cloud, np.random.default_rng(0).normal([0, 0, 0.5], 0.03, (300, 3)))
    mime = QtCore.QMimeData()
    mime.setUrls([QtCore.QUrl.fromLocalFile(str(dataset / "subject-000")),
                  QtCore.QUrl.fromLocalFile(str(cloud))])
    pos = QtCore.QPointF(200, 200)
    ev = QtGui.QDropEvent(pos, QtCore.Qt.CopyAction, mime, QtCore.Qt.LeftButton,
                          QtCore.Qt.NoModifier)
    window.dropEvent(ev)
    names = [x.name for x in window.session.subjects]
    assert names == ["subject-000", "Opened files"] and not warnings
    assert len(window.view.layer_points("cloud")) == 300


UNENDING = 100_000                 # LM iterations of a fit that only the Cancel button ends


def _cancel_after_iterates(window, qtbot, dataset, n_iterates=2, grace=None):
    """Start a fit that does not end by itself (UNENDING iterations and no convergence test,
    tol 0) near the points, and click Cancel once the child has streamed n_iterates accepted
    iterates: the cancel always lands in the running fit, however fast the machine is.
    Returns (worker, reports, latency s; printed, never asserted)."""
    from dataclasses import replace

    open_subject(window, dataset)
    window.fit.options_override = replace(quick_options(window.model, iterations=UNENDING),
                                          tol=0.0)
    start_near_points(window)                            # no auto init: straight to LM
    assert window.fit.start()
    w = window.fit.worker
    if grace is not None:
        w.GRACE_S = grace
    reports = []
    w.progress.connect(lambda d: reports.append(d))
    qtbot.waitUntil(lambda: sum("energy" in d for d in reports) >= n_iterates, timeout=WAIT_MS)
    window.fit_panel.cancel_button.click()
    t_cancel = time.perf_counter()
    qtbot.waitUntil(lambda: window.fit.worker is None, timeout=WAIT_MS)
    return w, reports, time.perf_counter() - t_cancel


def test_cancel_stops_the_fit_and_keeps_the_best_state(window, qtbot, dataset, warnings):
    w, reports, latency = _cancel_after_iterates(window, qtbot, dataset)
    engine_ms = 1000 * (w.finished_time - w.token.time)
    print(f"\ncancel -> fit returned {engine_ms:.0f} ms; -> window shows the result "
          f"{1000 * latency:.0f} ms ({'child terminated, streamed state' if w.terminated else 'child answered'})")
    res = window.session.subjects[0].result
    assert res is not None and res.report["stopped"] == "cancelled"
    assert res.report["iterations"] < UNENDING
    assert np.all(np.isfinite(res.thetas)) and window.fit.worker is None and not warnings
    # the best state so far: no worse than the first iterate the window showed (the engine
    # alone returned its LocalOpt's starting state, before any of them)
    first = next(d["energy"] for d in reports if "energy" in d)
    assert res.report["energy"] <= first * (1 + 1e-9)
    assert res.report["iterations"] >= 1
    # residuals of that state are shown
    assert np.allclose(window.view.layer_scalars("cloud"), 1000.0 * res.distances[0])


def test_cancel_child_that_does_not_answer_shows_the_streamed_state(window, qtbot, dataset,
                                                                    warnings):
    """GRACE_S = 0: the child is terminated at once and the window shows the last iterate
    the child streamed (correspondences by the discrete update), reported as cancelled."""
    w, reports, latency = _cancel_after_iterates(window, qtbot, dataset, grace=0.0)
    assert w.terminated and not warnings
    qtbot.waitUntil(lambda: hasattr(w, "reap_seconds"), timeout=WAIT_MS)
    print(f"\nchild reaped {1000 * w.reap_seconds:.0f} ms after termination")
    res = window.session.subjects[0].result
    assert res is not None and res.report["stopped"] == "cancelled"
    last = [d for d in reports if "energy" in d][-1]
    assert np.allclose(res.thetas, last["theta"]) and np.allclose(res.beta, last["beta"])
    assert res.report["iterations"] == last["iteration"]
    assert np.allclose(res.init_thetas, next(d for d in reports if d.get("initial"))["theta"])
    assert all(len(f) == len(p) for f, p in zip(res.faces, res.points))
    assert np.all(np.isfinite(res.report["rmse_mm"]))
    assert np.allclose(window.panel.theta(), res.thetas[0], atol=2e-3)
    print(f"\ncancel with the child terminated -> window shows the result {1000 * latency:.0f} ms"
          f" (energy {res.report['energy']:.5g}, streamed {[round(d['energy'], 5) for d in reports if 'energy' in d]})")


def test_fit_from_the_pose_searches_the_fingers_first(window, qtbot, dataset, warnings):
    """'Search the fingers from this pose' (on by default, only with 'Start the fit from
    this pose'): the child runs engine.fit.auto_init.articulation_search before the fit and the
    result says so."""
    panel = window.fit_panel
    panel.use_pose_check.setChecked(False)
    assert not panel.search_check.isEnabled() and not panel.search_fingers()
    entry = open_subject(window, dataset)
    window.fit.options_override = quick_options(window.model, iterations=3)
    start_near_points(window, search=True)
    assert panel.search_check.isEnabled() and panel.search_fingers()
    assert window.fit.start()
    assert window.fit.worker.search
    given = np.array(window.fit.worker.init, float)      # the pose the fit was given
    qtbot.waitUntil(lambda: window.fit.worker is None, timeout=WAIT_MS)
    res = entry.result
    assert res is not None and not warnings
    assert res.init_method == "user+search" and res.report["init"] == "user+search"
    # the search ran: the fit started from the searched poses, not from the pose given
    # (the search realigns every hypothesis to the points, so the start moves)
    assert not np.allclose(res.init_thetas, np.broadcast_to(given, res.init_thetas.shape))
    # the project keeps the choice
    panel.search_check.setChecked(False)
    assert window.files.to_project().settings["search_fingers"] is False


def test_correspondences_and_result_file(window, qtbot, dataset, tmp_path, warnings):
    from handstudio.app import cli
    from handstudio.app.main_window import MainWindow
    from handstudio.engine.fit.result import save_result

    entry = open_subject(window, dataset)
    window.fit.options_override = quick_options(window.model, iterations=5)
    # a view that holds the points and, far to the side, the template where it started
    window.view.view_from((0.0, 0.0, -1.0), (0.0, -1.0, 0.0),
                          bounds=(-1.0, 1.0, -1.0, 1.0, 0.0, 1.5))
    run_fit(window, qtbot)
    res = entry.result
    # after the fit the view looks from the camera at the frame's points, framing them
    cam = window.view.plotter.camera
    lo, hi = window.frame.points.min(0), window.frame.points.max(0)
    assert np.linalg.norm(np.array(cam.focal_point) - 0.5 * (lo + hi)) < 0.01
    dist = np.linalg.norm(np.array(cam.position) - np.array(cam.focal_point))
    assert dist < 6 * np.linalg.norm(hi - lo)
    window.act_correspondences.setChecked(True)      # the View menu toggle
    seg = window.view.layer_points("correspondences")
    pts = res.points[0]
    assert seg.shape == (2 * len(pts), 3)
    assert np.allclose(seg[0::2], pts)
    # each segment runs from the point to its correspondence S(u): its length is the residual
    assert np.allclose(np.linalg.norm(seg[1::2] - seg[0::2], axis=1), res.distances[0], atol=1e-6)
    window.fit_panel.correspondences_check.setChecked(False)
    assert "correspondences" not in window.view.layers()
    # `handstudio RESULT` shows the same: fitted hand, points with residuals, correspondences
    path = tmp_path / "fit.npz"
    save_result(res, path)
    seen = []

    def fake_exec(*_a):
        for w in QtWidgets.QApplication.topLevelWidgets():
            if isinstance(w, MainWindow) and w.isVisible() and w is not window:
                w.act_correspondences.setChecked(True)
                seen.append((np.array(w.view.layer_scalars("cloud")),
                             w.view.layer_points("correspondences"), w.panel.theta(),
                             sorted(w.view.layers()), w.session.subjects[0].name))
                w.close()
        return 0

    qtbot_mp = pytest.MonkeyPatch()
    qtbot_mp.setattr(QtWidgets.QApplication, "exec", fake_exec)
    try:
        assert cli.main([str(path)]) == 0
    finally:
        qtbot_mp.undo()
    scal, seg2, theta, layers, name = seen[-1]
    assert name == "fit" and {"cloud", "hand", "correspondences"} <= set(layers)
    assert np.allclose(scal, 1000 * res.distances[0])
    assert np.allclose(theta, res.thetas[0])
    assert np.allclose(seg2, seg, atol=1e-9)


def _drag(view, start, end, steps=6):
    """Drag with the left button in the VTK interactor, display coordinates (y up)."""
    iren = view.plotter.iren.interactor
    x0, y0 = (int(round(v)) for v in start)
    x1, y1 = (int(round(v)) for v in end)
    iren.SetEventInformation(x0, y0, 0, 0, "\0", 0, None)
    iren.MouseMoveEvent()
    iren.LeftButtonPressEvent()
    for i in range(1, steps + 1):
        t = i / steps
        iren.SetEventInformation(int(x0 + t * (x1 - x0)), int(y0 + t * (y1 - y0)), 0, 0, "\0", 0, None)
        iren.MouseMoveEvent()
    iren.LeftButtonReleaseEvent()


@pytest.mark.parametrize("draw_first", [False, True])
def test_the_fit_ends_only_after_its_result_is_drawn(window, qtbot, dataset, draw_first):
    """The fit's end (worker None, buttons back) comes after the result's draw, each in an
    event-loop pass of its own, whether the worker's `finished` arrives before the draw has
    run or after it."""
    from handstudio.engine.model.kinematics import pose_vertices

    open_subject(window, dataset)
    window.fit.options_override = quick_options(window.model, iterations=2)
    run_fit(window, qtbot)
    fit, si = window.fit, window.current[0]
    res = window.session.subjects[si].result
    events = []
    real_draw = fit._draw_result
    fit._draw_result = lambda *a: (events.append(("draw", fit.running)), real_draw(*a))
    window.jobs.running_changed.connect(lambda on: events.append(("running", on)))
    fit.worker = "running"                            # as start() leaves it
    window.jobs.begin(fit, "Fitting", True)
    window.view.view_from((0.0, 0.0, -1.0), bounds=(-1.0, 1.0, -1.0, 1.0, 0.0, 1.5))
    fit.on_returned(res)                              # the worker's returned, then finished
    assert events == [("running", True)]              # the draw is in a pass of its own
    if draw_first:
        qtbot.waitUntil(lambda: len(events) == 2, timeout=5000)
    fit.on_finished()
    assert fit.running                                # not ended in the same pass
    qtbot.waitUntil(lambda: not fit.running, timeout=5000)
    assert events == [("running", True), ("draw", True), ("running", False)]
    lo, hi = window.frame.points.min(0), window.frame.points.max(0)
    assert np.allclose(window.view.plotter.camera.focal_point, 0.5 * (lo + hi), atol=0.01)
    expect = window.scene.surface_operator @ pose_vertices(window.model, res.thetas[0], res.beta)
    assert np.allclose(window.view.layer_points("hand"), expect, atol=1e-9)
    assert window.act_fit.isEnabled() and not window.act_cancel.isEnabled()


def test_align_handle_drag_moves_the_hand_as_one_undo_step(window, qtbot):
    window.act_gizmo.setChecked(True)
    assert window.view.gizmo() is not None and window.fit_panel.gizmo_check.isChecked()
    before_theta = window.panel.theta()
    before = window.view.layer_points("hand")
    n_undo = window.undo_stack.count()
    centre = before.mean(0)
    # the box's centre handle sits at the centre of the hand's bounds
    lo, hi = before.min(0), before.max(0)
    c = 0.5 * (lo + hi)
    x, y = window.view.display_position(c)
    _drag(window.view, (x, y), (x + 60, y + 25))
    window.scene.update_now()
    after_theta = window.panel.theta()
    moved = window.view.layer_points("hand") - before
    assert np.linalg.norm(after_theta[3:6] - before_theta[3:6]) > 0.005    # translated
    assert np.allclose(after_theta[6:], before_theta[6:])                   # joints untouched
    assert np.allclose(after_theta[:3], before_theta[:3], atol=1e-9)        # no rotation
    assert np.allclose(moved, moved.mean(0), atol=1e-6)                     # rigid shift
    assert window.undo_stack.count() == n_undo + 1                         # one drag, one step
    assert window.fit_panel.use_pose_check.isChecked()                      # used as init
    window.act_undo.trigger()
    window.scene.update_now()
    assert np.allclose(window.panel.theta(), before_theta)
    assert np.allclose(window.view.layer_points("hand"), before, atol=1e-9)
    del centre


def test_rigid_handle_transform_composes_with_the_pose():
    from scipy.spatial.transform import Rotation

    from handstudio.app.handle_drags import apply_rigid
    from handstudio.engine.model.kinematics import pose_vertices
    from handstudio.engine.model.template import load_template

    m = load_template()
    theta = np.zeros(m.n_dofs)
    theta[:3] = [0.3, -0.5, 0.2]
    theta[3:6] = [0.02, -0.01, 0.6]
    theta[14] = 0.4
    M = np.eye(4)
    M[:3, :3] = Rotation.from_rotvec([0.1, 0.4, -0.3]).as_matrix()
    M[:3, 3] = [0.05, 0.01, -0.02]
    P = pose_vertices(m, theta)
    P2 = pose_vertices(m, apply_rigid(theta, M))
    assert np.allclose(P2, P @ M[:3, :3].T + M[:3, 3], atol=1e-9)


def test_auto_align_on_the_frame_is_undoable(window, qtbot, dataset):
    from scipy.spatial import cKDTree

    open_subject(window, dataset)
    fr = window.frame
    n_undo = window.undo_stack.count()
    assert window.align.start()
    qtbot.waitUntil(lambda: window.align.aligned_count == 1, timeout=60000)
    window.scene.update_now()
    d, _ = cKDTree(window.scene.surface_vertices).query(fr.points)
    assert np.median(d) < 0.012, np.median(d)         # the template sits on the points
    assert window.undo_stack.count() == n_undo + 1
    assert window.fit_panel.use_pose_check.isChecked()
    window.act_undo.trigger()
    assert np.allclose(window.panel.theta()[:6], 0.0)


def test_live_replay_capture_and_tracking(window, qtbot, dataset, warnings):
    rec = dataset / "subject-000" / "recording"
    assert window.live.start("replay", path=rec)
    qtbot.waitUntil(lambda: window.live.frames_shown >= 2, timeout=20000)
    assert "cloud" in window.view.layers() and window.live_panel.stop_button.isEnabled()
    assert window.live.capture()
    live = window.session.subjects[window.session.find("Live capture")]
    assert len(live.frames) == 1 and len(live.frames[0].load().points) == N_POINTS
    before = window.view.layer_points("hand")
    window.live_panel.track_check.setChecked(True)
    qtbot.waitUntil(lambda: window.live.tracked_count >= 2, timeout=60000)
    assert np.isfinite(window.live.last_track["rmse_mm"])
    after = window.view.layer_points("hand")        # the tracked hand, on the live level
    assert window.scene.shown_level == 1 and len(after) < len(before)
    assert len(after) != len(before) or not np.allclose(after, before)
    window.live_panel.stop_button.click()
    assert window.live.source is None and window.live.tracker is None
    assert len(window.view.layer_points("hand")) == len(before)     # the full level again
    assert not warnings


def test_kinect_without_driver_says_what_to_install(window, warnings):
    from handstudio.engine.data.sources import kinect_available

    if kinect_available() is None:
        pytest.skip("pylibfreenect2 is installed here")
    assert window.live.start("kinect2") is False
    assert "libfreenect2" in warnings[-1][1]
    assert window.live.source is None and "libfreenect2" in window.live_panel.status.text()


def test_synthetic_live_source(window, qtbot, warnings):
    assert window.live.start("synthetic")
    qtbot.waitUntil(lambda: window.live.frames_shown >= 2, timeout=30000)
    assert len(window.view.layer_points("cloud")) > 50
    window.live.stop()
    assert not warnings


def test_basis_view_shows_component_with_colour_bar(window, qtbot):
    from handstudio.app.demo import demo_basis_model
    from handstudio.engine.model.kinematics import pose_vertices

    model = demo_basis_model(window.model)
    window.set_model(model, source="demo basis")
    bp = window.basis_panel
    assert bp.k_spin.minimum() == 2 and bp.k_spin.maximum() == 3
    bp.show_check.setChecked(True)
    bp.k_spin.setValue(2)
    bp.set_t(0.8)
    window.scene.update_now()
    A = window.scene.surface_operator
    beta = np.array([1.0, bp.t(), 0.0])
    assert bp.t() == pytest.approx(0.8)
    expect = A @ pose_vertices(model, window.panel.theta(), beta)
    assert np.allclose(window.view.layer_points("hand"), expect, atol=1e-9)
    mag = A @ (1000 * np.linalg.norm(model.V[1], axis=1))
    assert np.allclose(window.view.layer_scalars("hand"), mag)
    from handstudio.app.scene import BASIS_TITLE

    assert BASIS_TITLE in window.view.scalar_bars()
    bp.k_spin.setValue(3)
    window.scene.update_now()
    mag3 = A @ (1000 * np.linalg.norm(model.V[2], axis=1))
    assert np.allclose(window.view.layer_scalars("hand"), mag3)
    bp.show_check.setChecked(False)
    window.scene.update_now()
    assert window.view.layer_scalars("hand") is None
    assert BASIS_TITLE not in window.view.scalar_bars()


def _scatter_session(window):
    from handstudio.app import session as sess
    from handstudio.app.demo import demo_basis_model

    model = demo_basis_model(window.model)
    window.set_model(model, source="demo basis")
    rng = np.random.default_rng(1)
    entries = []
    for i, g in enumerate(["woman", "man", "man", "child", "woman", "man"]):
        beta = np.array([rng.uniform(0.85, 1.15), rng.normal(), rng.normal()])
        entries.append(sess.SubjectEntry(f"s{i}", [], g, beta=beta))
    window.session.add(entries)
    window.dataset_panel.refresh()
    window.dataset.refresh_scatter()
    return entries


def test_beta_scatter_axes_groups_and_click(window, qtbot):
    from handstudio.app.panels.scatter_panel import group_colors, principal_axes

    entries = _scatter_session(window)
    sp = window.scatter_panel
    # one item per group, coloured in the order the dataset lists the groups
    colors = group_colors([e.group for e in entries])
    assert list(colors) == ["woman", "man", "child"] and len(sp.items) == 3
    for item, rgb in zip(sp.items, colors.values()):
        assert item.opts["brush"].color().getRgb()[:3] == rgb
    B = np.array([e.beta for e in entries])
    assert sp.axes() == (2, 3) and np.allclose(sp.coords, B[:, [1, 2]])   # the default
    sp.mode_combo.setCurrentIndex(sp.mode_combo.findData("pca"))
    assert np.allclose(sp.coords, principal_axes(B))
    sp.mode_combo.setCurrentIndex(sp.mode_combo.findData("pair"))
    sp.x_spin.setValue(1)
    sp.y_spin.setValue(3)
    assert np.allclose(sp.coords, B[:, [0, 2]])
    # marker size grows with beta_1
    sizes = {int(p.data()): p.size() for it in sp.items for p in it.points()}
    order = np.argsort(B[:, 0])
    assert sizes[int(order[0])] < sizes[int(order[-1])]
    # hovering a marker names the subject
    assert sp._tip(data=4).startswith("s4 (woman)")
    # a click on subject 4's marker: the scatter item finds the point under the cursor and
    # emits sigClicked as pyqtgraph does for a mouse click there
    target = 4
    item = next(it for it in sp.items if target in [int(p.data()) for p in it.points()])
    hit = item.pointsAt(QtCore.QPointF(*sp.coords[target]))
    assert int(hit[0].data()) == target            # the marker under the cursor
    item.sigClicked.emit(item, hit, None)
    assert sp.selected == target
    assert window.current == (target, -1)
    assert np.allclose(window.panel.beta(), B[target])


def test_project_save_reopen_and_corrupt_project(window, qtbot, dataset, tmp_path, warnings):
    from handstudio.app.main_window import MainWindow

    entry = open_subject(window, dataset)
    window.fit.options_override = quick_options(window.model, iterations=4)
    run_fit(window, qtbot)
    path = tmp_path / "p.hsproj"
    assert window.files.save_to(path) and window.undo_stack.isClean()
    w2 = MainWindow()
    qtbot.addWidget(w2)
    w2.show()
    assert w2.files.open_path(path)
    s2 = w2.session.subjects
    assert [x.name for x in s2] == [x.name for x in window.session.subjects]
    assert np.allclose(s2[0].result.beta, entry.result.beta)
    assert np.allclose(s2[0].result.thetas, entry.result.thetas)
    assert np.allclose(w2.panel.theta(), window.panel.theta())
    assert np.allclose(s2[1].frames[0].load().points, window.session.subjects[1].frames[0].load().points)
    bad = tmp_path / "bad.hsproj"
    bad.write_bytes(b"PK\x03\x04 not really a zip")
    names = [x.name for x in w2.session.subjects]
    assert w2.files.open_path(bad) is False
    assert "bad.hsproj" in warnings[-1][1]
    assert [x.name for x in w2.session.subjects] == names
    w2.close()


def test_export_glb_of_the_fitted_subject(window, qtbot, dataset, tmp_path, warnings):
    from tests.glb_reader import read_glb_arrays

    entry = open_subject(window, dataset)
    window.fit.options_override = quick_options(window.model, iterations=4)
    run_fit(window, qtbot)
    out = tmp_path / "hand.glb"
    assert window.files.export_to(out)
    arrays = read_glb_arrays(out.read_bytes())
    assert len(arrays) > 0 and not warnings
    assert window.files.export_to(tmp_path / "params.json")
    import json

    doc = json.loads((tmp_path / "params.json").read_text())
    assert np.allclose(doc["beta"], entry.result.beta)


def _not_blank(img) -> float:
    bg = img[:, :3].astype(int).mean(1, keepdims=True)
    return float((np.abs(img.astype(int) - bg).sum(-1) > 40).mean())


def test_main_views_render_non_blank(window, qtbot, dataset, tmp_path):
    from PIL import Image

    open_subject(window, dataset)
    window.fit.options_override = quick_options(window.model, iterations=4)
    run_fit(window, qtbot)
    window.act_correspondences.setChecked(True)
    fit_img = window.view.screenshot()
    assert _not_blank(fit_img) > 0.02
    # residual colours: the plasma map has strongly coloured (non-grey) pixels
    sat = fit_img.max(-1).astype(int) - fit_img.min(-1).astype(int)
    assert (sat > 80).mean() > 0.002
    _scatter_session(window)
    window.basis_panel.show_check.setChecked(True)
    window.scene.update_now()
    basis_img = window.view.screenshot()
    assert _not_blank(basis_img) > 0.02
    grab = window.scatter_panel.graphics.grab()
    Image.fromarray(fit_img).save(tmp_path / "fit.png")
    assert grab.width() > 50 and grab.save(str(tmp_path / "scatter.png"))
    img = np.asarray(Image.open(tmp_path / "scatter.png").convert("RGB"))
    assert _not_blank(img) > 0.001


def test_unsaved_changes_prompt_autosave_and_recovery(window, qtbot, dataset, tmp_path,
                                                      answers, warnings):
    from PySide6 import QtWidgets

    from handstudio.app.main_window import MainWindow
    from handstudio.engine.files.project import autosave_path

    B = QtWidgets.QMessageBox
    assert window.files.open_folder(dataset) and window.files.is_modified()
    path = tmp_path / "w.hsproj"
    assert window.files.save_to(path) and not window.files.is_modified()
    row = window.panel.beta_rows[0]
    row.slider.setValue(row._to_int(1.1))                 # an edit after saving
    assert window.files.is_modified()
    assert window.files.autosave() and autosave_path(path).is_file()
    # closing asks; Cancel keeps the window open
    answers.append(B.Cancel)
    window.close()
    assert window.isVisible() and "Unsaved changes" in answers.asked[-1][0]
    # "crash": reopen the project in a new window; it offers the newer autosave
    w2 = MainWindow()
    qtbot.addWidget(w2)
    answers.append(B.Yes)
    assert w2.files.open_path(path)
    assert "Recover" in answers.asked[-1][0]
    assert w2.panel.beta()[0] == pytest.approx(window.panel.beta()[0])
    assert w2.files.is_modified()
    w2.close()                                            # default answer: Discard
    assert not w2.isVisible()


def test_another_subject_is_framed_in_the_view(window, qtbot, dataset):
    """Selecting another subject looks from the camera at its points (and the hand)."""
    open_subject(window, dataset, 0)
    window.view.view_from((0.0, 0.0, -1.0), (0.0, -1.0, 0.0),
                          bounds=(-1.0, 1.0, -1.0, 1.0, 0.0, 1.5))     # zoomed far out
    window.dataset_panel.select(1, 0, emit=True)
    assert window.current == (1, 0)
    cam = window.view.plotter.camera
    pts = np.vstack([window.frame.points, window.scene.surface_vertices])
    lo, hi = pts.min(0), pts.max(0)
    assert np.linalg.norm(np.array(cam.focal_point) - 0.5 * (lo + hi)) < 0.02
    dist = np.linalg.norm(np.array(cam.position) - np.array(cam.focal_point))
    assert dist < 6 * np.linalg.norm(hi - lo)
