"""Fit > Train model on dataset: engine.learn.training.train_model over every subject with
frames (app.workers.TrainWorker, a child process); the learned model becomes the session's.
A cancelled training resumes from its checkpoint when run again. The dialog also asks where
it runs (app.session.ClusterChoice, kept by app.settings.cluster_choice): the threads of
one process, as before, or Dask (a local cluster of N worker processes, or a scheduler's
address), as `handstudio train --workers N | --scheduler ADDRESS`; the same result up to
rounding, and the same checkpoint. It shows and lets the user pick the file the learned
model is saved to and the checkpoint (by default MODEL.npz.checkpoint.npz beside it, as the
command line's). The status line names the phase: initialising (the template aligned to
each subject's frames; the first run after an install also compiles the training's
kernels), then each stage, subject by subject while the model is fixed."""
from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from handstudio.app import workers
from handstudio.app.controllers.jobs import JobController
from handstudio.app.panels.job_dialogs import TrainDialog, dialog_accepted
from handstudio.app.session import ClusterChoice, common_folder
from handstudio.app.settings import cluster_choice, save_cluster_choice
from handstudio.engine.core.errors import HandStudioError


def checkpoint_for(model_path) -> Path:
    """MODEL.npz.checkpoint.npz beside MODEL.npz (`handstudio train`'s checkpoint)."""
    return Path(str(model_path) + ".checkpoint.npz")


class TrainController(JobController):
    """`options_override` (tests, scripts): TrainOptions to use (K replaced);
    `checkpoint_override`: where to checkpoint instead of beside the project; `choice`:
    where the running (or last) training runs."""

    title = "Training"
    waits_for_kernels = True

    def __init__(self, state, jobs, warn, *, dataset, pose, scene, energy_plot, parent=None):
        super().__init__(state, jobs, warn, parent)
        self.dataset, self.pose, self.scene, self.energy_plot = dataset, pose, scene, energy_plot
        self.parent_widget = parent
        self.options_override = None
        self.checkpoint_override = None
        self.out = None                          # where the learned model is saved (or None)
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

    def default_out(self) -> Path:
        """Where the learned model goes by default: beside the subjects' folder
        (DATASET-model.npz), else beside the project, else in the working folder."""
        where = common_folder(s.path for s in self.state.subjects if s.frames)
        if where is not None:
            return where.parent / f"{where.name}-model.npz"
        if self.state.project_path is not None:
            p = Path(self.state.project_path)
            return p.with_name(f"{p.stem}-model.npz")
        return Path.cwd() / "trained-model.npz"

    def checkpoint(self) -> Path:
        """Where training checkpoints (and so resumes after a cancel): the one chosen, else
        MODEL.npz.checkpoint.npz beside the model file (as `handstudio train`), else beside the
        saved project, else in the temporary folder."""
        if self.checkpoint_override is not None:
            return Path(self.checkpoint_override)
        if self.out is not None:
            return checkpoint_for(self.out)
        if self.state.project_path is not None:
            return Path(str(self.state.project_path) + ".train-checkpoint.npz")
        import tempfile

        return Path(tempfile.gettempdir()) / "handstudio-train-checkpoint.npz"

    def dialog(self) -> bool:
        """Fit > Train model on dataset...: ask K, the schedule (TRAIN_SCHEDULES), where
        to run, the model file and the checkpoint, then start."""
        from handstudio.engine.fit.schedules import TRAIN_SCHEDULES

        labels = {name: f"{name} (Algorithm 1, {r} x {i} iterations per stage)"
                  for name, (r, i) in TRAIN_SCHEDULES.items()}
        out = self.out or self.default_out()
        dlg = TrainDialog(cluster_choice("train", "threads"), labels, K=self.K,
                          out=str(out), checkpoint=str(checkpoint_for(out)),
                          parent=self.parent_widget)
        if not dialog_accepted(dlg):
            return False
        v = dlg.values()
        save_cluster_choice("train", v["choice"])
        self.checkpoint_override = v["checkpoint"] or None
        return self.start(v["K"], v["schedule"], v["choice"], out=v["out"] or None)

    def start(self, K: int = 3, schedule: str = "small", choice: ClusterChoice | None = None,
              out=None) -> bool:
        """Learn a model with K components over every subject with frames in the dataset
        panel (init "rigid"), where `choice` says (default: this process's threads); with
        `out`, the learned model is also saved there."""
        self.K, self.schedule = int(K), schedule
        self.choice = choice or ClusterChoice("threads")
        self.out = None if out is None else Path(out)
        return super().start()

    def make_worker(self):
        st = self.state
        idx = [i for i, s in enumerate(st.subjects) if s.frames]
        if not idx:
            self.warn("Nothing to train on", "Open a dataset first (File > Open Folder).")
            return None
        from handstudio.engine.model.template import load_template

        template = load_template()
        try:
            options = self.options(template, self.K, self.schedule)
            if self.out is not None:
                from handstudio.engine.core.atomic_file import check_outputs

                check_outputs([(self.out, {"make_parents": True, "label": "model file"})], [])
        except HandStudioError as exc:
            self.warn("Could not train", str(exc))
            return None
        self.subjects = idx
        subs = [st.subjects[i] for i in idx]
        return workers.TrainWorker(template, [s.frames for s in subs], options,
                                   [s.group or "" for s in subs], [s.name for s in subs],
                                   init="rigid", checkpoint_path=self.checkpoint(),
                                   **self.choice.kwargs())

    def status_text(self) -> tuple:
        if not self.ready():
            return super().status_text()
        text = (f"Training K={self.K} on {len(self.subjects)} subjects "
                f"{self.choice.describe()}: starting...")
        return text, False

    def on_started(self) -> None:
        self.progress_count = 0
        self.started_time = time.perf_counter()
        self.energy_plot.clear_curve()
        self.status.record(self.title, f"the model goes to {self.out or '(not saved)'}, the "
                                       f"checkpoint to {self.checkpoint()}")

    def on_progress(self, info: dict) -> None:
        self.progress_count += 1
        e = info.get("energy")
        step, total = info.get("step", 0), info.get("total", 0)
        stage = str(info.get("stage", ""))
        if info.get("phase") == "initialising" or (not total and stage.startswith("init")):
            n = len(self.subjects)
            self.status.progress(f"Training K={self.K} on {n} subjects: "
                                 f"{stage or 'initialising'}", busy=True,
                                 phase="initialising")
            return
        self.status.progress(f"Training K={self.K}: {stage}  iteration "
                             f"{info.get('iteration', step)}"
                             + (f"  E={e:.4g}" if e is not None else ""),
                             step / total if total else None, phase="training")
        if e is not None:
            self.energy_plot.add_point(self.progress_count, e)

    def on_returned(self, model) -> None:
        """The learned model becomes the session's model; each trained subject's beta is
        its TrainState.betas row (its old fit result, of the previous model, is dropped)."""
        st = self.state
        betas = np.asarray(model.meta.get("betas", []), float).reshape(-1, model.K)
        theta = self.pose.theta()               # the pose shown stays (the hand over its points)
        saved = ""
        if self.out is not None:
            from handstudio.engine.model.hand_model import save_model

            try:
                save_model(model, self.out)
                saved = f" -> {self.out}"
            except (HandStudioError, OSError) as exc:
                self.warn("Could not save the learned model", f"{self.out}: {exc}")
        # the old fit results were of the previous model: dropped before the new model is
        # drawn, so no point keeps a residual colour of a hand no longer shown
        thetas = list(getattr(self.worker, "thetas", None) or [])
        for k, (row, si) in enumerate(zip(betas, self.subjects)):
            st.subjects[si].thetas = thetas[k] if k < len(thetas) else None
            st.set_result(si, None, beta=row)
        st.set_model(model, source=f"trained model (K={model.K})")
        sel = st.selected_subject()
        if sel is not None and st.subjects[sel].fitted_beta is not None:
            self.pose.set_theta(theta)
            if st.selection[1] >= 0:
                self.dataset.select_frame(sel, st.selection[1])
            else:
                self.dataset.select_subject(sel)
        te = model.meta.get("train_error", {})
        self.last_seconds = time.perf_counter() - self.started_time
        self.conclude(
            f"Trained K={model.K} on {len(betas)} subjects: train RMSE "
            f"{te.get('rmse_mm', float('nan')):.2f} mm, MAE {te.get('mae_mm', float('nan')):.2f} mm"
            f" ({self.last_seconds:.0f} s"
            + (f", {self.choice.describe()}" if self.choice.dask else "") + ")" + saved)

    def on_aborted(self) -> None:
        self.conclude(f"Training cancelled; run it again to resume from "
                      f"{self.checkpoint()}", ok=False)
