"""Fit > Train model on dataset: engine.learn.training.train_model over every subject with
frames (app.workers.TrainWorker, a child process); the learned model becomes the session's.
A cancelled training resumes from its checkpoint when run again. The dialog also asks where
it runs (app.session.ClusterChoice, kept by app.settings.cluster_choice): the threads of
one process, as before, or Dask (a local cluster of N worker processes, or a scheduler's
address), as `handstudio train --workers N | --scheduler ADDRESS`; the same result up to
rounding, and the same checkpoint."""
from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from handstudio.app import workers
from handstudio.app.controllers.jobs import JobController
from handstudio.app.panels.job_dialogs import TrainDialog, dialog_accepted
from handstudio.app.session import ClusterChoice
from handstudio.app.settings import cluster_choice, save_cluster_choice
from handstudio.engine.core.errors import HandStudioError


class TrainController(JobController):
    """`options_override` (tests, scripts): TrainOptions to use (K replaced);
    `checkpoint_override`: where to checkpoint instead of beside the project; `choice`:
    where the running (or last) training runs."""

    title = "Training"

    def __init__(self, window):
        super().__init__(window)
        self.options_override = None
        self.checkpoint_override = None
        self.K, self.schedule = 3, "small"
        self.choice = ClusterChoice("threads")
        self.subjects: list = []                 # indices of the subjects trained on
        self.progress_count = 0
        self.started_time = self.last_seconds = None

    def options(self, template, K: int, schedule: str):
        """TrainOptions for K and a schedule name: "small" (Algorithm 1 with one LocalOpt
        of 8 iterations per stage, minutes) or "standard" (Algorithm 1, 4 x 25)."""
        if self.options_override is not None:
            return replace(self.options_override, K=int(K))
        from handstudio.engine.fit.schedules import train_schedule
        from handstudio.engine.fit.subject import default_options
        from handstudio.engine.learn.trainer import TrainOptions

        sched = train_schedule(schedule)
        return TrainOptions(K=int(K), fit=replace(default_options(template), schedule=sched),
                            schedule=sched)

    def checkpoint(self) -> Path:
        """Where training checkpoints (and so resumes after a cancel): beside the saved
        project, else in the temporary folder."""
        if self.checkpoint_override is not None:
            return Path(self.checkpoint_override)
        if self.window.files.project_path is not None:
            return Path(str(self.window.files.project_path) + ".train-checkpoint.npz")
        import tempfile

        return Path(tempfile.gettempdir()) / "handstudio-train-checkpoint.npz"

    def dialog(self) -> bool:
        """Fit > Train model on dataset...: ask K, the schedule (TRAIN_SCHEDULES) and where
        to run, then start."""
        from handstudio.engine.fit.schedules import TRAIN_SCHEDULES

        labels = {name: f"{name} (Algorithm 1, {r} x {i} iterations per stage)"
                  for name, (r, i) in TRAIN_SCHEDULES.items()}
        dlg = TrainDialog(cluster_choice("train", "threads"), labels, K=self.K,
                          parent=self.window)
        if not dialog_accepted(dlg):
            return False
        v = dlg.values()
        save_cluster_choice("train", v["choice"])
        return self.start(v["K"], v["schedule"], v["choice"])

    def start(self, K: int = 3, schedule: str = "small", choice: ClusterChoice | None = None) -> bool:
        """Learn a model with K components over every subject with frames in the dataset
        panel (init "rigid"), where `choice` says (default: this process's threads)."""
        self.K, self.schedule = int(K), schedule
        self.choice = choice or ClusterChoice("threads")
        return super().start()

    def make_worker(self):
        w = self.window
        idx = [i for i, s in enumerate(w.session.subjects) if s.frames]
        if not idx:
            w.warn("Nothing to train on", "Open a dataset first (File > Open Folder).")
            return None
        from handstudio.engine.model.template import load_template

        template = load_template()
        try:
            options = self.options(template, self.K, self.schedule)
        except HandStudioError as exc:
            w.warn("Could not train", str(exc))
            return None
        self.subjects = idx
        subs = [w.session.subjects[i] for i in idx]
        return workers.TrainWorker(template, [s.frames for s in subs], options,
                                   [s.group or "" for s in subs], [s.name for s in subs],
                                   init="rigid", checkpoint_path=self.checkpoint(),
                                   **self.choice.kwargs())

    def status_text(self) -> tuple:
        text = (f"Training K={self.K} on {len(self.subjects)} subjects "
                f"{self.choice.describe()}: starting...")
        return text, False

    def on_started(self) -> None:
        self.progress_count = 0
        self.started_time = time.perf_counter()
        self.window.energy_plot.clear_curve()

    def on_progress(self, info: dict) -> None:
        self.progress_count += 1
        e = info.get("energy")
        self.window.jobs.show(f"Training: {info.get('stage', '')}  iteration "
                              f"{info.get('iteration', info.get('step', 0))}"
                              + (f"  E={e:.4g}" if e is not None else ""),
                              info.get("step", 0), info.get("total", 0))
        if e is not None:
            self.window.energy_plot.add_point(self.progress_count, e)

    def on_returned(self, model) -> None:
        """The learned model becomes the session's model; each trained subject's beta is
        its TrainState.betas row (its old fit result, of the previous model, is dropped)."""
        w = self.window
        betas = np.asarray(model.meta.get("betas", []), float).reshape(-1, model.K)
        w.set_model(model, source=f"trained model (K={model.K})")
        for row, si in zip(betas, self.subjects):
            entry = w.session.subjects[si]
            entry.result, entry.beta = None, row
        w.session.modified = True
        w.dataset.refresh()
        te = model.meta.get("train_error", {})
        self.last_seconds = time.perf_counter() - self.started_time
        w.statusBar().showMessage(
            f"Trained K={model.K} on {len(betas)} subjects: train RMSE "
            f"{te.get('rmse_mm', float('nan')):.2f} mm, MAE {te.get('mae_mm', float('nan')):.2f} mm"
            f" ({self.last_seconds:.0f} s"
            + (f", {self.choice.describe()}" if self.choice.dask else "") + ")", 15000)

    def on_aborted(self) -> None:
        self.window.statusBar().showMessage(f"Training cancelled; run it again to resume from "
                                            f"{self.checkpoint()}", 15000)
