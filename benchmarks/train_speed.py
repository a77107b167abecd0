"""One LM iteration of the training problem (model free): ours vs scipy least_squares (issue 5).

    python -m benchmarks.train_speed [--scales 2x2x300,3x3x500] [--K 5] [--iterations 3]
                                     [--paper | --no-paper] [--no-paper-scipy]
                                     [--algorithm1 SxFxN] [--algorithm1-poses both]
                                     [--threads 2] [--scipy-max-gib 14]
                                     [--lsmr-maxiter 20] [--lsmr-tol 1e-3] [--lsmr-default]

The problem (identical for both solvers; engine.learn.trainer.Trainer's joint stage with the model
free, Stage(1, n, "l2", ("theta", "beta", "model"))): S synthetic subjects (engine.data.synth:
make_subject, each with its own hidden shape) x F 2.5D Kinect v2 frames (make_frame) x N
points, the template as the initial model with K components (V_1, L_1 = template, the
others zero, a seeded spread of beta_k, k >= 2, as Trainer.initial_state), the frames'
poses from their true values, U by a discrete update. Unknowns: every frame's free pose
DOFs theta_sf (27), every subject's beta_s (K), the model V (K, M, 3) and L (K, B, 3), and
every point's u (2). Residuals, plain l2 kernel (so the IRLS residuals and Jacobians of
engine.fit.energy.frame_terms are exact for both solvers):
    4 per point  (engine.fit.energy.frame_terms: M_n (x_n - S(u_n)) and the normal term)
    ARAP         (12)-(16) as engine.learn.arap's linear residuals A x - c(R), rotations held at
                 the state's (ours updates them exactly after an accepted step)
    shape prior  sqrt(l_shape') (beta_s - e_1), pose prior sqrt(l_pose') viol^2 per DOF.

Solvers, one iteration each: the same unit of work on both sides, a linearisation, its
linear solve(s) and the trial evaluations until a step is accepted.
  ours   Trainer.nonlinear (joint stage): u eliminated by 2x2 Schur complements, the reduced system
         over (theta, beta, V, L) by matrix-free PCG (Ceres' ITERATIVE_SCHUR); seconds per
         accepted step = wall time of `--iterations` attempts / the accepted ones (a rejected
         attempt reuses the linearisation with more damping; seconds per attempt are
         reported too).
  scipy  scipy.optimize.least_squares(method="trf", tr_solver="lsmr", x_scale="jac") with
         jac = the analytic sparse Jacobian (CSR; the same residuals, the same sparsity),
         each u kept in its starting face (scipy cannot walk across triangle edges; frame_terms
         clamps the barycentrics into the face). Seconds per iteration as trf counts them
         (one line per Jacobian in its verbose output): the time from the first to the last
         Jacobian evaluation over their number minus one; each holds a Jacobian, one lsmr
         solve and the trials until a step is accepted (trf retries a rejected step in its
         2-D subspace with a smaller radius, without a new lsmr solve). The Jacobian, trial
         and lsmr + trf parts are reported, and seconds per trial (the figure versions
         before reported as scipy's iteration, against ours per attempt; kept as
         ratio_per_trial).
  Ratio = scipy per iteration / ours per accepted step at each scale where scipy was run,
  like for like: ours on one thread, scipy's lsmr capped as ours' PCG (goal_10x_met: at the
  paper's scale). Also: the time scipy takes to
  reach the energy ours has after --iterations (or not within --target-budget seconds);
  scipy solves the slightly more constrained fixed-face problem, so part of that gap is
  the correspondences that cannot walk, not the solver.

At the paper's scale (30 subjects x 15 frames x 1,000 points, K = 5; --paper, the default)
ours runs in a child process (so its peak RSS is its own), then scipy in another child
(--paper-scipy, the default) when its estimated peak fits in 90 % of MemAvailable; else the
reason is reported. Its Jacobian is 476 M nonzeros (5.3 GiB as CSR), stacked frame by frame
into one CSR matrix (stack_rows) so that one copy is held while it is built; trf as
configured above would still hold ~5.5 of them (~30 GiB), so at that scale it gets the
same matrix as a LinearOperator (time_scipy's `lean`: ~2.7 Jacobians, measured ~12 GiB).

scipy's linear solve is capped as ours is: lsmr at most --lsmr-maxiter iterations (each
one J and one J^T product, as one of ours' PCG products; default TrainOptions.pcg_iterations,
ours' cap, 20) with atol = btol = --lsmr-tol (default TrainOptions.pcg_tol, ours' relative
tolerance, 1e-3; lsmr measures its residual against |J| |r|, PCG against the right-hand
side, so the two stopping rules are alike, not identical). --lsmr-default gives scipy its
own settings instead (to 1e-6, uncapped: several hundred products an iteration); at the
--scales scales that run is also made as a secondary line (--no-uncapped skips it).

--algorithm1 SxFxN (e.g. 30x15x1000) also runs the whole Algorithm 1 (engine.fit.schedules.ALGORITHM_1,
K = 5) in a child process per starting point (--algorithm1-poses): from the TRUE synthetic
poses the frames were rendered from (the same initial state as above), and from poses
ESTIMATED by the automatic initialisation of each frame (Trainer.initial_state("auto"),
engine.fit.fast_init from the template: what `handstudio train` does with real data; its
seconds reported apart as init_s). Each reports the time and energy after every LocalOpt,
total wall and CPU seconds, peak RSS and the joint angles' mean error against the truth
at the start and the end (goal at the paper's scale: 20 minutes, 8 GiB; the data synthesis
and the initial discrete update are timed apart).

Threads: scipy's trf + lsmr work is scipy.sparse matrix-vector products and numpy vector
operations, single-threaded whatever the BLAS setting, so the headline ratio
(ratio_like_for_like) is against ours on ONE thread; ours on --threads (default 2,
engine.learn.trainer.TrainOptions.threads: the per-frame loops on a thread pool; the
compiled kernels release the GIL) is the secondary ratio. The process is pinned to
--threads of the least busy CPUs and the BLAS/OpenMP/numba pools stay at one thread
(benchmarks._common); scipy runs in the same process on the same CPUs. scipy is skipped at
a --scales scale whose Jacobian would exceed --scipy-max-gib as CSR (its peak is ~5.5x that,
see time_scipy).
At the paper scale ours is timed with 1 and with --threads threads in the child. Prints
one JSON line at the end.
"""
import argparse  # noqa: E402
import ctypes  # noqa: E402
import json  # noqa: E402
import os  # noqa: E402
import resource  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from dataclasses import replace  # noqa: E402

import numpy as np  # noqa: E402
import scipy.sparse as sp  # noqa: E402
from scipy.optimize import least_squares  # noqa: E402
from scipy.sparse.linalg import LinearOperator  # noqa: E402

from benchmarks._common import (  # first: thread env
    _cpu_busy,
    emit,
    header,
    load_report,
    pin_one_core,
)
from handstudio.engine.data import synth  # noqa: E402
from handstudio.engine.data.camera import camera_preset  # noqa: E402
from handstudio.engine.data.frame import Frame  # noqa: E402
from handstudio.engine.fit.energy import frame_terms  # noqa: E402
from handstudio.engine.fit.personalize import MM2  # noqa: E402
from handstudio.engine.fit.schedules import Stage
from handstudio.engine.fit.subject import default_options  # noqa: E402
from handstudio.engine.learn.arap import arap_residual_jacobian  # noqa: E402
from handstudio.engine.learn.trainer import Trainer, TrainOptions  # noqa: E402
from handstudio.engine.model.kinematics import pose_jacobians, pose_vertices  # noqa: E402
from handstudio.engine.model.template import load_template  # noqa: E402

STAGE_FREE = ("theta", "beta", "model")


def _proc_mib(path: str, key: str) -> float | None:
    """A 'Key:   N kB' field of a /proc file in MiB, or None where there is none."""
    try:
        with open(path) as f:
            for line in f:
                if line.startswith(key + ":"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return None


def peak_rss_mib() -> float:
    """This process's peak RSS: VmHWM (its own address space; getrusage's ru_maxrss keeps
    the parent's peak across fork + exec, so a child started after scipy ran would report
    scipy's), else ru_maxrss."""
    v = _proc_mib("/proc/self/status", "VmHWM")
    return v if v is not None else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def pin_cores(n: int) -> dict:
    """Pin this process to n CPUs (the least busy allowed ones; n = 1: pin_one_core)."""
    if n <= 1 or not hasattr(os, "sched_setaffinity"):
        return pin_one_core()
    allowed = sorted(os.sched_getaffinity(0))
    busy = {c: v for c, v in _cpu_busy().items() if c in allowed}
    cpus = sorted(allowed, key=lambda c: busy.get(c, 0.0))[:n]
    os.sched_setaffinity(0, set(cpus))
    return {"threads_env": 1, "pinned_cpu": cpus, "threads": len(cpus),
            "cpu_busy_before": {str(c): round(v, 2) for c, v in sorted(busy.items())}}


# ---- the problem --------------------------------------------------------------------------
def build(S: int, F: int, N: int, K: int, seed: int = 5, threads: int = 1,
          with_truth: bool = False, with_subjects: bool = False):
    """(trainer, state): S subjects x F 2.5D frames x N points, initial state as documented:
    the poses are the frames' TRUE synthetic ones (`threads`: TrainOptions.threads of the
    trainer; with_truth: also the true poses, a list of (F, D) arrays; with_subjects: also
    the frames, a list (S) of lists of Frames, last)."""
    template = load_template()
    cam = camera_preset("kinect2")
    groups = synth.group_assignment(S)
    subjects, thetas = [], []
    for s in range(S):
        _, model = synth.make_subject(template, seed, s, groups[s])
        frames, th = [], []
        for f in range(F):
            d = synth.make_frame(model, "2.5d", seed, s, f, cam, n_points=N)
            frames.append(Frame(d["points"], d["normals"], camera=cam))
            th.append(d["theta"])
        subjects.append(frames)
        thetas.append(np.array(th))
    sched = (Stage(1, 1, "l2", STAGE_FREE),)
    opts = TrainOptions(K=K, fit=replace(default_options(template), schedule=sched),
                        schedule=sched, threads=threads)
    tr = Trainer(template, subjects, opts, groups)
    st = tr.initial_state(thetas=thetas)
    out = (tr, st) + ((thetas,) if with_truth else ()) + ((subjects,) if with_subjects else ())
    return out


def time_ours(tr: Trainer, st, iterations: int, threads: int | None = None) -> dict:
    """Seconds per LM iteration of the joint stage (and the energies before/after), with
    `threads` worker threads (None: the trainer's setting). Two counts: per step attempt
    (s_per_iter: the solver's own loop, rejected attempts included; they reuse the
    linearisation) and per accepted step (s_per_step: one linearisation, its linear
    solve(s) and trial evaluations; the unit scipy's trf counts as an iteration)."""
    if threads is not None:
        tr.opt = replace(tr.opt, threads=threads)
    stage = Stage(1, iterations, "l2", STAGE_FREE)
    E0 = tr.energy(st, "l2")[0]
    accepted = [0]

    def progress(step, total, info):       # called once per accepted step
        accepted[0] += 1

    n_pcg = len(tr.pcg_log)
    t, c = time.perf_counter(), time.process_time()
    out = tr.nonlinear(st.copy(), stage, progress, None, 0, iterations, "bench")
    dt, dc = time.perf_counter() - t, time.process_time() - c
    # attempts made: one PCG solve each (model free, skin weights fixed); the stage may stop
    # early (its tolerance, or damping beyond 1e8)
    attempts = max(len(tr.pcg_log) - n_pcg, 1)
    acc = accepted[0]
    return {"s_per_iter": dt / attempts, "cpu_s_per_iter": dc / attempts,
            "s_per_step": dt / acc if acc else float("nan"),
            "cpu_s_per_step": dc / acc if acc else float("nan"), "accepted": acc,
            "attempts": attempts, "E0": E0, "E": tr.energy(out, "l2")[0],
            "iterations": iterations, "threads": tr.n_threads}


def warm_up(threads: int) -> None:
    """One joint LM iteration on a tiny problem: loads the compiled kernels and the
    surface/kinematics caches, so the first timed scale does not pay for them."""
    tr, st = build(1, 2, 200, 2, threads=threads)
    tr.nonlinear(st, Stage(1, 1, "l2", STAGE_FREE), None, None, 0, 1, "warm-up")


class ScipyProblem:
    """The same residuals as ours (l2), x = [theta_free, beta, V, L, u], each u in its face."""

    def __init__(self, tr: Trainer, st):
        self.tr, self.st = tr, st
        self.lay = tr.layout(model=True, skin=False)
        self.n_pts = [len(b) for bs in st.barys for b in bs]
        self.n_u = 2 * sum(self.n_pts)
        self.ls = tr.shape_weights()                  # (S K,) per subject, as the energy
        self.lp = tr.opt.fit.l_pose * MM2
        tpl = tr.template
        self.lo = np.where(tpl.dof_bone >= 0, tpl.theta_min, -np.inf)[tr.free]
        self.hi = np.where(tpl.dof_bone >= 0, tpl.theta_max, np.inf)[tr.free]
        self.tw = replace(tr.opt.fit.terms, kernel="l2")

    def x0(self):
        st, tr = self.st, self.tr
        th = np.concatenate([t[:, tr.free].ravel() for t in st.thetas])
        u = np.concatenate([b.ravel() for bs in st.barys for b in bs])
        return np.concatenate([th, st.betas.ravel(), st.V.ravel(), st.L.ravel(), u])

    def unpack(self, x):
        lay, st, tr = self.lay, self.st, self.tr
        K, M, B, Df = lay.K, lay.M, lay.B, lay.Df
        thetas = []
        for s, t in enumerate(st.thetas):
            t = t.copy()
            o = lay.th_off[s]
            t[:, tr.free] = x[o:o + Df * len(t)].reshape(len(t), Df)
            thetas.append(t)
        betas = x[lay.nth:lay.nth + lay.nb].reshape(-1, K)
        o = lay.o_model
        V = x[o:o + lay.nV].reshape(K, M, 3)
        L = x[o + lay.nV:lay.o_w].reshape(K, B, 3)
        u = x[lay.n:].reshape(-1, 2)
        return thetas, betas, V, L, u

    def _frames(self, x, jac: bool):
        thetas, betas, V, L, u = self.unpack(x)
        tr, st = self.tr, self.st
        model = tr.template.with_basis(V, L)
        at = 0
        for s, d in enumerate(tr.data):
            for f in range(len(d.points)):
                n = len(d.points[f])
                bary = u[at:at + n]
                yield s, f, model, thetas[s][f], betas[s], st.faces[s][f], bary, d, at
                at += n

    def _priors(self, x, jac: bool):
        thetas, betas, V, L, _ = self.unpack(x)
        tr, lay = self.tr, self.lay
        ra, A = arap_residual_jacobian(tr.arap, V, L, self.st.Rv, self.st.Rb)
        res = betas.copy(); res[:, 0] -= 1.0
        rp, jp = [], []
        for s, d in enumerate(tr.data):
            for f in range(len(d.points)):
                th = thetas[s][f][tr.free]
                viol = np.where(th < self.lo, th - self.lo, 0.0) + np.where(th > self.hi, th - self.hi, 0.0)
                w = np.sqrt(self.lp * len(d.points[f]))
                rp.append(w * viol ** 2)
                jp.append(2 * w * viol)
        r = np.concatenate([ra, np.sqrt(self.ls) * res.ravel(), np.concatenate(rp)])
        if not jac:
            return r, None
        n = lay.n + self.n_u
        o = lay.o_model
        JA = sp.hstack([sp.csr_matrix((A.shape[0], o)), A,
                        sp.csr_matrix((A.shape[0], n - lay.o_w))]).tocsr()
        nb = lay.nb
        Jb = sp.csr_matrix((np.sqrt(self.ls), (np.arange(nb), lay.nth + np.arange(nb))),
                           shape=(nb, n))
        jp = np.concatenate(jp)
        Jp = sp.csr_matrix((jp, (np.arange(lay.nth), np.arange(lay.nth))), shape=(lay.nth, n))
        return r, sp.vstack([JA, Jb, Jp]).tocsr()

    def residuals(self, x):
        out = []
        for s, f, model, th, beta, face, bary, d, at in self._frames(x, False):
            P = pose_vertices(model, th, beta)
            # the residual path of frame_terms (a one-column zero dP/dx: no real Jacobian work)
            t = frame_terms(self.tr.surf, P, face, bary, d.points[f], d.normals[f], d.rays[f],
                            self._tw(d, f), dP_dx=np.zeros((P.shape[0], 3, 1)),
                            use_normals=self.tr.opt.fit.use_normals)
            out.append(t.r.ravel())
        out.append(self._priors(x, False)[0])
        return np.concatenate(out)

    def _tw(self, d, f):
        return replace(self.tw, zeta=self.tr.opt.fit.zeta_camera if d.has_camera[f] else 1.0)

    def frame_jacobian(self, s, f, model, th, beta, face, bary, d, at):
        """(r (N R,), J (N R, n) CSR) of one frame: u, theta_sf, beta_s, V, L columns."""
        tr, lay = self.tr, self.lay
        K, M, B, Df = lay.K, lay.M, lay.B, lay.Df
        n = lay.n + self.n_u
        jac = pose_jacobians(model, th, beta, wrt=("theta", "beta", "L"))
        dPx = np.concatenate([jac.dP_dtheta[:, :, tr.free], jac.dP_dbeta], axis=2)
        t = frame_terms(tr.surf, jac.P, face, bary, d.points[f], d.normals[f], d.rays[f],
                        self._tw(d, f), dP_dx=dPx, use_normals=tr.opt.fit.use_normals,
                        want_local=True)
        N, R = t.r.shape
        rows = np.arange(N * R)
        # u: (N R, 2) dense per point
        cu = lay.n + 2 * at + np.arange(2 * N).reshape(N, 2)
        Ju = sp.csr_matrix((t.Ju.reshape(-1), (np.repeat(rows, 2), np.repeat(cu, R, axis=0).ravel())),
                           shape=(N * R, n))
        # theta_sf and beta_s
        cx = np.concatenate([lay.th_off[s] + f * Df + np.arange(Df),
                             lay.nth + s * K + np.arange(K)])
        X = Df + K
        Jx = sp.csr_matrix((t.Jx.reshape(-1), (np.repeat(rows, X), np.tile(cx, N * R))),
                           shape=(N * R, n))
        # model: r = G . (C3 dP); dP/dV_k = beta_k blend, dP/dL_k = beta_k W (x) Rd
        stc = tr.surf.stencils(face, bary)
        C3 = sp.vstack([tr.surf.stencil_matrix(stc, "w"), tr.surf.stencil_matrix(stc, "dw", 0),
                        tr.surf.stencil_matrix(stc, "dw", 1)]).tocsr()
        # Gblk (N R, 3 N 3): row (n, r), column (t, n, j) -> G[n, r, t, j]
        gr = np.repeat(rows, 9)
        tt, jj = np.meshgrid(np.arange(3), np.arange(3), indexing="ij")
        nn = np.repeat(np.arange(N), R)
        gc = ((tt.ravel()[None, :] * N + nn[:, None]) * 3 + jj.ravel()[None, :]).ravel()
        Gblk = sp.csr_matrix((t.G.reshape(-1), (gr, gc)), shape=(N * R, 9 * N))
        JP = Gblk @ sp.kron(C3, sp.identity(3, format="csr"), format="csr")   # (N R, 3 M)
        Bl = sp.block_diag(list(jac.blend), format="csr")                      # (3M, 3M)
        Wl = sp.kron(sp.csr_matrix(jac.dP_dL_w), np.ones((3, 3)), format="csr")
        Wl = Wl.multiply(np.tile(jac.dP_dL_R.transpose(1, 0, 2).reshape(3, 3 * B), (M, 1))).tocsr()
        JPV, JPL = (JP @ Bl).tocsr(), (JP @ Wl).tocsr()
        o = lay.o_model
        blocks = [Ju, Jx]
        for k in range(K):
            for Jm, off, width in ((JPV, o + k * M * 3, 3 * M), (JPL, o + lay.nV + k * B * 3, 3 * B)):
                Jk = (beta[k] * Jm).tocoo()
                blocks.append(sp.csr_matrix((Jk.data, (Jk.row, Jk.col + off)), shape=(N * R, n)))
        J = blocks[0]
        for b in blocks[1:]:
            J = J + b
        return t.r.ravel(), J.tocsr()

    def jacobian(self, x):
        Js = [self.frame_jacobian(*a)[1] for a in self._frames(x, True)]
        Js.append(self._priors(x, True)[1])
        return stack_rows(Js)

    def energy(self, x):
        return float(np.sum(self.residuals(x) ** 2))


def _malloc_trim() -> None:
    """Return free heap pages to the system (glibc malloc_trim(0)); no-op where absent."""
    try:
        ctypes.CDLL(None).malloc_trim(0)
    except (OSError, AttributeError):
        pass


def stack_rows(blocks: list) -> sp.csr_matrix:
    """Row-stack CSR blocks (same column count) into one CSR matrix, emptying `blocks` as
    it goes: the result's arrays are filled block by block while each block is freed, so the
    peak is about one copy of the Jacobian (sp.vstack holds the blocks and the result
    together: two copies, 11 GiB at the paper's scale). The freed blocks' heap pages are
    handed back to the system every 16 blocks (glibc's malloc_trim; elsewhere a no-op):
    without that they stay in the process, and the peak is two copies again."""
    n = blocks[0].shape[1]
    nnz = sum(b.nnz for b in blocks)
    rows = sum(b.shape[0] for b in blocks)
    itype = np.int32 if max(nnz, n) < 2 ** 31 - 1 else np.int64
    data = np.empty(nnz)
    indices = np.empty(nnz, dtype=itype)
    indptr = np.empty(rows + 1, dtype=itype)
    indptr[0] = 0
    at = r = 0
    for i in range(len(blocks)):
        b = blocks[i]
        blocks[i] = None
        b.sort_indices()
        data[at:at + b.nnz] = b.data
        indices[at:at + b.nnz] = b.indices
        indptr[r + 1:r + 1 + b.shape[0]] = b.indptr[1:].astype(itype) + at
        at += b.nnz
        r += b.shape[0]
        del b
        if i % 16 == 15:
            _malloc_trim()
    blocks.clear()
    return sp.csr_matrix((data, indices, indptr), shape=(rows, n))


class _Enough(Exception):
    pass


def scipy_time_to(prob: ScipyProblem, target: float, budget_s: float,
                  tr_options: dict | None = None) -> dict:
    """Wall and CPU seconds scipy (same settings) takes to reach energy <= target (1 + 0.1 %),
    or None after budget_s."""
    best = [np.inf]
    hit = {}
    t, c = time.perf_counter(), time.process_time()

    def fun(x):
        r = prob.residuals(x)
        best[0] = min(best[0], float(r @ r))
        if best[0] <= target * (1 + 1e-3):
            hit.update(wall=time.perf_counter() - t, cpu=time.process_time() - c)
            raise _Enough()
        if time.perf_counter() - t > budget_s:
            raise _Enough()
        return r

    try:
        least_squares(fun, prob.x0(), jac=prob.jacobian, method="trf", tr_solver="lsmr",
                      x_scale="jac", verbose=0, tr_options=tr_options or {})
    except _Enough:
        pass
    return {"wall_s": hit.get("wall"), "cpu_s": hit.get("cpu"), "best_E": best[0],
            "budget_s": budget_s}


def sparse_operator(J: sp.csr_matrix, count: list | None = None) -> LinearOperator:
    """J as a LinearOperator whose adjoint products use J's transpose view (CSC, no copy;
    scipy's aslinearoperator(J) caches J.T.conj() for its adjoint: a second copy of J).
    count[0] += 1 per J^T product (lsmr does one J and one J^T product per iteration)."""
    count = [0] if count is None else count

    def rmatvec(v):
        count[0] += 1
        return J.T @ v

    return LinearOperator(J.shape, dtype=J.dtype, matvec=lambda v: J @ v, rmatvec=rmatvec,
                          matmat=lambda X: J @ X, rmatmat=lambda X: J.T @ X)


def lsmr_options(lsmr_maxiter: int | None, lsmr_tol: float | None) -> dict:
    """trf's tr_options for lsmr: maxiter and atol = btol (None: scipy's own default)."""
    out = {}
    if lsmr_maxiter is not None:
        out["maxiter"] = int(lsmr_maxiter)
    if lsmr_tol is not None:
        out["atol"] = out["btol"] = float(lsmr_tol)
    return out


def time_scipy(prob: ScipyProblem, iterations: int, budget_s: float, lean: bool = False,
               lsmr_maxiter: int | None = None, lsmr_tol: float | None = None) -> dict:
    """Seconds per trf iteration, as scipy counts them (its verbose output prints one line
    per Jacobian): one iteration = one Jacobian, one lsmr solve of the 2-D trust-region
    subspace, and the trial residual evaluations until a step is accepted (trf retries a
    rejected step inside that subspace with a smaller radius, without a new lsmr solve).
    Measured as the time from the first to the last of `iterations` + 1 Jacobian
    evaluations over their number minus one; the run is stopped right after the last of
    them (or once budget_s has passed since the first; trf may also stop by itself, e.g.
    its ftol test). Also per trial (s_per_trial: the same span over the residual
    evaluations in it), where the time goes (jac_s, fun_s, and the rest: lsmr and trf's own
    work), each iteration's seconds and trials ("intervals"), and (lean) lsmr's products.

    lsmr_maxiter, lsmr_tol: tr_options={"maxiter": n, "atol": tol, "btol": tol} (None:
    scipy's default, min(m, n) iterations to atol = btol = 1e-6); one lsmr iteration is one
    J and one J^T product, as one of ours' PCG products.

    lean: the same Jacobian (CSR) handed to trf wrapped as a LinearOperator
    (sparse_operator), with x_scale the column norms of the first Jacobian: what
    x_scale="jac" computes from it (up to rounding: 1 / (1 / c)), so the first iteration is
    the same arithmetic. It copies less: with a sparse matrix, scipy 1.17's least_squares
    keeps its own copy besides the one it returns to trf, the adjoint operator caches a
    conjugate-transpose copy every iteration, and x_scale="jac" squares another: ~4.5-5.5
    Jacobians at once (measured at 3x15x1000), ~30 GiB at the paper's scale; the operator
    form holds ~2 (the held one and the next being built), and per iteration it is, if
    anything, a little faster (no copies)."""
    stamps, cpu, best, nfun = [], [], [np.inf], []
    jac_s, fun_s, last, E_at_jac = [], [], [np.nan], []
    products = [0]
    budget_hit = [False]

    def fun(x):
        t = time.perf_counter()
        r = prob.residuals(x)
        last[0] = float(r @ r)
        best[0] = min(best[0], last[0])
        nfun.append(len(stamps))      # how many Jacobians existed when this trial ran
        fun_s.append((len(stamps), time.perf_counter() - t))
        return r

    t0 = time.perf_counter()
    x0 = prob.x0()
    E0 = prob.energy(x0)
    first = []
    x_scale = "jac"
    if lean:
        t = time.perf_counter()
        J0 = prob.jacobian(x0)
        col = np.sqrt(np.asarray(J0.power(2).sum(axis=0)).ravel())
        col[col == 0] = 1.0
        x_scale = 1.0 / col
        first.append((J0, time.perf_counter() - t))
        del J0, col

    def jac(x):
        if stamps and time.perf_counter() - stamps[0] > budget_s and len(stamps) > 1:
            budget_hit[0] = True
            raise _Enough()
        if first:                      # lean: the first Jacobian was built above
            J, dt = first.pop()
        else:
            t = time.perf_counter()
            J = prob.jacobian(x)
            dt = time.perf_counter() - t
        stamps.append(time.perf_counter())
        E_at_jac.append(last[0])     # trf relinearises right after the accepted trial
        jac_s.append(dt)
        cpu.append(time.process_time())
        if len(stamps) > iterations:
            raise _Enough()          # the last interval is complete
        return sparse_operator(J, products) if lean else J

    try:
        least_squares(fun, x0, jac=jac, method="trf", tr_solver="lsmr", x_scale=x_scale,
                      verbose=0, tr_options=lsmr_options(lsmr_maxiter, lsmr_tol))
    except _Enough:
        pass
    total = time.perf_counter() - t0
    n_trials = sum(1 for k in nfun if 1 <= k < len(stamps))   # between first and last J
    n_it = len(stamps) - 1
    span = stamps[-1] - stamps[0] if n_it >= 1 else float("nan")
    cspan = cpu[-1] - cpu[0] if n_it >= 1 else float("nan")
    in_jac = float(sum(jac_s[1:]))
    in_fun = float(sum(dt for k, dt in fun_s if 1 <= k < len(stamps)))
    intervals = [{"s": round(stamps[i + 1] - stamps[i], 3),
                  "trials": sum(1 for k in nfun if k == i + 1),
                  "E_after": E_at_jac[i + 1]} for i in range(n_it)]
    per = max(n_it, 1) if n_it >= 1 else float("nan")
    return {"s_per_iter": span / per, "cpu_s_per_iter": cspan / per,
            "s_per_trial": span / max(n_trials, 1), "trials": n_trials, "accepted": n_it,
            "intervals": intervals,
            "jac_s_per_iter": in_jac / per, "fun_s_per_trial": in_fun / max(n_trials, 1),
            "lsmr_and_trf_s_per_iter": (span - in_jac - in_fun) / per,
            "lsmr_products": products[0] if lean else None,      # J^T products (lean only)
            "lsmr_maxiter": lsmr_maxiter, "lsmr_tol": lsmr_tol,
            "first_jacobian_s": stamps[0] - t0 if stamps else float("nan"),
            "total_s": total, "njev": len(stamps), "E0": E0, "E": best[0],
            "E_at_jac": E_at_jac, "lean": lean,
            # trf ended before the Jacobians asked for (its own termination tests: with a
            # step that barely lowers the energy, ftol)
            "stopped_itself": len(stamps) <= iterations and not budget_hit[0]}


def jacobian_size(prob: ScipyProblem, S: int, F: int, N: int, K: int) -> dict:
    """nnz and CSR bytes of the full Jacobian at S x F x N from one frame of `prob`
    (rows scale with points, nnz per row with K)."""
    x = prob.x0()
    a = next(iter(prob._frames(x, True)))
    _, Jf = prob.frame_jacobian(*a)
    n_pts = len(prob.tr.data[0].points[0])
    per_point = Jf.nnz / n_pts
    Kp = prob.lay.K
    # model columns scale with K; u, theta, beta columns: 4 (2 + 27 + K) per point
    fixed = 4 * (2 + prob.lay.Df)
    model_part = (per_point - fixed - 4 * Kp) / Kp
    nnz_point = fixed + 4 * K + K * model_part
    arap_nnz = prob._priors(x, True)[1].nnz / Kp * K
    nnz = nnz_point * S * F * N + arap_nnz
    rows = 4 * S * F * N
    cols = S * F * (prob.lay.Df + 2 * N) + S * K + 3 * K * (prob.lay.M + prob.lay.B)
    return {"nnz": int(nnz), "rows": rows, "cols": cols, "nnz_per_point": round(nnz_point, 1),
            "csr_bytes": int(12 * nnz + 8 * (rows + 1))}


def child_paper(args) -> dict:
    """Ours at the paper's scale in this (child) process: build, iterate, peak RSS."""
    warm_up(args.threads)
    t = time.perf_counter()
    tr, st = build(30, 15, 1000, 5, threads=args.threads)
    build_s = time.perf_counter() - t
    rss_build = peak_rss_mib()
    r = time_ours(tr, st, args.paper_iterations, args.threads)
    if args.threads > 1:
        one = time_ours(tr, st, args.paper_iterations, 1)
        r["one_thread"] = {k: one[k] for k in ("s_per_iter", "cpu_s_per_iter", "s_per_step",
                                                "accepted", "E")}
    r.update({"build_s": build_s, "peak_rss_mib_after_build": rss_build,
              "peak_rss_mib": peak_rss_mib(), "points": tr.n_points})
    prob = ScipyProblem(tr, st)
    r["scipy_jacobian"] = jacobian_size(prob, 30, 15, 1000, 5)
    return r


def mem_available_mib() -> float:
    """MemAvailable from /proc/meminfo (MiB), or inf where there is none."""
    v = _proc_mib("/proc/meminfo", "MemAvailable")
    return float("inf") if v is None else v


def child_scipy(scale: str, iterations: int, budget_s: float, lean: bool,
                lsmr_maxiter: int | None = None, lsmr_tol: float | None = None) -> dict:
    """scipy's trf iterations (time_scipy) at scale SxFxN, K = 5, in this (child) process,
    with its peak RSS (the parent picks `lean` and runs it only when the estimate fits)."""
    S, F, N = (int(v) for v in scale.lower().split("x"))
    tr, st = build(S, F, N, 5, threads=1)
    prob = ScipyProblem(tr, st)
    r = time_scipy(prob, iterations, budget_s, lean=lean, lsmr_maxiter=lsmr_maxiter,
                   lsmr_tol=lsmr_tol)
    r["peak_rss_mib"] = peak_rss_mib()
    return r


def scipy_peak_estimate_mib(csr_bytes: int, lean: bool) -> float:
    """scipy's peak RSS in its child: ~5.5 Jacobians with a sparse matrix, ~2.7 with the
    lean operator (time_scipy; both measured at 3x15x1000), plus the problem and the
    interpreter (~1 GiB)."""
    return (2.7 if lean else 5.5) * csr_bytes / 2 ** 20 + 1024.0


def pose_error_deg(model, thetas, truth) -> float:
    """Mean |difference| (degrees) of the joint DOFs (not the global pose) over all frames."""
    j = np.asarray(model.dof_bone) >= 0
    return float(np.degrees(np.mean(np.abs(np.concatenate(
        [np.asarray(a)[:, j] - np.asarray(b)[:, j] for a, b in zip(thetas, truth)])))))


def child_algorithm1(scale: str, threads: int = 1, poses: str = "true",
                     on: str = "threads") -> dict:
    """The whole Algorithm 1 (engine.fit.schedules.ALGORITHM_1, K = 5) at scale SxFxN in this
    (child) process: time and energy after every LocalOpt, total CPU and wall time, peak RSS.
    poses "true": every frame starts from its TRUE synthetic pose (what the data were
    rendered from); "estimated": from the automatic initialisation of each frame
    (Trainer.initial_state(init="auto"): engine.fit.fast_init from the template, no ground
    truth), timed apart (init_s). The pose error against the truth at the start and end.
    on "threads": the Trainer on `threads` threads of this process (`handstudio train
    --threads`); "processes": the DaskTrainer on a local cluster of `threads` worker
    processes (`handstudio train --workers`; engine.learn.distributed), this process its
    driver, the workers' CPU seconds and peak memory added (their cluster's start not in
    the wall time)."""
    from handstudio.engine.fit.schedules import ALGORITHM_1

    S, F, N = (int(v) for v in scale.lower().split("x"))
    t = time.perf_counter()
    tr, st, truth, subjects = build(S, F, N, 5, threads=threads, with_truth=True,
                                    with_subjects=True)
    build_s = time.perf_counter() - t
    opts = replace(tr.opt, schedule=ALGORITHM_1, fit=replace(tr.opt.fit, schedule=ALGORITHM_1))
    extra, cluster = {}, None
    if on == "processes":
        from handstudio.engine.core.cluster import Cluster
        from handstudio.engine.learn.distributed import DaskTrainer
        from handstudio.engine.learn.trainer import compile_training_kernels

        compile_training_kernels()       # as train_model does before the workers start
        cluster = Cluster(None, threads, what="the benchmark")
        client = cluster.__enter__()
        tr = DaskTrainer(tr.template, subjects, opts, tr.groups, client=client)
        if poses == "true":
            st = tr.initial_state(thetas=truth)
    else:
        tr.opt = opts
    try:
        init_s = 0.0
        if poses == "estimated":
            t = time.perf_counter()
            st = tr.initial_state(init="auto")
            init_s = time.perf_counter() - t
        err0 = pose_error_deg(tr.template, st.thetas, truth)
        marks, calls = [], [0]
        c0, t0 = time.process_time(), time.perf_counter()
        w0 = _workers_cpu(cluster)

        def progress(step, total, info):
            calls[0] += 1

        def checkpoint(state):
            h = state.history[-1]
            marks.append({"name": h["name"], "energy": h["energy"],
                          "cpu_s": round(time.process_time() - c0 + _workers_cpu(cluster) - w0,
                                         2),
                          "wall_s": round(time.perf_counter() - t0, 2),
                          "progress_calls": calls[0]})

        final = tr.run(st, progress, None, checkpoint)
        wall = time.perf_counter() - t0
        cpu = time.process_time() - c0 + _workers_cpu(cluster) - w0
        if cluster is not None:
            mem = [m["peak_rss"] / 2 ** 20 for m in tr.memory()]
            extra = {"workers": len(mem), "worker_peak_rss_mib": mem,
                     "driver_peak_rss_mib": peak_rss_mib(),
                     "sum_peak_rss_mib": peak_rss_mib() + sum(mem)}
            tr.close()
    finally:
        if cluster is not None:
            cluster.__exit__(None, None, None)
    return {"scale": scale, "poses": poses, "on": on, "threads": threads, "build_s": build_s,
            "init_s": init_s, "pose_error_deg_start": err0,
            "pose_error_deg_end": pose_error_deg(tr.template, final.thetas, truth),
            "total_cpu_s": cpu, "total_wall_s": wall,
            "peak_rss_mib": extra.get("sum_peak_rss_mib", peak_rss_mib()),
            "localopts": marks, **extra}


def _workers_cpu(cluster) -> float:
    """CPU seconds the cluster's worker processes have used so far (0 without one)."""
    if cluster is None or cluster.client is None:
        return 0.0
    return float(sum(cluster.client.run(_rusage_cpu).values()))


def _rusage_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def scipy_figures(sci: dict, ours: dict, ours1: dict) -> dict:
    """The comparison figures of one scale from time_scipy's and time_ours' results.

    ratio_like_for_like (the headline): scipy's seconds per iteration (trf's own count: a
    Jacobian, an lsmr solve and the trials until a step is accepted) over ours' seconds per
    accepted step (a linearisation, PCG solve(s) and trials until a step is accepted) with
    ours on ONE thread, as scipy (its sparse products and vector work are single-threaded):
    the same unit of work, the same thread count; with lsmr capped as ours' PCG is (the
    run's lsmr settings are in scipy_lsmr_maxiter / scipy_lsmr_tol).
    ratio (secondary): the same over ours on --threads threads.
    ratio_per_trial: scipy's seconds per trial (its retries inside the 2-D subspace count as
    iterations) over ours' seconds per attempt (1 thread)."""
    return {"scipy_s_per_iter": round(sci["s_per_iter"], 3),
            "scipy_s_per_trial": round(sci["s_per_trial"], 3),
            "scipy_trials": sci["trials"], "scipy_accepted": sci["accepted"],
            "scipy_jac_s_per_iter": round(sci["jac_s_per_iter"], 3),
            "scipy_fun_s_per_trial": round(sci["fun_s_per_trial"], 3),
            "scipy_lsmr_and_trf_s_per_iter": round(sci["lsmr_and_trf_s_per_iter"], 3),
            "scipy_lsmr_products": sci["lsmr_products"], "scipy_lsmr_maxiter": sci["lsmr_maxiter"],
            "scipy_lsmr_tol": sci.get("lsmr_tol"),
            "scipy_intervals": sci["intervals"], "scipy_lean": sci["lean"],
            "scipy_stopped_itself": sci["stopped_itself"],
            "scipy_cpu_s_per_iter": round(sci["cpu_s_per_iter"], 3),
            "ratio_like_for_like": round(sci["s_per_iter"] / ours1["s_per_step"], 2),
            "ratio": round(sci["s_per_iter"] / ours["s_per_step"], 2),
            "ratio_1thread": round(sci["s_per_iter"] / ours1["s_per_step"], 2),
            "ratio_cpu": round(sci["cpu_s_per_iter"] / ours["cpu_s_per_step"], 2),
            "ratio_per_trial": round(sci["s_per_trial"] / ours1["s_per_iter"], 2),
            "scipy_E": [sci["E0"], sci["E"]],
            "scipy_first_jacobian_s": round(sci["first_jacobian_s"], 3)}


def _lsmr_text(row: dict) -> str:
    if row.get("scipy_lsmr_maxiter") is None and row.get("scipy_lsmr_tol") is None:
        return "lsmr to scipy's default tolerance (1e-6, uncapped)"
    return (f"lsmr capped as ours' PCG: at most {row.get('scipy_lsmr_maxiter')} iterations, "
            f"atol = btol = {row.get('scipy_lsmr_tol')}")


def print_ratio(row: dict, threads: int, label: str = "") -> None:
    one = row.get("ours_1thread_s_per_step", row.get("one_thread", {}).get("s_per_step"))
    many = row.get("ours_s_per_step", row.get("s_per_step"))
    print(f"{row['scale']}{label}: scipy {row['scipy_s_per_iter']:.3f} s per trf iteration "
          f"({_lsmr_text(row)}; Jacobian {row['scipy_jac_s_per_iter']:.3f} s, lsmr + trf "
          f"{row['scipy_lsmr_and_trf_s_per_iter']:.3f} s, {row['scipy_trials']} trials of "
          f"{row['scipy_fun_s_per_trial']:.3f} s in {row['scipy_accepted']} iterations); ours "
          f"{one:.3f} s per accepted step on 1 thread -> "
          + ("like for like (the same threads, lsmr capped as PCG) "
             if row.get("scipy_lsmr_maxiter") is not None else "")
          + f"{row['ratio_1thread']}x | secondary: ours on {threads} threads "
          f"{many:.3f} s -> {row['ratio']}x; CPU {row['ratio_cpu']}x; per trial vs per "
          f"attempt {row['ratio_per_trial']}x", flush=True)


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m benchmarks.train_speed")
    ap.add_argument("--scales", default="2x2x300,3x3x500",
                    help="SxFxN scales at which both solvers run (default 2x2x300,3x3x500)")
    ap.add_argument("--K", type=int, default=5)
    ap.add_argument("--iterations", type=int, default=3, help="LM iterations timed per solver")
    ap.add_argument("--paper", dest="paper", action="store_true", default=True)
    ap.add_argument("--no-paper", dest="paper", action="store_false")
    ap.add_argument("--paper-iterations", type=int, default=2)
    ap.add_argument("--target-budget", type=float, default=120.0,
                    help="seconds scipy may take to reach ours' energy after --iterations (120)")
    ap.add_argument("--algorithm1", metavar="SxFxN", default=None,
                    help="also run the whole Algorithm 1 (K = 5) at this scale in a child process "
                         "(30x15x1000 is the paper's; minutes to tens of minutes)")
    ap.add_argument("--threads", type=int, default=2,
                    help="worker threads (and pinned CPUs) for ours (default 2: the goal's "
                         "2-core machine); ours is also timed with 1 thread at every scale")
    ap.add_argument("--scipy-max-gib", type=float, default=14.0,
                    help="skip scipy at a scale whose Jacobian would exceed this as CSR (14)")
    ap.add_argument("--paper-scipy", dest="paper_scipy", action="store_true", default=True,
                    help="also run scipy at the paper's scale in a child process when its "
                         "estimated peak fits in 90%% of MemAvailable (the default; ~5-10 min, "
                         "~12-15 GiB)")
    ap.add_argument("--no-paper-scipy", dest="paper_scipy", action="store_false")
    ap.add_argument("--paper-scipy-iterations", type=int, default=1,
                    help="trf iterations timed at the paper's scale (1; each takes minutes)")
    ap.add_argument("--lsmr-maxiter", type=int, default=TrainOptions().pcg_iterations,
                    help="cap scipy's lsmr iterations (default: ours' PCG cap, "
                         "TrainOptions.pcg_iterations)")
    ap.add_argument("--lsmr-tol", type=float, default=TrainOptions().pcg_tol,
                    help="lsmr's atol = btol (default: ours' PCG tolerance, TrainOptions.pcg_tol)")
    ap.add_argument("--lsmr-default", action="store_true",
                    help="scipy's own lsmr settings instead (to 1e-6, uncapped: several hundred "
                         "products an iteration)")
    ap.add_argument("--no-uncapped", dest="uncapped", action="store_false", default=True,
                    help="at --scales, skip the secondary scipy run with its own lsmr settings")
    ap.add_argument("--algorithm1-on", default="threads,processes",
                    help="Algorithm 1 on the threads of one process and/or on a local "
                         "cluster of --threads worker processes (comma-separated)")
    ap.add_argument("--algorithm1-poses", choices=("both", "true", "estimated"), default="both",
                    help="Algorithm 1 from the true synthetic poses, from poses estimated by "
                         "the automatic initialisation (fast_init, per frame), or both (default)")
    ap.add_argument("--child-paper", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--child-scipy", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--lean-scipy", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--child-algorithm1", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.lsmr_default:
        args.lsmr_maxiter = args.lsmr_tol = None
    pin = pin_cores(args.threads)
    if args.child_paper:
        print(json.dumps(child_paper(args)), flush=True)
        return 0
    if args.child_algorithm1:
        print(json.dumps(child_algorithm1(args.child_algorithm1, args.threads,
                                          args.algorithm1_poses, args.algorithm1_on)),
              flush=True)
        return 0
    if args.child_scipy:
        print(json.dumps(child_scipy(args.child_scipy, args.paper_iterations, 3600.0,
                                     args.lean_scipy, args.lsmr_maxiter, args.lsmr_tol)),
              flush=True)
        return 0
    header("train_speed", pin)
    print(f"ours: 1 thread (like for like with scipy, whose work is single-threaded) and "
          f"{args.threads} worker thread(s) on CPUs {pin['pinned_cpu']}; scipy on the same CPUs; "
          f"scipy's {_lsmr_text({'scipy_lsmr_maxiter': args.lsmr_maxiter, 'scipy_lsmr_tol': args.lsmr_tol})}",
          flush=True)
    out = {"benchmark": "train_speed", "K": args.K, "threads": args.threads,
           "pinned_cpus": pin["pinned_cpu"], "load": load_report(), "scales": []}
    warm_up(args.threads)
    for sc in [v for v in args.scales.split(",") if v.strip()]:
        S, F, N = (int(v) for v in sc.lower().split("x"))
        tr, st = build(S, F, N, args.K, threads=args.threads)
        ours = time_ours(tr, st, args.iterations, args.threads)
        ours1 = time_ours(tr, st, args.iterations, 1) if args.threads > 1 else ours
        prob = ScipyProblem(tr, st)
        size = jacobian_size(prob, S, F, N, args.K)
        row = {"scale": f"{S}x{F}x{N}", "points": tr.n_points, "unknowns": size["cols"],
               "jacobian_nnz": size["nnz"], "jacobian_mib": round(size["csr_bytes"] / 2 ** 20, 1),
               "ours_s_per_iter": round(ours["s_per_iter"], 3),
               "ours_s_per_step": round(ours["s_per_step"], 3),
               "ours_accepted": ours["accepted"],
               "ours_cpu_s_per_step": round(ours["cpu_s_per_step"], 3),
               "ours_1thread_s_per_iter": round(ours1["s_per_iter"], 3),
               "ours_1thread_s_per_step": round(ours1["s_per_step"], 3),
               "ours_E": [ours["E0"], ours["E"]], "ours_1thread_E": ours1["E"]}
        if size["csr_bytes"] > args.scipy_max_gib * 2 ** 30:
            row["scipy_not_run"] = (f"its Jacobian would have {size['nnz']:,} nonzeros "
                                    f"({size['csr_bytes'] / 2 ** 30:.1f} GiB as CSR) > "
                                    f"--scipy-max-gib {args.scipy_max_gib}")
            print(f"{row['scale']}: ours {row['ours_s_per_step']} s per step ({args.threads} "
                  f"threads), {row['ours_1thread_s_per_step']} s (1 thread); scipy not run: "
                  f"{row['scipy_not_run']}", flush=True)
            out["scales"].append(row)
            continue
        sci = time_scipy(prob, args.iterations, 600, lsmr_maxiter=args.lsmr_maxiter,
                         lsmr_tol=args.lsmr_tol)
        row.update(scipy_figures(sci, ours, ours1))
        row["peak_rss_mib_so_far"] = round(peak_rss_mib(), 1)
        print(f"{row['scale']}: {row['points']} points, {row['unknowns']} unknowns, J nnz "
              f"{row['jacobian_nnz']} ({row['jacobian_mib']} MiB)", flush=True)
        print_ratio(row, args.threads)
        if args.uncapped and (args.lsmr_maxiter is not None or args.lsmr_tol is not None):
            unc = scipy_figures(time_scipy(prob, args.iterations, 600), ours, ours1)
            unc.pop("ratio_like_for_like")       # not like for like: lsmr runs far longer
            row["scipy_uncapped"] = unc
            print_ratio(dict(unc, scale=row["scale"], ours_1thread_s_per_step=ours1["s_per_step"],
                             ours_s_per_step=ours["s_per_step"]), args.threads,
                        " (secondary: scipy with its own lsmr settings)")
        tt = scipy_time_to(prob, ours["E"], args.target_budget,
                           lsmr_options(args.lsmr_maxiter, args.lsmr_tol))
        ours_total = ours["s_per_iter"] * ours["iterations"]
        row["scipy_to_ours_E"] = tt
        row["ours_s_to_its_E"] = round(ours_total, 3)
        row["ratio_to_same_E"] = (round(tt["wall_s"] / ours_total, 1) if tt["wall_s"] is not None
                                  else f"> {round(args.target_budget / ours_total, 1)}")
        if tt["wall_s"] is not None:
            sci_txt = f"{tt['wall_s']:.2f} s"
        else:
            sci_txt = f"not within {args.target_budget:.0f} s (its best E {tt['best_E']:.4e})"
        print(f"  to ours' energy after {ours['iterations']} iterations ({ours['E']:.4e}): ours "
              f"{ours_total:.2f} s, scipy {sci_txt} -> {row['ratio_to_same_E']}x", flush=True)
        out["scales"].append(row)
    if args.paper:
        print("paper scale (30 x 15 x 1000, K = 5), ours in a child process...", flush=True)
        cp = subprocess.run([sys.executable, "-m", "benchmarks.train_speed", "--child-paper",
                             "--paper-iterations", str(args.paper_iterations),
                             "--threads", str(args.threads)],
                            capture_output=True, text=True)
        if cp.returncode != 0:
            out["paper"] = {"error": cp.stderr[-2000:]}
        else:
            p = json.loads(cp.stdout.strip().splitlines()[-1])
            js = p["scipy_jacobian"]
            out["paper"] = p
            one = (f", {p['one_thread']['s_per_step']:.1f} s on 1 thread" if "one_thread" in p
                   else "")
            print(f"paper scale: ours {p['s_per_step']:.1f} s per accepted LM step with "
                  f"{p['threads']} thread(s) ({p['s_per_iter']:.1f} s per attempt){one}, peak "
                  f"RSS {p['peak_rss_mib']:.0f} MiB", flush=True)
            have = mem_available_mib()
            need = scipy_peak_estimate_mib(js["csr_bytes"], lean=False)
            lean = need > 0.9 * have
            if lean:
                need = scipy_peak_estimate_mib(js["csr_bytes"], lean=True)
            if not args.paper_scipy:
                p["scipy_not_run"] = "--no-paper-scipy"
            elif need > 0.9 * have:
                p["scipy_not_run"] = (f"its Jacobian has {js['nnz']:,} nonzeros "
                                      f"({js['csr_bytes'] / 2 ** 30:.1f} GiB as CSR); estimated "
                                      f"peak {need / 1024:.1f} GiB (as an operator) > 90 % of "
                                      f"the {have / 1024:.1f} GiB available")
            else:
                how = ("the Jacobian as a LinearOperator: the sparse-matrix form would need "
                       f"~{scipy_peak_estimate_mib(js['csr_bytes'], False) / 1024:.0f} GiB"
                       if lean else "the sparse Jacobian, as at the smaller scales")
                print(f"paper scale: scipy in a child process (J {js['nnz']:,} nonzeros, "
                      f"{js['csr_bytes'] / 2 ** 30:.1f} GiB as CSR; {how}; estimated peak "
                      f"{need / 1024:.1f} GiB)...", flush=True)
                cs = subprocess.run([sys.executable, "-m", "benchmarks.train_speed",
                                     "--child-scipy", "30x15x1000", "--paper-iterations",
                                     str(args.paper_scipy_iterations), "--threads", "1"]
                                    + (["--lean-scipy"] if lean else [])
                                    + (["--lsmr-default"] if args.lsmr_maxiter is None
                                       and args.lsmr_tol is None else
                                       ["--lsmr-maxiter", str(args.lsmr_maxiter),
                                        "--lsmr-tol", str(args.lsmr_tol)]),
                                    capture_output=True, text=True)
                p["scipy_config"] = how
                if cs.returncode != 0:
                    p["scipy_not_run"] = (f"the scipy child failed (exit {cs.returncode}; "
                                          f"-9: killed, out of memory): {cs.stderr[-1500:]}")
                else:
                    sci = json.loads(cs.stdout.strip().splitlines()[-1])
                    ours1 = p.get("one_thread", p)
                    p.update(scipy_figures(sci, p, ours1))
                    p["scipy_peak_rss_mib"] = round(sci["peak_rss_mib"], 1)
                    p["scale"] = "30x15x1000"
                    print_ratio(p, args.threads)
            if "scipy_not_run" in p:
                print(f"paper scale: scipy not run: {p['scipy_not_run']}", flush=True)
    if args.algorithm1:
        kinds = ("true", "estimated") if args.algorithm1_poses == "both" else (args.algorithm1_poses,)
        where = [w.strip() for w in args.algorithm1_on.split(",") if w.strip()]
        out["algorithm1"] = {}
        for poses in kinds:
            for on in where:
                key = poses if on == "threads" else f"{poses}_{on}"
                print(f"Algorithm 1 at {args.algorithm1} (K = 5) from {poses} poses on {on} "
                      "in a child process...", flush=True)
                cp = subprocess.run([sys.executable, "-m", "benchmarks.train_speed",
                                     "--child-algorithm1", args.algorithm1, "--threads",
                                     str(args.threads), "--algorithm1-poses", poses,
                                     "--algorithm1-on", on],
                                    capture_output=True, text=True)
                if cp.returncode != 0:
                    out["algorithm1"][key] = {"error": cp.stderr[-2000:]}
                    continue
                a = json.loads(cp.stdout.strip().splitlines()[-1])
                a["goal_20min_8gib"] = bool(a["total_wall_s"] <= 1200
                                            and a["peak_rss_mib"] <= 8192)
                a["goal_5min_2gib"] = bool(a["total_wall_s"] <= 300
                                           and a["peak_rss_mib"] <= 2048)
                out["algorithm1"][key] = a
                mem = (f"peak RSS {a['peak_rss_mib']:.0f} MiB" if on == "threads" else
                       f"peak RSS {a['peak_rss_mib']:.0f} MiB summed (driver "
                       f"{a['driver_peak_rss_mib']:.0f}, workers "
                       f"{', '.join(f'{m:.0f}' for m in a['worker_peak_rss_mib'])})")
                print(f"Algorithm 1 at {a['scale']} from {poses} poses on {on} "
                      f"({a['threads']}): {a['total_wall_s']:.0f} s wall, "
                      f"{a['total_cpu_s']:.0f} s CPU, {mem}; starting poses "
                      f"{a['init_s']:.1f} s (not in the wall time); final energy "
                      f"{a['localopts'][-1]['energy'] if a['localopts'] else None}; pose error "
                      f"(joint DOFs, mean |deg|) {a['pose_error_deg_start']:.2f} at the start, "
                      f"{a['pose_error_deg_end']:.2f} at the end", flush=True)
    ran = [r for r in out["scales"] + [out.get("paper", {})] if "ratio" in r]
    if ran:
        out["ratio_like_for_like_min"] = min(r["ratio_like_for_like"] for r in ran)
        out["ratio_min"] = min(r["ratio"] for r in ran)
        out["ratio_1thread_min"] = min(r["ratio_1thread"] for r in ran)
        out["ratio_per_trial_min"] = min(r["ratio_per_trial"] for r in ran)
    out["scipy_lsmr_maxiter"], out["scipy_lsmr_tol"] = args.lsmr_maxiter, args.lsmr_tol
    if np.isfinite(out.get("paper", {}).get("ratio_like_for_like", np.nan)):
        out["goal_10x_met"] = bool(out["paper"]["ratio_like_for_like"] >= 10)
    else:
        out["goal_10x_met"] = None        # not measured at the paper's scale
    emit(out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
