"""Run engine.learn.training.train_model in a child process (spawned), like app.fit_process.

Protocol (plain data): the job dict (template, subjects (lists of Frames), options
(TrainOptions), groups, names, init, checkpoint_path, and on Dask scheduler (an address)
or workers (a local cluster of that many processes: the child is then not daemonic,
app.workers.TrainWorker)) is the process argument; the child
puts progress dicts on `queue` (the engine's progress info plus "step"/"total"), checks
`cancel` (a multiprocessing Event) through the engine's cancel token, writes the learned
model with engine.model.hand_model.save_model to `result_path` (its meta holds the subjects'
betas, TrainState.betas) and finally puts {"done": True}, {"cancelled": True} or
{"error": message}. The parent reads the model back with load_model (no pickled results).
Like the fit's child it runs at a lower priority (app.fit_process.child_setup); a parent
that stops it after a cancel (SIGTERM) leaves the last atomic checkpoint.
"""
from __future__ import annotations


def child_main(job: dict, queue, cancel, result_path: str) -> None:
    """Entry point of the child process."""
    from handstudio.app.fit_process import run_child

    run_child(queue, lambda: _train(job, queue, cancel, result_path))


def _train(job: dict, queue, cancel, result_path: str) -> None:
    from handstudio.engine.core.cancel import Cancelled
    from handstudio.engine.learn.training import train_model
    from handstudio.engine.model.hand_model import save_model

    def progress(step, total, info):
        d = {k: v for k, v in dict(info).items() if k in ("stage", "iteration", "energy")}
        d["step"], d["total"] = int(step), int(total)
        queue.put(d)

    queue.put({"step": 0, "total": 0, "stage": "initialising", "iteration": 0})
    try:
        model, state = train_model(job["template"], job["subjects"], job["options"],
                                   job["groups"], init=job["init"], progress=progress,
                                   cancel=cancel.is_set,
                                   checkpoint_path=job["checkpoint_path"],
                                   names=job["names"], scheduler=job.get("scheduler"),
                                   workers=job.get("workers"))
    except Cancelled:
        queue.put({"cancelled": True})
        return
    save_model(model, result_path)
    queue.put({"done": True})
