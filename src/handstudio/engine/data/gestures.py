"""Labelled synthetic gestures: closed, gripping and self-occluding hands with ground truth
(docs/synthetic-data.md, "Gesture sets"), beside engine.data.synth's random poses.

GESTURES = open, fist, pinch, grip, point, thumbs-up, crossed. A gesture's pose starts from
engine.data.synth.sample_pose (its global placement: palm or back towards the camera,
rolled, yawed, pitched; the wrist; the finger curls of the nearest of its gestures) and is
then shaped and made physically possible with the hand's collision spheres
(engine.model.spheres), by a bounded least-squares fit over the finger DOFs (scipy's
least_squares) of

    targets     the gesture's own: pinch, the thumb's and the index's fingertip spheres
                touching; grip, every finger segment's spheres resting on a cylinder held
                across the palm (touching it, not inside); crossed, the middle finger's tip
                8 mm or more on the thumb side of the index's, the two fingers touching;
    contact     no two collision spheres overlapping (the pairs of engine.model.spheres,
                and every sphere against the held cylinder), with a 0.5 mm margin;
    stay        each DOF near its starting angle (weight 0.05 per rad).

(sample_pose's fists put the thumb up to 14 mm into the ring finger; these do not.)

grip holds a capped cylinder (`Cylinder`) of radius U(14, 22) mm x the hand's scale, 16-20
cm long, across the palm at the knuckles (along the index-to-pinky MCP line, tilted up to
10 degrees); `render_gesture` z-buffers it with the hand, so it occludes the fingers behind
it and shows in the depth image as real held objects do. A forearm (an elliptic cylinder
from the wrist away from the fingers, 26 x 20 mm semi-axes x the scale, 25 cm) can be added
the same way. The depth image then gets the sensor noise of engine.data.synth.sensor_noise,
and a per-pixel label (LABELS: nothing/wall, hand, object, forearm) says what each pixel
saw before the noise.

Everything is deterministic for an rng seed.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.data.camera import Camera
from handstudio.engine.data.synth import FINGERS, render_depth, sample_pose, sensor_noise
from handstudio.engine.model.hand_model import N_GLOBAL, HandModel
from handstudio.engine.model.kinematics import pose_vertices, posed_joints
from handstudio.engine.model.spheres import collision_spheres

GESTURES = ("open", "fist", "pinch", "grip", "point", "thumbs-up", "crossed")
LABELS = {"none": 0, "hand": 1, "object": 2, "forearm": 3}
CONTACT_MARGIN_M = 5e-4
STAY_WEIGHT = 0.05
# the sample_pose gesture each one starts from
_BASE = {"open": "open", "fist": "fist", "pinch": "pinch", "grip": "fist", "point": "point",
         "thumbs-up": "thumbs-up", "crossed": "fist"}


@dataclass(frozen=True)
class Cylinder:
    """A capped cylinder in the camera frame: centre (3,), unit axis (3,), radius and half
    length (m); semi-axis `radius2` (m) along `minor` (3,), perpendicular to the axis, makes
    it elliptic (the forearm); 0 = round."""

    centre: tuple
    axis: tuple
    radius: float
    half_length: float
    radius2: float = 0.0
    minor: tuple = (0.0, 0.0, 0.0)
    kind: str = "object"

    def to_array(self) -> np.ndarray:
        """(12,) centre, axis, radius, half_length, radius2, minor (the truth files' layout)."""
        return np.array([*self.centre, *self.axis, self.radius, self.half_length,
                         self.radius2, *self.minor], float)

    def transformed(self, R: np.ndarray, t: np.ndarray) -> "Cylinder":
        c = R @ np.asarray(self.centre) + t
        return Cylinder(tuple(c), tuple(R @ np.asarray(self.axis)), self.radius,
                        self.half_length, self.radius2, tuple(R @ np.asarray(self.minor)),
                        self.kind)

    def distance_to_axis(self, X: np.ndarray) -> np.ndarray:
        """(N,) distance of points X (N, 3) from the axis line (round cylinders)."""
        d = X - np.asarray(self.centre)
        a = np.asarray(self.axis)
        return np.linalg.norm(d - np.outer(d @ a, a), axis=1)


def _dof(model: HandModel) -> dict:
    return {n: i for i, n in enumerate(model.dof_names)}


def _bone(model: HandModel) -> dict:
    return {n: i for i, n in enumerate(model.bone_names)}


def _local(theta: np.ndarray) -> np.ndarray:
    th = np.array(theta, float)
    th[:N_GLOBAL] = 0.0
    return th


def _global(theta: np.ndarray) -> tuple:
    return Rotation.from_rotvec(theta[0:3]).as_matrix(), np.array(theta[3:6], float)


def palm_axes(model: HandModel, J: np.ndarray) -> tuple:
    """(knuckles (3,), length (3,), width (3,), palmar normal (3,)) of posed joints J (B, 3):
    the mean of the four finger MCPs, the unit wrist -> middle MCP axis, the index -> pinky
    MCP axis made perpendicular to it, and length x width (out of the palm)."""
    b = _bone(model)
    mcp = [b[f"{f}-finger-phalanx-proximal"] for f in FINGERS[1:]]
    e_len = J[b["middle-finger-phalanx-proximal"]] - J[b["wrist"]]
    e_len /= np.linalg.norm(e_len)
    e_wid = J[b["pinky-finger-phalanx-proximal"]] - J[b["index-finger-phalanx-proximal"]]
    e_wid -= e_len * (e_wid @ e_len)
    e_wid /= np.linalg.norm(e_wid)
    n = np.cross(e_len, e_wid)
    if model.side == "left":
        n = -n
    return J[mcp].mean(0), e_len, e_wid, n


def _finger_dofs(model: HandModel, fingers) -> list:
    names = model.dof_names
    return [i for i, n in enumerate(names) if any(n.startswith(f + "-") for f in fingers)]


def _spheres_of(model, sph, fingers):
    b = _bone(model)
    bones = {i for n, i in b.items() if any(n.startswith(f + "-") for f in fingers)
             and "metacarpal" not in n}
    return np.flatnonzero(np.isin(sph.segment, sorted(bones)))


def settle(model: HandModel, theta, free, targets=None, cylinders=(), stay: float = STAY_WEIGHT,
           margin: float = CONTACT_MARGIN_M, max_nfev: int = 60) -> np.ndarray:
    """theta (D,) with the DOFs `free` (indices) moved, within the joint limits, so that no
    collision spheres overlap (nor any sphere a cylinder's inside), with `targets`
    (theta_local, J, centres, radii) -> residuals (n,) (m) met as well as possible and each
    DOF kept near its start (module docstring). The global DOFs are held; computed with the
    global pose at zero (cylinders in that frame). Returns the new theta."""

    sph = collision_spheres(model)
    beta = model.default_beta()
    th0 = np.array(theta, float)
    base = _local(th0)
    free = np.asarray(sorted(set(int(i) for i in free)), np.int64)
    lo = model.theta_min[free] + 1e-6
    hi = model.theta_max[free] - 1e-6
    x0 = np.clip(base[free], lo, hi)
    i, j = sph.pairs[:, 0], sph.pairs[:, 1]
    r = sph.radii(beta)

    def residuals(x):
        th = base.copy()
        th[free] = x
        J = posed_joints(model, th, beta)
        c = sph.centres(J)
        pen = r[i] + r[j] + margin - np.linalg.norm(c[i] - c[j], axis=1)
        out = [np.maximum(pen, 0.0), stay * 0.01 * (x - x0)]
        for cyl in cylinders:
            out.append(np.maximum(cyl.radius + r + margin - cyl.distance_to_axis(c), 0.0))
        if targets is not None:
            out.append(targets(th, J, c, r))
        return np.concatenate(out)

    sol = least_squares(residuals, x0, bounds=(lo, hi), method="trf", x_scale=0.1,
                        diff_step=1e-4, max_nfev=max_nfev)
    out = th0.copy()
    out[free] = sol.x
    return out


def _recentre(model, theta, target, V=None):
    th = np.array(theta, float)
    th[3:6] += target - pose_vertices(model, th, V=V).mean(axis=0)
    return th


def gesture_pose(model: HandModel, gesture: str, rng, target_depth=(0.5, 0.7)) -> tuple:
    """A pose theta (D,) of `gesture` (GESTURES) for `model` (a subject's true model) and
    the objects it holds [Cylinder] (camera frame): the module docstring's recipe."""
    if gesture not in GESTURES:
        raise HandStudioError(f"unknown gesture {gesture!r} (known: {', '.join(GESTURES)})")
    rng = np.random.default_rng(rng)
    theta = sample_pose(model, rng, target_depth=target_depth, gesture=_BASE[gesture])
    target = pose_vertices(model, theta).mean(axis=0)
    dof = _dof(model)
    deg = math.radians
    sph = collision_spheres(model)
    fingers_all = _finger_dofs(model, FINGERS)
    objects = []
    targets = None
    cylinders = []
    base = _local(theta)
    if gesture == "pinch":
        tips = {f: np.flatnonzero((sph.segment == _bone(model)[
            ("thumb-phalanx-distal" if f == "thumb" else f"{f}-finger-phalanx-distal")])
            & (sph.s > 0.6)) for f in ("thumb", "index")}
        a, b = int(tips["thumb"][-1]), int(tips["index"][-1])

        def targets(th, J, c, r):       # noqa: F811 - the two fingertips touching
            return np.array([np.linalg.norm(c[a] - c[b]) - (r[a] + r[b] + CONTACT_MARGIN_M)])
    elif gesture == "grip":
        J = posed_joints(model, base)
        knuckles, e_len, e_wid, n = palm_axes(model, J)
        size = float(model.V[0].max(0)[1] - model.V[0].min(0)[1]) / 0.19   # ~1 for the template
        R = (0.014 + 0.008 * rng.random()) * size
        tilt = deg(10.0) * (2 * rng.random() - 1)
        axis = np.cos(tilt) * e_wid + np.sin(tilt) * e_len
        palm_r = float(np.median(sph.radius0[np.isin(
            sph.segment, [_bone(model)[f"{f}-finger-metacarpal"] for f in FINGERS[1:]])]))
        centre = knuckles + n * (R + 1.25 * palm_r) - e_len * 0.006 * size
        cyl = Cylinder(tuple(centre), tuple(axis / np.linalg.norm(axis)), R,
                       (0.08 + 0.02 * rng.random()) * size)
        cylinders = [cyl]
        # start curled around it: every finger flexed so it can reach the far side
        for f in FINGERS[1:]:
            base[dof[f"{f}-mcp-flex"]] = deg(55 + 10 * rng.random())
            base[dof[f"{f}-pip-flex"]] = deg(70 + 10 * rng.random())
            base[dof[f"{f}-dip-flex"]] = deg(40 + 10 * rng.random())
            base[dof[f"{f}-mcp-abd"]] *= 0.3
        base[dof["thumb-cmc-abd"]] = -deg(45 + 10 * rng.random())
        base[dof["thumb-cmc-flex"]] = deg(25)
        base[dof["thumb-mcp-flex"]] = deg(25)
        base[dof["thumb-ip-flex"]] = deg(30)
        wrap = _spheres_of(model, sph, FINGERS)

        def targets(th, J, c, r):       # noqa: F811 - every finger sphere resting on it
            return cyl.distance_to_axis(c[wrap]) - (R + r[wrap] + CONTACT_MARGIN_M)
        objects = [cyl]
    elif gesture == "crossed":
        base[dof["index-mcp-abd"]] = deg(12 + 4 * rng.random())
        base[dof["middle-mcp-abd"]] = -deg(12 + 4 * rng.random())
        base[dof["index-mcp-flex"]] = deg(8 + 6 * rng.random())
        base[dof["index-pip-flex"]] = deg(5 + 7 * rng.random())
        base[dof["index-dip-flex"]] = deg(5 * rng.random())
        base[dof["middle-mcp-flex"]] = -deg(5 * rng.random())
        base[dof["middle-pip-flex"]] = deg(8 * rng.random())
        base[dof["middle-dip-flex"]] = deg(5 * rng.random())
        bi = _bone(model)
        mid = np.flatnonzero(np.isin(sph.segment, [bi["middle-finger-phalanx-intermediate"],
                                                   bi["middle-finger-phalanx-distal"]]))
        idx = np.flatnonzero(np.isin(sph.segment, [bi["index-finger-phalanx-intermediate"],
                                                   bi["index-finger-phalanx-distal"]]))
        J = posed_joints(model, base)
        _, _, e_wid, _ = palm_axes(model, J)

        def targets(th, J, c, r):       # noqa: F811 - the middle over the index, touching it
            across = (c[mid[-1]] - c[idx[-1]]) @ e_wid        # < 0: radial of the index
            gap = (np.linalg.norm(c[mid][:, None] - c[idx][None], axis=2)
                   - r[mid][:, None] - r[idx][None]).min() - CONTACT_MARGIN_M
            return np.array([max(across + 0.008, 0.0), gap])
    theta = np.concatenate([theta[:N_GLOBAL], base[N_GLOBAL:]])
    theta = settle(model, theta, fingers_all, targets, cylinders)
    theta = _recentre(model, theta, target)
    Rg, tg = _global(theta)
    objects = [o.transformed(Rg, tg) for o in objects]
    return theta, objects


def forearm(model: HandModel, theta, length: float = 0.25) -> Cylinder:
    """The forearm of a posed hand as an elliptic Cylinder (camera frame): from just inside
    the wrist away from the fingers, semi-axes 26 mm across the palm and 20 mm through it,
    times the hand's scale."""
    J = posed_joints(model, _local(theta))
    _, e_len, e_wid, n = palm_axes(model, J)
    b = _bone(model)
    size = float(model.V[0].max(0)[1] - model.V[0].min(0)[1]) / 0.19
    start = J[b["wrist"]] + e_len * 0.01 * size
    c = start - e_len * (length / 2)
    cyl = Cylinder(tuple(c), tuple(-e_len), 0.026 * size, length / 2, 0.020 * size,
                   tuple(n), kind="forearm")
    Rg, tg = _global(theta)
    return cyl.transformed(Rg, tg)


def _cylinder_depth(cyl: Cylinder, rays: np.ndarray) -> tuple:
    """Depth z (H, W) (0 = missed) and outward unit normals (H, W, 3) where rays (H, W, 2)
    (normalised (xn, yn): the point z (xn, yn, 1)) first meet the capped cylinder."""
    d = np.concatenate([rays, np.ones(rays.shape[:2] + (1,))], axis=2)       # (H, W, 3)
    a = np.asarray(cyl.axis, float)
    c = np.asarray(cyl.centre, float)
    if cyl.radius2 > 0:
        m = np.asarray(cyl.minor, float)
        m = m - a * (m @ a)
        m /= np.linalg.norm(m)
        k = np.cross(a, m)
        axes = np.stack([k / cyl.radius, m / cyl.radius2])                  # (2, 3)
    else:
        k = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
        k /= np.linalg.norm(k)
        m = np.cross(a, k)
        axes = np.stack([k / cyl.radius, m / cyl.radius])
    # side: |axes (z d - c)|^2 = 1
    dq = d @ axes.T                                                          # (H, W, 2)
    cq = axes @ c
    A = np.sum(dq * dq, axis=2)
    B = -2.0 * dq @ cq
    C = float(cq @ cq) - 1.0
    disc = B * B - 4 * A * C
    z = np.full(rays.shape[:2], np.inf)
    nrm = np.zeros(rays.shape[:2] + (3,))
    ok = disc >= 0
    sq = np.sqrt(np.where(ok, disc, 0.0))
    for root in ((-B - sq) / (2 * A), (-B + sq) / (2 * A)):
        p = root[..., None] * d
        h = (p - c) @ a
        hit = ok & (root > 1e-3) & (np.abs(h) <= cyl.half_length) & (root < z)
        q = (p - c) - h[..., None] * a[None, None]
        nq = (q @ axes.T) @ axes                                             # gradient
        nq /= np.maximum(np.linalg.norm(nq, axis=2, keepdims=True), 1e-12)
        z = np.where(hit, root, z)
        nrm = np.where(hit[..., None], nq, nrm)
    # caps
    da = d @ a
    for sgn in (1.0, -1.0):
        cc = c + sgn * cyl.half_length * a
        with np.errstate(divide="ignore", invalid="ignore"):
            root = (cc @ a) / da
        p = root[..., None] * d
        q = p - cc
        inside = np.sum((q @ axes.T) ** 2, axis=2) <= 1.0
        hit = np.isfinite(root) & (root > 1e-3) & inside & (root < z)
        z = np.where(hit, root, z)
        nrm = np.where(hit[..., None], sgn * a[None, None], nrm)
    z = np.where(np.isfinite(z), z, 0.0)
    # towards the camera
    flip = np.einsum("hwi,hwi->hw", nrm, d) > 0
    nrm = np.where(flip[..., None], -nrm, nrm)
    return z, nrm


@dataclass(frozen=True, eq=False)
class GestureRender:
    """What the virtual depth camera sees of a gesture (engine.data.synth.DepthRender's
    fields for the hand, plus the scene).

    depth   : (H, W) metres, hand + objects + forearm (+ the wall when noisy), 0 = none
    label   : (H, W) uint8 LABELS of what each pixel saw before the noise
    points, normals, pixels, face, bary, outlier : the hand's pixels as DepthRender's (those
              an object hides are gone; with noise also the hand's flying pixels off it)
    """

    depth: np.ndarray
    label: np.ndarray
    points: np.ndarray
    normals: np.ndarray
    pixels: np.ndarray
    face: np.ndarray
    bary: np.ndarray
    outlier: np.ndarray


def render_gesture(model: HandModel, theta, camera: Camera, objects=(), noise_mm: float = 0.0,
                   rng=None) -> GestureRender:
    """The hand (engine.data.synth.render_depth, noise-free) z-buffered with `objects`
    (Cylinders, camera frame: held objects and the forearm), then the sensor noise
    (engine.data.synth.sensor_noise) on the whole scene."""
    rng = np.random.default_rng(rng)
    r = render_depth(model, theta, camera, 0.0, rng)
    H, W = camera.shape
    zs = np.where(r.depth > 0, r.depth, np.inf)
    label = np.where(r.depth > 0, LABELS["hand"], LABELS["none"]).astype(np.uint8)
    rays = camera.rays()
    for obj in objects:
        zo, _ = _cylinder_depth(obj, rays)
        front = (zo > 0) & (zo < zs)
        zs = np.where(front, zo, zs)
        label = np.where(front, LABELS.get(obj.kind, LABELS["object"]), label)
    depth = np.where(np.isfinite(zs), zs, 0.0)
    vv, uu = r.pixels[:, 1], r.pixels[:, 0]
    keep = label[vv, uu] == LABELS["hand"]
    pts, nrm, pix = r.points[keep], r.normals[keep], r.pixels[keep]
    face, bary = r.face[keep], r.bary[keep]
    outlier = np.zeros(len(pts), bool)
    if noise_mm > 0 and len(pts):
        seen = label > 0
        z, fly = sensor_noise(depth, seen, float(depth[seen].max()), camera, noise_mm, rng)
        scale = z[pix[:, 1], pix[:, 0]] / pts[:, 2]
        pts = pts * scale[:, None]
        outlier = fly[pix[:, 1], pix[:, 0]]
        # the hand's flying pixels off it: a flying pixel next to a hand pixel, not on an
        # object or the forearm
        hand = label == LABELS["hand"]
        near = np.zeros_like(hand)
        near[1:] |= hand[:-1]
        near[:-1] |= hand[1:]
        near[:, 1:] |= hand[:, :-1]
        near[:, :-1] |= hand[:, 1:]
        ev, eu = np.nonzero(fly & near & (label == LABELS["none"]))
        if len(ev):
            px = camera.back_project_pixels(eu, ev, z[ev, eu])
            pts = np.concatenate([pts, px])
            nrm = np.concatenate([nrm, -px / np.linalg.norm(px, axis=1, keepdims=True)])
            pix = np.concatenate([pix, np.stack([eu, ev], 1).astype(np.int32)])
            face = np.concatenate([face, np.full(len(ev), -1, np.int64)])
            bary = np.concatenate([bary, np.zeros((len(ev), 2))])
            outlier = np.concatenate([outlier, np.ones(len(ev), bool)])
        depth = z
    return GestureRender(depth, label, pts, nrm, pix, face, bary, outlier)
