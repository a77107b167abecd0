"""What the window shows: the model, the selected subject and frame, and what the session's
subjects add up to (the dataset tree, the fit report line, the shape-space plot, the fit
table).

Linked selection: the dataset tree, the shape-space plot, the fit table and the 3D view's
subjects all ask select_subject / select_frame here; the app state's one selection
(app.state.AppState.select) then shows in each of them, and the view shows the subject's
frame, its fitted hand and its residuals. Changing subject also resets the fit panel's
per-subject choice ("Start the fit from this pose": the pose was set for another subject).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
from PySide6 import QtCore

from handstudio.app import session as sess
from handstudio.engine.core.errors import HandStudioError


def fit_report_text(entry) -> str:
    """The fit panel's report line of a subject (its fit, or "no fit yet")."""
    if entry is None:
        return "No fit yet."
    if entry.result is None:
        return f"{entry.name}: no fit yet."
    r = entry.result.report
    return (f"{entry.name}: {r.get('frames', 0)} frame(s), {r.get('n_points', 0)} points: "
            f"RMSE {r.get('rmse_mm', float('nan')):.2f} mm, "
            f"MAE {r.get('mae_mm', float('nan')):.2f} mm, "
            f"{100 * r.get('within_5mm', 0):.0f}% within 5 mm; {r.get('iterations', 0)} "
            f"iterations, {r.get('seconds', 0):.1f} s ({r.get('stopped', '')}, "
            f"init {r.get('init', '')})" + "".join(
                f"\nWarning: {x.get('message', '')}; likely cause: {x.get('cause', '')}"
                for x in r.get("warnings") or []))


class DatasetController(QtCore.QObject):
    """The shown model, subject and frame of `state` (app.state.AppState). It uses the
    panels that list or plot subjects (`dataset_panel`, `scatter_panel`, `inspect_panel`),
    the fit panel (report line, per-subject choices), the pose and basis panels (a new
    model's sliders), the pose edits, the scene and the 3D view."""

    def __init__(self, state, *, dataset_panel, scatter_panel, inspect_panel, fit_panel,
                 pose, basis_panel, edits, scene, view, warn, parent=None):
        super().__init__(parent)
        self.state, self.warn = state, warn
        self.dataset_panel, self.scatter_panel = dataset_panel, scatter_panel
        self.inspect_panel, self.fit_panel = inspect_panel, fit_panel
        self.pose, self.basis_panel, self.edits = pose, basis_panel, edits
        self.scene, self.view = scene, view
        dataset_panel.frame_selected.connect(self.select_frame)
        dataset_panel.subject_selected.connect(self.select_subject)
        scatter_panel.subject_clicked.connect(self.select_subject)
        scatter_panel.axes_changed.connect(state.set_scatter)
        inspect_panel.frame_clicked.connect(self.select_frame)
        state.subjects_changed.connect(self.refresh)
        state.result_changed.connect(self._result_changed)
        state.selection_changed.connect(self._selection_changed)
        state.model_changed.connect(self._model_changed)
        state.view_changed.connect(lambda: scatter_panel.set_axes(state.scatter))

    @property
    def subjects(self) -> list:
        return self.state.subjects

    def current_subject(self):
        """Index of the subject that Fit/Capture act on, or None."""
        si = self.state.selected_subject()
        if si is not None:
            return si
        return self.dataset_panel.current_subject()

    def shown_frame_index(self, si: int) -> int:
        """The frame of subject `si` shown now (0 when another subject's is)."""
        sel = self.state.selection
        return sel[1] if sel is not None and sel[0] == si and sel[1] >= 0 else 0

    def shown_result(self):
        return self.state.shown_result()

    # ---- selecting (linked: every place that lists subjects asks here) ---------------
    def select_frame(self, subject: int, frame: int) -> bool:
        """Show frame `frame` of subject `subject` (and its fitted pose, if fitted); frame
        -1: the subject (select_subject)."""
        if frame < 0:
            return self.select_subject(subject)
        st = self.state
        entry = st.subject(subject)
        if entry is None or not 0 <= frame < len(entry.frames):
            return False
        try:
            fr = entry.frames[frame].load()
        except HandStudioError as exc:
            self.warn("Could not load frame", str(exc))
            return False
        first = st.frame is None
        other_subject = st.selection is not None and st.selection[0] != subject
        if other_subject:
            self.fit_panel.reset_subject_choices()
        res = entry.result
        fitted = res is not None and frame < res.n_frames
        if fitted and self.scene.override is None:
            self.edits.apply(res.thetas[frame], res.beta)
        elif entry.fitted_beta is not None and len(entry.fitted_beta) == st.model.K \
                and self.scene.override is None:                    # a trained shape
            th = entry.thetas
            theta = th[frame] if th is not None and frame < len(th) and \
                len(th[frame]) == st.model.n_dofs else self.pose.theta()
            self.edits.apply(theta, entry.fitted_beta)
        st.select(subject, frame, shown=fr)
        if (other_subject or first) and len(fr.points):
            # another subject's points may be elsewhere: frame them (with the hand, unless
            # it is fitted to them), set before the one draw below
            hand = self.scene.surface_vertices
            pts = fr.points if fitted or hand is None else np.vstack([fr.points, hand])
            self.scene.frame_on_points(render=False, points=pts)
        self.scene.update_now()
        st.status.say(f"{len(fr.points)} points from {Path(str(fr.source)).name or fr.source}")
        return True

    def select_subject(self, subject: int) -> bool:
        """Select a subject (the tree's subject row, a marker in the shape-space plot, a
        hand in the 3D view): its frame shown (the one shown if it is this subject's, else
        its first) with its fitted hand."""
        entry = self.state.subject(subject)
        if entry is None:
            return False
        if entry.frames:
            return self.select_frame(subject, self.shown_frame_index(subject)
                                     if self.state.selected_subject() == subject else 0)
        if self.state.selected_subject() != subject:
            self.fit_panel.reset_subject_choices()
        beta = entry.fitted_beta
        if beta is not None and len(beta) == self.state.model.K:
            theta = entry.result.thetas[0] if entry.result is not None else self.pose.theta()
            self.edits.apply(theta, beta)
        self.state.show_frame(None)              # (not another subject's points)
        self.state.select(subject, -1)
        self.scene.update_now()
        return True

    def _selection_changed(self) -> None:
        """Every list and plot of subjects shows the one selection."""
        sel = self.state.selection
        if sel is None:
            self.dataset_panel.select(None, emit=False)
        else:
            self.dataset_panel.select(sel[0], sel[1], emit=False)
        si = self.state.selected_subject()
        self.scatter_panel.set_selected(si)
        self.inspect_panel.set_selected(sel)
        self.fit_panel.set_report(fit_report_text(self.state.subject(si)))

    # ---- what the subjects add up to -------------------------------------------------
    def refresh(self) -> None:
        """The subjects changed: the tree, the plot and the table again."""
        self.dataset_panel.refresh()
        self.refresh_scatter()
        self.inspect_panel.set_subjects(self.subjects)
        self._selection_changed()

    def _result_changed(self, i: int) -> None:
        self.refresh()

    def refresh_scatter(self) -> None:
        K = self.state.model.K
        idx, betas, groups, names = [], [], [], []
        for i, s in enumerate(self.subjects):
            b = s.fitted_beta
            if b is not None and len(b) == K:
                idx.append(i)
                betas.append(np.asarray(b, float))
                groups.append(s.group)
                names.append(s.name)
        self.scatter_panel.set_data(idx, np.array(betas).reshape(len(idx), K), groups, names)
        self.scatter_panel.set_selected(self.state.selected_subject())

    # ---- the model -------------------------------------------------------------------
    def _model_changed(self) -> None:
        """A new model: the limit-mesh operator, the sliders, the basis panel, the view."""
        model = self.state.model
        self.scene.set_model(model)
        if self.pose.model is not model:
            self.pose.set_model(model)
        self.edits.reset()                       # edits of another model's DOFs
        std = np.asarray(model.meta.get("beta_std", np.ones(model.K)), float).ravel()
        self.basis_panel.set_model(model, float(np.max(std[1:])) if model.K > 1 and
                                   std.shape == (model.K,) else 1.0)
        self.view.clear("hand")
        self.scene.update_now()
        if self.state.frame is None:
            self.scene.view_hand()
        else:
            self.scene.frame_on_points()
        self.refresh_scatter()
        self.state.status.say(f"Loaded {self.state.source}")

    # ---- adding and closing ----------------------------------------------------------
    def added(self, indices, select_frame: int = 0) -> None:
        """Subjects `indices` were added (or grew): show the first one's frame."""
        if indices:
            si = indices[0]
            if self.subjects[si].frames:
                self.select_frame(si, min(select_frame, len(self.subjects[si].frames) - 1))

    def add_file_frame(self, ref) -> None:
        """Add a loaded frame to the "Opened files" subject and show it."""
        st = self.state
        si = st.session.find(sess.LOOSE_SUBJECT)
        if si is None:
            si = st.add_subjects([sess.SubjectEntry(sess.LOOSE_SUBJECT, [ref])])[0]
        else:
            st.subjects[si].frames.append(ref)
            st.frames_added(si)
        self.added([si], len(self.subjects[si].frames) - 1)

    def add_result_entry(self, entry) -> None:
        """A fitted subject from a result file: its model, frames, residuals, pose."""
        st = self.state
        res = entry.result
        if res.model is not st.model:
            st.set_model(res.model, source=f"model of {Path(entry.path).name}")
        idx = st.add_subjects([entry])
        self.added(idx)
        self.scene.view_from_camera()

    def close_subject(self, si=None) -> bool:
        """File > Close subject: the selected subject (or `si`) leaves the session."""
        si = self.current_subject() if si is None else si
        entry = self.state.subject(si)
        if entry is None:
            return False
        self.state.remove_subject(si)
        self.view.clear("cloud")
        self.scene.update_now()
        self.state.status.say(f"Closed {entry.name}")
        return True

    def replace(self, entries) -> None:
        """The session is now `entries` (a project opened, or start over): nothing shown."""
        self.state.replace_subjects(entries)
        self.fit_panel.reset_subject_choices()
        self.view.clear("cloud")
