"""Pose files (`handstudio fit --init POSE_FILE`): the initial pose theta of every frame.

    .json   {"theta": [D numbers]} or {"theta": [[D numbers], ...]} (one per frame), or the
            bare list; radians and metres as the model's DOF table (see
            engine.model.hand_model)
    .npy    a (D,) or (F, D) float array

Read through engine.core.guard (a regular file of at most MAX_POSE_BYTES; JSON depth
bounded, NaN/Infinity refused; the .npy header checked before its data), and checked as a
whole: numbers only, shape (D,) or (F, D) for the model's D, finite, every angle (the
global rotation vector, theta[0:3], and the joint angles, theta[6:]) within +-MAX_ANGLE_RAD
and the translation (theta[3:6]) within +-MAX_TRANSLATION_M (1e300 or 1e6 rad is no pose;
degrees given as radians show here). Every problem is a one-line HandStudioError naming
the file, the frame and the DOF. clamp_to_limits then brings joint angles beyond the
model's limits (engine.model.joint_limits) to them, and says how many it moved.
Its row of the format table (engine.formats.table): kind "pose".
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from handstudio.engine.core import guard
from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.formats.table import Format, register

MAX_POSE_BYTES = 16 << 20
MAX_POSE_FRAMES = 100_000
MAX_ANGLE_RAD = 2 * np.pi          # an angle beyond a full turn is not a pose's
MAX_TRANSLATION_M = 10.0           # the hand's root this far from the camera: not a pose


def load_pose_file(path, n_dofs: int, names=None) -> np.ndarray:
    """The poses of a pose file: (D,) or (F, D) float64, D = n_dofs (module docstring);
    names: the DOFs' names for the messages (HandModel.dof_names)."""
    path = Path(path)
    if path.suffix.lower() == ".npy":
        shape, dtype = guard.npy_info(path, MAX_POSE_BYTES)
        if dtype.kind not in "fiu":
            raise HandStudioError(f"{path}: not a pose file (a .npy of {dtype}, not numbers)")
        th = guard.read_npy(path, MAX_POSE_BYTES, "pose file")
    else:
        doc = guard.read_json(path, "pose file", MAX_POSE_BYTES, max_depth=3)
        if isinstance(doc, dict):
            if "theta" not in doc:
                raise HandStudioError(f"{path}: not a pose file (no 'theta'; give "
                                      "{\"theta\": [D numbers]} or one list per frame)")
            doc = doc["theta"]
        th = _numbers(doc, path)
    th = np.asarray(th, dtype=np.float64)
    if th.ndim not in (1, 2) or th.size == 0:
        raise HandStudioError(f"{path}: a pose file holds one pose (D numbers) or one per frame "
                              f"(F x D), got shape {th.shape}")
    if th.shape[-1] != n_dofs:
        raise HandStudioError(f"{path}: a pose has {th.shape[-1]} numbers, the model {n_dofs}")
    if th.ndim == 2 and th.shape[0] > MAX_POSE_FRAMES:
        raise HandStudioError(f"{path}: holds {th.shape[0]} poses; at most {MAX_POSE_FRAMES}")
    if not np.all(np.isfinite(th)):
        raise HandStudioError(f"{path}: the poses contain NaN or infinite values")
    _check_range(th, path, names)
    return th


def _check_range(th: np.ndarray, path, names=None) -> None:
    """Angles within +-MAX_ANGLE_RAD, the translation within +-MAX_TRANSLATION_M."""
    rows = th.reshape(-1, th.shape[-1])
    bound = np.full(th.shape[-1], MAX_ANGLE_RAD)
    bound[3:6] = MAX_TRANSLATION_M
    bad = np.abs(rows) > bound
    if bad.any():
        f, k = (int(i) for i in np.argwhere(bad)[0])
        name = names[k] if names is not None and k < len(names) else f"DOF {k}"
        frame = f"frame {f}, " if th.ndim == 2 else ""
        what = (f"{rows[f, k]:.6g} m is no translation of a hand (within +-{MAX_TRANSLATION_M:g} m)"
                if 3 <= k < 6 else
                f"{rows[f, k]:.6g} rad is no angle of a pose (within +-2 pi; degrees given as "
                f"radians?)")
        raise HandStudioError(f"{path}: {frame}{name}: {what}")


def clamp_to_limits(th: np.ndarray, model) -> tuple:
    """(poses with every joint angle brought within the model's limits theta_min..
    theta_max, how many values were moved). The six global DOFs are left as they are."""
    lo = np.asarray(model.theta_min, float)
    hi = np.asarray(model.theta_max, float)
    out = np.array(th, dtype=np.float64)
    joints = out[..., 6:]
    clipped = np.clip(joints, lo[6:], hi[6:])
    moved = int(np.count_nonzero(clipped != joints))
    out[..., 6:] = clipped
    return out, moved


def _numbers(doc, path) -> np.ndarray:
    """A JSON list of numbers or of equal-length lists of numbers as an array."""
    def is_num(x):
        return isinstance(x, (int, float)) and not isinstance(x, bool)

    if not isinstance(doc, list) or not doc:
        raise HandStudioError(f"{path}: 'theta' must be a list of numbers or of lists of numbers, "
                              f"got {type(doc).__name__}")
    if all(is_num(x) for x in doc):
        return np.array(doc, dtype=np.float64)
    if all(isinstance(r, list) and r and all(is_num(x) for x in r) for r in doc):
        if len({len(r) for r in doc}) != 1:
            raise HandStudioError(f"{path}: the poses have different lengths")
        return np.array(doc, dtype=np.float64)
    raise HandStudioError(f"{path}: 'theta' must hold numbers only (one list of D numbers, or "
                          "one such list per frame)")


register(Format("pose", "pose", "Pose file (theta per frame)", (".json", ".npy"),
                read=load_pose_file))
