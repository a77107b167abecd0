"""The Dataset dock's Fit all subjects off the GUI thread: FitAllWorker, a ProcessWorker
(app.workers' life cycle) driving engine.jobs.dataset_fit.fit_dataset in a child process
(app.dataset_process)."""
from __future__ import annotations

from handstudio.app.workers import ProcessWorker
from handstudio.engine.core.errors import HandStudioError


class FitAllWorker(ProcessWorker):
    """Fit every subject given (engine.jobs.dataset_fit.fit_dataset, each a Dask task) into the
    results folder `out`. subjects: SubjectEntries (name, path, frames; the frames are
    loaded on this thread); choice: app.session.ClusterChoice (where the tasks run).

    progress(dict): once per subject as it ends, fit_dataset's info (subject, status
    "done" / "resumed" / "failed", rmse_mm, seconds, error, done, failed, total) plus step
    and total and, for "done" and "resumed", "result": its FitResult read back here from
    the results folder (its model: `model`, the one fitted).
    returned(dict): the summary (out/summary.json); "cancelled": True in it after cancel()
    (the subjects that finished are kept, on disk and in the progress already sent).

    process=True (the default) runs fit_dataset in a spawned child (app.dataset_process,
    not daemonic: it starts the local cluster's worker processes, at its lower priority);
    process=False runs it on this thread (the local cluster's scheduler then runs in the
    window's process). After cancel() the child is never terminated (HARD_S): fit_dataset
    stops the fits within an LM iteration, writes the summary and closes its cluster.
    """

    KIND = "dataset-fit"
    HARD_S = float("inf")
    DAEMON = False

    def __init__(self, model, subjects, out, schedule: str, points: int, choice,
                 process: bool = True):
        super().__init__()
        from pathlib import Path

        from handstudio.app.session import SubjectEntry

        self.model, self.out = model, Path(out)
        # copies of the entries (the GUI thread sets their results meanwhile)
        self.entries = [SubjectEntry(e.name, list(e.frames), e.group, e.path) for e in subjects]
        self.schedule, self.points, self.choice = schedule, int(points), choice
        self.process = process

    def fallback(self):
        return self.NOT_YET          # wait for the child's answer (see the class docstring)

    def _with_result(self, info: dict) -> dict:
        """info, with "result" (the FitResult of a subject done or resumed) added."""
        from dataclasses import replace

        from handstudio.engine.fit.result import load_result

        if info.get("status") in ("done", "resumed") and info.get("subject"):
            try:
                res = load_result(self.out / f"{info['subject']}.npz")
                info["result"] = replace(res, model=self.model)
            except HandStudioError as exc:
                info["status"], info["error"] = "failed", str(exc)
        return info

    def _seen(self, msg: dict) -> None:
        """The child's {"ended": info} becomes the info itself (app.dataset_process)."""
        msg.update(msg.pop("ended", {}))
        self._with_result(msg)

    def _progress(self, step, total, info) -> None:
        d = dict(info)
        d["step"], d["total"] = int(step), int(total)
        self.progress.emit(self._with_result(d))

    def _summary(self, cancelled: bool) -> dict:
        from handstudio.engine.jobs.dataset_fit import read_summary

        summary = read_summary(self.out) or {"done": 0, "failed": 0, "subjects": [],
                                             "total": len(self.entries)}
        summary["cancelled"] = cancelled
        return summary

    def work(self):
        from handstudio.app.session import held_dataset
        from handstudio.engine.core.cancel import Cancelled
        from handstudio.engine.jobs.dataset_fit import fit_dataset

        ds = held_dataset(self.entries)
        kw = self.choice.kwargs()
        if self.process:
            from handstudio.app.dataset_process import child_main

            job = {"model": self.model, "path": ds.path, "out": str(self.out),
                   "subjects": [(s.name, s.path, list(s.held)) for s in ds.subjects],
                   "schedule": self.schedule, "points": self.points, **kw}
            res = self._run_in_process(child_main, job, lambda _path: self._summary(False))
            return self._summary(True) if res is None else res
        try:
            fit_dataset(ds, self.out, model=self.model, schedule=self.schedule,
                        points=self.points, scheduler=kw["scheduler"],
                        workers=kw["workers"] or 2, progress=self._progress, cancel=self.token)
        except Cancelled:
            return self._summary(True)
        return self._summary(False)
