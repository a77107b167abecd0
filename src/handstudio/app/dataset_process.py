"""Run engine.jobs.dataset_fit.fit_dataset (Fit all subjects) in a spawned child process, like
app.fit_process.

The child is not daemonic: it starts the local Dask cluster's worker processes (Python
refuses children to a daemonic process), which inherit its lower priority
(app.fit_process.child_setup), so the window's GUI thread and the X server get a CPU
first. It polls `cancel` (a multiprocessing Event) through fit_dataset's cancel token.

Protocol (plain data): the job dict (model, subjects: a list of (name, path or None,
frames), out, schedule, points, scheduler, workers) is the process argument; the child
puts one message per subject on `queue`, {"ended": fit_dataset's progress info plus
"step"/"total"} (nested, as that info has "done" and "error" keys of its own), and finally {"done": True}, {"cancelled": True} or {"error": message}. Everything else
is in the results folder: each subject's result file and summary.json, written by
fit_dataset as it goes; the parent reads them from there.
"""
from __future__ import annotations


def child_main(job: dict, queue, cancel, result_path: str) -> None:
    """Entry point of the child process (`result_path` is unused: the results folder is)."""
    from handstudio.app.fit_process import run_child

    run_child(queue, lambda: _fit_all(job, queue, cancel))


def _fit_all(job: dict, queue, cancel) -> None:
    from handstudio.app.session import HeldSubject
    from handstudio.engine.core.cancel import Cancelled
    from handstudio.engine.jobs.dataset_fit import fit_dataset
    from handstudio.engine.formats.recording import Dataset

    def progress(step, total, info):
        d = dict(info)
        d["step"], d["total"] = int(step), int(total)
        queue.put({"ended": d})          # (nested: its "done"/"error" are not the protocol's)

    subjects = tuple(HeldSubject(name, path, tuple(frames))
                     for name, path, frames in job["subjects"])
    try:
        fit_dataset(Dataset(job["path"], subjects), job["out"], model=job["model"],
                    schedule=job["schedule"], points=job["points"],
                    scheduler=job["scheduler"], workers=job["workers"] or 2,
                    progress=progress, cancel=cancel.is_set)
    except Cancelled:
        queue.put({"cancelled": True})
        return
    queue.put({"done": True})
