"""Shared problem construction for the fitting benchmarks (fit_speed, fit_solvers, tracking).

Import benchmarks._common first (it sets the thread environment before numpy loads).

Data:
- `synthetic_subject`: a synthetic subject (engine.data.synth: hidden nonlinear shape, its true
  K = 1 model) seen by a virtual Kinect v2;
- `synthetic_frame`: one 2.5D frame of it (engine.data.synth.render_depth: the visible limit
  surface z-buffered through the camera's pixels, exact S(u) per pixel, normals towards the
  camera), randomly subsampled to n points;
- `rough_init`: the true pose with every joint angle reset to 0, the global rotation turned
  by `rot_deg` about a random axis and the translation moved by `trans_m` in a random
  direction (the "rough initialisation" of issue 4);
- `real_frames`: the SR305 frames of examples/ (and, with unseen=True, the four held-out
  ones of benchmarks/data/sr305-unseen) through the depth pipeline;
- `smooth_motion`: a smoothly moving hand (synth.interpolate_pose between random key poses
  with smoothstep timing, as SyntheticLiveSource does).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from handstudio.engine.data import synth
from handstudio.engine.data.camera import camera_preset
from handstudio.engine.data.frame import Frame
from handstudio.engine.model.hand_model import N_GLOBAL
from handstudio.engine.model.kinematics import pose_vertices, posed_joints

REPO = Path(__file__).resolve().parents[1]
REAL_DIR = REPO / "examples" / "sr305-right-open-hand"
UNSEEN_DIR = REPO / "benchmarks" / "data" / "sr305-unseen"      # held out: never for tuning


def synthetic_subject(seed: int = 0, group: str = "man"):
    """(template, subject's true model, ShapeParams) for subject 0 of `seed`."""
    from handstudio.engine.model.template import load_template

    tpl = load_template("right")
    params, true_model = synth.make_subject(tpl, seed, 0, group)
    return tpl, true_model, params


def frame_from_render(r, camera, n_points: int | None, rng, source: str = "synthetic") -> Frame:
    """engine.data.frame.Frame of a synth.DepthRender, subsampled to n_points (random)."""
    keep = np.arange(len(r.points))
    if n_points and n_points < len(keep):
        keep = np.sort(rng.choice(len(keep), size=int(n_points), replace=False))
    return Frame(points=r.points[keep], normals=r.normals[keep], camera=camera,
                 pixels=r.pixels[keep], source=source)


def synthetic_frame(true_model, theta, n_points: int = 1000, seed: int = 0, camera=None,
                    noise_mm: float = 0.0) -> Frame:
    """A 2.5D synthetic frame of `true_model` posed at theta (Kinect v2 by default)."""
    cam = camera or camera_preset("kinect2")
    rng = np.random.default_rng(seed)
    r = synth.render_depth(true_model, theta, cam, noise_mm, rng)
    if noise_mm > 0:  # keep the hand's pixels (and its flying pixels), drop the wall
        on = r.face >= 0
        r = synth.DepthRender(r.depth, r.points[on], r.normals[on], r.pixels[on], r.face[on],
                              r.bary[on], r.outlier[on])
    return frame_from_render(r, cam, n_points, rng, source=f"synthetic 2.5D ({len(r.points)} visible)")


def true_pose(true_model, seed: int, gesture: str | None = None) -> np.ndarray:
    return synth.sample_pose(true_model, np.random.default_rng(seed), gesture=gesture)


def _centroid(model, theta):
    return pose_vertices(model, theta).mean(axis=0)


def _with_rotation(model, theta, R, keep):
    """theta with global rotation R (3, 3), translation set so the posed centroid is `keep`."""
    th = np.array(theta, float)
    th[:3] = Rotation.from_matrix(R).as_rotvec()
    th[3:6] += keep - _centroid(model, th)      # the translation moves every vertex
    return th


def fold_wrist(model, theta) -> np.ndarray:
    """The same hand with the wrist DOFs at 0 and the global rotation/translation taking
    their place (they act on the same root bone; the fitter holds the wrist fixed)."""
    names = list(model.dof_names)
    wr = [names.index(n) for n in ("wrist-dev", "wrist-flex") if n in names]
    th = np.array(theta, float)
    A = pose_vertices(model, th)
    th0 = th.copy()
    th0[wr] = 0.0
    B = pose_vertices(model, th0)
    a, b = A.mean(0), B.mean(0)
    U, _, Vt = np.linalg.svd((A - a).T @ (B - b))
    R = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt        # A - a = R (B - b)
    return _with_rotation(model, th0, R @ Rotation.from_rotvec(th0[:3]).as_matrix(), a)


def rough_init(model, theta, rot_deg: float = 10.0, trans_m: float = 0.015, seed: int = 0,
               reset_joints: bool = True) -> np.ndarray:
    """The true pose made rough: the wrist folded into the global rotation (fold_wrist),
    every other joint angle set to 0 (the palm stays), then the hand turned by rot_deg about
    a random axis through its centroid and the hand moved by trans_m in a random
    direction. `model` is the model that will be fitted."""
    rng = np.random.default_rng(seed)
    th = fold_wrist(model, theta)
    if reset_joints:
        th[N_GLOBAL:] = 0.0                      # the palm (root bone) stays where it was
    c = _centroid(model, th)
    ax = rng.standard_normal(3)
    ax /= np.linalg.norm(ax)
    dR = Rotation.from_rotvec(np.deg2rad(rot_deg) * ax).as_matrix()
    th = _with_rotation(model, th, dR @ Rotation.from_rotvec(th[:3]).as_matrix(), c)
    d = rng.standard_normal(3)
    th[3:6] += trans_m * d / np.linalg.norm(d)
    return th


def joint_error_mm(model, theta, beta, true_model, true_theta) -> float:
    """Mean distance (mm) between the fitted and the true posed joints (same skeleton
    topology; includes the shape difference when model is not the true one)."""
    J = posed_joints(model, theta, beta)
    Jt = posed_joints(true_model, true_theta)
    return float(1e3 * np.mean(np.linalg.norm(J - Jt, axis=1)))


def real_frames(max_points: int = 1000, unseen: bool = False):
    """The SR305 example frames (16-bit PNGs) through the depth pipeline, auto segmentation;
    with unseen, the held-out frames too (all in frame-number order)."""
    from handstudio.engine.data.depth import DepthOptions
    from handstudio.engine.data.inputs import load_frames

    pngs = list(REAL_DIR.glob("*.png")) + (list(UNSEEN_DIR.glob("*.png")) if unseen else [])
    pngs = sorted(pngs, key=lambda p: int(p.stem))
    return load_frames(pngs, camera_preset("sr305"), DepthOptions(max_points=max_points))


def smooth_motion(true_model, n_frames: int, seed: int = 0, fps: float = 30.0,
                  key_seconds: float = 1.5) -> list:
    """Poses (n_frames, D) of a smoothly moving hand at `fps`: smoothstep between random key
    poses one every key_seconds, global rotation by slerp (engine.data.synth)."""
    keys = {}

    def key(k):
        if k not in keys:
            keys[k] = synth.sample_pose(true_model, np.random.default_rng([seed, 999_983, k]))
        return keys[k]

    out = []
    for i in range(n_frames):
        t = i / fps
        k = int(t // key_seconds)
        x = t / key_seconds - k
        s = x * x * (3.0 - 2.0 * x)
        out.append(synth.interpolate_pose(key(k), key(k + 1), s))
    return out


def perturbed_init(model, theta, joint_deg: float = 10.0, rot_deg: float = 10.0,
                   trans_m: float = 0.015, seed: int = 0) -> np.ndarray:
    """A hand-set pose that roughly matches: rough_init without the joint reset, each joint
    angle off by N(0, joint_deg) instead (clipped to the joint limits)."""
    rng = np.random.default_rng([seed, 7])
    th = rough_init(model, theta, rot_deg, trans_m, seed, reset_joints=False)
    th[N_GLOBAL:] += np.deg2rad(joint_deg) * rng.standard_normal(len(th) - N_GLOBAL)
    th[N_GLOBAL:] = np.clip(th[N_GLOBAL:], model.theta_min[N_GLOBAL:], model.theta_max[N_GLOBAL:])
    names = list(model.dof_names)
    for n in ("wrist-dev", "wrist-flex"):   # folded into the global pose: keep at 0
        if n in names:
            th[names.index(n)] = 0.0
    return th
