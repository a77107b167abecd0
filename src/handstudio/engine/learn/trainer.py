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
stencils over the control vertices, G = d r / d(S, S_v, S_w) per point
(engine.fit.data_term_kernels) and R_m, W, N from engine.model.kinematics. The preconditioner is block Jacobi (exact per-frame
pose blocks, per-subject shape blocks, a diagonal for V and L, per-vertex blocks for the
log skin weights).
The joint stages are engine.solve.lm's Levenberg-Marquardt loop over a JointProblem: its
linearisation is every frame's (Trainer.linearize) with the priors (engine.solve.priors),
its step engine.learn.reduced_system.joint_step (the frames' Schur-reduced sums, the
priors, the damping, the PCG solve with the log-weights' step limited, the u
back-substitution), and an accepted step gets the exact ARAP rotations. The frame work of a
step (sums, products inside PCG, u steps) is Trainer.frame_sums, frames_product and
frames_u_steps: here on this process's threads, in engine.learn.distributed.DaskTrainer on
the Dask workers that hold the frames; engine.learn.training.train_model chooses between
the two.

Threads (TrainOptions.threads; 0 = every CPU the process may use): the per-frame loops of
the joint LM (linearisation, gradient and preconditioner setup, the H products inside PCG,
the u solve of a step) and the per-subject loops (energy, discrete update, the model-fixed
stages) run on the trainer's thread pool (engine.learn.executor); sums over frames in fixed
chunks added in chunk order, so results are deterministic for a given thread count and
differ from the serial ones by rounding only (tests/engine/test_train_threads.py).

Algorithm 1 is data (engine.fit.schedules.ALGORITHM_1): LocalOpt(4) with the model fixed (Cauchy), switch to
Geman-McClure, LocalOpt(4) model fixed, LocalOpt(4) with V, L free, LocalOpt(4) with V, L
and the skin weights free. A Stage's free set names the groups that move: "theta",
"beta", "model" (V_k, L_k), "skin" (log skin weights); a stage freeing "model" or "skin"
is a joint LM stage, any other a per-subject personalisation.
"""
from __future__ import annotations

import collections
import hashlib
import json
import threading
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import scipy.sparse as sp

from handstudio.engine.core import guard
from handstudio.engine.core.cancel import Cancelled, is_cancelled
from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.core.compile_once import once
from handstudio.engine.core.npz import write_npz_atomic
from handstudio.engine.data.frame import Frame
from handstudio.engine.fit.auto_init import auto_initialize, search_initial_pose
from handstudio.engine.fit.energy import frame_terms
from handstudio.engine.fit.fast_init import fast_initial_pose
from handstudio.engine.fit.kernel_warmup import compile_kernels, tiny_frame, warm_pose
from handstudio.engine.fit.personalize import (FitOptions, FitState, Personalizer,
                                                default_options, make_frames, point_blocks)
from handstudio.engine.fit.schedules import ALGORITHM_1, Stage
from handstudio.engine.learn.arap import (arap_energy, arap_operator_for_model,
                                          arap_residual_jacobian, arap_rotations)
from handstudio.engine.learn.executor import ThreadPool, thread_count
from handstudio.engine.learn.reduced_kernels import frame_arrays, stencil_rows
from handstudio.engine.learn.reduced_system import (Layout, Linearization, frame_sums,
                                                    frames_product, frames_u_steps, joint_step,
                                                    skin_support)
from handstudio.engine.model.hand_model import HandModel
from handstudio.engine.model.kinematics import pose_jacobians
from handstudio.engine.model.template import load_template
from handstudio.engine.solve.lm import LMProblem, LMStage, levenberg_marquardt
from handstudio.engine.solve.priors import (DiagonalPrior, joint_limits, pose_prior, prior_weight,
                                            shape_prior, skin_prior, skin_prior_energy)
from handstudio.engine.surface.loop import surface_for

SKIN_LENGTH2 = 1.0   # (1 m)^2: turns the skin prior's row sums into m^2 (module docstring)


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
    """Algorithm 1 over a dataset: subjects' frames -> a learned HandModel (module
    docstring). `run` runs the schedule from a state (`initial_state`), one LocalOpt at a
    time: `nonlinear` (a joint LM stage or one personalisation per subject), the discrete
    update, the energy into the history."""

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

        self.template = template
        self.opt = options
        self.counts = [list(map(int, c)) for c in counts]
        self.groups = list(groups) if groups is not None else [""] * len(self.counts)
        self.surf = surface_for(template)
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
        self.lo, self.hi = joint_limits(template)
        M = template.n_vertices
        self.skin = skin_support(template.weights, self.arap.edges, options.skin_dilate,
                                 options.skin_init,
                                 options.l_skin * self.n_points / M * SKIN_LENGTH2)
        self._pool = None
        self._pool_lock = threading.Lock()
        # (products, final relative residual) of the latest PCG solves (diagnostics)
        self.pcg_log = collections.deque(maxlen=4096)
        S1 = self.surf.S1.tocsr()        # the subdivision matrix as int64 CSR arrays
        self._s1 = (S1.indptr.astype(np.int64), S1.indices.astype(np.int64),
                    np.asarray(S1.data, float))

    # ---- worker threads (the compiled kernels release the GIL) ---------------------------
    @property
    def n_threads(self) -> int:
        """Worker threads: TrainOptions.threads, or (0) the CPUs this process may use."""
        return thread_count(self.opt.threads)

    @property
    def pool(self) -> ThreadPool:
        """The trainer's thread pool (engine.learn.executor) for the current thread count."""
        T = self.n_threads
        with self._pool_lock:
            if self._pool is None or self._pool.threads != T:
                if self._pool is not None:
                    self._pool.shutdown()
                self._pool = ThreadPool(T)
            return self._pool

    # ---- skin weights and the model ------------------------------------------------------
    @property
    def n_w(self) -> int:
        """The number of learnable skin weights (the support's size)."""
        return self.skin.n

    def weights_of(self, state: TrainState) -> np.ndarray:
        """The state's skin weights (M, B) (the starting ones when it has none)."""
        return self.skin.w0 if state.weights is None else state.weights

    def skin_energy(self, state: TrainState) -> float:
        """w_skin sum_m (sum_b alpha_bm - 1)^2, the skin prior (docs/method.md 3.1.5)."""
        return skin_prior_energy(self.weights_of(state), self.skin.weight)

    def skin_jacobian(self, state: TrainState) -> tuple:
        """The skin prior as residuals rs (M,) and their Jacobian Js (M, n_w) CSR w.r.t. the
        support's log-weights (engine.solve.priors.skin_prior)."""
        return skin_prior(self.skin.alpha(self.weights_of(state)), self.skin.rows,
                          self.skin.weight)

    def model_of(self, state: TrainState) -> HandModel:
        return self.template.with_basis(state.V, state.L, weights=self.weights_of(state))

    # ---- energy --------------------------------------------------------------------------
    def arap_energy(self, state: TrainState) -> float:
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
        pz = Personalizer(self.model_of(state), self.opt.fit)
        terms, out = {"data": 0.0, "shape": 0.0, "pose": 0.0}, []

        def one(s):
            st = FitState(state.thetas[s], state.betas[s], state.faces[s], state.barys[s])
            return pz.energy(st, self.data[s], kernel)

        for E, t, ds in self.pool.map(one, range(len(self.data))):   # summed in subject order
            for k in terms:
                terms[k] += t[k]
            out.append(ds)
        return terms, out

    def shape_weights(self) -> np.ndarray:
        """(S K,) the shape prior's weight per beta entry, subject by subject: l_shape' =
        l_shape x (that subject's points) / mm^2, as Personalizer.energy weighs E_shape (17),
        so the joint LM's model of the prior is the prior the energy evaluates."""
        return np.repeat([prior_weight(self.opt.fit.l_shape, max(sum(c), 1))
                          for c in self.counts], self.K)

    def priors(self, state: TrainState, lay: Layout) -> tuple:
        """(shape, pose): the shape prior (17) of every subject (S K,) and the pose barrier
        (18) of every frame's free DOFs (nth,), in the reduced vector's order, as
        engine.solve.priors DiagonalPriors (their weights as Personalizer.energy's)."""
        S, K = len(self.counts), self.K
        sh = shape_prior(state.betas, self.shape_weights().reshape(S, K)[:, 0])
        shape = DiagonalPrior(sh.energy, sh.r.ravel(), sh.J.ravel(), sh.g.ravel(),
                              sh.h.ravel())
        r, J, g = np.zeros(lay.nth), np.zeros(lay.nth), np.zeros(lay.nth)
        energy = 0.0
        for s, c in enumerate(self.counts):
            p = pose_prior(state.thetas[s], self.lo, self.hi,
                           [prior_weight(self.opt.fit.l_pose, n) for n in c])
            sl = slice(lay.th_off[s], lay.th_off[s] + lay.Df * len(c))
            r[sl], J[sl], g[sl] = (p.r[:, self.free].ravel(), p.J[:, self.free].ravel(),
                                   p.g[:, self.free].ravel())
            energy += p.energy
        return shape, DiagonalPrior(energy, r, J, g, J * J)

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
        self.discrete_update(state, "cauchy", only_samples=True)
        return state

    def _initial_thetas(self, init: str) -> list:
        """Every frame's starting pose from the template (initial_state's "auto" / "thorough"
        / "rigid"): a list (S) of (F_s, D) arrays."""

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
                          np.tile(np.eye(3), (B, 1, 1)), weights=self.skin.w0.copy())

    def discrete_update(self, state: TrainState, kernel: str, only_samples=False) -> int:
        """The discrete update (24) of every subject's correspondences, in place; returns
        how many changed."""
        pz = Personalizer(self.model_of(state), self.opt.fit)

        def one(s):
            st = FitState(state.thetas[s], state.betas[s], state.faces[s], state.barys[s])
            n = pz.discrete_update(st, self.data[s], kernel, only_samples=only_samples)
            return n, st.faces, st.barys

        changed = 0
        for s, (n, faces, barys) in enumerate(self.pool.map(one, range(len(self.data)))):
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
        if joint and "model" in stage.free and self.K > 1 and not np.any(state.V[1:]):
            # still at the saddle beta_k V_k = 0 (the model-fixed stages' shape prior
            # drove every beta_k, k >= 2, to 0): spread them again before learning
            rng = np.random.default_rng(self.opt.seed + 1)
            state.betas[:, 1:] = rng.normal(scale=self.opt.beta_spread,
                                            size=state.betas[:, 1:].shape)
        state = self.nonlinear(state, stage, progress, cancel, it0, total, name)
        self.discrete_update(state, stage.kernel)
        E, terms, _ = self.energy(state, stage.kernel, dists=False)
        state.history.append({"stage": state.stage, "name": name, "energy": E,
                              "terms": terms})
        state.stage += 1
        return state

    def nonlinear(self, state, stage: Stage, progress=None, cancel=None, it0: int = 0,
                  total: int = 0, name: str = "") -> TrainState:
        """NonLinear(stage.iterations): a joint LM stage when the stage frees the model or
        the skin weights, else one personalisation per subject. progress(it0 + i, total,
        info) is told about every accepted step (per subject in a subject stage)."""
        if "model" in stage.free or "skin" in stage.free:
            return self._joint_stage(state, stage, progress, cancel, it0, total, name)
        return self._subject_stage(state, stage, progress, cancel, it0, total, name)

    def _subject_stage(self, state, stage, progress, cancel, it0, total, name):
        """NonLinear(N) with the model fixed: one personalisation per subject."""
        pz = Personalizer(self.model_of(state), self.opt.fit)

        def one(s):
            return self._personalize(pz, state, s, stage, it0, total, name, cancel)

        pool = self.pool
        S = len(self.data)
        futs = [pool.submit(one, s) for s in range(S)] if pool.threads > 1 and S > 1 else None
        for s in range(S):
            st, E = futs[s].result() if futs is not None else one(s)   # progress in order
            state.thetas[s], state.betas[s] = st.thetas, st.beta
            state.faces[s], state.barys[s] = st.faces, st.barys
            self._subject_progress(progress, s, S, E, stage, it0, total, name)
        return state

    def _personalize(self, pz: Personalizer, state, s, stage, it0, total, name,
                     cancel) -> tuple:
        """Subject s's NonLinear(N) with the model fixed -> (FitState, energy)."""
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
    def layout(self, model: bool = True, skin: bool = False) -> Layout:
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
                      nV=nV, nL=nL, nw=self.skin.n if skin else 0)

    def linearize(self, state, kernel, lay=None) -> Linearization:
        """The joint LM's Linearization at `state`: every frame's (on the worker threads, in
        (subject, frame) order; see `_linearize_frame`), the ARAP residuals and Jacobian when
        the model is free, the skin prior's when the skin weights are."""

        lay = self.layout() if lay is None else lay
        lin = Linearization(self._linearize_frames(state, kernel, lay), lay,
                            self.weights_of(state))
        if lay.model_free:
            lin.ra, lin.A = arap_residual_jacobian(self.arap, state.V, state.L, state.Rv,
                                                   state.Rb)
        if lay.skin_free:
            lin.rs, lin.Js = self.skin_jacobian(state)
        return lin

    def _linearize_frames(self, state, kernel, lay: Layout) -> list:
        """Every frame's linearisation (_linearize_frame), on the worker threads."""
        model = self.model_of(state)
        wrt = ("theta", "beta") + (("L",) if lay.nV else ()) + (("logw",) if lay.nw else ())
        items = [(s, f) for s, d in enumerate(self.data) for f in range(len(d.points))]
        return self.pool.map(lambda sf: self._linearize_frame(state, model, kernel, lay, wrt, *sf),
                             items)

    def _linearize_frame(self, state, model, kernel, lay, wrt, s, f) -> dict:
        """One frame's residuals, Jacobian pieces and kernel arguments (a dict, read by
        engine.learn.reduced_system's frame_sums and products)."""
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
        # (compiled: engine.learn.reduced_kernels.stencil_rows; tests/engine/train_reference.py has
        # the scipy.sparse product it equals)
        ptr, cols, vals = stencil_rows(stc.idx, np.ascontiguousarray(stc.w),
                                       np.ascontiguousarray(stc.dw), *self._s1,
                                       self.template.n_vertices)
        C9 = sp.csr_matrix((vals, cols, ptr), shape=(3 * N, self.template.n_vertices))
        # dp_m/da_i for the support entries i = (m_i, b_i): (n_w, 3)
        Xw = jac.dP_dlogw[self.skin.m, self.skin.b] if lay.nw else None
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

    def joint_step(self, lin: Linearization, mu: float, priors: tuple, skin_damp=None):
        """One damped Gauss-Newton step of the joint LM -> (delta (n,), u steps per frame,
        predicted decrease) or None (no finite step): engine.learn.reduced_system.joint_step
        with this trainer's frame work and settings. priors: (shape, pose) at the state of
        `lin` (`priors`); skin_damp: a one-element list, the log-weights' extra damping
        factor (adapted there, kept by the caller across iterations)."""
        shape, pose = priors
        return joint_step(lin, mu, shape, pose, self, self.skin,
                          [1.0] if skin_damp is None else skin_damp, self.opt.skin_max_step,
                          self.opt.pcg_iterations, self.opt.pcg_tol, self.pcg_log)

    def _joint_stage(self, state, stage, progress, cancel, it0, total, name):
        """NonLinear(N) over everything: engine.solve.lm over a JointProblem."""
        problem = JointProblem(self, stage.kernel,
                               self.layout(model="model" in stage.free, skin="skin" in stage.free))
        mu0 = self.opt.fit.mu0 if stage.mu0 is None else float(stage.mu0)

        def accepted(it, _n, info):
            if progress is not None:
                progress(it0 + it, total, {"stage": name, **info, "iteration": it0 + it})

        try:
            res = levenberg_marquardt(problem, TrainIterate(state),
                                      LMStage(stage.iterations, mu0, self.opt.fit.tol),
                                      cancel, accepted)
        except Cancelled as exc:
            raise Cancelled(state=exc.state.train, iterations=exc.iterations) from None
        return res.state.train

    # ---- the frame work of a joint step (engine.learn.distributed does it on Dask) ---------
    def frame_sums(self, lin: Linearization, mu: float):
        """The frames' Schur-reduced sums at damping mu (reduced_system.frame_sums)."""
        return frame_sums(lin, mu, self.skin, self.pool)

    def frames_product(self, lin: Linearization, p) -> np.ndarray:
        """The frames' part of the undamped reduced product (reduced_system.frames_product)."""
        return frames_product(lin, p, self.skin, self.pool)

    def frames_u_steps(self, lin: Linearization, x) -> tuple:
        """Every frame's u step for x, and their GN model terms (reduced_system.frames_u_steps)."""
        return frames_u_steps(lin, x, self.skin, self.pool)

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
            alpha = self.skin.alpha(w)
            new_alpha = np.exp(np.minimum(np.log(alpha) + pw, 2.0))
            s_lin = self.skin.rows @ (alpha * (1.0 + pw))
            s_new = self.skin.rows @ new_alpha
            ok = (s_lin > 0) & (s_new > 0)
            fac = np.where(ok, s_lin / np.where(ok, s_new, 1.0), 1.0)
            new.weights = np.zeros_like(w)
            new.weights[self.skin.m, self.skin.b] = new_alpha * fac[self.skin.m]
        return new


@dataclass
class TrainIterate:
    """The joint LM's state (engine.solve.lm): a TrainState and, once evaluated, its energy
    and terms."""

    train: TrainState
    energy: float | None = None
    terms: dict | None = None


@dataclass(frozen=True, eq=False)
class _JointSystem:
    """The joint LM's linearisation at one state: the frames' and the ARAP and skin priors'
    (Linearization), the shape prior and the pose barrier (Trainer.priors)."""

    lin: Linearization
    shape: DiagonalPrior
    pose: DiagonalPrior


class JointProblem(LMProblem):
    """NonLinear(N) with the model (and/or the skin weights) free as an engine.solve.lm
    problem: states are TrainIterates, the linearisation Trainer.linearize's with the priors,
    the step engine.learn.reduced_system.joint_step (u by Schur, PCG on the reduced system).
    An accepted step with the model free gets the exact ARAP rotations for its V_1, L_1
    (never increases E_arap; no other term depends on them). One problem per NonLinear(N):
    it keeps the log-weights' trust-region factor across its iterations, as the loop keeps
    mu."""

    def __init__(self, trainer: Trainer, kernel: str, layout: Layout):
        self.tr, self.kernel, self.lay = trainer, kernel, layout
        self.skin_damp = [1.0]

    def energy(self, it: TrainIterate) -> float:
        if it.energy is None:
            it.energy, it.terms, _ = self.tr.energy(it.train, self.kernel, dists=False)
        return it.energy

    def report(self, it: TrainIterate) -> dict:
        return {"terms": dict(it.terms)}

    def linearise(self, it: TrainIterate) -> _JointSystem:
        lin = self.tr.linearize(it.train, self.kernel, self.lay)
        shape, pose = self.tr.priors(it.train, self.lay)
        return _JointSystem(lin, shape, pose)

    def solve(self, system: _JointSystem, mu: float):
        step = self.tr.joint_step(system.lin, mu, (system.shape, system.pose), self.skin_damp)
        if step is None:
            return None
        x, dus, pred = step
        return (x, dus, system.lin), pred

    def apply(self, it: TrainIterate, step) -> TrainIterate:
        x, dus, lin = step
        return TrainIterate(self.tr._trial(it.train, x, dus, lin))

    def accept(self, it: TrainIterate, trial: TrainIterate) -> tuple:
        self.tr._accept(trial.train)
        if not self.lay.model_free:
            return trial, False
        state = trial.train
        state.Rv, state.Rb = arap_rotations(self.tr.arap, state.V[0], state.L[0])
        terms = dict(trial.terms, arap=self.tr.arap_energy(state))
        return TrainIterate(state, sum(terms.values()), terms), False


# ---- checkpoints: an interrupted run restarts from its last finished LocalOpt --------------
def compile_training_kernels() -> None:
    """Run the fit's kernels and a tiny training (every stage kind of Algorithm 1, one LM
    iteration each) once per process, in the calling thread (engine.core.compile_once)."""
    compile_kernels()
    once("train", _exercise_training)


def _exercise_training() -> None:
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

    path = Path(path)
    if not path.is_file():
        return None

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

    h = hashlib.sha256()
    for frames in subjects:
        for fr in frames:
            h.update(np.ascontiguousarray(fr.points).tobytes())
    h.update(repr(options).encode())
    return h.hexdigest()[:32]
