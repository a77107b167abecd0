"""Dragging a fingertip or a joint handle in the 3D view (app.handle_drags.FingerHandles over
engine.fit.ik): the handles sit on the joints, a drag bends only that finger so the tip follows
the handle, the sliders show the new angles, one drag is one undo step (undo / redo), and a
real mouse drag through the VTK interactor does the same."""
from __future__ import annotations

import numpy as np
import pytest

from handstudio.engine.model.kinematics import posed_joints


def _joints(window):
    return posed_joints(window.model, window.panel.theta(), window.panel.beta())


def _finger_dofs(window, finger):
    return [i for i, n in enumerate(window.model.dof_names) if n.startswith(finger + "-")]


@pytest.fixture
def handles(window):
    window.panel.handles_check.setChecked(True)
    return window.align.handles


def test_handles_sit_on_the_draggable_joints_and_toggle(window, handles, tmp_path):
    from handstudio.engine.fit.ik import draggable_joints

    widgets = window.view.point_handles()
    assert len(widgets) == len(draggable_joints(window.model)) == 15
    J = _joints(window)[handles.joints]
    centres = np.array([w.GetCenter() for w in widgets])
    assert np.allclose(centres, J, atol=1e-9)
    assert window.view.hand_opacity() < 1.0          # translucent so inner joints show
    # a slider edit moves the handles with the hand
    window.panel.row("middle-pip-flex").slider.setValue(
        window.panel.row("middle-pip-flex").slider.maximum())
    window.scene.update_now()
    centres = np.array([w.GetCenter() for w in window.view.point_handles()])
    assert np.allclose(centres, _joints(window)[handles.joints], atol=1e-9)
    # the screenshot of align mode shows the pink fingertip handles
    img = window.view.screenshot()
    pink = (img[..., 0] > 200) & (img[..., 1] < 130) & (img[..., 2] > 130)
    assert pink.sum() > 30
    path = tmp_path / "ik.png"
    assert window.grab().save(str(path))
    assert path.stat().st_size > 10_000
    # the skeleton toggled off keeps the surface translucent while the handles show
    window.act_skeleton.setChecked(True)
    window.act_skeleton.setChecked(False)
    assert window.view.hand_opacity() < 1.0
    window.panel.handles_check.setChecked(False)
    assert window.view.point_handles() == []
    assert window.view.hand_opacity() == 1.0


def _drag_programmatically(widget, path):
    """What vtkSphereWidget does during a left-button drag: start, moves, end."""
    widget.InvokeEvent("StartInteractionEvent")
    for p in path:
        widget.SetCenter(*map(float, p))
        widget.InvokeEvent("InteractionEvent")
    widget.InvokeEvent("EndInteractionEvent")


def test_drag_a_fingertip_bends_its_finger_as_one_undo_step(window, handles):
    m = window.model
    tip = m.bone_names.index("index-finger-tip")
    i = handles.handle_of("index-finger-tip")
    widget = window.view.point_handles()[i]
    theta0 = window.panel.theta()
    J0 = _joints(window)
    hand0 = window.view.layer_points("hand")
    goal = theta0.copy()
    names = ["index-mcp-flex", "index-pip-flex", "index-dip-flex"]
    goal[[m.dof_names.index(n) for n in names]] = [0.7, 0.9, 0.5]
    target = posed_joints(m, goal, window.panel.beta())[tip]
    n_undo = window.undo_stack.count()
    path = [J0[tip] + s * (target - J0[tip]) for s in np.linspace(0.1, 1.0, 10)]
    _drag_programmatically(widget, path)

    theta = window.panel.theta()
    J = _joints(window)
    assert np.linalg.norm(J[tip] - target) < 1e-3                 # the tip reached it
    index = _finger_dofs(window, "index")
    rest = np.setdiff1d(np.arange(m.n_dofs), index)
    assert np.array_equal(theta[rest], theta0[rest])             # global, wrist, others
    assert np.abs(theta[index] - theta0[index]).max() > 0.3
    assert np.all(theta >= m.theta_min - 1e-12) and np.all(theta <= m.theta_max + 1e-12)
    # the sliders show the new angles (value and label in degrees)
    for n in names:
        row = window.panel.row(n)
        v = theta[m.dof_names.index(n)]
        assert row.value() == v
        assert row.value_label.text() == f"{np.degrees(v):.1f}°"
        assert row.slider.value() == row._to_int(v)
    # the view shows the bent hand and the handle snapped onto the tip
    assert np.abs(window.view.layer_points("hand") - hand0).max() > 0.01
    assert np.allclose(widget.GetCenter(), J[tip], atol=1e-9)
    assert len(handles.ik_ms) >= 10
    # one drag, one undo step; undo restores, redo re-applies
    assert window.undo_stack.count() == n_undo + 1
    assert window.undo_stack.undoText() == "Drag index-finger-tip"
    window.act_undo.trigger()
    window.scene.update_now()
    assert np.array_equal(window.panel.theta(), theta0)
    assert np.allclose(window.view.layer_points("hand"), hand0, atol=1e-12)
    assert np.allclose(window.view.point_handles()[i].GetCenter(), J0[tip], atol=1e-9)
    window.act_redo.trigger()
    window.scene.update_now()
    assert np.array_equal(window.panel.theta(), theta)
    assert window.files.is_modified()

    # an inner joint drags too (only the joints above it move), and two drags of the same
    # handle in quick succession are two undo steps
    theta1 = window.panel.theta()
    n_undo = window.undo_stack.count()
    J0 = _joints(window)
    pip = m.bone_names.index("ring-finger-phalanx-intermediate")     # the PIP joint
    w = window.view.point_handles()[handles.handle_of("ring-finger-phalanx-intermediate")]
    half, full = theta1.copy(), theta1.copy()
    mcp = [m.dof_names.index("ring-mcp-abd"), m.dof_names.index("ring-mcp-flex")]
    half[mcp] += [0.05, 0.3]
    full[mcp] += [0.1, 0.6]
    beta = window.panel.beta()
    _drag_programmatically(w, [posed_joints(m, half, beta)[pip]])
    _drag_programmatically(w, [posed_joints(m, full, beta)[pip]])
    assert window.undo_stack.count() == n_undo + 2        # not merged with each other
    assert np.linalg.norm(_joints(window)[pip] - posed_joints(m, full, beta)[pip]) < 1e-3
    changed = np.nonzero(window.panel.theta() != theta1)[0]
    assert set(changed) <= {m.dof_names.index("ring-mcp-abd"), m.dof_names.index("ring-mcp-flex")}
    assert len(changed) >= 1
    window.act_undo.trigger()
    window.act_undo.trigger()
    assert np.array_equal(window.panel.theta(), theta1)


def _mouse_drag(view, p0, p1, steps=8):
    iren = view.plotter.iren.interactor
    x0, y0 = map(int, p0)
    x1, y1 = map(int, p1)
    iren.SetEventInformation(x0, y0, 0, 0, "\0", 0, None)
    iren.MouseMoveEvent()
    iren.LeftButtonPressEvent()
    for k in range(1, steps + 1):
        t = k / steps
        iren.SetEventInformation(int(x0 + t * (x1 - x0)), int(y0 + t * (y1 - y0)), 0, 0,
                                 "\0", 0, None)
        iren.MouseMoveEvent()
    iren.LeftButtonReleaseEvent()


def test_a_real_mouse_drag_and_a_drag_out_of_reach(window, handles):
    m = window.model
    tip = m.bone_names.index("thumb-tip")
    J0 = _joints(window)
    theta0 = window.panel.theta()
    n_undo = window.undo_stack.count()
    x, y = window.view.display_position(J0[tip])
    # drag towards the index fingertip on screen (a reachable-ish direction)
    xi, yi = window.view.display_position(J0[m.bone_names.index("index-finger-tip")])
    d = np.array([xi - x, yi - y])
    d = 25.0 * d / np.linalg.norm(d)
    _mouse_drag(window.view, (x, y), (x + d[0], y + d[1]))
    window.scene.update_now()
    assert handles.last_result is not None            # the widget was picked and dragged
    theta = window.panel.theta()
    thumb = _finger_dofs(window, "thumb")
    rest = np.setdiff1d(np.arange(m.n_dofs), thumb)
    assert np.array_equal(theta[rest], theta0[rest])
    assert np.abs(theta[thumb] - theta0[thumb]).max() > 0.01
    J = _joints(window)
    moved_px = np.subtract(window.view.display_position(J[tip]), (x, y))
    assert moved_px @ d > 0.5 * 25.0 ** 2               # the tip followed the cursor
    assert window.undo_stack.count() == n_undo + 1
    window.act_undo.trigger()
    assert np.array_equal(window.panel.theta(), theta0)

    # dragged far out of reach: the finger stops at the nearest pose its limits allow
    tip = m.bone_names.index("middle-finger-tip")
    w = window.view.point_handles()[handles.handle_of("middle-finger-tip")]
    J0 = _joints(window)
    far = J0[tip] + 3.0 * (J0[tip] - J0[m.bone_names.index("middle-finger-metacarpal")])
    _drag_programmatically(w, [J0[tip] + 0.2 * (far - J0[tip]), far])
    theta = window.panel.theta()
    assert np.all(theta >= m.theta_min - 1e-12) and np.all(theta <= m.theta_max + 1e-12)
    assert handles.last_result.distance > 0.05 and not handles.last_result.reached
    assert "out of reach" in window.state.status.note == window.jobs.label.text()
    # the handle snapped back onto the tip, which ended at the nearest reachable point
    assert np.allclose(w.GetCenter(), _joints(window)[tip], atol=1e-9)
