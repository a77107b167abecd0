"""Dataset > Fit all subjects: every subject with frames personalised by
engine.jobs.dataset_fit.fit_dataset, each subject a Dask task (`handstudio fit DATASET` in the
window), on app.dataset_worker.FitAllWorker.

The dialog asks for a results folder and where to run (a local Dask cluster of N worker
processes, or a scheduler's address: app.settings.cluster_choice keeps the choice); tests
and scripts call start(folder, choice). Every subject starts from the automatic alignment
and uses the fit panel's schedule; its frames are the ones the window holds (read with
app.session.DEFAULT_DEPTH_OPTIONS, whose max_points the fit is told, so a results folder
of `handstudio fit DATASET --points 1000 --schedule S` resumes here and the other way
round). The bar is busy while the cluster starts and its workers load the kernels; as each
subject ends, the status line says "subject i of n: NAME (rmse ...)", the bar counts
subjects, and its result is attached to the session's subject: the Dataset dock shows its
RMSE, the shape-space plot its beta, the fit table its frames, and the view its fitted
hand if it is the subject shown (framed on its points when the run ends). Cancel
stops the running fits within an LM iteration and keeps what finished (in the session and
in the folder); the same folder resumes the rest.
"""
from __future__ import annotations

from pathlib import Path

from handstudio.app import session as sess
from handstudio.app import workers
from handstudio.app.controllers.jobs import JobController
from handstudio.app.dataset_worker import FitAllWorker
from handstudio.app.panels.job_dialogs import FitAllDialog, dialog_accepted
from handstudio.app.settings import cluster_choice, save_cluster_choice, settings

SETTINGS_JOB = "fit_all"
STOP_WAIT_MS = 60000       # the window closing: the fits stop, the cluster closes


class FitAllController(JobController):
    """`in_process`: fit_dataset in a child process (app.dataset_process), else on the
    worker's thread. After a run: `out`, `summary` (summary.json, "cancelled" in it) and
    `attached` (the names whose results were attached, in the order they came)."""

    title = "Fit all subjects"
    waits_for_kernels = True

    def __init__(self, state, jobs, warn, *, fit_panel, dataset, scene, parent=None):
        super().__init__(state, jobs, warn, parent)
        self.fit_panel, self.dataset, self.scene = fit_panel, dataset, scene
        self.parent_widget = parent
        self.in_process = True
        self.out = self.choice = self.summary = None
        self.entries: dict = {}          # name -> the session's SubjectEntry being fitted
        self.attached: list = []
        self.failed: list = []           # (name, error)

    def candidates(self) -> list:
        """The session's subjects with frames (what Fit all fits), in order."""
        return [s for s in self.state.subjects if s.frames]

    def default_folder(self) -> str:
        """DATASET-results beside the subjects' folder, else the folder used last. (Not
        the last one for every dataset: a results folder resumes by subject name and
        settings, so another dataset's subjects of the same names would take its results.)"""
        where = sess.common_folder(s.path for s in self.candidates())
        if where is not None:
            return str(where.parent / f"{where.name}-results")
        return str(settings().value("fit_all/folder", "") or "")

    def dialog(self) -> bool:
        """Fit > Fit all subjects... (and the Dataset dock's button): ask, then start."""
        from handstudio.engine.fit.schedules import FIT_LABELS

        n = len(self.candidates())
        if not n:
            return self.start(None)          # (says there is nothing to fit)
        schedule = self.fit_panel.schedule()
        dlg = FitAllDialog(cluster_choice(SETTINGS_JOB, "local"), self.default_folder(), n,
                           FIT_LABELS.get(schedule, schedule), self.parent_widget)
        if not dialog_accepted(dlg):
            return False
        choice = dlg.choice()
        save_cluster_choice(SETTINGS_JOB, choice)
        settings().setValue("fit_all/folder", dlg.folder())
        return self.start(dlg.folder(), choice)

    def start(self, out, choice: sess.ClusterChoice | None = None) -> bool:
        """Fit every subject with frames into the results folder `out`, on `choice`
        (default: the last one chosen, else a local cluster of 2 workers)."""
        self.out = None if out is None else Path(out)
        self.choice = choice or cluster_choice(SETTINGS_JOB, "local")
        return super().start()

    def make_worker(self):
        from handstudio.engine.jobs.dataset_fit import plain_name

        subjects = self.candidates()
        if not subjects:
            self.warn("Nothing to fit", "Open a dataset first (File > Open Folder): Fit all "
                                     "subjects fits every subject that has frames.")
            return None
        if self.out is None:
            self.warn("No results folder", "Choose a folder for the results.")
            return None
        if not self.choice.dask:
            self.warn("Fit all subjects", "Fit all subjects runs on Dask: a local cluster or a "
                                       "scheduler's address.")
            return None
        names = [s.name for s in subjects]
        twice = sorted({n for n in names if names.count(n) > 1})
        bad = [n for n in names if not plain_name(n)]
        if twice or bad:
            why = (f"two subjects are named {twice[0]!r}" if twice else
                   f"the name {bad[0]!r} cannot name a file")
            self.warn("Cannot fit all subjects", f"Each result file is named after its subject: "
                                              f"{why}. Open the subjects under names of "
                                              f"their own.")
            return None
        self.entries = dict(zip(names, subjects))
        self.attached, self.failed, self.summary = [], [], None
        return FitAllWorker(self.state.model, subjects, self.out, self.fit_panel.schedule(),
                            sess.DEFAULT_DEPTH_OPTIONS.max_points, self.choice,
                            process=self.in_process)

    def status_text(self) -> tuple:
        if not self.ready():
            return super().status_text()
        text = (f"Fitting {len(self.entries)} subjects {self.choice.describe()}: starting "
                f"the cluster...")
        return text, False

    def on_progress(self, info: dict) -> None:
        """One subject ended: say so, and attach its result to the session's subject."""
        name, status = info.get("subject", "?"), info.get("status")
        rmse = info.get("rmse_mm")
        if status == "failed":
            what = "failed: " + (str(info.get("error") or "").splitlines() or [""])[0]
        elif rmse is None:
            what = str(status)
        else:
            what = f"rmse {rmse:.2f} mm" + (", from an earlier run" if status == "resumed" else "")
        step, total = info.get("step", 0), info.get("total", 0)
        self.status.progress(f"Fit all: subject {step} of {total}: {name} ({what})",
                             step / total if total else None, phase="fitting subjects",
                             counter=f"{step} of {total} subjects")
        if status == "failed":
            self.failed.append((name, str(info.get("error", ""))))
        res = info.get("result")
        entry = self.entries.get(name)
        st = self.state
        i = next((k for k, s in enumerate(st.subjects) if s is entry), None)
        if res is None or i is None:
            return                           # (the session was replaced meanwhile)
        st.set_result(i, res)
        self.attached.append(name)
        sel = st.selection
        if sel is not None and sel[0] == i and sel[1] >= 0:
            self.dataset.select_frame(i, sel[1])          # the shown frame's fitted hand

    def on_returned(self, summary: dict) -> None:
        self.summary = summary
        out = self.out
        done, total = summary.get("done", 0), summary.get("total", len(self.entries))
        if summary.get("cancelled"):
            text = (f"Fit all cancelled: {done} of {total} subjects done, kept in {out}; "
                    f"run it again on that folder to fit the rest")
        else:
            resumed = sum(bool(r.get("resumed")) for r in summary.get("subjects", []))
            pooled = (summary.get("pooled") or {}).get("rmse_mm")
            text = (f"Fitted {done} of {total} subjects"
                    + (f" ({resumed} from an earlier run)" if resumed else "")
                    + (f", pooled RMSE {pooled:.2f} mm" if pooled is not None else "")
                    + f" -> {out / 'summary.json'}")
        self.conclude(text, ok=not summary.get("cancelled"))
        if self.failed:
            self.warn("Some subjects failed", f"{len(self.failed)} of {total} subjects failed "
                   f"(see {out / 'summary.json'}):\n" + "\n".join(
                       f"{n}: {e.splitlines()[0] if e else ''}" for n, e in self.failed[:10]))

    def on_ended(self) -> None:
        self.entries = {}
        sel = self.state.selection
        if sel is not None and self.state.frame is not None and not self.state.live:
            self.scene.frame_on_points()          # the fitted hand and its points in view

    def stop(self) -> None:
        """The window closing: cancel, and wait for the fits to stop and the cluster to
        close (longer than the other jobs: a cluster takes seconds to close)."""
        if self.worker is not None:
            workers.stop(self.worker, STOP_WAIT_MS)
