"""The 3D view: the only module that imports pyvista / pyvistaqt (and so VTK).

`HandView` is a QWidget holding a pyvistaqt QtInteractor. It takes plain numpy arrays and
keeps one actor per layer ("hand", "control_mesh", "skeleton_bones", "skeleton_joints",
"cloud", "correspondences", ...); colour bars belong to their layer; re-showing a layer with the same topology updates the existing VTK arrays in place
(no new actors), so interactive sliders stay cheap. Only the GUI thread may call it.
"""
from __future__ import annotations

import os

os.environ.setdefault("QT_API", "pyside6")

import numpy as np  # noqa: E402
import pyvista as pv  # noqa: E402
import scipy.sparse as sp  # noqa: E402
from PySide6 import QtWidgets  # noqa: E402
from pyvistaqt import QtInteractor  # noqa: E402
from vtkmodules.vtkCommonTransforms import vtkTransform  # noqa: E402
from vtkmodules.vtkInteractionWidgets import vtkBoxRepresentation, vtkBoxWidget2, vtkSphereWidget  # noqa: E402

SKIN = (0.93, 0.74, 0.63)
CONTROL_MESH_COLOR = (0.15, 0.25, 0.55)
BONE_COLOR = (0.85, 0.2, 0.15)
JOINT_COLOR = (0.95, 0.85, 0.2)
BACKGROUND = (0.16, 0.17, 0.2)
BACKGROUND_TOP = (0.34, 0.36, 0.42)
CLOUD_COLOR = (0.25, 0.8, 0.35)           # data points: green (the paper's Fig. 5)
CORRESPONDENCE_COLOR = (0.2, 0.45, 1.0)   # correspondences: blue
GIZMO_COLOR = (1.0, 0.75, 0.1)
SKELETON_SURFACE_OPACITY = 0.45   # the surface is translucent while the skeleton shows


def _vtk_faces(faces: np.ndarray) -> np.ndarray:
    faces = np.asarray(faces, np.int64)
    return np.column_stack([np.full(len(faces), 3, np.int64), faces]).ravel()


def _incidence(faces: np.ndarray, n: int) -> sp.csr_matrix:
    """(N, F) vertex-face incidence, so that summing face vectors at vertices is one product."""
    f = np.asarray(faces, np.int64)
    rows = f.ravel()
    cols = np.repeat(np.arange(len(f)), 3)
    return sp.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(n, len(f)))


def vertex_normals(vertices: np.ndarray, faces: np.ndarray, incidence=None) -> np.ndarray:
    """Area-weighted unit vertex normals for shading. (N, 3) from (N, 3), (F, 3)."""
    v = np.asarray(vertices, float)
    f = np.asarray(faces, np.int64)
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])  # (F, 3), |.| = 2 area
    inc = _incidence(f, len(v)) if incidence is None else incidence
    n = inc @ fn
    length = np.linalg.norm(n, axis=1, keepdims=True)
    return n / np.where(length > 0, length, 1.0)


class VtkView(QtWidgets.QWidget):
    """A widget holding one VTK view (self.plotter) on the app's background: the base of
    the main view and the basis grid. auto_update is off: no 5 Hz re-render timer; the
    views render once per change (software OpenGL under Xvfb takes tens of ms per frame,
    so idle re-renders would block the loop)."""

    def __init__(self, parent=None):
        super().__init__(parent)
        layout = QtWidgets.QVBoxLayout(self)
        layout.setContentsMargins(0, 0, 0, 0)
        self.plotter = QtInteractor(self, auto_update=False)
        layout.addWidget(self.plotter.interactor)
        self.plotter.set_background(BACKGROUND, top=BACKGROUND_TOP)

    def screenshot(self) -> np.ndarray:
        """The rendered view as an (H, W, 3) uint8 RGB image."""
        self.plotter.render()
        return np.asarray(self.plotter.screenshot(return_img=True))

    def _before_close(self) -> None:
        """What a view releases before its render window closes (nothing here)."""

    def close_view(self) -> None:
        """Release the VTK render window (call before the widget is destroyed); idempotent."""
        if not getattr(self, "_closed", False):
            self._closed = True
            self._before_close()
            self.plotter.close()


class HandView(VtkView):
    """A pyvistaqt view of the hand surface, control mesh, skeleton and point clouds."""

    def __init__(self, parent=None):
        super().__init__(parent)
        self.plotter.add_axes()
        self._meshes: dict[str, pv.PolyData] = {}
        self._hand_incidence = None
        self._hand_mode = None
        self._cloud_mode = None
        self._bars: dict[str, str] = {}
        self._gizmo = None
        self._handles: list = []            # draggable point handles (vtkSphereWidget)
        self._camera_set = False

    # ---- helpers -------------------------------------------------------------------
    def _same_topology(self, name: str, n_points: int, faces: np.ndarray | None) -> bool:
        mesh = self._meshes.get(name)
        if mesh is None or name not in self.plotter.actors or mesh.n_points != n_points:
            return False
        if faces is None:
            return True
        cur = mesh.faces
        new = _vtk_faces(faces)
        return cur.shape == new.shape and np.array_equal(cur, new)

    def _remove(self, name: str) -> None:
        if name in self.plotter.actors:
            self.plotter.remove_actor(name, render=False)
        self._meshes.pop(name, None)

    def _first_camera(self) -> None:
        if not self._camera_set:           # (the renderer's methods: no render of their own)
            ren = self.plotter.renderer
            ren.view_vector((0.0, 0.0, -1.0), viewup=(0.0, -1.0, 0.0), render=False)
            ren.reset_camera(render=False)
            self._camera_set = True

    def render(self) -> None:  # noqa: D102 (QWidget.render is shadowed on purpose)
        self.plotter.render()

    def software_gl(self) -> bool:
        """Is the view drawn by a software OpenGL rasteriser (Mesa llvmpipe/softpipe, e.g.
        under Xvfb)? Decided once, from the render window's renderer string."""
        if getattr(self, "_software", None) is None:
            if not self.isVisible():             # no GL context yet
                return False
            try:
                caps = self.plotter.ren_win.ReportCapabilities() or ""
            except Exception:  # noqa: BLE001 - no context yet: ask again next time
                return False
            line = next((x for x in caps.splitlines() if "renderer string" in x), "")
            if not line:
                return False
            self._software = any(k in line.lower() for k in
                                 ("llvmpipe", "softpipe", "software rasterizer", "swr"))
        return self._software

    def set_fast(self, fast: bool) -> None:
        """Anti-aliasing for the next frames. fast=True (frames redrawn ~10 times a second
        while a fit or tracking runs): none. Still frames: the window's 4x MSAA, or, in
        software OpenGL, FXAA instead (one screen pass). Measured under Xvfb (llvmpipe), a
        level-2 frame costs 60 ms of CPU with 4x MSAA, 27 ms with FXAA, 17 ms with none."""
        rw, ren = self.plotter.ren_win, self.plotter.renderer
        if not hasattr(self, "_samples"):
            self._samples = rw.GetMultiSamples()
        software = self.software_gl()
        samples = 0 if (fast or software) else self._samples
        fxaa = bool(software and not fast)
        if rw.GetMultiSamples() != samples:
            rw.SetMultiSamples(samples)
        if bool(ren.GetUseFXAA()) != fxaa:
            ren.SetUseFXAA(fxaa)

    # ---- layers --------------------------------------------------------------------
    def show_hand(self, vertices, faces, scalars=None, clim=None, cmap="viridis",
                  render: bool = True, scalar_title: str | None = None) -> None:
        """Show the smooth hand surface. vertices (N, 3), faces (F, 3), scalars (N,) or None.

        With scalars the surface is coloured (cmap, clim) and `scalar_title` names its
        colour bar; re-showing with the same topology and the same colouring mode updates
        the points (and scalars) in place."""
        v = np.asarray(vertices, float)
        same = self._same_topology("hand", len(v), faces)
        if not same or self._hand_incidence is None:
            self._hand_incidence = _incidence(faces, len(v))
        normals = vertex_normals(v, faces, self._hand_incidence)
        mesh = self._meshes.get("hand")
        had_scalars = same and "scalars" in mesh.point_data
        mode = None if scalars is None else (cmap, scalar_title)
        if same and (scalars is None) == (not had_scalars) and self._hand_mode == mode:
            mesh.points = v
            mesh.point_data["Normals"] = normals
            mesh.point_data.active_normals_name = "Normals"
            if scalars is not None:
                mesh.point_data["scalars"] = np.asarray(scalars, float)
                mesh.point_data.active_scalars_name = "scalars"
                actor = self.plotter.actors["hand"]
                lo, hi = clim if clim is not None else (float(np.min(scalars)),
                                                        float(np.max(scalars)))
                actor.mapper.scalar_range = (lo, hi if hi > lo else lo + 1e-12)
            mesh.Modified()
        else:
            self._remove("hand")
            self._remove_bar("hand")
            mesh = pv.PolyData(v, _vtk_faces(faces))
            mesh.point_data["Normals"] = normals
            mesh.point_data.active_normals_name = "Normals"
            kw = dict(color=SKIN)
            if scalars is not None:
                mesh.point_data["scalars"] = np.asarray(scalars, float)
                kw = dict(scalars="scalars", cmap=cmap, clim=clim,
                          show_scalar_bar=scalar_title is not None)
                if scalar_title is not None:
                    kw["scalar_bar_args"] = self._bar_args(scalar_title, 0)
                    self._bars["hand"] = scalar_title
            self.plotter.add_mesh(mesh, name="hand", interpolation="phong", specular=0.15,
                                  opacity=self.hand_opacity(),
                                  specular_power=20, ambient=0.15, diffuse=0.85,
                                  reset_camera=False, render=False, **kw)
            self._meshes["hand"] = mesh
            self._hand_mode = mode
        self._first_camera()
        if render:
            self.render()

    def show_control_mesh(self, vertices, faces, visible: bool = True,
                          render: bool = True) -> None:
        """The control mesh as a wireframe (removed when not visible). (M, 3), (T, 3)."""
        if not visible:
            self._remove("control_mesh")
        else:
            v = np.asarray(vertices, float)
            if self._same_topology("control_mesh", len(v), faces):
                self._meshes["control_mesh"].points = v
            else:
                self._remove("control_mesh")
                mesh = pv.PolyData(v, _vtk_faces(faces))
                self.plotter.add_mesh(mesh, name="control_mesh", style="wireframe",
                                      color=CONTROL_MESH_COLOR, line_width=1.0,
                                      lighting=False, reset_camera=False, render=False)
                self._meshes["control_mesh"] = mesh
            self._first_camera()
        if render:
            self.render()

    def show_skeleton(self, joints, parents, visible: bool = True, render: bool = True) -> None:
        """Bones as lines from each joint to its parent, joints as spheres. (B, 3), (B,)."""
        if not visible:
            self._remove("skeleton_bones")
            self._remove("skeleton_joints")
            if render:
                self.render()
            return
        j = np.asarray(joints, float)
        parents = np.asarray(parents, np.int64)
        child = np.nonzero(parents >= 0)[0]
        lines = np.column_stack([np.full(len(child), 2), parents[child], child]).ravel()
        if self._same_topology("skeleton_bones", len(j), None) and \
                self._same_topology("skeleton_joints", len(j), None):
            self._meshes["skeleton_bones"].points = j
            self._meshes["skeleton_joints"].points = j
        else:
            self._remove("skeleton_bones")
            self._remove("skeleton_joints")
            bones = pv.PolyData(j.copy(), lines=lines)
            pts = pv.PolyData(j.copy())
            self.plotter.add_mesh(bones, name="skeleton_bones", color=BONE_COLOR, line_width=4,
                                  render_lines_as_tubes=True, reset_camera=False, render=False)
            self.plotter.add_mesh(pts, name="skeleton_joints", color=JOINT_COLOR, point_size=12,
                                  render_points_as_spheres=True, reset_camera=False, render=False)
            self._meshes["skeleton_bones"] = bones
            self._meshes["skeleton_joints"] = pts
        if render:
            self.render()

    def show_cloud(self, points, colors=None, scalars=None, clim=None, cmap="plasma",
                   scalar_title: str | None = None, point_size: float = 3.0,
                   render: bool = True) -> None:
        """A point cloud. points (N, 3); colors (N, 3) in 0..1 or 0..255, or scalars (N,)
        coloured through cmap/clim with a colour bar titled `scalar_title`, or neither (one
        colour). Re-showing N points in the same colouring mode updates them in place (so a
        live source at 30 Hz costs no new actors)."""
        p = np.asarray(points, float)
        mode = ("rgb" if colors is not None else
                ("scalars", cmap, scalar_title) if scalars is not None else "plain")
        mesh = self._meshes.get("cloud")
        if (len(p) and mesh is not None and "cloud" in self.plotter.actors
                and mesh.n_points == len(p) and self._cloud_mode == mode):
            mesh.points = p
            actor = self.plotter.actors["cloud"]
            if colors is not None:
                c = np.asarray(colors, float)
                mesh.point_data["rgb"] = (c if c.max() > 1.0 else c * 255).astype(np.uint8)
            elif scalars is not None:
                s = np.asarray(scalars, float)
                mesh.point_data["scalars"] = s
                mesh.point_data.active_scalars_name = "scalars"
                lo, hi = clim if clim is not None else (float(s.min()), float(s.max()))
                actor.mapper.scalar_range = (lo, hi if hi > lo else lo + 1e-12)
            mesh.Modified()
            if render:
                self.render()
            return
        self._remove("cloud")
        self._remove_bar("cloud")
        self._cloud_mode = mode
        if len(p) == 0:
            if render:
                self.render()
            return
        cloud = pv.PolyData(p)
        kw = dict(color=CLOUD_COLOR)
        if colors is not None:
            c = np.asarray(colors, float)
            cloud.point_data["rgb"] = (c if c.max() > 1.0 else c * 255).astype(np.uint8)
            kw = dict(scalars="rgb", rgb=True)
        elif scalars is not None:
            cloud.point_data["scalars"] = np.asarray(scalars, float)
            kw = dict(scalars="scalars", cmap=cmap, clim=clim,
                      show_scalar_bar=scalar_title is not None)
            if scalar_title is not None:
                kw["scalar_bar_args"] = self._bar_args(scalar_title, 1)
                self._bars["cloud"] = scalar_title
        self.plotter.add_mesh(cloud, name="cloud", point_size=point_size,
                              render_points_as_spheres=True, lighting=False,
                              reset_camera=False, render=False, **kw)
        self._meshes["cloud"] = cloud
        self._first_camera()
        if render:
            self.render()

    def show_segments(self, name: str, starts, ends, color=CORRESPONDENCE_COLOR,
                      width: float = 1.5, render: bool = True) -> None:
        """Line segments starts[i] -> ends[i] (both (N, 3)) as one layer `name` (e.g. each
        data point's correspondence on the surface); None removes the layer."""
        if starts is None:
            self._remove(name)
            if render:
                self.render()
            return
        a, b = np.asarray(starts, float), np.asarray(ends, float)
        n = len(a)
        pts = np.empty((2 * n, 3))
        pts[0::2], pts[1::2] = a, b
        mesh = self._meshes.get(name)
        if mesh is not None and name in self.plotter.actors and mesh.n_points == 2 * n:
            mesh.points = pts
            mesh.Modified()
        else:
            self._remove(name)
            idx = np.arange(2 * n).reshape(n, 2)
            lines = np.column_stack([np.full(n, 2), idx]).ravel()
            mesh = pv.PolyData(pts, lines=lines)
            self.plotter.add_mesh(mesh, name=name, color=color, line_width=width,
                                  lighting=False, reset_camera=False, render=False)
            self._meshes[name] = mesh
        if render:
            self.render()

    # ---- colour bars -----------------------------------------------------------------
    def _bar_args(self, title: str, slot: int) -> dict:
        # render=False: pyvista's Plotter.add_scalar_bar renders a shown plotter by default
        # (a whole extra frame, 60+ ms in software GL, each time a colour bar appears)
        # the title is centred over the bar: at x = 0.80 it stays inside the view (at 0.88
        # "residual (mm)" was cut at the view's right edge)
        return dict(title=title, vertical=True, position_x=0.80, position_y=0.08 + 0.45 * slot,
                    height=0.34, width=0.05, n_labels=5, fmt="%.1f", color="white",
                    title_font_size=14, label_font_size=12, render=False)

    def _remove_bar(self, layer: str) -> None:
        title = self._bars.pop(layer, None)
        if title is not None and title in self.plotter.scalar_bars:
            self.plotter.remove_scalar_bar(title, render=False)

    def scalar_bars(self) -> set:
        """Titles of the colour bars shown."""
        return set(self.plotter.scalar_bars.keys())

    def layer_scalars(self, name: str) -> np.ndarray | None:
        """A copy of the scalars of a shown layer (None if it has none)."""
        mesh = self._meshes.get(name)
        if mesh is None or "scalars" not in mesh.point_data:
            return None
        return np.array(mesh.point_data["scalars"])

    # ---- the alignment gizmo ----------------------------------------------------------
    def show_gizmo(self, bounds, on_start=None, on_move=None, on_end=None) -> None:
        """A box handle (vtkBoxWidget2) around `bounds` (xmin, xmax, ymin, ymax, zmin, zmax)
        that translates (centre handle / middle button) and rotates (drag a face) but does
        not scale. Callbacks get the (4, 4) world transform of the box since the drag began;
        on_start() / on_end(M) bracket one drag."""
        self.hide_gizmo()
        rep = vtkBoxRepresentation()
        rep.SetPlaceFactor(1.0)
        rep.PlaceWidget(list(map(float, bounds)))
        rep.GetOutlineProperty().SetColor(*GIZMO_COLOR)
        rep.GetOutlineProperty().SetLineWidth(2.0)
        rep.GetHandleProperty().SetColor(*GIZMO_COLOR)
        widget = vtkBoxWidget2()
        widget.SetInteractor(self.plotter.iren.interactor)
        widget.SetRepresentation(rep)
        widget.SetScalingEnabled(False)
        widget.SetMoveFacesEnabled(False)
        widget.SetRotationEnabled(True)
        widget.SetTranslationEnabled(True)
        self._gizmo = dict(widget=widget, rep=rep, start=np.eye(4))

        def transform():
            t = vtkTransform()
            rep.GetTransform(t)
            return pv.array_from_vtkmatrix(t.GetMatrix())

        def started(_obj, _ev):
            self._gizmo["start"] = transform()
            if on_start is not None:
                on_start()

        def moved(_obj, _ev):
            if on_move is not None:
                on_move(transform() @ np.linalg.inv(self._gizmo["start"]))

        def ended(_obj, _ev):
            if on_end is not None:
                on_end(transform() @ np.linalg.inv(self._gizmo["start"]))

        widget.AddObserver("StartInteractionEvent", started)
        widget.AddObserver("InteractionEvent", moved)
        widget.AddObserver("EndInteractionEvent", ended)
        widget.On()
        self.render()

    def gizmo(self):
        """(vtkBoxWidget2, vtkBoxRepresentation) of the shown gizmo, or None."""
        g = self._gizmo
        return None if g is None else (g["widget"], g["rep"])

    def move_gizmo(self, bounds) -> None:
        """Re-place the shown gizmo around new bounds (e.g. after undo), keeping it on."""
        if self._gizmo is not None:
            self._gizmo["rep"].SetTransform(vtkTransform())
            self._gizmo["rep"].PlaceWidget(list(map(float, bounds)))
            self.render()

    def hide_gizmo(self) -> None:
        if self._gizmo is not None:
            self._gizmo["widget"].Off()
            self._gizmo["widget"].SetInteractor(None)
            self._gizmo = None
            self.render()

    # ---- draggable point handles (fingertips / joints) -------------------------------
    def show_point_handles(self, points, radii, colors, on_start=None, on_move=None,
                           on_end=None) -> None:
        """Small spheres at points (N, 3) (radii (N,) m, colors (N, 3) in 0..1) that the
        user drags with the left button in the view plane (vtkSphereWidget, translation
        only). Callbacks: on_start(i), on_move(i, centre (3,)), on_end(i, centre)."""
        self.hide_point_handles(render=False)
        pts = np.asarray(points, float)
        for i, (p, r, c) in enumerate(zip(pts, np.asarray(radii, float), colors)):
            w = vtkSphereWidget()
            w.SetInteractor(self.plotter.iren.interactor)
            w.SetCurrentRenderer(self.plotter.renderer)
            w.SetRepresentationToSurface()
            w.SetThetaResolution(16)
            w.SetPhiResolution(12)
            w.TranslationOn()
            w.ScaleOff()
            w.GetSphereProperty().SetColor(*map(float, c))
            w.GetSelectedSphereProperty().SetColor(1.0, 1.0, 1.0)
            w.SetRadius(float(r))
            w.SetCenter(*map(float, p))
            if on_start is not None:
                w.AddObserver("StartInteractionEvent", lambda _o, _e, i=i: on_start(i))
            if on_move is not None:
                w.AddObserver("InteractionEvent",
                              lambda o, _e, i=i: on_move(i, np.array(o.GetCenter())))
            if on_end is not None:
                w.AddObserver("EndInteractionEvent",
                              lambda o, _e, i=i: on_end(i, np.array(o.GetCenter())))
            w.On()
            self._handles.append(w)
        self.render()

    def move_point_handles(self, points, skip: int | None = None) -> None:
        """Re-centre the shown handles at points (N, 3), except handle `skip` (the one being
        dragged). Does not render."""
        for i, (w, p) in enumerate(zip(self._handles, np.asarray(points, float))):
            if i != skip:
                w.SetCenter(*map(float, p))

    def point_handles(self) -> list:
        """The shown vtkSphereWidgets (tests drive them)."""
        return list(self._handles)

    def hide_point_handles(self, render: bool = True) -> None:
        for w in self._handles:
            w.Off()
            w.SetInteractor(None)
        had = bool(self._handles)
        self._handles = []
        if render and had:
            self.render()

    def display_position(self, point) -> tuple:
        """Display (pixel) coordinates (x, y from the bottom left) of a world point."""
        ren = self.plotter.renderer
        ren.SetWorldPoint(*map(float, point), 1.0)
        ren.WorldToDisplay()
        x, y, _ = ren.GetDisplayPoint()
        return x, y

    def set_hand_opacity(self, opacity: float) -> None:
        """Make the hand surface translucent (e.g. 0.45 to see the skeleton inside)."""
        self._hand_opacity = float(opacity)
        actor = self.plotter.actors.get("hand")
        if actor is not None:
            actor.prop.opacity = self._hand_opacity
        self.render()

    def hand_opacity(self) -> float:
        return getattr(self, "_hand_opacity", 1.0)

    def clear(self, name: str) -> None:
        """Remove one layer ("hand", "control_mesh", "cloud", ...)."""
        self._remove(name)
        self._remove_bar(name)
        self.render()

    # ---- queries (used by tests and exporters) -------------------------------------
    def layers(self) -> set:
        """Names of the layers currently shown."""
        return {n for n in self._meshes if n in self.plotter.actors}

    def layer_points(self, name: str) -> np.ndarray | None:
        """A copy of the points of a shown layer, or None."""
        mesh = self._meshes.get(name)
        return None if mesh is None else np.array(mesh.points)

    def view_from(self, direction, viewup=(0.0, -1.0, 0.0), bounds=None,
                  render: bool = True) -> None:
        """Look at everything shown (or at `bounds`, (xmin, xmax, ymin, ymax, zmin, zmax))
        from `direction` (camera = focus + t * direction). One render, or none with
        render=False (pyvista's Plotter.view_vector and reset_camera render on their own:
        four frames in all, ~0.2 s in software GL)."""
        ren = self.plotter.renderer
        ren.view_vector(tuple(float(x) for x in direction),
                        viewup=tuple(float(x) for x in viewup), render=False)
        ren.reset_camera(render=False, bounds=None if bounds is None else
                         tuple(float(b) for b in bounds))
        self._camera_set = True
        if render:
            self.render()

    def reset_camera(self) -> None:
        self.plotter.renderer.reset_camera(render=False)
        self.render()

    def _before_close(self) -> None:
        self.hide_gizmo()
        self.hide_point_handles(render=False)
