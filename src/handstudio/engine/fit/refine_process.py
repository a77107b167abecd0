"""The tracker's background shape refinement in a child process of its own.

engine.fit.tracking.Tracker(refine_beta=True, refine_in="process") personalises beta on
its keyframes here instead of on a thread beside the tracker: a thread shares the
tracker's interpreter lock (most of a personalisation is NumPy and Python that holds it),
so on two cores the two threads took turns for the lock and tracked slower than on one
(benchmarks.tracking, refine-1core against refine-2core). A spawned child has an
interpreter of its own: on two cores the refinement runs beside the tracker, on one the
operating system shares the core between them.

    worker = RefineProcess(model, options)       # starts the child (spawn) at once
    beta = worker.fit(frames, thetas, beta0, cancel=stop.is_set)   # blocks; None: cancelled
    worker.close()

frames are (points (N, 3), normals (N, 3) or None, has_camera) tuples (Personalizer.fit's
frames); what crosses the pipe is arrays and the model, never a file of someone else's.
"""
from __future__ import annotations

import threading
from dataclasses import replace

import numpy as np

from handstudio.engine.core.errors import HandStudioError

START_TIMEOUT_S = 120.0      # the child imports the engine and builds its Personalizer


def refine_child_main(model, options, conn) -> None:
    """The child: build the Personalizer once, then answer ("fit", frames, thetas, beta)
    requests with ("ok", beta) or ("error", message) until ("stop",) or the pipe closes."""
    from handstudio.engine.core.threads import one_blas_thread
    from handstudio.engine.fit.personalize import Personalizer
    from handstudio.engine.fit.schedules import Stage

    with one_blas_thread():
        try:
            pz = Personalizer(model, replace(options, schedule=(Stage(1, 10, "gm"),)))
        except Exception as exc:  # noqa: BLE001  (reported to the parent, which raises)
            conn.send(("error", f"the refinement process could not start: {exc}"))
            return
        conn.send(("ready",))
        while True:
            try:
                msg = conn.recv()
            except (EOFError, OSError):
                return
            if not msg or msg[0] != "fit":
                return
            _, frames, thetas, beta = msg
            try:
                rep = pz.fit(frames, thetas, beta)
                conn.send(("ok", np.asarray(rep.state.beta, float)))
            except HandStudioError as exc:
                conn.send(("error", str(exc)))


class RefineProcess:
    """A child process that personalises beta on request (module docstring)."""

    def __init__(self, model, options):
        import multiprocessing as mp

        ctx = mp.get_context("spawn")
        self._conn, child = ctx.Pipe(duplex=True)
        self._proc = ctx.Process(target=refine_child_main, args=(model, options, child),
                                 name="handstudio-beta-refine", daemon=True)
        self._proc.start()
        child.close()
        self._ready = False
        self._closed = False
        self._lock = threading.Lock()          # one request at a time

    def _receive(self, cancel, timeout: float | None = None):
        """The child's next message; None when cancelled, timed out or the child ended."""
        import time

        end = None if timeout is None else time.monotonic() + timeout
        while True:
            if cancel is not None and cancel():
                return None
            try:
                if self._conn.poll(0.05):
                    return self._conn.recv()
            except (EOFError, OSError):
                return None
            if not self._proc.is_alive():
                return None
            if end is not None and time.monotonic() > end:
                return None

    def wait_ready(self, timeout: float = START_TIMEOUT_S) -> bool:
        """Wait until the child has started (imported the engine, built its Personalizer);
        True when it has. Raises HandStudioError when it failed to start."""
        with self._lock:
            return self._start(None, timeout)

    def _start(self, cancel, timeout: float) -> bool:
        if self._ready:
            return True
        msg = self._receive(cancel, timeout)
        if msg is None:
            if not self._proc.is_alive():
                raise HandStudioError("the refinement process did not start "
                                      f"(exit code {self._proc.exitcode})")
            return False
        if msg[0] == "error":
            raise HandStudioError(msg[1])
        self._ready = True
        return True

    def fit(self, frames, thetas, beta, cancel=None):
        """beta (K,) personalised on `frames` from poses thetas (F, D) and beta; None when
        cancelled. Raises HandStudioError when the child fails or has ended."""
        with self._lock:
            if self._closed:
                raise HandStudioError("the refinement process is closed")
            if not self._start(cancel, START_TIMEOUT_S):
                if cancel is not None and cancel():
                    return None
                raise HandStudioError("the refinement process did not start in "
                                      f"{START_TIMEOUT_S:g} s")
            frames = [(np.asarray(p, float), None if n is None else np.asarray(n, float),
                       bool(c)) for p, n, c in frames]
            try:
                self._conn.send(("fit", frames, np.asarray(thetas, float),
                                 np.asarray(beta, float)))
            except (OSError, ValueError) as exc:
                raise HandStudioError(f"the refinement process has ended: {exc}") from None
            msg = self._receive(cancel)
            if msg is None:
                if cancel is not None and cancel():
                    # the child finishes that fit unheard: no further requests
                    self._closed = True
                    return None
                raise HandStudioError("the refinement process ended "
                                      f"(exit code {self._proc.exitcode})")
            if msg[0] == "error":
                raise HandStudioError(msg[1])
            return msg[1]

    def close(self, timeout: float = 5.0) -> None:
        """Ask the child to stop and wait for it (terminated if it does not end in time)."""
        self._closed = True
        try:
            self._conn.send(("stop",))
        except (OSError, ValueError):
            pass
        self._proc.join(timeout)
        if self._proc.is_alive():
            self._proc.terminate()
            self._proc.join(timeout)
        self._conn.close()
