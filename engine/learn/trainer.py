"""Learning the model from many subjects: docs/method.md sections 3-4 and Algorithm 1.

The lifted energy (9)-(20) over every subject's shape beta_s, every frame's pose theta_sf,
every point's surface coordinate u_sfn and the model Upsilon = (V_k, L_k, alpha) (K basis
meshes and skeletons, and the skin weights), with the ARAP terms (12)-(16) (rotations lifted
and updated exactly, engine.learn.arap), the shape prior (17) per subject, the pose prior (18)
and the skin prior of eq. (9) / docs/method.md 3.1.5.

Skin weights (the paper's last stage frees them): alpha_bm = exp(a_bm) on a fixed support,
the template's nonzero weights (TrainOptions.skin_dilate = 1 adds, for every vertex, the
bones of its one-ring neighbours, started at skin_init and the rows renormalised); outside
the support alpha_bm = 0. The log-parameterisation keeps them positive; the prior
    E_skin = w_skin sum_m (sum_b alpha_bm - 1)^2,  w_skin = l_skin (N_points / M) (1 m)^2
(l_skin = 1 prices a row-sum error of 0.001 like a 1 mm error of that vertex's share of the
points; a row sum off by 0.001 moves a vertex 0.5 mm at 0.5 m from the camera, as the
global translation is inside every A_b) keeps the rows near sum 1. Their Jacobian in the joint LM is
dp_m/da_bm = alpha_bm A_b [v_m(beta); 1] (engine.model.kinematics, wrt "logw"), gathered on the
support, applied matrix-free like the rest of the model block. Two things make the
log-weights well behaved in LM: (i) every dp_m/da_bm is nearly alpha_bm p_m (the row sum
scales the vertex's world position, |p_m| ~ 0.5 m), so their per-vertex normal-equation
blocks are nearly rank one: the preconditioner uses exact per-vertex blocks, and the
damping the curvature left after removing that direction (with a Levenberg floor);
(ii) an accepted exp step changes the row sums at second order, which moves a vertex by
centimetres, so each row is rescaled to the row sum the linear model predicted (a
retraction: the same step to first order). Their damping has its own factor that grows
until no log-weight changes by more than skin_max_step in one step.

Stages with the model fixed decouple into one personalisation per subject (the same
lifted problem; its blocks are independent) and use engine.fit.personalize. Stages with the
model free take joint Levenberg-Marquardt steps: each point's u is eliminated by its 2x2
Schur complement, and the reduced system over (all theta, all beta, V, L) is solved by
preconditioned conjugate gradients, matrix-free (Ceres' ITERATIVE_SCHUR): the Jacobian of
the data and normal residuals w.r.t. the model is applied through its structure, never
formed: d r = G . (C dP), dP_m = R_m sum_k beta_k dV_km + sum_c W_mc (N_pi(c) - N_c)
sum_k beta_k dL_kc + dP/dtheta dtheta + dP/dbeta dbeta, where C are the limit-surface
stencils over the control vertices, G = d r / d(S, S_v, S_w) per point (engine.fit.kernels)
and R_m, W, N from engine.model.kinematics. The preconditioner is block Jacobi (exact per-frame
pose blocks, per-subject shape blocks, a diagonal for V and L, per-vertex blocks for the
log skin weights).

Threads (TrainOptions.threads; 0 = every CPU the process may use): the per-frame loops of
the joint LM (linearisation, gradient and preconditioner setup, the H products inside PCG,
the u solve of a step) and the per-subject loops (energy, discrete update, the model-fixed
stages) run on a thread pool; the compiled kernels (engine.learn.kernels) and most numpy work
release the GIL. Sums over frames are split into `threads` fixed contiguous chunks, each with
its own accumulators, added in chunk order: results are deterministic for a given thread
count, and differ from the serial ones by rounding only (tests/engine/test_train_threads.py).

Algorithm 1 is data (engine.fit.schedules.ALGORITHM_1): LocalOpt(4) with the model fixed (Cauchy), switch to
Geman-McClure, LocalOpt(4) model fixed, LocalOpt(4) with V, L free, LocalOpt(4) with V, L
and the skin weights free. A Stage's free set names the groups that move: "theta",
"beta", "model" (V_k, L_k), "skin" (log skin weights); a stage freeing "model" or "skin"
is a joint LM stage, any other a per-subject personalisation.
"""
from __future__ import annotations

import collections
import os
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace

import numpy as np
import scipy.sparse as sp

from handstudio.engine.core.cancel import Cancelled, is_cancelled
from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.fit.schedules import ALGORITHM_1
from handstudio.engine.core.warmup import once
from handstudio.engine.fit.energy import frame_terms
from handstudio.engine.fit.personalize import MM2, FitOptions, FitState, Personalizer, damped_inverse, make_frames, point_blocks
from handstudio.engine.fit.schedules import Stage
from handstudio.engine.fit.warmup import compile_kernels, tiny_frame, warm_pose
from handstudio.engine.learn.kernels import (frame_adjoint, frame_arrays, frame_forward,
                                             schur_project, stencil_rows)
from handstudio.engine.model.hand_model import HandModel
from handstudio.engine.model.kinematics import pose_jacobians
from handstudio.engine.surface.loop import surface_for

_NONE3 = np.zeros((1, 1, 3))     # placeholders for the kernels' unused arguments
_NONE1 = np.zeros(1)

SKIN_LENGTH2 = 1.0   # (1 m)^2: turns the skin prior's row sums into m^2 (module docstring)
# Levenberg floor of the log-weights' damping, in units of their mean curvature (tuned on
# tests/engine/test_train_skin.py's subject: 1 -> 0.18 mm, 30 -> 0.14 mm train RMSE after
# the same 12 LM iterations)
SKIN_FLOOR = 30.0


MAX_K = 64          # basis meshes: the paper uses up to 5; each adds M x 3 + B x 3 unknowns


@dataclass(frozen=True)
class TrainOptions:
    """Weights and schedule of training (docs/method.md 3-4)."""

    K: int = 3
    fit: FitOptions = FitOptions()
    l_arap: float = 1.0          # (13) + (15): weight per pair, scaled by points / pairs
    l_offset: float = 0.05       # (14) + (16): 1.0 kept the offsets at zero on 2.5D data (docs/evaluation.md)
    schedule: tuple = ALGORITHM_1
    pcg_iterations: int = 20     # 40 -> 20: the same energy after 8 LM steps (1.7239e-3 vs
    #                              1.7202e-3, 3 x 4 x 800 points, K = 5), 25 % less time per step
    pcg_tol: float = 1e-3
    beta_spread: float = 0.1      # initial spread of beta_k, k >= 2 (breaks the saddle)
    seed: int = 0
    l_skin: float = 1.0          # skin prior, eq. (9) / 3.1.5 (see the module docstring)
    skin_dilate: int = 0         # 0: support = the template's nonzero weights; 1: + one ring
    skin_init: float = 1e-3      # starting weight of entries the dilation adds
    skin_max_step: float = 0.5   # largest change of a log skin weight in one LM step
    # worker threads for the per-frame and per-subject loops (0: every CPU this process may
    # use, 1: serial). Not part of the run's identity (repr/compare=False: checkpoints resume
    # across thread counts); results are deterministic for a given count and equal the serial
    # ones to rounding (sums over frames are split into `threads` fixed chunks)
    threads: int = field(default=0, repr=False, compare=False)


@dataclass
class TrainState:
    """All lifted variables. thetas[s] (F_s, D); betas (S, K); faces[s][f], barys[s][f];
    V (K, M, 3), L (K, B, 3); ARAP rotations Rv (M, 3, 3), Rb (B, 3, 3); progress marks;
    weights (M, B) the skin weights (None: the template's)."""

    thetas: list
    betas: np.ndarray
    faces: list
    barys: list
    V: np.ndarray
    L: np.ndarray
    Rv: np.ndarray
    Rb: np.ndarray
    stage: int = 0          # index of the next LocalOpt to run (flattened schedule)
    history: list = field(default_factory=list)
    weights: np.ndarray | None = None

    def copy(self) -> "TrainState":
        return TrainState([t.copy() for t in self.thetas], self.betas.copy(),
                          [[f.copy() for f in fs] for fs in self.faces],
                          [[b.copy() for b in bs] for bs in self.barys],
                          self.V.copy(), self.L.copy(), self.Rv.copy(), self.Rb.copy(),
                          self.stage, list(self.history),
                          None if self.weights is None else self.weights.copy())


def initial_model(template: HandModel, K: int) -> HandModel:
    """V_1, L_1 = the template, the other components zero (docs/method.md 4.4)."""
    M, B = template.n_vertices, template.n_bones
    V = np.zeros((K, M, 3)); V[0] = template.V[0]
    L = np.zeros((K, B, 3)); L[0] = template.L[0]
    return template.with_basis(V, L, meta=dict(template.meta, trained=False))


class Trainer:
    """Algorithm 1 over a dataset: subjects' frames -> a learned HandModel."""

    def __init__(self, template: HandModel, subjects, options: TrainOptions = TrainOptions(),
                 groups=None):
        """subjects: list (S) of lists of engine.data.frame.Frame."""
        from handstudio.engine.learn.arap import arap_operator_for_model

        if not subjects or any(len(f) == 0 for f in subjects):
            raise HandStudioError("training needs at least one frame for every subject")
        self.template = template
        self.opt = options
        self.groups = list(groups) if groups is not None else [""] * len(subjects)
        self.data = [make_frames(fr, options.fit.zeta_camera) for fr in subjects]
        self.surf = surface_for(template.faces, template.n_vertices)
        if not isinstance(options.K, (int, np.integer)) or not 1 <= options.K <= MAX_K:
            raise HandStudioError(f"K must be an integer 1..{MAX_K}, got {options.K!r}")
        self.K = int(options.K)
        self.n_points = sum(d.n_points for d in self.data)
        # ARAP weights per pair, scaled by points / pairs so that l_arap = 1 weighs the
        # regulariser like the data term whatever the numbers of points and vertices
        probe = arap_operator_for_model(template, self.K)
        scale = self.n_points / max(probe.n_pairs, 1)
        self.arap = arap_operator_for_model(template, self.K, w_mean=options.l_arap * scale,
                                            w_offset=options.l_offset * scale)
        D = template.n_dofs
        free = np.ones(D, bool)
        free[list(options.fit.fixed_dofs)] = False
        self.free = free
        self._skin_setup()
        self._pool, self._pool_n = None, 0
        # (products, final relative residual) of the latest PCG solves (diagnostics)
        self.pcg_log = collections.deque(maxlen=4096)
        S1 = self.surf.S1.tocsr()        # the subdivision matrix as int64 CSR arrays
        self._s1 = (S1.indptr.astype(np.int64), S1.indices.astype(np.int64),
                    np.asarray(S1.data, float))
        self._pool_lock = threading.Lock()

    # ---- worker threads (the compiled kernels release the GIL) ---------------------------
    @property
    def n_threads(self) -> int:
        """Worker threads: TrainOptions.threads, or (0) the CPUs this process may use."""
        t = int(self.opt.threads)
        if t <= 0:
            try:
                t = len(os.sched_getaffinity(0))
            except AttributeError:       # pragma: no cover - platforms without affinity
                t = os.cpu_count() or 1
        return max(t, 1)

    def _executor(self):
        """The trainer's thread pool (None when serial), made on first use."""
        T = self.n_threads
        if T == 1:
            return None
        with self._pool_lock:
            if self._pool is None or self._pool_n != T:
                if self._pool is not None:
                    self._pool.shutdown(wait=False)
                self._pool = ThreadPoolExecutor(T, thread_name_prefix="handstudio-train")
                self._pool_n = T
                import weakref
                weakref.finalize(self, self._pool.shutdown, wait=False)
            return self._pool

    def _pmap(self, fn, items) -> list:
        """[fn(x) for x in items] on the worker threads, results in order (independent
        items: the same results for any thread count)."""
        items = list(items)
        ex = self._executor()
        if ex is None or len(items) < 2:
            return [fn(x) for x in items]
        return list(ex.map(fn, items))

    def _chunks(self, n: int) -> list:
        """Fixed split of range(n) into min(threads, n) contiguous (lo, hi) chunks."""
        T = max(min(self.n_threads, n), 1)
        return [(n * c // T, n * (c + 1) // T) for c in range(T)]

    def _pchunks(self, fn, n: int) -> list:
        """[fn(c, lo, hi) for the fixed chunks of range(n)]: chunk 0 on this thread, the
        others on the pool. Callers sum the chunks' partial results in chunk order, so a
        given thread count always gives the same rounding."""
        chunks = self._chunks(n)
        ex = self._executor() if len(chunks) > 1 else None
        if ex is None:
            return [fn(c, lo, hi) for c, (lo, hi) in enumerate(chunks)]
        futs = [ex.submit(fn, c, lo, hi) for c, (lo, hi) in enumerate(chunks) if c > 0]
        first = fn(0, *chunks[0])
        return [first] + [f.result() for f in futs]

    # ---- skin weights: support, start, prior --------------------------------------------
    def _skin_setup(self) -> None:
        """Support (sup_m, sup_b) of the learnable weights (sorted by vertex), their start
        w0 (M, B), the (M, n_w) row-sum indicator and the prior's weight."""
        w = np.asarray(self.template.weights, float)
        M, B = w.shape
        mask = w > 0
        if self.opt.skin_dilate not in (0, 1):
            raise HandStudioError(f"skin_dilate must be 0 or 1, got {self.opt.skin_dilate}")
        w0 = w.copy()
        if self.opt.skin_dilate:
            e = self.arap.edges
            grown = mask.copy()
            np.logical_or.at(grown, e[:, 0], mask[e[:, 1]])
            np.logical_or.at(grown, e[:, 1], mask[e[:, 0]])
            w0[grown & ~mask] = self.opt.skin_init
            w0 /= w0.sum(axis=1, keepdims=True)
            mask = grown
        self.sup_m, self.sup_b = np.nonzero(mask)            # row-major: sorted by vertex
        self.n_w = len(self.sup_m)
        self.w0 = w0
        self.skin_rows = sp.csr_matrix((np.ones(self.n_w), (self.sup_m, np.arange(self.n_w))),
                                       shape=(M, self.n_w))
        self.w_skin = self.opt.l_skin * self.n_points / M * SKIN_LENGTH2
        # slot of each support entry within its vertex's row (for per-vertex blocks)
        start = np.searchsorted(self.sup_m, np.arange(M))
        self.skin_slot = np.arange(self.n_w) - start[self.sup_m]
        self.skin_nb = int(self.skin_slot.max()) + 1 if self.n_w else 0

    def weights_of(self, state: TrainState) -> np.ndarray:
        """The state's skin weights (M, B) (the starting ones when it has none)."""
        return self.w0 if state.weights is None else state.weights

    def skin_energy(self, state: TrainState) -> float:
        """w_skin sum_m (sum_b alpha_bm - 1)^2, the skin prior (docs/method.md 3.1.5)."""
        return float(self.w_skin * np.sum((self.weights_of(state).sum(axis=1) - 1.0) ** 2))

    # ---- model and energy -------------------------------------------------------------
    def model_of(self, state: TrainState) -> HandModel:
        return self.template.with_basis(state.V, state.L, weights=self.weights_of(state))

    def arap_energy(self, state: TrainState) -> float:
        from handstudio.engine.learn.arap import arap_energy
        return float(arap_energy(self.arap, state.V, state.L, state.Rv, state.Rb))

    def energy(self, state: TrainState, kernel: str) -> tuple:
        """(total, terms dict, per-subject per-frame distances)."""
        model = self.model_of(state)
        pz = Personalizer(model, self.opt.fit)
        total, terms, dists = 0.0, {"data": 0.0, "shape": 0.0, "pose": 0.0}, []

        def one(s):
            st = FitState(state.thetas[s], state.betas[s], state.faces[s], state.barys[s])
            return pz.energy(st, self.data[s], kernel)

        for E, t, ds in self._pmap(one, range(len(self.data))):    # summed in subject order
            for k in terms:
                terms[k] += t[k]
            dists.append(ds)
        terms["arap"] = self.arap_energy(state)
        terms["skin"] = self.skin_energy(state)
        total = sum(terms.values())
        return total, terms, dists

    # ---- initialisation (docs/method.md 4.4) ----------------------------------------------------
    def initial_state(self, init="auto", thetas=None) -> TrainState:
        """Poses by `init` ("auto": engine.fit.auto_init.search_initial_pose per frame; "rigid":
        the faster rigid search with an open hand; or a list of (F_s, D) arrays), beta_1 = 1,
        other betas 0, V_1/L_1 = template, ARAP rotations identity, U by a discrete update."""
        from handstudio.engine.fit.auto_init import auto_initialize, search_initial_pose

        if thetas is None and not isinstance(init, str):
            thetas = init
        model = initial_model(self.template, self.K)
        S = len(self.data)
        th_all = []
        for s, d in enumerate(self.data):
            if thetas is not None:
                th = np.array(thetas[s], float)
            else:
                th = []
                for f in range(len(d.points)):
                    from handstudio.engine.data.frame import Frame
                    fr = Frame(d.points[f], d.normals[f])
                    if init == "rigid":
                        th.append(auto_initialize(model, d.points[f], d.normals[f],
                                                  has_camera=d.has_camera[f]).theta)
                    else:
                        th.append(search_initial_pose(model, fr, options=self.opt.fit)[0])
                th = np.array(th)
            th_all.append(th)
        # beta_1 = 1 (rough size: the fit frees it), beta_k = 0 for k >= 2 (docs/method.md 4.4),
        # except for a small seeded spread: with V_k = 0 and every beta_k = 0 the bilinear
        # term beta_k V_k sits on a saddle where both gradients vanish, and LM never leaves it
        rng = np.random.default_rng(self.opt.seed)
        betas = np.zeros((S, self.K)); betas[:, 0] = 1.0
        if self.K > 1:
            betas[:, 1:] = rng.normal(scale=self.opt.beta_spread, size=(S, self.K - 1))
        M, B = self.template.n_vertices, self.template.n_bones
        state = TrainState(th_all, betas, [[None] * len(d.points) for d in self.data],
                           [[None] * len(d.points) for d in self.data], model.V.copy(),
                           model.L.copy(), np.tile(np.eye(3), (M, 1, 1)),
                           np.tile(np.eye(3), (B, 1, 1)), weights=self.w0.copy())
        self._discrete(state, "cauchy", only_samples=True)
        return state

    def _discrete(self, state: TrainState, kernel: str, only_samples=False) -> int:
        pz = Personalizer(self.model_of(state), self.opt.fit)

        def one(s):
            st = FitState(state.thetas[s], state.betas[s], state.faces[s], state.barys[s])
            n = pz.discrete_update(st, self.data[s], kernel, only_samples=only_samples)
            return n, st.faces, st.barys

        changed = 0
        for s, (n, faces, barys) in enumerate(self._pmap(one, range(len(self.data)))):
            changed += n
            state.faces[s], state.barys[s] = faces, barys
        return changed

    # ---- the schedule -----------------------------------------------------------------
    def run(self, state: TrainState, progress=None, cancel=None, checkpoint=None) -> TrainState:
        """Run the remaining LocalOpts of the schedule from state.stage on.

        checkpoint(state) is called after every LocalOpt (save it to resume later).
        """
        if self.n_threads > 1:
            compile_training_kernels()   # first calls in this thread, not the pool's
        flat = [(si, st) for si, st in enumerate(self.opt.schedule) for _ in range(st.repeats)]
        total = sum(st.iterations for _, st in flat)
        done_iters = sum(st.iterations for _, st in flat[:state.stage])
        while state.stage < len(flat):
            if is_cancelled(cancel):
                raise Cancelled()
            si, stage = flat[state.stage]
            joint = "model" in stage.free or "skin" in stage.free
            what = {(True, True): "model and skin weights free", (True, False): "model free",
                    (False, True): "skin weights free"}.get(
                ("model" in stage.free, "skin" in stage.free), "model fixed")
            name = f"stage {si + 1}/{len(self.opt.schedule)} ({stage.kernel}, {what})"
            if joint:
                if "model" in stage.free and self.K > 1 and not np.any(state.V[1:]):
                    # still at the saddle beta_k V_k = 0 (the model-fixed stages' shape prior
                    # drove every beta_k, k >= 2, to 0): spread them again before learning
                    rng = np.random.default_rng(self.opt.seed + 1)
                    state.betas[:, 1:] = rng.normal(scale=self.opt.beta_spread,
                                                    size=state.betas[:, 1:].shape)
                state = self._joint_stage(state, stage, progress, cancel, done_iters, total, name)
            else:
                state = self._subject_stage(state, stage, progress, cancel, done_iters, total, name)
            self._discrete(state, stage.kernel)
            E, terms, _ = self.energy(state, stage.kernel)
            state.history.append({"stage": state.stage, "name": name, "energy": E,
                                  "terms": terms})
            done_iters += stage.iterations
            state.stage += 1
            if checkpoint is not None:
                checkpoint(state)
        return state

    def _subject_stage(self, state, stage, progress, cancel, it0, total, name):
        """NonLinear(N) with the model fixed: one personalisation per subject."""
        model = self.model_of(state)

        def one(s):
            # one Personalizer per subject: its LM keeps per-solve state on the instance
            pz = Personalizer(model, self.opt.fit)
            st = FitState(state.thetas[s], state.betas[s], state.faces[s], state.barys[s])
            st, E, _, _ = pz.nonlinear(st, self.data[s], stage, it0, [], None, cancel, total,
                                       name)
            return st, E

        ex = self._executor()
        S = len(self.data)
        futs = [ex.submit(one, s) for s in range(S)] if ex is not None and S > 1 else None
        for s in range(S):
            st, E = futs[s].result() if futs is not None else one(s)   # progress in order
            state.thetas[s], state.betas[s] = st.thetas, st.beta
            state.faces[s], state.barys[s] = st.faces, st.barys
            if progress is not None:
                step = it0 + int(round((s + 1) / len(self.data) * stage.iterations))
                progress(step, total, {"stage": f"{name} subject {s + 1}/{len(self.data)}",
                                       "subject": s, "energy": E})
        return state

    # ---- joint LM over everything (model and/or skin weights free) ----------------------
    def _layout(self, model: bool = True, skin: bool = False):
        """Offsets of the reduced variables: all theta (free DOFs), all beta, then V, L when
        the model is free, then the log skin weights on the support when they are free."""
        Df, K = int(self.free.sum()), self.K
        M, B = self.template.n_vertices, self.template.n_bones
        offs, at = [], 0
        for d in self.data:
            offs.append(at)
            at += Df * len(d.points)
        nth = at
        nb = len(self.data) * K
        nV, nL = (K * M * 3, K * B * 3) if model else (0, 0)
        nw = self.n_w if skin else 0
        o_model = nth + nb
        return dict(Df=Df, K=K, M=M, B=B, th_off=offs, nth=nth, nb=nb, nV=nV, nL=nL, nw=nw,
                    o_model=o_model, o_w=o_model + nV + nL, n=o_model + nV + nL + nw)

    def _linearize(self, state, kernel, lay=None):
        """Every frame's linearisation (a list of frame dicts, in (subject, frame) order; on
        the worker threads) and the layout."""
        lay = self._layout() if lay is None else lay
        model = self.model_of(state)
        wrt = ("theta", "beta") + (("L",) if lay["nV"] else ()) + (("logw",) if lay["nw"] else ())
        items = [(s, f) for s, d in enumerate(self.data) for f in range(len(d.points))]
        frames = self._pmap(lambda sf: self._linearize_frame(state, model, kernel, lay, wrt,
                                                              *sf), items)
        return frames, lay

    def _linearize_frame(self, state, model, kernel, lay, wrt, s, f) -> dict:
        """One frame's residuals, Jacobian pieces and kernel arguments (see _solve)."""
        d = self.data[s]
        beta = state.betas[s]
        jac = pose_jacobians(model, state.thetas[s][f], beta, wrt=wrt)
        dPx = np.concatenate([jac.dP_dtheta[:, :, self.free], jac.dP_dbeta], axis=2)
        tw = replace(self.opt.fit.terms, kernel=kernel,
                     zeta=self.opt.fit.zeta_camera if d.has_camera[f] else 1.0)
        t = frame_terms(self.surf, jac.P, state.faces[s][f], state.barys[s][f],
                        d.points[f], d.normals[f], d.rays[f], tw, dP_dx=dPx,
                        use_normals=self.opt.fit.use_normals, want_local=True)
        N, R = t.r.shape
        stc = self.surf.stencils(state.faces[s][f], state.barys[s][f])
        # C9 (3N, M): row 3 n + t is point n's stencil for S (t = 0), dS/dv, dS/dw over
        # the level-0 control vertices (as LoopSurface.stencil_matrix, in one product)
        # (compiled: engine.learn.kernels.stencil_rows; _stencil_matrix_numpy is the reference)
        ptr, cols, vals = stencil_rows(stc.idx, np.ascontiguousarray(stc.w),
                                       np.ascontiguousarray(stc.dw), *self._s1,
                                       self.template.n_vertices)
        C9 = sp.csr_matrix((vals, cols, ptr), shape=(3 * N, self.template.n_vertices))
        # dp_m/da_i for the support entries i = (m_i, b_i): (n_w, 3)
        Xw = jac.dP_dlogw[self.sup_m, self.sup_b] if lay["nw"] else None
        W = sp.csr_matrix(jac.dP_dL_w) if lay["nV"] else None
        fr = dict(s=s, f=f, beta=beta, r=t.r, Ju=t.Ju,
                  G9=np.ascontiguousarray(t.G.reshape(N, R, 9)),
                  Jx2=np.ascontiguousarray(t.Jx.reshape(N * R, -1)),
                  C9=C9, blend=jac.blend, W=W, Rd=jac.dP_dL_R, Xw=Xw,
                  blocks=point_blocks(t.Ju, t.Jx, t.r),
                  th_slice=slice(lay["th_off"][s] + f * lay["Df"],
                                 lay["th_off"][s] + (f + 1) * lay["Df"]),
                  b_slice=slice(lay["nth"] + s * lay["K"],
                                lay["nth"] + (s + 1) * lay["K"]))
        fr["k"] = frame_arrays(fr)
        fr["Ju"] = np.ascontiguousarray(t.Ju)
        return fr

    def _stencil_matrix_numpy(self, stc):
        """C9 (3N, M) by scipy.sparse (the reference of stencil_rows): W1 @ S1."""
        N, width = stc.idx.shape
        vals = np.stack([stc.w, stc.dw[:, :, 0], stc.dw[:, :, 1]], axis=1)  # (N, 3, S)
        W1 = sp.csr_matrix((vals.ravel(), np.repeat(stc.idx, 3, axis=0).ravel(),
                            np.arange(0, 3 * N * width + 1, width)),
                           shape=(3 * N, self.surf.S1.shape[0]))
        return (W1 @ self.surf.S1).tocsr()

    def _fwd(self, fr, pV, pL, px, pw=None):
        """J_x p for one frame's residuals (N, R); pV, pL (K, M/B, 3) or None (model fixed),
        px (Df + K,) pose and shape, pw (n_w,) log skin weights or None (compiled kernel,
        engine.learn.kernels.frame_forward; `_fwd_numpy` is the array-code reference)."""
        N, R = fr["r"].shape
        y = np.empty((N, R))
        frame_forward(np.ascontiguousarray(px, float), _NONE3 if pV is None else pV,
                      _NONE3 if pL is None else pL, _NONE1 if pw is None else pw, fr["beta"],
                      *fr["k"], self.sup_m, pV is not None, pw is not None,
                      np.empty((fr["blend"].shape[0], 3)), y)
        return y

    def _adj_into(self, fr, z, gV, gL, gw, model, skin):
        """Accumulate the model/skin part of J_x^T z into gV, gL, gw (arrays, written in
        place; placeholders when not free) and return the pose/shape part gx (X,)."""
        gx = np.zeros(fr["Jx2"].shape[1])
        frame_adjoint(z, fr["beta"], *fr["k"], self.sup_m, model, skin,
                      np.empty((fr["blend"].shape[0], 3)), gx, gV, gL, gw)
        return gx

    def _fwd_numpy(self, fr, pV, pL, px, pw=None):
        """Array-code version of `_fwd` (the kernel's reference)."""
        N, R = fr["r"].shape
        y = (fr["Jx2"] @ px).reshape(N, R)          # pose and shape: frame_terms' own J_x
        if pV is None and pw is None:
            return y
        dP = np.zeros((fr["blend"].shape[0], 3))
        if pV is not None:
            beta = fr["beta"]
            dV = np.tensordot(beta, pV, axes=1)                       # (M, 3)
            dL = np.tensordot(beta, pL, axes=1)                       # (B, 3)
            dP += np.matmul(fr["blend"], dV[:, :, None])[:, :, 0]
            dP += fr["W"] @ np.matmul(fr["Rd"], dL[:, :, None])[:, :, 0]
        if pw is not None:
            # dP_m += sum_{i: m_i = m} alpha_i A_{b_i} [v_m; 1] pw_i
            dP += self.skin_rows @ (fr["Xw"] * pw[:, None])
        S9 = (fr["C9"] @ dP).reshape(N, 9, 1)       # [n, 3 t + j]: S, S_v, S_w moved
        return y + np.matmul(fr["G9"], S9)[:, :, 0]

    def _adj_all(self, fr, z, model=True, skin=False):
        """J_x^T z for one frame -> (gV (K, M, 3) | None, gL (K, B, 3) | None, gx (X,),
        gw (n_w,) | None) (compiled kernel; `_adj_numpy` is the array-code reference)."""
        K, M, B = len(fr["beta"]), fr["blend"].shape[0], self.template.n_bones
        gV = np.zeros((K, M, 3)) if model else _NONE3
        gL = np.zeros((K, B, 3)) if model else _NONE3
        gw = np.zeros(self.n_w) if skin else _NONE1
        gx = self._adj_into(fr, np.ascontiguousarray(z, float), gV, gL, gw, model, skin)
        return (gV if model else None), (gL if model else None), gx, (gw if skin else None)

    def _adj_numpy(self, fr, z, model=True, skin=False):
        """Array-code version of `_adj_all` (the kernel's reference)."""
        N = z.shape[0]
        gx = fr["Jx2"].T @ z.ravel()
        gV = gL = gw = None
        if not (model or skin):
            return gV, gL, gx, gw
        S9a = np.matmul(z[:, None, :], fr["G9"])[:, 0, :]           # (N, 9)
        dPa = fr["C9"].T @ S9a.reshape(3 * N, 3)                    # (M, 3)
        if model:
            gVm = np.matmul(dPa[:, None, :], fr["blend"])[:, 0, :]
            gLc = np.matmul((fr["W"].T @ dPa)[:, None, :], fr["Rd"])[:, 0, :]
            beta = fr["beta"]
            gV, gL = beta[:, None, None] * gVm[None], beta[:, None, None] * gLc[None]
        if skin:
            gw = np.einsum("ij,ij->i", fr["Xw"], dPa[self.sup_m])
        return gV, gL, gx, gw

    def _adj(self, fr, z):
        """J_x^T z for one frame -> (gV (K, M, 3), gL (K, B, 3), gx (X,)) (model part)."""
        gV, gL, gx, _ = self._adj_all(fr, z, model=True, skin=False)
        return gV, gL, gx

    def _split(self, p, lay):
        """p -> (pV (K, M, 3) | None, pL (K, B, 3) | None, pw (n_w,) | None)."""
        K, M, B = lay["K"], lay["M"], lay["B"]
        o = lay["o_model"]
        pV = p[o:o + lay["nV"]].reshape(K, M, 3) if lay["nV"] else None
        pL = p[o + lay["nV"]:lay["o_w"]].reshape(K, B, 3) if lay["nV"] else None
        pw = p[lay["o_w"]:lay["o_w"] + lay["nw"]] if lay["nw"] else None
        return pV, pL, pw

    def _frame_px(self, fr, p):
        return np.concatenate([p[fr["th_slice"]], p[fr["b_slice"]]])

    def _add_frame(self, out, fr, lay, gV, gL, gx, gw):
        """Scatter one frame's J^T z pieces into the reduced vector `out`."""
        Df, o = lay["Df"], lay["o_model"]
        out[fr["th_slice"]] += gx[:Df]
        out[fr["b_slice"]] += gx[Df:]
        if gV is not None:
            out[o:o + lay["nV"]] += gV.ravel()
            out[o + lay["nV"]:lay["o_w"]] += gL.ravel()
        if gw is not None:
            out[lay["o_w"]:] += gw

    def _skin_jacobian(self, state):
        """Skin prior as residuals rs (M,) = sqrt(w_skin) (sum_b alpha_bm - 1) and their
        Jacobian w.r.t. the support's log-weights, Js (M, n_w) CSR (d alpha / d a = alpha)."""
        sw = np.sqrt(self.w_skin)
        alpha = self.weights_of(state)[self.sup_m, self.sup_b]
        rs = sw * (self.skin_rows @ alpha - 1.0)
        Js = self.skin_rows.multiply(sw * alpha[None, :]).tocsr()
        return rs, Js

    def shape_weights(self) -> np.ndarray:
        """(S K,) the shape prior's weight per beta entry, subject by subject: l_shape' =
        l_shape x (that subject's points) / mm^2, as Personalizer.energy weighs E_shape (17),
        so the joint LM's model of the prior is the prior the energy evaluates."""
        return np.repeat([self.opt.fit.l_shape * max(d.n_points, 1) * MM2 for d in self.data],
                         self.K)

    def _joint_stage(self, state, stage, progress, cancel, it0, total, name):
        """NonLinear(N) over everything: LM, u by Schur, PCG on the reduced system."""
        from handstudio.engine.learn.arap import arap_residual_jacobian, arap_rotations

        model_free, skin_free = "model" in stage.free, "skin" in stage.free
        lay0 = self._layout(model=model_free, skin=skin_free)
        E, terms, _ = self.energy(state, stage.kernel)
        mu, nu = self.opt.fit.mu0, 2.0
        it = 0
        lin = None
        ls = self.shape_weights()
        skin_damp = [1.0]
        while it < stage.iterations:
            if is_cancelled(cancel):
                raise Cancelled()
            if lin is None:
                frames = None        # the previous linearisation goes before the next is built
                frames, lay = self._linearize(state, stage.kernel, lay0)
                ra, A = (arap_residual_jacobian(self.arap, state.V, state.L, state.Rv, state.Rb)
                         if model_free else (None, None))
                rs, Js = self._skin_jacobian(state) if skin_free else (None, None)
                lin = (frames, lay, ra, A, rs, Js)
            frames, lay, ra, A, rs, Js = lin
            step = self._solve(state, frames, lay, ra, A, mu, ls, rs, Js, skin_damp)
            if step is None:
                mu *= nu; nu *= 2
                it += 1
                continue
            delta, dus, pred = step
            trial = self._apply(state, delta, dus, frames, lay)
            Et, tterms, _ = self.energy(trial, stage.kernel)
            it += 1
            if np.isfinite(Et) and Et < E:
                gain = (E - Et) / max(pred, 1e-300)
                rel = (E - Et) / max(E, 1e-300)
                state, E, terms = trial, Et, tterms
                if model_free:
                    # exact ARAP rotations for the new V_1, L_1 (never increases E_arap; the
                    # other terms do not depend on them)
                    state.Rv, state.Rb = arap_rotations(self.arap, state.V[0], state.L[0])
                    terms = dict(terms, arap=self.arap_energy(state))
                    E = sum(terms.values())
                lin = None
                mu = max(mu * max(1 / 3, 1 - (2 * min(gain, 1.0) - 1) ** 3), 1e-9)
                nu = 2.0
                if progress is not None:
                    progress(it0 + it, total, {"stage": name, "iteration": it0 + it,
                                               "energy": E, "terms": dict(terms)})
                if rel < self.opt.fit.tol:
                    break
            else:
                mu *= nu; nu *= 2
                if mu > 1e8:
                    break
        return state

    def _solve(self, state, frames, lay, ra, A, mu, ls, rs=None, Js=None, skin_damp=None,
               system=None):
        """Damped reduced system by PCG -> (delta (n,), u steps per frame, predicted decrease).

        ls: (S K,) the shape prior's weights (shape_weights);
        ra, A: the ARAP residuals and their (constant) Jacobian w.r.t. [V, L] (model free);
        rs, Js: the skin prior's residuals and Jacobian w.r.t. the log-weights (skin free);
        skin_damp: a one-element list, the log-weights' extra damping factor (adapted here
        and kept by the caller across iterations); system: a dict that receives the reduced
        gradient "g" and the undamped product "H" (a function), for tests."""
        skin_damp = [1.0] if skin_damp is None else skin_damp
        n = lay["n"]
        Df, K = lay["Df"], lay["K"]
        o_model, o_w = lay["o_model"], lay["o_w"]
        model, skin = lay["nV"] > 0, lay["nw"] > 0
        lp_unit = self.opt.fit.l_pose * MM2
        # u elimination per frame: damped inverse of the 2x2 blocks
        nF = len(frames)
        invs = [None] * nF
        g = np.zeros(n)
        diag = np.zeros(n)
        pre_th_l = [None] * nF
        pre_b = np.zeros((len(self.data), K, K))
        if skin:
            wts = self.weights_of(state)
            alpha_w = wts[self.sup_m, self.sup_b]
            rsum = wts.sum(axis=1)
            pre_w = np.zeros((lay["M"], self.skin_nb, self.skin_nb))

        def setup(c, lo, hi):
            """Frames lo..hi-1: u inverses, gradient, Schur blocks, diagonal; chunk 0 adds
            into g, diag, pre_b, pre_w, the others into their own arrays (summed after)."""
            if c == 0:
                gc, dc, pbc, pwc = g, diag, pre_b, (pre_w if skin else None)
            else:
                gc, dc, pbc = np.zeros(n), np.zeros(n), np.zeros_like(pre_b)
                pwc = np.zeros_like(pre_w) if skin else None
            gV = gc[o_model:o_model + lay["nV"]].reshape(K, lay["M"], 3) if model else _NONE3
            gL = gc[o_model + lay["nV"]:o_w].reshape(K, lay["B"], 3) if model else _NONE3
            gw = gc[o_w:] if skin else _NONE1
            for i in range(lo, hi):
                fr = frames[i]
                inv, _, _, _ = damped_inverse(fr["blocks"]["Huu"], mu)
                inv = np.ascontiguousarray(inv)
                invs[i] = inv
                z = np.ascontiguousarray(self._proj(fr, fr["r"], inv))
                gx = self._adj_into(fr, z, gV, gL, gw, model, skin)
                gc[fr["th_slice"]] += gx[:Df]
                gc[fr["b_slice"]] += gx[Df:]
                # exact per-frame pose/shape Schur blocks for the preconditioner and damping
                blk = fr["blocks"]
                Hux = blk["Hux"]
                t0 = inv[0][:, None] * Hux[:, 0] + inv[1][:, None] * Hux[:, 1]
                t1 = inv[1][:, None] * Hux[:, 0] + inv[2][:, None] * Hux[:, 1]
                S = blk["Hxx"] - Hux[:, 0].T @ t0 - Hux[:, 1].T @ t1
                pre_th_l[i] = S[:Df, :Df]
                pbc[fr["s"]] += S[Df:, Df:]
                dc[fr["th_slice"]] += np.diag(S)[:Df]
                dc[fr["b_slice"]] += np.diag(S)[Df:]
                # model diagonal estimate: sum_t sum_n C_t[n, m]^2 |G[n, :, t, :]|^2 / 3 per
                # vertex coordinate, times |dp_m / d(variable)|^2
                N = fr["r"].shape[0]
                gn = (fr["G9"].reshape(N, -1, 3, 3) ** 2).sum(axis=(1, 3)) / 3.0   # (N, 3)
                C9 = fr["C9"]
                dm = sp.csr_matrix((C9.data ** 2, C9.indices, C9.indptr), shape=C9.shape).T @ gn.ravel()
                if model:
                    beta = fr["beta"]
                    dV = (beta[:, None] ** 2) * dm[None]                      # (K, M)
                    dc[o_model:o_model + lay["nV"]] += np.repeat(dV.ravel(), 3)
                    W = fr["W"]
                    dLc = sp.csr_matrix((W.data ** 2, W.indices, W.indptr), shape=W.shape).T @ dm
                    dc[o_model + lay["nV"]:o_w] += np.repeat(
                        ((beta[:, None] ** 2) * dLc[None]).ravel(), 3)
                if skin:
                    # per-vertex blocks dm_m X_m X_m^T of the log-weights (X_m: the rows of Xw of
                    # vertex m): nearly rank one, since every dp_m/da_bm ~ alpha_bm p_m (the row-sum
                    # direction moves the vertex along its world position); the damping uses the
                    # curvature left after removing that direction (redistribution within the row)
                    Xp = np.zeros((lay["M"], self.skin_nb, 3))
                    Xp[self.sup_m, self.skin_slot] = fr["Xw"]
                    pwc += dm[:, None, None] * np.einsum("mid,mjd->mij", Xp, Xp)
                    Xc = fr["Xw"] - (alpha_w / rsum[self.sup_m])[:, None] * Xp.sum(axis=1)[self.sup_m]
                    dc[o_w:] += dm[self.sup_m] * np.einsum("ij,ij->i", Xc, Xc)
            return gc, dc, pbc, pwc

        for gc, dc, pbc, pwc in self._pchunks(setup, nF)[1:]:
            g += gc
            diag += dc
            pre_b += pbc
            if skin:
                pre_w += pwc
        pre_th = {fr["th_slice"].start: pre_th_l[i] for i, fr in enumerate(frames)}
        if model:
            # ARAP (linear in the model given the rotations): r = A x - c
            g[o_model:o_w] += A.T @ ra
            diag[o_model:o_w] += np.asarray(A.multiply(A).sum(axis=0)).ravel()
        if skin:
            g[o_w:] += Js.T @ rs
            ap = np.zeros((lay["M"], self.skin_nb))
            ap[self.sup_m, self.skin_slot] = np.sqrt(self.w_skin) * alpha_w
            pre_w += ap[:, :, None] * ap[:, None, :]                  # the prior's J^T J
        # priors: shape per subject, pose barrier per frame
        res = state.betas.copy(); res[:, 0] -= 1.0
        g[lay["nth"]:lay["nth"] + lay["nb"]] += ls * res.ravel()
        diag[lay["nth"]:lay["nth"] + lay["nb"]] += ls
        lo = np.where(self.template.dof_bone >= 0, self.template.theta_min, -np.inf)
        hi = np.where(self.template.dof_bone >= 0, self.template.theta_max, np.inf)
        pose_J = np.zeros(lay["nth"])
        for s, d in enumerate(self.data):
            for f in range(len(d.points)):
                th = state.thetas[s][f]
                viol = np.where(th < lo, th - lo, 0.0) + np.where(th > hi, th - hi, 0.0)
                viol = viol[self.free]
                w = np.sqrt(lp_unit * len(d.points[f]))
                Jp = 2 * w * viol
                sl = slice(lay["th_off"][s] + f * Df, lay["th_off"][s] + (f + 1) * Df)
                pose_J[sl] = Jp
                g[sl] += Jp * w * viol ** 2
        diag[:lay["nth"]] += pose_J ** 2
        floor = 1e-4 * max(diag[:o_w].max(), 1e-30)
        damp = mu * np.maximum(diag, floor) + 1e-12
        if skin:
            dw = diag[o_w:]
            damp[o_w:] = mu * np.maximum(dw, SKIN_FLOOR * max(dw.mean(), 1e-30)) + 1e-12

        def H(p):
            out = np.zeros(n)
            pV, pL, pw = self._split(p, lay)

            def part(c, lo, hi):
                # frames lo..hi-1; chunk 0 accumulates into `out`, the others into their own
                # vectors, added in chunk order below (fixed rounding for a thread count).
                # The model and skin parts of J^T z go straight into views of the vector
                o = out if c == 0 else np.zeros(n)
                gV = o[o_model:o_model + lay["nV"]].reshape(K, lay["M"], 3) if model else _NONE3
                gL = o[o_model + lay["nV"]:o_w].reshape(K, lay["B"], 3) if model else _NONE3
                gw = o[o_w:] if skin else _NONE1
                for i in range(lo, hi):
                    fr = frames[i]
                    y = self._fwd(fr, pV, pL, self._frame_px(fr, p), pw)
                    schur_project(y, fr["Ju"], invs[i])
                    gx = self._adj_into(fr, y, gV, gL, gw, model, skin)
                    o[fr["th_slice"]] += gx[:Df]
                    o[fr["b_slice"]] += gx[Df:]
                return o

            for o in self._pchunks(part, nF)[1:]:
                out += o
            if model:
                out[o_model:o_w] += A.T @ (A @ p[o_model:o_w])
            if skin:
                out[o_w:] += Js.T @ (Js @ p[o_w:])
            out[lay["nth"]:lay["nth"] + lay["nb"]] += ls * p[lay["nth"]:lay["nth"] + lay["nb"]]
            out[:lay["nth"]] += pose_J ** 2 * p[:lay["nth"]]
            return out

        if system is not None:
            system.update(g=g, H=H, diag=diag)

        def pcg(damp):
            """The damped reduced system by PCG with a block-Jacobi preconditioner: exact
            per-frame pose blocks, per-subject shape blocks, the model's diagonal, per-vertex
            blocks of the log skin weights. Returns x (n,) or None."""
            pre_inv_th = {k: np.linalg.inv(v + np.diag(damp[k:k + Df]) + 1e-12 * np.eye(Df))
                          for k, v in pre_th.items()}
            pre_inv_b = [np.linalg.inv(pre_b[s] + np.diag(ls[s * K:(s + 1) * K])
                                       + np.diag(damp[lay["nth"] + s * K:lay["nth"] + (s + 1) * K]))
                         for s in range(len(self.data))]
            dmod = diag[o_model:o_w] + damp[o_model:o_w]
            if skin:
                dpad = np.ones((lay["M"], self.skin_nb))       # padding slots: identity
                dpad[self.sup_m, self.skin_slot] = damp[o_w:]
                pw_blk = pre_w.copy()
                pw_blk[:, np.arange(self.skin_nb), np.arange(self.skin_nb)] += dpad
                pre_inv_w = np.linalg.inv(pw_blk)

            def Minv(v):
                out = np.empty_like(v)
                for k, Pi in pre_inv_th.items():
                    out[k:k + Df] = Pi @ v[k:k + Df]
                for s, Pi in enumerate(pre_inv_b):
                    sl = slice(lay["nth"] + s * K, lay["nth"] + (s + 1) * K)
                    out[sl] = Pi @ v[sl]
                out[o_model:o_w] = v[o_model:o_w] / np.maximum(dmod, 1e-30)
                if skin:
                    vp = np.zeros((lay["M"], self.skin_nb))
                    vp[self.sup_m, self.skin_slot] = v[o_w:]
                    out[o_w:] = np.einsum("mij,mj->mi", pre_inv_w, vp)[self.sup_m, self.skin_slot]
                return out

            def Hd(p):
                return H(p) + damp * p

            x = np.zeros(n)
            rvec = -g - Hd(x)
            zvec = Minv(rvec)
            pvec = zvec.copy()
            rz = rvec @ zvec
            r0 = np.sqrt(rvec @ rvec)
            if not np.isfinite(r0):
                return None
            used = 0
            for _ in range(self.opt.pcg_iterations):
                Ap = Hd(pvec)
                used += 1
                denom = pvec @ Ap
                if denom <= 0 or not np.isfinite(denom):
                    break
                alpha = rz / denom
                x += alpha * pvec
                rvec -= alpha * Ap
                if np.sqrt(rvec @ rvec) < self.opt.pcg_tol * r0:
                    break
                zvec = Minv(rvec)
                rz_new = rvec @ zvec
                pvec = zvec + (rz_new / rz) * pvec
                rz = rz_new
            self.pcg_log.append((used, float(np.sqrt(rvec @ rvec) / r0) if r0 > 0 else 0.0))
            return x if np.all(np.isfinite(x)) else None

        cap = self.opt.skin_max_step
        if skin:
            # the log-weights have their own damping multiplier (a trust region of radius
            # skin_max_step per entry): directions the data barely see (bones that hardly
            # move relative to each other at a vertex) would take steps that the linear model
            # of exp() cannot follow. Grow it until the step fits, shrink it when far inside.
            base_w = damp[o_w:].copy()
            for _ in range(4):
                damp[o_w:] = base_w * skin_damp[0]
                x = pcg(damp)
                if x is None:
                    return None
                big = float(np.abs(x[o_w:]).max())
                if big <= cap:
                    if big < 0.25 * cap:
                        skin_damp[0] = max(skin_damp[0] / 2.0, 1.0)
                    break
                skin_damp[0] *= min((big / cap) ** 2, 1e3)
            if big > cap:
                x *= cap / big          # shortening the whole step lowers the convex model
        else:
            x = pcg(damp)
            if x is None:
                return None
        pV, pL, pw = self._split(x, lay)

        def finish(x):
            """u steps for the reduced step x and the predicted decrease of the GN model."""
            pV, pL, pw = self._split(x, lay)

            def one(i):
                fr, inv = frames[i], invs[i]
                y = self._fwd(fr, pV, pL, self._frame_px(fr, x), pw)
                h = fr["blocks"]["gu"] + np.einsum("nra,nr->na", fr["Ju"], y)
                du = -np.stack([inv[0] * h[:, 0] + inv[1] * h[:, 1],
                                inv[1] * h[:, 0] + inv[2] * h[:, 1]], axis=1)
                return du, float(np.sum((y + np.einsum("nra,na->nr", fr["Ju"], du)) ** 2))

            per = self._pmap(one, range(nF))
            dus = [du for du, _ in per]
            quad = 0.0
            for _, q in per:                  # summed in frame order (as the serial loop)
                quad += q
            if model:
                quad += float(np.sum((A @ x[o_model:o_w]) ** 2))
            if skin:
                quad += float(np.sum((Js @ x[o_w:]) ** 2))
            quad += float(np.sum(ls * x[lay["nth"]:lay["nth"] + lay["nb"]] ** 2))
            quad += float(np.sum((pose_J * x[:lay["nth"]]) ** 2))
            lin_u = sum(float(np.sum(fr["blocks"]["gu"] * du)) for fr, du in zip(frames, dus))
            return dus, -(2.0 * (g @ x + lin_u) + quad)

        dus, pred = finish(x)
        return x, dus, pred

    @staticmethod
    def _proj(fr, y, inv):
        """y - J_u (J_u^T J_u + D)^-1 J_u^T y, per point (the Schur projection)."""
        Ju = fr["Ju"]
        a = np.einsum("nra,nr->na", Ju, y)
        b = np.stack([inv[0] * a[:, 0] + inv[1] * a[:, 1], inv[1] * a[:, 0] + inv[2] * a[:, 1]], 1)
        return y - np.einsum("nra,na->nr", Ju, b)

    def _apply(self, state, x, dus, frames, lay):
        new = state.copy()
        K = lay["K"]
        for fr, du in zip(frames, dus):
            s, f = fr["s"], fr["f"]
            new.thetas[s][f, self.free] += x[fr["th_slice"]]
            new.faces[s][f], new.barys[s][f] = self.surf.walk(state.faces[s][f],
                                                              state.barys[s][f], du)
        new.betas += x[lay["nth"]:lay["nth"] + lay["nb"]].reshape(-1, K)
        pV, pL, pw = self._split(x, lay)
        if pV is not None:
            new.V = state.V + pV
            new.L = state.L + pL
        if pw is not None:
            # a <- a + da on the support, alpha = exp(a) (positive by construction; capped at
            # e^2 so that a wild trial step stays finite and is simply rejected), then each
            # row rescaled to the row sum the linear model predicted, sum_b alpha_bm (1 + da_bm).
            # The rescaling is 1 + O(da^2), so this is the same step to first order (a
            # retraction), but it removes exp's second-order change of the row sums, which
            # would move each vertex along its world position (|p_m| ~ 0.5 m): the dominant
            # nonlinearity of eq. (7) in the log-weights
            w = self.weights_of(state)
            alpha = w[self.sup_m, self.sup_b]
            new_alpha = np.exp(np.minimum(np.log(alpha) + pw, 2.0))
            s_lin = self.skin_rows @ (alpha * (1.0 + pw))
            s_new = self.skin_rows @ new_alpha
            ok = (s_lin > 0) & (s_new > 0)
            fac = np.where(ok, s_lin / np.where(ok, s_new, 1.0), 1.0)
            new.weights = np.zeros_like(w)
            new.weights[self.sup_m, self.sup_b] = new_alpha * fac[self.sup_m]
        return new


# ---- checkpoints: an interrupted run restarts from its last finished LocalOpt --------------
def compile_training_kernels() -> None:
    """Run the fit's kernels and a tiny training (every stage kind of Algorithm 1, one LM
    iteration each) once per process, in the calling thread (engine.core.warmup)."""
    compile_kernels()
    once("train", _exercise_training)


def _exercise_training() -> None:
    from handstudio.engine.fit.subject import default_options
    from handstudio.engine.model.template import load_template

    model = load_template()
    theta = warm_pose(model)
    sched = (Stage(1, 1, "cauchy", ("theta", "beta")),
             Stage(1, 1, "gm", ("theta", "beta", "model")),
             Stage(1, 1, "gm", ("theta", "beta", "model", "skin")))
    opts = TrainOptions(K=2, fit=replace(default_options(model), schedule=sched),
                        schedule=sched, pcg_iterations=2, threads=1)
    tr = Trainer(model, [[tiny_frame(model, theta)]], opts)
    tr.run(tr.initial_state(thetas=[theta[None, :]]))


def save_checkpoint(state: TrainState, path, fingerprint: str) -> None:
    """The whole TrainState as plain arrays (atomic write)."""
    import json

    from handstudio.engine.core.npz import write_npz_atomic

    arrays = {"kind": np.array("handstudio-train-checkpoint"), "fingerprint": np.array(fingerprint),
              "betas": state.betas, "V": state.V, "L": state.L, "Rv": state.Rv, "Rb": state.Rb,
              "stage": np.array(state.stage), "history_json": np.array(json.dumps(state.history, default=float)),
              "n_subjects": np.array(len(state.thetas))}
    if state.weights is not None:
        arrays["weights"] = state.weights
    for s in range(len(state.thetas)):
        arrays[f"thetas_{s}"] = state.thetas[s]
        arrays[f"faces_{s}"] = np.concatenate(state.faces[s])
        arrays[f"barys_{s}"] = np.concatenate(state.barys[s])
        arrays[f"counts_{s}"] = np.array([len(f) for f in state.faces[s]])
    write_npz_atomic(path, arrays)


def load_checkpoint(path, fingerprint: str) -> TrainState | None:
    """The checkpoint's state, or None if it is missing or belongs to another run."""
    import json
    from pathlib import Path

    path = Path(path)
    if not path.is_file():
        return None
    from handstudio.engine.core import guard

    try:
        d = guard.load_npz(path, guard.CHECKPOINT_LIMITS, "training checkpoint")
    except HandStudioError as exc:
        raise HandStudioError(f"{path}: unreadable training checkpoint "
                              f"({str(exc).split(': ', 1)[-1]})") from None
    if str(d.get("kind", "")) != "handstudio-train-checkpoint":
        raise HandStudioError(f"{path}: not a training checkpoint")
    if str(d.get("fingerprint", "")) != fingerprint:
        return None
    S = int(d["n_subjects"])
    thetas, faces, barys = [], [], []
    for s in range(S):
        counts = d[f"counts_{s}"]
        cut = np.cumsum(counts)[:-1]
        thetas.append(d[f"thetas_{s}"].astype(float))
        faces.append([a.astype(np.int64) for a in np.split(d[f"faces_{s}"], cut)])
        barys.append([a.astype(float) for a in np.split(d[f"barys_{s}"], cut)])
    weights = d["weights"].astype(float) if "weights" in d else None
    if weights is not None and (weights.shape != (d["V"].shape[1], d["L"].shape[1])
                                or not np.all(np.isfinite(weights)) or np.any(weights < 0)):
        raise HandStudioError(f"{path}: training checkpoint has malformed skin weights")
    return TrainState(thetas, d["betas"].astype(float), faces, barys, d["V"].astype(float),
                      d["L"].astype(float), d["Rv"].astype(float), d["Rb"].astype(float),
                      int(d["stage"]), json.loads(str(d["history_json"])), weights)


def fingerprint(subjects, options: TrainOptions) -> str:
    """A hash of the data and settings, so a checkpoint resumes only the same run."""
    import hashlib

    h = hashlib.sha256()
    for frames in subjects:
        for fr in frames:
            h.update(np.ascontiguousarray(fr.points).tobytes())
    h.update(repr(options).encode())
    return h.hexdigest()[:32]


def train_model(template: HandModel, subjects, options: TrainOptions = TrainOptions(),
                groups=None, init="rigid", progress=None, cancel=None,
                checkpoint_path=None, names=None, notice=None):
    """Learn a model (Algorithm 1). Returns (HandModel, TrainState).

    With checkpoint_path the state is saved after every LocalOpt and an existing
    checkpoint of the same data and options is resumed; notice(text), if given, is told
    so (which file, how many LocalOpts it already holds, its energy).
    """
    trainer = Trainer(template, subjects, options, groups)
    fp = fingerprint(subjects, options)
    state = load_checkpoint(checkpoint_path, fp) if checkpoint_path else None
    resumed = state is not None
    if resumed and notice is not None:
        n_all = sum(st.repeats for st in options.schedule)
        done = len(state.history)
        last = f", E={state.history[-1]['energy']:.4e}" if state.history else ""
        notice(f"resuming from {checkpoint_path}: {done} of {n_all} LocalOpts done{last}")
    if state is None:
        state = trainer.initial_state(init)
        if checkpoint_path:
            save_checkpoint(state, checkpoint_path, fp)
    t0 = time.perf_counter()
    cb = (lambda st: save_checkpoint(st, checkpoint_path, fp)) if checkpoint_path else None
    state = trainer.run(state, progress, cancel, cb)
    E, terms, dists = trainer.energy(state, options.schedule[-1].kernel)
    from handstudio.engine.fit.result import error_stats
    skin_learned = any("skin" in s.free for s in options.schedule)
    weights = trainer.weights_of(state)
    meta = dict(template.meta)
    meta.update({"trained": True, "K": options.K, "subjects": len(subjects),
                 "frames": sum(len(f) for f in subjects), "points": trainer.n_points,
                 "energy": E, "terms": terms, "train_error": error_stats(
                     [d for ds in dists for d in ds]),
                 "betas": state.betas.tolist(), "groups": list(trainer.groups),
                 "subject_names": list(names or []), "resumed": resumed,
                 "seconds": time.perf_counter() - t0,
                 "options": {"K": options.K, "l_arap": options.l_arap, "l_offset": options.l_offset,
                             "l_skin": options.l_skin, "skin_dilate": options.skin_dilate,
                             "schedule": [vars(s) for s in options.schedule]},
                 "skin_learned": skin_learned,
                 "skin_training": {        # (meta["skin_weights"] keeps the template's source)
                     "support": ("template nonzeros" if options.skin_dilate == 0
                                 else "template nonzeros dilated by one vertex ring"),
                     "n_free": trainer.n_w if skin_learned else 0,
                     "row_sum_min": float(weights.sum(axis=1).min()),
                     "row_sum_max": float(weights.sum(axis=1).max()),
                     "max_change": float(np.abs(weights - template.weights).max())},
                 "history": state.history})
    return trainer.model_of(state).with_basis(state.V, state.L, weights, meta=meta), state
