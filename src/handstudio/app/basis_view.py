"""Several hands in one VTK view (with app.view3d, the only modules that import pyvista /
VTK):

`BasisGrid` (the basis explorer's small multiples, the paper's Fig. 7 and beyond) is a
second pyvistaqt view showing a row of hands, V_1 + t V_k for each component k, and below
it the row V_1 - t V_k, each coloured by |V_k| on one shared colour scale (one colour bar),
with a label over each hand; app.controllers.basis poses them and places them side by side.

`show_gallery` draws every subject's hand side by side into the 3D view (app.scene's
gallery), and `ClickPicker` turns a click on one into the subject picked (the linked
selection's third place).
"""
from __future__ import annotations

import os

os.environ.setdefault("QT_API", "pyside6")

import numpy as np  # noqa: E402
import pyvista as pv  # noqa: E402

from handstudio.app.view3d import SKIN, VtkView, vertex_normals  # noqa: E402

BAR_TITLE = "offset of V_k (mm)"   # (VTK's title font has no "|")


class BasisGrid(VtkView):
    """A VTK view of several hand surfaces at once (the basis components)."""

    def __init__(self, parent=None):
        super().__init__(parent)
        self.shown = []             # the meshes' names
        self.clim = None

    def show_hands(self, hands, faces, clim, labels, direction, viewup) -> None:
        """hands: [(vertices (N, 3), scalars (N,) or None)]; faces (F, 3); clim (lo, hi) of
        every scalar; labels: [(position (3,), text)]; the camera looks along `direction`
        with `viewup` up, at all of them."""
        pl = self.plotter
        pl.clear_actors()
        for name in list(pl.scalar_bars.keys()):
            pl.remove_scalar_bar(name, render=False)
        self.shown, self.clim = [], tuple(clim)
        cells = np.column_stack([np.full(len(faces), 3), np.asarray(faces, np.int64)]).ravel()
        bar = False
        for i, (v, scalars) in enumerate(hands):
            mesh = pv.PolyData(np.asarray(v, float), cells)
            mesh.point_data["Normals"] = vertex_normals(v, faces)
            mesh.point_data.active_normals_name = "Normals"
            kw = dict(color=SKIN)
            if scalars is not None:
                mesh.point_data["magnitude"] = np.asarray(scalars, float)
                kw = dict(scalars="magnitude", cmap="viridis", clim=self.clim,
                          show_scalar_bar=not bar)
                if not bar:
                    kw["scalar_bar_args"] = dict(title=BAR_TITLE, vertical=False,
                                                 position_x=0.3, position_y=0.02, width=0.4,
                                                 height=0.07, n_labels=5, fmt="%.1f",
                                                 color="white", title_font_size=16,
                                                 label_font_size=14)
                    bar = True
            name = f"hand{i}"
            pl.add_mesh(mesh, name=name, interpolation="phong", specular=0.15,
                        specular_power=20, ambient=0.15, diffuse=0.85, reset_camera=False,
                        render=False, **kw)
            self.shown.append(name)
        if labels:
            pts = np.array([p for p, _ in labels], float)
            pl.add_point_labels(pts, [t for _, t in labels], name="labels", font_size=16,
                                text_color="white", shape=None, show_points=False,
                                always_visible=True, render=False)
        ren = pl.renderer
        ren.view_vector(tuple(float(x) for x in direction),
                        viewup=tuple(float(x) for x in viewup), render=False)
        # room under the hands for the colour bar: the bounds reach further down the screen
        parts = [np.asarray(v, float) for v, _ in hands]
        if labels:
            parts.append(np.array([p for p, _ in labels], float))
        pts = np.vstack(parts)
        lo, hi = pts.min(0), pts.max(0)
        down = -np.asarray(viewup, float) / np.linalg.norm(viewup)
        extra = 0.22 * float(np.ptp(pts @ down))
        lo2, hi2 = np.minimum(lo, lo + extra * down), np.maximum(hi, hi + extra * down)
        ren.reset_camera(render=False, bounds=(lo2[0], hi2[0], lo2[1], hi2[1], lo2[2], hi2[2]))
        ren.camera.zoom(1.2)
        pl.render()



# ---------------------------------------------------------------------------------------
# the 3D view's gallery: every subject's hand side by side, picked by a click
# ---------------------------------------------------------------------------------------
GALLERY = "gallery"


def show_gallery(plotter, hands, faces, labels, highlight=None) -> list:
    """Draw hands [(vertices (N, 3), rgb 0..255)] with faces (F, 3) into a pyvista
    `plotter` (actors "gallery<i>"), labels [(position, text)] over them, label `highlight`
    (an index) in yellow. Returns the actors, in order."""
    clear_gallery(plotter)
    cells = np.column_stack([np.full(len(faces), 3), np.asarray(faces, np.int64)]).ravel()
    actors = []
    for i, (v, rgb) in enumerate(hands):
        mesh = pv.PolyData(np.asarray(v, float), cells)
        mesh.point_data["Normals"] = vertex_normals(v, faces)
        mesh.point_data.active_normals_name = "Normals"
        actors.append(plotter.add_mesh(mesh, name=f"{GALLERY}{i}", color=tuple(
            c / 255.0 for c in rgb), interpolation="phong", specular=0.2, ambient=0.2,
            reset_camera=False, render=False))
    for k, color in (("rest", "white"), ("selected", "yellow")):
        chosen = [(p, t) for i, (p, t) in enumerate(labels) if (i == highlight) == (k != "rest")]
        if chosen:
            plotter.add_point_labels(np.array([p for p, _ in chosen], float),
                                     [t for _, t in chosen], name=f"{GALLERY}-labels-{k}",
                                     font_size=16 if k == "rest" else 19, text_color=color,
                                     shape=None, show_points=False, always_visible=True,
                                     render=False)
    return actors


def clear_gallery(plotter) -> None:
    for name in [n for n in plotter.actors if str(n).startswith(GALLERY)]:
        plotter.remove_actor(name, render=False)


class ClickPicker:
    """Calls on_click(actor or None) when the left button is pressed and released at the
    same place (a click, not a drag: the camera's rotation is a drag) over a VTK view."""

    TOLERANCE_PX = 4

    def __init__(self, plotter, on_click):
        from vtkmodules.vtkRenderingCore import vtkPropPicker

        self.plotter, self.on_click = plotter, on_click
        self.picker = vtkPropPicker()
        self._down = None
        # through pyvista's interactor: it registers the release on the interactor style,
        # which otherwise swallows it
        plotter.iren.add_observer("LeftButtonPressEvent", self._press)
        plotter.iren.add_observer("LeftButtonReleaseEvent", self._release)

    def _press(self, *_a) -> None:
        self._down = self.plotter.iren.interactor.GetEventPosition()

    def _release(self, *_a) -> None:
        down, self._down = self._down, None
        x, y = self.plotter.iren.interactor.GetEventPosition()
        if down is None or abs(x - down[0]) > self.TOLERANCE_PX or \
                abs(y - down[1]) > self.TOLERANCE_PX:
            return
        self.pick(x, y)

    def pick(self, x: int, y: int):
        """Pick at display position (x, y) (from the bottom left); on_click(actor)."""
        self.picker.Pick(x, y, 0, self.plotter.renderer)
        actor = self.picker.GetActor()
        self.on_click(actor)
        return actor
