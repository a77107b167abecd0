"""Automatic initialisation of one frame, coarse to fine, at tracking speed.

docs/method.md 4.4 sets the poses by hand; this finds one from the data alone. Every
hypothesis is scored on a few hundred posed surface samples (`PosedSamples`: points of the
limit surface, eq. 8, posed by eq. 7 in compiled code from precomputed stencil x skin
products, with normals and dY/dtheta), never on the full surface:

1. orienting: for each finger articulation preset (open, relaxed, fist, fist with the
   thumb out, pointing; engine.fit.auto_init.preset_pose) the samples are posed once and
   reused for every orientation. Candidate rotations: the model's principal axes on the
   cloud's (four sign choices), each spun about the cloud's third axis in 30 degree steps,
   plus a fixed seeded set spread over SO(3); each placed so the centroid of the model's
   camera-facing side meets the cloud's. All are scored in one compiled pass
   (engine.fit.init_kernels.scores_kernel: cloud -> model and camera-facing model -> cloud
   robust distances, normal agreement, free space) on small farthest-point subsets; the
   best few per preset are refined by robust point-to-plane ICP and scored finely.
2. articulating: the best distinct hypotheses over all presets get an articulated ICP
   (`articulated_icp`: Levenberg-Marquardt on the point-to-plane distances of the cloud to
   its nearest samples over every free DOF, correspondences renewed each iteration), then
   single fingers of the best are curled / straightened / spread (each trial followed by a
   few articulated ICP iterations), kept where the score falls.
3. refining: the best few get a short pose-only LM fit of the full model
   (engine.fit.personalize: lifted correspondences, model and beta fixed) on a subset of
   the points, and the lowest score after it wins.

Returns the pose; the fit that follows (engine.fit.subject.fit_subject) does the rest. The
older multi-hypothesis search that gives every hypothesis its own LM fit (about 30x slower)
is engine.fit.auto_init.search_initial_pose ("thorough").
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from scipy.ndimage import distance_transform_edt
from scipy.spatial.transform import Rotation

from handstudio.engine.core.cancel import is_cancelled, report
from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.fit.auto_init import FINGERS, preset_pose
from handstudio.engine.fit.init_kernels import (icp_batch_kernel, icp_kernel, icp_system_kernel,
                                                posed_samples_kernel, scores_kernel)
from handstudio.engine.fit.personalize import Personalizer
from handstudio.engine.fit.schedules import Stage
from handstudio.engine.model.hand_model import N_GLOBAL, HandModel
from handstudio.engine.model.kinematics import (_chain, _fk_kernel, rodrigues,
                                               rodrigues_derivative, shape_mesh, shape_skeleton)
from handstudio.engine.surface.loop import surface_for

PRESETS = ("open", "relaxed", "fist", "fist-thumb-out", "point", "peace", "pinch", "grip")
STAGES = ("orienting", "articulating", "refining")


@dataclass(frozen=True)
class FastInitOptions:
    """Sizes and weights of the coarse-to-fine search (lengths in metres, angles in rad)."""

    presets: tuple = PRESETS
    n_random: int = 100          # seeded random rotations per preset, besides the 48 PCA ones
    samples: int = 256           # posed surface samples (farthest-point spread at rest)
    coarse_samples: int = 96     # ... of which the first this many score the orientations
    coarse_points: int = 64      # cloud points scoring the orientations
    fine_points: int = 200       # cloud points of the ICPs and the finer scores
    icp_per_preset: int = 8      # orientations per preset refined by rigid ICP
    icp_iters: int = 6
    coarse_icp_iters: int = 3    # rigid ICP steps of every candidate before its coarse score,
    coarse_icp_points: int = 48  # with this many cloud points ...
    coarse_icp_samples: int = 64  # ... and samples
    articulate: int = 8          # distinct hypotheses refined by articulated ICP
    articulate_iters: int = 10
    icp_w_model: float = 1.0     # weight of the samples -> points side in articulated ICP
    finger_moves: int = 2        # best hypotheses whose single fingers are also tried
    flex_deltas: tuple = (0.8,)  # finger flexion moves, whole chain (rad)
    abd_deltas: tuple = (0.3,)   # finger abduction moves (rad)
    move_iters: int = 2          # articulated ICP iterations after each finger move
    refine: int = 3              # distinct hypotheses that get the short LM fit
    refine_energy: bool = True   # their verdict adds the fit's own mean point error
    fit_points: int = 200        # points of the short LM fit
    fit_stage: tuple = (1, 6)    # (LocalOpt repeats, NonLinear iterations) of that fit
    sigma: float = 0.01          # the scores' distance scale
    cap: float = 0.03            # a distance counts at most this much
    w_normal: float = 0.5
    w_free: float = 1.0
    dilate_px: int = 4           # the observed hand: its pixels dilated by this
    depth_tol: float = 0.015     # a sample this far behind / in front of the observed depth
                                 # is occluded / in free space
    vis_cloud: bool = True       # cloud points match only samples the camera could see
    seed: int = 0


def farthest_points(X: np.ndarray, n: int, start: int = 0) -> np.ndarray:
    """Indices (min(n, N),) of a farthest-point ordering of X (N, 3) from X[start]: every
    prefix is an even spread over the set."""
    X = np.asarray(X, float)
    n = min(int(n), len(X))
    out = np.empty(n, np.int64)
    d = np.full(len(X), np.inf)
    j = int(start)
    for k in range(n):
        out[k] = j
        diff = X - X[j]
        d = np.minimum(d, np.einsum("ni,ni->n", diff, diff))
        j = int(np.argmax(d))
    return out


def _stencils(model: HandModel, n: int):
    """(W, Wu, Wv) sparse (n, M): limit-surface stencils of n samples (and of their two
    u-derivatives) over the control vertices. The samples sit at the level-0 limit vertices
    (nudged into their faces, where the u-derivatives are regular), the first n of a
    farthest-point ordering of them on the mean mesh V_1 (M, 3). Built once per model and
    n (the model's basis cache: frames searched on threads, one builds, the others wait)."""
    return model.cache.basis.get(("fast_init.stencils", int(n)),
                                 lambda: _build_stencils(model, int(n)))


def _build_stencils(model: HandModel, n: int):
    surf = surface_for(model)
    A0, _, f0, b0 = surf.limit_mesh_operator(0)
    rest = np.asarray(A0 @ np.asarray(model.V[0], float))
    idx = farthest_points(rest, n)
    st = surf.stencils(f0[idx], b0[idx] * (1.0 - 3e-3) + 1e-3, order=1)
    return (surf.stencil_matrix(st, "w"), surf.stencil_matrix(st, "dw", 0),
            surf.stencil_matrix(st, "dw", 1))


class PosedSamples:
    """A fixed set of n limit-surface samples of `model` with shape beta, posed fast.

    Sample s is S(u_s; P) = sum_m W_sm p_m (eq. 8, linear in the control vertices) with
    p_m = sum_b alpha_mb A_b [v_m; 1] (eq. 7), so S(u_s) = sum_b A_b Z_sb with
    Z_sb = sum_m W_sm alpha_mb [v_m; 1] precomputed (n, B, 4); posing is then one pass
    over (sample, bone) pairs after the forward kinematics (init_kernels.
    posed_samples_kernel). Calling returns (Y (n, 3), N (n, 3) outward unit normals,
    dY/dtheta (n, 3, D) or None).
    """

    def __init__(self, model: HandModel, beta, n: int = 256):
        self.model = model
        self.beta = np.array(beta, float)
        V = shape_mesh(model, self.beta)
        W, Wu, Wv = _stencils(model, n)
        M, B = model.weights.shape
        Vh = np.concatenate([V, np.ones((M, 1))], axis=1)
        AV = (model.weights[:, :, None] * Vh[:, None, :]).reshape(M, B * 4)
        Zd = [np.asarray(S @ AV).reshape(-1, B, 4) for S in (W, Wu, Wv)]
        self.n = Zd[0].shape[0]
        # sparse over (sample, bone): the few bones a sample's stencil is skinned to
        on = np.any(np.stack([np.abs(z).max(2) for z in Zd]) > 0, axis=0)     # (n, B)
        s_idx, b_idx = np.nonzero(on)
        self._ptr = np.concatenate([[0], np.cumsum(on.sum(1))]).astype(np.int64)
        self._bone = b_idx.astype(np.int64)
        self.Z, self.Zu, self.Zv = (np.ascontiguousarray(z[s_idx, b_idx]) for z in Zd)
        ch = _chain(model)
        # the forward kinematics' fixed inputs and buffers (engine.model.kinematics._forward,
        # without its per-call set-up: the chain lookup, the rotation's derivative unless
        # dY/dtheta is asked for)
        self._Q = np.ascontiguousarray(model.Q, float)
        self._Ls = np.ascontiguousarray(shape_skeleton(model, self.beta), float)
        self._parents = np.ascontiguousarray(model.parents, np.int64)
        self._axis = np.ascontiguousarray(model.dof_axis, np.int64)
        self._jd, self._jb = ch.joint_dofs, ch.joint_bone
        self._bptr, self._bpos = ch.bone_ptr, ch.bone_pos
        B, Dj = self._Ls.shape[0], len(ch.joint_dofs)
        self._H, self._T, self._G = (np.zeros((B, 4, 4)) for _ in range(3))
        self._A = np.empty((B, 3, 4))
        self._axes, self._origins = np.empty((Dj, 3)), np.empty((Dj, 3))

    def __call__(self, theta, jac: bool = False):
        theta = np.ascontiguousarray(theta, float)
        if jac:
            Rg, dRg = rodrigues_derivative(theta[0:3])
            Om = dRg @ Rg.T
        else:
            Rg, Om = rodrigues(theta[0:3]), np.zeros((3, 3, 3))
        tg = theta[3:6].copy()
        _fk_kernel(self._Q, self._Ls, self._parents, theta, self._axis, self._jd, self._bptr,
                   self._bpos, Rg, tg, self._H, self._T, self._G, self._A, self._axes,
                   self._origins)
        Y, N = np.empty((self.n, 3)), np.empty((self.n, 3))
        dY = np.zeros((self.n, 3, self.model.n_dofs)) if jac else np.zeros((1, 3, 1))
        posed_samples_kernel(self._ptr, self._bone, self.Z, self.Zu, self.Zv, self._A,
                             self._parents, self._jd, self._jb, self._axes, self._origins, Om,
                             tg, jac, Y, N, dY)
        return Y, N, (dY if jac else None)


def _pca_axes(X):
    c = X.mean(0)
    _, _, Vt = np.linalg.svd(X - c, full_matrices=False)
    if np.linalg.det(Vt) < 0:
        Vt[2] = -Vt[2]
    return c, Vt


def candidate_rotations(data_axes, model_axes, random: np.ndarray):
    """(C, 3, 3) rotations R with R model_axes^T ~ data_axes^T: the four sign choices of the
    first two axes, each spun about the data's third axis in 30 degree steps, then
    `random` (C', 3, 3)."""
    spins = Rotation.from_rotvec(np.deg2rad(np.arange(0, 360, 30))[:, None]
                                 * data_axes[2][None]).as_matrix()          # (12, 3, 3)
    out = [spins @ (data_axes.T @ np.diag([sx, sy, sx * sy]) @ model_axes)
           for sx in (1, -1) for sy in (1, -1)]
    return np.concatenate(out + [random], axis=0)


def single_finger_moves(model: HandModel, flex=(0.8,), abd=(0.3,)):
    """[(label, DOF indices, delta (rad))]: per finger (FINGERS) and step size, its whole
    flexion chain curled and straightened by +-flex and its first abduction DOF moved by
    +-abd (the thumb's CMC abduction, with its wider range, by twice that)."""
    names = list(model.dof_names)
    out = []
    for k in range(max(len(flex), len(abd))):
        for f in FINGERS:
            fl = [i for i, n in enumerate(names) if n.startswith(f + "-") and n.endswith("-flex")]
            ab = [i for i, n in enumerate(names) if n.startswith(f + "-") and n.endswith("-abd")]
            if k < len(flex):
                out += [(f + ":flex", fl, d) for d in (flex[k], -flex[k])]
            if k < len(abd) and ab:
                a = abd[k] * (2.0 if f == "thumb" else 1.0)
                out += [(f + ":abd", ab[:1], d) for d in (a, -a)]
    return out


def observed_depth(frame, dilate_px: int = 4):
    """The frame's hand as a depth map: (depth (h, w) metres, 0 = no hand, u0, v0), the
    box of its pixels grown by dilate_px + 1 (image column u0 + i, row v0 + j), each pixel
    within dilate_px of a hand pixel holding the depth of the nearest one; None without a
    camera or pixels."""

    cam, pix = frame.camera, frame.pixels
    if cam is None or pix is None or len(pix) == 0:
        return None
    m = int(dilate_px) + 1
    u0, v0 = max(int(pix[:, 0].min()) - m, 0), max(int(pix[:, 1].min()) - m, 0)
    u1 = min(int(pix[:, 0].max()) + m + 1, cam.width)
    v1 = min(int(pix[:, 1].max()) + m + 1, cam.height)
    z = np.zeros((v1 - v0, u1 - u0))
    z[pix[:, 1] - v0, pix[:, 0] - u0] = np.asarray(frame.points)[:, 2]
    dist, (iv, iu) = distance_transform_edt(z == 0, return_indices=True)
    depth = np.where(dist <= dilate_px, z[iv, iu], 0.0)
    return np.ascontiguousarray(depth), u0, v0


class _Data:
    """One frame's side of the scores: farthest-point subsets and the free-space mask."""

    def __init__(self, frame, opts: FastInitOptions, has_camera: bool | None = None):
        pts = np.asarray(frame.points, float)
        nrm = None if frame.normals is None else np.asarray(frame.normals, float)
        order = farthest_points(pts, max(opts.fine_points, opts.coarse_points))
        cam = frame.camera
        self.rays = cam is not None if has_camera is None else bool(has_camera)
        self.K = ((float(cam.fx), float(cam.fy), float(cam.cx), float(cam.cy))
                  if cam is not None else (1.0, 1.0, 0.0, 0.0))
        dm = observed_depth(frame, opts.dilate_px) if cam is not None else None
        self.use_depth = dm is not None
        self.depth, self.u0, self.v0 = dm if dm is not None else (np.zeros((1, 1)), 0, 0)
        self.use_nx = nrm is not None

        def take(k):
            i = order[:k]
            return (np.ascontiguousarray(pts[i]),
                    np.ascontiguousarray(nrm[i]) if nrm is not None else np.zeros((len(i), 3)))

        self.coarse = take(opts.coarse_points)
        self.fine = take(opts.fine_points)
        self.centroid = pts.mean(0)
        self.points = pts
        self.order = order           # farthest-point order of the points (its first k: k of them)
        self.opts = opts

    def scores(self, R, t, group, Y, NY, fine: bool = True) -> np.ndarray:
        """Scores (C,) of samples Y[group[c]], NY[group[c]] (G, S, 3) placed by R[c], t[c]."""
        o = self.opts
        X, NX = self.fine if fine else self.coarse
        out = np.empty(len(R))
        scores_kernel(np.ascontiguousarray(R, float), np.ascontiguousarray(t, float),
                      np.ascontiguousarray(group, np.int64), np.ascontiguousarray(Y, float),
                      np.ascontiguousarray(NY, float), X, NX, self.use_nx, self.rays,
                      o.sigma ** 2, o.cap ** 2, o.w_normal if self.use_nx else 0.0,
                      *self.K, self.depth, self.u0, self.v0, o.depth_tol, self.use_depth,
                      o.w_free, bool(o.vis_cloud), out)
        return out

    def score_posed(self, Y, NY) -> float:
        """Score of samples already in the camera frame."""
        return float(self.scores(np.eye(3)[None], np.zeros((1, 3)), np.zeros(1), Y[None],
                                 NY[None])[0])

    def visible(self, Y, NY) -> np.ndarray:
        """(S,) bool: samples (camera frame) the camera would see: facing it and not more
        than depth_tol behind the observed depth (every sample without a camera)."""
        if not self.rays:
            return np.ones(len(Y), bool)
        ok = np.einsum("si,si->s", NY, Y) < 0
        if not self.use_depth:
            return ok
        fx, fy, cx, cy = self.K
        z = np.maximum(Y[:, 2], 1e-3)
        u = np.floor(fx * Y[:, 0] / z + cx + 0.5).astype(np.int64) - self.u0
        v = np.floor(fy * Y[:, 1] / z + cy + 0.5).astype(np.int64) - self.v0
        h, w = self.depth.shape
        inside = (u >= 0) & (v >= 0) & (u < w) & (v < h) & (Y[:, 2] > 1e-3)
        seen = np.zeros(len(Y))
        seen[inside] = self.depth[v[inside], u[inside]]
        return ok & ~((seen > 0) & (Y[:, 2] > seen + self.opts.depth_tol))

    def icp_all(self, R, t, Y, NY, iters: int, n_points: int) -> tuple:
        """Rigid ICP (init_kernels.icp_batch_kernel) of the first n_points of the coarse
        subset (an even spread: a farthest-point prefix) onto samples Y, NY from every start
        R (C, 3, 3), t (C, 3): (R (C, 3, 3), t (C, 3))."""
        X, NX = (np.ascontiguousarray(a[:n_points]) for a in self.coarse)
        Ro, to = np.empty_like(R), np.empty_like(t)
        icp_batch_kernel(np.ascontiguousarray(R, float), np.ascontiguousarray(t, float),
                         np.ascontiguousarray(Y), np.ascontiguousarray(NY), X, NX,
                         self.use_nx, int(iters), self.opts.sigma ** 2, Ro, to)
        return Ro, to

    def icp(self, R, t, Y, NY) -> tuple:
        """Rigid ICP (init_kernels.icp_kernel) of the fine subset onto samples Y, NY."""
        o = self.opts
        X, NX = self.fine
        Ro, to = np.empty((3, 3)), np.empty(3)
        icp_kernel(np.ascontiguousarray(R, float), np.ascontiguousarray(t, float),
                   np.ascontiguousarray(Y), np.ascontiguousarray(NY), X, NX, self.use_nx,
                   int(o.icp_iters), o.sigma ** 2, Ro, to)
        return Ro, to


def articulated_icp(samples: PosedSamples, data: "_Data", theta, free, iters: int = 10,
                    sigma: float = 0.01, mu: float = 1e-2, w_model: float = 1.0):
    """Articulated two-sided ICP: theta (D,) refined so that the frame's fine point subset
    lies on the posed samples' tangent planes and the samples the camera sees lie on the
    points' (the score's two distance terms, as least squares). Each iteration matches
    every point to its nearest sample (weight 1 / (1 + d^2 / sigma^2), 0 when the normals
    disagree by more than ~100 degrees) and every visible sample (facing the camera and
    not behind the observed depth: _Data.visible; all samples without a camera) to its
    nearest point, then takes a Levenberg-Marquardt step of the weighted point-to-plane
    distances over the DOFs in `free` (D,) bool, joint angles clipped to the model's
    limits; each side is averaged over its matches. A step is kept only if it lowers the
    score (_Data.score_posed), else retried with 4x the damping. Returns (theta (D,),
    its score)."""
    model = samples.model
    X, NX = data.fine
    use_nx = data.use_nx
    th = np.array(theta, float)
    jmask = model.dof_bone >= 0
    lo = np.where(jmask, model.theta_min, -np.inf)
    hi = np.where(jmask, model.theta_max, np.inf)
    th = np.clip(th, lo, hi)
    fi = np.flatnonzero(free).astype(np.int64)
    s2 = float(sigma) ** 2

    score = None
    Df = len(fi)
    H, g = np.empty((Df, Df)), np.empty(Df)
    for _ in range(int(iters)):
        Y, NY, dY = samples(th, jac=True)
        vis = data.visible(Y, NY)
        icp_system_kernel(X, NX, use_nx, Y, NY, dY, fi, vis, s2, float(w_model),
                          bool(data.opts.vis_cloud), H, g)
        if score is None:
            score = data.score_posed(Y, NY)
        dg = np.maximum(np.diag(H), 1e-6 * max(float(np.max(np.diag(H))), 1e-30))
        for _try in range(4):
            step = -np.linalg.solve(H + mu * np.diag(dg) + 1e-12 * np.eye(len(fi)), g)
            t1 = th.copy()
            t1[fi] += step
            t1 = np.clip(t1, lo, hi)
            s1 = data.score_posed(*samples(t1)[:2])
            if s1 < score:
                th, score = t1, s1
                mu = max(mu / 3.0, 1e-7)
                break
            mu *= 4.0
        else:
            break
    return th, (data.score_posed(*samples(th)[:2]) if score is None else score)


def _centre(R, Y, NY, target, rays: bool):
    """(C, 3) translations putting each rotated sample set's camera-facing centroid
    (all samples without a camera) on `target`."""
    Yr = Y @ R.transpose(0, 2, 1)                         # (C, S, 3)
    if not rays:
        return target - Yr.mean(1)
    view = target / max(np.linalg.norm(target), 1e-9)
    facing = (NY @ (R.transpose(0, 2, 1) @ view)[:, :, None])[:, :, 0] < 0     # (C, S)
    cnt = facing.sum(1)
    mean = np.where(cnt[:, None] > 0,
                    (facing[:, None, :] @ Yr)[:, 0] / np.maximum(cnt, 1)[:, None],
                    Yr.mean(1))
    return target - mean


def _with_global(theta, R, t):
    th = np.array(theta, float)
    th[0:3] = _rotvec(R)
    th[3:6] = t
    return th


def _rotvec(R) -> np.ndarray:
    """Rotation vector (3,) of a rotation matrix (3, 3) (scipy's, without its per-call cost
    away from a half turn)."""
    c = (np.trace(R) - 1.0) / 2.0
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if c > -0.99:
        a = np.arccos(min(c, 1.0))
        return w * (0.5 if a < 1e-8 else a / (2.0 * np.sin(a)))
    return Rotation.from_matrix(R).as_rotvec()


def _rotation(theta):
    return Rotation.from_rotvec(theta[0:3]).as_matrix()


def _apart(R1, R2, deg: float = 30.0) -> bool:
    return bool(np.degrees(Rotation.from_matrix(R1.T @ R2).magnitude()) > deg)


def _diverse(hyps, n: int) -> list:
    """The best n of hyps [(score, preset, theta)] (sorted, best first) that are distinct:
    of another preset, or turned more than 30 degrees from every one taken."""
    out = []
    for h in hyps:
        if len(out) >= n:
            break
        if all(h[1] != p[1] or _apart(_rotation(h[2]), _rotation(p[2])) for p in out):
            out.append(h)
    return out


def fast_initial_pose(model: HandModel, frame, beta=None, options=None,
                      config: FastInitOptions | None = None, progress=None, cancel=None,
                      has_camera: bool | None = None):
    """Automatic initial pose of one frame (engine.data.frame.Frame), coarse to fine (the
    module docstring). beta (K,): the shape the search holds (default: the model's mean).
    options: FitOptions of the short LM fits and the DOFs held fixed (default
    engine.fit.subject.default_options: the wrist). progress(step, total, info) with
    info["stage"] in STAGES; `cancel` is checked between steps (milliseconds apart): a
    cancelled search returns the best pose so far. has_camera: whether a depth camera at the
    origin saw the points (default: frame.camera is not None; True without intrinsics
    still tells which side of the model faces the sensor).

    Returns (theta (D,), beta (K,), info: preset, score, hypotheses, seconds, stage_seconds,
    stage_cpu_seconds, stopped, refined). `refined` lists the distinct hypotheses kept to
    the end and decided by their short fits, in the order tried: per hypothesis its preset,
    its verdict (score; the lowest wins), its start pose and its fitted pose (D,).
    """
    from handstudio.engine.fit.personalize import default_options

    t_start = time.perf_counter()
    o = config or FastInitOptions()
    if frame.n_points < 10:
        raise HandStudioError(f"automatic initialisation needs at least 10 points, got "
                              f"{frame.n_points}")
    fit_opts = options or default_options(model)
    beta = model.default_beta() if beta is None else np.array(beta, float)
    data = _Data(frame, o, has_camera)
    samples = PosedSamples(model, beta, o.samples)
    free = np.ones(model.n_dofs, bool)
    free[list(fit_opts.fixed_dofs)] = False
    seconds, cpu = {}, {}
    tried = 0
    n_steps = len(o.presets) + o.articulate + o.finger_moves + o.refine
    step = 0
    stopped = "finished"

    def tick(stage, **info):
        nonlocal step
        step += 1
        report(progress, step, n_steps, {"stage": stage, **info})

    def stop():
        nonlocal stopped
        if is_cancelled(cancel):
            stopped = "cancelled"
        return stopped == "cancelled"

    def clock(stage, t0, c0):
        seconds[stage] = time.perf_counter() - t0
        cpu[stage] = time.thread_time() - c0

    # ---- 1. orienting -----------------------------------------------------------------
    t0, c0 = time.perf_counter(), time.thread_time()
    report(progress, 0, n_steps, {"stage": "orienting"})
    rnd = Rotation.random(o.n_random, random_state=o.seed).as_matrix()
    c_data, ax_data = _pca_axes(data.points)
    hyps = []                      # (score, preset, theta)
    for preset in o.presets:
        if hyps and stop():
            break
        art = preset_pose(model, model.zero_pose(), preset)
        art[:N_GLOBAL] = 0.0
        Y, NY, _ = samples(art)
        _, ax_model = _pca_axes(Y)
        R = candidate_rotations(ax_data, ax_model, rnd)
        Yc, NYc = Y[:o.coarse_samples], NY[:o.coarse_samples]
        t = _centre(R, Yc, NYc, c_data, data.rays)
        if o.coarse_icp_iters > 0:
            # every candidate a few rigid ICP steps on the coarse subsets first, so that
            # basins are ranked at their local optimum, not at where a candidate happened
            # to start (a rotation 30 degrees off the true one scores worse than a flip)
            R, t = data.icp_all(R, t, Yc[:o.coarse_icp_samples], NYc[:o.coarse_icp_samples],
                                o.coarse_icp_iters, o.coarse_icp_points)
        sc = data.scores(R, t, np.zeros(len(R)), Yc[None], NYc[None], fine=False)
        tried += len(R)
        for c in np.argsort(sc)[:o.icp_per_preset]:
            Ri, ti = data.icp(R[c], t[c], Y, NY)
            s = data.scores(Ri[None], ti[None], np.zeros(1), Y[None], NY[None])[0]
            hyps.append((float(s), preset, _with_global(art, Ri, ti)))
        tick("orienting", preset=preset)
    clock("orienting", t0, c0)
    if not hyps:
        raise HandStudioError("automatic initialisation found no alignment")

    # ---- 2. articulating --------------------------------------------------------------
    t0, c0 = time.perf_counter(), time.thread_time()
    hyps.sort(key=lambda h: h[0])
    picked = []
    for h in hyps:
        if all(h[1] != p[1] or _apart(_rotation(h[2]), _rotation(p[2])) for p in picked):
            picked.append(h)
        if len(picked) >= o.articulate:
            break
    arts = []                      # (score, preset, theta)
    for _, preset, theta in picked:
        if arts and stop():
            break
        th, s = articulated_icp(samples, data, theta, free, o.articulate_iters, o.sigma,
                               w_model=o.icp_w_model)
        arts.append((s, preset, th))
        tried += 1
        tick("articulating", preset=preset)
    arts.sort(key=lambda a: a[0])
    moves = single_finger_moves(model, o.flex_deltas, o.abd_deltas)
    for k in range(min(o.finger_moves, len(arts))):
        if stop():
            break
        score, preset, theta = arts[k]
        kept = set()
        for label, idx, delta in moves:
            if stop():
                break
            if (label, -delta) in kept:
                continue
            th = theta.copy()
            th[idx] = np.clip(th[idx] + delta, model.theta_min[idx], model.theta_max[idx])
            if np.allclose(th[idx], theta[idx]):
                continue
            th, s = articulated_icp(samples, data, th, free, o.move_iters, o.sigma,
                                   w_model=o.icp_w_model)
            tried += 1
            if s < score:
                score, theta = s, th
                kept.add((label, delta))
        arts[k] = (score, preset, theta)
        tick("articulating", preset=preset, fingers=True)
    arts.sort(key=lambda a: a[0])
    clock("articulating", t0, c0)

    # ---- 3. refining ------------------------------------------------------------------
    t0, c0 = time.perf_counter(), time.thread_time()
    best = arts[0]
    refined, starts = [], []
    if o.refine > 0 and not stop():
        best = (np.inf,) + tuple(arts[0][1:])

        pz = Personalizer(model, fit_opts)
        sub = frame
        if frame.n_points > o.fit_points:
            # every prefix of a farthest-point order is that many farthest points
            pick = (data.order[:o.fit_points] if len(data.order) >= o.fit_points
                    else farthest_points(frame.points, o.fit_points))
            sub = frame.subset(np.sort(pick))
        sched = (Stage(int(o.fit_stage[0]), int(o.fit_stage[1]), "cauchy", ("theta",)),)
        for score, preset, theta in _diverse(arts, o.refine):
            if stop():
                break
            starts.append(theta.copy())
            rep = pz.fit([sub], theta, beta, schedule=sched, cancel=cancel)
            th = rep.state.thetas[0].copy()
            s = data.score_posed(*samples(th)[:2])
            if o.refine_energy:
                # the short fit's own verdict: its mean robust point error in units of its
                # kernel's sigma^2 (sharper than the score's), with the score's free space
                s += rep.terms["data"] / max(sub.n_points, 1) / fit_opts.terms.sigma ** 2
            tried += 1
            refined.append({"preset": preset, "score": float(s), "start": starts[-1],
                            "theta": th})
            if s < best[0]:
                best = (s, preset, th)
            tick("refining", preset=preset)
            if rep.reason == "cancelled":
                stopped = "cancelled"
                break
        if not np.isfinite(best[0]):
            best = arts[0]                  # cancelled before any short fit
    clock("refining", t0, c0)
    info = {"preset": best[1], "score": float(best[0]), "hypotheses": tried,
            "seconds": time.perf_counter() - t_start, "stage_seconds": seconds,
            "stage_cpu_seconds": cpu, "stopped": stopped, "refined": refined}
    return best[2], beta, info
