"""Run engine.learn.training.train_model in a child process (spawned), like app.fit_process.

Protocol (plain data): the job dict (template, subjects (lists of Frames), options
(TrainOptions), groups, names, init, checkpoint_path, and on Dask scheduler (an address)
or workers (a local cluster of that many processes: the child is then not daemonic,
app.workers.TrainWorker)) is the process argument; the child
puts progress dicts on `queue` (the engine's progress info plus "step"/"total"), checks
`cancel` (a multiprocessing Event) through the engine's cancel token, writes the learned
model with engine.model.hand_model.save_model to `result_path` (its meta holds the subjects'
betas, TrainState.betas) and the subjects' poses (TrainState.thetas, one (F_s, D) array
per subject) to `thetas_path(result_path)` (an .npz of plain arrays), and finally puts {"done": True}, {"cancelled": True} or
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

    from handstudio.engine.fit.kernel_warmup import kernels_cached

    cold = kernels_cached() is False
    queue.put({"step": 0, "total": 0, "iteration": 0, "phase": "initialising",
               "stage": "initialising: compiling the kernels (the first run after an "
                        "install), then aligning the template to every subject" if cold else
                        "initialising: aligning the template to every subject"})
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
    import numpy as np

    np.savez(thetas_path(result_path), *[np.asarray(t, float) for t in state.thetas])
    queue.put({"done": True})


def thetas_path(result_path: str) -> str:
    """Where the child writes the subjects' poses beside the model."""
    return str(result_path) + ".thetas.npz"


def load_thetas(result_path: str) -> list:
    """The subjects' poses the child wrote (no pickles), and the file removed."""
    import os

    import numpy as np

    path = thetas_path(result_path)
    try:
        with np.load(path, allow_pickle=False) as z:
            return [np.array(z[f"arr_{i}"]) for i in range(len(z.files))]
    except OSError:
        return []
    finally:
        try:
            os.unlink(path)
        except OSError:
            pass
