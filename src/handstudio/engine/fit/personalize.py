"""Fitting a subject with the model held fixed: the lifted Levenberg-Marquardt problem of
docs/method.md section 4 (eq. 19-24, Algorithm 1's test-time part).

Unknowns: one pose theta_f per frame, the subject's shape beta, and one surface
coordinate u_fn per data point (lifted, eq. 20). Energy:

    E = sum_f sum_n [rho(|W Q (x - S(u; P(theta_f, beta)))|^2) + l_n rho_perp((1 - n.S_perp)^2)]
        + l_shape' E_shape(beta)  (17)  + l_pose' sum_f E_pose(theta_f)  (18)

where the priors' weights are given per point and per (1 mm)^2 (l' = l * points * 1e-6) so
the same option value means the same thing for any number of points.

Each LM iteration linearises every residual, eliminates each point's u (2 numbers, its own
residuals only) with a vectorised 2 x 2 Schur complement, and solves the reduced system over
(theta_1 .. theta_F, beta), which is block-arrow shaped: each frame's pose block couples
only to beta. That is solved by a second block elimination (per-frame D x D Cholesky, then
a K x K system), so the cost grows linearly with the number of frames. u steps are applied
by walking across triangle edges; then, before the trial energy is compared, every u takes
`FitOptions.u_steps` damped Gauss-Newton steps in its own energy with the trial's pose
(a point's u touches only its own terms, so this can only lower E): it supplies the
tangential slide of the correspondences that the joint linearisation misses (the surface
curves), and on the benchmark (benchmarks.fit_solvers) it reaches a given energy in about a
third of the LM iterations. The linearisation goes straight from the compiled kernel to the
normal-equation blocks (engine.fit.energy.frame_blocks), and the first one gives the
starting energy. Between non-linear stages a discrete update (24) moves
every u to the best of its current value and a fixed coarse sample U_samp of the surface.

The schedule is data (`Stage` list); the default is Algorithm 1 with the model fixed:
LocalOpt(4) with Cauchy, switch to Geman-McClure, LocalOpt(4).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, replace

import numpy as np
import scipy.linalg as sla
from scipy.spatial import cKDTree

from handstudio.engine.core.cancel import Cancelled, is_cancelled
from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.fit.energy import (TermWeights, frame_blocks, frame_terms, ray_matrices,
                                          refine_correspondences)
from handstudio.engine.fit.kernels import schur_point_kernel
from handstudio.engine.fit.robust import rho
from handstudio.engine.fit.schedules import PAPER_SCHEDULE, Stage
from handstudio.engine.model.hand_model import HandModel
from handstudio.engine.model.kinematics import pose_jacobians, pose_vertices
from handstudio.engine.surface.loop import LoopSurface, surface_for, vertex_normals

MM2 = 1e-6  # (1 mm)^2 in m^2: the unit of the priors' weights
DIAG_FLOOR = 1e-4  # LM damping uses max(diag, DIAG_FLOOR * max(diag)) per block


DEFAULT_SCHEDULE = PAPER_SCHEDULE   # a bare FitOptions: Algorithm 1's test-time part


@dataclass(frozen=True)
class FitOptions:
    """Weights, kernels and the schedule of a personalisation fit (defaults: sensible for
    hands in metres seen by a depth camera)."""

    terms: TermWeights = TermWeights()
    zeta_camera: float = 0.5      # zeta used for frames that have a camera (ray known)
    l_shape: float = 0.05         # shape prior (17), per point per mm^2
    l_pose: float = 1000.0        # joint-limit barrier (18), per point per mm^2
    schedule: tuple = DEFAULT_SCHEDULE
    fixed_dofs: tuple = ()        # indices of theta held fixed (e.g. the wrist)
    tol: float = 1e-6             # relative energy decrease that ends a NonLinear stage
    mu0: float = 1e-2             # initial LM damping (Marquardt, relative to the diagonal)
    sample_level: int = 1         # U_samp: the limit-mesh vertices of this level
    use_normals: bool = True
    u_steps: int = 1              # per-point Gauss-Newton steps on u after each LM step


@dataclass
class FitState:
    """Variables of the lifted problem. thetas (F, D), beta (K,), faces/barys per frame."""

    thetas: np.ndarray
    beta: np.ndarray
    faces: list
    barys: list

    def copy(self) -> "FitState":
        return FitState(self.thetas.copy(), self.beta.copy(), [f.copy() for f in self.faces],
                        [b.copy() for b in self.barys])


@dataclass(frozen=True, eq=False)
class FitFrames:
    """The data: per frame points (N_f, 3), normals or None, ray matrices (N_f, 3, 3)."""

    points: list
    normals: list
    rays: list
    has_camera: list

    @property
    def n_points(self) -> int:
        return int(sum(len(p) for p in self.points))


@dataclass(frozen=True, eq=False)
class FitReport:
    """Outcome of a fit: final state, energies, per-point distances and why it stopped."""

    state: FitState
    energy: float
    terms: dict
    history: list            # (iteration, energy) after every accepted or final step
    distances: list          # per frame (N_f,) |x - S(u)| in metres
    iterations: int
    seconds: float
    reason: str
    converged: bool


def make_frames(frames, zeta: float) -> FitFrames:
    """FitFrames from engine.data.frame.Frame objects (or (points, normals, has_camera) tuples)."""
    pts, nrm, rays, cam = [], [], [], []
    for i, fr in enumerate(frames):
        if isinstance(fr, tuple):
            p, n, c = fr
        else:
            p, n, c = fr.points, fr.normals, fr.camera is not None
        p = np.asarray(p, float)
        if p.ndim != 2 or p.shape[1] != 3 or len(p) == 0:
            raise HandStudioError(f"frame {i}: no points to fit (shape {p.shape})")
        if not np.all(np.isfinite(p)):
            raise HandStudioError(f"frame {i}: points contain NaN or infinite values")
        if n is not None:
            n = np.asarray(n, float)
            if n.shape != p.shape or not np.all(np.isfinite(n)):
                n = None
        pts.append(p); nrm.append(n); cam.append(bool(c))
        rays.append(ray_matrices(p, bool(c), zeta))
    return FitFrames(pts, nrm, rays, cam)


def point_blocks(Ju: np.ndarray, Jx: np.ndarray, r: np.ndarray) -> dict:
    """Normal-equation blocks of one frame's points.

    Ju (N, R, 2), Jx (N, R, X), r (N, R) -> Huu (N, 3) as (uu00, uu01, uu11), Hux (N, 2, X),
    gu (N, 2), Hxx (X, X), gx (X,). Written as elementwise products over the few residual
    rows plus one BLAS product, which beats stacked tiny matmuls by far.
    """
    R = Ju.shape[1]
    Huu = np.zeros((len(Ju), 3))
    Hux = np.zeros((len(Ju), 2, Jx.shape[2]))
    gu = np.zeros((len(Ju), 2))
    for k in range(R):
        a, b = Ju[:, k, 0], Ju[:, k, 1]
        Huu[:, 0] += a * a
        Huu[:, 1] += a * b
        Huu[:, 2] += b * b
        Hux[:, 0] += a[:, None] * Jx[:, k]
        Hux[:, 1] += b[:, None] * Jx[:, k]
        gu[:, 0] += a * r[:, k]
        gu[:, 1] += b * r[:, k]
    Jf = Jx.reshape(-1, Jx.shape[2])
    return dict(Huu=Huu, Hux=Hux, gu=gu, Hxx=Jf.T @ Jf, gx=Jf.T @ r.ravel())


def damped_inverse(Huu: np.ndarray, mu: float):
    """Inverse of the Marquardt-damped 2 x 2 blocks and the Cholesky factor of it.

    Huu (N, 3) symmetric (00, 01, 11) -> inv (3, N) as (00, 01, 11), and L00, L10, L11 with
    inv = L L^T (L lower triangular).
    """
    # Marquardt damping plus a Levenberg floor shared by all points (a tenth of the median
    # curvature): a point whose surface is flat in u must not take a huge step in u
    tr = Huu[:, 0] + Huu[:, 2]
    floor = np.maximum(DIAG_FLOOR * np.maximum(Huu[:, 0], Huu[:, 2]),
                       0.05 * np.median(tr) if len(tr) else 0.0)
    a = Huu[:, 0] + mu * np.maximum(Huu[:, 0], floor) + 1e-12
    b = Huu[:, 1]
    c = Huu[:, 2] + mu * np.maximum(Huu[:, 2], floor) + 1e-12
    det = a * c - b * b
    i00, i01, i11 = c / det, -b / det, a / det
    L00 = np.sqrt(i00)
    L10 = i01 / L00
    L11 = np.sqrt(np.maximum(i11 - L10 * L10, 0.0))
    return np.stack([i00, i01, i11]), L00, L10, L11


class Personalizer:
    """LM solver for one subject (model fixed). Build once per model; call `fit`."""

    def __init__(self, model: HandModel, options: FitOptions = FitOptions()):
        self.model = model
        self.opt = options
        self.surf: LoopSurface = surface_for(model.faces, model.n_vertices)
        A, Fs, f0, b0 = self.surf.limit_mesh_operator(options.sample_level)
        self._samp_A, self._samp_F = A, Fs
        # U_samp: limit-mesh vertices, nudged 1e-3 into their faces so that none sits
        # exactly on a control vertex (where u-derivatives degenerate)
        self._samp_f, self._samp_b = f0, b0 * (1.0 - 3e-3) + 1e-3
        D = model.n_dofs
        jmask = model.dof_bone >= 0
        self._lo = np.where(jmask, model.theta_min, -np.inf)
        self._hi = np.where(jmask, model.theta_max, np.inf)
        free = np.ones(D, bool)
        free[list(options.fixed_dofs)] = False
        self._free_theta = free

    # ---- energy ------------------------------------------------------------------------
    def _tw(self, kernel: str, has_camera: bool) -> TermWeights:
        return replace(self.opt.terms, kernel=kernel,
                       zeta=self.opt.zeta_camera if has_camera else 1.0)

    def _prior_weights(self, data: FitFrames):
        n = max(data.n_points, 1)
        return self.opt.l_shape * n * MM2, [self.opt.l_pose * len(p) * MM2 for p in data.points]

    def _pose_violation(self, theta):
        below = np.minimum(theta - self._lo, 0.0)
        above = np.maximum(theta - self._hi, 0.0)
        return np.where(np.isfinite(below), below, 0.0) + np.where(np.isfinite(above), above, 0.0)

    def energy(self, state: FitState, data: FitFrames, kernel: str):
        """Total energy and its terms; also per-frame distances."""
        e_data, dists = 0.0, []
        for f in range(len(data.points)):
            P = pose_vertices(self.model, state.thetas[f], state.beta)
            t = frame_terms(self.surf, P, state.faces[f], state.barys[f], data.points[f],
                            data.normals[f], data.rays[f], self._tw(kernel, data.has_camera[f]),
                            use_normals=self.opt.use_normals)
            e_data += float(t.energy.sum())
            dists.append(t.dist)
        total, terms = self._with_priors(state, data, e_data)
        return total, terms, dists

    def _with_priors(self, state: FitState, data: FitFrames, e_data: float):
        """(total energy, terms) from the data energy: adds the shape (17) and pose (18) priors."""
        ls, lp = self._prior_weights(data)
        b = state.beta
        e_shape = ls * float((1 - b[0]) ** 2 + np.sum(b[1:] ** 2))
        e_pose = sum(lp[f] * float(np.sum(self._pose_violation(state.thetas[f]) ** 4))
                     for f in range(len(data.points)))
        return e_data + e_shape + e_pose, {"data": e_data, "shape": e_shape, "pose": e_pose}

    # ---- discrete update (24) ------------------------------------------------------------
    def discrete_update(self, state: FitState, data: FitFrames, kernel: str,
                        k: int = 8, only_samples: bool = False) -> None:
        """u <- argmin over {u} u U_samp of each point's data energy, eq. (24). In place.

        Returns how many correspondences changed.
        """
        changed = 0
        for f in range(len(data.points)):
            P = pose_vertices(self.model, state.thetas[f], state.beta)
            X, Nn = self._samples(P)
            tw = self._tw(kernel, data.has_camera[f])
            pts, nrm, Mn = data.points[f], data.normals[f], data.rays[f]
            kk = min(k, len(X))
            _, cand = cKDTree(X, balanced_tree=False, compact_nodes=False).query(pts, k=kk)
            cand = cand.reshape(len(pts), kk)
            diff = pts[:, None, :] - X[cand]
            rd = np.einsum("nij,nkj->nki", Mn, diff)
            e = rho(np.einsum("nki,nki->nk", rd, rd), tw.kernel, tw.sigma)
            if nrm is not None and self.opt.use_normals and tw.l_normal > 0:
                en = 1.0 - np.einsum("ni,nki->nk", nrm, Nn[cand])
                e = e + tw.l_normal * rho(en * en, tw.kernel, tw.sigma_n)
            best = np.argmin(e, axis=1)
            ebest = e[np.arange(len(pts)), best]
            pick = cand[np.arange(len(pts)), best]
            if only_samples or state.faces[f] is None or len(state.faces[f]) != len(pts):
                state.faces[f] = self._samp_f[pick].copy()
                state.barys[f] = self._samp_b[pick].copy()
                changed += len(pts)
                continue
            cur = frame_terms(self.surf, P, state.faces[f], state.barys[f], pts, nrm, Mn, tw,
                              use_normals=self.opt.use_normals).energy
            better = ebest < cur - 1e-15
            state.faces[f][better] = self._samp_f[pick[better]]
            state.barys[f][better] = self._samp_b[pick[better]]
            changed += int(better.sum())
        return changed

    def _samples(self, P):
        """U_samp's posed points (exact limit positions) and their normals (S, 3) each.

        Normals are those of the sample mesh (the limit mesh of level `sample_level`): they
        only rank candidates; the chosen u is then evaluated exactly.
        """
        X = np.asarray(self._samp_A @ P)
        return X, vertex_normals(X, self._samp_F)

    # ---- one linearisation -----------------------------------------------------------------
    def _linearize(self, state: FitState, data: FitFrames, kernel: str, free_beta: bool,
                   energies: list | None = None):
        """Per frame normal-equation blocks (see `point_blocks`) at `state`; with `energies`
        (a list) also appends each frame's data energy (the kernel has it for free)."""
        blocks = []
        for f in range(len(data.points)):
            jac = pose_jacobians(self.model, state.thetas[f], state.beta,
                                 wrt=("theta", "beta") if free_beta else ("theta",))
            dP = jac.dP_dtheta[:, :, self._free_theta]
            if free_beta:
                dP = np.concatenate([dP, jac.dP_dbeta], axis=2)
            e, blk = frame_blocks(self.surf, jac.P, state.faces[f], state.barys[f],
                                  data.points[f], data.normals[f], data.rays[f],
                                  self._tw(kernel, data.has_camera[f]), dP,
                                  use_normals=self.opt.use_normals)
            blocks.append(blk)
            if energies is not None:
                energies.append(float(e.sum()))
        return blocks

    def _solve(self, state, data, blocks, mu, free_beta):
        """Damped reduced system -> (dthetas (F, D), dbeta (K,), du list)."""
        F = len(blocks)
        D = self.model.n_dofs
        Df = int(self._free_theta.sum())
        K = self.model.K if free_beta else 0
        ls, lp = self._prior_weights(data)
        Ainv_list, C_list, b_list, inv_uu = [], [], [], []
        Bbb = np.zeros((K, K))
        bb = np.zeros(K)
        if free_beta:
            b = state.beta
            Bbb += ls * np.eye(K)
            res = b.copy()
            res[0] -= 1.0
            bb += ls * res
        for f, blk in enumerate(blocks):
            Huu, Hux, gu = blk["Huu"], blk["Hux"], blk["gu"]
            # Schur complement with inv = L L^T: Hux^T inv Hux = Y^T Y, Y = L^T Hux (the
            # damping as damped_inverse, compiled: schur_point_kernel)
            n_pts = len(Huu)
            med = 0.05 * float(np.median(Huu[:, 0] + Huu[:, 2])) if n_pts else 0.0
            inv = np.empty((3, n_pts))
            Y = np.empty((2 * n_pts, Hux.shape[2]))
            z = np.empty(2 * n_pts)
            schur_point_kernel(Huu, Hux, gu, float(mu), med, DIAG_FLOOR, inv, Y, z)
            inv_uu.append(inv)
            S = blk["Hxx"] - Y.T @ Y
            g = blk["gx"] - Y.T @ z
            # pose prior (18) on this frame's free joint DOFs
            th = state.thetas[f][self._free_theta]
            viol = self._pose_violation(state.thetas[f])[self._free_theta]
            Jp = 2.0 * np.sqrt(lp[f]) * viol
            rp = np.sqrt(lp[f]) * viol ** 2
            S[:Df, :Df] += np.diag(Jp * Jp)
            g[:Df] += Jp * rp
            A = S[:Df, :Df].copy()
            # Marquardt damping with a floor: a DOF the data barely sees (a hidden finger)
            # must not take a huge step from a tiny gradient
            dA = np.diag(A)
            A[np.diag_indices(Df)] += mu * np.maximum(dA, DIAG_FLOOR * max(dA.max(), 1e-30)) + 1e-12
            C = S[:Df, Df:]
            Bbb += S[Df:, Df:]
            bb += g[Df:]
            try:
                cf = sla.cho_factor(A, check_finite=True)
                Ainv = lambda rhs, cf=cf: sla.cho_solve(cf, rhs)
            except (np.linalg.LinAlgError, ValueError):
                Ap = np.linalg.pinv(A)
                Ainv = lambda rhs, Ap=Ap: Ap @ rhs
            Ainv_list.append(Ainv)
            C_list.append(C)
            b_list.append(g[:Df])
            del th
        dbeta = np.zeros(self.model.K)
        if K:
            Bred = Bbb.copy()
            dB = np.diag(Bbb)
            Bred[np.diag_indices(K)] += mu * np.maximum(dB, DIAG_FLOOR * max(dB.max(), 1e-30)) + 1e-12
            rhs = bb.copy()
            for Ainv, C, g in zip(Ainv_list, C_list, b_list):
                Bred -= C.T @ Ainv(C)
                rhs -= C.T @ Ainv(g)
            dbeta = -np.linalg.solve(Bred, rhs)
        dthetas = np.zeros((F, D))
        du = []
        # predicted decrease of the Gauss-Newton model: -(2 g.delta + delta^T H delta)
        lin, quad = 0.0, 0.0
        if K:
            res = state.beta.copy()
            res[0] -= 1.0
            lin += ls * float(res @ dbeta)
            quad += ls * float(dbeta @ dbeta)
        for f, (Ainv, C, g) in enumerate(zip(Ainv_list, C_list, b_list)):
            dth = -Ainv(g + (C @ dbeta if K else 0.0))
            dthetas[f, self._free_theta] = dth
            dx = np.concatenate([dth, dbeta]) if K else dth
            blk = blocks[f]
            Hd = blk["Hux"] @ dx                                  # (N, 2)
            h = blk["gu"] + Hd
            inv = inv_uu[f]
            d = -np.stack([inv[0] * h[:, 0] + inv[1] * h[:, 1],
                           inv[1] * h[:, 0] + inv[2] * h[:, 1]], axis=1)
            du.append(d)
            Huu = blk["Huu"]
            quad += float(dx @ blk["Hxx"] @ dx + np.sum(
                Huu[:, 0] * d[:, 0] ** 2 + 2 * Huu[:, 1] * d[:, 0] * d[:, 1]
                + Huu[:, 2] * d[:, 1] ** 2) + 2 * np.sum(d * Hd))
            lin += float(blk["gx"] @ dx + np.sum(blk["gu"] * d))
            viol = self._pose_violation(state.thetas[f])[self._free_theta]
            Jp = 2.0 * np.sqrt(lp[f]) * viol
            lin += float((Jp * np.sqrt(lp[f]) * viol ** 2) @ dth)
            quad += float(np.sum((Jp * dth) ** 2))
        self._predicted = -(2.0 * lin + quad)
        return dthetas, dbeta, du

    def _trial_energy(self, state: FitState, data: FitFrames, kernel: str):
        """Energy and terms of a trial state, after moving every u downhill in its own
        energy with the trial's pose and shape (`u_steps` damped Gauss-Newton steps per point,
        engine.fit.energy.refine_correspondences; in place on state.faces/barys). With the
        pose held, each u_n touches only its own point's terms, so this never raises E; it
        takes the tangential slide of the correspondences that the linearised joint step
        cannot model (the surface's curvature), at the cost of about two energy evaluations.
        """
        e_data = 0.0
        for f in range(len(data.points)):
            P1 = self.surf.refine(pose_vertices(self.model, state.thetas[f], state.beta))
            state.faces[f], state.barys[f], e = refine_correspondences(
                self.surf, P1, state.faces[f], state.barys[f], data.points[f],
                data.normals[f], data.rays[f], self._tw(kernel, data.has_camera[f]),
                steps=self.opt.u_steps, walk=self._walk_u, use_normals=self.opt.use_normals)
            e_data += float(e.sum())
        return self._with_priors(state, data, e_data)

    _walk_u = True  # u steps walk across triangle edges (False: each u stays in its face)

    def _apply_step(self, state: FitState, dthetas, dbeta, du) -> FitState:
        new = state.copy()
        new.thetas = state.thetas + dthetas
        new.beta = state.beta + dbeta
        for f in range(len(du)):
            new.faces[f], new.barys[f] = self.surf.walk(state.faces[f], state.barys[f], du[f])
        return new

    # ---- NonLinear(N) --------------------------------------------------------------------
    def nonlinear(self, state: FitState, data: FitFrames, stage: Stage, it0: int,
                  history: list, progress=None, cancel=None, total_iters: int = 0,
                  stage_name: str = ""):
        """Up to stage.iterations LM iterations. Returns (state, energy, iterations, reason)."""
        free_beta = "beta" in stage.free
        blocks = None
        if stage.iterations > 0:   # the first linearisation gives the starting energy too
            e_frames: list = []
            blocks = self._linearize(state, data, stage.kernel, free_beta, e_frames)
            E, terms = self._with_priors(state, data, sum(e_frames))
        else:
            E, terms, _ = self.energy(state, data, stage.kernel)
        if not np.isfinite(E):
            raise HandStudioError("the starting state has a non-finite energy")
        mu = self.opt.mu0 if stage.mu0 is None else float(stage.mu0)
        nu = 2.0
        it = 0
        reason = "iterations"
        while it < stage.iterations:
            if is_cancelled(cancel):
                raise Cancelled(state=state, iterations=it)
            if blocks is None:
                blocks = self._linearize(state, data, stage.kernel, free_beta)
            dth, db, du = self._solve(state, data, blocks, mu, free_beta)
            if not (np.all(np.isfinite(dth)) and np.all(np.isfinite(db))
                    and all(np.all(np.isfinite(d)) for d in du)):
                mu *= 10.0
                if mu > 1e10:
                    reason = "diverged (non-finite step)"
                    break
                continue
            trial = self._apply_step(state, dth, db, du)
            Et, tterms = self._trial_energy(trial, data, stage.kernel)
            it += 1
            if np.isfinite(Et) and Et < E:
                rel = (E - Et) / max(E, 1e-300)
                gain = (E - Et) / max(self._predicted, 1e-300)
                state, E, terms = trial, Et, tterms
                blocks = None
                # Nielsen's damping update from the gain ratio
                mu = max(mu * max(1.0 / 3.0, 1.0 - (2.0 * min(gain, 1.0) - 1.0) ** 3), 1e-9)
                nu = 2.0
                history.append((it0 + it, E))
                if progress is not None:
                    progress(it0 + it, total_iters, {"stage": stage_name, "iteration": it0 + it,
                                                     "energy": E, "terms": dict(terms),
                                                     "kernel": stage.kernel,
                                                     "theta": state.thetas.copy(),
                                                     "beta": state.beta.copy()})
                if rel < self.opt.tol:
                    reason = "converged"
                    break
            else:
                mu *= nu
                nu *= 2.0
                if mu > 1e8:
                    reason = "converged (no further decrease)"
                    break
        return state, E, it, reason

    # ---- the schedule --------------------------------------------------------------------
    def fit(self, frames, thetas0, beta0=None, state0: FitState | None = None,
            progress=None, cancel=None, schedule=None) -> FitReport:
        """Personalise: fit per-frame poses, the shape and correspondences to `frames`.

        frames: list of engine.data.frame.Frame (or (points, normals, has_camera) tuples);
        thetas0 (F, D) or (D,) initial poses; beta0 (K,) initial shape (default (1, 0..)).
        progress(step, total, info) is called after every accepted iteration; `cancel`
        (object with .cancelled or a callable) is checked every iteration. A cancelled fit
        returns its best state so far with reason "cancelled".
        """
        t0 = time.perf_counter()
        data = make_frames(frames, self.opt.zeta_camera)
        F = len(data.points)
        D, K = self.model.n_dofs, self.model.K
        th = np.array(thetas0, float)
        if th.ndim == 1:
            th = np.tile(th, (F, 1))
        if th.shape != (F, D):
            raise HandStudioError(f"initial poses must be ({F}, {D}), got {th.shape}")
        if not np.all(np.isfinite(th)):
            raise HandStudioError("initial poses contain NaN or infinite values")
        beta = self.model.default_beta() if beta0 is None else np.array(beta0, float).reshape(K)
        schedule = tuple(schedule or self.opt.schedule)
        if state0 is not None:
            state = state0.copy()
        else:
            state = FitState(th, beta, [None] * F, [None] * F)
            self.discrete_update(state, data, schedule[0].kernel, only_samples=True)
        history: list = []
        total = sum(s.repeats * s.iterations for s in schedule)
        it_total = 0
        reason, converged = "finished", False
        best = state.copy()
        kernel = schedule[0].kernel
        E, terms, _ = self.energy(state, data, kernel)
        history.append((0, E))
        try:
            for si, stage in enumerate(schedule):
                kernel = stage.kernel
                for rep in range(stage.repeats):
                    state, E, n_it, why = self.nonlinear(
                        state, data, stage, it_total, history, progress, cancel, total,
                        stage_name=f"stage {si + 1}/{len(schedule)} ({stage.kernel}) "
                                   f"LocalOpt {rep + 1}/{stage.repeats}")
                    it_total += n_it
                    best = state.copy()
                    if why.startswith("diverged"):
                        reason = why
                        raise StopIteration
                    changed = self.discrete_update(state, data, kernel)
                    reason, converged = why, why.startswith("converged")
                    if converged and changed == 0:
                        break  # the remaining LocalOpt repeats of this stage would be no-ops
        except Cancelled as exc:
            # the running LocalOpt's newest accepted iterate: LM only accepts decreases and
            # the discrete updates never increase E, so it is the best state under its kernel
            state = exc.state if exc.state is not None else best
            it_total += exc.iterations
            reason, converged = "cancelled", False
        except StopIteration:
            state = best
        E, terms, dists = self.energy(state, data, kernel)
        return FitReport(state, E, terms, history, dists, it_total,
                         time.perf_counter() - t0, reason, converged)
