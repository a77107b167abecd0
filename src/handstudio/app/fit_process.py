"""Run engine.fit.subject.fit_subject in a child process (spawned, not forked).

Why a process: the engine's numerics hold Python's GIL in places (NumPy/SciPy calls, the
automatic initialisation), and a fit on a thread of the GUI's process then stalls the
event loop for up to seconds on a busy machine. In a child process the GUI keeps its GIL.
The child also lowers its own scheduling priority (nice CHILD_NICE): on a machine with
few cores the GUI thread, the X server and the software-OpenGL rasteriser threads then get
a CPU before the fit does (the fit uses what they leave).

Protocol (all plain data): the parent sends a job dict (model, frames, init, beta, options)
as the process argument; the child puts progress dicts on `queue`: first
{"phase": "initialising", "stage": "starting", "frame": 1, "frames": F} (and
{"phase": "compiling"} while it compiles the kernels, on a fresh install), then the
initialisation's steps ({"phase": "initialising", "stage": "orienting" | "articulating" |
"refining" | ..., "frame", "frames", "step", "total"}: engine.fit.subject.initial_poses),
then {"initial": True, "theta" (F, D), "beta" (K,)} once the initial poses are known, then
what the engine's progress callback gets (plus "step"/"total"; with "theta", "beta",
"energy", "kernel" of every accepted LM iterate). It checks `cancel` (a multiprocessing Event)
through the engine's cancel token, writes the FitResult with engine.fit.result.save_result
to `result_path` and finally puts {"done": True} or {"error": message}. The parent reads
the result back with load_result (no pickled results, the same file format as
`handstudio fit --out`).

Cancel keeps the best state: the engine returns the newest accepted LM iterate of the
LocalOpt it was cancelled in (engine.core.cancel.Cancelled carries it); should the streamed
iterates be newer than what the engine returned, the child rebuilds the latest one
(result_from_iterate) and keeps it if its energy is lower. A cancelled fit
skips the ground-truth scoring of synthetic frames (it took 0.6 s) so the answer comes
within one LM iteration. A finished fit is assessed (engine.fit.plausibility.assess_fit:
not a hand, extent, size, depth unit; the left/right fit only with job["side_check"]);
the warnings travel in the result's report["warnings"].
"""
from __future__ import annotations

import os
import time
import traceback
from dataclasses import replace

CHILD_NICE = 10


def child_setup() -> None:
    """First thing in a child: one BLAS thread (engine.core.threads, the setting of every
    HandStudio process), lower its priority (nice CHILD_NICE) and turn SIGTERM (the
    parent stopping it after a cancel) into SystemExit, so finally blocks run and atomic
    writes remove their temporary files."""
    import signal

    from handstudio.engine.core.threads import limit_blas_threads

    limit_blas_threads()

    try:
        os.nice(CHILD_NICE)
    except (AttributeError, OSError):
        pass

    def on_term(_signum, _frame):
        raise SystemExit(143)

    try:
        signal.signal(signal.SIGTERM, on_term)
    except (ValueError, OSError):        # not the main thread (tests call child_main directly)
        pass


def result_from_iterate(model, frames, thetas, beta, options, kernel: str, init_thetas,
                        init_method: str, iterations: int, seconds: float):
    """A FitResult at a given iterate (thetas (F, D), beta (K,)): correspondences by the
    discrete update (24) over the surface samples, distances and report as fit_subject's,
    report["stopped"] = "cancelled". For a fit stopped between the engine's checkpoints
    (a cancel in the parent or child) from the last iterate it streamed."""
    import numpy as np

    from handstudio.engine.fit.schedules import Stage
    from handstudio.engine.fit.subject import default_options, fit_subject

    opts = options or default_options(model)
    # no LM iteration, and none after the final global update either: the pose stays the
    # iterate's, the correspondences end at its closest points
    zero = replace(opts, schedule=(Stage(repeats=1, iterations=0, kernel=kernel),),
                   final_iterations=0)
    res = fit_subject(model, frames, init=np.asarray(thetas, float), beta=np.asarray(beta, float),
                      options=zero, init_label=init_method, score_truth=False)
    report = dict(res.report)
    report.update({"stopped": "cancelled", "converged": False, "iterations": int(iterations),
                   "seconds": float(seconds)})
    return replace(res, init_thetas=np.asarray(init_thetas, float), report=report)


def run_child(queue, work) -> None:
    """Run work() in a spawned child (fit or training): child_setup first; a HandStudioError
    or any other exception goes to the parent as {"error": message}; a SIGTERM from the
    parent (SystemExit) ends the child without flushing the queue, which nobody reads."""
    from handstudio.engine.core.errors import HandStudioError

    try:
        child_setup()
        work()
    except HandStudioError as exc:
        queue.put({"error": str(exc)})
    except SystemExit:                   # terminated by the parent: it reads no more
        queue.cancel_join_thread()
        raise
    except BaseException as exc:  # noqa: BLE001 - the parent shows it
        queue.put({"error": f"{type(exc).__name__}: {exc}\n\n{traceback.format_exc(limit=6)}"})


def child_main(job: dict, queue, cancel, result_path: str) -> None:
    """Entry point of the child process."""
    run_child(queue, lambda: _fit(job, queue, cancel, result_path))


def warmup_main(job: dict, queue, cancel, result_path: str) -> None:
    """Entry point of the kernel warm-up child (app.controllers.warmup): compile the fit's
    kernels into numba's on-disk cache (engine.fit.warmup.compile_kernels_in_parallel;
    not loaded here: this process ends), then send
    {"compiled": True, "seconds": s} and {"done": True}."""
    def work():
        from handstudio.engine.fit.warmup import compile_kernels_in_parallel

        t0 = time.perf_counter()
        compile_kernels_in_parallel(load=False)
        queue.put({"compiled": True, "seconds": time.perf_counter() - t0})
        queue.put({"done": True})

    run_child(queue, work)


def _fit(job: dict, queue, cancel, result_path: str) -> None:
    from handstudio.engine.fit.result import save_result
    from handstudio.engine.fit.subject import (default_options, fit_subject, init_threads,
                                               initial_poses)

    model, frames = job["model"], job["frames"]
    opts = job["options"] or default_options(model)
    latest = {}

    def progress(step, total, info):
        d = dict(info)
        d["step"], d["total"] = int(step), int(total)
        if "theta" in d and "energy" in d:
            latest.update(d)
        queue.put(d)

    F = len(frames)
    queue.put({"step": 0, "total": 0, "phase": "initialising", "stage": "starting",
               "frame": 1, "frames": F, "iteration": 0})
    from handstudio.engine.fit.warmup import compile_kernels_in_parallel, kernels_cached

    if kernels_cached() is False:
        queue.put({"step": 0, "total": 0, "phase": "compiling", "stage": "compiling the "
                   "fitting kernels (the first fit after an install)", "iteration": 0})
        compile_kernels_in_parallel()
    t0 = time.perf_counter()

    def init_progress(step, total, info):
        d = dict(info)
        d["step"], d["total"] = int(step), int(total)
        queue.put(d)

    thetas0, beta0, method = initial_poses(model, frames, job["init"], job["beta"], opts,
                                           cancel.is_set,
                                           search_articulation=bool(job.get("search")),
                                           progress=init_progress, threads=init_threads())
    t_init = time.perf_counter() - t0
    queue.put({"step": 0, "total": 0, "stage": "initial pose", "iteration": 0,
               "initial": True, "theta": thetas0, "beta": beta0, "frames": F})
    res = fit_subject(model, frames, init=thetas0, beta=beta0, options=opts,
                      progress=progress, cancel=cancel.is_set, init_label=method,
                      score_truth=False)
    report = dict(res.report)
    report.update({"seconds": float(time.perf_counter() - t0), "init_seconds": float(t_init)})
    res = replace(res, report=report)
    if report.get("stopped") == "cancelled":
        if latest and int(latest.get("iteration", 0)) > int(report.get("iterations", 0)):
            alt = result_from_iterate(model, frames, latest["theta"], latest["beta"], opts,
                                      latest.get("kernel", "cauchy"), thetas0, method,
                                      int(latest["iteration"]), report["seconds"])
            if alt.report["energy"] < report["energy"]:
                alt.report["init_seconds"] = float(t_init)
                res = alt
    else:
        from handstudio.engine.fit.plausibility import assess_fit
        from handstudio.engine.fit.truth import score_result

        gt = score_result(res)
        if gt is not None:
            res.report["ground_truth"] = gt
        if job.get("plausibility", True):          # warnings for the window (report)
            queue.put({"step": 0, "total": 0, "stage": "checking the fit", "iteration": 0})
            # the left/right fit (about a second) only when asked: it holds the fit's end
            assess_fit(model, frames, res, opts, side=bool(job.get("side_check", False)),
                       cancel=cancel.is_set)
    save_result(res, result_path)
    queue.put({"done": True})
