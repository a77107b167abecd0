"""Fitting a subject with the model held fixed: the lifted Levenberg-Marquardt problem of
docs/method.md section 4 (eq. 19-24, Algorithm 1's test-time part).

Unknowns: one pose theta_f per frame, the subject's shape beta, and one surface
coordinate u_fn per data point (lifted, eq. 20). Energy:

    E = sum_f sum_n [rho(|W Q (x - S(u; P(theta_f, beta)))|^2) + l_n rho_perp((1 - n.S_perp)^2)]
        + l_shape' E_shape(beta)  (17)  + l_pose' sum_f E_pose(theta_f)  (18)

where the priors' weights are given per point and per (1 mm)^2 (l' = l * points * 1e-6) so
the same option value means the same thing for any number of points (the priors are
engine.solve.priors').

Each NonLinear(N) is engine.solve.lm's Levenberg-Marquardt loop over a
PersonalizationProblem: the problem describes one subject's linearisation, damped step and
trial (its states are FitIterates: the lifted variables and their energy), the loop does the
damping, acceptance, cancellation and progress. A Personalizer holds only what the model and
the options fix, so the loop's state is never on it.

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

from handstudio.engine.core.cancel import Cancelled
from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.fit.closest import closest_points
from handstudio.engine.fit.energy import (TermWeights, frame_blocks, frame_terms, ray_matrices,
                                          refine_correspondences)
from handstudio.engine.fit.data_term_kernels import schur_point_kernel
from handstudio.engine.fit.robust import rho
from handstudio.engine.fit.schedules import DEFAULT_FIT, PAPER_SCHEDULE, Stage, fit_schedule
from handstudio.engine.model.hand_model import HandModel
from handstudio.engine.model.kinematics import forward_kinematics, pose_jacobians, pose_vertices
from handstudio.engine.model.spheres import collision_spheres
from handstudio.engine.solve.lm import (DAMPING_FLOOR, LMProblem, LMStage, levenberg_marquardt,
                                        marquardt_damping)
from handstudio.engine.solve.priors import (MM2, collision_prior, joint_limits, pose_prior,
                                            prior_weight, shape_prior)
from handstudio.engine.surface.loop import LoopSurface, surface_for, vertex_normals

__all__ = ["MM2", "DEFAULT_SCHEDULE", "FitOptions", "FitState", "FitFrames", "FitReport",
           "FitIterate", "FitStep", "make_frames", "point_blocks", "damped_inverse",
           "Personalizer", "PersonalizationProblem"]


DEFAULT_SCHEDULE = PAPER_SCHEDULE   # a bare FitOptions: Algorithm 1's test-time part


@dataclass(frozen=True)
class FitOptions:
    """Weights, kernels and the schedule of a personalisation fit (defaults: sensible for
    hands in metres seen by a depth camera)."""

    terms: TermWeights = TermWeights()
    zeta_camera: float = 0.5      # zeta used for frames that have a camera (ray known)
    l_shape: float = 0.05         # shape prior (17), per point per mm^2
    l_pose: float = 1000.0        # joint-limit barrier (18), per point per mm^2
    l_collision: float = 0.0      # interpenetration of the collision spheres, per point
                                  # per mm^2 of overlap (engine.solve.priors.collision_prior);
                                  # off by default, from measurement (docs/closed-hands.md):
                                  # 0.003 cuts fitted fists' overlap ~9 -> ~1.5 mm at about
                                  # the same MAE, but costs the synthetic evaluation 12 %
                                  # test RMSE (its poses interpenetrate) and finds no more poses
    schedule: tuple = DEFAULT_SCHEDULE
    fixed_dofs: tuple = ()        # indices of theta held fixed (e.g. the wrist)
    tol: float = 1e-6             # relative energy decrease that ends a NonLinear stage
    mu0: float = 1e-2             # initial LM damping (Marquardt, relative to the diagonal)
    sample_level: int = 1         # U_samp: the limit-mesh vertices of this level
    use_normals: bool = True
    u_steps: int = 1              # per-point Gauss-Newton steps on u after each LM step
    final_iterations: int = 5     # the last NonLinear after the global discrete update
                                  # (Personalizer.fit(final=True))
    final_zeta: float = 1.0       # zeta of that last step: the plain distance, the one a fit
                                  # reports (the lifted u then end at the closest points)


WRIST_DOFS = ("wrist-dev", "wrist-flex")


def default_options(model: HandModel, **changes) -> FitOptions:
    """FitOptions for fitting a subject: the fast test-time schedule, and the wrist DOFs
    held fixed (the template has no forearm, so the two wrist rotations act on the same
    rigid palm as the global rotation: a null space)."""
    fixed = tuple(i for i, n in enumerate(model.dof_names) if n in WRIST_DOFS)
    base = FitOptions(fixed_dofs=fixed, schedule=fit_schedule(DEFAULT_FIT), tol=1e-4)
    from dataclasses import replace
    return replace(base, **changes)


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
    closest: list | None = None   # per frame (N_f,) distance to the closest point of the
                                  # posed limit surface (m), with fit(final=True)
    global_changed: int = 0       # correspondences the global discrete update moved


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
    floor = np.maximum(DAMPING_FLOOR * np.maximum(Huu[:, 0], Huu[:, 2]),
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


@dataclass
class FitIterate:
    """The personalisation LM's state (engine.solve.lm): the lifted variables and what was
    evaluated at them, the energy and its terms ({"data", "shape", "pose"}; None until
    evaluated)."""

    fit: FitState
    energy: float | None = None
    terms: dict | None = None


@dataclass(frozen=True, eq=False)
class FitStep:
    """One LM step of the personalisation: dthetas (F, D) (zero on fixed DOFs), dbeta (K,)
    (zero while beta is fixed), du per frame (N_f, 2) in barycentric coordinates."""

    dthetas: np.ndarray
    dbeta: np.ndarray
    du: list


class Personalizer:
    """One subject's fit with the model fixed (module docstring). Build once per model and
    options; it holds only what they fix (the limit surface, U_samp, the joint limits), so
    one Personalizer may run several fits at once. `fit` runs a schedule, `nonlinear` one
    NonLinear(N) (engine.solve.lm over a PersonalizationProblem)."""

    # u steps walk across triangle edges (engine.surface.loop.LoopSurface.walk); False keeps
    # every u in its face (benchmarks.fit_solvers' like-for-like row with external solvers)
    walk_u = True

    def __init__(self, model: HandModel, options: FitOptions = FitOptions()):
        self.model = model
        self.opt = options
        self.surf: LoopSurface = surface_for(model)
        A, Fs, f0, b0 = self.surf.limit_mesh_operator(options.sample_level)
        self._samp_A, self._samp_F = A, Fs
        # U_samp: limit-mesh vertices, nudged 1e-3 into their faces so that none sits
        # exactly on a control vertex (where u-derivatives degenerate)
        self._samp_f, self._samp_b = f0, b0 * (1.0 - 3e-3) + 1e-3
        self.lo, self.hi = joint_limits(model)
        self.spheres = collision_spheres(model) if options.l_collision > 0 else None
        free = np.ones(model.n_dofs, bool)
        free[list(options.fixed_dofs)] = False
        self.free_theta = free

    # ---- energy ------------------------------------------------------------------------
    def term_weights(self, kernel: str, has_camera: bool) -> TermWeights:
        """The data and normal terms' weights for a frame under `kernel` (zeta: the option's
        along the rays of a camera frame, 1 otherwise)."""
        return replace(self.opt.terms, kernel=kernel,
                       zeta=self.opt.zeta_camera if has_camera else 1.0)

    def prior_weights(self, data: FitFrames) -> tuple:
        """(l_shape', [l_pose'_f per frame]): the shape prior (17) weighed by all the
        subject's points, the pose barrier (18) by each frame's (engine.solve.priors)."""
        return (prior_weight(self.opt.l_shape, max(data.n_points, 1)),
                [prior_weight(self.opt.l_pose, len(p)) for p in data.points])

    def energy(self, state: FitState, data: FitFrames, kernel: str):
        """Total energy and its terms; also per-frame distances."""
        e_data, dists = 0.0, []
        for f in range(len(data.points)):
            P = pose_vertices(self.model, state.thetas[f], state.beta)
            t = frame_terms(self.surf, P, state.faces[f], state.barys[f], data.points[f],
                            data.normals[f], data.rays[f],
                            self.term_weights(kernel, data.has_camera[f]),
                            use_normals=self.opt.use_normals)
            e_data += float(t.energy.sum())
            dists.append(t.dist)
        total, terms = self._with_priors(state, data, e_data)
        return total, terms, dists

    def _with_priors(self, state: FitState, data: FitFrames, e_data: float):
        """(total energy, terms) from the data energy: adds the shape (17) and pose (18)
        priors and, with FitOptions.l_collision > 0, the collision prior."""
        ls, lp = self.prior_weights(data)
        e_shape = shape_prior(state.beta, ls).energy
        e_pose = sum(pose_prior(state.thetas[f], self.lo, self.hi, lp[f]).energy
                     for f in range(len(data.points)))
        terms = {"data": e_data, "shape": e_shape, "pose": e_pose}
        total = e_data + e_shape + e_pose
        if self.spheres is not None:
            e_coll = sum(self.collision(state.thetas[f], state.beta, len(data.points[f])).energy
                         for f in range(len(data.points)))
            terms["collision"] = e_coll
            total += e_coll
        return total, terms

    def collision(self, theta, beta, n_points: int, jac=None):
        """The collision prior (engine.solve.priors.collision_prior) of pose theta (D,) with
        shape beta for a frame of n_points points (weight prior_weight(l_collision,
        n_points)); jac: a PoseJacobians at (theta, beta) for the Jacobians."""
        w = prior_weight(self.opt.l_collision, max(int(n_points), 1))
        if jac is None:
            J = forward_kinematics(self.model, theta, beta).joints
            return collision_prior(self.spheres, J, beta, w)
        return collision_prior(self.spheres, jac.J, beta, w, jac.dJ_dtheta, jac.dJ_dbeta)

    # ---- discrete update (24) ------------------------------------------------------------
    def discrete_update(self, state: FitState, data: FitFrames, kernel: str,
                        k: int = 8, only_samples: bool = False) -> int:
        """u <- argmin over {u} u U_samp of each point's data energy, eq. (24). In place.

        Returns how many correspondences changed.
        """
        changed = 0
        for f in range(len(data.points)):
            P = pose_vertices(self.model, state.thetas[f], state.beta)
            X, Nn = self._samples(P)
            tw = self.term_weights(kernel, data.has_camera[f])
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

    def global_update(self, state: FitState, data: FitFrames, kernel: str,
                      distances: list | None = None) -> int:
        """Eq. (24) over the whole surface: every u <- the better (in its point's data term
        under `kernel`, the point distance of eq. 11 without the normal term) of itself and
        the closest point of the posed limit surface (engine.fit.closest.closest_points).
        The normal term, which ranks candidates during the fit, is left out here so that
        the correspondences end at the closest points the fit reports. In place; returns
        how many changed. With a list `distances`, each frame's closest-point distances
        (N_f,) (m) are appended to it (the same pass: the data-to-model distances at this
        state)."""

        changed = 0
        for f in range(len(data.points)):
            P = pose_vertices(self.model, state.thetas[f], state.beta)
            P1 = self.surf.refine(P)
            fc, bc, dc = closest_points(self.surf, P, data.points[f], P1=P1)
            tw = self.term_weights(kernel, data.has_camera[f])
            args = (data.points[f], data.normals[f], data.rays[f], tw)
            e_new = frame_terms(self.surf, P, fc, bc, *args, use_normals=False).energy
            cur = frame_terms(self.surf, P, state.faces[f], state.barys[f], *args,
                              use_normals=False)
            if distances is not None:
                # a lifted u that is nearer still (the search ended in a local minimum
                # there) is the nearer surface point
                distances.append(np.minimum(dc, cur.dist))
            e_cur = cur.energy
            better = e_new < e_cur - 1e-15
            state.faces[f] = np.where(better, fc, state.faces[f])
            state.barys[f] = np.where(better[:, None], bc, state.barys[f])
            changed += int(better.sum())
        return changed

    def closest_distances(self, state: FitState, data: FitFrames) -> list:
        """Per frame (N_f,) the data-to-model distance of every point: to the closest point
        of the posed limit surface (engine.fit.closest.closest_points, or the point's own
        correspondence u where that is nearer), in metres."""

        out = []
        for f in range(len(data.points)):
            P = pose_vertices(self.model, state.thetas[f], state.beta)
            d = closest_points(self.surf, P, data.points[f])[2]
            if state.faces[f] is not None and len(state.faces[f]) == len(d):
                lifted = self.surf.evaluate(state.faces[f], state.barys[f], P).points
                d = np.minimum(d, np.linalg.norm(data.points[f] - lifted, axis=1))
            out.append(d)
        return out

    def _samples(self, P):
        """U_samp's posed points (exact limit positions) and their normals (S, 3) each.

        Normals are those of the sample mesh (the limit mesh of level `sample_level`): they
        only rank candidates; the chosen u is then evaluated exactly.
        """
        X = np.asarray(self._samp_A @ P)
        return X, vertex_normals(X, self._samp_F)

    # ---- NonLinear(N) --------------------------------------------------------------------
    def nonlinear(self, state: FitState, data: FitFrames, stage: Stage, it0: int,
                  history: list, progress=None, cancel=None, total_iters: int = 0,
                  stage_name: str = ""):
        """Up to stage.iterations LM iterations (engine.solve.lm.levenberg_marquardt over a
        PersonalizationProblem). Appends (iteration, energy) to `history` after every
        accepted step and calls progress(it0 + iteration, total_iters, info) with info
        {"stage", "iteration", "energy", "terms", "kernel", "theta", "beta"}; `cancel`
        raises Cancelled(state=the newest accepted FitState, iterations=...).
        Returns (state, energy, iterations, reason)."""
        problem = PersonalizationProblem(self, data, stage.kernel, "beta" in stage.free)
        lm_stage = LMStage(stage.iterations,
                           self.opt.mu0 if stage.mu0 is None else float(stage.mu0), self.opt.tol)

        def accepted(it, _total, info):
            history.append((it0 + it, info["energy"]))
            if progress is not None:
                progress(it0 + it, total_iters, {"stage": stage_name, **info,
                                                 "iteration": it0 + it})

        try:
            res = levenberg_marquardt(problem, FitIterate(state), lm_stage, cancel, accepted)
        except Cancelled as exc:
            raise Cancelled(state=exc.state.fit, iterations=exc.iterations) from None
        return res.state.fit, res.energy, res.iterations, res.reason

    # ---- the schedule --------------------------------------------------------------------
    def fit(self, frames, thetas0, beta0=None, state0: FitState | None = None,
            progress=None, cancel=None, schedule=None, final: bool = False) -> FitReport:
        """Personalise: fit per-frame poses, the shape and correspondences to `frames`.

        frames: list of engine.data.frame.Frame (or (points, normals, has_camera) tuples);
        thetas0 (F, D) or (D,) initial poses; beta0 (K,) initial shape (default (1, 0..)).
        progress(step, total, info) is called after every accepted iteration; `cancel`
        (object with .cancelled or a callable) is checked every iteration. A cancelled fit
        returns its best state so far with reason "cancelled".

        final: end with the global discrete update (`global_update`: eq. 24 with every
        point's closest surface point as its candidate) and a last NonLinear of
        FitOptions.final_iterations from it (the last stage's kernel and free groups, the
        plain data term: zeta FitOptions.final_zeta), then the update once more, and report
        every point's distance to the closest point of the fitted surface
        (FitReport.closest; engine.fit.subject.fit_subject's figures). The final step takes
        the place of the last LocalOpt of the schedule's last stage when that has two or
        more. The short fits of the initialisation and the tracker's per-frame fits leave
        it off.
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
        if final and schedule and schedule[-1].repeats >= 2:
            # the final step stands in for the last LocalOpt of the last stage
            schedule = schedule[:-1] + (replace(schedule[-1], repeats=schedule[-1].repeats - 1),)
        if state0 is not None:
            state = state0.copy()
        else:
            state = FitState(th, beta, [None] * F, [None] * F)
            self.discrete_update(state, data, schedule[0].kernel, only_samples=True)
        history: list = []
        total = sum(s.repeats * s.iterations for s in schedule)
        if final:
            total += int(self.opt.final_iterations)
        g_changed = 0
        closest = None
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
            if final:
                if self.opt.final_zeta != self.opt.zeta_camera:
                    data = make_frames(frames, self.opt.final_zeta)
                g_changed = self.global_update(state, data, kernel)
                last = Stage(1, int(self.opt.final_iterations), kernel, schedule[-1].free,
                             schedule[-1].mu0)
                if last.iterations > 0:
                    state, E, n_it, why = self.nonlinear(
                        state, data, last, it_total, history, progress, cancel, total,
                        stage_name=f"final ({kernel}): global discrete update")
                    it_total += n_it
                    best = state.copy()
                    if not why.startswith("diverged"):
                        reason, converged = why, why.startswith("converged") or converged
                # the same update once more at the final pose: its closest points are the
                # reported distances, and every u ends at the better of the two
                closest = []
                g_changed += self.global_update(state, data, kernel, closest)
                best = state.copy()
        except Cancelled as exc:
            # the running LocalOpt's newest accepted iterate: LM only accepts decreases and
            # the discrete updates never increase E, so it is the best state under its kernel
            state = exc.state if exc.state is not None else best
            it_total += exc.iterations
            reason, converged = "cancelled", False
        except StopIteration:
            state = best
        E, terms, dists = self.energy(state, data, kernel)
        if final and (closest is None or len(closest) != len(dists)):
            closest = self.closest_distances(state, data)      # cancelled or stopped early
        return FitReport(state, E, terms, history, dists, it_total,
                         time.perf_counter() - t0, reason, converged, closest, g_changed)


class PersonalizationProblem(LMProblem):
    """NonLinear(N) of one subject with the model fixed as an engine.solve.lm problem: the
    unknowns are every frame's free pose DOFs, beta (when `free_beta`) and every point's u
    (module docstring). States are FitIterates; the linearisation is every frame's
    normal-equation blocks (`point_blocks`); a step is a FitStep.

    pz: the Personalizer (model, options, surface); data: the subject's FitFrames; kernel:
    the robust kernel of this stage."""

    def __init__(self, pz: Personalizer, data: FitFrames, kernel: str, free_beta: bool):
        self.pz, self.data, self.kernel, self.free_beta = pz, data, kernel, bool(free_beta)
        self.ls, self.lp = pz.prior_weights(data)
        self.tw = [pz.term_weights(kernel, c) for c in data.has_camera]

    # ---- energy ------------------------------------------------------------------------
    def energy(self, it: FitIterate) -> float:
        if it.energy is None:
            it.energy, it.terms, _ = self.pz.energy(it.fit, self.data, self.kernel)
        return it.energy

    def report(self, it: FitIterate) -> dict:
        return {"terms": dict(it.terms), "kernel": self.kernel,
                "theta": it.fit.thetas.copy(), "beta": it.fit.beta.copy()}

    # ---- one linearisation -------------------------------------------------------------
    def linearise(self, it: FitIterate) -> FitSystem:
        """Per frame normal-equation blocks (see `point_blocks`) and the priors at the
        iterate; an iterate not yet evaluated gets its energy from the same pass (the kernel
        has each frame's data energy for free)."""
        pz, data, state = self.pz, self.data, it.fit
        energies = [] if it.energy is None else None
        blocks = []
        for f in range(len(data.points)):
            jac = pose_jacobians(pz.model, state.thetas[f], state.beta,
                                 wrt=("theta", "beta") if self.free_beta else ("theta",))
            dP = jac.dP_dtheta[:, :, pz.free_theta]
            if self.free_beta:
                dP = np.concatenate([dP, jac.dP_dbeta], axis=2)
            e, blk = frame_blocks(pz.surf, jac.P, state.faces[f], state.barys[f],
                                  data.points[f], data.normals[f], data.rays[f], self.tw[f],
                                  dP, use_normals=pz.opt.use_normals)
            if pz.spheres is not None:
                # the collision prior joins the frame's (pose, shape) block: dense in them
                cp = pz.collision(state.thetas[f], state.beta, len(data.points[f]), jac)
                if len(cp.r):
                    Jc = cp.J[:, pz.free_theta]
                    if self.free_beta:
                        Jc = np.concatenate([Jc, cp.Jb], axis=1)
                    blk["Hxx"] = blk["Hxx"] + Jc.T @ Jc
                    blk["gx"] = blk["gx"] + Jc.T @ cp.r
            blocks.append(blk)
            if energies is not None:
                energies.append(float(e.sum()))
        if energies is not None:
            it.energy, it.terms = pz._with_priors(state, data, sum(energies))
        poses = [pose_prior(state.thetas[f], pz.lo, pz.hi, self.lp[f])
                 for f in range(len(blocks))]
        shape = shape_prior(state.beta, self.ls) if self.free_beta else None
        return FitSystem(blocks, poses, shape)

    # ---- the damped step -----------------------------------------------------------------
    def solve(self, system: FitSystem, mu: float):
        """The damped reduced system -> (FitStep, predicted decrease) or None (not finite).

        Each point's u is eliminated by its damped 2 x 2 block (schur_point_kernel, the
        damping of `damped_inverse`); what is left is block-arrow shaped, each frame's pose
        block coupled to beta only: per frame a Cholesky of the damped pose block, then the
        K x K system for beta, then the poses and the u by back-substitution. The pose
        barrier (18) enters every frame's block, the shape prior (17) beta's, both
        Marquardt-damped with the rest (engine.solve.lm.marquardt_damping)."""
        pz = self.pz
        free = pz.free_theta
        Df = int(free.sum())
        K = pz.model.K if self.free_beta else 0
        Bbb, bb = np.zeros((K, K)), np.zeros(K)
        if K:
            Bbb += np.diag(system.shape.h)
            bb += system.shape.g
        reduced = []            # per frame (A^-1 as a function, C, g_pose, u-block inverses)
        for blk, pose in zip(system.blocks, system.poses):
            Ainv, C, g, inv, Sbb, gb = self._reduce_frame(blk, pose, mu, free, Df)
            reduced.append((Ainv, C, g, inv))
            Bbb += Sbb
            bb += gb
        dbeta = np.zeros(pz.model.K)
        if K:
            Bred = Bbb.copy()
            Bred[np.diag_indices(K)] += marquardt_damping(np.diag(Bbb), mu)
            rhs = bb.copy()
            for Ainv, C, g, _ in reduced:
                Bred -= C.T @ Ainv(C)
                rhs -= C.T @ Ainv(g)
            dbeta = -np.linalg.solve(Bred, rhs)
        dthetas = np.zeros((len(reduced), pz.model.n_dofs))
        du = []
        # predicted decrease of the Gauss-Newton model: -(2 g.delta + delta^T H delta)
        lin, quad = 0.0, 0.0
        if K:
            lin += float(system.shape.g @ dbeta)
            quad += float(np.sum(system.shape.h * dbeta ** 2))
        for f, (Ainv, C, g, inv) in enumerate(reduced):
            dth = -Ainv(g + (C @ dbeta if K else 0.0))
            dthetas[f, free] = dth
            dx = np.concatenate([dth, dbeta]) if K else dth
            blk = system.blocks[f]
            Hd = blk["Hux"] @ dx                                  # (N, 2)
            h = blk["gu"] + Hd
            d = -np.stack([inv[0] * h[:, 0] + inv[1] * h[:, 1],
                           inv[1] * h[:, 0] + inv[2] * h[:, 1]], axis=1)
            du.append(d)
            Huu = blk["Huu"]
            quad += float(dx @ blk["Hxx"] @ dx + np.sum(
                Huu[:, 0] * d[:, 0] ** 2 + 2 * Huu[:, 1] * d[:, 0] * d[:, 1]
                + Huu[:, 2] * d[:, 1] ** 2) + 2 * np.sum(d * Hd))
            lin += float(blk["gx"] @ dx + np.sum(blk["gu"] * d))
            Jp = system.poses[f].J[free]
            lin += float(system.poses[f].g[free] @ dth)
            quad += float(np.sum((Jp * dth) ** 2))
        if not (np.all(np.isfinite(dthetas)) and np.all(np.isfinite(dbeta))
                and all(np.all(np.isfinite(d)) for d in du)):
            return None
        return FitStep(dthetas, dbeta, du), -(2.0 * lin + quad)

    @staticmethod
    def _reduce_frame(blk: dict, pose, mu: float, free, Df: int) -> tuple:
        """One frame's share of the reduced system at damping mu: u eliminated (Schur
        complement with inv = L L^T: Hux^T inv Hux = Y^T Y, Y = L^T Hux; the damping as
        damped_inverse, compiled: schur_point_kernel), the pose barrier added, the pose
        block damped and factored. Returns (A^-1 as a function, C (Df, K) the pose-shape
        coupling, the pose gradient (Df,), the u-block inverses (3, N), the frame's shape
        block (K, K) and shape gradient (K,))."""
        Huu, Hux, gu = blk["Huu"], blk["Hux"], blk["gu"]
        n_pts = len(Huu)
        med = 0.05 * float(np.median(Huu[:, 0] + Huu[:, 2])) if n_pts else 0.0
        inv = np.empty((3, n_pts))
        Y = np.empty((2 * n_pts, Hux.shape[2]))
        z = np.empty(2 * n_pts)
        schur_point_kernel(Huu, Hux, gu, float(mu), med, DAMPING_FLOOR, inv, Y, z)
        S = blk["Hxx"] - Y.T @ Y
        g = blk["gx"] - Y.T @ z
        # pose prior (18) on this frame's free joint DOFs
        S[:Df, :Df] += np.diag(pose.h[free])
        g[:Df] += pose.g[free]
        A = S[:Df, :Df].copy()
        A[np.diag_indices(Df)] += marquardt_damping(np.diag(A), mu)
        try:
            cf = sla.cho_factor(A, check_finite=True)
            Ainv = lambda rhs, cf=cf: sla.cho_solve(cf, rhs)      # noqa: E731
        except (np.linalg.LinAlgError, ValueError):
            Ap = np.linalg.pinv(A)
            Ainv = lambda rhs, Ap=Ap: Ap @ rhs                   # noqa: E731
        return Ainv, S[:Df, Df:], g[:Df], inv, S[Df:, Df:], g[Df:]

    # ---- the trial step ------------------------------------------------------------------
    def apply(self, it: FitIterate, step: FitStep) -> FitIterate:
        """The trial iterate of `step`, evaluated: poses and shape moved, each u moved by its
        step (walking across triangle edges, or kept in its face when pz.walk_u is False),
        then every u moved downhill in its own energy with the trial's pose and shape
        (`u_steps` damped Gauss-Newton steps per point, engine.fit.energy.
        refine_correspondences). With the pose held, each u_n touches only its own point's
        terms, so this never raises E; it takes the tangential slide of the correspondences
        that the linearised joint step cannot model (the surface's curvature), at the cost of
        about two energy evaluations."""
        pz, data, state = self.pz, self.data, it.fit
        new = state.copy()
        new.thetas = state.thetas + step.dthetas
        new.beta = state.beta + step.dbeta
        for f in range(len(step.du)):
            if pz.walk_u:
                new.faces[f], new.barys[f] = pz.surf.walk(state.faces[f], state.barys[f],
                                                          step.du[f])
            else:
                new.barys[f] = state.barys[f] + step.du[f]
        e_data = 0.0
        for f in range(len(data.points)):
            P1 = pz.surf.refine(pose_vertices(pz.model, new.thetas[f], new.beta))
            new.faces[f], new.barys[f], e = refine_correspondences(
                pz.surf, P1, new.faces[f], new.barys[f], data.points[f], data.normals[f],
                data.rays[f], self.tw[f], steps=pz.opt.u_steps, walk=pz.walk_u,
                use_normals=pz.opt.use_normals)
            e_data += float(e.sum())
        E, terms = pz._with_priors(new, data, e_data)
        return FitIterate(new, E, terms)


@dataclass(frozen=True, eq=False)
class FitSystem:
    """The personalisation LM's linearisation at one iterate: every frame's normal-equation
    blocks (`point_blocks`), every frame's pose barrier (18) and the shape prior (17)
    (engine.solve.priors; None while beta is fixed)."""

    blocks: list
    poses: list
    shape: object = None
