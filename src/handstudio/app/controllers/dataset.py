"""Which subject and frame the window shows, and what the session's subjects add up to
(the dataset panel's tree, the fit report line, the shape scatter)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
from PySide6 import QtCore

from handstudio.app import session as sess
from handstudio.engine.core.errors import HandStudioError


class DatasetController(QtCore.QObject):
    """Selecting frames and subjects of window.session; adding subjects to it."""

    def __init__(self, window):
        super().__init__(window)
        self.window = window
        window.dataset_panel.frame_selected.connect(self.select_frame)
        window.dataset_panel.subject_selected.connect(self.select_subject)
        window.scatter_panel.subject_clicked.connect(self.show_subject_hand)

    @property
    def subjects(self) -> list:
        return self.window.session.subjects

    def current_subject(self):
        """Index of the subject that Fit/Capture act on, or None."""
        cur = self.window.current
        if cur is not None and 0 <= cur[0] < len(self.subjects):
            return cur[0]
        return self.window.dataset_panel.current_subject()

    def shown_frame_index(self, si: int) -> int:
        """The frame of subject `si` shown now (0 when another subject's is)."""
        cur = self.window.current
        return cur[1] if cur is not None and cur[0] == si else 0

    def shown_result(self):
        """(FitResult, frame index) when the shown frame's subject was fitted with a model of
        this topology, else (None, None)."""
        w = self.window
        if w.current is None or w.live.source is not None:
            return None, None
        si, fi = w.current
        if not 0 <= si < len(self.subjects):
            return None, None
        res = self.subjects[si].result
        if res is None or fi < 0 or fi >= res.n_frames:
            return None, None
        if res.model.n_vertices != w.model.n_vertices or \
                not np.array_equal(res.model.faces, w.model.faces):
            return None, None
        return res, fi

    # ---- showing ---------------------------------------------------------------------
    def show_frame(self, frame) -> None:
        """Show an engine Frame's points (camera frame, metres) and look from the camera."""
        w = self.window
        first = w.frame is None
        w.frame = frame
        w.scene.update_now()
        if first:
            w.scene.view_from_camera()
        w.statusBar().showMessage(f"{len(frame.points)} points from {frame.source}", 10000)

    def select_frame(self, subject: int, frame: int) -> bool:
        """Show frame `frame` of subject `subject` (and its fitted pose, if fitted)."""
        w = self.window
        entry = self.subjects[subject]
        try:
            fr = entry.frames[frame].load()
        except HandStudioError as exc:
            w.warn("Could not load frame", str(exc))
            return False
        other_subject = w.current is not None and w.current[0] != subject
        w.current = (subject, frame)
        w.dataset_panel.select(subject, frame, emit=False)
        self.show_fit_report(subject)
        res = entry.result
        fitted = res is not None and frame < res.n_frames
        if fitted and w.scene.override is None:
            w.edits.apply(res.thetas[frame], res.beta)
        if other_subject and w.frame is not None and len(fr.points):
            # another subject's points may be elsewhere: frame them (with the hand, unless
            # it is fitted to them), set before show_frame's one draw
            hand = w.scene.surface_vertices
            pts = fr.points if fitted or hand is None else np.vstack([fr.points, hand])
            w.scene.frame_on_points(render=False, points=pts)
        self.show_frame(fr)
        return True

    def select_subject(self, subject: int) -> None:
        if self.subjects[subject].frames:
            self.select_frame(subject, 0)
        else:
            self.window.current = (subject, -1)
            self.show_fit_report(subject)

    def show_subject_hand(self, subject: int) -> None:
        """Select a subject (from the scatter) and show its hand: its beta, its pose."""
        w = self.window
        entry = self.subjects[subject]
        beta = entry.fitted_beta
        if entry.frames:
            self.select_frame(subject, 0)
        else:
            w.current = (subject, -1)
            w.dataset_panel.select(subject, -1, emit=False)
            self.show_fit_report(subject)
        if beta is not None:
            theta = entry.result.thetas[0] if entry.result is not None else w.panel.theta()
            w.edits.edit(theta, beta, "select")
        w.scene.update_now()

    def show_fit_report(self, si) -> None:
        """The fit panel's report line: the fit of subject `si` (the selected one)."""
        ok = si is not None and 0 <= si < len(self.subjects)
        entry = self.subjects[si] if ok else None
        if entry is None or entry.result is None:
            self.window.fit_panel.set_report("No fit yet." if entry is None else
                                             f"{entry.name}: no fit yet.")
            return
        r = entry.result.report
        self.window.fit_panel.set_report(
            f"{entry.name}: {r.get('frames', 0)} frame(s), {r.get('n_points', 0)} points: "
            f"RMSE {r.get('rmse_mm', float('nan')):.2f} mm, "
            f"MAE {r.get('mae_mm', float('nan')):.2f} mm, "
            f"{100 * r.get('within_5mm', 0):.0f}% within 5 mm; {r.get('iterations', 0)} "
            f"iterations, {r.get('seconds', 0):.1f} s ({r.get('stopped', '')}, "
            f"init {r.get('init', '')})" + "".join(
                f"\nWarning: {x.get('message', '')}; likely cause: {x.get('cause', '')}"
                for x in r.get("warnings") or []))

    def refresh(self) -> None:
        """The subjects changed: the tree and the scatter again."""
        self.window.dataset_panel.refresh()
        self.refresh_scatter()

    def refresh_scatter(self) -> None:
        K = self.window.model.K
        idx, betas, groups = [], [], []
        for i, s in enumerate(self.subjects):
            b = s.fitted_beta
            if b is not None and len(b) == K:
                idx.append(i)
                betas.append(np.asarray(b, float))
                groups.append(s.group)
        self.window.scatter_panel.set_data(idx, np.array(betas).reshape(len(idx), K), groups)

    # ---- adding ----------------------------------------------------------------------
    def added(self, indices, select_frame: int = 0) -> None:
        """Subjects `indices` were added (or grew): list them, show the first one's frame."""
        self.window.session.modified = True
        self.refresh()
        if indices:
            si = indices[0]
            if self.subjects[si].frames:
                self.select_frame(si, min(select_frame, len(self.subjects[si].frames) - 1))

    def add_file_frame(self, ref) -> None:
        """Add a loaded frame to the "Opened files" subject and show it."""
        si = self.window.session.subject_named(sess.LOOSE_SUBJECT)
        self.subjects[si].frames.append(ref)
        self.added([si], len(self.subjects[si].frames) - 1)

    def add_result_entry(self, entry) -> None:
        """A fitted subject from a result file: its model, frames, residuals, pose."""
        w = self.window
        res = entry.result
        if res.model is not w.model:
            w.set_model(res.model, source=f"model of {Path(entry.path).name}")
        idx = w.session.add([entry])
        w.current = None
        self.added(idx)
        w.scene.view_from_camera()

    def replace(self, entries) -> None:
        """The session is now `entries` (a project opened): nothing shown yet."""
        w = self.window
        self.subjects[:] = entries
        w.current, w.frame = None, None
        w.view.clear("cloud")
