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

import time

import numpy as np
from PySide6 import QtCore

from handstudio.app.handle_drags import HANDLES_SURFACE_OPACITY
from handstudio.app.view3d import SKELETON_SURFACE_OPACITY

SURFACE_LEVEL = 2          # subdivision level of the displayed limit mesh (16x the triangles)
LIVE_LEVEL = 1             # ...and the level while a fit's iterate or the tracked pose shows
RESIDUAL_TITLE = "residual (mm)"
BASIS_TITLE = "offset of V_k (mm)"   # (VTK's title font has no "|")
# The first view of a hand: from the palm side (the template's palm faces -x), a little from
# the front and above; image up is -y (OpenCV camera frame: y down).
HAND_VIEW_DIRECTION = (-1.0, -0.35, -0.75)
HAND_VIEW_UP = (0.0, -1.0, 0.0)
CAMERA_VIEW = ((0.0, 0.0, -1.0), (0.0, -1.0, 0.0))   # from the depth camera: direction, up
GALLERY_VIEW = ((-1.0, 0.0, -0.25), (0.0, -1.0, 0.0))  # the gallery: the palms, nearly frontal


def limit_operator(model, level: int):
    """(operator (N, M) csr, faces (F, 3)) of `model`'s limit mesh at `level` (the
    model's limit surface keeps them: built once per level)."""
    from handstudio.engine.surface.loop import surface_for

    operator, fine_faces = surface_for(model).limit_mesh_operator(level)[:2]
    return operator, fine_faces


def _color_name(rgb) -> str:
    """A colour's everyday name (the gallery's key), from app.panels.scatter_panel's set."""
    names = {(230, 90, 90): "red", (90, 160, 240): "blue", (120, 210, 120): "green",
             (240, 190, 70): "yellow", (190, 120, 230): "purple", (90, 210, 210): "cyan",
             (240, 140, 190): "pink", (180, 180, 180): "grey", (150, 150, 150): "grey"}
    return names.get(tuple(rgb), "rgb" + str(tuple(rgb)))


def basis_scale_mm(model) -> float:
    """The basis views' one colour scale: the largest offset |V_k| (mm) of k = 2..K."""
    if model.K < 2:
        return 1.0
    mags = 1000.0 * np.linalg.norm(np.asarray(model.V[1:], float), axis=2)   # (K-1, M)
    return max(float(mags.max()), 1e-6)


class Scene:
    """The view's content: the model (app.state.AppState), the pose panel's theta/beta, the
    basis panel's component, the shown frame and the selected subject's fit result.
    `handles` (app.handle_drags.FingerHandles, set by the align controller) follow each draw;
    `on_info(text)` gets the draw's figures (vertices, triangles, milliseconds)."""

    def __init__(self, state, view, pose_panel, basis_panel, level: int = SURFACE_LEVEL):
        self.state = state
        self.view = view
        self.pose_panel, self.basis_panel = pose_panel, basis_panel
        self.handles = None
        self.on_info = None
        self.level = level
        self.layers = {"control_mesh": False, "skeleton": False, "correspondences": False,
                       "residuals": True}
        self.override = None               # (owner "fit"|"track", theta (D,), beta (K,))
        self.surface_operator = self.surface_faces = None
        self.posed_vertices = self.surface_vertices = None
        self.shown_theta = self.shown_beta = None
        self.shown_level = level
        self.basis_shown = False
        self.gallery = False               # every subject's hand side by side (set_gallery)
        self.gallery_subjects: list = []   # the subjects drawn there, in order
        self.on_pick = None                # on_pick(subject): a gallery hand was clicked
        self._picker = None
        self._gallery_actors: list = []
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
        if self.handles is not None and self.handles.enabled:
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
        model, bp, pp = self.state.model, self.basis_panel, self.pose_panel
        if bp.active():
            k = bp.k() - 1
            beta = model.default_beta()
            beta[k] = bp.t()
            magnitude = 1000.0 * np.linalg.norm(model.V[k], axis=1)     # (M,) mm
            return pp.theta(), beta, self.surface_operator @ magnitude
        if self.override is not None:
            return self.override[1], self.override[2], None
        return pp.theta(), pp.beta(), None

    def _draw_surface(self, scalars):
        """(operator (N, M), faces (F, 3), level) of the limit mesh to draw now: while a fit's
        live iterate or the tracked pose is shown (redrawn ~10 times a second), the lighter
        level LIVE_LEVEL (9k triangles instead of 37k: a software-OpenGL render of level 2
        takes 50-130 ms and would stall the event loop); otherwise self.level."""
        if self.override is not None and scalars is None and self.level > LIVE_LEVEL:
            operator, faces = limit_operator(self.state.model, LIVE_LEVEL)
            return operator, faces, LIVE_LEVEL
        return self.surface_operator, self.surface_faces, self.level

    def update_now(self) -> None:
        """Pose the model and refresh every shown layer (hand, points, correspondences)."""
        from handstudio.engine.model.kinematics import pose_vertices, posed_joints

        self._update_pending = False
        if self.closing:
            return
        if self.gallery:
            self._draw_gallery()
            return
        model, view = self.state.model, self.view
        t0 = time.perf_counter()
        theta, beta, scalars = self._shown_params()
        P = pose_vertices(model, theta, beta)                    # (M, 3)
        operator, faces, level = self._draw_surface(scalars)
        S = operator @ P                                         # (N, 3) limit mesh
        self.posed_vertices, self.surface_vertices = P, S
        self.shown_theta, self.shown_beta, self.shown_level = theta, beta, level
        view.set_fast(self.override is not None and scalars is None)   # live frames
        if scalars is None:
            view.show_hand(S, faces, render=False)
        else:
            view.show_hand(S, faces, scalars=scalars, clim=(0.0, basis_scale_mm(model)),
                           cmap="viridis",
                           scalar_title=BASIS_TITLE, render=False)
        view.show_control_mesh(P, model.faces, self.layers["control_mesh"], render=False)
        if self.layers["skeleton"]:
            view.show_skeleton(posed_joints(model, theta, beta), model.parents, True,
                               render=False)
        else:
            view.show_skeleton(None, None, False, render=False)
        self.basis_shown = scalars is not None
        self._show_data_layers(P)
        if self.handles is not None:
            self.handles.refresh(theta, beta)                   # drag handles on the joints
        self.last_compute_ms = 1000.0 * (time.perf_counter() - t0)
        view.render()
        self.last_update_ms = 1000.0 * (time.perf_counter() - t0)
        if self.on_info is not None:
            self.on_info(f"{self.state.source}: {model.n_vertices} control vertices, "
                         f"{len(faces)} triangles (level {level}), "
                         f"pose {self.last_compute_ms:.0f} ms + render "
                         f"{self.last_update_ms - self.last_compute_ms:.0f} ms")

    def _show_data_layers(self, P) -> None:
        state, view = self.state, self.view
        if state.frame is None or self.basis_shown:
            # (a basis component is V_1 + t V_k of no subject: no points, no residuals)
            view.show_cloud(np.zeros((0, 3)), render=False)
            view.show_segments("correspondences", None, None, render=False)
            return
        res, fi = state.shown_result()
        pts = state.frame.points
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

            surf = surface_for(state.model)
            on_surface = surf.evaluate(res.faces[fi], res.barys[fi], P).points
            view.show_segments("correspondences", pts, on_surface, render=False)
        else:
            view.show_segments("correspondences", None, None, render=False)

    # ---- the gallery: every subject's hand, picked by a click --------------------------
    def set_gallery(self, on: bool) -> None:
        """Show every subject with a shape side by side (rest pose, coloured by group, the
        selected one's name in yellow); a click on a hand calls on_pick(subject)."""
        from handstudio.app.basis_view import ClickPicker, clear_gallery

        self.gallery = bool(on)
        if self._picker is None:
            self._picker = ClickPicker(self.view.plotter, self._clicked)
        if not self.gallery:
            clear_gallery(self.view.plotter)
            self._gallery_actors, self.gallery_subjects = [], []
            self.update_now()
            self.view_hand() if self.state.frame is None else self.frame_on_points()
            return
        for name in ("hand", "cloud", "control_mesh", "correspondences"):
            self.view.clear(name)
        self.view.show_skeleton(None, None, False, render=False)
        self._draw_gallery(frame=True)

    def _draw_gallery(self, frame: bool = False) -> None:
        from handstudio.app.basis_view import show_gallery
        from handstudio.app.panels.scatter_panel import NO_GROUP, group_colors
        from handstudio.engine.model.kinematics import pose_vertices

        st, model = self.state, self.state.model
        operator, faces = limit_operator(model, LIVE_LEVEL)
        idx = [i for i, s in enumerate(st.subjects)
               if s.fitted_beta is not None and len(s.fitted_beta) == model.K]
        colors = group_colors([st.subjects[i].group for i in idx])
        direction, view_up = GALLERY_VIEW
        d = np.asarray(direction, float) / np.linalg.norm(direction)
        up = np.asarray(view_up, float) - d * (np.asarray(view_up) @ d)
        up /= np.linalg.norm(up)
        right = np.cross(up, d)
        cols = max(1, int(np.ceil(np.sqrt(len(idx)))))
        hands, labels, theta = [], [], model.zero_pose()
        for n, i in enumerate(idx):
            S = operator @ pose_vertices(model, theta, np.asarray(st.subjects[i].fitted_beta))
            if n == 0:                      # one cell size for all: the first hand's, roomy
                w, h = 1.6 * float(np.ptp(S @ right)), 1.35 * float(np.ptp(S @ up))
            S = S - S.mean(0) + (n % cols) * w * right - (n // cols) * h * up
            g = st.subjects[i].group
            hands.append((S, colors[NO_GROUP if g in (None, "") else str(g)]))
            labels.append((S[np.argmax(S @ up)] + 0.05 * h * up, st.subjects[i].name))
        sel = st.selected_subject()
        self._gallery_actors = show_gallery(self.view.plotter, hands, faces, labels,
                                            idx.index(sel) if sel in idx else None)
        self.gallery_subjects = idx
        if not idx:
            self.view.plotter.add_text("No subject has a shape yet: fit or train first.",
                                       name="gallery-empty", font_size=12, color="white")
        else:
            key = ", ".join(f"{g}: {_color_name(c)}" for g, c in colors.items())
            self.view.plotter.add_text(f"Shapes at the rest pose. {key}; selected: the "
                                       f"yellow name. Click a hand to select it.",
                                       name="gallery-key", font_size=11, color="white",
                                       position="upper_left")
        if frame and hands:
            pts = np.vstack([S for S, _ in hands] + [p[None] for p, _ in labels])
            lo, hi = pts.min(0), pts.max(0)
            self.view.view_from(direction, view_up,
                                bounds=(lo[0], hi[0], lo[1], hi[1], lo[2], hi[2]), render=False)
        self.view.render()

    def _clicked(self, actor) -> None:
        if not self.gallery or actor is None:
            return
        key = actor.GetAddressAsString("vtkObject")        # (VTK wraps one actor anew)
        for n, a in enumerate(self._gallery_actors):
            if a.GetAddressAsString("vtkObject") == key and n < len(self.gallery_subjects) \
                    and self.on_pick is not None:
                self.on_pick(self.gallery_subjects[n])
                return

    def gallery_position(self, subject: int):
        """The display position (x, y) of subject's hand in the gallery (tests click it)."""
        n = self.gallery_subjects.index(subject)
        pts = np.asarray(self._gallery_actors[n].mapper.dataset.points, float)
        palm = pts[np.argmin(np.linalg.norm(pts - pts.mean(0), axis=1))]   # on the surface
        return self.view.display_position(palm)

    # ---- camera --------------------------------------------------------------------
    def view_hand(self) -> None:
        self.view.view_from(HAND_VIEW_DIRECTION, HAND_VIEW_UP)

    def view_from_camera(self) -> None:
        self.view.view_from(*CAMERA_VIEW)

    def frame_on_points(self, render: bool = True, points=None) -> None:
        """Look from the depth camera at the shown frame's points (or `points` (N, 3); their
        bounds, a quarter wider each side): the fitted hand fills the view instead of the
        first view's, which also held the template wherever it started."""
        frame = self.state.frame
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
