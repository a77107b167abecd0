"""Algorithm 1 on a Dask cluster: each worker holds its share of the subjects.

    with Cluster(None, n_workers=2) as client:              # engine.core.cluster
        trainer = DaskTrainer(template, subjects, options, client=client)
        state = trainer.run(trainer.initial_state("rigid"))
        trainer.close()

(engine.learn.training.train_model(..., scheduler=, workers=) does this, with checkpoints.)

The subjects are cut into contiguous blocks, balanced by points, one per worker. Each
block is a TrainShard, a Dask actor living on its worker: it holds the block's frames, their
correspondences u (faces, barycentrics), its copy of the block's poses and shapes and of the
model, and, during a joint LM stage, its frames' linearisation. The driver (DaskTrainer, a
Trainer without frames) runs the same schedule and the same LM and PCG code as the threaded
trainer and asks the shards for what involves frames:

* model fixed (a per-subject stage): one personalisation per subject, run by its shard;
  the shard keeps the new correspondences, the driver receives the pose and shape;
* model free (a joint stage): each shard linearises its frames and keeps the linearisation;
  per LM step it sends its share of the reduced gradient, curvature diagonal and
  preconditioner blocks (pose (Df, Df) per frame, shape (K, K) per subject, skin per
  vertex); per PCG iteration the driver sends each shard the block's slice of the search
  direction (its frames' poses, its subjects' shapes) and the model part, and gets back
  the block's part of H p (the same slices, the model part summed over shards); the u
  steps, the trial correspondences and the trial energy stay on the shard;
* the discrete update and the energy: per shard, summed on the driver.

So only those vectors move, never frames or per-point data, except to gather the
correspondences at the end of every LocalOpt (for the checkpoint, and the result). The
arithmetic is the threaded trainer's (the same functions); sums over frames are added
block by block instead of thread chunk by chunk, so results equal it up to rounding
(tests/engine/test_train_dask.py).

A worker lost mid-run: its shard is made again on a living worker (its subjects sent
again from the driver), every shard gets the state at the start of the current LocalOpt,
and that LocalOpt runs again (with the same blocks, so the same numbers). A cancel token
stops the run within one LM iteration (per-subject stages poll a distributed Event).
"""
from __future__ import annotations

import functools
import os
import time
import uuid
from dataclasses import replace

import numpy as np

from handstudio.engine.core.cancel import Cancelled, is_cancelled
from handstudio.engine.core.cluster import event_token
from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.fit.personalize import Personalizer, make_frames
from handstudio.engine.learn.reduced_system import FrameSums, Layout, Linearization
from handstudio.engine.learn.trainer import Trainer, TrainOptions, TrainState

MAX_RECOVERIES = 3       # lost workers survived per LocalOpt before giving up


def shard_ranges(counts, n: int) -> list:
    """Cut subjects 0..S-1 into min(n, S) contiguous (s0, s1) blocks of about equal points
    (counts[s][f]: points of subject s's frame f)."""
    pts = np.array([sum(c) for c in counts], float)
    S = len(pts)
    n = max(1, min(int(n), S))
    cum = np.concatenate([[0.0], np.cumsum(pts)])
    cuts = [0]
    for k in range(1, n):
        c = int(np.searchsorted(cum, cum[-1] * k / n))
        cuts.append(min(max(c, cuts[-1] + 1), S - (n - k)))
    cuts.append(S)
    return [(cuts[k], cuts[k + 1]) for k in range(n)]


def block_parts(lay: Layout, ranges, v: np.ndarray) -> list:
    """A reduced vector v (n,) cut for the shards: per block (s0, s1) of `ranges` its slice
    [the block's frames' poses | its subjects' shapes | the model and skin part]."""
    S = len(lay.th_off)
    out = []
    for s0, s1 in ranges:
        th = slice(lay.th_off[s0], lay.th_off[s1] if s1 < S else lay.nth)
        out.append(np.concatenate([v[th], v[lay.nth + s0 * lay.K:lay.nth + s1 * lay.K],
                                   v[lay.o_model:]]))
    return out


def block_sum(lay: Layout, ranges, parts) -> np.ndarray:
    """The inverse of `block_parts` for sums (n,): each block's pose and shape slices put in
    place, the model and skin parts added in block order."""
    S = len(lay.th_off)
    v = np.zeros(lay.n)
    for (s0, s1), p in zip(ranges, parts):
        a = lay.th_off[s0]
        b = lay.th_off[s1] if s1 < S else lay.nth
        nb = (s1 - s0) * lay.K
        v[a:b] = p[:b - a]
        v[lay.nth + s0 * lay.K:lay.nth + s1 * lay.K] = p[b - a:b - a + nb]
        v[lay.o_model:] += p[b - a + nb:]
    return v


def _nbytes(obj) -> int:
    """Bytes of the numpy arrays in obj (tuples, lists, dicts of them)."""
    if isinstance(obj, np.ndarray):
        return obj.nbytes
    if isinstance(obj, (list, tuple)):
        return sum(_nbytes(o) for o in obj)
    if isinstance(obj, dict):
        return sum(_nbytes(o) for o in obj.values())
    return 0


def _memory() -> dict:
    """This process's peak and current resident memory (bytes; /proc, Linux)."""
    out = {"pid": os.getpid(), "peak_rss": None, "rss": None}
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    out["peak_rss"] = int(line.split()[1]) * 1024
                elif line.startswith("VmRSS:"):
                    out["rss"] = int(line.split()[1]) * 1024
    except OSError:
        pass
    return out


def _timed(method):
    """A TrainShard method that adds its seconds to self.busy[name] (benchmarks)."""
    @functools.wraps(method)
    def wrapper(self, *args, **kwargs):
        t = time.perf_counter()
        try:
            return method(self, *args, **kwargs)
        finally:
            self.busy[method.__name__] = self.busy.get(method.__name__, 0.0) + \
                time.perf_counter() - t
    return wrapper


class TrainShard:
    """A block of a training's subjects on one Dask worker (an actor; module docstring).

    Its own Trainer over the block does the work (the block's layout is the reduced
    vector's slices [its frames' poses | its subjects' shapes | model | skin])."""

    def __init__(self, template, subjects, options: TrainOptions, threads: int = 1):
        self.tr = Trainer(template, subjects, replace(options, threads=int(threads)))
        self.state = self.trial = self.lin = self.dus = None
        self.busy = {}          # seconds spent in each method (benchmarks.train_scale)

    def set_state(self, thetas, betas, V, L, weights, faces=None, barys=None) -> None:
        """The block's poses (list of (F_s, D)) and shapes (S_b, K), the model, and (when
        given) the correspondences; without them the current ones are kept."""
        counts = self.tr.counts
        if faces is None:
            if self.state is not None:
                faces, barys = self.state.faces, self.state.barys
            else:
                faces = [[None] * len(c) for c in counts]
                barys = [[None] * len(c) for c in counts]
        M, B = self.tr.template.n_vertices, self.tr.template.n_bones
        self.state = TrainState([np.array(t, float) for t in thetas], np.array(betas, float),
                                faces, barys, np.array(V, float), np.array(L, float),
                                np.tile(np.eye(3), (M, 1, 1)), np.tile(np.eye(3), (B, 1, 1)),
                                weights=None if weights is None else np.array(weights, float))
        self.trial = self.lin = self.dus = None

    @_timed
    def initial_thetas(self, init: str) -> list:
        return self.tr._initial_thetas(init)

    @_timed
    def discrete(self, kernel: str, only_samples: bool = False) -> int:
        return self.tr.discrete_update(self.state, kernel, only_samples)

    @_timed
    def terms(self, kernel: str, trial: bool = False, dists: bool = False) -> tuple:
        """(data/shape/pose terms of the block, per-frame distances or None)."""
        terms, ds = self.tr._subject_terms(self.trial if trial else self.state, kernel)
        return terms, (ds if dists else None)

    @_timed
    def personalize(self, s: int, stage, it0: int, total: int, name: str, event=None) -> tuple:
        """The block's subject s personalised with the model fixed -> (thetas, beta, E)."""

        st = self.state
        pz = Personalizer(self.tr.model_of(st), self.tr.opt.fit)
        fit, E = self.tr._personalize(pz, st, s, stage, it0, total, name, event_token(event))
        st.thetas[s], st.betas[s] = fit.thetas, fit.beta
        st.faces[s], st.barys[s] = fit.faces, fit.barys
        return fit.thetas, np.array(fit.beta), E

    @_timed
    def linearize(self, kernel: str, model_free: bool, skin_free: bool) -> int:
        self.lin = None          # the previous linearisation goes before the next is built
        lay = self.tr.layout(model=model_free, skin=skin_free)
        self.lin = Linearization(self.tr._linearize_frames(self.state, kernel, lay), lay,
                                 self.tr.weights_of(self.state))
        return len(self.lin.frames)

    @_timed
    def sums(self, mu: float) -> tuple:
        """The block's FrameSums at damping mu as arrays (g, diag, pose (F_b, Df, Df),
        shape (S_b, K, K), skin)."""
        s = self.tr.frame_sums(self.lin, mu)
        return s.g, s.diag, np.array(s.pose), s.shape, s.skin

    @_timed
    def product(self, p) -> np.ndarray:
        return self.tr.frames_product(self.lin, p)

    @_timed
    def u_steps(self, x) -> tuple:
        """The block's u steps for x (kept here) -> (quadratic, linear term)."""
        self.dus, quad, lin_u = self.tr.frames_u_steps(self.lin, x)
        return quad, lin_u

    @_timed
    def make_trial(self, x) -> None:
        self.trial = self.tr._apply(self.state, x, self.dus, self.lin.frames, self.lin.layout)

    def accept(self) -> None:
        self.state, self.trial, self.lin, self.dus = self.trial, None, None, None

    def correspondences(self) -> tuple:
        return self.state.faces, self.state.barys

    def memory(self) -> dict:
        return _memory()

    def timings(self) -> dict:
        """{method: seconds} spent so far, and the block's frames."""
        return {"busy": dict(self.busy), "frames": sum(len(c) for c in self.tr.counts)}


def _without_correspondences(state: TrainState) -> TrainState:
    """A copy of state with empty faces and barys (the shards hold them)."""
    return TrainState([t.copy() for t in state.thetas], state.betas.copy(), [], [],
                      state.V.copy(), state.L.copy(), state.Rv.copy(), state.Rb.copy(),
                      state.stage, list(state.history),
                      None if state.weights is None else state.weights.copy())


class _WorkerLost(Exception):
    """A shard's worker went away (the driver makes it again)."""


class DaskTrainer(Trainer):
    """Trainer whose frames live on Dask workers (module docstring). client: a
    distributed.Client; n_shards: blocks of subjects (default: one per worker)."""

    def __init__(self, template, subjects, options: TrainOptions = TrainOptions(), groups=None,
                 client=None, n_shards: int | None = None):
        if client is None:
            raise HandStudioError("DaskTrainer needs a distributed.Client (engine.core.cluster)")
        if not subjects or any(len(f) == 0 for f in subjects):
            raise HandStudioError("training needs at least one frame for every subject")
        for frames in subjects:                    # the shards' own check, said here
            make_frames(frames, options.fit.zeta_camera)
        self._setup(template, [[len(f.points) for f in frs] for frs in subjects],
                    replace(options, threads=1), groups)
        self.data = None                           # the frames live on the shards
        self.client = client
        self.subjects = [list(frs) for frs in subjects]   # sent again if a worker is lost
        self.event_name = f"handstudio-train-cancel-{uuid.uuid4().hex}"
        self._event = None
        workers = self._workers()
        self.ranges = shard_ranges(self.counts, n_shards or len(workers))
        self.shards = [None] * len(self.ranges)
        self.hosts = [None] * len(self.ranges)
        self._futures = [None] * len(self.ranges)
        self._pending = None        # the joint LM's trial state (its u lives on the shards)
        self._stale = True          # the shards do not hold the state of the run yet
        self._inside = 0            # nesting depth of _recovering
        self.recoveries = 0
        # per shard call kind: {method: [calls, bytes sent, bytes received, wall seconds]}
        self.traffic = {}
        self._start_shards(range(len(self.ranges)), workers)

    # ---- the shards ----------------------------------------------------------------------
    def _workers(self) -> dict:
        """{address: threads} of the cluster's workers (waits up to 60 s for one)."""
        try:
            self.client.wait_for_workers(1, timeout=60)
        except Exception as exc:   # noqa: BLE001 - TimeoutError and the like
            raise HandStudioError(f"the Dask cluster has no workers for the training "
                                  f"({type(exc).__name__}: {exc})") from None
        info = self.client.scheduler_info()["workers"]
        return {a: int(w.get("nthreads", 1) or 1) for a, w in sorted(info.items())}

    def _start_shards(self, which, workers: dict, avoid=()) -> None:
        """Make the shards `which` (indices): each on the worker holding fewest shards
        (not one of `avoid`), its subjects scattered to that worker first."""
        load = {a: 0 for a in workers if a not in avoid} or dict.fromkeys(workers, 0)
        for k, h in enumerate(self.hosts):
            if h in load and k not in which:
                load[h] += 1
        futs = {}
        for k in which:
            host = min(load, key=lambda a: (load[a], list(load).index(a)))
            load[host] += 1
            s0, s1 = self.ranges[k]
            data = self.client.scatter(self.subjects[s0:s1], workers=[host], broadcast=False,
                                       hash=False)
            futs[k] = (self.client.submit(TrainShard, self.template, data, self.opt,
                                          workers[host], actor=True, workers=[host],
                                          allow_other_workers=False, pure=False,
                                          key=f"train-shard-{k}-{uuid.uuid4().hex[:8]}"), data)
            self.hosts[k] = host
        for k, (f, data) in futs.items():
            try:
                self.shards[k] = f.result()
            except HandStudioError:
                raise
            except Exception as exc:   # noqa: BLE001
                raise HandStudioError(f"training on Dask: cannot start block {k} of the "
                                      f"subjects on {self.hosts[k]}: {type(exc).__name__}: "
                                      f"{exc}") from None
            self._futures[k] = f
            del data

    def close(self) -> None:
        """Let the shards go (their memory is freed on the workers)."""
        futs = [f for f in self._futures if f is not None]
        self.shards = [None] * len(self.ranges)
        self._futures = [None] * len(self.ranges)
        try:
            self.client.cancel(futs)
        except Exception:   # noqa: BLE001 - a closed client: nothing to free
            pass

    def _is_lost(self, k: int, exc) -> bool:
        f = self._futures[k]
        if f is None or f.status != "finished":
            return True
        return isinstance(exc, OSError) or (isinstance(exc, RuntimeError)
                                            and "was lost" in str(exc))

    def _call(self, method: str, args) -> list:
        """shard.method(*a) on every shard at once, a = args (a tuple: the same for every
        shard) or args[k] (a list: one tuple per shard); results in shard order. A lost
        worker raises _WorkerLost; an engine error is raised as it is."""
        futs = []
        sent = 0
        t0 = time.perf_counter()
        for k, sh in enumerate(self.shards):
            a = args[k] if isinstance(args, list) else args
            sent += _nbytes(a)
            try:
                futs.append(getattr(sh, method)(*a))
            except Exception as exc:   # noqa: BLE001 - RuntimeError for a lost actor
                if self._is_lost(k, exc):
                    raise _WorkerLost(k) from None
                raise
        out = [self._result(k, f) for k, f in enumerate(futs)]
        t = self.traffic.setdefault(method, [0, 0, 0, 0.0])
        t[0] += 1
        t[1] += sent
        t[2] += _nbytes(out)
        t[3] += time.perf_counter() - t0
        return out

    def _result(self, k: int, fut, cancel=None):
        while True:
            try:
                return fut.result(timeout=0.5 if cancel is not None else None)
            except TimeoutError:
                if is_cancelled(cancel):
                    self._cancel_event().set()
                continue
            except (HandStudioError, Cancelled):
                raise
            except Exception as exc:   # noqa: BLE001
                if self._is_lost(k, exc):
                    raise _WorkerLost(k) from None
                raise HandStudioError(f"training on Dask: block {k} of the subjects failed "
                                      f"on {self.hosts[k]}: {type(exc).__name__}: {exc}") from None

    def _cancel_event(self):
        if self._event is None:
            from distributed import Event
            self._event = Event(self.event_name, client=self.client)
        return self._event

    def _recover(self, lost: int) -> None:
        """Make the shards whose workers are gone again on living workers."""
        self.recoveries += 1
        bad = {k for k in range(len(self.shards)) if k == lost or self._futures[k] is None
               or self._futures[k].status != "finished" or self.hosts[k] == self.hosts[lost]}
        gone = {self.hosts[k] for k in bad}
        t0 = time.monotonic()
        while True:           # the lost worker may still be listed, or be restarting
            workers = self._workers()
            if set(workers) - gone or time.monotonic() - t0 > 60:
                break
            time.sleep(0.5)
        for k in bad:
            self.shards[k], self._futures[k] = None, None
        self._start_shards(sorted(bad), workers, avoid=gone)
        self._stale = True

    def _push(self, state: TrainState, full: bool) -> None:
        """Every shard gets its block of the state's poses and shapes and the model (and,
        full, the correspondences)."""
        args = []
        for s0, s1 in self.ranges:
            a = (state.thetas[s0:s1], state.betas[s0:s1], state.V, state.L, state.weights)
            if full:
                a = a + (state.faces[s0:s1], state.barys[s0:s1])
            args.append(a)
        self._call("set_state", args)

    def _gather(self) -> tuple:
        faces, barys = [], []
        for f, b in self._call("correspondences", ()):
            faces.extend(f)
            barys.extend(b)
        return faces, barys

    def memory(self) -> list:
        """Each shard's worker process memory ({"pid", "peak_rss", "rss"}, bytes)."""
        return self._call("memory", ())

    def _recovering(self, fn):
        """fn() again after making lost shards anew (at most MAX_RECOVERIES times)."""
        self._inside += 1
        try:
            for _ in range(MAX_RECOVERIES + 1):
                try:
                    return fn()
                except _WorkerLost as lost:
                    self._recover(lost.args[0])
        finally:
            self._inside -= 1
        raise HandStudioError(f"training on Dask: workers were lost {MAX_RECOVERIES + 1} "
                              f"times in one LocalOpt; giving up")

    # ---- the schedule on the shards ----------------------------------------------------
    def initial_state(self, init="auto", thetas=None) -> TrainState:
        if thetas is None and not isinstance(init, str):
            thetas = init

        def go():
            if thetas is not None:
                th_all = [np.array(t, float) for t in thetas]
            else:
                th_all = [t for part in self._call("initial_thetas", (init,)) for t in part]
            state = self._start_state(th_all)
            self._push(state, full=False)
            self._call("discrete", ("cauchy", True))
            state.faces, state.barys = self._gather()
            self._stale = False
            return state

        return self._recovering(go)

    def _local_opt(self, state, si, stage, progress, cancel, it0, total) -> TrainState:
        """Trainer._local_opt on the shards; the correspondences are gathered at its end.
        A lost worker: its shard again, all shards back at `state`, the LocalOpt again."""
        start = state

        def go():
            self._ensure(start)
            work = _without_correspondences(start)     # they are on the shards meanwhile
            out = super(DaskTrainer, self)._local_opt(work, si, stage, progress, cancel, it0,
                                                      total)
            out.faces, out.barys = self._gather()
            return out

        return self._recovering(go)

    def run(self, state, progress=None, cancel=None, checkpoint=None) -> TrainState:
        """Trainer.run with the shards holding `state` first (a resumed checkpoint's)."""
        self._recovering(lambda: self._ensure(state))
        return super().run(state, progress, cancel, checkpoint)

    def energy(self, state, kernel, dists=True) -> tuple:
        if self._inside:            # within a LocalOpt: its recovery handles lost workers
            return super().energy(state, kernel, dists)

        def go():
            self._ensure(state)
            return super(DaskTrainer, self).energy(state, kernel, dists)

        return self._recovering(go)

    def _ensure(self, state) -> None:
        """The shards hold the complete `state` (pushed after a recovery or a resume)."""
        if self._stale:
            self._push(state, full=True)
            self._stale = False

    def _subject_terms(self, state, kernel, dists=True) -> tuple:
        trial = state is self._pending and state is not None
        terms, out = {"data": 0.0, "shape": 0.0, "pose": 0.0}, []
        for t, ds in self._call("terms", (kernel, trial, dists)):    # in block order
            for k in terms:
                terms[k] += t[k]
            if dists:
                out.extend(ds)
        return terms, (out if dists else None)

    def discrete_update(self, state, kernel, only_samples=False) -> int:
        return int(sum(self._call("discrete", (kernel, only_samples))))

    def _subject_stage(self, state, stage, progress, cancel, it0, total, name):
        self._push(state, full=False)
        event = self.event_name
        calls = []          # (subject, shard, future): every subject submitted at once
        for k, (s0, s1) in enumerate(self.ranges):
            for s in range(s0, s1):
                try:
                    fut = self.shards[k].personalize(s - s0, stage, it0, total, name, event)
                except Exception as exc:   # noqa: BLE001
                    if self._is_lost(k, exc):
                        raise _WorkerLost(k) from None
                    raise
                calls.append((s, k, fut))
        # wait block by block in turn (each shard runs its subjects in order)
        order = sorted(calls, key=lambda c: (c[0] - self.ranges[c[1]][0], c[1]))
        S = len(self.counts)
        for done, (s, k, fut) in enumerate(order):
            if is_cancelled(cancel):
                self._cancel_event().set()
            th, beta, E = self._result(k, fut, cancel)
            state.thetas[s], state.betas[s] = th, beta
            self._subject_progress(progress, done, S, E, stage, it0, total, name)
        if is_cancelled(cancel):
            raise Cancelled()
        return state

    def _joint_stage(self, state, stage, progress, cancel, it0, total, name):
        self._push(state, full=False)
        return super()._joint_stage(state, stage, progress, cancel, it0, total, name)

    # ---- the joint LM's frame work on the shards ------------------------------------------
    def _linearize_frames(self, state, kernel, lay: Layout):
        self._call("linearize", (kernel, lay.model_free, lay.skin_free))
        return None

    def frame_sums(self, lin: Linearization, mu) -> FrameSums:
        lay = lin.layout
        res = self._call("sums", (float(mu),))
        g = block_sum(lay, self.ranges, [r[0] for r in res])
        diag = block_sum(lay, self.ranges, [r[1] for r in res])
        pose = [blk for r in res for blk in r[2]]
        shape = np.zeros((len(self.counts), lay.K, lay.K))
        skin = None
        for (s0, s1), r in zip(self.ranges, res):
            shape[s0:s1] = r[3]
            if r[4] is not None:
                skin = r[4].copy() if skin is None else skin + r[4]
        return FrameSums(g, diag, pose, shape, skin)

    def frames_product(self, lin: Linearization, p) -> np.ndarray:
        parts = block_parts(lin.layout, self.ranges, p)
        return block_sum(lin.layout, self.ranges, self._call("product", [(q,) for q in parts]))

    def frames_u_steps(self, lin: Linearization, x) -> tuple:
        quad, lin_u = 0.0, 0.0
        for q, lu in self._call("u_steps", [(q,) for q in block_parts(lin.layout, self.ranges, x)]):
            quad += q
            lin_u += lu
        return None, quad, lin_u

    def _trial(self, state, x, dus, lin: Linearization) -> TrainState:
        self._call("make_trial", [(q,) for q in block_parts(lin.layout, self.ranges, x)])
        self._pending = self._moved(state, x, lin.layout)
        return self._pending

    def _accept(self, trial: TrainState) -> None:
        self._call("accept", ())
        self._pending = None

    def traffic_summary(self) -> dict:
        """Bytes moved and wall seconds per call kind ({method: {"calls", "sent",
        "received", "seconds"}}) and bytes per PCG iteration (one product round: p's slices
        out, H p's back)."""
        out = {m: {"calls": c, "sent": s, "received": r, "seconds": w}
               for m, (c, s, r, w) in self.traffic.items()}
        c, s, r, _ = self.traffic.get("product", [0, 0, 0, 0.0])
        out["per_pcg_iteration"] = (s + r) / c if c else None
        return out

    def shard_timings(self) -> list:
        """Each shard's {"busy": {method: seconds}, "frames"} (TrainShard.timings)."""
        return self._call("timings", ())
