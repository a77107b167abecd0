"""Synthetic hands: the paper's datasets (i) synthetic 3D and (ii) synthetic 2.5D
(docs/method.md section 5), written in the dataset layout of engine.formats.recording plus
ground truth.

1. Hidden ground-truth shape space (NOT the model's linear basis)
-----------------------------------------------------------------
A subject is the template (engine.model.template, K = 1) deformed by a `ShapeParams`:

    scale            overall size factor of the whole hand (applied last, about the origin)
    finger_length(5) per-finger factor on the phalanx bone lengths (thumb: metacarpal too),
                     order thumb, index, middle, ring, pinky
    finger_width(5)  per-finger factor on the thickness, perpendicular to each bone
    palm_width       factor along the palm's width axis (index MCP -> pinky MCP)
    palm_length      factor along the palm's length axis (wrist -> middle MCP)
    thumb_offset(3)  displacement of the thumb's CMC joint in the palm frame
                     (length, width, palm-normal axes), metres before `scale`

The skeleton is rebuilt joint by joint: the palm joints (wrist, metacarpal bases, MCPs,
thumb CMC) move by the palm's affine map A = E diag(palm_length, palm_width, thickness) E^T
around the wrist (E = palm frame, thickness = 1 + (palm_width - 1) / 2), the thumb CMC also
by thumb_offset, and every finger joint beyond the MCP (thumb: beyond the CMC) sits at its
parent plus finger_length x the template bone vector. Each bone b gets an affine rest map
X_b(x) = L_s[b] + M_b (x - L_0[b]): for palm bones M_b = A; for a finger segment from joint
b to its child along unit direction e, M_b = w I + (l - w) e e^T (length l, width w), which
sends the template's segment exactly onto the subject's; a tip uses its distal segment's map.
The skin follows the bones by blending those maps with the template's skin weights,
v_s = sum_b alpha_bm X_b(v_m); finally V_s, L_s are multiplied by `scale`. This is
nonlinear in the parameters and no linear combination of a few fixed meshes reproduces it.

Distribution per group (normal, clipped to +-2.5 sd), factors relative to the template:

    group   scale          finger length   finger width    palm width     palm length
    child   0.80 sd 0.025  0.96 sd 0.03    0.97 sd 0.04    1.00 sd 0.03   0.98 sd 0.03
    woman   0.935 sd 0.02  1.00 sd 0.03    0.93 sd 0.04    0.96 sd 0.03   1.00 sd 0.03
    man     1.05 sd 0.03   1.00 sd 0.03    1.04 sd 0.04    1.03 sd 0.03   1.00 sd 0.03

Finger factors are a shared per-hand factor (sd above) times a per-finger factor (sd 0.025
length, 0.03 width). thumb_offset ~ N(0, (3 mm, 3 mm, 2 mm)). Groups follow the paper's mix
(17 women, 31 men, 2 children of 50) scaled to N by largest remainders, unless given.

2. Poses
--------
Per frame a gesture is drawn (open, relaxed, fist, point, peace, pinch, thumbs-up, random)
giving a curl in [0, 1] per finger plus a spread; flexions are correlated within a finger
(MCP ~ 80 deg x curl, PIP ~ 95 deg x curl, DIP ~ 0.7 PIP) with small independent jitter,
abductions fan the fingers out with the spread and close as they curl, the wrist moves
a little (flexion N(0, 15) deg clipped at 30, deviation N(0, 7) deg). Every joint angle is clipped into [theta_min, theta_max] of the model's DOF table.
The global rotation turns the template (palm normal along world -x, fingers along -y) to
face the camera (palm towards it, fingers up), with probability 0.3 the back of the hand
instead, then perturbs it (roll about the optical axis U(-45, 45) deg, yaw N(0, 25) deg,
pitch N(0, 15) deg, both clipped at 2 sd); the translation puts the centroid of the posed control mesh at
(N(0, 3 cm), N(0, 3 cm), U(0.5, 0.7) m) in the camera frame (x right, y down, z forward).

3. Observations
---------------
3D   `sample_3d`: n points area-uniform over the whole posed limit surface (LoopSurface.sample
     on the posed control mesh), the points exactly S(u), outward unit normals.
2.5D `render_depth`: the posed limit mesh (limit_mesh_operator(level=3)) z-buffered in the
     camera (engine.data.rasterize); each visible pixel's fine triangle and perspective-correct
     barycentrics give the domain coordinate u (the fine faces lie inside face f // 4**level)
     and a few Gauss-Newton steps on u (walking across edges) then put S(u) exactly on the
     pixel's ray, so a noise-free point is the exact limit point seen through its pixel
     centre (on the surface to ~1e-12 m, on the ray to ~1e-12 m); normals = surface normal at u oriented to the camera; the
     depth image stores the z of S(u). With noise_mm > 0: a wall behind the hand, depth noise
     N(0, (noise_mm (z / 1 m)^2)^2) along each pixel's ray, and flying pixels: pixels at a
     depth discontinuity (a 4-neighbour more than 2 cm away) take, with probability 0.5, a
     mix a z + (1 - a) z_neighbour, a ~ U(0.1, 0.9); those are flagged as outliers.

4. Files: `generate_dataset` writes the layout of docs/synthetic-data.md.

Everything is deterministic for a seed: subject s uses np.random.default_rng([seed, s]) and
frame f of it default_rng([seed, s, 1 + f]).
"""
from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from handstudio.engine.core import guard
from handstudio.engine.core.atomic_file import atomic_write_bytes
from handstudio.engine.core.cancel import is_cancelled
from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.core.npz import write_npz_atomic
from handstudio.engine.data.camera import Camera, camera_preset
from handstudio.engine.data.rasterize import zbuffer
from handstudio.engine.formats.clouds import save_points
from handstudio.engine.formats.depth_image import save_depth_image
from handstudio.engine.formats.recording import write_recording_meta, write_subject_meta
from handstudio.engine.model.hand_model import N_GLOBAL, HandModel, save_model
from handstudio.engine.model.kinematics import blend_transforms, pose_vertices
from handstudio.engine.model.template import load_template
from handstudio.engine.surface.loop import surface_for

__all__ = [
    "GROUPS", "PAPER_MIX", "FINGERS", "ShapeParams", "group_assignment", "parse_groups",
    "sample_shape", "deform_template", "subject_model", "sample_pose", "sample_3d",
    "render_depth", "DepthRender", "sensor_noise", "generate_dataset", "SyntheticLiveSource",
    "SHAPE_NAMES",
]

GROUPS = ("woman", "man", "child")
PAPER_MIX = {"woman": 17, "man": 31, "child": 2}
FINGERS = ("thumb", "index", "middle", "ring", "pinky")
SHAPE_NAMES = (("scale",) + tuple(f"finger_length_{f}" for f in FINGERS)
               + tuple(f"finger_width_{f}" for f in FINGERS)
               + ("palm_width", "palm_length", "thumb_offset_length", "thumb_offset_width",
                  "thumb_offset_normal"))

# group: (scale mean, sd), (finger length mean, sd), (finger width mean, sd),
#        (palm width mean, sd), (palm length mean, sd)
_GROUP_STATS = {
    "child": ((0.80, 0.025), (0.96, 0.03), (0.97, 0.04), (1.00, 0.03), (0.98, 0.03)),
    "woman": ((0.935, 0.02), (1.00, 0.03), (0.93, 0.04), (0.96, 0.03), (1.00, 0.03)),
    "man": ((1.05, 0.03), (1.00, 0.03), (1.04, 0.04), (1.03, 0.03), (1.00, 0.03)),
}
_PER_FINGER_SD = (0.025, 0.03)      # length, width
_THUMB_OFFSET_SD = (0.003, 0.003, 0.002)
LIMIT_LEVEL = 3                     # limit-mesh level used for z-buffering and sampling
FLYING_JUMP_M = 0.02
FLYING_PROB = 0.5


def _clipped_normal(rng, mean, sd, size=None):
    return mean + sd * np.clip(rng.standard_normal(size), -2.5, 2.5)


# ---------------------------------------------------------------------------------------
# shape space
# ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ShapeParams:
    """One subject's hidden shape (see the module docstring, section 1)."""

    group: str
    scale: float
    finger_length: tuple        # (5,) thumb, index, middle, ring, pinky
    finger_width: tuple         # (5,)
    palm_width: float
    palm_length: float
    thumb_offset: tuple         # (3,) metres, palm frame (length, width, normal)

    def vector(self) -> np.ndarray:
        """(16,) float in the order of SHAPE_NAMES."""
        return np.array([self.scale, *self.finger_length, *self.finger_width, self.palm_width,
                         self.palm_length, *self.thumb_offset], dtype=float)

    def to_dict(self) -> dict:
        d = asdict(self)
        for k in ("finger_length", "finger_width", "thumb_offset"):
            d[k] = [float(x) for x in d[k]]
        return d

    @staticmethod
    def identity(group: str = "man") -> "ShapeParams":
        """The template itself (every factor 1, no offset)."""
        return ShapeParams(group, 1.0, (1.0,) * 5, (1.0,) * 5, 1.0, 1.0, (0.0, 0.0, 0.0))


def parse_groups(text: str | None) -> dict:
    """"woman:17,man:31,child:2" (weights or counts) -> {group: weight}; None -> PAPER_MIX."""
    if text is None or str(text).strip() in ("", "paper"):
        return dict(PAPER_MIX)
    out = {}
    for part in str(text).replace(";", ",").split(","):
        part = part.strip()
        if not part:
            continue
        name, _, w = part.partition(":")
        name = name.strip().lower()
        if name not in GROUPS:
            raise HandStudioError(f"--groups: unknown group {name!r} (known: {', '.join(GROUPS)})")
        try:
            weight = float(w) if w.strip() else 1.0
        except ValueError:
            raise HandStudioError(f"--groups: weight of {name!r} must be a number, got {w!r}") from None
        if not (weight >= 0 and math.isfinite(weight)):
            raise HandStudioError(f"--groups: weight of {name!r} must be >= 0, got {weight}")
        out[name] = out.get(name, 0.0) + weight
    if not out or sum(out.values()) <= 0:
        raise HandStudioError(f"--groups: no group with a positive weight in {text!r}")
    return out


def group_assignment(n: int, mix: dict | None = None) -> list:
    """Groups of n subjects in proportion to `mix` (largest remainders), interleaved so any
    prefix of subjects is roughly mixed; deterministic. -> list of n group names."""
    mix = dict(PAPER_MIX if mix is None else mix)
    names = [g for g in GROUPS if mix.get(g, 0) > 0]
    w = np.array([mix[g] for g in names], float)
    exact = n * w / w.sum()
    counts = np.floor(exact).astype(int)
    rem = np.round(exact - counts, 9)          # ties (e.g. 0.4 vs 0.4) go to the larger group
    order = sorted(range(len(names)), key=lambda i: (-rem[i], -w[i], i))
    for i in order[: n - counts.sum()]:
        counts[i] += 1
    # interleave: subject slots sorted by (k + 0.5) / count_g
    keys = []
    for g, c in zip(names, counts):
        keys += [((k + 0.5) / c, GROUPS.index(g), g) for k in range(c)]
    keys.sort()
    return [g for _, _, g in keys]


def sample_shape(group: str, rng) -> ShapeParams:
    """Draw one subject's ShapeParams from its group's distribution (module docstring)."""
    if group not in _GROUP_STATS:
        raise HandStudioError(f"unknown group {group!r} (known: {', '.join(GROUPS)})")
    rng = np.random.default_rng(rng)
    (sm, ss), (lm, ls), (wm, ws), (pwm, pws), (plm, pls) = _GROUP_STATS[group]
    scale = _clipped_normal(rng, sm, ss)
    lengths = _clipped_normal(rng, lm, ls) * _clipped_normal(rng, 1.0, _PER_FINGER_SD[0], 5)
    widths = _clipped_normal(rng, wm, ws) * _clipped_normal(rng, 1.0, _PER_FINGER_SD[1], 5)
    pw = _clipped_normal(rng, pwm, pws)
    pl = _clipped_normal(rng, plm, pls)
    off = _clipped_normal(rng, 0.0, 1.0, 3) * np.array(_THUMB_OFFSET_SD)
    return ShapeParams(group, float(scale), tuple(map(float, lengths)), tuple(map(float, widths)),
                       float(pw), float(pl), tuple(map(float, off)))


def _bone_index(model: HandModel) -> dict:
    return {n: i for i, n in enumerate(model.bone_names)}


def _chains(model: HandModel) -> dict:
    """finger -> list of bone indices from the metacarpal to the tip."""
    idx = _bone_index(model)
    out = {"thumb": [idx["thumb-metacarpal"], idx["thumb-phalanx-proximal"],
                     idx["thumb-phalanx-distal"], idx["thumb-tip"]]}
    for f in FINGERS[1:]:
        out[f] = [idx[f"{f}-finger-{p}"] for p in
                  ("metacarpal", "phalanx-proximal", "phalanx-intermediate", "phalanx-distal", "tip")]
    return out


def palm_frame(model: HandModel) -> np.ndarray:
    """(3, 3) columns: palm length axis (wrist -> middle MCP), width axis (index MCP ->
    pinky MCP, orthogonalised), palm normal (length x width), from the template skeleton."""
    idx = _bone_index(model)
    L0 = model.L[0]
    e_len = L0[idx["middle-finger-phalanx-proximal"]] - L0[idx["wrist"]]
    e_len /= np.linalg.norm(e_len)
    e_wid = L0[idx["pinky-finger-phalanx-proximal"]] - L0[idx["index-finger-phalanx-proximal"]]
    e_wid -= e_len * (e_wid @ e_len)
    e_wid /= np.linalg.norm(e_wid)
    return np.stack([e_len, e_wid, np.cross(e_len, e_wid)], axis=1)


def deform_template(template: HandModel, params: ShapeParams) -> tuple[np.ndarray, np.ndarray]:
    """The subject's rest mesh V_s (M, 3) and skeleton L_s (B, 3) (module docstring, 1)."""
    V0, L0 = template.V[0], template.L[0]
    B = L0.shape[0]
    idx = _bone_index(template)
    wrist = idx["wrist"]
    E = palm_frame(template)
    thick = 1.0 + 0.5 * (params.palm_width - 1.0)
    A = E @ np.diag([params.palm_length, params.palm_width, thick]) @ E.T
    Ls = np.array(L0, float)
    M = np.broadcast_to(A, (B, 3, 3)).copy()      # palm bones (wrist, metacarpals) keep A
    palm = lambda x: L0[wrist] + A @ (x - L0[wrist])  # noqa: E731
    Ls[wrist] = L0[wrist]
    chains = _chains(template)
    for k, f in enumerate(FINGERS):
        ch = chains[f]
        lf, wf = params.finger_length[k], params.finger_width[k]
        if f == "thumb":
            Ls[ch[0]] = palm(L0[ch[0]]) + E @ np.asarray(params.thumb_offset)
            segs = ch                      # CMC -> MCP -> IP -> tip all scale with the thumb
        else:
            Ls[ch[0]] = palm(L0[ch[0]])    # metacarpal base and MCP lie in the palm
            Ls[ch[1]] = palm(L0[ch[1]])
            segs = ch[1:]
        for a, b in zip(segs[:-1], segs[1:]):
            d = L0[b] - L0[a]
            Ls[b] = Ls[a] + lf * d
            e = d / np.linalg.norm(d)
            M[a] = wf * np.eye(3) + (lf - wf) * np.outer(e, e)
        M[segs[-1]] = M[segs[-2]]          # the tip follows its distal segment
    # X_b(x) = M_b x + (L_s[b] - M_b L_0[b]) as (B, 3, 4), blended by the skin weights
    X = np.empty((B, 3, 4))
    X[:, :, :3] = M
    X[:, :, 3] = Ls - np.einsum("bij,bj->bi", M, L0)
    Tm = blend_transforms(template.weights, X)
    Vs = np.einsum("mij,mj->mi", Tm[:, :, :3], V0) + Tm[:, :, 3]
    return params.scale * Vs, params.scale * Ls


def subject_model(template: HandModel, params: ShapeParams, name: str = "") -> HandModel:
    """The subject's true shape as a K = 1 HandModel (template topology, skeleton frames,
    weights and limits; V = [V_s], L = [L_s])."""
    Vs, Ls = deform_template(template, params)
    meta = {"name": f"synthetic subject {name}".strip(), "synthetic": True,
            "shape_params": params.to_dict(), "template": template.meta.get("name", "")}
    return template.with_basis(Vs[None], Ls[None], meta=meta)


# ---------------------------------------------------------------------------------------
# poses
# ---------------------------------------------------------------------------------------
_GESTURES = ("open", "relaxed", "fist", "point", "peace", "pinch", "thumbs-up", "random")
_GESTURE_P = np.array([0.18, 0.2, 0.1, 0.1, 0.08, 0.1, 0.07, 0.17])


def _rot_x(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _rot_y(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _rot_z(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _rotvec(R: np.ndarray) -> np.ndarray:
    return Rotation.from_matrix(R).as_rotvec()


def facing_rotation(back: bool = False) -> np.ndarray:
    """(3, 3) rotation turning the template (palm normal world -x, fingers -y) to face a
    camera looking along +z: palm towards the camera and fingers up (image -y); back=True
    shows the back of the hand instead."""
    R0 = _rot_y(-math.pi / 2)            # world x -> camera z, so the palm (-x) faces -z
    return _rot_y(math.pi) @ R0 if back else R0


def sample_pose(model: HandModel, rng, target_depth=(0.5, 0.7), gesture: str | None = None,
                V=None) -> np.ndarray:
    """A plausible random pose theta (D,) within the joint limits (module docstring, 2).

    The translation puts the posed control mesh's centroid ~ target_depth in front of the
    camera. V: the subject's rest mesh (default the model's V(beta = default)).
    """
    rng = np.random.default_rng(rng)
    names = {n: i for i, n in enumerate(model.dof_names)}
    theta = np.zeros(model.n_dofs)
    g = gesture if gesture is not None else _GESTURES[rng.choice(len(_GESTURES), p=_GESTURE_P)]
    u = rng.random
    if g == "open":
        curl = u(5) * 0.12; spread = 0.4 + 0.6 * u()
    elif g == "relaxed":
        base = 0.15 + 0.3 * u()
        curl = np.clip(base + np.array([0.0, 0.0, 0.05, 0.1, 0.15]) + 0.08 * rng.standard_normal(5), 0, 1)
        spread = 0.4 * u()
    elif g == "fist":
        curl = 0.8 + 0.2 * u(5); spread = 0.1 * u()
    elif g == "point":
        curl = 0.8 + 0.2 * u(5); curl[1] = 0.1 * u(); curl[0] = 0.3 + 0.6 * u(); spread = 0.2 * u()
    elif g == "peace":
        curl = 0.8 + 0.2 * u(5); curl[1:3] = 0.1 * u(2); curl[0] = 0.5 + 0.5 * u(); spread = 0.6 + 0.4 * u()
    elif g == "pinch":
        curl = 0.2 + 0.3 * u(5); curl[0] = 0.4 + 0.3 * u(); curl[1] = 0.45 + 0.25 * u(); spread = 0.3 * u()
    elif g == "thumbs-up":
        curl = 0.85 + 0.15 * u(5); curl[0] = 0.05 * u(); spread = 0.1 * u()
    elif g == "random":
        common = u()
        curl = np.clip(0.6 * common + 0.4 * u(5), 0, 1); spread = u()
    else:
        raise HandStudioError(f"unknown gesture {g!r} (known: {', '.join(_GESTURES)})")
    curl = np.asarray(curl, float)
    deg = math.radians
    fan = {"index": -15.0, "middle": -3.0, "ring": 8.0, "pinky": 18.0}
    for k, f in enumerate(FINGERS[1:], start=1):
        c = curl[k]
        jit = lambda sd: deg(sd) * rng.standard_normal()  # noqa: E731
        hyper = -deg(12.0) * (1 - c) * u() if c < 0.15 else 0.0
        theta[names[f"{f}-mcp-flex"]] = c * deg(70 + 20 * u()) + hyper + jit(5)
        pip = c * deg(85 + 15 * u()) + jit(4)
        theta[names[f"{f}-pip-flex"]] = pip
        theta[names[f"{f}-dip-flex"]] = 0.7 * pip + jit(5)
        theta[names[f"{f}-mcp-abd"]] = deg(fan[f]) * spread * (1 - 0.8 * c) + jit(3)
    ct = curl[0]
    theta[names["thumb-cmc-abd"]] = -deg(10 + 45 * u()) * (1 - 0.6 * ct) - deg(5) * spread
    theta[names["thumb-cmc-flex"]] = ct * deg(40) + deg(5) * rng.standard_normal()
    theta[names["thumb-mcp-abd"]] = deg(3) * rng.standard_normal()
    theta[names["thumb-mcp-flex"]] = ct * deg(45) + deg(4) * rng.standard_normal()
    theta[names["thumb-ip-flex"]] = ct * deg(60) + deg(8) * rng.standard_normal() - deg(8) * (1 - ct) * u()
    theta[names["wrist-dev"]] = deg(7) * np.clip(rng.standard_normal(), -2.5, 2.5)
    theta[names["wrist-flex"]] = deg(15) * np.clip(rng.standard_normal(), -2.0, 2.0)
    # joint limits (strictly inside)
    lo, hi = model.theta_min[N_GLOBAL:], model.theta_max[N_GLOBAL:]
    span = hi - lo
    theta[N_GLOBAL:] = np.clip(theta[N_GLOBAL:], lo + 1e-6 * span, hi - 1e-6 * span)
    # global rotation around the camera-facing orientation
    back = u() < 0.3
    R = (_rot_z(deg(90 * u() - 45)) @ _rot_x(deg(15) * np.clip(rng.standard_normal(), -2.0, 2.0))
         @ _rot_y(deg(25) * np.clip(rng.standard_normal(), -2.0, 2.0)) @ facing_rotation(back))
    theta[0:3] = _rotvec(R)
    target = np.array([0.03 * rng.standard_normal(), 0.03 * rng.standard_normal(),
                       target_depth[0] + (target_depth[1] - target_depth[0]) * u()])
    P = pose_vertices(model, theta, V=V)
    theta[3:6] = target - P.mean(axis=0)      # skin weights sum to 1: t moves every vertex
    return theta


# ---------------------------------------------------------------------------------------
# observations
# ---------------------------------------------------------------------------------------
def sample_3d(model: HandModel, theta, n: int, rng) -> dict:
    """Dataset (i): n area-uniform points over the whole posed limit surface.

    Returns {"points" (n, 3), "normals" (n, 3) outward unit, "face" (n,) int64,
    "bary" (n, 2)}; points are exactly S(u; P(theta)) at u = (face, bary).
    """
    P = pose_vertices(model, theta)
    surf = surface_for(model)
    face, bary = surf.sample(P, int(n), np.random.default_rng(rng), level=LIMIT_LEVEL)
    ev = surf.evaluate(face, bary, P)
    return {"points": ev.points, "normals": ev.normals, "face": face.astype(np.int64), "bary": bary}


@dataclass(frozen=True, eq=False)
class DepthRender:
    """What the virtual depth camera sees (module docstring, 3).

    depth   : (H, W) float64 metres, 0 = no reading (the hand, plus the wall when noisy)
    points  : (N, 3) the observed points (noise-free: exactly S(u)), camera frame
    normals : (N, 3) unit, towards the camera (the surface normal at u)
    pixels  : (N, 2) int32 (u, v) = (column, row) of each point
    face    : (N,) int64 GT surface coordinate (-1 for a flying pixel off the hand)
    bary    : (N, 2)
    outlier : (N,) bool  flying pixels (their depth is a foreground/background mix)
    """

    depth: np.ndarray
    points: np.ndarray
    normals: np.ndarray
    pixels: np.ndarray
    face: np.ndarray
    bary: np.ndarray
    outlier: np.ndarray


def _onto_rays(surf, P, face, bary, ray, iterations: int = 4, tol: float = 1e-13):
    """Move surface coordinates so that S(u) lies on the pixel rays (x/z, y/z) = ray (Q, 2).

    Gauss-Newton on the 2-D residual r(u) = (X/Z, Y/Z) - ray with dr/du = dr/dS dS/du
    (2 x 2), walking across triangle edges (LoopSurface.walk); a step is kept only where it
    reduces |r|, and only points with |r| > tol keep iterating. Starting from the z-buffer's
    u (off by the flat fine triangle's deviation from the limit surface, <~ 0.5 mm), it
    converges to ~1e-12 in 2-3 steps. -> (face, bary, SurfacePoints at them)
    """
    ev = surf.evaluate(face, bary, P)
    face, bary = face.copy(), bary.copy()
    pts, dS, nrm = ev.points.copy(), ev.dS_du.copy(), ev.normals.copy()
    r = pts[:, :2] / pts[:, 2:3] - ray
    act = np.flatnonzero(np.abs(r).max(axis=1) > tol)
    for _ in range(iterations):
        if len(act) == 0:
            break
        X, ra = pts[act], r[act]
        iz = 1.0 / X[:, 2]
        dr = np.zeros((len(act), 2, 3))                       # dr/dS (Q, 2, 3)
        dr[:, 0, 0] = iz
        dr[:, 1, 1] = iz
        dr[:, 0, 2] = -X[:, 0] * iz * iz
        dr[:, 1, 2] = -X[:, 1] * iz * iz
        J = np.einsum("qij,qjk->qik", dr, dS[act])            # (Q, 2, 2)
        det = J[:, 0, 0] * J[:, 1, 1] - J[:, 0, 1] * J[:, 1, 0]
        ok = np.abs(det) > 1e-300
        inv_det = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
        step = np.empty_like(ra)
        step[:, 0] = -(J[:, 1, 1] * ra[:, 0] - J[:, 0, 1] * ra[:, 1]) * inv_det
        step[:, 1] = -(-J[:, 1, 0] * ra[:, 0] + J[:, 0, 0] * ra[:, 1]) * inv_det
        step = np.clip(step, -0.25, 0.25)                    # stay near the pixel's patch
        f2, b2 = surf.walk(face[act], bary[act], step)
        ev2 = surf.evaluate(f2, b2, P)
        r2 = ev2.points[:, :2] / ev2.points[:, 2:3] - ray[act]
        better = ok & (np.sum(r2 * r2, 1) < np.sum(ra * ra, 1))
        g = act[better]
        face[g], bary[g] = f2[better], b2[better]
        pts[g], dS[g], nrm[g] = ev2.points[better], ev2.dS_du[better], ev2.normals[better]
        r[g] = r2[better]
        act = g[np.abs(r[g]).max(axis=1) > tol]
    return face, bary, type(ev)(pts, dS, nrm)


def sensor_noise(depth: np.ndarray, seen: np.ndarray, z_far: float, camera: Camera,
                 noise_mm: float, rng) -> tuple:
    """The depth camera's noise model (module docstring, 3) applied to a clean depth image.

    depth (H, W) metres on the pixels `seen` (H, W) bool (elsewhere ignored); z_far: the
    farthest seen depth (the wall is drawn 0.3-0.6 m behind it). A tilted wall fills every
    other pixel, every pixel gets N(0, (noise_mm (z / 1 m)^2)^2) along its ray, and pixels at
    a depth discontinuity (a 4-neighbour more than FLYING_JUMP_M away) become, with
    probability FLYING_PROB, flying pixels mixing their depth with that neighbour's.
    Returns (noisy depth (H, W), flying (H, W) bool)."""
    z_wall = z_far + 0.3 + 0.3 * rng.random()
    tilt = 0.05 * rng.standard_normal(2)
    ray = camera.rays()
    # a plane through (0, 0, z_wall) tilted by `tilt`: z = z_wall / (1 - tilt . (xn, yn))
    wall = z_wall / np.clip(1.0 - ray[..., 0] * tilt[0] - ray[..., 1] * tilt[1], 0.5, 2.0)
    z = np.where(seen, depth, wall)
    sigma = noise_mm * 1e-3 * z ** 2
    z = z + sigma * rng.standard_normal(z.shape)
    # flying pixels at discontinuities: mix with the farthest-off 4-neighbour
    zp = np.pad(z, 1, mode="edge")
    nb = np.stack([zp[:-2, 1:-1], zp[2:, 1:-1], zp[1:-1, :-2], zp[1:-1, 2:]])
    diff = nb - z[None]
    k = np.argmax(np.abs(diff), axis=0)
    jump = np.take_along_axis(diff, k[None], 0)[0]
    fly = (np.abs(jump) > FLYING_JUMP_M) & (rng.random(z.shape) < FLYING_PROB)
    a = 0.1 + 0.8 * rng.random(z.shape)
    return np.where(fly, z + (1 - a) * jump, z), fly


def render_depth(model: HandModel, theta, camera: Camera, noise_mm: float = 0.0, rng=None,
                 level: int = LIMIT_LEVEL) -> DepthRender:
    """Dataset (ii): the posed limit surface z-buffered in `camera` (module docstring, 3)."""
    rng = np.random.default_rng(rng)
    P = pose_vertices(model, theta)
    surf = surface_for(model)
    A, Ff, _, _ = surf.limit_mesh_operator(level)
    X = np.asarray(A @ P)
    uv = camera.project(X)
    zb, fb, bb = zbuffer(uv, X[:, 2], Ff, camera.width, camera.height, cull=True)
    vv, uu = np.nonzero(fb >= 0)
    f = fb[vv, uu]
    b = bb[vv, uu]
    C = surf.fine_corners(level)[f]            # (n, 3, 2) domain bary of the fine corners
    dom = ((1.0 - b[:, 0] - b[:, 1])[:, None] * C[:, 0] + b[:, 0, None] * C[:, 1]
           + b[:, 1, None] * C[:, 2])
    face = f // (4 ** level)
    face, dom, ev = _onto_rays(surf, P, face, dom, camera.rays()[vv, uu])
    pts, nrm = ev.points, ev.normals
    flip = np.einsum("ij,ij->i", nrm, pts) > 0
    nrm = np.where(flip[:, None], -nrm, nrm)
    depth = np.zeros(camera.shape)
    depth[vv, uu] = pts[:, 2]
    outlier = np.zeros(len(pts), bool)
    pixels = np.stack([uu, vv], axis=1).astype(np.int32)
    face = face.astype(np.int64)
    if noise_mm > 0 and len(pts):
        hand = np.zeros(camera.shape, bool)
        hand[vv, uu] = True
        z, fly = sensor_noise(depth, hand, float(pts[:, 2].max()), camera, noise_mm, rng)
        depth = z
        # the observed points: hand pixels along their rays at the noisy depth, and the
        # flying pixels on the background side of the silhouette (off the hand)
        scale = z[vv, uu] / pts[:, 2]
        pts = pts * scale[:, None]
        outlier = fly[vv, uu]
        extra_v, extra_u = np.nonzero(fly & ~hand)
        if len(extra_v):
            zx = z[extra_v, extra_u]
            px = camera.back_project_pixels(extra_u, extra_v, zx)
            nx = -px / np.linalg.norm(px, axis=1, keepdims=True)
            pts = np.concatenate([pts, px])
            nrm = np.concatenate([nrm, nx])
            pixels = np.concatenate([pixels, np.stack([extra_u, extra_v], 1).astype(np.int32)])
            face = np.concatenate([face, np.full(len(extra_v), -1, np.int64)])
            dom = np.concatenate([dom, np.zeros((len(extra_v), 2))])
            outlier = np.concatenate([outlier, np.ones(len(extra_v), bool)])
    return DepthRender(depth=depth, points=pts, normals=nrm, pixels=pixels, face=face,
                       bary=dom, outlier=outlier)


# ---------------------------------------------------------------------------------------
# files
# ---------------------------------------------------------------------------------------
FORMAT = "handstudio-synthetic"
VERSION = 1
DATASET_META = "synth.json"
RECORDING_DIR = "recording"
TRUTH_DIR = "truth"
TRUE_MODEL = "true_model.npz"


# the deterministic, atomic .npz writer every HandStudio file uses
write_npz_deterministic = write_npz_atomic


def _write_json(path, obj) -> None:
    atomic_write_bytes(Path(path), (json.dumps(obj, indent=2, sort_keys=True) + "\n").encode())



def subject_name(s: int) -> str:
    return f"subject-{s:03d}"


def _subject_rng(seed: int, s: int):
    return np.random.default_rng([int(seed), int(s)])


def _frame_rng(seed: int, s: int, f: int):
    return np.random.default_rng([int(seed), int(s), 1 + int(f)])


def make_subject(template: HandModel, seed: int, s: int, group: str) -> tuple[ShapeParams, HandModel]:
    """Subject s of a seed: its ShapeParams and true K = 1 model (deterministic)."""
    params = sample_shape(group, _subject_rng(seed, s))
    return params, subject_model(template, params, subject_name(s))


def make_frame(model: HandModel, kind: str, seed: int, s: int, f: int, camera: Camera,
               noise_mm: float = 0.0, n_points: int | None = None,
               gesture: str | None = None) -> dict:
    """Frame f of subject s: {"theta", "points", "normals", "face", "bary"} and for 2.5D also
    "pixels", "outlier", "depth" (H, W). Deterministic in (seed, s, f). gesture: one of
    engine.data.gestures.GESTURES (its pose and held objects, the depth image showing them;
    the frame then also has "gesture", "objects" (n, 12) and for 2.5D "label" (H, W) uint8),
    or None (sample_pose's random gestures)."""
    rng = _frame_rng(seed, s, f)
    extra = {}
    if gesture is None:
        theta = sample_pose(model, rng)
    else:
        from handstudio.engine.data.gestures import gesture_pose

        theta, objects = gesture_pose(model, gesture, rng)
        extra = {"gesture": np.array(gesture, dtype="U16"),
                 "objects": np.array([o.to_array() for o in objects]).reshape(-1, 12)}
    if kind == "3d":
        out = sample_3d(model, theta, n_points or 1500, rng)
        if noise_mm > 0:     # isotropic 3D Gaussian noise (the paper's noise experiment)
            out["points"] = out["points"] + noise_mm * 1e-3 * rng.standard_normal(out["points"].shape)
        out["theta"] = theta
        out.update(extra)
        return out
    if kind != "2.5d":
        raise HandStudioError(f"synthetic kind must be '3d' or '2.5d', got {kind!r}")
    if gesture is None:
        r = render_depth(model, theta, camera, noise_mm, rng)
    else:
        from handstudio.engine.data.gestures import render_gesture

        r = render_gesture(model, theta, camera, objects, noise_mm, rng)
        extra["label"] = r.label
    if len(r.points) == 0:
        raise HandStudioError(f"synthetic subject {s} frame {f}: the hand is not in view")
    keep = np.arange(len(r.points))
    if n_points and n_points < len(keep):
        keep = np.sort(rng.choice(len(keep), size=int(n_points), replace=False))
    return {"theta": theta, "points": r.points[keep], "normals": r.normals[keep],
            "face": r.face[keep], "bary": r.bary[keep], "pixels": r.pixels[keep],
            "outlier": r.outlier[keep], "depth": r.depth, **extra}


MAX_SYNTH_POINTS = 1_000_000      # points per synthetic frame
MAX_SYNTH_FRAMES = 1_000_000      # subjects x frames of one synthetic dataset


def generate_dataset(out, n_subjects: int, n_frames: int, kind: str = "3d", noise_mm: float = 0.0,
                     seed: int = 0, n_points: int | None = None, camera="kinect2", groups=None,
                     write_true_models: bool = False, depth_format: str = "npy",
                     template: HandModel | None = None, progress=None, cancel=None,
                     gestures=None) -> dict:
    """Write a synthetic dataset to folder `out` (layout: docs/synthetic-data.md).

    kind "3d" (dataset i) or "2.5d" (dataset ii); noise_mm: 2.5D depth noise std at 1 m
    (plus flying pixels), 3D isotropic Gaussian std; n_points: points per frame (3D default
    1500; 2.5D default every visible pixel); camera: a Camera or preset name; groups: a
    {group: weight} mix, a "woman:17,man:31" string or a list of n_subjects group names
    (default the paper's mix); depth_format "npy" (float mm, exact) or "png" (16-bit mm);
    gestures: a labelled gesture set (engine.data.gestures.GESTURES, a list or a
    "fist,grip" / "all" string): frame f of every subject is gestures[f % len(gestures)]
    (default None: sample_pose's random gestures).
    progress(step, total, info) is called after every frame; cancel (.cancelled or callable)
    stops between frames (the folder then holds the finished subjects, and the summary says
    "cancelled": true). Returns the summary dict that is also written to out/synth.json.
    """

    if kind not in ("3d", "2.5d"):
        raise HandStudioError(f"synthetic kind must be '3d' or '2.5d', got {kind!r}")
    if n_subjects < 1 or n_frames < 1:
        raise HandStudioError(f"need at least one subject and one frame, got {n_subjects} x {n_frames}")
    if not (noise_mm >= 0 and math.isfinite(noise_mm)):
        raise HandStudioError(f"noise must be a finite number >= 0 mm, got {noise_mm}")
    if n_points is not None and not 1 <= n_points <= MAX_SYNTH_POINTS:
        raise HandStudioError(f"points per frame must be 1..{MAX_SYNTH_POINTS}, got {n_points}")
    if n_subjects > MAX_SYNTH_FRAMES or n_frames > MAX_SYNTH_FRAMES \
            or n_subjects * n_frames > MAX_SYNTH_FRAMES:
        raise HandStudioError(f"{n_subjects} subjects x {n_frames} frames: at most "
                              f"{MAX_SYNTH_FRAMES} frames are written")
    if depth_format not in ("npy", "png"):
        raise HandStudioError(f"depth format must be 'npy' or 'png', got {depth_format!r}")
    cam = camera if isinstance(camera, Camera) else camera_preset(camera)
    gesture_list = parse_gestures(gestures)
    template = template or load_template("right")
    if isinstance(groups, (list, tuple)):
        assign = [str(g) for g in groups]
        if len(assign) != n_subjects or any(g not in GROUPS for g in assign):
            raise HandStudioError(f"groups: need {n_subjects} names from {', '.join(GROUPS)}")
        mix = {g: assign.count(g) for g in GROUPS if g in assign}
    else:
        mix = parse_groups(groups) if not isinstance(groups, dict) else dict(groups)
        assign = group_assignment(n_subjects, mix)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    summary = {
        "format": FORMAT, "version": VERSION, "kind": kind, "subjects": int(n_subjects),
        "frames": int(n_frames), "noise_mm": float(noise_mm), "seed": int(seed),
        "points": None if n_points is None else int(n_points),
        "camera": cam.to_dict() if kind == "2.5d" else None,
        "depth_format": depth_format if kind == "2.5d" else None,
        "group_mix": {k: float(v) for k, v in mix.items()},
        "groups": {subject_name(s): g for s, g in enumerate(assign)},
        "shape_names": list(SHAPE_NAMES), "dof_names": list(template.dof_names),
        "limit_level": LIMIT_LEVEL, "side": "right", "cancelled": False,
        "generator": "handstudio synth (engine.data.synth.generate_dataset)",
    }
    if gesture_list is not None:
        summary["gestures"] = list(gesture_list)
        summary["frame_gestures"] = [gesture_list[f % len(gesture_list)] for f in range(n_frames)]
    total = n_subjects * n_frames
    step = 0
    t_start = time.perf_counter()
    for s, group in enumerate(assign):
        if is_cancelled(cancel):
            summary["cancelled"] = True
            break
        params, model = make_subject(template, seed, s, group)
        sdir = out / subject_name(s)
        rdir, tdir = sdir / RECORDING_DIR, sdir / TRUTH_DIR
        rdir.mkdir(parents=True, exist_ok=True)
        tdir.mkdir(parents=True, exist_ok=True)
        write_subject_meta(sdir, group, synthetic={
            "shape": params.to_dict(), "shape_vector": [float(x) for x in params.vector()],
            "shape_names": list(SHAPE_NAMES), "seed": int(seed), "index": s,
            "true_model": TRUE_MODEL if write_true_models else None})
        write_npz_deterministic(tdir / "shape.npz", {
            "rest_vertices": model.V[0], "rest_joints": model.L[0],
            "shape_vector": params.vector(), "shape_names": np.array(SHAPE_NAMES, dtype="U32"),
            "group": np.array(group, dtype="U16")})
        if write_true_models:
            save_model(model, sdir / TRUE_MODEL)
        names = []
        for f in range(n_frames):
            if is_cancelled(cancel):
                summary["cancelled"] = True
                break
            fr = make_frame(model, kind, seed, s, f, cam, noise_mm, n_points,
                            None if gesture_list is None else gesture_list[f % len(gesture_list)])
            name = f"{f:06d}.npy" if (kind == "3d" or depth_format == "npy") else f"{f:06d}.png"
            if kind == "3d":
                save_points(rdir / name, fr["points"], fr["normals"])
            else:
                save_depth_image(rdir / name, fr["depth"], cam.depth_unit_m)   # .png / .npy
            names.append(name)
            truth = {k: v for k, v in fr.items() if k != "depth"}
            write_npz_deterministic(tdir / f"{f:06d}.npz", truth)
            step += 1
            if progress is not None:
                progress(step, total, f"{subject_name(s)} frame {f + 1}/{n_frames}")
        if names:
            write_recording_meta(rdir, "points" if kind == "3d" else "depth",
                                 cam if kind == "2.5d" else None, 30.0, "right", group,
                                 frames=names, extra={"synthetic": True})
        if summary["cancelled"]:
            break
    summary["seconds"] = round(time.perf_counter() - t_start, 3)
    meta = dict(summary)
    meta.pop("seconds")            # keep synth.json byte-identical across runs
    _write_json(out / DATASET_META, meta)
    return summary


def parse_gestures(gestures) -> tuple | None:
    """A gesture set: None, "all", "fist,grip" or a list of names of
    engine.data.gestures.GESTURES -> a tuple of names (None: no gesture set)."""
    from handstudio.engine.data.gestures import GESTURES

    if gestures is None:
        return None
    if isinstance(gestures, str):
        names = list(GESTURES) if gestures.strip() == "all" else [
            g.strip() for g in gestures.split(",") if g.strip()]
    else:
        names = [str(g) for g in gestures]
    bad = [g for g in names if g not in GESTURES]
    if bad or not names:
        raise HandStudioError(f"gestures: unknown {', '.join(bad) or 'none given'} (known: "
                              f"{', '.join(GESTURES)}, or all)")
    return tuple(names)


def load_truth_frame(path) -> dict:
    """Read one ground-truth frame file (truth/NNNNNN.npz) -> dict of arrays."""
    path = Path(path)

    return guard.load_npz(path, guard.TRUTH_LIMITS, "ground-truth file")


# ---------------------------------------------------------------------------------------
# a moving synthetic hand as a live source
# ---------------------------------------------------------------------------------------
def _smoothstep(x: float) -> float:
    x = min(max(x, 0.0), 1.0)
    return x * x * (3.0 - 2.0 * x)


def interpolate_pose(theta_a: np.ndarray, theta_b: np.ndarray, t: float) -> np.ndarray:
    """Pose between two poses at t in [0, 1]: joint angles and translation linearly, the
    global rotation along the shortest arc (slerp). -> (D,)"""
    out = (1.0 - t) * theta_a + t * theta_b
    rots = Rotation.from_rotvec(np.stack([theta_a[:3], theta_b[:3]]))
    out[:3] = Slerp([0.0, 1.0], rots)([t]).as_rotvec()[0]
    return out


def _import_threaded_source():
    from handstudio.engine.data.sources import Sample, ThreadedSource
    return Sample, ThreadedSource


_Sample, _ThreadedSource = _import_threaded_source()


class SyntheticLiveSource(_ThreadedSource):
    """A moving synthetic hand seen by a virtual depth camera, as a live FrameSource.

    Every frame is rendered like dataset (ii) (`render_depth`) and goes through the same
    depth -> Frame processing as a real sensor (ThreadedSource._process with `options`), so
    the app and the fitting treat it like a Kinect. The hand moves smoothly (smoothstep in
    time, slerp of the global rotation) between random key poses from `sample_pose`, one
    every `key_seconds`.

    group, seed  : the subject (subject 0 of `seed` in that group) and the motion
    camera       : Camera or preset name (default "kinect2")
    frame_rate   : frames per second (the thread sleeps between frames); 0 = as fast as possible
    noise_mm     : Kinect-like noise (render_depth)
    n_frames     : stop after this many frames (None = endless); then `finished` is True
    loop_keys    : None (default: new key poses forever), or N: the motion repeats after N
                   key poses (N * key_seconds seconds), seamlessly, so a sequence of that
                   many frames loops without a jump (engine.data.sources.SequenceSource)
    params       : a ShapeParams to use instead of drawing one
    The pose and shape behind the latest frame: `truth()` -> (theta (D,), ShapeParams).
    """

    def __init__(self, group: str = "man", seed: int = 0, camera="kinect2", frame_rate: float = 30.0,
                 noise_mm: float = 0.0, key_seconds: float = 1.5, n_frames: int | None = None,
                 options=None, params: ShapeParams | None = None, template: HandModel | None = None,
                 loop_keys: int | None = None):
        super().__init__(f"synthetic {group}", options)
        if loop_keys is not None and int(loop_keys) < 2:
            raise HandStudioError(f"loop_keys must be at least 2, got {loop_keys}")
        self.loop_keys = None if loop_keys is None else int(loop_keys)
        self.camera = camera if isinstance(camera, Camera) else camera_preset(camera)
        self.frame_rate, self.noise_mm = float(frame_rate), float(noise_mm)
        self.key_seconds, self.n_frames, self.seed = float(key_seconds), n_frames, int(seed)
        if template is None:
            template = load_template("right")
        self.params = params or sample_shape(group, _subject_rng(seed, 0))
        self.model = subject_model(template, self.params, "live")
        self._theta = None

    def truth(self):
        """(theta (D,), ShapeParams) behind the latest frame (theta None before the first)."""
        with self._lock:
            return (None if self._theta is None else self._theta.copy()), self.params

    def _key(self, k: int) -> np.ndarray:
        if self.loop_keys is not None:
            k %= self.loop_keys
        return sample_pose(self.model, np.random.default_rng([self.seed, 999_983, k]))

    @property
    def loop_frames(self) -> int | None:
        """Frames in one period of the motion (loop_keys set and frame_rate > 0), else None."""
        if self.loop_keys is None or not self.frame_rate > 0:
            return None
        return int(round(self.loop_keys * self.key_seconds * self.frame_rate))

    def _open(self):
        self._i = 0
        self._keys = {0: self._key(0), 1: self._key(1)}
        self._t0 = time.monotonic()

    def start(self) -> None:
        """Start grabbing; the first call renders one frame on the caller's thread so the
        compiled kernels (numba) are built there, not on the grabbing thread: compiling on
        a background thread while a Qt event loop runs was seen to hang."""
        if not self.is_running and not getattr(self, "_warm", False):
            self._process(render_depth(self.model, self._key(0), self.camera, 0.0,
                                       np.random.default_rng(0)).depth.astype(np.float32),
                          0.0, self.name)
            self._warm = True
        super().start()

    def _grab(self):
        if self.n_frames is not None and self._i >= self.n_frames:
            return None
        dt = 1.0 / self.frame_rate if self.frame_rate > 0 else 0.0
        t = self._i * (dt if dt > 0 else 1.0 / 30.0)
        if dt > 0:
            wait = self._t0 + self._i * dt - time.monotonic()
            if wait > 0 and self._stop.wait(wait):
                return None
        if self._stopping():
            return None
        k = int(t // self.key_seconds)
        for j in (k, k + 1):
            if j not in self._keys:
                self._keys[j] = self._key(j)
        for j in [j for j in self._keys if j < k]:
            del self._keys[j]
        theta = interpolate_pose(self._keys[k], self._keys[k + 1],
                                 _smoothstep(t / self.key_seconds - k))
        r = render_depth(self.model, theta, self.camera, self.noise_mm,
                         np.random.default_rng([self.seed, 7, self._i]))
        self._i += 1
        with self._lock:
            self._theta = theta
        return self._process(r.depth.astype(np.float32), t, self.name)
