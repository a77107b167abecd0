"""Workers: engine calls on QThreads that hand plain data back to the GUI thread.

Every worker is a QObject moved to its own QThread; it calls engine functions only and
emits numpy arrays, dicts and engine dataclasses (never Qt widgets or VTK objects), so the
GUI thread alone touches the view. Signals cross threads queued.

One life cycle for all of them (after napari's thread_worker), `Worker`:

    started()                      the work began (on the worker's thread)
    progress(dict)                 zero or more times: what the engine reported
    returned(result) | errored(message) | aborted()
                                   exactly one: the result, a one-line message (a
                                   HandStudioError's text, else the traceback), or cancel()
                                   stopped it with nothing to show
    finished()                     last, always: the thread may quit

Subclasses implement work() (return the result, or None when cancelled with nothing to
show); cancel() sets `token` (engine.core.cancel.CancelToken) that work() hands the engine.

    FitWorker(model, frame_refs, init, beta, options)   engine.fit.subject.fit_subject (in a
                                                         child process, app.fit_process)
    TrainWorker(template, subject_refs, options, ...)    engine.learn.training.train_model (in a child
                                                         process, app.train_process; threads
                                                         or Dask)
    app.dataset_worker.FitAllWorker                      engine.jobs.dataset_fit.fit_dataset
                                                         (Fit all subjects, in a child process,
                                                         app.dataset_process)
    CallWorker(function)                                 any one engine call (auto align)
    TrackWorker(model, source, beta)                     engine.fit.tracking.LiveTracking: the
                                                         tracker beside a live source until
                                                         stop()

`start(worker)` makes the thread, starts it and keeps both alive until the worker is done;
`stop(worker)` cancels and waits. Connect worker signals only to bound methods of QObjects
living in the GUI thread (app.controllers): a plain function or lambda would run in the
worker's thread.

Responsiveness (issue 6; benchmarks/app_responsiveness measures it): the fit and training
run in child processes at a lower priority, so the GUI keeps its GIL and gets a CPU first;
while one runs the GC's existing objects are frozen (no 100+ ms full collections). Cancel:
the child stops within one LM iteration and answers with its best state; one that has not
answered within ProcessWorker.GRACE_S (0.2 s) is terminated and the fit's result is made
from the last iterate it streamed (FitWorker.fallback), the training's is its checkpoint.
"""
from __future__ import annotations

import atexit
import time
import traceback

from PySide6 import QtCore

from handstudio.engine.core.cancel import CancelToken
from handstudio.engine.core.errors import HandStudioError


def _message(exc: BaseException) -> str:
    if isinstance(exc, HandStudioError):
        return str(exc)
    return f"{type(exc).__name__}: {exc}\n\n{traceback.format_exc(limit=6)}"


class Worker(QtCore.QObject):
    """The one life cycle (module docstring): run() calls work() and emits started,
    then returned / aborted / errored, then finished; cleanup() runs after finished."""

    started = QtCore.Signal()
    progress = QtCore.Signal(object)
    returned = QtCore.Signal(object)
    errored = QtCore.Signal(str)
    aborted = QtCore.Signal()
    finished = QtCore.Signal()

    def __init__(self):
        super().__init__()
        self.token = CancelToken()

    def cancel(self) -> None:
        self.token.cancel()

    def work(self):
        raise NotImplementedError

    def cleanup(self) -> None:
        """After finished was emitted (ProcessWorker: reap the child)."""

    @QtCore.Slot()
    def run(self) -> None:
        self.started.emit()
        try:
            res = self.work()
            if res is None:
                self.aborted.emit()
            else:
                self.returned.emit(res)
        except Exception as exc:  # noqa: BLE001 - reported to the user, never swallowed
            self.errored.emit(_message(exc))
        finally:
            self.finished.emit()
            self.cleanup()


class ProcessWorker(Worker):
    """A worker whose job runs in a spawned child process; its thread only relays messages.

    Subclasses set KIND ("fit", "training") and implement work(); _run_in_process(target, job,
    load) starts target(job, queue, cancel_event, result_path) and relays its progress
    messages until it sends {"done": True} (returns load(result_path)), {"cancelled": True}
    (returns None) or {"error": msg} (raises HandStudioError).

    Cancel within GRACE_S: cancel() sets the child's cancel event; a child that has not
    answered GRACE_S seconds later is terminated and _run_in_process returns
    self.fallback() instead (the best state the child streamed: subclasses override it;
    fallback() may return NOT_YET to wait longer, up to HARD_S, when there is nothing to
    show yet). The child's exit is waited for after the answer has been handed on (cleanup()),
    not before.
    """

    POLL_S = 0.02
    GRACE_S = 0.2        # the child usually answers in 0.1-0.25 s; the fallback takes ~0.1 s
    HARD_S = 5.0
    KIND = "job"
    DAEMON = True        # the child dies with this process (a daemon cannot start children)
    NOT_YET = object()

    def __init__(self):
        super().__init__()
        self._cancel_event = None
        self._proc = None
        self._path = None
        self.terminated = False          # the child was stopped after GRACE_S (fallback used)

    def cancel(self) -> None:
        super().cancel()
        if self._cancel_event is not None:
            self._cancel_event.set()

    def fallback(self):
        """What to return when the child is terminated after a cancel (None: cancelled)."""
        return None

    def _run_in_process(self, target, job, load):
        import multiprocessing as mp
        import os
        import queue as queue_mod
        import tempfile

        ctx = mp.get_context("spawn")
        q = ctx.Queue()
        self._cancel_event = ctx.Event()
        if self.token.cancelled:
            self._cancel_event.set()
        fd, path = tempfile.mkstemp(prefix=f"handstudio-{self.KIND}-", suffix=".npz")
        os.close(fd)
        self._path = path
        proc = ctx.Process(target=target, args=(job, q, self._cancel_event, path),
                           name=f"handstudio-{self.KIND}", daemon=self.DAEMON)
        proc.start()
        self._proc = proc
        answered = False
        try:
            while True:
                if self.token.cancelled and self.token.time is not None:
                    waited = time.perf_counter() - self.token.time
                    if waited > self.GRACE_S:
                        alt = self.fallback() if waited < self.HARD_S else None
                        if alt is not self.NOT_YET:
                            self.terminated = True
                            proc.terminate()
                            self.finished_time = time.perf_counter()
                            return alt
                try:
                    msg = q.get(timeout=self.POLL_S)
                except queue_mod.Empty:
                    if not proc.is_alive() and q.empty():
                        raise HandStudioError(f"the {self.KIND} process ended unexpectedly "
                                              f"(exit code {proc.exitcode})")
                    continue
                if "error" in msg:
                    answered = True
                    raise HandStudioError(msg["error"])
                if msg.get("cancelled"):
                    answered = True
                    self.finished_time = time.perf_counter()
                    return None
                if msg.get("done"):
                    answered = True
                    res = load(path)
                    self.finished_time = time.perf_counter()
                    return res
                self._seen(msg)
                self.progress.emit(msg)
        finally:
            if not answered and proc.is_alive():
                proc.terminate()

    def _seen(self, msg: dict) -> None:
        """Every relayed progress message (subclasses keep the best state)."""

    def cleanup(self) -> None:
        """Wait for the child's exit and delete the result file (after finished)."""
        proc, self._proc = self._proc, None
        t0 = time.perf_counter()
        if proc is not None:
            proc.join(timeout=1.0 if self.terminated else 5.0)
            if proc.is_alive():
                proc.kill()
                proc.join(timeout=1.0)
        self.reap_seconds = time.perf_counter() - t0
        path, self._path = self._path, None
        if path is not None:
            try:
                import os

                os.unlink(path)
            except OSError:
                pass


_fallback_warm = [False]     # the fit kernels are loaded in this process (FitWorker)


class FitWorker(ProcessWorker):
    """Personalise one subject (engine.fit.subject.fit_subject) off the GUI thread.

    progress(dict): first the initialisation's steps ("phase": "initialising", "stage",
    "frame" of "frames"; app.fit_process), then step, total, stage, iteration, energy,
    terms and, when the engine passes them, theta (F, D) and beta (K,) of the current
    iterate; once, with "initial": True, the initial poses theta (F, D) and beta (K,).
    returned(FitResult): the result (report["stopped"] == "cancelled" after cancel(): the
    best state so far, see below).
    aborted(): cancel() stopped it before it had any pose to show (during the automatic
    initialisation: the child is stopped after GRACE_S if it has not answered by then).

    process=True (the default) runs the fit in a spawned child process (app.fit_process)
    and this worker's thread only relays its messages, so engine code holding the GIL
    cannot stall the GUI; process=False runs fit_subject on the worker thread itself.
    After cancel() the child answers within one LM iteration with its best state; if it
    has not answered within GRACE_S it is terminated and the result is made here from the
    last iterate it streamed (app.fit_process.result_from_iterate).
    """

    KIND = "fit"

    def __init__(self, model, frame_refs, init="auto", beta=None, options=None,
                 process: bool = True, search: bool = False):
        super().__init__()
        self.model, self.refs = model, list(frame_refs)
        self.init, self.beta, self.options = init, beta, options
        # with poses given: search their finger articulation first (fit_subject's
        # search_articulation; ignored with init="auto")
        self.search = bool(search) and not isinstance(init, str)
        self.process = process
        self.frames = None
        self.initial = None              # (thetas (F, D), beta (K,)) streamed by the child
        self.latest = None               # the newest accepted iterate's progress message
        self.started_time = None

    def _progress(self, step, total, info) -> None:
        d = dict(info)
        d["step"], d["total"] = int(step), int(total)
        self.progress.emit(d)

    def _seen(self, msg: dict) -> None:
        if msg.get("initial"):
            self.initial = (msg["theta"], msg["beta"])
        elif "theta" in msg and "energy" in msg:
            self.latest = msg
            if not _fallback_warm[0] and not self.token.cancelled:
                self._warm_fallback()

    def _warm_fallback(self) -> None:
        """Once per process, after the child's first LM iterate (so it has compiled the fit
        kernels and written numba's on-disk cache): run result_from_iterate on a few points
        here, loading the kernels from that cache (~70 ms on this thread; the GUI thread
        measured no stall). Until then fallback() waits for the child instead: compiling
        the kernels in this process would hold the GIL for seconds."""
        from dataclasses import replace as dc_replace

        from handstudio.app.fit_process import result_from_iterate

        try:
            fr = self.frames[0]
            cut = {k: getattr(fr, k)[:50] for k in ("points", "normals", "pixels")
                   if getattr(fr, k, None) is not None}
            small = dc_replace(fr, **cut)
            th = self.latest["theta"][:1]
            result_from_iterate(self.model, [small], th, self.latest["beta"], self.options,
                                self.latest.get("kernel", "cauchy"), th, "warm-up", 0, 0.0)
            _fallback_warm[0] = True
        except Exception:  # noqa: BLE001 - then the fallback just waits for the child
            pass

    def fallback(self):
        from handstudio.app.fit_process import result_from_iterate

        if self.latest is None and self.initial is None:
            return None          # still initialising: nothing to show, stop now (aborted)
        if not _fallback_warm[0]:
            return self.NOT_YET
        init_th, init_b = self.initial if self.initial is not None else (
            self.latest["theta"], self.latest["beta"])
        it = self.latest if self.latest is not None else {"theta": init_th, "beta": init_b}
        from handstudio.engine.fit.subject import init_method
        method = init_method(self.init, self.search)
        seconds = time.perf_counter() - (self.started_time or time.perf_counter())
        return result_from_iterate(self.model, self.frames, it["theta"], it["beta"],
                                   self.options, it.get("kernel", "cauchy"), init_th, method,
                                   int(it.get("iteration", 0)), seconds)

    def work(self):
        from handstudio.engine.fit.subject import fit_subject

        self.started_time = time.perf_counter()
        self.frames = frames = [r.load() for r in self.refs]
        if self.process:
            from handstudio.app.fit_process import child_main
            from handstudio.engine.fit.result import load_result

            job = {"model": self.model, "frames": frames, "init": self.init,
                   "beta": self.beta, "options": self.options, "search": self.search,
                   "side_check": True}   # above plausibility.SIDE_CHECK_ABOVE_MM, as the CLI
            return self._run_in_process(child_main, job, load_result)
        self.progress.emit({"step": 0, "total": 0, "phase": "initialising", "stage": "starting",
                            "frame": 1, "frames": len(frames), "iteration": 0})
        res = fit_subject(self.model, frames, init=self.init, beta=self.beta,
                          options=self.options, progress=self._progress, cancel=self.token,
                          search_articulation=self.search)
        self.finished_time = time.perf_counter()
        return res


class TrainWorker(ProcessWorker):
    """Learn a model over the dataset (engine.learn.training.train_model) in a spawned child process
    (app.train_process); this worker's thread only relays its messages, so the GUI keeps its
    GIL. subjects: one list of FrameRefs per subject (loaded on this thread).

    progress(dict): step, total, stage, iteration, energy.
    returned(HandModel): the learned model (meta["betas"] (S, K) = TrainState.betas);
    `thetas` then holds each subject's poses (F_s, D) (TrainState.thetas).
    aborted(): cancel() stopped it (the checkpoint keeps the finished LocalOpts: the
    best state; a child that has not answered within GRACE_S is terminated, its atomic
    checkpoint writes leave the last good file).
    """

    KIND = "training"
    # Before the first checkpoint (the initialisation, which includes compiling the
    # kernels in a fresh install) the child is never stopped: it writes the checkpoint and
    # stops at its next cancel check. A 60 s cap here stopped it first on a busy machine,
    # and the cancel left nothing to resume from.
    HARD_S = float("inf")

    def fallback(self):
        """Terminate after GRACE_S only when a checkpoint (the best state: the finished
        LocalOpts) is on disk; before the first one (the initialisation) wait for the
        child, which writes it and then stops."""
        from pathlib import Path

        if self.checkpoint_path is not None and Path(self.checkpoint_path).is_file():
            return None
        return self.NOT_YET

    def __init__(self, template, subject_refs, options, groups, names, init="rigid",
                 checkpoint_path=None, scheduler=None, workers=None):
        super().__init__()
        self.template, self.refs, self.options = template, [list(r) for r in subject_refs], options
        self.groups, self.names, self.init = list(groups), list(names), init
        self.checkpoint_path = None if checkpoint_path is None else str(checkpoint_path)
        # on Dask (train_model's scheduler= / workers=): a local cluster's worker processes
        # are the child's, so the child is not daemonic
        self.scheduler, self.workers = scheduler, workers
        self.DAEMON = scheduler is None and workers is None

    def work(self):
        from handstudio.app.train_process import child_main, load_thetas
        from handstudio.engine.model.hand_model import load_model

        def load(path):
            self.thetas = load_thetas(path)          # the subjects' poses (F_s, D)
            return load_model(path)

        self.thetas = []
        subjects = [[r.load() for r in refs] for refs in self.refs]
        job = {"template": self.template, "subjects": subjects, "options": self.options,
               "groups": self.groups, "names": self.names, "init": self.init,
               "checkpoint_path": self.checkpoint_path, "scheduler": self.scheduler,
               "workers": self.workers}
        return self._run_in_process(child_main, job, load)


class WarmupWorker(ProcessWorker):
    """Compile the fit's numba kernels into the on-disk cache in a child process at low
    priority (app.fit_process.warmup_main), so a fresh install's first fit does not pay for
    it. returned(seconds) when done; cancel() stops the child (the window closing)."""

    KIND = "warm-up"
    DAEMON = False       # it compiles in two grandchildren (compile_kernels_in_parallel);
                         # cancel() (the window closing) still stops it

    def work(self):
        from handstudio.app.fit_process import warmup_main

        self.seconds = None
        return self._run_in_process(warmup_main, {}, lambda _path: self.seconds)

    def _seen(self, msg: dict) -> None:
        if msg.get("compiled"):
            self.seconds = float(msg["seconds"])


class CallWorker(Worker):
    """Run function() on a worker thread: returned(its result) or errored(message)."""

    def __init__(self, function):
        super().__init__()
        self.function = function

    def work(self):
        return self.function()


class TrackWorker(Worker):
    """engine.fit.tracking.LiveTracking on its own thread: a Tracker beside a running
    source (engine.data.sources), taking the newest frame whenever it is free (frames it
    could not keep up with are dropped and counted; nothing queues up). progress(
    engine.fit.tracking.TrackedFrame) per tracked frame: the frame's points as tracked
    together with its fit, so the view draws both from one answer. It runs until stop(
    worker) or the source ends; returned(counts dict: delivered, tracked, dropped,
    no_hand). `live` is the LiveTracking (its counts() and latest() are thread-safe)."""

    def __init__(self, model, source, beta=None, refine_beta=False, max_points=None):
        super().__init__()
        from handstudio.engine.fit.tracking import TRACK_POINTS

        self.model, self.source, self.beta, self.refine_beta = model, source, beta, refine_beta
        self.max_points = TRACK_POINTS if max_points is None else max_points
        self.tracker = None
        self.live = None

    def work(self):
        from handstudio.engine.fit.tracking import LiveTracking, Tracker

        self.tracker = Tracker(self.model, beta=self.beta, refine_beta=self.refine_beta,
                               max_points=self.max_points)
        self.live = LiveTracking(self.tracker, self.source, on_result=self.progress.emit)
        try:
            self.live.run(cancel=self.token)
        finally:
            self.tracker.close()            # the background beta refinement, if any
        return self.live.counts()


_alive: set = set()      # (thread, worker) pairs kept referenced while they run


def _wait_for_threads() -> None:
    """At interpreter exit: let running worker threads end (a relay thread may still be
    reaping its child) so no QThread is destroyed while it runs."""
    for thread, _worker in list(_alive):
        if thread.isRunning():
            thread.wait(3000)


atexit.register(_wait_for_threads)


_frozen = [0]            # process workers running with the GC's old objects frozen


def _gc_freeze() -> None:
    """While a fit or training runs: move every object that exists now to the collector's
    permanent generation (gc.freeze), so a full collection during the run does not scan
    the window's ~300k objects (measured 100-250 ms per full collection, a stall)."""
    import gc

    _frozen[0] += 1
    gc.freeze()


def _gc_unfreeze() -> None:
    import gc

    _frozen[0] = max(0, _frozen[0] - 1)
    if _frozen[0] == 0:
        gc.unfreeze()


def start(worker: Worker, run: bool = True) -> QtCore.QThread:
    """Move `worker` to a new QThread, start it (calling worker.run() there if `run`),
    and quit/delete the thread once the worker emits finished. While a process worker (fit,
    training) runs, the GC's existing objects are frozen (_gc_freeze)."""
    for pair in [p for p in _alive if p[0].isFinished()]:
        _alive.discard(pair)                 # threads that ended: free them (GUI thread)
    thread = QtCore.QThread()
    worker.moveToThread(thread)
    if run:
        thread.started.connect(worker.run)
    _alive.add((thread, worker))
    worker.finished.connect(thread.quit)
    if isinstance(worker, ProcessWorker):
        _gc_freeze()
        worker.finished.connect(_gc_unfreeze)     # (runs in the worker's thread: fine for gc)
    thread.start()
    worker.thread_ = thread
    return thread


def stop(worker: Worker, timeout_ms: int = 5000) -> None:
    """Cancel and wait for a worker's thread to end (a service worker, TrackWorker, is
    cleaned up here: it never finishes by itself)."""
    worker.cancel()
    thread = getattr(worker, "thread_", None)
    if thread is not None and thread.isRunning():
        thread.quit()
        thread.wait(timeout_ms)
    if isinstance(worker, TrackWorker) and worker.tracker is not None:
        worker.tracker.close()
