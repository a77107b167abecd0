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

The warm-started solve is the personalisation's LM problem (engine.fit.personalize.
PersonalizationProblem) over theta alone, beta fixed, in the engine's one
Levenberg-Marquardt (engine.solve.lm), with the tracker's own convergence test (TRACK_TOL,
TRACK_REJECTIONS; tol=None keeps the fit's and every iteration: the step before that test).

Two cores: `SearchAhead` runs the next frame's preparation and correspondence search
(Tracker.search) on a second thread while this frame solves (measured not to pay on
benchmarks.tracking: off by default in track_recording); with refine_beta, the background
refinement runs in a child process when more than one CPU may be used (refine_in,
engine.fit.refine_process), so it does not share the tracker's interpreter lock.

Lost and found: a re-initialisation is recorded in `Tracker.events` (frame, cause) and
counts the frames until the hand is found again (a frame whose MAE is within `lost_mm`);
every TrackState says whether the frame was re-initialised, why, and whether the hand is
still lost.

Beside a running source (engine.data.sources), `LiveTracking` takes the newest frame whenever
the tracker is free (frames it could not keep up with are dropped and counted) and hands out
each tracked frame together with its fit (`TrackedFrame`), so a view draws both from one
answer. `track_recording` tracks a recording frame by frame (every frame, or at the
recording's timestamps with realtime=True) into a `TrackedSequence` (engine.files.animation
writes it as POSES.npz).
"""
from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from handstudio.engine.core.cancel import is_cancelled
from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.core.threads import one_blas_thread  # the one BLAS setting
from handstudio.engine.data.depth import DepthOptions
from handstudio.engine.data.sources import ProcessSource, ReplaySource, SourceSpec
from handstudio.engine.fit.auto_init import auto_initialize
from handstudio.engine.fit.energy import frame_terms, refine_correspondences
from handstudio.engine.fit.fast_init import FastInitOptions, fast_initial_pose
from handstudio.engine.fit.personalize import (FitIterate, FitState, PersonalizationProblem,
                                               Personalizer, make_frames)
from handstudio.engine.fit.result import error_stats
from handstudio.engine.fit.schedules import Stage
from handstudio.engine.fit.subject import default_options
from handstudio.engine.formats.recording import open_recording
from handstudio.engine.model.hand_model import HandModel
from handstudio.engine.model.kinematics import pose_vertices
from handstudio.engine.solve.lm import LMStage, levenberg_marquardt

TRACK_POINTS = 500        # points a tracked frame is subsampled to (live and `handstudio track`)
MIN_POINTS = 10           # a frame with fewer points is not tracked (no hand in view)
# The warm-started step ends after TRACK_REJECTIONS rejected trials in a row (or when an
# accepted step lowers the energy by less than TRACK_TOL, relative): from a warm start the
# first two or three accepted steps take the decrease; after them the trials were mostly
# rejected one after another (the linear model no longer predicts the energy) until the
# six iterations ran out (docs/benchmarks.md, tracking: where a frame's time goes). Over
# eight synthetic motions this kept the step's accuracy (mean MAE 1.095 against 1.113 mm,
# mean joint error 6.90 mm both) with 5.1-5.4 trials a frame instead of 6; stopping at a
# 1 % decrease or at the first rejection saved more (3.4-4.5 trials) but tracked those
# motions 5-8 % worse.
TRACK_TOL = 1e-6
TRACK_REJECTIONS = 2
# Correspondences found by Tracker.search against an earlier pose (SearchAhead: one frame
# older than the warm start) first take this many per-point Gauss-Newton steps with the
# warm start's pose (engine.fit.energy.refine_correspondences); without them the
# benchmark's motion left the pipelined tracker in a local minimum after its hard stretch
SEARCH_STEPS = 3


@dataclass(frozen=True)
class TrackState:
    """The tracker's answer for one frame.

    reinit_cause : why the frame was (re-)initialised ("first frame", "lost: MAE 15.2 mm
                   > 12 mm", ...), else None
    lost         : the fit is still poor (MAE over lost_mm): the hand is not found
    found_after  : on the frame that ends a lost stretch, the frames since the hand was
                   lost (0: found again on the frame it was lost), else None
    index        : the frame's index (in its recording or source)
    """

    theta: np.ndarray
    beta: np.ndarray
    rmse_mm: float
    mae_mm: float
    iterations: int
    seconds: float
    reinitialised: bool
    beta_version: int        # increments whenever background refinement updated beta
    reinit_cause: str | None = None
    lost: bool = False
    found_after: int | None = None
    index: int = -1


def data_frames(data):
    """FitFrames back to (points, normals, has_camera) tuples for Personalizer.fit."""
    return [(p, n, c) for p, n, c in zip(data.points, data.normals, data.has_camera)]


def subsample(frame, max_points: int | None):
    """`frame` with at most max_points points, evenly spread over its point order (the
    same picks for the same count, so consecutive frames are treated alike)."""
    n = len(frame.points)
    if max_points is None or n <= max_points:
        return frame
    idx = np.unique(np.linspace(0, n - 1, int(max_points)).round().astype(np.int64))
    return frame.subset(idx)


@dataclass(frozen=True, eq=False)
class SearchedFrame:
    """A frame made ready for Tracker.step by Tracker.search: the frame subsampled, its
    FitFrames, the correspondences (faces (N,), barys (N, 2); None without a pose to
    search against) and the beta_version they were found with."""

    frame: object
    data: object
    faces: np.ndarray | None
    barys: np.ndarray | None
    beta_version: int


def _cpus_allowed() -> int:
    """How many CPUs this process may run on."""
    import os

    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


class Tracker:
    """Frame-by-frame pose tracking with optional background shape refinement.

    max_points : frames with more points are subsampled to this many (subsample), None: all
    tol, max_rejections : the warm-started step's convergence test (TRACK_TOL,
                 TRACK_REJECTIONS); tol=None: FitOptions.tol and all `iterations` trials
    refine_in  : where the background refinement runs: "thread" (beside the tracker, sharing
                 its interpreter lock), "process" (engine.fit.refine_process: a child with
                 an interpreter of its own), "auto" (a process when this process may use
                 more than one CPU, else a thread)
    """

    def __init__(self, model: HandModel, beta=None, iterations: int = 6, lost_mm: float = 12.0,
                 refine_beta: bool = False, keyframe_every: int = 10, max_keyframes: int = 8,
                 options=None, init_options: FastInitOptions | None = None,
                 reinit: str = "fast", max_points: int | None = None,
                 tol: float | None = TRACK_TOL, max_rejections: int | None = TRACK_REJECTIONS,
                 refine_in: str = "auto"):
        self.model = model
        self.beta = model.default_beta() if beta is None else np.array(beta, float)
        if self.beta.shape != (model.K,) or not np.all(np.isfinite(self.beta)):
            raise HandStudioError(f"Tracker: beta must be {model.K} finite numbers")
        self._opts = options or default_options(model)
        self._pz = Personalizer(model, self._opts)
        self._stage = Stage(repeats=1, iterations=iterations, kernel="gm", free=("theta",))
        # the warm-started step's convergence test (tol=None: the fit's own, FitOptions.tol,
        # and no limit on rejected trials: the step before the test, kept as the baseline)
        self._lm = LMStage(iterations, self._opts.mu0,
                           self._opts.tol if tol is None else float(tol),
                           None if tol is None else max_rejections)
        self.search_steps = SEARCH_STEPS
        self.lost_mm = lost_mm
        # the re-initialisation: no LM stage of its own (the full solve below is one)
        self._init_opts = init_options or FastInitOptions(refine=0)
        if reinit not in ("fast", "rigid"):
            raise HandStudioError(f"Tracker: reinit must be 'fast' or 'rigid', got {reinit!r}")
        self.reinit, self.max_points = reinit, max_points
        self.reinit_count = 0
        self.theta = None
        self.frame_count = 0
        self.beta_version = 0
        self.events: list = []               # {"frame", "cause", "found_after"} per loss
        self._lost_event = None              # the open event while the hand is lost
        self.refine_beta = refine_beta
        self.keyframe_every = keyframe_every
        self.max_keyframes = max_keyframes
        self._keyframes: list = []          # (frame, theta)
        self._lock = threading.Lock()
        self._pending_beta = None
        self._worker = None
        self._stop = threading.Event()
        self.refine_error: str | None = None
        if refine_in not in ("auto", "thread", "process"):
            raise HandStudioError(f"Tracker: refine_in must be 'auto', 'thread' or 'process', "
                                  f"got {refine_in!r}")
        if refine_in == "auto":
            refine_in = "process" if _cpus_allowed() > 1 else "thread"
        self.refine_in = refine_in
        self._remote = None
        if refine_beta and refine_in == "process":
            from handstudio.engine.fit.refine_process import RefineProcess
            self._remote = RefineProcess(model, self._opts)     # starts while tracking begins

    # ---- per frame --------------------------------------------------------------------
    def prepare(self, frame):
        """The frame as step() tracks it (subsampled to max_points)."""
        return subsample(frame, self.max_points)

    def search(self, frame, theta=None, beta=None, beta_version: int | None = None
               ) -> "SearchedFrame":
        """The part of a step that does not need the previous frame's answer: the frame
        subsampled (`prepare`), its fit data (make_frames) and, given a pose theta (D,) (the
        newest pose known: the frame before the one being solved), the discrete
        correspondence update (24) of its points against the model posed at theta with the
        tracker's beta (or `beta`, found at `beta_version`). Reads only what the tracker's
        constructor fixed and its arguments, so it may run on another thread while `step`
        solves the frame before (`SearchAhead`).
        """
        frame = self.prepare(frame)
        data = make_frames([frame], self._opts.zeta_camera)
        faces = barys = None
        if beta is None:
            beta, beta_version = self.beta.copy(), self.beta_version
        if theta is not None:
            st = FitState(np.array(theta, float)[None].copy(), beta, [None], [None])
            self._pz.discrete_update(st, data, self._stage.kernel, only_samples=True)
            faces, barys = st.faces[0], st.barys[0]
        return SearchedFrame(frame, data, faces, barys, int(beta_version))

    def step(self, frame, theta0=None, index: int | None = None) -> TrackState:
        """Track one frame (engine.data.frame.Frame, or a SearchedFrame from `search`: its
        correspondences found against an earlier pose are then the LM's start, unless beta
        changed since). theta0 overrides the warm start; index names the frame in events
        and the state (default: the step's number)."""
        t0 = time.perf_counter()
        searched = frame if isinstance(frame, SearchedFrame) else None
        with self._lock:
            if self._pending_beta is not None:
                self.beta = self._pending_beta
                self._pending_beta = None
                self.beta_version += 1
        if searched is None:
            frame = self.prepare(frame)
            data = make_frames([frame], self._opts.zeta_camera)
            u0 = None
        else:
            frame, data = searched.frame, searched.data
            u0 = (None if searched.faces is None or searched.beta_version != self.beta_version
                  else (searched.faces, searched.barys))
        index = self.frame_count if index is None else int(index)
        reinit, cause = False, None
        if theta0 is not None:
            theta = np.array(theta0, float)
        elif self.theta is None:
            theta, reinit, cause = self._auto(frame), True, "first frame"
        else:
            theta = self.theta
        state, it = self._solve(theta, data, full=reinit, u0=None if reinit else u0)
        stats = error_stats(self._dists(state, data))
        if stats["mae_mm"] > self.lost_mm and not reinit:
            cause = f"lost: MAE {stats['mae_mm']:.1f} mm > {self.lost_mm:g} mm"
            s2, it2 = self._solve(self._auto(frame), data, full=True)
            st2 = error_stats(self._dists(s2, data))
            reinit = True
            if st2["mae_mm"] < stats["mae_mm"]:
                state, stats = s2, st2
            it += it2
        lost = not stats["mae_mm"] <= self.lost_mm
        found_after = self._note_loss(index, cause, lost)
        self.theta = state.thetas[0].copy()
        self.frame_count += 1
        if (self.refine_beta and stats["mae_mm"] < 0.5 * self.lost_mm
                and self.frame_count % self.keyframe_every == 0):
            self._add_keyframe(frame, self.theta)
        return TrackState(self.theta.copy(), self.beta.copy(), stats["rmse_mm"], stats["mae_mm"],
                          it, time.perf_counter() - t0, reinit, self.beta_version,
                          cause, lost, found_after, index)

    def _note_loss(self, index: int, cause: str | None, lost: bool):
        """Open an event when the hand is (re-)initialised while not already lost; close it
        on the first well-fitted frame. Returns found_after for the closing frame."""
        ev = self._lost_event
        if cause is not None and ev is None:
            ev = {"frame": int(index), "cause": cause, "found_after": None}
            self.events.append(ev)
            self._lost_event = ev
        if ev is not None and not lost:
            ev["found_after"] = int(index) - ev["frame"]
            self._lost_event = None
            return ev["found_after"]
        return None

    @property
    def lost_since(self):
        """The open loss event {"frame", "cause", "found_after": None} while the hand is
        lost, else None."""
        return self._lost_event

    def _auto(self, frame):
        """An automatic pose for the frame: fast_initial_pose, or with reinit="rigid" the
        older rigid alignment of the open hand (engine.fit.auto_init.auto_initialize)."""
        self.reinit_count += 1
        if self.reinit == "rigid":
            return auto_initialize(self.model, frame.points, frame.normals, self.beta).theta
        return fast_initial_pose(self.model, frame, self.beta, options=self._opts,
                                 config=self._init_opts)[0]

    def _solve(self, theta, data, full: bool = False, u0=None):
        """Pose-only LM from theta; `full` (first frame, re-initialisation) runs a short
        schedule with discrete updates in between instead of a few warm-started steps.
        u0: (faces, barys) found by `search` (against an earlier pose), else the discrete
        update against theta here."""
        st = FitState(theta[None].copy(), self.beta.copy(), [None], [None])
        if u0 is None:
            self._pz.discrete_update(st, data, self._stage.kernel, only_samples=True)
        else:
            # found against an earlier pose: first slid downhill with this pose
            P1 = self._pz.surf.refine(pose_vertices(self.model, st.thetas[0], st.beta))
            st.faces[0], st.barys[0], _ = refine_correspondences(
                self._pz.surf, P1, u0[0], u0[1], data.points[0], data.normals[0],
                data.rays[0], self._pz.term_weights(self._stage.kernel, data.has_camera[0]),
                steps=self.search_steps, walk=self._pz.walk_u,
                use_normals=self._opts.use_normals)
        if not full:
            problem = PersonalizationProblem(self._pz, data, self._stage.kernel, False)
            res = levenberg_marquardt(problem, FitIterate(st), self._lm)
            return res.state.fit, res.iterations
        sched = (Stage(3, 10, "cauchy", ("theta",)), Stage(1, 10, "gm", ("theta",)))
        rep = self._pz.fit(data_frames(data), st.thetas, st.beta, state0=st, schedule=sched)
        return rep.state, rep.iterations

    def _dists(self, state, data):
        """Per-frame point distances |x - S(u)| (m) at `state` (the tracked frame's only)."""
        P = pose_vertices(self.model, state.thetas[0], state.beta)
        t = frame_terms(self._pz.surf, P, state.faces[0], state.barys[0], data.points[0],
                        data.normals[0], data.rays[0],
                        self._pz.term_weights(self._stage.kernel, data.has_camera[0]),
                        use_normals=self._opts.use_normals)
        return [t.dist]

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
            thetas = np.array([t for _, t in kf])
            if self._remote is not None:
                new = self._remote.fit([(f.points, f.normals, f.camera is not None)
                                        for f, _ in kf], thetas, beta,
                                       cancel=self._stop.is_set)
            else:
                pz = Personalizer(self.model,
                                  replace(self._opts, schedule=(Stage(1, 10, "gm"),)))
                rep = pz.fit([f for f, _ in kf], thetas, beta, cancel=self._stop.is_set)
                new = None if rep.reason == "cancelled" else rep.state.beta
            if new is not None and np.all(np.isfinite(new)):
                with self._lock:
                    self._pending_beta = np.array(new, float)
        except HandStudioError as exc:
            self.refine_error = str(exc)

    def refinement_ready(self, timeout: float = 120.0) -> bool:
        """With refine_in="process": wait until the refinement process has started (True
        when it has); True at once otherwise."""
        return True if self._remote is None else self._remote.wait_ready(timeout)

    def finish_refinement(self, timeout: float = 60.0) -> np.ndarray:
        """With refine_beta: wait for the running background refinement, refine once more
        on the latest keyframes (on this thread) and adopt the result; returns the final
        beta (K,)."""
        if not self.refine_beta:
            return self.beta.copy()
        w = self._worker
        if w is not None:
            w.join(timeout)
        self._refine()
        with self._lock:
            if self._pending_beta is not None:
                self.beta = self._pending_beta
                self._pending_beta = None
                self.beta_version += 1
            return self.beta.copy()

    def close(self):
        """Stop background refinement (waits for the worker to notice)."""
        self._stop.set()
        if self._worker is not None:
            self._worker.join(timeout=5.0)
        if self._remote is not None:
            self._remote.close()


class SearchAhead:
    """Two frames in flight on two cores: while `Tracker.step` solves frame t on the calling
    thread, `Tracker.search` of frame t+1 (subsampling, the fit data, the correspondence
    search against the newest pose known, frame t-1's) runs on a second thread. The
    compiled kernels of both release the interpreter lock (numba nogil, scipy's k-d tree),
    so the two overlap on two cores instead of taking turns.

        ahead = SearchAhead(tracker)
        for index, state in ahead.track(frames):      # (index, frame) pairs or frames
            ...                                       # every frame, in order

    or by hand: h = ahead.submit(frame) for the next frame, then ahead.step(h_before) for
    the frame submitted before it. With enabled=False, submit only keeps the frame and
    step() is Tracker.step (the serial tracker, for comparison).
    """

    def __init__(self, tracker: Tracker, enabled: bool = True):
        from concurrent.futures import ThreadPoolExecutor

        self.tracker = tracker
        self.enabled = bool(enabled)
        self._pool = (ThreadPoolExecutor(1, thread_name_prefix="track-search")
                      if self.enabled else None)

    def submit(self, frame):
        """Start the search of `frame` against the tracker's newest pose; returns a handle
        for `step`."""
        tr = self.tracker
        if self._pool is None:
            return frame
        theta = None if tr.theta is None else tr.theta.copy()
        return self._pool.submit(tr.search, frame, theta, tr.beta.copy(), tr.beta_version)

    def step(self, handle, index: int | None = None) -> TrackState:
        """Track the frame of `handle` (waits for its search); Tracker.step's errors pass
        through."""
        if self._pool is None:
            return self.tracker.step(handle, index=index)
        return self.tracker.step(handle.result(), index=index)

    def track(self, frames):
        """Yield (index, TrackState) for every frame of `frames` (frames, or (index, frame)
        pairs), in order, each frame's search overlapping the solve of the frame before."""
        pending = None
        for k, item in enumerate(frames):
            index, frame = item if isinstance(item, tuple) else (k, item)
            h = self.submit(frame)
            if pending is not None:
                yield pending[0], self.step(pending[1], index=pending[0])
            pending = (index, h)
        if pending is not None:
            yield pending[0], self.step(pending[1], index=pending[0])

    def close(self):
        if self._pool is not None:
            self._pool.shutdown(wait=True)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


# ---------------------------------------------------------------------------------------
# beside a live source
# ---------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class TrackedFrame:
    """One answer of LiveTracking: the frame tracked (the points to draw) and its fit.

    number : the source's sample number (1, 2, ...);  index: the frame's index in its
    recording (a replay) or the number;  tracked: how many frames were tracked so far.
    """

    number: int
    index: int
    frame: object
    state: TrackState
    tracked: int
    cpu_s: float | None = None        # the step's CPU time on the tracker's thread
    runqueue_s: float | None = None   # ...and its time waiting for a CPU (Linux schedstat);
                                      # the rest of state.seconds it waited for a lock


def thread_times():
    """(CPU seconds, seconds waiting for a CPU) of the calling thread so far, from
    /proc/thread-self/schedstat (Linux); None where that is not available."""
    try:
        with open("/proc/thread-self/schedstat") as fh:
            cpu_ns, wait_ns = fh.read().split()[:2]
        return int(cpu_ns) * 1e-9, int(wait_ns) * 1e-9
    except (OSError, ValueError):
        return None


class LiveTracking:
    """A Tracker beside a running source (engine.data.sources.ThreadedSource): run()
    takes the newest sample whenever the tracker is free, so a tracker slower than the
    source drops frames instead of falling behind.

    Counts (`counts()`): delivered = the number of the last sample looked at; tracked;
    dropped = samples that arrived while the tracker was busy with another; no_hand =
    samples without a frame or with fewer than MIN_POINTS points. tracked + dropped +
    no_hand == delivered. `latest()` is the newest TrackedFrame; on_result(TrackedFrame)
    is called on run()'s thread after each one.
    """

    def __init__(self, tracker: Tracker, source, on_result=None):
        self.tracker, self.source, self.on_result = tracker, source, on_result
        self._lock = threading.Lock()
        self._latest: TrackedFrame | None = None
        self.delivered = self.tracked = self.dropped = self.no_hand = 0
        self.error: str | None = None

    def counts(self) -> dict:
        with self._lock:
            return {"delivered": self.delivered, "tracked": self.tracked,
                    "dropped": self.dropped, "no_hand": self.no_hand}

    def latest(self) -> TrackedFrame | None:
        with self._lock:
            return self._latest

    def run(self, cancel=None, poll_s: float = 0.1) -> None:
        """Track until cancelled (cancel: a CancelToken or callable) or the source stops.
        A frame the tracker fails on (HandStudioError) is counted in no_hand and `error`
        holds its message; tracking goes on with the next frame."""
        with one_blas_thread():
            self._run(cancel, poll_s)

    def _run(self, cancel, poll_s: float) -> None:
        src = self.source
        last = 0
        while not is_cancelled(cancel):
            n, sample = src.wait_for_sample(last, timeout=poll_s)
            if sample is None or n <= last:
                if not src.is_running:
                    break
                continue
            fr = sample.frame
            with self._lock:
                self.dropped += n - last - 1
                self.delivered = n
            last = n
            if fr is None or len(fr.points) < MIN_POINTS:
                with self._lock:
                    self.no_hand += 1
                continue
            index = n if sample.index is None else int(sample.index)
            t0 = thread_times()
            try:
                fr = self.tracker.prepare(fr)
                st = self.tracker.step(fr, index=index)
            except HandStudioError as exc:
                with self._lock:
                    self.no_hand += 1
                    self.error = str(exc)
                continue
            t1 = thread_times()
            cpu = wait = None
            if t0 is not None and t1 is not None:
                cpu, wait = t1[0] - t0[0], t1[1] - t0[1]
            with self._lock:
                self.tracked += 1
                out = TrackedFrame(n, index, fr, st, self.tracked, cpu, wait)
                self._latest = out
            if self.on_result is not None:
                self.on_result(out)


# ---------------------------------------------------------------------------------------
# a recording, frame by frame
# ---------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class TrackedSequence:
    """The poses tracked through a recording (engine.files.animation: POSES.npz).

    model; beta (K,) the final shape; per tracked frame f (F of them, in order):
    thetas (F, D), betas (F, K) the shape used on that frame, indices (F,) the frame's index
    in the recording, timestamps (F,) seconds (the recording's, from its first frame),
    rmse_mm / mae_mm (F,), iterations (F,), seconds (F,) tracker time, reinitialised (F,)
    bool, causes (F,) str ("" where not re-initialised); events: the losses
    ({"frame", "cause", "found_after"}); report: the summary (Tracker counts, errors,
    throughput; `sequence_report`); complete: False when it was stopped early.
    """

    model: HandModel
    beta: np.ndarray
    thetas: np.ndarray
    betas: np.ndarray
    indices: np.ndarray
    timestamps: np.ndarray
    rmse_mm: np.ndarray
    mae_mm: np.ndarray
    iterations: np.ndarray
    seconds: np.ndarray
    reinitialised: np.ndarray
    causes: tuple
    events: list = field(default_factory=list)
    source: str = ""
    frame_rate: float = 30.0
    report: dict = field(default_factory=dict)
    complete: bool = True

    @property
    def n_frames(self) -> int:
        return int(len(self.thetas))


def _percentiles(x) -> dict:
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    if not len(x):
        return {"median": None, "p90": None, "mean": None, "max": None}
    return {"median": float(np.median(x)), "p90": float(np.percentile(x, 90)),
            "mean": float(np.mean(x)), "max": float(np.max(x))}


def sequence_report(seq: TrackedSequence, selected: int, dropped: int, no_hand: int,
                    wall_s: float, stopped: str) -> dict:
    """The summary of a tracked recording (what `handstudio track --report` writes)."""
    F = seq.n_frames
    re = [int(i) for i, r, c in zip(seq.indices, seq.reinitialised, seq.causes)
          if r and c != "first frame"]
    return {"source": seq.source, "frames_selected": int(selected), "frames_tracked": F,
            "frames_dropped": int(dropped), "frames_without_hand": int(no_hand),
            "initialised_frame": int(seq.indices[0]) if F else None,
            "frames_reinitialised": len(re), "reinitialised_frames": re,
            "losses": [dict(e) for e in seq.events if e["cause"] != "first frame"],
            "rmse_mm": _percentiles(seq.rmse_mm), "mae_mm": _percentiles(seq.mae_mm),
            "per_frame": [{"frame": int(i), "timestamp": float(t), "rmse_mm": float(r),
                           "mae_mm": float(m), "reinitialised": bool(z)}
                          for i, t, r, m, z in zip(seq.indices, seq.timestamps, seq.rmse_mm,
                                                   seq.mae_mm, seq.reinitialised)],
            "tracker_ms": _percentiles(1e3 * np.asarray(seq.seconds, float)),
            "wall_seconds": float(wall_s),
            "throughput_fps": float(F / wall_s) if wall_s > 0 else None,
            "throughput_after_first_fps": (float((F - 1) / (wall_s - seq.seconds[0]))
                                           if F > 1 and wall_s > seq.seconds[0] else None),
            "beta": [float(b) for b in seq.beta], "stopped": stopped,
            "complete": bool(seq.complete)}


def track_recording(model: HandModel, recording, indices=None, options=None,
                    realtime: bool = False, refine_beta: bool = False, beta=None,
                    max_points: int | None = TRACK_POINTS, progress=None, cancel=None,
                    prefetch: str = "process", queue_size: int = 8,
                    tracker_options: dict | None = None,
                    pipeline: bool = False) -> TrackedSequence:
    """Track a recording frame by frame into a TrackedSequence.

    recording : a recording path (folder, .bag, .db3), decoded by a ReplaySource
    indices   : the frames to track (default all), in order
    options   : engine.data.depth.DepthOptions of the frames (default 1000 points, then
                subsampled to max_points for the tracker)
    realtime  : False: every frame, as fast as it goes; True: at the recording's timestamps
                (wall clock from the first frame): a frame whose successor is already due
                when the tracker is free again is dropped (counted), as a live tracker
                would drop it
    prefetch  : "process" (frames decoded and segmented in a child process: the tracker
                keeps this interpreter), "thread" (a thread here), or "none" (each frame
                decoded on this thread when its turn comes)
    pipeline  : without realtime, each frame's correspondence search runs on a second thread
                while the frame before is solved (SearchAhead); False (the default: on
                benchmarks.tracking it saved no CPU on the tracking thread and tracked the
                hard stretch of its motion worse, docs/benchmarks.md): one frame at a time
    progress(step, total, info) after every frame (info: frame, tracked, dropped, rmse_mm,
    mae_mm, reinitialised, fps); cancel (CancelToken or callable): stop and return what was
    tracked (complete=False, report "stopped": "cancelled"). A frame that cannot be read
    (a damaged file) ends the sequence there: what was tracked before is returned with
    complete=False and report "stopped": "source failed: <why>". A frame whose depth
    image gives no hand is skipped and counted (frames_without_hand).
    """
    with one_blas_thread():
        return _track_recording(model, recording, indices, options, realtime, refine_beta,
                                beta, max_points, progress, cancel, prefetch, queue_size,
                                tracker_options, pipeline)


def _track_recording(model, recording, indices, options, realtime, refine_beta, beta,
                     max_points, progress, cancel, prefetch, queue_size, tracker_options,
                     pipeline):
    rec = open_recording(recording) if isinstance(recording, (str, Path)) else recording
    n_rec = len(rec)
    order = list(range(n_rec)) if indices is None else [int(i) for i in indices]
    bad = [i for i in order if not 0 <= i < n_rec]
    if bad:
        raise HandStudioError(f"{rec.path}: frame {bad[0]} does not exist (the recording has "
                              f"frames 0..{n_rec - 1})")
    if not order:
        raise HandStudioError(f"{rec.path}: no frames selected to track")
    if prefetch not in ("process", "thread", "none"):
        raise HandStudioError(f"prefetch must be 'process', 'thread' or 'none', got {prefetch!r}")
    options = options or DepthOptions(max_points=1000)
    ts_all = np.asarray(rec.timestamps, float)
    fps = float(getattr(rec, "frame_rate", 30.0) or 30.0)
    sel = ts_all[order]
    notes = []
    if len(order) > 1 and not (np.all(np.isfinite(sel)) and np.all(np.diff(sel) > 0)):
        ts_all = np.arange(n_rec, dtype=float) / fps
        notes.append(f"the recording's timestamps do not increase: frame times are "
                     f"index / {fps:g} frames/s")
        if any(np.diff(order) <= 0):
            raise HandStudioError(f"{rec.path}: frames must be selected in increasing order")
    t_first = float(ts_all[order[0]])
    tracker = Tracker(model, beta=beta, refine_beta=refine_beta, max_points=max_points,
                      **(tracker_options or {}))
    src = None
    if prefetch == "process":
        src = ProcessSource(SourceSpec("replay", {"path": str(rec.path), "speed": 0.0,
                                                  "indices": order}),
                            options=options, queue_size=queue_size)
    elif prefetch == "thread":
        src = ReplaySource(rec, options=options, speed=0.0, indices=order, queue_size=queue_size)
    rows = {k: [] for k in ("theta", "beta", "index", "ts", "rmse", "mae", "it", "sec",
                            "re", "cause")}
    dropped = no_hand = 0
    stopped = "finished"
    total = len(order)
    t_wall0 = None

    failure = []                  # why the source stopped before the last frame

    def samples():
        if src is None:
            for i in order:
                try:
                    fr = rec.frame(i, options)
                except HandStudioError as exc:
                    failure.append(str(exc))
                    return
                yield i, fr, None
            return
        src.start()
        try:
            while True:
                s = src.next_sample()
                if s is None:
                    if src.error:
                        failure.append(src.error)
                    return
                yield s.index, s.frame, s.frame_error
        finally:
            src.stop()

    def finish(k, i, t_i, handle):
        """Track the frame of `handle` (searched ahead) and record it."""
        nonlocal no_hand
        try:
            st = ahead.step(handle, index=i)
        except HandStudioError:
            no_hand += 1
            return
        rows["theta"].append(st.theta)
        rows["beta"].append(st.beta)
        rows["index"].append(i)
        rows["ts"].append(t_i)
        rows["rmse"].append(st.rmse_mm)
        rows["mae"].append(st.mae_mm)
        rows["it"].append(st.iterations)
        rows["sec"].append(st.seconds)
        rows["re"].append(st.reinitialised)
        rows["cause"].append(st.reinit_cause or "")
        if progress is not None:
            wall = time.perf_counter() - t_wall0
            progress(k + 1, total, {"phase": "tracking", "frame": i,
                                    "tracked": len(rows["theta"]), "dropped": dropped,
                                    "no_hand": no_hand, "rmse_mm": st.rmse_mm,
                                    "mae_mm": st.mae_mm, "reinitialised": st.reinitialised,
                                    "reinit_cause": st.reinit_cause, "lost": st.lost,
                                    "fps": len(rows["theta"]) / wall if wall > 0 else 0.0})

    # at the recording's timestamps a frame is tracked when its turn comes (or dropped): the
    # search runs ahead only when every frame is tracked
    ahead = SearchAhead(tracker, enabled=pipeline and not realtime)
    pending = None
    done = 0
    t_start = time.perf_counter()
    stream = samples()
    try:
        for k, (i, fr, err) in enumerate(stream):
            if is_cancelled(cancel):
                stopped = "cancelled"
                break
            if t_wall0 is None:
                t_wall0 = time.perf_counter()
            done = k + 1
            t_i = float(ts_all[i]) - t_first
            if realtime:
                now = time.perf_counter() - t_wall0
                nxt = float(ts_all[order[k + 1]]) - t_first if k + 1 < total else None
                if nxt is not None and now >= nxt:
                    dropped += 1                  # its successor is due: too late for it
                    continue
                if now < t_i:
                    if _sleep_cancellable(t_i - now, cancel):
                        stopped = "cancelled"
                        break
            if fr is None or len(fr.points) < MIN_POINTS:
                no_hand += 1
                continue
            handle = ahead.submit(fr)
            if not ahead.enabled:
                finish(k, i, t_i, handle)
                continue
            # the pipeline: this frame's search has started; now the frame before is solved
            if pending is not None:
                finish(*pending)
            pending = (k, i, t_i, handle)
        if pending is not None and stopped != "cancelled":   # the last frame searched
            finish(*pending)          # (cancelled: the search ahead is dropped untracked)
        pending = None
        if stopped == "finished":
            if failure:
                stopped = f"source failed: {failure[0]}"
            elif done < total:
                stopped = "source ended"
    finally:
        stream.close()                # stops the prefetching source
        ahead.close()
    wall_s = 0.0 if t_wall0 is None else time.perf_counter() - t_wall0
    try:
        final_beta = (tracker.finish_refinement() if refine_beta and stopped == "finished"
                      else tracker.beta.copy())
    finally:
        tracker.close()
    D, K = model.n_dofs, model.K
    F = len(rows["theta"])
    seq = TrackedSequence(
        model=model, beta=np.asarray(final_beta, float),
        thetas=np.array(rows["theta"], float).reshape(F, D),
        betas=np.array(rows["beta"], float).reshape(F, K),
        indices=np.array(rows["index"], np.int64), timestamps=np.array(rows["ts"], float),
        rmse_mm=np.array(rows["rmse"], float), mae_mm=np.array(rows["mae"], float),
        iterations=np.array(rows["it"], np.int64), seconds=np.array(rows["sec"], float),
        reinitialised=np.array(rows["re"], bool), causes=tuple(rows["cause"]),
        events=[dict(e) for e in tracker.events], source=str(rec.path),
        frame_rate=fps, complete=stopped == "finished")
    rep = sequence_report(seq, total, dropped, no_hand, wall_s, stopped)
    rep["total_seconds"] = float(time.perf_counter() - t_start)
    rep["realtime"] = bool(realtime)
    rep["refine_beta"] = bool(refine_beta)
    rep["prefetch"] = prefetch
    rep["pipeline"] = bool(ahead.enabled)
    if notes:
        rep["notes"] = notes
    if tracker.refine_error:
        rep["refine_error"] = tracker.refine_error
    return replace(seq, report=rep)


def _sleep_cancellable(seconds: float, cancel) -> bool:
    """Sleep (in short naps); True if `cancel` was set meanwhile."""
    end = time.perf_counter() + seconds
    while True:
        if is_cancelled(cancel):
            return True
        left = end - time.perf_counter()
        if left <= 0:
            return False
        time.sleep(min(left, 0.02))
