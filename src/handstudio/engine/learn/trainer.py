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
One LM step (Trainer._solve) is named steps over engine.learn.joint's data: the frames'
Schur-reduced sums (_frame_sums), the priors (_reduced_system), the damping (_damping), the
PCG solve with the log-weights' step limited (_damped_step; products _product, the
preconditioner _preconditioner), the u back-substitution (_u_steps).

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
from handstudio.engine.learn.joint import (NONE1, NONE3, FrameSums, Layout,
                                           Linearization, ReducedSystem, pcg)
from handstudio.engine.learn.kernels import (frame_adjoint, frame_arrays, frame_forward,
                                             schur_project, stencil_rows)
from handstudio.engine.model.hand_model import HandModel
from handstudio.engine.model.kinematics import pose_jacobians
from handstudio.engine.surface.loop import surface_for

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
        if not subjects or any(len(f) == 0 for f in subjects):
            raise HandStudioError("training needs at least one frame for every subject")
        self.data = [make_frames(fr, options.fit.zeta_camera) for fr in subjects]
        self._setup(template, [[len(p) for p in d.points] for d in self.data], options, groups)

    def _setup(self, template: HandModel, counts, options: TrainOptions, groups) -> None:
        """Everything but the frames: counts[s][f] is the number of points of subject s's
        frame f (the layout, the priors' weights and the ARAP scale need only these)."""
        from handstudio.engine.learn.arap import arap_operator_for_model

        self.template = template
        self.opt = options
        self.counts = [list(map(int, c)) for c in counts]
        self.groups = list(groups) if groups is not None else [""] * len(self.counts)
        self.surf = surface_for(template.faces, template.n_vertices)
        if not isinstance(options.K, (int, np.integer)) or not 1 <= options.K <= MAX_K:
            raise HandStudioError(f"K must be an integer 1..{MAX_K}, got {options.K!r}")
        self.K = int(options.K)
        self.n_points = sum(map(sum, self.counts))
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

    def energy(self, state: TrainState, kernel: str, dists: bool = True) -> tuple:
        """(total, terms dict, per-subject per-frame distances; None with dists=False
        where they would have to be fetched)."""
        terms, ds = self._subject_terms(state, kernel, dists)
        terms["arap"] = self.arap_energy(state)
        terms["skin"] = self.skin_energy(state)
        total = sum(terms.values())
        return total, terms, ds

    def _subject_terms(self, state: TrainState, kernel: str, dists: bool = True) -> tuple:
        """The subjects' data, shape and pose terms summed in subject order, and their
        per-frame distances."""
        model = self.model_of(state)
        pz = Personalizer(model, self.opt.fit)
        terms, out = {"data": 0.0, "shape": 0.0, "pose": 0.0}, []

        def one(s):
            st = FitState(state.thetas[s], state.betas[s], state.faces[s], state.barys[s])
            return pz.energy(st, self.data[s], kernel)

        for E, t, ds in self._pmap(one, range(len(self.data))):    # summed in subject order
            for k in terms:
                terms[k] += t[k]
            out.append(ds)
        return terms, out

    # ---- initialisation (docs/method.md 4.4) ----------------------------------------------------
    def initial_state(self, init="auto", thetas=None) -> TrainState:
        """Poses by `init` ("auto": engine.fit.fast_init.fast_initial_pose per frame;
        "thorough": the older engine.fit.auto_init.search_initial_pose; "rigid": the rigid
        search with an open hand; or a list of (F_s, D) arrays), beta_1 = 1, other betas 0,
        V_1/L_1 = template, ARAP rotations identity, U by a discrete update."""
        if thetas is None and not isinstance(init, str):
            thetas = init
        if thetas is not None:
            th_all = [np.array(t, float) for t in thetas]
        else:
            th_all = self._initial_thetas(init)
        state = self._start_state(th_all)
        self._discrete(state, "cauchy", only_samples=True)
        return state

    def _initial_thetas(self, init: str) -> list:
        """Every frame's starting pose from the template (initial_state's "auto" / "thorough"
        / "rigid"): a list (S) of (F_s, D) arrays."""
        from handstudio.engine.data.frame import Frame
        from handstudio.engine.fit.auto_init import auto_initialize, search_initial_pose
        from handstudio.engine.fit.fast_init import fast_initial_pose

        model = initial_model(self.template, self.K)
        th_all = []
        for d in self.data:
            th = []
            for f in range(len(d.points)):
                if init == "rigid":
                    th.append(auto_initialize(model, d.points[f], d.normals[f],
                                              has_camera=d.has_camera[f]).theta)
                else:
                    fr = Frame(d.points[f], d.normals[f])
                    if init == "thorough":
                        th.append(search_initial_pose(model, fr, options=self.opt.fit)[0])
                    else:   # the frames here keep no intrinsics: say whether a camera saw it
                        th.append(fast_initial_pose(model, fr, options=self.opt.fit,
                                                    has_camera=bool(d.has_camera[f]))[0])
            th_all.append(np.array(th))
        return th_all

    def _start_state(self, th_all) -> TrainState:
        """The state before the first discrete update: poses th_all, the betas and model
        of docs/method.md 4.4, identity ARAP rotations, no correspondences yet."""
        model = initial_model(self.template, self.K)
        S = len(self.counts)
        # beta_1 = 1 (rough size: the fit frees it), beta_k = 0 for k >= 2 (docs/method.md 4.4),
        # except for a small seeded spread: with V_k = 0 and every beta_k = 0 the bilinear
        # term beta_k V_k sits on a saddle where both gradients vanish, and LM never leaves it
        rng = np.random.default_rng(self.opt.seed)
        betas = np.zeros((S, self.K)); betas[:, 0] = 1.0
        if self.K > 1:
            betas[:, 1:] = rng.normal(scale=self.opt.beta_spread, size=(S, self.K - 1))
        M, B = self.template.n_vertices, self.template.n_bones
        return TrainState(th_all, betas, [[None] * len(c) for c in self.counts],
                          [[None] * len(c) for c in self.counts], model.V.copy(),
                          model.L.copy(), np.tile(np.eye(3), (M, 1, 1)),
                          np.tile(np.eye(3), (B, 1, 1)), weights=self.w0.copy())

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
            state = self._local_opt(state, si, stage, progress, cancel, done_iters, total)
            done_iters += stage.iterations
            if checkpoint is not None:
                checkpoint(state)
        return state

    def _local_opt(self, state, si, stage, progress, cancel, it0, total) -> TrainState:
        """One LocalOpt: NonLinear(N) (joint or per subject), the discrete update, the
        energy into the history; state.stage moves on."""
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
            state = self._joint_stage(state, stage, progress, cancel, it0, total, name)
        else:
            state = self._subject_stage(state, stage, progress, cancel, it0, total, name)
        self._discrete(state, stage.kernel)
        E, terms, _ = self.energy(state, stage.kernel, dists=False)
        state.history.append({"stage": state.stage, "name": name, "energy": E,
                              "terms": terms})
        state.stage += 1
        return state

    def _subject_stage(self, state, stage, progress, cancel, it0, total, name):
        """NonLinear(N) with the model fixed: one personalisation per subject."""
        model = self.model_of(state)

        def one(s):
            return self._personalize(model, state, s, stage, it0, total, name, cancel)

        ex = self._executor()
        S = len(self.data)
        futs = [ex.submit(one, s) for s in range(S)] if ex is not None and S > 1 else None
        for s in range(S):
            st, E = futs[s].result() if futs is not None else one(s)   # progress in order
            state.thetas[s], state.betas[s] = st.thetas, st.beta
            state.faces[s], state.barys[s] = st.faces, st.barys
            self._subject_progress(progress, s, S, E, stage, it0, total, name)
        return state

    def _personalize(self, model, state, s, stage, it0, total, name, cancel) -> tuple:
        """Subject s's NonLinear(N) with the model fixed -> (FitState, energy)."""
        # one Personalizer per subject: its LM keeps per-solve state on the instance
        pz = Personalizer(model, self.opt.fit)
        st = FitState(state.thetas[s], state.betas[s], state.faces[s], state.barys[s])
        st, E, _, _ = pz.nonlinear(st, self.data[s], stage, it0, [], None, cancel, total, name)
        return st, E

    @staticmethod
    def _subject_progress(progress, s, S, E, stage, it0, total, name) -> None:
        """progress() after the s-th (0-based) finished subject of S in a subject stage."""
        if progress is not None:
            step = it0 + int(round((s + 1) / S * stage.iterations))
            progress(step, total, {"stage": f"{name} subject {s + 1}/{S}", "subject": s,
                                   "energy": E})

    # ---- joint LM over everything (model and/or skin weights free) ----------------------
    def _layout(self, model: bool = True, skin: bool = False) -> Layout:
        """The reduced vector's Layout: all theta (free DOFs), all beta, then V, L when the
        model is free, then the log skin weights on the support when they are free."""
        Df, K = int(self.free.sum()), self.K
        M, B = self.template.n_vertices, self.template.n_bones
        offs, at = [], 0
        for c in self.counts:
            offs.append(at)
            at += Df * len(c)
        nV, nL = (K * M * 3, K * B * 3) if model else (0, 0)
        return Layout(Df=Df, K=K, M=M, B=B, th_off=tuple(offs), nth=at, nb=len(self.counts) * K,
                      nV=nV, nL=nL, nw=self.n_w if skin else 0)

    def _linearize(self, state, kernel, lay=None) -> Linearization:
        """The joint LM's Linearization at `state`: every frame's (on the worker threads, in
        (subject, frame) order), the ARAP residuals and Jacobian when the model is free, the
        skin prior's when the skin weights are."""
        from handstudio.engine.learn.arap import arap_residual_jacobian

        lay = self._layout() if lay is None else lay
        lin = Linearization(self._linearize_frames(state, kernel, lay), lay,
                            self.weights_of(state))
        if lay.model_free:
            lin.ra, lin.A = arap_residual_jacobian(self.arap, state.V, state.L, state.Rv,
                                                   state.Rb)
        if lay.skin_free:
            lin.rs, lin.Js = self._skin_jacobian(state)
        return lin

    def _linearize_frames(self, state, kernel, lay: Layout) -> list:
        """Every frame's linearisation (_linearize_frame), on the worker threads."""
        model = self.model_of(state)
        wrt = ("theta", "beta") + (("L",) if lay.nV else ()) + (("logw",) if lay.nw else ())
        items = [(s, f) for s, d in enumerate(self.data) for f in range(len(d.points))]
        return self._pmap(lambda sf: self._linearize_frame(state, model, kernel, lay, wrt, *sf),
                          items)

    def _linearize_frame(self, state, model, kernel, lay, wrt, s, f) -> dict:
        """One frame's residuals, Jacobian pieces and kernel arguments (see _frame_sums)."""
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
        Xw = jac.dP_dlogw[self.sup_m, self.sup_b] if lay.nw else None
        W = sp.csr_matrix(jac.dP_dL_w) if lay.nV else None
        fr = dict(s=s, f=f, beta=beta, r=t.r, Ju=t.Ju,
                  G9=np.ascontiguousarray(t.G.reshape(N, R, 9)),
                  Jx2=np.ascontiguousarray(t.Jx.reshape(N * R, -1)),
                  C9=C9, blend=jac.blend, W=W, Rd=jac.dP_dL_R, Xw=Xw,
                  blocks=point_blocks(t.Ju, t.Jx, t.r),
                  th_slice=lay.theta(s, f), b_slice=lay.beta(s))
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
        frame_forward(np.ascontiguousarray(px, float), NONE3 if pV is None else pV,
                      NONE3 if pL is None else pL, NONE1 if pw is None else pw, fr["beta"],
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
        gV = np.zeros((K, M, 3)) if model else NONE3
        gL = np.zeros((K, B, 3)) if model else NONE3
        gw = np.zeros(self.n_w) if skin else NONE1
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

    def _frame_px(self, fr, p):
        return np.concatenate([p[fr["th_slice"]], p[fr["b_slice"]]])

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
        return np.repeat([self.opt.fit.l_shape * max(sum(c), 1) * MM2 for c in self.counts],
                         self.K)

    def _joint_stage(self, state, stage, progress, cancel, it0, total, name):
        """NonLinear(N) over everything: LM, u by Schur, PCG on the reduced system."""
        from handstudio.engine.learn.arap import arap_rotations

        model_free, skin_free = "model" in stage.free, "skin" in stage.free
        lay0 = self._layout(model=model_free, skin=skin_free)
        E, terms, _ = self.energy(state, stage.kernel, dists=False)
        mu, nu = self.opt.fit.mu0, 2.0
        it = 0
        lin = None
        ls = self.shape_weights()
        skin_damp = [1.0]
        while it < stage.iterations:
            if is_cancelled(cancel):
                raise Cancelled()
            if lin is None:
                lin = self._linearize(state, stage.kernel, lay0)
            step = self._solve(state, lin, mu, ls, skin_damp)
            if step is None:
                mu *= nu; nu *= 2
                it += 1
                continue
            delta, dus, pred = step
            trial = self._trial(state, delta, dus, lin)
            Et, tterms, _ = self.energy(trial, stage.kernel, dists=False)
            it += 1
            if np.isfinite(Et) and Et < E:
                gain = (E - Et) / max(pred, 1e-300)
                rel = (E - Et) / max(E, 1e-300)
                self._accept(trial)
                state, E, terms = trial, Et, tterms
                if model_free:
                    # exact ARAP rotations for the new V_1, L_1 (never increases E_arap; the
                    # other terms do not depend on them)
                    state.Rv, state.Rb = arap_rotations(self.arap, state.V[0], state.L[0])
                    terms = dict(terms, arap=self.arap_energy(state))
                    E = sum(terms.values())
                lin = None       # the previous linearisation goes before the next is built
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

    def _solve(self, state, lin: Linearization, mu, ls, skin_damp=None):
        """One damped Gauss-Newton step of the joint LM -> (delta (n,), u steps per frame,
        predicted decrease) or None (no finite step).

        ls: (S K,) the shape prior's weights (shape_weights); skin_damp: a one-element
        list, the log-weights' extra damping factor (adapted here, kept by the caller
        across iterations). The steps: the frames' Schur-reduced sums, the priors, the
        damping, the PCG solve (the log-weights' step limited), the u back-substitution."""
        skin_damp = [1.0] if skin_damp is None else skin_damp
        sums = self._frame_sums(lin, mu)
        system = self._reduced_system(state, lin, sums, ls)
        damp = self._damping(system.diag, mu, lin.layout)
        x = self._damped_step(lin, system, damp, skin_damp)
        if x is None:
            return None
        dus, pred = self._u_steps(lin, system, x)
        return x, dus, pred

    def _frame_sums(self, lin: Linearization, mu) -> FrameSums:
        """The frames' share of the reduced system at damping mu (see FrameSums), summed
        over fixed chunks of frames on the worker threads (chunk order: a fixed rounding
        per thread count); sets lin.invs, the damped u-block inverses the products use."""
        lay, frames = lin.layout, lin.frames
        n, Df, K, M = lay.n, lay.Df, lay.K, lay.M
        nF = len(frames)
        invs = [None] * nF
        pose = [None] * nF
        g, diag = np.zeros(n), np.zeros(n)
        shape = np.zeros((len(self.counts), K, K))
        skin = np.zeros((M, self.skin_nb, self.skin_nb)) if lay.skin_free else None
        if lay.skin_free:
            wts = lin.weights
            alpha_w = wts[self.sup_m, self.sup_b]
            rsum = wts.sum(axis=1)

        def chunk(c, lo, hi):
            """Frames lo..hi-1: chunk 0 adds into g, diag, shape, skin, the others into
            their own arrays (summed after)."""
            if c == 0:
                gc, dc, pbc, pwc = g, diag, shape, skin
            else:
                gc, dc, pbc = np.zeros(n), np.zeros(n), np.zeros_like(shape)
                pwc = None if skin is None else np.zeros_like(skin)
            gV, gL, gw = lay.model_views(gc)
            for i in range(lo, hi):
                fr = frames[i]
                # u elimination: damped inverse of the point's 2x2 block, gradient of the
                # projected residuals
                inv, _, _, _ = damped_inverse(fr["blocks"]["Huu"], mu)
                inv = np.ascontiguousarray(inv)
                invs[i] = inv
                z = np.ascontiguousarray(self._proj(fr, fr["r"], inv))
                gx = self._adj_into(fr, z, gV, gL, gw, lay.model_free, lay.skin_free)
                gc[fr["th_slice"]] += gx[:Df]
                gc[fr["b_slice"]] += gx[Df:]
                # exact per-frame pose/shape Schur blocks for the preconditioner and damping
                blk = fr["blocks"]
                Hux = blk["Hux"]
                t0 = inv[0][:, None] * Hux[:, 0] + inv[1][:, None] * Hux[:, 1]
                t1 = inv[1][:, None] * Hux[:, 0] + inv[2][:, None] * Hux[:, 1]
                S = blk["Hxx"] - Hux[:, 0].T @ t0 - Hux[:, 1].T @ t1
                pose[i] = S[:Df, :Df]
                pbc[fr["s"]] += S[Df:, Df:]
                dc[fr["th_slice"]] += np.diag(S)[:Df]
                dc[fr["b_slice"]] += np.diag(S)[Df:]
                # model diagonal estimate: sum_t sum_n C_t[n, m]^2 |G[n, :, t, :]|^2 / 3 per
                # vertex coordinate, times |dp_m / d(variable)|^2
                N = fr["r"].shape[0]
                gn = (fr["G9"].reshape(N, -1, 3, 3) ** 2).sum(axis=(1, 3)) / 3.0   # (N, 3)
                C9 = fr["C9"]
                dm = sp.csr_matrix((C9.data ** 2, C9.indices, C9.indptr), shape=C9.shape).T @ gn.ravel()
                if lay.model_free:
                    beta = fr["beta"]
                    dc[lay.o_model:lay.o_model + lay.nV] += np.repeat(
                        ((beta[:, None] ** 2) * dm[None]).ravel(), 3)            # (K, M)
                    W = fr["W"]
                    dLc = sp.csr_matrix((W.data ** 2, W.indices, W.indptr), shape=W.shape).T @ dm
                    dc[lay.o_model + lay.nV:lay.o_w] += np.repeat(
                        ((beta[:, None] ** 2) * dLc[None]).ravel(), 3)
                if lay.skin_free:
                    # per-vertex blocks dm_m X_m X_m^T of the log-weights (X_m: the rows of Xw of
                    # vertex m): nearly rank one, since every dp_m/da_bm ~ alpha_bm p_m (the row-sum
                    # direction moves the vertex along its world position); the damping uses the
                    # curvature left after removing that direction (redistribution within the row)
                    Xp = np.zeros((M, self.skin_nb, 3))
                    Xp[self.sup_m, self.skin_slot] = fr["Xw"]
                    pwc += dm[:, None, None] * np.einsum("mid,mjd->mij", Xp, Xp)
                    Xc = fr["Xw"] - (alpha_w / rsum[self.sup_m])[:, None] * Xp.sum(axis=1)[self.sup_m]
                    dc[lay.o_w:] += dm[self.sup_m] * np.einsum("ij,ij->i", Xc, Xc)
            return gc, dc, pbc, pwc

        for gc, dc, pbc, pwc in self._pchunks(chunk, nF)[1:]:
            g += gc
            diag += dc
            shape += pbc
            if skin is not None:
                skin += pwc
        lin.invs = invs
        return FrameSums(g, diag, pose, shape, skin)

    def _reduced_system(self, state, lin: Linearization, sums: FrameSums, ls) -> ReducedSystem:
        """Add the priors to the frames' sums (in place): ARAP (linear in the model given
        the rotations, r = A x - c) and the skin prior to g, diag and the skin blocks, the
        shape prior (17) with weights ls, the pose barrier (18) linearised per frame."""
        lay = lin.layout
        g, diag = sums.g, sums.diag
        if lay.model_free:
            g[lay.model] += lin.A.T @ lin.ra
            diag[lay.model] += np.asarray(lin.A.multiply(lin.A).sum(axis=0)).ravel()
        if lay.skin_free:
            alpha_w = lin.weights[self.sup_m, self.sup_b]
            g[lay.skin] += lin.Js.T @ lin.rs
            ap = np.zeros((lay.M, self.skin_nb))
            ap[self.sup_m, self.skin_slot] = np.sqrt(self.w_skin) * alpha_w
            sums.skin += ap[:, :, None] * ap[:, None, :]                  # the prior's J^T J
        res = state.betas.copy(); res[:, 0] -= 1.0
        g[lay.betas] += ls * res.ravel()
        diag[lay.betas] += ls
        pose_J = self._pose_barrier(state, lay, g)
        diag[lay.thetas] += pose_J ** 2
        return ReducedSystem(sums, ls, pose_J)

    def _pose_barrier(self, state, lay: Layout, g) -> np.ndarray:
        """The pose barrier (18) as residuals w viol^2 per free DOF, w = sqrt(l_pose'
        N_f): adds its gradient to g (in place), returns its Jacobian diagonal (nth,)."""
        lp_unit = self.opt.fit.l_pose * MM2
        lo = np.where(self.template.dof_bone >= 0, self.template.theta_min, -np.inf)
        hi = np.where(self.template.dof_bone >= 0, self.template.theta_max, np.inf)
        pose_J = np.zeros(lay.nth)
        for s, c in enumerate(self.counts):
            for f in range(len(c)):
                th = state.thetas[s][f]
                viol = np.where(th < lo, th - lo, 0.0) + np.where(th > hi, th - hi, 0.0)
                viol = viol[self.free]
                w = np.sqrt(lp_unit * c[f])
                Jp = 2 * w * viol
                sl = lay.theta(s, f)
                pose_J[sl] = Jp
                g[sl] += Jp * w * viol ** 2
        return pose_J

    @staticmethod
    def _damping(diag, mu, lay: Layout) -> np.ndarray:
        """LM damping (n,): mu times the curvature diagonal, floored at 1e-4 of its largest
        entry; the log-weights' floor is SKIN_FLOOR times their mean curvature."""
        floor = 1e-4 * max(diag[:lay.o_w].max(), 1e-30)
        damp = mu * np.maximum(diag, floor) + 1e-12
        if lay.skin_free:
            dw = diag[lay.skin]
            damp[lay.skin] = mu * np.maximum(dw, SKIN_FLOOR * max(dw.mean(), 1e-30)) + 1e-12
        return damp

    def _frames_product(self, lin: Linearization, p) -> np.ndarray:
        """sum over frames of J_f^T (I - Schur projection) J_f p (n,): the frames' part of
        the undamped reduced product, on fixed chunks of frames (chunk 0 into `out`, the
        others into their own vectors, added in chunk order)."""
        lay, frames, invs = lin.layout, lin.frames, lin.invs
        out = np.zeros(lay.n)
        pV, pL, pw = lay.split(p)

        def chunk(c, lo, hi):
            o = out if c == 0 else np.zeros(lay.n)
            gV, gL, gw = lay.model_views(o)      # J^T z's model and skin parts, in place
            for i in range(lo, hi):
                fr = frames[i]
                y = self._fwd(fr, pV, pL, self._frame_px(fr, p), pw)
                schur_project(y, fr["Ju"], invs[i])
                gx = self._adj_into(fr, y, gV, gL, gw, lay.model_free, lay.skin_free)
                o[fr["th_slice"]] += gx[:lay.Df]
                o[fr["b_slice"]] += gx[lay.Df:]
            return o

        for o in self._pchunks(chunk, len(frames))[1:]:
            out += o
        return out

    def _product(self, lin: Linearization, system: ReducedSystem, p) -> np.ndarray:
        """The undamped reduced product H p (n,): the frames' part, then the priors'."""
        lay = lin.layout
        out = self._frames_product(lin, p)
        if lay.model_free:
            out[lay.model] += lin.A.T @ (lin.A @ p[lay.model])
        if lay.skin_free:
            out[lay.skin] += lin.Js.T @ (lin.Js @ p[lay.skin])
        out[lay.betas] += system.ls * p[lay.betas]
        out[lay.thetas] += system.pose_J ** 2 * p[lay.thetas]
        return out

    def _preconditioner(self, lay: Layout, system: ReducedSystem, damp):
        """Block Jacobi M^-1 of the damped system, as a function v -> M^-1 v: exact
        per-frame pose blocks, per-subject shape blocks (with the prior), the model's
        diagonal, per-vertex blocks of the log skin weights."""
        sums, Df, K = system.sums, lay.Df, lay.K
        # frame i's pose DOFs are at i Df (frames in (subject, frame) order)
        pose_inv = [np.linalg.inv(v + np.diag(damp[i * Df:(i + 1) * Df]) + 1e-12 * np.eye(Df))
                    for i, v in enumerate(sums.pose)]
        ls = system.ls
        shape_inv = [np.linalg.inv(sums.shape[s] + np.diag(ls[s * K:(s + 1) * K])
                                   + np.diag(damp[lay.beta(s)]))
                     for s in range(len(sums.shape))]
        dmod = sums.diag[lay.model] + damp[lay.model]
        if lay.skin_free:
            dpad = np.ones((lay.M, self.skin_nb))       # padding slots: identity
            dpad[self.sup_m, self.skin_slot] = damp[lay.skin]
            pw_blk = sums.skin.copy()
            pw_blk[:, np.arange(self.skin_nb), np.arange(self.skin_nb)] += dpad
            skin_inv = np.linalg.inv(pw_blk)

        def Minv(v):
            out = np.empty_like(v)
            for i, Pi in enumerate(pose_inv):
                out[i * Df:(i + 1) * Df] = Pi @ v[i * Df:(i + 1) * Df]
            for s, Pi in enumerate(shape_inv):
                sl = lay.beta(s)
                out[sl] = Pi @ v[sl]
            out[lay.model] = v[lay.model] / np.maximum(dmod, 1e-30)
            if lay.skin_free:
                vp = np.zeros((lay.M, self.skin_nb))
                vp[self.sup_m, self.skin_slot] = v[lay.skin]
                out[lay.skin] = np.einsum("mij,mj->mi", skin_inv, vp)[self.sup_m, self.skin_slot]
            return out

        return Minv

    def _pcg(self, lin: Linearization, system: ReducedSystem, damp):
        """The damped reduced system by PCG (block-Jacobi preconditioned): x (n,) or None;
        the products used and the final relative residual go to pcg_log."""
        Minv = self._preconditioner(lin.layout, system, damp)
        out = pcg(lambda p: self._product(lin, system, p) + damp * p, Minv, system.g,
                  self.opt.pcg_iterations, self.opt.pcg_tol)
        if out is None:
            return None
        x, used, rel = out
        self.pcg_log.append((used, rel))
        return x

    def _damped_step(self, lin: Linearization, system: ReducedSystem, damp, skin_damp):
        """The step x (n,) (None: not finite). While the skin weights are free, their
        damping has its own factor skin_damp[0] (a trust region of radius skin_max_step per
        log-weight): directions the data barely see (bones that hardly move relative to
        each other at a vertex) would take steps the linear model of exp() cannot follow.
        It grows until the step fits and shrinks when the step is far inside."""
        lay = lin.layout
        if not lay.skin_free:
            return self._pcg(lin, system, damp)
        cap = self.opt.skin_max_step
        base_w = damp[lay.skin].copy()
        for _ in range(4):
            damp[lay.skin] = base_w * skin_damp[0]
            x = self._pcg(lin, system, damp)
            if x is None:
                return None
            big = float(np.abs(x[lay.skin]).max())
            if big <= cap:
                if big < 0.25 * cap:
                    skin_damp[0] = max(skin_damp[0] / 2.0, 1.0)
                break
            skin_damp[0] *= min((big / cap) ** 2, 1e3)
        if big > cap:
            x *= cap / big          # shortening the whole step lowers the convex model
        return x

    def _frames_u_steps(self, lin: Linearization, x) -> tuple:
        """Each frame's u step for the reduced step x (back-substitution through its 2x2
        blocks) -> (du per frame (N, 2), the frames' GN model quadratic sum_f |J_f dx +
        J_u du|^2, their linear term sum_f gu . du), summed in frame order."""
        lay, frames, invs = lin.layout, lin.frames, lin.invs
        pV, pL, pw = lay.split(x)

        def one(i):
            fr, inv = frames[i], invs[i]
            y = self._fwd(fr, pV, pL, self._frame_px(fr, x), pw)
            h = fr["blocks"]["gu"] + np.einsum("nra,nr->na", fr["Ju"], y)
            du = -np.stack([inv[0] * h[:, 0] + inv[1] * h[:, 1],
                            inv[1] * h[:, 0] + inv[2] * h[:, 1]], axis=1)
            return du, float(np.sum((y + np.einsum("nra,na->nr", fr["Ju"], du)) ** 2))

        per = self._pmap(one, range(len(frames)))
        dus = [du for du, _ in per]
        quad = 0.0
        for _, q in per:                  # summed in frame order (as the serial loop)
            quad += q
        lin_u = sum(float(np.sum(fr["blocks"]["gu"] * du)) for fr, du in zip(frames, dus))
        return dus, quad, lin_u

    def _u_steps(self, lin: Linearization, system: ReducedSystem, x) -> tuple:
        """(u steps per frame, predicted decrease of the GN model, priors included)."""
        lay = lin.layout
        dus, quad, lin_u = self._frames_u_steps(lin, x)
        if lay.model_free:
            quad += float(np.sum((lin.A @ x[lay.model]) ** 2))
        if lay.skin_free:
            quad += float(np.sum((lin.Js @ x[lay.skin]) ** 2))
        quad += float(np.sum(system.ls * x[lay.betas] ** 2))
        quad += float(np.sum((system.pose_J * x[lay.thetas]) ** 2))
        return dus, -(2.0 * (system.g @ x + lin_u) + quad)

    @staticmethod
    def _proj(fr, y, inv):
        """y - J_u (J_u^T J_u + D)^-1 J_u^T y, per point (the Schur projection)."""
        Ju = fr["Ju"]
        a = np.einsum("nra,nr->na", Ju, y)
        b = np.stack([inv[0] * a[:, 0] + inv[1] * a[:, 1], inv[1] * a[:, 0] + inv[2] * a[:, 1]], 1)
        return y - np.einsum("nra,na->nr", Ju, b)

    def _trial(self, state, x, dus, lin: Linearization) -> TrainState:
        """The trial state of the joint LM's step (x, dus) (_apply)."""
        return self._apply(state, x, dus, lin.frames, lin.layout)

    def _accept(self, trial: TrainState) -> None:
        """The joint LM accepted `trial` (a hook: here the state is all in `trial`)."""

    def _apply(self, state, x, dus, frames, lay: Layout):
        """The trial state of step x (n,) with u steps dus: poses, shapes, model and skin
        weights moved (_moved), each point's u walked across the mesh (engine.surface.loop)."""
        new = self._moved(state, x, lay)
        for fr, du in zip(frames, dus):
            s, f = fr["s"], fr["f"]
            new.faces[s][f], new.barys[s][f] = self.surf.walk(state.faces[s][f],
                                                              state.barys[s][f], du)
        return new

    def _moved(self, state, x, lay: Layout) -> TrainState:
        """A copy of state with the poses, shapes, model and skin weights moved by x (n,)."""
        new = state.copy()
        for s, c in enumerate(self.counts):
            for f in range(len(c)):
                new.thetas[s][f, self.free] += x[lay.theta(s, f)]
        new.betas += x[lay.betas].reshape(-1, lay.K)
        pV, pL, pw = lay.split(x)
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


def load_checkpoint(path, fingerprint: str, expect: dict | None = None) -> TrainState | None:
    """The checkpoint's state, or None if it is missing or belongs to another run.

    expect: the run's sizes (checkpoint_sizes: subjects, points per frame, K, the model's
    vertices, bones, faces and DOFs, the schedule's LocalOpts); a checkpoint of this run's
    fingerprint whose arrays disagree with them, or are not finite, or whose stage or
    history is not one of the run's, raises HandStudioError naming the file (a damaged or
    edited file never trains on, nor writes a model)."""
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

    def bad(what):
        raise HandStudioError(f"{path}: damaged training checkpoint ({what}); remove it to "
                              f"train from the start")

    def array(name, ndim, kinds="fiu"):
        if name not in d:
            bad(f"no {name}")
        a = np.asarray(d[name])
        if a.dtype.kind not in kinds or a.ndim != ndim:
            bad(f"{name} has dtype {a.dtype} and shape {a.shape}")
        if a.dtype.kind == "f" and not np.all(np.isfinite(a)):
            bad(f"{name} holds NaN or infinite values")
        return a

    def integer(name):
        a = array(name, 0, "iu")
        return int(a)

    e = expect or {}
    S = integer("n_subjects")
    if S < 1 or S > len(d) or ("subjects" in e and S != e["subjects"]):
        bad(f"n_subjects is {S}" + (f", the run has {e['subjects']}" if "subjects" in e else ""))
    stage = integer("stage")
    if stage < 0 or ("localopts" in e and stage > e["localopts"]):
        bad(f"stage is {stage}" + (f", the schedule has {e['localopts']} LocalOpts"
                                   if "localopts" in e else ""))
    if "history_json" not in d:
        bad("no history_json")
    history = guard.parse_json(str(d["history_json"]), path, "training history")
    if not isinstance(history, list) or len(history) > max(stage, 0) or not all(
            isinstance(h, dict) and isinstance(h.get("name"), str)
            and isinstance(h.get("energy"), (int, float)) and not isinstance(h["energy"], bool)
            for h in history):
        bad("its history is not a list of the LocalOpts done")
    V, L = array("V", 3), array("L", 3)
    K, M, B = V.shape[0], V.shape[1], L.shape[1]
    for name, want in (("K", K), ("vertices", M), ("bones", B)):
        if name in e and e[name] != want:
            bad(f"{name} is {want}, the run's {e[name]}")
    if V.shape[2] != 3 or L.shape != (K, B, 3):
        bad(f"V {V.shape} and L {L.shape} do not match")
    betas = array("betas", 2)
    if betas.shape != (S, K):
        bad(f"betas has shape {betas.shape}, expected {(S, K)}")
    Rv, Rb = array("Rv", 3), array("Rb", 3)
    if Rv.shape != (M, 3, 3) or Rb.shape != (B, 3, 3):
        bad(f"Rv {Rv.shape} or Rb {Rb.shape} does not match the model")
    thetas, faces, barys = [], [], []
    for s in range(S):
        counts = array(f"counts_{s}", 1, "iu").astype(np.int64)
        if "counts" in e and counts.tolist() != list(e["counts"][s]):
            bad(f"subject {s}'s frames have other point counts than the run's")
        th = array(f"thetas_{s}", 2)
        if th.shape[0] != len(counts) or ("dofs" in e and th.shape[1] != e["dofs"]):
            bad(f"thetas_{s} has shape {th.shape}")
        fs, bs = array(f"faces_{s}", 1, "iu"), array(f"barys_{s}", 2)
        n = int(counts.sum())
        if np.any(counts < 0) or len(fs) != n or bs.shape != (n, 2):
            bad(f"subject {s}'s correspondences do not match its {n} points")
        if n and (fs.min() < 0 or ("faces" in e and fs.max() >= e["faces"])):
            bad(f"subject {s}'s correspondences name faces outside the model")
        cut = np.cumsum(counts)[:-1]
        thetas.append(th.astype(float))
        faces.append([a.astype(np.int64) for a in np.split(fs, cut)])
        barys.append([a.astype(float) for a in np.split(bs, cut)])
    weights = array("weights", 2).astype(float) if "weights" in d else None
    if weights is not None and (weights.shape != (M, B) or np.any(weights < 0)):
        raise HandStudioError(f"{path}: training checkpoint has malformed skin weights")
    return TrainState(thetas, betas.astype(float), faces, barys, V.astype(float),
                      L.astype(float), Rv.astype(float), Rb.astype(float), stage, history,
                      weights)


def checkpoint_sizes(trainer, options: TrainOptions) -> dict:
    """What a checkpoint of this run must agree with (load_checkpoint's `expect`)."""
    t = trainer.template
    return {"subjects": len(trainer.counts), "counts": trainer.counts, "K": options.K,
            "vertices": t.n_vertices, "bones": t.n_bones, "faces": len(t.faces),
            "dofs": t.n_dofs, "localopts": sum(st.repeats for st in options.schedule)}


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
                checkpoint_path=None, names=None, notice=None, scheduler=None, workers=None):
    """Learn a model (Algorithm 1). Returns (HandModel, TrainState).

    With checkpoint_path the state is saved after every LocalOpt and an existing
    checkpoint of the same data and options is resumed; notice(text), if given, is told
    so (which file, how many LocalOpts it already holds, its energy).

    On threads of this process by default (TrainOptions.threads). With `scheduler` (a
    Dask scheduler address or a distributed.Client) or `workers` (a local cluster of that
    many processes) on Dask instead (engine.learn.distributed: every worker holds a block
    of the subjects; the same result up to rounding, the same checkpoints).
    """
    if scheduler is None and workers is None:
        return _train(Trainer(template, subjects, options, groups), template, subjects,
                      options, init, progress, cancel, checkpoint_path, names, notice)
    from handstudio.engine.core.cluster import Cluster
    from handstudio.engine.learn.distributed import DaskTrainer

    # the kernels' first calls here: the worker processes load them from numba's disk cache
    compile_training_kernels()
    cluster = Cluster(scheduler, 2 if workers is None else workers, what="training")
    if cluster.note and notice is not None:
        notice(cluster.note)                     # local workers capped by the cores
    with cluster as client:
        trainer = DaskTrainer(template, subjects, options, groups, client=client)
        try:
            model, state = _train(trainer, template, subjects, options, init, progress, cancel,
                                  checkpoint_path, names, notice)
        finally:
            trainer.close()
    model.meta["dask"] = {"shards": len(trainer.ranges), "recoveries": trainer.recoveries,
                          "blocks": [list(r) for r in trainer.ranges],
                          "bytes_per_pcg_iteration": trainer.traffic_summary()["per_pcg_iteration"]}
    return model, state


def _train(trainer, template, subjects, options, init, progress, cancel, checkpoint_path,
           names, notice):
    """train_model's work with a Trainer (threads) or a DaskTrainer."""
    fp = fingerprint(subjects, options)
    state = (load_checkpoint(checkpoint_path, fp, checkpoint_sizes(trainer, options))
             if checkpoint_path else None)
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
