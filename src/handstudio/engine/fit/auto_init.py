"""Automatic initialisation of a fit: global alignment of the model to a segmented cloud.

docs/method.md 4.4 sets the poses by hand; for batch fitting we also offer this automatic one:

1. the model at rest (theta = 0, open hand) is sampled on its limit surface, with normals;
2. a set of candidate orientations is scored: the rotations that align the model's
   principal axes with the cloud's (all sign choices with det = +1), each also turned
   about the cloud's normal axis in 30 degree steps, plus a fixed, seeded set spread over
   SO(3); each placed so the centroid of the model's camera-facing side meets the cloud's,
   and scored two ways: cloud -> model distance (with normal agreement) and the model's
   visible side -> cloud distance (a hand turned the wrong way shows surface where the
   sensor saw none);
3. the best `n_icp` are refined by a few iterations of robust point-to-plane rigid ICP
   (cloud -> model nearest samples, Cauchy weights, normal-compatible matches only) and
   scored again;
4. the candidate with the lowest robust residual (point distance + normal disagreement)
   wins. beta_1 stays at the model's mean size unless `estimate_size` sets it from the
   cloud's extent (the subject's rough size, docs/method.md 4.4; unreliable for a closed hand,
   so off by default: the fit itself frees beta).

It returns a full pose vector (global rotation vector and translation set; joints zero).
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from scipy.ndimage import binary_dilation
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from handstudio.engine.core.cancel import is_cancelled
from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.fit.personalize import FitOptions, Personalizer
from handstudio.engine.fit.schedules import Stage
from handstudio.engine.model.hand_model import HandModel
from handstudio.engine.model.kinematics import pose_vertices, shape_mesh
from handstudio.engine.surface.loop import surface_for, vertex_normals


@dataclass(frozen=True)
class InitResult:
    theta: np.ndarray      # (D,) global rotation vector + translation, joints zero
    beta: np.ndarray       # (K,) with beta_1 = rough size
    score: float           # robust mean residual of the winner (m^2)
    candidates: int        # how many orientations were tried
    method: str = "auto"
    alternatives: tuple = ()        # distinct rigid poses, best first (theta is the first)
    alternative_scores: tuple = ()


def _pca(X):
    c = X.mean(0)
    U, s, Vt = np.linalg.svd(X - c, full_matrices=False)
    return c, Vt, s / np.sqrt(len(X))


def _icp(tree, Ym, Nm, X, Nx, R, t, iters: int, sigma2: float):
    """Robust point-to-plane ICP of a cloud X (N, 3) (normals Nx (N, 3) or None) onto model
    points Ym (V, 3) with outward normals Nm (V, 3), `tree` = cKDTree(Ym). The pose is
    cloud = R Ym + t; returns the refined (R (3, 3), t (3,)) after `iters` Gauss-Newton
    steps with Cauchy weights 1 / (1 + d^2 / sigma2) (points whose normal disagrees with the
    model's get weight 0)."""
    for _ in range(iters):
        Xm = (X - t) @ R                       # cloud in model coordinates
        d, j = tree.query(Xm)
        n_m = Nm[j]
        w = 1.0 / (1.0 + d ** 2 / sigma2)
        if Nx is not None:
            agree = np.einsum("ni,ni->n", Nx @ R, n_m)
            w = w * (agree > -0.2)
        # point-to-plane in model coordinates: minimise sum w (n.(Xm + w x Xm + dt - y))^2
        r = np.einsum("ni,ni->n", n_m, Xm - Ym[j])
        Jm = np.hstack([np.cross(Xm, n_m), n_m])
        H = (Jm * w[:, None]).T @ Jm + 1e-9 * np.eye(6)
        dx = -np.linalg.solve(H, (Jm * w[:, None]).T @ r)
        dR = Rotation.from_rotvec(dx[:3]).as_matrix()
        # Xm' = dR Xm + dt  =>  cloud = R Xm + t with R' = R dR^T, t' = t - R' dt
        R = R @ dR.T
        t = t - R @ dx[3:]
    return R, t


def _candidates(Rd, Rm, n_random: int, seed: int):
    """Rotations R with R @ model_axes ~ data_axes (PCA), spun about the third axis."""
    out = []
    for sx in (1, -1):
        for sy in (1, -1):
            S = np.diag([sx, sy, sx * sy])
            base = Rd.T @ S @ Rm                   # maps model PCA frame to data PCA frame
            if np.linalg.det(base) < 0:
                continue
            for ang in np.deg2rad(np.arange(0, 360, 30)):
                spin = Rotation.from_rotvec(Rd[2] * ang).as_matrix()
                out.append(spin @ base)
    out += list(Rotation.random(n_random, random_state=seed).as_matrix())
    return out


def auto_initialize(model: HandModel, points: np.ndarray, normals: np.ndarray | None = None,
                    beta: np.ndarray | None = None, n_random: int = 300, icp_iters: int = 8,
                    max_points: int = 400, seed: int = 0, n_keep: int = 6,
                    estimate_size: bool = False, articulation=None, has_camera: bool = True,
                    n_icp: int = 12, cancel=None) -> InitResult:
    """Global rotation, translation and rough size of the hand for a cloud (N, 3).

    articulation (D,): joint angles the model is held in during the search (its global
    part is ignored); the returned poses keep them. Default: the rest pose (open hand).
    """
    points = np.asarray(points, float)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) < 10:
        raise HandStudioError(f"automatic initialisation needs at least 10 points, got {points.shape}")
    rng = np.random.default_rng(seed)
    if len(points) > max_points:
        sel = rng.choice(len(points), max_points, replace=False)
        X = points[sel]
        Nx = None if normals is None else np.asarray(normals, float)[sel]
    else:
        X, Nx = points, None if normals is None else np.asarray(normals, float)
    beta = model.default_beta() if beta is None else np.array(beta, float)
    surf = surface_for(model)
    A, _, f0, b0 = surf.limit_mesh_operator(1)
    if articulation is None:
        rest = shape_mesh(model, model.default_beta())
    else:  # the model's shape with these joint angles, no global transform
        art = np.array(articulation, float)
        art[:6] = 0.0
        rest = pose_vertices(model, art, model.default_beta())
    ev = surf.evaluate(f0, b0 * (1 - 3e-3) + 1e-3, rest)
    Ym, Nm = ev.points, ev.normals
    cm, Rm, sm = _pca(Ym)
    cd, Rd, sd = _pca(X)
    # rough size: the cloud's spread along its first axis vs the model's (partial views
    # see less of the hand: use the larger of the first two ratios)
    if estimate_size:
        size = float(np.clip(max(sd[0] / sm[0], sd[1] / sm[1]), 0.8, 1.25))
    else:
        size = 1.0
    beta = beta.copy()
    beta[0] = size * beta[0] if beta[0] != 0 else size
    Ym_s = (Ym - cm) * size
    tree = cKDTree(Ym_s)
    data_tree = cKDTree(X)
    sigma2 = 0.01 ** 2
    # viewing direction for the model's visible side (a camera at the origin looks along
    # the cloud's centroid); clouds without a camera are taken as seen all round
    view = cd / np.linalg.norm(cd) if (has_camera and np.linalg.norm(cd) > 1e-6) else None
    sub = rng.choice(len(Ym_s), min(len(Ym_s), 600), replace=False)

    def score_of(R, t):
        """Two-sided robust distance: cloud -> model, and the model's visible side -> cloud
        (a model turned the wrong way shows surface where the sensor saw none)."""
        Xm = (X - t) @ R
        d, j = tree.query(Xm)
        e = np.log1p(d ** 2 / sigma2)
        if Nx is not None:
            e = e + 0.5 * (1 - np.einsum("ni,ni->n", Nx @ R, Nm[j]))
        Y = Ym_s[sub] @ R.T + t
        if view is not None:
            vis = (Nm[sub] @ R.T) @ view < 0
            Y = Y[vis] if vis.any() else Y
        d2, _ = data_tree.query(Y)
        return float(e.mean() + np.log1p(d2 ** 2 / sigma2).mean())

    def centre(R):
        """Translation putting the model's visible side's centroid on the cloud's."""
        Y = Ym_s @ R.T
        if view is not None:
            vis = (Nm @ R.T) @ view < 0
            if vis.any():
                return cd - Y[vis].mean(0)
        return cd - Y.mean(0)

    cands = _candidates(Rd, Rm, n_random, seed)
    coarse = sorted(((score_of(R, centre(R)), i) for i, R in enumerate(cands)))
    found = []

    for _, i in coarse[:n_icp]:
        if found and is_cancelled(cancel):
            break
        R, t = _icp(tree, Ym_s, Nm, X, Nx, cands[i], centre(cands[i]), icp_iters, sigma2)
        found.append((score_of(R, t), R, t))
    if not found:
        raise HandStudioError("automatic initialisation found no alignment")
    found.sort(key=lambda x: x[0])
    # distinct orientations, best first (more than 30 degrees apart)
    picked = []
    for score, R, t in found:
        if all(np.degrees(Rotation.from_matrix(R.T @ R2).magnitude()) > 30 for _, R2, _ in picked):
            picked.append((score, R, t))
        if len(picked) >= n_keep:
            break

    def pose_of(R, t):
        # cloud = R (size (y - cm)) + t  and the model poses as  R_g (beta_1 y) + t_g
        theta = model.zero_pose() if articulation is None else np.array(articulation, float)
        theta[0:3] = Rotation.from_matrix(R).as_rotvec()
        theta[3:6] = t - R @ (size * cm)
        return theta

    alts = tuple(pose_of(R, t) for _, R, t in picked)
    return InitResult(alts[0], beta, picked[0][0], len(cands), alternatives=alts,
                      alternative_scores=tuple(sc for sc, _, _ in picked))


# finger articulation presets tried from every rigid candidate: open, relaxed, fist (thumb
# tucked), fist with the thumb out (along the fingers or up), pointing
_CURLED = {"mcp-flex": 1.3, "pip-flex": 1.5, "dip-flex": 0.9}
_THUMB_TUCKED = {"thumb-cmc-flex": 0.5, "thumb-mcp-flex": 0.6, "thumb-ip-flex": 0.9}
_PRESETS = {"open": {}, "relaxed": {"mcp-flex": 0.5, "pip-flex": 0.7, "dip-flex": 0.4,
                                    "thumb-mcp-flex": 0.3, "thumb-ip-flex": 0.4},
            "fist": {**_CURLED, **_THUMB_TUCKED},
            "fist-thumb-out": dict(_CURLED),
            "point": {**_CURLED, **_THUMB_TUCKED,
                      "index-mcp-flex": 0.0, "index-pip-flex": 0.0, "index-dip-flex": 0.0},
            # the V sign, index and middle straight (also the start for crossed fingers)
            "peace": {**_CURLED, **_THUMB_TUCKED,
                      "index-mcp-flex": 0.0, "index-pip-flex": 0.0, "index-dip-flex": 0.0,
                      "middle-mcp-flex": 0.0, "middle-pip-flex": 0.0, "middle-dip-flex": 0.0},
            # grasps (engine.fit.fast_init's presets): a pinch (thumb and index tips meeting,
            # the other fingers loosely curled) and a power grip (the fingers half closed
            # around a handle, the thumb across)
            "pinch": {"mcp-flex": 0.5, "pip-flex": 0.7, "dip-flex": 0.4,
                      "index-mcp-flex": 0.7, "index-pip-flex": 0.8, "index-dip-flex": 0.4,
                      "thumb-cmc-abd": -0.6, "thumb-cmc-flex": 0.3, "thumb-mcp-flex": 0.3,
                      "thumb-ip-flex": 0.3},
            "grip": {"mcp-flex": 1.0, "pip-flex": 1.3, "dip-flex": 0.8,
                     "thumb-cmc-abd": -0.8, "thumb-cmc-flex": 0.45, "thumb-mcp-flex": 0.45,
                     "thumb-ip-flex": 0.5}}


def preset_pose(model: HandModel, base: np.ndarray, preset: str) -> np.ndarray:
    """base (D,) with the finger joints set to an articulation preset (within limits)."""
    th = np.array(base, float)
    spec = _PRESETS[preset]
    for i, name in enumerate(model.dof_names):
        # the most specific key wins ("index-mcp-flex" over "mcp-flex")
        keys = [k for k in spec if name.endswith(k)
                and (k.startswith("thumb") == name.startswith("thumb"))]
        if keys:
            val = spec[max(keys, key=len)]
            th[i] = np.clip(val, model.theta_min[i], model.theta_max[i])
    return th


def free_space_mask(frame, dilate_px: int = 4):
    """(height, width) bool: the frame's hand pixels dilated by dilate_px (None without a
    camera or pixels). free_space_fraction's per-frame part, reusable across hypotheses."""

    cam, pix = frame.camera, frame.pixels
    if cam is None or pix is None or len(pix) == 0:
        return None
    mask = np.zeros((cam.height, cam.width), bool)
    mask[pix[:, 1], pix[:, 0]] = True
    return binary_dilation(mask, iterations=dilate_px)


def free_space_fraction(model: HandModel, theta, beta, frame, dilate_px: int = 4,
                        level: int = 1, mask=None) -> float:
    """Fraction of the posed model's camera-facing surface samples that project onto
    pixels where the frame has no hand points (model where the sensor saw nothing).

    Needs frame.camera and frame.pixels; returns 0.0 without them. mask: a precomputed
    free_space_mask(frame, dilate_px) (the same for every pose of one frame).
    """
    if mask is None:
        mask = free_space_mask(frame, dilate_px)
    if mask is None:
        return 0.0
    X, F = _posed_limit_mesh(model, theta, beta, level)
    return _free_space_of(X, F, frame.camera, mask)


def _posed_limit_mesh(model, theta, beta, level=1):
    """(vertices (V, 3), faces (T, 3)) of the posed limit mesh at `level`."""

    surf = surface_for(model)
    A, F, _, _ = surf.limit_mesh_operator(level)
    return np.asarray(A @ pose_vertices(model, theta, beta)), F


def _free_space_of(X, F, cam, mask) -> float:
    """free_space_fraction of a posed limit mesh (X (V, 3), F (T, 3)) in camera `cam`."""
    fn = np.cross(X[F[:, 1]] - X[F[:, 0]], X[F[:, 2]] - X[F[:, 0]])
    c = X[F].mean(1)
    facing = np.einsum("ni,ni->n", fn, c) < 0
    if not facing.any():
        return 1.0
    c = c[facing]
    # faces behind the camera count as free space too (so the fraction is never 0 / 0, a
    # NaN score no other hypothesis could beat)
    ok = np.flatnonzero(c[:, 2] > 1e-3)
    u = np.round(cam.fx * c[ok, 0] / c[ok, 2] + cam.cx).astype(int)
    v = np.round(cam.fy * c[ok, 1] / c[ok, 2] + cam.cy).astype(int)
    inside = (u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height)
    hit = np.zeros(len(c), bool)
    hit[ok[inside]] = mask[v[inside], u[inside]]
    return float(1.0 - hit.mean())


# the short pose-only fit every hypothesis gets (model and beta fixed)
SHORT_FIT = (("theta",), 2, 5)
FINGERS = ("thumb", "index", "middle", "ring", "pinky")
FINGER_DELTAS = (-0.8, 0.8, -0.35, 0.35)
# articulation_search's default wall-time budget per frame: with the fit that follows
# (~0.2 s for 1,000 points) the whole fit from a rough start stays near issue 4's 0.5 s
ARTICULATION_BUDGET_S = 0.25
# the scorer's cloud term counts a point at most as far as CLOUD_CAP_M from the model (a
# finger missing entirely costs the same however far its points are: and the capped
# nearest-neighbour query is twice as fast)
CLOUD_CAP_M = 0.03
# articulation_search's rigid re-alignment of every preset: ICP iterations
REALIGN_ICP_ITERS = 5


class _Scorer:
    """Short pose-only fits of hypotheses on one frame, scored as search_initial_pose does:
    mean robust point error (units of sigma^2) of the fitted frame plus the free-space
    fraction on `score_frame` (the full frame: its pixels give the free-space mask); with
    cloud_score also the mean Cauchy distance log(1 + d^2 / sigma^2) of every point of
    score_frame to the posed level-1 limit-mesh vertices."""

    def __init__(self, model, frame, beta, options, score_frame=None, stage=None,
                 cloud_score: bool = False):
        opts = options or FitOptions()
        self.model, self.frame, self.beta = model, frame, beta
        self.pz = Personalizer(model, opts)
        free, reps, its = SHORT_FIT
        self.sched = (stage or Stage(reps, its, "cauchy", free),)
        self.sigma2 = opts.terms.sigma ** 2
        sf = frame if score_frame is None else score_frame
        self.score_frame = sf
        self.mask = free_space_mask(sf)
        self.cloud = np.asarray(sf.points) if cloud_score else None
        self.tried = 0

    def realign(self, th0, iters: int = REALIGN_ICP_ITERS, max_points: int = 200,
                sigma: float = 0.01):
        """th0 (D,) with its global pose refined by a rigid ICP (_icp) of up to max_points
        points of score_frame onto the model posed at th0 (its level-1 limit-mesh vertices
        and normals), the articulation held: theta with R_g <- R R_g, t_g <- R t_g + t."""
        X, F = _posed_limit_mesh(self.model, th0, self.beta)
        Nm = vertex_normals(X, F)
        sf = self.score_frame
        pts, nrm = np.asarray(sf.points), sf.normals
        if len(pts) > max_points:
            keep = np.linspace(0, len(pts) - 1, max_points).astype(int)
            pts, nrm = pts[keep], None if nrm is None else np.asarray(nrm)[keep]
        R, t = _icp(cKDTree(X, balanced_tree=False, compact_nodes=False), X, Nm, pts, nrm,
                    np.eye(3), np.zeros(3), iters, sigma ** 2)
        th = np.array(th0, float)
        th[:3] = Rotation.from_matrix(R @ Rotation.from_rotvec(th[:3]).as_matrix()).as_rotvec()
        th[3:6] = R @ th[3:6] + t
        return th

    def __call__(self, th0):
        """(score, fitted theta (D,)) of the hypothesis th0 (D,)."""
        rep = self.pz.fit([self.frame], th0, self.beta, schedule=self.sched)
        self.tried += 1
        th = rep.state.thetas[0].copy()
        e = rep.terms["data"] / max(len(self.frame.points), 1) / self.sigma2
        if self.cloud is None:
            fs = (0.0 if self.mask is None else
                  free_space_fraction(self.model, th, self.beta, self.score_frame, mask=self.mask))
            return e + fs, th
        # plus every point of score_frame: its robust distance to the posed limit-mesh
        # vertices (a finger missing where the sensor saw one costs, however few of the
        # fitted subset's points it had)
        X, F = _posed_limit_mesh(self.model, th, self.beta)
        d, _ = cKDTree(X, balanced_tree=False, compact_nodes=False).query(
            self.cloud, distance_upper_bound=CLOUD_CAP_M)
        e += float(np.log1p(np.minimum(d, CLOUD_CAP_M) ** 2 / self.sigma2).mean())
        fs = 0.0 if self.mask is None else _free_space_of(X, F, self.score_frame.camera, self.mask)
        return e + fs, th


def finger_moves(model: HandModel, deltas=FINGER_DELTAS, finger_major: bool = True):
    """[(finger, flexion DOF indices, delta)]: the per-finger refinement's trials, finger by
    finger (each finger with every delta), or with finger_major=False delta-pair by
    delta-pair (every finger +-0.8, then every finger +-0.35: the big moves first)."""
    idx = {f: [i for i, n in enumerate(model.dof_names)
               if n.startswith(f + "-") and n.endswith("-flex")] for f in FINGERS}
    if finger_major:
        return [(f, idx[f], d) for f in FINGERS for d in deltas]
    pairs = [deltas[i:i + 2] for i in range(0, len(deltas), 2)]
    return [(f, idx[f], d) for pair in pairs for f in FINGERS for d in pair]


def _refine_fingers(model, scorer, score, theta, moves, cancel=None, deadline=None,
                    accepted=None, skip_noop: bool = True, skip_reverse: bool = False):
    """Greedy per-finger refinement: each move (finger, its flexion DOFs, delta in rad)
    curls / straightens that finger from the current best (a short fit each), kept where
    the score improves. skip_reverse: after a move (finger, d) is kept, (finger, -d) is not
    tried (it would go back to about where the finger was). Stops at a cancel or at
    `deadline` (a time.perf_counter() value). Returns (score, theta, finished: every move
    tried)."""


    kept = set()
    for finger, idx, delta in moves:
        if is_cancelled(cancel) or (deadline is not None and time.perf_counter() > deadline):
            return score, theta, False
        if skip_reverse and (finger, -delta) in kept:
            continue
        th0 = theta.copy()
        th0[idx] = np.clip(th0[idx] + delta, model.theta_min[idx], model.theta_max[idx])
        if skip_noop and np.allclose(th0[idx], theta[idx]):
            continue  # at the joint limits already: nothing to try
        sc, th = scorer(th0)
        if sc < score:
            score, theta = sc, th
            kept.add((finger, delta))
            if accepted is not None:
                accepted.append((finger, float(delta)))
    return score, theta, True


def search_initial_pose(model: HandModel, frame, beta=None, n_rigid: int = 3,
                        presets=("open", "relaxed", "fist", "fist-thumb-out", "point"),
                        options=None, cancel=None):
    """Multi-hypothesis automatic initialisation of one frame (engine.data.frame.Frame).

    For each finger articulation preset (open, relaxed, fist, fist-thumb-out, pointing) the
    model, held in that articulation, is rigidly aligned (auto_initialize) and its best
    `n_rigid` distinct alignments become hypotheses; every hypothesis gets a short
    pose-only LM fit (model and beta fixed), and the one with the lowest score wins: mean robust point error (in units
    of sigma^2) plus the free-space fraction (model surface where the sensor saw nothing,
    for frames from a depth camera). The winner is then refined finger by finger: each
    finger's flexion is tried 0.8 and 0.35 rad more curled and straighter (short fits), kept
    where the score improves. A `cancel` token (checked between hypotheses) ends the search
    early with the best hypothesis so far. Returns (theta (D,), beta (K,), info dict).
    """

    best = None
    n_rigid_total = 0
    scorer = None
    for preset in presets:
        if best is not None and is_cancelled(cancel):
            break  # keep the best hypothesis so far
        art = preset_pose(model, model.zero_pose(), preset)
        r = auto_initialize(model, frame.points, frame.normals, beta, articulation=art,
                            has_camera=frame.camera is not None, cancel=cancel)
        n_rigid_total += r.candidates
        if scorer is None:
            scorer = _Scorer(model, frame, r.beta, options)
        for th0 in r.alternatives[:n_rigid]:
            if best is not None and is_cancelled(cancel):
                break
            score, th = scorer(th0)
            if best is None or score < best[0]:
                best = (score, th, preset)
    # greedy per-finger refinement: curl or straighten each finger from the winner
    score, theta, _ = _refine_fingers(model, scorer, best[0], best[1], finger_moves(model),
                                      cancel=cancel, skip_noop=False)
    info = {"hypotheses": scorer.tried, "score": float(score), "preset": best[2],
            "rigid_candidates": n_rigid_total}
    return theta, r.beta, info


def articulation_search(model: HandModel, frame, theta0, beta=None, options=None,
                        presets=("start", "open", "relaxed", "fist", "point"),
                        max_points: int = 100, refine: bool = True,
                        deltas=FINGER_DELTAS, budget_s: float | None = ARTICULATION_BUDGET_S,
                        short_fit: tuple = (1, 4), cloud_score: bool = True, seed: int = 0,
                        cancel=None, realign: bool = True, skip_reverse: bool = True,
                        fit_size: bool = True):
    """The finger articulation for a rough start whose global pose is about right (a pose
    the user set, a tracker's last pose): a cheap relative of search_initial_pose that keeps
    the start's global pose instead of searching orientations.

    frame: engine.data.frame.Frame; theta0 (D,) the start; beta (K,) the shape the presets are
    tried with (default: the model's mean shape; see fit_size). Hypotheses: the start itself ("start") and the start's global
    pose (and wrist) with each articulation preset (preset_pose). With realign, each is
    first rigidly aligned to the frame (_Scorer.realign: ICP with the articulation held; a
    start 10 degrees / 1.5 cm off would put fingers on their neighbours' points). Each then
    gets a short pose-only LM fit on a random subset of `max_points` points, scored as
    search_initial_pose does (mean robust point error in units of sigma^2 + the free-space
    fraction on the full frame, so a finger hidden in the palm loses; with cloud_score also
    every frame point's robust distance to the posed model, so a finger curled away from
    points the subset barely sampled loses too). The winner is refined finger by finger
    (flexion +- deltas, rad; the big moves of every finger first; skip_reverse: a finger
    whose move was kept is not tried back the other way) while time is left. short_fit:
    (LocalOpt repeats, NonLinear iterations) of each hypothesis' fit. budget_s: wall-time
    budget (None: none) after which the search stops with the best so far (always at least
    the start's hypothesis); a `cancel` token does the same. fit_size: after the presets,
    a short fit of the winner with beta free gives the hand's size for the refinement
    (info["beta"]; `beta` itself when not run).
    Returns (theta (D,), info dict: hypotheses, score, preset, seconds, stopped, beta (K,)).
    """


    t0 = time.perf_counter()
    deadline = None if budget_s is None else t0 + float(budget_s)
    th_start = np.array(theta0, float).reshape(model.n_dofs)
    if not np.all(np.isfinite(th_start)):
        raise HandStudioError("articulation_search: the start pose contains NaN or infinite values")
    if frame.n_points < 10:
        raise HandStudioError(f"articulation_search needs at least 10 points, got {frame.n_points}")
    beta = model.default_beta() if beta is None else np.array(beta, float)
    sub = frame
    if max_points and frame.n_points > max_points:
        rng = np.random.default_rng(seed)
        sub = frame.subset(np.sort(rng.choice(frame.n_points, int(max_points), replace=False)))

    scorer = _Scorer(model, sub, beta, options, score_frame=frame,
                     stage=Stage(int(short_fit[0]), int(short_fit[1]), "cauchy", ("theta",)),
                     cloud_score=cloud_score)
    best, stopped = None, "finished"
    seen, accepted = [], []
    for preset in presets:
        th0 = th_start.copy() if preset == "start" else preset_pose(model, th_start, preset)
        if any(np.allclose(th0, s) for s in seen):
            continue  # e.g. "open" from a start with the joints at zero
        seen.append(th0)
        if best is not None:
            if is_cancelled(cancel):
                stopped = "cancelled"
                break
            if deadline is not None and time.perf_counter() > deadline:
                stopped = "budget"
                break
        if realign:
            # the model held in this articulation, rigidly aligned (ICP) first: a start
            # 10 degrees / 1.5 cm off puts a finger on its neighbour's points, and the short
            # fit below is too short to undo that
            th0 = scorer.realign(th0)
        score, th = scorer(th0)
        if best is None or score < best[0]:
            best = (score, th, preset)
    score, theta = best[0], best[1]
    if fit_size and stopped == "finished":
        # the hand's size (beta, held at the model's mean so far) from the winner: a short
        # fit with beta free; the refinement and the fit that follows use it (a hand 10 %
        # smaller than the model's mean, fitted at the mean size, curls its fingers to fit)
        rep = scorer.pz.fit([sub], theta, scorer.beta, schedule=(
            Stage(int(short_fit[0]), int(short_fit[1]), "cauchy", ("theta", "beta")),))
        scorer.beta = rep.state.beta.copy()
        score, theta = scorer(rep.state.thetas[0])
    if refine and stopped == "finished":
        score, theta, done = _refine_fingers(model, scorer, score, theta,
                                             finger_moves(model, deltas, finger_major=False),
                                             cancel, deadline, accepted,
                                             skip_reverse=skip_reverse)
        if not done:
            stopped = "cancelled" if is_cancelled(cancel) else "budget"
    info = {"hypotheses": scorer.tried, "score": float(score), "preset": best[2],
            "seconds": time.perf_counter() - t0, "stopped": stopped, "refined": accepted,
            "beta": scorer.beta.copy()}
    return theta, info
