"""Live tracking: pose-only LM per frame, warm-started, and beta refined in the background.

Beyond the paper (its stated future work: "personalising interactively while tracking").

    tracker = Tracker(model, beta=None)
    for frame in frames:                  # engine.data.frame.Frame from a live or replayed source
        state = tracker.step(frame)       # TrackState: theta, rmse, iterations, ...

Each step: correspondences by a discrete update (24) against the previous pose, then a few
LM iterations over theta only (beta held fixed, Geman-McClure kernel), warm-started from the
previous frame's pose. The first frame, and any frame whose fit is poor (the hand was lost:
MAE over `lost_mm`), is initialised automatically on that same frame
(engine.fit.fast_init.fast_initial_pose, coarse to fine, with the tracker's beta; its
short LM stage left to the tracker's own re-initialising solve). Every `keyframe_every`-th well-fitted frame
is kept (at most `max_keyframes`); with `refine_beta=True` a background thread periodically
personalises beta on those keyframes (engine.fit.personalize with the tracked poses as start)
and the tracker adopts the new beta at its next step.
"""
from __future__ import annotations

import threading
import time
from dataclasses import dataclass, replace

import numpy as np

from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.fit.fast_init import FastInitOptions, fast_initial_pose
from handstudio.engine.fit.personalize import FitState, Personalizer, make_frames
from handstudio.engine.fit.schedules import Stage
from handstudio.engine.fit.result import error_stats
from handstudio.engine.model.hand_model import HandModel


@dataclass(frozen=True)
class TrackState:
    """The tracker's answer for one frame."""

    theta: np.ndarray
    beta: np.ndarray
    rmse_mm: float
    mae_mm: float
    iterations: int
    seconds: float
    reinitialised: bool
    beta_version: int        # increments whenever background refinement updated beta


def data_frames(data):
    """FitFrames back to (points, normals, has_camera) tuples for Personalizer.fit."""
    return [(p, n, c) for p, n, c in zip(data.points, data.normals, data.has_camera)]


class Tracker:
    """Frame-by-frame pose tracking with optional background shape refinement."""

    def __init__(self, model: HandModel, beta=None, iterations: int = 6, lost_mm: float = 12.0,
                 refine_beta: bool = False, keyframe_every: int = 10, max_keyframes: int = 8,
                 options=None, init_options: FastInitOptions | None = None,
                 reinit: str = "fast"):
        from handstudio.engine.fit.subject import default_options

        self.model = model
        self.beta = model.default_beta() if beta is None else np.array(beta, float)
        self._opts = options or default_options(model)
        self._pz = Personalizer(model, self._opts)
        self._stage = Stage(repeats=1, iterations=iterations, kernel="gm", free=("theta",))
        self.lost_mm = lost_mm
        # the re-initialisation: no LM stage of its own (the full solve below is one)
        self._init_opts = init_options or FastInitOptions(refine=0)
        if reinit not in ("fast", "rigid"):
            raise HandStudioError(f"Tracker: reinit must be 'fast' or 'rigid', got {reinit!r}")
        self.reinit = reinit
        self.reinit_count = 0
        self.theta = None
        self.frame_count = 0
        self.beta_version = 0
        self.refine_beta = refine_beta
        self.keyframe_every = keyframe_every
        self.max_keyframes = max_keyframes
        self._keyframes: list = []          # (frame, theta)
        self._lock = threading.Lock()
        self._pending_beta = None
        self._worker = None
        self._stop = threading.Event()
        self.refine_error: str | None = None

    # ---- per frame --------------------------------------------------------------------
    def step(self, frame, theta0=None) -> TrackState:
        """Track one frame (engine.data.frame.Frame). theta0 overrides the warm start."""
        t0 = time.perf_counter()
        with self._lock:
            if self._pending_beta is not None:
                self.beta = self._pending_beta
                self._pending_beta = None
                self.beta_version += 1
        data = make_frames([frame], self._opts.zeta_camera)
        reinit = False
        if theta0 is not None:
            theta = np.array(theta0, float)
        elif self.theta is None:
            theta, reinit = self._auto(frame), True
        else:
            theta = self.theta
        state, it = self._solve(theta, data, full=reinit)
        stats = error_stats(self._dists(state, data))
        if stats["mae_mm"] > self.lost_mm and not reinit:
            s2, it2 = self._solve(self._auto(frame), data, full=True)
            st2 = error_stats(self._dists(s2, data))
            if st2["mae_mm"] < stats["mae_mm"]:
                state, stats, reinit = s2, st2, True
            it += it2
        self.theta = state.thetas[0].copy()
        self.frame_count += 1
        if (self.refine_beta and stats["mae_mm"] < 0.5 * self.lost_mm
                and self.frame_count % self.keyframe_every == 0):
            self._add_keyframe(frame, self.theta)
        return TrackState(self.theta.copy(), self.beta.copy(), stats["rmse_mm"], stats["mae_mm"],
                          it, time.perf_counter() - t0, reinit, self.beta_version)

    def _auto(self, frame):
        """An automatic pose for the frame: fast_initial_pose, or with reinit="rigid" the
        older rigid alignment of the open hand (engine.fit.auto_init.auto_initialize)."""
        self.reinit_count += 1
        if self.reinit == "rigid":
            from handstudio.engine.fit.auto_init import auto_initialize
            return auto_initialize(self.model, frame.points, frame.normals, self.beta).theta
        return fast_initial_pose(self.model, frame, self.beta, options=self._opts,
                                 config=self._init_opts)[0]

    def _solve(self, theta, data, full: bool = False):
        """Pose-only LM from theta; `full` (first frame, re-initialisation) runs a short
        schedule with discrete updates in between instead of a few warm-started steps."""
        st = FitState(theta[None].copy(), self.beta.copy(), [None], [None])
        self._pz.discrete_update(st, data, self._stage.kernel, only_samples=True)
        if not full:
            st, _, it, _ = self._pz.nonlinear(st, data, self._stage, 0, [])
            return st, it
        sched = (Stage(3, 10, "cauchy", ("theta",)), Stage(1, 10, "gm", ("theta",)))
        rep = self._pz.fit(data_frames(data), st.thetas, st.beta, state0=st, schedule=sched)
        return rep.state, rep.iterations

    def _dists(self, state, data):
        return self._pz.energy(state, data, self._stage.kernel)[2]

    # ---- background beta refinement ------------------------------------------------------
    def _add_keyframe(self, frame, theta):
        with self._lock:
            self._keyframes.append((frame, theta.copy()))
            if len(self._keyframes) > self.max_keyframes:
                self._keyframes.pop(0)
        if self._worker is None or not self._worker.is_alive():
            self._worker = threading.Thread(target=self._refine, name="beta-refine", daemon=True)
            self._worker.start()

    def _refine(self):
        """Personalise beta on the keyframes (runs on its own thread)."""
        try:
            with self._lock:
                kf = list(self._keyframes)
                beta = self.beta.copy()
            if len(kf) < 2:
                return
            pz = Personalizer(self.model, replace(self._opts, schedule=(Stage(1, 10, "gm"),)))
            rep = pz.fit([f for f, _ in kf], np.array([t for _, t in kf]), beta,
                         cancel=self._stop.is_set)
            if rep.reason != "cancelled" and np.all(np.isfinite(rep.state.beta)):
                with self._lock:
                    self._pending_beta = rep.state.beta.copy()
        except HandStudioError as exc:
            self.refine_error = str(exc)

    def close(self):
        """Stop background refinement (waits for the worker to notice)."""
        self._stop.set()
        if self._worker is not None:
            self._worker.join(timeout=5.0)
