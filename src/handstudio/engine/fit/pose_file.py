"""Pose files (`handstudio fit --init POSE_FILE`): the initial pose theta of every frame.

    .json   {"theta": [D numbers]} or {"theta": [[D numbers], ...]} (one per frame), or the
            bare list; radians and metres as the model's DOF table (see
            engine.model.hand_model)
    .npy    a (D,) or (F, D) float array

Read through engine.core.guard (a regular file of at most MAX_POSE_BYTES; JSON depth
bounded, NaN/Infinity refused; the .npy header checked before its data), and checked as a
whole: numbers only, shape (D,) or (F, D) for the model's D, finite. Every problem is a
one-line HandStudioError naming the file.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from handstudio.engine.core import guard
from handstudio.engine.core.errors import HandStudioError

MAX_POSE_BYTES = 16 << 20
MAX_POSE_FRAMES = 100_000


def load_pose_file(path, n_dofs: int) -> np.ndarray:
    """The poses of a pose file: (D,) or (F, D) float64, D = n_dofs."""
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
    return th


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
