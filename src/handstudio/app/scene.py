"""What the 3D view shows, drawn in one place (Scene.update_now).

The hand in the pose panel's theta/beta - or, while a fit runs, its latest iterate, while
tracking, the tracked pose (an "override", drawn at the lighter LIVE_LEVEL), and with the
basis view on, V_1 + t V_k coloured by |V_k| - plus the shown frame's points, coloured by
the fit residual when the subject has been fitted, and on demand each point's
correspondence S(u) on the current surface as a blue segment (the paper's Fig. 5).

Posing is engine.model.kinematics.pose_vertices / posed_joints; the smooth surface is the
engine's limit-mesh operator (engine.surface.loop) applied to the posed control vertices
(one sparse product). Which layers show (control mesh, skeleton, correspondences, residual
colours) is held here, in `layers`; the View menu and the panels' check boxes mirror it.
"""
from __future__ import annotations

import functools
import time

import numpy as np
from PySide6 import QtCore

from handstudio.app.align import HANDLES_SURFACE_OPACITY
from handstudio.app.view3d import SKELETON_SURFACE_OPACITY

SURFACE_LEVEL = 2          # subdivision level of the displayed limit mesh (16x the triangles)
LIVE_LEVEL = 1             # ...and the level while a fit's iterate or the tracked pose shows
RESIDUAL_TITLE = "residual (mm)"
BASIS_TITLE = "|V_k| (mm)"
# The first view of a hand: from the palm side (the template's palm faces -x), a little from
# the front and above; image up is -y (OpenCV camera frame: y down).
HAND_VIEW_DIRECTION = (-1.0, -0.35, -0.75)
HAND_VIEW_UP = (0.0, -1.0, 0.0)
CAMERA_VIEW = ((0.0, 0.0, -1.0), (0.0, -1.0, 0.0))   # from the depth camera: direction, up


@functools.lru_cache(maxsize=4)
def _limit_operator(faces_bytes: bytes, n_vertices: int, level: int):
    """The engine's limit-mesh operator (N, M) csr and faces (F, 3), cached per topology."""
    from handstudio.engine.surface.loop import surface_for

    faces = np.frombuffer(faces_bytes, np.int64).reshape(-1, 3)
    operator, fine_faces = surface_for(faces, n_vertices).limit_mesh_operator(level)[:2]
    return operator.tocsr(), np.asarray(fine_faces, np.int64)


def limit_operator(model, level: int):
    """(operator (N, M) csr, faces (F, 3)) of `model`'s limit mesh at `level`."""
    return _limit_operator(np.ascontiguousarray(model.faces, np.int64).tobytes(),
                           model.n_vertices, level)


class Scene:
    """The view's content for a window (app.main_window.MainWindow): its model, pose panel,
    basis panel, shown frame and the current subject's fit result."""

    def __init__(self, window, level: int = SURFACE_LEVEL):
        self.window = window
        self.view = window.view
        self.level = level
        self.layers = {"control_mesh": False, "skeleton": False, "correspondences": False,
                       "residuals": True}
        self.override = None               # (owner "fit"|"track", theta (D,), beta (K,))
        self.surface_operator = self.surface_faces = None
        self.posed_vertices = self.surface_vertices = None
        self.shown_theta = self.shown_beta = None
        self.shown_level = level
        self.last_update_ms = self.last_compute_ms = float("nan")
        self.closing = False
        self._update_pending = False

    # ---- model and layers ----------------------------------------------------------
    def set_model(self, model) -> None:
        """The limit-mesh operator of a new model (and its live level, ready for a fit)."""
        self.surface_operator, self.surface_faces = limit_operator(model, self.level)
        if self.level > LIVE_LEVEL:
            limit_operator(model, LIVE_LEVEL)

    def set_layer(self, name: str, on: bool) -> None:
        """Show or hide a layer (a key of `layers`) and redraw."""
        self.layers[name] = bool(on)
        if name == "skeleton":
            self.view.set_hand_opacity(self.hand_opacity())
        self.update_now()

    def hand_opacity(self) -> float:
        """Translucent while the finger handles show (so the inner joints do) or the
        skeleton does, else opaque."""
        if self.window.align.handles.enabled:
            return HANDLES_SURFACE_OPACITY
        return SKELETON_SURFACE_OPACITY if self.layers["skeleton"] else 1.0

    def set_override(self, owner: str, theta, beta) -> None:
        """Draw (theta, beta) of a running fit or tracker instead of the panel's pose."""
        self.override = (owner, theta, beta)
        self.update_now()

    def clear_override(self, owner: str, draw: bool = True) -> bool:
        """Back to the panel's pose if `owner` held the view (and redraw, if `draw`)."""
        if self.override is None or self.override[0] != owner:
            return False
        self.override = None
        if draw:
            self.update_now()
        return True

    # ---- drawing -------------------------------------------------------------------
    def schedule_update(self) -> None:
        """Coalesce slider moves: re-pose once per event-loop turn."""
        if not self._update_pending:
            self._update_pending = True
            QtCore.QTimer.singleShot(0, self._scheduled_update)

    def cancel_scheduled_update(self) -> None:
        """A draw is coming anyway (the caller's): the scheduled one is not needed."""
        self._update_pending = False

    def _scheduled_update(self) -> None:
        if self._update_pending:          # not already drawn by a direct update_now()
            self.update_now()

    def _shown_params(self):
        """(theta, beta, surface scalars or None) of the hand to draw now."""
        w = self.window
        if w.basis_panel.active():
            k = w.basis_panel.k() - 1
            beta = w.model.default_beta()
            beta[k] = w.basis_panel.t()
            magnitude = 1000.0 * np.linalg.norm(w.model.V[k], axis=1)     # (M,) mm
            return w.panel.theta(), beta, self.surface_operator @ magnitude
        if self.override is not None:
            return self.override[1], self.override[2], None
        return w.panel.theta(), w.panel.beta(), None

    def _draw_surface(self, scalars):
        """(operator (N, M), faces (F, 3), level) of the limit mesh to draw now: while a fit's
        live iterate or the tracked pose is shown (redrawn ~10 times a second), the lighter
        level LIVE_LEVEL (9k triangles instead of 37k: a software-OpenGL render of level 2
        takes 50-130 ms and would stall the event loop); otherwise self.level."""
        if self.override is not None and scalars is None and self.level > LIVE_LEVEL:
            operator, faces = limit_operator(self.window.model, LIVE_LEVEL)
            return operator, faces, LIVE_LEVEL
        return self.surface_operator, self.surface_faces, self.level

    def update_now(self) -> None:
        """Pose the model and refresh every shown layer (hand, points, correspondences)."""
        from handstudio.engine.model.kinematics import pose_vertices, posed_joints

        self._update_pending = False
        if self.closing:
            return
        w, view = self.window, self.view
        t0 = time.perf_counter()
        theta, beta, scalars = self._shown_params()
        P = pose_vertices(w.model, theta, beta)                  # (M, 3)
        operator, faces, level = self._draw_surface(scalars)
        S = operator @ P                                         # (N, 3) limit mesh
        self.posed_vertices, self.surface_vertices = P, S
        self.shown_theta, self.shown_beta, self.shown_level = theta, beta, level
        view.set_fast(self.override is not None and scalars is None)   # live frames
        if scalars is None:
            view.show_hand(S, faces, render=False)
        else:
            view.show_hand(S, faces, scalars=scalars,
                           clim=(0.0, max(float(scalars.max()), 1e-6)), cmap="viridis",
                           scalar_title=BASIS_TITLE, render=False)
        view.show_control_mesh(P, w.model.faces, self.layers["control_mesh"], render=False)
        if self.layers["skeleton"]:
            view.show_skeleton(posed_joints(w.model, theta, beta), w.model.parents, True,
                               render=False)
        else:
            view.show_skeleton(None, None, False, render=False)
        self._show_data_layers(P)
        w.align.handles.refresh(theta, beta)                    # drag handles on the joints
        self.last_compute_ms = 1000.0 * (time.perf_counter() - t0)
        view.render()
        self.last_update_ms = 1000.0 * (time.perf_counter() - t0)
        w.status_label.setText(
            f"{w.source}: {w.model.n_vertices} control vertices, "
            f"{len(faces)} surface triangles (level {level}), "
            f"pose {self.last_compute_ms:.1f} ms + render "
            f"{self.last_update_ms - self.last_compute_ms:.1f} ms")

    def _show_data_layers(self, P) -> None:
        w, view = self.window, self.view
        if w.frame is None:
            view.show_segments("correspondences", None, None, render=False)
            return
        res, fi = w.dataset.shown_result()
        pts = w.frame.points
        fitted = res is not None and len(res.points[fi]) == len(pts)
        if fitted and self.layers["residuals"]:
            d = 1000.0 * np.asarray(res.distances[fi], float)
            hi = max(5.0, float(np.percentile(d, 95))) if len(d) else 5.0
            view.show_cloud(pts, scalars=d, clim=(0.0, hi), cmap="plasma",
                            scalar_title=RESIDUAL_TITLE, render=False)
        else:
            view.show_cloud(pts, render=False)
        if fitted and self.layers["correspondences"]:
            from handstudio.engine.surface.loop import surface_for

            surf = surface_for(w.model.faces, w.model.n_vertices)
            on_surface = surf.evaluate(res.faces[fi], res.barys[fi], P).points
            view.show_segments("correspondences", pts, on_surface, render=False)
        else:
            view.show_segments("correspondences", None, None, render=False)

    # ---- camera --------------------------------------------------------------------
    def view_hand(self) -> None:
        self.view.view_from(HAND_VIEW_DIRECTION, HAND_VIEW_UP)

    def view_from_camera(self) -> None:
        self.view.view_from(*CAMERA_VIEW)

    def frame_on_points(self, render: bool = True, points=None) -> None:
        """Look from the depth camera at the shown frame's points (or `points` (N, 3); their
        bounds, a quarter wider each side): the fitted hand fills the view instead of the
        first view's, which also held the template wherever it started."""
        frame = self.window.frame
        pts = frame.points if points is None and frame is not None else points
        if pts is None or not len(pts):
            return
        lo, hi = pts.min(0), pts.max(0)
        pad = np.maximum(0.25 * (hi - lo), 0.01)
        lo, hi = lo - pad, hi + pad
        self.view.view_from(*CAMERA_VIEW, bounds=(lo[0], hi[0], lo[1], hi[1], lo[2], hi[2]),
                            render=render)

    def hand_bounds(self):
        S = self.surface_vertices
        lo, hi = S.min(0), S.max(0)
        return (lo[0], hi[0], lo[1], hi[1], lo[2], hi[2])
