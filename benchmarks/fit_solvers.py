"""One personalisation problem, three solvers: ours vs scipy least_squares vs pyceres (issue 4).

    python -m benchmarks.fit_solvers [--frames 3] [--points 700] [--scipy-budget 120]
                                     [--no-scipy-fd] [--no-ceres] [--repeat 3]

The problem (identical for every solver): F 2.5D synthetic frames (engine.data.synth, a 'man'
subject seen by a Kinect v2, gestures open/relaxed/pinch/..., --points points each) fitted
with the default model (the template, K = 1), options engine.fit.subject.default_options
(wrist DOFs fixed; zeta = 0.5 along the rays; normal term l_normal = 1e-6). Unknowns: per
frame the free pose DOFs theta_f (27), the shape beta (K), and every point's surface
coordinate u = (v, w). Energy (engine.fit.personalize.Personalizer.energy with kernel "l2"):

    E = sum_f sum_n |M_n (x_n - S(u_n))|^2 + l_n (1 - n_n . S_perp(u_n))^2
        + l_shape' E_shape(beta) + sum_f l_pose' E_pose(theta_f)

i.e. the plain l2 kernel, so the residuals and Jacobians of engine.fit.energy.frame_terms
are exact for every solver (scipy's and Ceres' cost is E / 2; all energies printed are E).
The pose prior enters the external solvers as residuals sqrt(l_pose') viol^2 (Jacobian
2 sqrt(l_pose') viol), the shape prior as sqrt(l_shape') (beta - e_1).

Start: the true poses perturbed (benchmarks._fitdata.perturbed_init: joints N(0, 10 deg),
10 deg global rotation, 1.5 cm), beta = 1, then one discrete update
(Personalizer.discrete_update, u from U_samp). Every solver starts from that same state.

Solvers:
  ours        Personalizer.nonlinear on Stage(repeats=1, iterations=50, kernel="l2"), tol 1e-9:
              LM (Marquardt damping from mu0 = FIT_MU0 = 0.1 of the diagonal, the initial
              damping of the personalisation schedules' stages; Nielsen's update) with u
              eliminated by 2 x 2 Schur complements, block-arrow reduced solve; u walks across
              triangle edges, then every u takes FitOptions.u_steps = 1 damped Gauss-Newton
              step in its own energy before the trial energy is compared (the real solver,
              default options).
  ours-fixed  the same with each u kept in its starting face (steps add to the barycentrics,
              the u refinement is clamped into the face; frame_terms clamps them): exactly
              the problem the external solvers see (a subclass in this file; the engine
              solver always walks).
  scipy-jac   scipy.optimize.least_squares(method="trf", x_scale="jac") with jac= a callable
              returning the analytic sparse Jacobian (CSR, per-point blocks), tr_solver="lsmr";
              scipy-jac-x1 the same with x_scale=1 (scipy's default; slower, lower final E).
  scipy-fd    x_scale="jac" with finite differences ("2-point") and jac_sparsity= the pattern
              (scipy groups the columns: one residual evaluation per group).
              Note: scipy's residuals and Jacobians are our compiled kernels
              (engine.fit.energy.frame_terms), so this compares the solvers, not the models.
  ceres       pyceres, one Python CostFunction per point (parameter blocks theta_f, beta,
              u_n; 4 residuals), one per frame for the pose prior, one for the shape prior;
              Levenberg-Marquardt with SPARSE_NORMAL_CHOLESKY; also SPARSE_SCHUR and
              DENSE_SCHUR (the u blocks eliminated first). The per-point Evaluate calls the
              same compiled kernel (engine.fit.data_term_kernels.terms_kernel) on its one point with
              the frame's level-1 control points and their derivatives cached per pose.
External solvers keep each u's face fixed (they cannot walk across edges), so they solve a
slightly more constrained problem than "ours"; "ours-fixed" is the like-for-like row.

Measure: every solver's energy trace (time, E) (ours: progress callback per accepted
iteration; scipy: every residual evaluation, running minimum; Ceres: IterationCallback).
The headline is LIKE FOR LIKE: ours-fixed against each external solver on the problem they
all solve (every u kept in its starting face), the time each takes to reach the worse of
the two final energies (1 + 0.1 %); ratio = its time / ours-fixed's. Goals (evaluated like
for like): >= 10x faster than scipy (the better of its variants), no slower than pyceres
(SPARSE_NORMAL_CHOLESKY). Secondary, labelled as such: ours with u walking across faces
(the engine's solver, a less constrained problem, so a lower final energy) against the
same runs: the time to E_ref (1 + 0.1 %), E_ref = ours' final energy, or, for a solver
that does not get there, to the worse of the two final energies.

The solver's floor (issue 26, "How"): one scipy.sparse factorisation and solve
(scipy.sparse.linalg.splu) of the same damped normal equations J^T J + mu D, u included
(D = diag(J^T J), mu = FIT_MU0; J the analytic Jacobian above at the start), in SuperLU's
minimum-degree order and in the u-first order (the least fill: each point's 2 x 2 block,
then the poses and beta), the faster of the two, and the J^T J product on its own, each
the best of --repeat; printed with the ratio of one LM iteration (ours-fixed's, and ours',
seconds / iterations) to it. The
reduced system ours solves (u eliminated by 2 x 2 Schur complements: F x 27 pose DOFs plus
K) is dense and tiny, so the full sparse system's factorisation is the cost a general
sparse LM (Ceres' SPARSE_NORMAL_CHOLESKY, scipy with a direct solver) pays per iteration.

Robust kernels (not used in the timed comparison): our Cauchy is rho(s) = sigma^2
log(1 + s / sigma^2) on the squared norm s of a point's whole 3-vector; scipy's
loss="cauchy" with f_scale=C has cost 0.5 C^2 log(1 + f^2 / C^2) per residual *component*,
so it matches E/2 only for a one-component residual (it cannot reproduce a per-point
kernel); Ceres' CauchyLoss(a) is rho(s) = a^2 log(1 + s / a^2) on a residual *block*'s
squared norm (cost 0.5 rho), so CauchyLoss(sigma) on a point's 3-residual data block and
CauchyLoss(sqrt(l_normal) sigma_n) on its normal block reproduce E/2 exactly.

Timing: every solver (ours, ours-fixed, scipy-jac, scipy-jac-x1, scipy-fd, each Ceres
linear solver) runs --repeat (3) times. The traces are deterministic (every run does the
same computation), so each time to a target is the least over a solver's runs: the run
least disturbed up to that point (on a shared machine a 15 ms stretch is hit by other work
as often as a 1 s one is, so picking one run by its total time mismeasures the short
times). The ratios with only the run of least total time kept are printed and emitted too
(kept_run_*). One core (pinned), one thread per pool, Ceres num_threads = 1. Prints one
JSON line at the end.
"""
import argparse  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
import scipy.sparse as sp  # noqa: E402
from scipy.optimize import least_squares  # noqa: E402

from benchmarks._common import emit, header, load_report, pin_one_core  # first: thread env
from benchmarks._fitdata import perturbed_init, synthetic_frame, synthetic_subject, true_pose  # noqa: E402
from handstudio.engine.fit.energy import frame_terms  # noqa: E402
from handstudio.engine.fit.data_term_kernels import KERNEL_ID, terms_kernel  # noqa: E402
from handstudio.engine.fit.personalize import FitState, Personalizer, make_frames  # noqa: E402
from handstudio.engine.fit.schedules import FIT_MU0, Stage
from handstudio.engine.fit.subject import default_options  # noqa: E402
from handstudio.engine.model.kinematics import pose_jacobians, pose_vertices  # noqa: E402
from handstudio.engine.solve.priors import limit_violation  # noqa: E402
from handstudio.engine.model.template import load_template  # noqa: E402  (the template, K = 1: what these measure is the solver)

GESTURES = ("open", "relaxed", "pinch", "point", "peace", "fist")
REL = 1e-3           # "the same energy": within 0.1 %
GOAL_SCIPY = 10.0    # ours at least 10x faster than scipy
GOAL_CERES = 1.0     # and no slower than pyceres


class FixedFacePersonalizer(Personalizer):
    """Our solver with every u held in its face (no walking): the external solvers' problem."""

    walk_u = False  # u steps add to the barycentrics; the u refinement is clamped into the face


# ---------------------------------------------------------------------------------------
# the problem as a flat vector (for scipy) and its pieces
# ---------------------------------------------------------------------------------------
class Problem:
    """x = [theta_free_1 .. theta_free_F, beta, u_1 .. u_N]; r = [data+normal rows per frame
    (4 per point), pose-prior rows (Df per frame), shape-prior rows (K)]; sum r^2 = E."""

    def __init__(self, pz: Personalizer, data, state0: FitState):
        self.pz, self.data, self.model = pz, data, pz.model
        self.state0 = state0.copy()
        self.free = pz.free_theta
        self.F = len(data.points)
        self.Df = int(self.free.sum())
        self.K = self.model.K
        self.Ns = [len(p) for p in data.points]
        self.N = sum(self.Ns)
        self.faces = [f.copy() for f in state0.faces]
        self.tw = [pz.term_weights("l2", c) for c in data.has_camera]
        self.ls, self.lp = pz.prior_weights(data)
        self.R = 4 if (pz.opt.use_normals and all(n is not None for n in data.normals)) else 3
        self.n_x = self.F * self.Df + self.K + 2 * self.N
        self.n_r = self.R * self.N + self.F * self.Df + self.K
        self.u_off = np.cumsum([0] + self.Ns)
        self._pattern()

    # -- vector <-> state
    def x0(self):
        s = self.state0
        parts = [s.thetas[f][self.free] for f in range(self.F)] + [s.beta]
        parts += [b.ravel() for b in s.barys]
        return np.concatenate(parts)

    def unpack(self, x):
        th = self.state0.thetas.copy()
        for f in range(self.F):
            th[f, self.free] = x[f * self.Df:(f + 1) * self.Df]
        o = self.F * self.Df
        beta = x[o:o + self.K].copy()
        u = x[o + self.K:].reshape(-1, 2)
        barys = [u[self.u_off[f]:self.u_off[f + 1]].copy() for f in range(self.F)]
        return FitState(th, beta, [f.copy() for f in self.faces], barys)

    def energy(self, x) -> float:
        return float(self.pz.energy(self.unpack(x), self.data, "l2")[0])

    # -- residuals
    def _prior_rows(self, st):
        rows, jac = [], []
        for f in range(self.F):
            viol = limit_violation(st.thetas[f], self.pz.lo, self.pz.hi)[self.free]
            s = np.sqrt(self.lp[f])
            rows.append(s * viol ** 2)
            jac.append(2.0 * s * viol)
        b = st.beta.copy()
        b[0] -= 1.0
        rows.append(np.sqrt(self.ls) * b)
        return np.concatenate(rows), np.concatenate(jac)

    def residuals(self, x):
        st = self.unpack(x)
        out = []
        for f in range(self.F):
            P = pose_vertices(self.model, st.thetas[f], st.beta)
            t = frame_terms(self.pz.surf, P, st.faces[f], st.barys[f], self.data.points[f],
                            self.data.normals[f], self.data.rays[f], self.tw[f],
                            use_normals=self.pz.opt.use_normals)
            out.append(t.r.ravel())
        out.append(self._prior_rows(st)[0])
        return np.concatenate(out)

    def jacobian(self, x):
        st = self.unpack(x)
        vals = []
        for f in range(self.F):
            jac = pose_jacobians(self.model, st.thetas[f], st.beta, wrt=("theta", "beta"))
            dP = np.concatenate([jac.dP_dtheta[:, :, self.free], jac.dP_dbeta], axis=2)
            t = frame_terms(self.pz.surf, jac.P, st.faces[f], st.barys[f], self.data.points[f],
                            self.data.normals[f], self.data.rays[f], self.tw[f], dP_dx=dP,
                            use_normals=self.pz.opt.use_normals)
            vals.append(np.concatenate([t.Jx, t.Ju], axis=2).ravel())   # (N, R, Df+K+2)
        _, jp = self._prior_rows(st)
        vals.append(jp)
        vals.append(np.full(self.K, np.sqrt(self.ls)))
        v = np.concatenate(vals)
        return sp.csr_matrix((v[self._perm], self._indices, self._indptr), shape=(self.n_r, self.n_x))

    def _pattern(self):
        """COO pattern in the order `jacobian` produces values, and its CSR permutation."""
        rows, cols = [], []
        r0 = 0
        W = self.Df + self.K + 2
        for f in range(self.F):
            N = self.Ns[f]
            n = np.arange(N)
            rr = r0 + self.R * n[:, None] + np.arange(self.R)[None, :]          # (N, R)
            gcols = np.concatenate([f * self.Df + np.arange(self.Df),
                                    self.F * self.Df + np.arange(self.K)])
            ucols = self.F * self.Df + self.K + 2 * (self.u_off[f] + n)          # (N,)
            c = np.empty((N, self.R, W), np.int64)
            c[:, :, :self.Df + self.K] = gcols[None, None, :]
            c[:, :, self.Df + self.K] = ucols[:, None]
            c[:, :, self.Df + self.K + 1] = ucols[:, None] + 1
            rows.append(np.broadcast_to(rr[:, :, None], c.shape).ravel())
            cols.append(c.ravel())
            r0 += self.R * N
        d = np.arange(self.F * self.Df)
        rows.append(r0 + d)
        cols.append(d)
        r0 += self.F * self.Df
        k = np.arange(self.K)
        rows.append(r0 + k)
        cols.append(self.F * self.Df + k)
        rows, cols = np.concatenate(rows), np.concatenate(cols)
        order = np.arange(len(rows), dtype=float) + 1.0      # +1: no explicit zero is dropped
        A = sp.csr_matrix((order, (rows, cols)), shape=(self.n_r, self.n_x))
        A.sort_indices()
        self._perm = A.data.astype(np.int64) - 1
        self._indices, self._indptr = A.indices.copy(), A.indptr.copy()
        self.sparsity = sp.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(self.n_r, self.n_x))


# ---------------------------------------------------------------------------------------
# solvers
# ---------------------------------------------------------------------------------------
def run_ours(pz, data, state0, iterations=50):
    st = state0.copy()
    E0 = float(pz.energy(st, data, "l2")[0])
    trace = []
    t0 = time.perf_counter()

    def progress(step, total, info):
        trace.append((time.perf_counter() - t0, float(info["energy"])))

    stage = Stage(repeats=1, iterations=iterations, kernel="l2", free=("theta", "beta"),
                  mu0=FIT_MU0)
    st, E, it, reason = pz.nonlinear(st, data, stage, 0, [], progress=progress)
    dt = time.perf_counter() - t0
    return {"trace": [(0.0, E0)] + trace, "energy": float(E), "seconds": dt, "iterations": it,
            "reason": reason}


def run_scipy(prob: Problem, budget_s: float, fd: bool, x_scale="jac"):
    trace = []
    t0 = time.perf_counter()

    class Budget(Exception):
        pass

    def fun(x):
        if time.perf_counter() - t0 > budget_s:
            raise Budget()
        r = prob.residuals(x)
        trace.append((time.perf_counter() - t0, float(r @ r)))
        return r

    kw = dict(method="trf", x_scale=x_scale, ftol=1e-12, xtol=1e-12, gtol=1e-12, max_nfev=100000)
    if fd:
        kw.update(jac="2-point", jac_sparsity=prob.sparsity)
    else:
        kw.update(jac=lambda x: prob.jacobian(x), tr_solver="lsmr")
    stopped = "converged"
    nfev = njev = None
    try:
        res = least_squares(fun, prob.x0(), **kw)
        nfev, njev, status = res.nfev, res.njev, res.status
        stopped = f"status {status}: {res.message}"
    except Budget:
        stopped = f"time budget {budget_s:.0f} s"
    dt = time.perf_counter() - t0
    # the running minimum of the evaluated energies is what the solver has reached so far
    # (with finite differences some evaluations are at x + h e_J, h ~ 1e-8: no difference
    # that matters at a 0.1 % tolerance)
    best = []
    m = np.inf
    for t, e in trace:
        m = min(m, e)
        best.append((t, m))
    return {"trace": best, "energy": best[-1][1] if best else np.inf, "seconds": dt,
            "nfev": nfev if nfev is not None else len(trace), "njev": njev, "reason": stopped}


def run_ceres(prob: Problem, solver_type: str, max_iterations=200):
    import pyceres

    pz, data, model = prob.pz, prob.data, prob.model
    surf = pz.surf
    kargs = surf._kernel_args()
    st0 = prob.state0
    free = prob.free
    Df, K = prob.Df, prob.K
    R = prob.R
    X = Df + K
    thetas = [st0.thetas[f][free].copy() for f in range(prob.F)]
    beta = st0.beta.copy()
    us = [[st0.barys[f][n].copy() for n in range(prob.Ns[f])] for f in range(prob.F)]

    class FrameCache:
        """Level-1 control points (and their derivatives) of frame f at one (theta, beta)."""

        def __init__(self, f):
            self.f = f
            self.key = None
            self.key_j = None
            self.P1 = None
            self.dP1 = np.zeros((1, 3, X))

        def get(self, th_free, b, want_jac):
            key = th_free.tobytes() + b.tobytes()
            if want_jac:
                if key != self.key_j:
                    th = st0.thetas[self.f].copy()
                    th[free] = th_free
                    jac = pose_jacobians(model, th, b, wrt=("theta", "beta"))
                    dP = np.concatenate([jac.dP_dtheta[:, :, free], jac.dP_dbeta], axis=2)
                    self.P1 = np.ascontiguousarray(surf.refine(jac.P))
                    M = len(dP)
                    self.dP1 = np.ascontiguousarray(
                        np.asarray(surf.S1 @ dP.reshape(M, 3 * X)).reshape(-1, 3, X))
                    self.key = self.key_j = key
            elif key != self.key:
                th = st0.thetas[self.f].copy()
                th[free] = th_free
                self.P1 = np.ascontiguousarray(surf.refine(pose_vertices(model, th, b)))
                self.key = key
                self.key_j = None
            return self.P1, self.dP1

    caches = [FrameCache(f) for f in range(prob.F)]
    nrm_dummy = np.zeros((1, 3))

    class PointCost(pyceres.CostFunction):
        def __init__(self, f, n):
            super().__init__()
            self.set_num_residuals(R)
            self.set_parameter_block_sizes([Df, K, 2])
            tw = prob.tw[f]
            self.cache = caches[f]
            self.face = np.array([prob.faces[f][n]], np.int64)
            self.pts = np.ascontiguousarray(data.points[f][n:n + 1])
            self.nrm = (np.ascontiguousarray(data.normals[f][n:n + 1]) if R == 4 else nrm_dummy)
            self.Mn = np.ascontiguousarray(data.rays[f][n:n + 1])
            self.consts = (KERNEL_ID["l2"], float(tw.sigma), float(tw.sigma_n),
                           float(tw.l_normal), R == 4)
            self.e, self.d = np.empty(1), np.empty(1)
            self.r = np.zeros((1, R))
            self.Ju = np.zeros((1, R, 2))
            self.Jx = np.zeros((1, R, X))
            self.Ju0 = np.zeros((1, R, 2))
            self.Jx0 = np.zeros((1, R, 0))

        def Evaluate(self, params, residuals, jacobians):
            want = jacobians is not None
            P1, dP1 = self.cache.get(params[0], params[1], want)
            face, bary = surf._check_u(self.face, params[2])
            kid, sg, sgn, ln, use_n = self.consts
            if want:
                terms_kernel(face, bary, *kargs, P1, dP1, self.pts, self.nrm, self.Mn, kid, sg,
                             sgn, ln, use_n, True, self.e, self.d, self.r, self.Ju, self.Jx,
                             False, self._G)
                if jacobians[0] is not None:
                    jacobians[0][:] = self.Jx[0, :, :Df].ravel()
                if jacobians[1] is not None:
                    jacobians[1][:] = self.Jx[0, :, Df:].ravel()
                if jacobians[2] is not None:
                    jacobians[2][:] = self.Ju[0].ravel()
            else:
                terms_kernel(face, bary, *kargs, P1, self.dP1_empty(), self.pts, self.nrm,
                             self.Mn, kid, sg, sgn, ln, use_n, False, self.e, self.d, self.r,
                             self.Ju0, self.Jx0, False, self._G)
            residuals[:] = self.r[0]
            return True

        _empty = np.zeros((1, 3, 0))
        _G = np.zeros((1, 4, 3, 3))  # the kernel's optional dr/d(S, S_v, S_w) output (unused)

        def dP1_empty(self):
            return self._empty

    class PoseCost(pyceres.CostFunction):
        def __init__(self, f):
            super().__init__()
            self.set_num_residuals(Df)
            self.set_parameter_block_sizes([Df])
            self.f = f
            self.s = np.sqrt(prob.lp[f])

        def Evaluate(self, params, residuals, jacobians):
            th = st0.thetas[self.f].copy()
            th[free] = params[0]
            viol = limit_violation(th, pz.lo, pz.hi)[free]
            residuals[:] = self.s * viol ** 2
            if jacobians is not None and jacobians[0] is not None:
                jacobians[0][:] = np.diag(2.0 * self.s * viol).ravel()
            return True

    class ShapeCost(pyceres.CostFunction):
        def __init__(self):
            super().__init__()
            self.set_num_residuals(K)
            self.set_parameter_block_sizes([K])
            self.s = np.sqrt(prob.ls)

        def Evaluate(self, params, residuals, jacobians):
            b = params[0].copy()
            b[0] -= 1.0
            residuals[:] = self.s * b
            if jacobians is not None and jacobians[0] is not None:
                jacobians[0][:] = (self.s * np.eye(K)).ravel()
            return True

    t_build = time.perf_counter()
    problem = pyceres.Problem()
    costs = []
    for f in range(prob.F):
        for n in range(prob.Ns[f]):
            c = PointCost(f, n)
            costs.append(c)
            problem.add_residual_block(c, None, [thetas[f], beta, us[f][n]])
        c = PoseCost(f)
        costs.append(c)
        problem.add_residual_block(c, None, [thetas[f]])
    c = ShapeCost()
    costs.append(c)
    problem.add_residual_block(c, None, [beta])
    t_build = time.perf_counter() - t_build

    opts = pyceres.SolverOptions()
    opts.linear_solver_type = getattr(pyceres.LinearSolverType, solver_type)
    opts.minimizer_progress_to_stdout = False
    opts.max_num_iterations = max_iterations
    opts.num_threads = 1
    opts.function_tolerance = 1e-12
    opts.gradient_tolerance = 1e-14
    opts.parameter_tolerance = 1e-12
    trace = []
    t0 = [0.0]

    class CB(pyceres.IterationCallback):
        def __call__(self, s):
            trace.append((time.perf_counter() - t0[0], 2.0 * float(s.cost)))
            return pyceres.CallbackReturnType.SOLVER_CONTINUE

    cb = CB()
    opts.callbacks = [cb]
    summary = pyceres.SolverSummary()
    t0[0] = time.perf_counter()
    pyceres.solve(opts, problem, summary)
    dt = time.perf_counter() - t0[0]
    best, m = [], np.inf
    for t, e in trace:
        m = min(m, e)
        best.append((t, m))
    x = np.concatenate([*thetas, beta, *[u for uf in us for u in uf]])
    E_check = prob.energy(x)
    return {"trace": best, "energy": best[-1][1], "energy_recomputed": E_check, "seconds": dt,
            "build_s": t_build, "iterations": summary.num_successful_steps + summary.num_unsuccessful_steps,
            "reason": str(summary.termination_type).split(".")[-1],
            "ceres_linear_solver_s": summary.linear_solver_time_in_seconds,
            "ceres_residual_eval_s": summary.residual_evaluation_time_in_seconds,
            "ceres_jacobian_eval_s": summary.jacobian_evaluation_time_in_seconds,
            "ceres_total_s": summary.total_time_in_seconds}


def factorisation_floor(prob: Problem, repeat: int) -> dict:
    """Best-of-`repeat` seconds of one sparse factorisation + solve of the damped normal
    equations (J^T J + mu D) dx = -J^T r with u included, and of forming J^T J, at x0.
    Two orderings (SuperLU, scipy.sparse.linalg.splu): its minimum-degree one (MMD on
    A^T + A) and the u-first elimination order (every point's 2 x 2 block first, then the
    poses and beta, the order a Schur complement eliminates in: the least fill); the floor
    is the faster."""
    from scipy.sparse.linalg import splu

    x = prob.x0()
    J = prob.jacobian(x)
    r = prob.residuals(x)
    t_jtj = []
    for _ in range(repeat):
        t = time.perf_counter()
        H = (J.T @ J).tocsc()
        t_jtj.append(time.perf_counter() - t)
    d = H.diagonal()
    Hd = (H + sp.diags(FIT_MU0 * np.maximum(d, 1e-12 * d.max()))).tocsc()
    g = J.T @ r
    n_x = Hd.shape[0]
    n_g = prob.F * prob.Df + prob.K
    u_first = np.concatenate([np.arange(n_g, n_x), np.arange(n_g)])
    Hp = Hd[u_first][:, u_first].tocsc()
    out = {"unknowns": int(n_x), "nnz": int(Hd.nnz), "jtj_s": min(t_jtj)}
    steps = []
    for name, A, kw in (("mmd", Hd, {"permc_spec": "MMD_AT_PLUS_A"}),
                        ("u_first", Hp, {"permc_spec": "NATURAL", "diag_pivot_thresh": 0.0,
                                         "options": {"SymmetricMode": True}})):
        ts = []
        for _ in range(repeat):
            t = time.perf_counter()
            lu = splu(A, **kw)
            dx = lu.solve(-(g if name == "mmd" else g[u_first]))
            ts.append(time.perf_counter() - t)
        out[f"{name}_factor_solve_s"] = min(ts)
        out[f"{name}_factor_nnz"] = int(lu.L.nnz + lu.U.nnz)
        steps.append(dx if name == "mmd" else dx[np.argsort(u_first)])
    out["orderings_agree"] = bool(np.allclose(steps[0], steps[1], rtol=1e-6,
                                              atol=1e-9 * np.abs(steps[0]).max()))
    out["factor_solve_s"] = min(out["mmd_factor_solve_s"], out["u_first_factor_solve_s"])
    return out


def time_to(trace, target):
    for t, e in trace:
        if e <= target:
            return t
    return None


def time_to_best(r, target):
    """Least time to `target` over a solver's repeated runs (their traces are the same
    computation; each time is taken from the run least disturbed up to that point)."""
    ts = [t for t in (time_to(tr, target) for tr in r.get("traces", [r["trace"]])) if t is not None]
    return min(ts) if ts else None


def time_to_kept(r, target):
    """Time to `target` in the one run kept for a solver (least total time)."""
    return time_to(r["trace"], target)


def build(n_frames, n_points, seed):
    model = load_template()
    _, true_model, _ = synthetic_subject(seed, "man")
    opts = default_options(model, tol=1e-9)
    frames, th0 = [], []
    for f in range(n_frames):
        th = true_pose(true_model, 1000 * seed + f, GESTURES[f % len(GESTURES)])
        frames.append(synthetic_frame(true_model, th, n_points, seed=f))
        th0.append(perturbed_init(model, th, 10.0, 10.0, 0.015, seed=200 + f))
    pz = Personalizer(model, opts)
    pzf = FixedFacePersonalizer(model, opts)
    data = make_frames(frames, opts.zeta_camera)
    st = FitState(np.array(th0), model.default_beta(), [None] * n_frames, [None] * n_frames)
    pz.discrete_update(st, data, "l2", only_samples=True)
    return model, pz, pzf, data, st


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=3)
    ap.add_argument("--points", type=int, default=700)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--iterations", type=int, default=50)
    ap.add_argument("--repeat", type=int, default=3,
                    help="runs of every solver (each time to a target: the least over them)")
    ap.add_argument("--scipy-budget", type=float, default=120.0, help="seconds per scipy run")
    ap.add_argument("--no-scipy-fd", action="store_true")
    ap.add_argument("--no-ceres", action="store_true")
    ap.add_argument("--ceres-schur", action="store_true", help="also SPARSE_SCHUR, DENSE_SCHUR")
    args = ap.parse_args(argv)
    pin = pin_one_core()
    header("fit_solvers", pin)
    load0 = load_report()
    model, pz, pzf, data, st0 = build(args.frames, args.points, args.seed)
    prob = Problem(pz, data, st0)
    E0 = float(pz.energy(st0, data, "l2")[0])
    print(f"problem: {prob.F} frames x {prob.Ns} points, {prob.n_x} unknowns "
          f"({prob.F} x {prob.Df} pose, {prob.K} shape, {2 * prob.N} correspondence), "
          f"{prob.n_r} residuals; start energy {E0:.6e} (x0 check {prob.energy(prob.x0()):.6e})")
    r0 = prob.residuals(prob.x0())
    print(f"residual check: sum r^2 = {r0 @ r0:.6e} (= E)")
    # warm-up (numba, operators), then the timed runs: every solver --repeat times
    run_ours(pz, data, st0, 2)
    run_ours(pzf, data, st0, 2)
    prob.jacobian(prob.x0())
    rep = args.repeat

    def keep(name, runs, line):
        r = min(runs, key=lambda q: q["seconds"])
        r["seconds_all"] = [round(q["seconds"], 4) for q in runs]
        r["traces"] = [q["trace"] for q in runs]
        results[name] = r
        print(line(r), flush=True)

    results = {}
    for name, p in (("ours", pz), ("ours-fixed", pzf)):
        keep(name, [run_ours(p, data, st0, args.iterations) for _ in range(rep)],
             lambda r, name=name: f"{name}: E {r['energy']:.6e} after {r['iterations']} it "
                                  f"({r['reason']}), {r['seconds']:.3f} s (runs: {r['seconds_all']})")
    E_ref = results["ours"]["energy"]
    E_fix = results["ours-fixed"]["energy"]
    print(f"E_ref = ours' final energy {E_ref:.6e}; ours-fixed's (u kept in its face, the "
          f"external solvers' problem) {E_fix:.6e}")
    for name, xs in (("scipy-jac", "jac"), ("scipy-jac-x1", 1.0)):
        keep(name, [run_scipy(prob, args.scipy_budget, fd=False, x_scale=xs) for _ in range(rep)],
             lambda r, xs=xs: f"scipy trf, analytic sparse jac (lsmr), x_scale={xs!r}: E "
                              f"{r['energy']:.6e}, {r['seconds']:.2f} s (runs: {r['seconds_all']}), "
                              f"nfev {r['nfev']}, {r['reason']}")
    if not args.no_scipy_fd:
        keep("scipy-fd", [run_scipy(prob, args.scipy_budget, fd=True) for _ in range(rep)],
             lambda r: f"scipy trf, 2-point FD with jac_sparsity (lsmr): E {r['energy']:.6e}, "
                       f"{r['seconds']:.2f} s (runs: {r['seconds_all']}), nfev {r['nfev']}, "
                       f"{r['reason']}")
    if not args.no_ceres:
        kinds = ["SPARSE_NORMAL_CHOLESKY"] + (["SPARSE_SCHUR", "DENSE_SCHUR"] if args.ceres_schur else [])
        for kind in kinds:
            try:
                runs = [run_ceres(prob, kind) for _ in range(rep)]
            except Exception as exc:  # noqa: BLE001 - report and go on
                print(f"ceres {kind}: failed: {exc!r}")
                continue
            keep(f"ceres-{kind}", runs,
                 lambda r, kind=kind: f"ceres {kind}: E {r['energy']:.6e} (recomputed "
                 f"{r['energy_recomputed']:.6e}), {r['seconds']:.2f} s (runs: {r['seconds_all']}; "
                 f"{r['iterations']} it, {r['reason']}; setup {r['build_s']:.2f} s; inside Ceres: "
                 f"linear solver {r['ceres_linear_solver_s']:.3f} s, residual eval "
                 f"{r['ceres_residual_eval_s']:.3f} s, jacobian eval "
                 f"{r['ceres_jacobian_eval_s']:.3f} s)")
    # the factorisation floor
    floor = factorisation_floor(prob, rep)
    it_fixed = results["ours-fixed"]["seconds"] / max(results["ours-fixed"]["iterations"], 1)
    it_ours = results["ours"]["seconds"] / max(results["ours"]["iterations"], 1)
    floor["ours_fixed_s_per_iteration"] = it_fixed
    floor["ours_s_per_iteration"] = it_ours
    floor["ratio_iteration_over_factorisation"] = round(it_fixed / floor["factor_solve_s"], 2)
    floor["ratio_ours_iteration_over_factorisation"] = round(it_ours / floor["factor_solve_s"], 2)
    print(f"floor: one sparse factorisation + solve of the damped normal equations "
          f"({floor['unknowns']} unknowns, {floor['nnz']} nonzeros): u-first order "
          f"{1e3 * floor['u_first_factor_solve_s']:.2f} ms ({floor['u_first_factor_nnz']} in the "
          f"factors), SuperLU's MMD {1e3 * floor['mmd_factor_solve_s']:.2f} ms "
          f"({floor['mmd_factor_nnz']}); J^T J alone {1e3 * floor['jtj_s']:.2f} ms; one LM "
          f"iteration: ours-fixed {1e3 * it_fixed:.2f} ms = x"
          f"{floor['ratio_iteration_over_factorisation']} the faster factorisation, ours "
          f"{1e3 * it_ours:.2f} ms = x{floor['ratio_ours_iteration_over_factorisation']}")

    def make_table(tt, show):
        t_ours = tt(results["ours"], E_ref * (1 + REL))
        table = {}
        for name, r in results.items():
            t_ref = tt(r, E_ref * (1 + REL))
            common = max(E_ref, r["energy"]) * (1 + REL)
            t_c = tt(r, common)
            t_c_ours = tt(results["ours"], common)
            common_f = max(E_fix, r["energy"]) * (1 + REL)
            t_f = tt(r, common_f)
            t_f_ours = tt(results["ours-fixed"], common_f)
            row = {"final_energy": r["energy"], "final_over_ref": r["energy"] / E_ref,
                   "final_over_fixed": r["energy"] / E_fix,
                   "seconds": round(r["seconds"], 4),
                   "fixed_target": common_f,
                   "t_to_fixed_target_s": None if t_f is None else round(t_f, 4),
                   "ours_fixed_t_to_fixed_target_s": None if t_f_ours is None else round(t_f_ours, 4),
                   "ratio_like_for_like": (None if (t_f is None or not t_f_ours)
                                           else round(t_f / t_f_ours, 2)),
                   "walking_t_to_ref_s": None if t_ref is None else round(t_ref, 4),
                   "walking_ratio_to_ref": (None if (t_ref is None or not t_ours)
                                            else round(t_ref / t_ours, 2)),
                   "walking_common_target": common,
                   "walking_t_to_common_s": None if t_c is None else round(t_c, 4),
                   "walking_ours_t_to_common_s": None if t_c_ours is None else round(t_c_ours, 4),
                   "walking_ratio_common": (None if (t_c is None or not t_c_ours)
                                            else round(t_c / t_c_ours, 2))}
            for k in ("iterations", "nfev", "reason", "build_s", "ceres_linear_solver_s",
                      "ceres_residual_eval_s", "ceres_jacobian_eval_s", "energy_recomputed",
                      "seconds_all"):
                if k in r:
                    row[k] = r[k]
            table[name] = row
            if show:
                print(f"  {name:28s} final E / ours-fixed's {row['final_over_fixed']:.4f}: to "
                      f"max(E_fixed, own final) {row['t_to_fixed_target_s']} s vs ours-fixed "
                      f"{row['ours_fixed_t_to_fixed_target_s']} s (like for like x"
                      f"{row['ratio_like_for_like']}) | secondary, vs ours with u walking: "
                      f"E/E_ref {row['final_over_ref']:.4f}, to max(E_ref, own final) "
                      f"{row['walking_t_to_common_s']} s vs {row['walking_ours_t_to_common_s']} s "
                      f"(x{row['walking_ratio_common']})")
        return table

    def summary(table):
        def walking(name):
            row = table.get(name)
            if row is None:
                return None
            return (row["walking_ratio_to_ref"] if row["walking_ratio_to_ref"] is not None
                    else row["walking_ratio_common"])

        def lfl(name):
            row = table.get(name)
            return None if row is None else row["ratio_like_for_like"]

        names = ("scipy-jac", "scipy-jac-x1", "scipy-fd")
        l_scipy = [x for x in (lfl(n) for n in names) if x is not None]
        w_scipy = [x for x in (walking(n) for n in names) if x is not None]
        return (min(l_scipy) if l_scipy else None, lfl("ceres-SPARSE_NORMAL_CHOLESKY"),
                min(w_scipy) if w_scipy else None, walking("ceres-SPARSE_NORMAL_CHOLESKY"))

    table = make_table(time_to_best, True)
    l_scipy, l_ceres, w_scipy, w_ceres = summary(table)
    k_l_scipy, k_l_ceres, k_w_scipy, k_w_ceres = summary(make_table(time_to_kept, False))
    met_scipy = bool(l_scipy is not None and l_scipy >= GOAL_SCIPY)
    met_ceres = bool(l_ceres is not None and l_ceres >= GOAL_CERES)
    print(f"HEADLINE, like for like (every solver keeps each u in its starting face; ours-fixed, "
          f"{rep} runs each): {l_scipy}x scipy (goal >= {GOAL_SCIPY}x: "
          f"{'met' if met_scipy else 'NOT met'}), {l_ceres}x pyceres SPARSE_NORMAL_CHOLESKY "
          f"(goal >= {GOAL_CERES}x: {'met' if met_ceres else 'NOT met'})")
    print(f"secondary, NOT like for like (ours' u walks across faces, a less constrained "
          f"problem than the external solvers'): {w_scipy}x scipy, {w_ceres}x pyceres")
    print(f"with the times of the one run kept per solver (least total time): like for like "
          f"scipy x{k_l_scipy}, pyceres x{k_l_ceres}; walking scipy x{k_w_scipy}, pyceres "
          f"x{k_w_ceres}")
    load1 = load_report()
    print(f"load average after: {load1['loadavg']}")
    emit({"benchmark": "fit_solvers", "frames": prob.F, "points": prob.Ns, "unknowns": prob.n_x,
          "residuals": prob.n_r, "kernel": "l2", "start_energy": E0, "ref_energy": E_ref,
          "fixed_energy": E_fix, "repeat": rep,
          "pinned_cpu": pin["pinned_cpu"], "loadavg_before": load0["loadavg"],
          "loadavg_after": load1["loadavg"],
          "ours_s": table["ours"]["seconds"], "ours_fixed_s": table["ours-fixed"]["seconds"],
          "like_for_like_ratio_scipy": l_scipy, "like_for_like_ratio_ceres": l_ceres,
          "goal_scipy_10x_met": met_scipy, "goal_ceres_met": met_ceres,
          "goal_met": bool(met_scipy and met_ceres),
          "walking_ratio_scipy_over_ours": w_scipy, "walking_ratio_ceres_over_ours": w_ceres,
          "kept_run_like_for_like_ratio_scipy": k_l_scipy,
          "kept_run_like_for_like_ratio_ceres": k_l_ceres,
          "kept_run_walking_ratio_scipy": k_w_scipy, "kept_run_walking_ratio_ceres": k_w_ceres,
          "floor": floor, "solvers": table})


if __name__ == "__main__":
    main()
