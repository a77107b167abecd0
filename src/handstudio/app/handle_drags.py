"""Turning a drag of the alignment handle into the hand's global pose, and a drag of a
fingertip or joint handle into its finger's joint angles (`FingerHandles`, engine.fit.ik).

The handle reports a rigid world transform M (4 x 4) since the drag began; the posed hand
is p = R(r) q + t (engine.model.kinematics: theta[0:3] = r, theta[3:6] = t), so after the drag
p' = M_R p + M_t = (M_R R(r)) q + (M_R t + M_t): the new rotation vector is that of
M_R R(r) and the new translation M_R t + M_t. Joint angles are untouched.
"""
from __future__ import annotations

import time

import numpy as np
from scipy.spatial.transform import Rotation

from handstudio.engine.model.kinematics import rodrigues


def apply_rigid(theta, M) -> np.ndarray:
    """theta (D,) with the global rotation/translation moved by the rigid transform M."""
    theta = np.array(theta, float)
    M = np.asarray(M, float)
    U, _s, Vt = np.linalg.svd(M[:3, :3])        # the widget's matrix, made exactly a rotation
    R_d = U @ Vt
    if np.linalg.det(R_d) < 0:
        U[:, -1] *= -1
        R_d = U @ Vt
    theta[0:3] = Rotation.from_matrix(R_d @ rodrigues(theta[0:3])).as_rotvec()
    theta[3:6] = R_d @ theta[3:6] + M[:3, 3]
    return theta


# ---------------------------------------------------------------------------------------
# dragging a fingertip or a joint (inverse kinematics of its finger, engine.fit.ik)
# ---------------------------------------------------------------------------------------
TIP_RADIUS = 0.0055          # m: handle sphere at a fingertip
JOINT_RADIUS = 0.004         # m: handle sphere at an inner finger joint
TIP_COLOR = (1.0, 0.3, 0.7)
JOINT_COLOR = (0.3, 0.85, 1.0)
HANDLES_SURFACE_OPACITY = 0.45   # the surface is translucent so the joint handles show


class FingerHandles:
    """The align mode's "drag a fingertip or a joint": one sphere handle per joint a finger
    chain can move (engine.fit.ik.draggable_joints: the five tips and the inner finger joints).

    Dragging handle i moves its joint towards the handle's centre by engine.fit.ik.solve_ik on
    the GUI thread (warm-started from the current pose, so the finger follows continuously;
    only that finger's DOFs change, inside their limits), then updates the sliders and the
    hand through the pose edits (app.controllers.pose.PoseEdits.edit). All the moves of one drag merge into one undo step: the
    edit key carries a per-drag serial and is_dragging(key) is true while it lasts.
    When the drag ends every handle snaps back onto its joint (an unreachable target leaves
    the joint at the nearest reachable point). `ik_ms` records each solve's time.
    """

    def __init__(self, state, view, scene, pose_panel, edits, on_pose_set=None, say=None):
        self.state, self.view, self.scene = state, view, scene
        self.pose_panel, self.edits = pose_panel, edits
        self.on_pose_set = on_pose_set       # the pose was set by hand (the fit starts from it)
        self.say = say                       # say(text): a passing note in the status bar
        self.enabled = False
        self.joints = np.zeros(0, np.int64)
        self._model = None
        self._drag = None            # dict(i, joint, key, name) while a drag lasts
        self._serial = 0
        self.ik_ms: list = []
        self.last_result = None

    # ---- showing -----------------------------------------------------------------
    def set_enabled(self, on: bool) -> None:
        self.enabled = bool(on)
        view = self.view
        if self.enabled:
            self._build()
        else:
            self._drag = None
            view.hide_point_handles()
        view.set_hand_opacity(self.scene.hand_opacity())   # translucent while shown

    def _build(self) -> None:
        from handstudio.engine.fit.ik import draggable_joints, fingertips, solve_ik
        from handstudio.engine.model.kinematics import posed_joints

        model = self.state.model
        self._model = model
        self.joints = draggable_joints(model)
        tips = set(fingertips(model).tolist())
        radii = [TIP_RADIUS if b in tips else JOINT_RADIUS for b in self.joints]
        colors = [TIP_COLOR if b in tips else JOINT_COLOR for b in self.joints]
        theta, beta = self.scene.shown_theta, self.scene.shown_beta
        if theta is None:
            theta, beta = self.pose_panel.theta(), self.pose_panel.beta()
        J = posed_joints(model, theta, beta)[self.joints]
        for off in (0.01, 0.2):              # load the compiled IK paths before a drag
            if len(self.joints):
                solve_ik(model, theta, int(self.joints[-1]), J[-1] + off, beta)
        self.view.show_point_handles(J, radii, colors, on_start=self._start, on_move=self._move,
                                  on_end=self._end)

    def refresh(self, theta, beta) -> None:
        """Put the handles on the joints of the hand drawn in pose (theta, beta) (called by
        the scene's update_now; the dragged handle stays under the cursor)."""
        if not self.enabled:
            return
        if self._model is not self.state.model:
            self._build()
            return
        from handstudio.engine.model.kinematics import posed_joints

        J = posed_joints(self._model, theta, beta)[self.joints]
        self.view.move_point_handles(J, skip=None if self._drag is None
                                            else self._drag["i"])

    def handle_of(self, bone_name: str) -> int:
        """Index of the handle on the bone named `bone_name` (KeyError if none)."""
        b = self.state.model.bone_names.index(bone_name)
        hits = np.nonzero(self.joints == b)[0]
        if not len(hits):
            raise KeyError(bone_name)
        return int(hits[0])

    # ---- dragging ----------------------------------------------------------------
    def is_dragging(self, key: str) -> bool:
        return self._drag is not None and self._drag["key"] == key

    def _start(self, i: int) -> None:
        self._serial += 1
        joint = int(self.joints[i])
        name = self.state.model.bone_names[joint]
        self._drag = dict(i=i, joint=joint, name=name, key=f"drag {name} {self._serial}")

    def _move(self, i: int, centre) -> None:
        from handstudio.engine.fit.ik import solve_ik

        d = self._drag
        if d is None or d["i"] != i or self.scene.override is not None:
            return                   # not our drag, or a fit / tracking owns the view
        theta, beta = self.pose_panel.theta(), self.pose_panel.beta()
        t0 = time.perf_counter()
        res = solve_ik(self.state.model, theta, d["joint"], centre, beta)
        self.ik_ms.append(1000.0 * (time.perf_counter() - t0))
        self.last_result = res
        self.edits.edit(res.theta, beta, d["key"], text=f"Drag {d['name']}")
        if self.on_pose_set is not None:
            self.on_pose_set()
        short = 1000.0 * res.distance
        if self.say is not None:
            self.say(f"{d['name']}: " + (f"out of reach, {short:.0f} mm short (the nearest "
                                         f"pose the joint limits allow)" if short >= 1.0
                                         else "on the handle")
                     + f"; IK {self.ik_ms[-1]:.1f} ms")
        self.scene.update_now()

    def _end(self, i: int, centre) -> None:
        self._move(i, centre)
        self._drag = None
        self.refresh(self.pose_panel.theta(), self.pose_panel.beta())   # snap onto the joints
        self.view.render()
