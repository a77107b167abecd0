"""The parametric hand of docs/method.md section 2 as one frozen dataclass, and its file format.

A `HandModel` holds everything pose-invariant: the control-mesh topology, the skeleton
(hierarchy, fixed joint frames Q_b), the degrees-of-freedom table with joint limits, and
the learned parameters Upsilon = (V_k, L_k, skin weights), eq. (1)-(2).

Array conventions (row-major point lists, metres):
    faces   : (T, 3) int64      control-mesh triangles, counter-clockwise seen from outside
    V       : (K, M, 3) float   basis meshes; V[0] is the mean hand V_1
    L       : (K, B, 3) float   basis skeletons (joint positions); L[0] is L_1
    weights : (M, B) float      skin weights alpha, rows sum to 1
    parents : (B,) int64        parent bone index, -1 for the root (bone 0)
    Q       : (B, 3, 3) float   joint frames: column j is bone axis j in world coordinates

Pose vector theta, (D,) float, D = 6 + number of joint DOFs:
    theta[0:3]  global rotation as a rotation vector (axis * angle, rad)
    theta[3:6]  global translation (m)
    theta[6:]   joint angles (rad), one per row of the DOF table: the rotation of bone
                `dof_bone[i]` about its own axis `dof_axis[i]` (0 = x, 1 = y, 2 = z).
                A bone with several DOFs composes them in table order:
                R~_b = R_{axis_i}(theta_i) R_{axis_j}(theta_j) ... , eq. (4).
    The first six rows of the DOF table describe the global DOFs (dof_bone = -1).

The file format (.npz, numeric arrays only, loaded with allow_pickle=False) is versioned by
`format_version`; strings are stored as fixed-width unicode arrays, metadata as a JSON
string. See docs/project-format.md, "The model file".
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.core.npz import kind_problem, npz_problem, write_npz_atomic

FORMAT_VERSION = 1
N_GLOBAL = 6


@dataclass(frozen=True, eq=False)
class HandModel:
    """Shape basis, skeleton, skinning and joint limits of a hand, eq. (1)-(7)."""

    faces: np.ndarray          # (T, 3) int64
    V: np.ndarray              # (K, M, 3)
    L: np.ndarray              # (K, B, 3)
    weights: np.ndarray        # (M, B)
    bone_names: tuple          # (B,) str
    parents: np.ndarray        # (B,) int64
    Q: np.ndarray              # (B, 3, 3)
    dof_names: tuple           # (D,) str
    dof_bone: np.ndarray       # (D,) int64, -1 for the six global DOFs
    dof_axis: np.ndarray       # (D,) int64
    theta_min: np.ndarray      # (D,) rad (m for translation: -inf)
    theta_max: np.ndarray      # (D,)
    ring_index: np.ndarray     # (R,) int64: concatenated vertex rings C_b, eq. (15)-(16)
    ring_offsets: np.ndarray   # (B + 1,) int64: C_b = ring_index[ring_offsets[b]:ring_offsets[b+1]]
    side: str = "right"
    meta: dict = field(default_factory=dict)

    # ---- derived sizes -------------------------------------------------------------
    @property
    def K(self) -> int:
        return int(self.V.shape[0])

    @property
    def n_vertices(self) -> int:
        return int(self.V.shape[1])

    @property
    def n_bones(self) -> int:
        return int(self.L.shape[1])

    @property
    def n_dofs(self) -> int:
        return int(len(self.dof_names))

    def ring(self, b: int) -> np.ndarray:
        """Vertex indices C_b around bone b's joint, eq. (15)."""
        return self.ring_index[self.ring_offsets[b]:self.ring_offsets[b + 1]]

    def zero_pose(self) -> np.ndarray:
        """theta = 0: identity global transform, every joint at rest. (D,)"""
        return np.zeros(self.n_dofs)

    def default_beta(self) -> np.ndarray:
        """beta = (1, 0, ..., 0): the mean hand V_1, L_1. (K,)"""
        b = np.zeros(self.K)
        b[0] = 1.0
        return b

    def with_basis(self, V: np.ndarray, L: np.ndarray, weights: np.ndarray | None = None,
                   meta: dict | None = None) -> "HandModel":
        """A copy with new Upsilon = (V, L, weights)."""
        return replace(self, V=np.asarray(V, float), L=np.asarray(L, float),
                       weights=self.weights if weights is None else np.asarray(weights, float),
                       meta=dict(self.meta if meta is None else meta))


ARRAY_FIELDS = ("faces", "V", "L", "weights", "parents", "Q", "dof_bone", "dof_axis",
                 "theta_min", "theta_max", "ring_index", "ring_offsets")


def model_arrays(model: HandModel, prefix: str = "") -> dict:
    """The model as plain named arrays (strings as unicode arrays, meta as JSON)."""
    arrays = {prefix + k: np.asarray(getattr(model, k)) for k in ARRAY_FIELDS}
    arrays[prefix + "bone_names"] = np.array(model.bone_names, dtype="U64")
    arrays[prefix + "dof_names"] = np.array(model.dof_names, dtype="U64")
    arrays[prefix + "side"] = np.array(model.side, dtype="U8")
    arrays[prefix + "meta_json"] = np.array(json.dumps(model.meta, sort_keys=True, default=str))
    return arrays


def model_from_arrays(data: dict, where, prefix: str = "") -> HandModel:
    """Inverse of `model_arrays`, validated; HandStudioError names `where` and the problem."""
    missing = [k for k in ARRAY_FIELDS + ("bone_names", "dof_names") if prefix + k not in data]
    if missing:
        raise HandStudioError(f"{where}: model arrays lack {', '.join(missing)}")
    try:
        meta = json.loads(str(data.get(prefix + "meta_json", "{}")))
    except json.JSONDecodeError as exc:
        raise HandStudioError(f"{where}: model metadata is not valid JSON ({exc})") from None
    g = lambda k, t: np.asarray(data[prefix + k]).astype(t)  # noqa: E731
    try:
        model = HandModel(
            faces=g("faces", np.int64), V=g("V", float), L=g("L", float),
            weights=g("weights", float),
            bone_names=tuple(str(s) for s in data[prefix + "bone_names"]),
            parents=g("parents", np.int64), Q=g("Q", float),
            dof_names=tuple(str(s) for s in data[prefix + "dof_names"]),
            dof_bone=g("dof_bone", np.int64), dof_axis=g("dof_axis", np.int64),
            theta_min=g("theta_min", float), theta_max=g("theta_max", float),
            ring_index=g("ring_index", np.int64), ring_offsets=g("ring_offsets", np.int64),
            side=str(data.get(prefix + "side", "right")),
            meta=meta if isinstance(meta, dict) else {})
    except (ValueError, TypeError) as exc:
        raise HandStudioError(f"{where}: model arrays are malformed ({exc})") from None
    validate_model(model, where)
    return model


def save_model(model: HandModel, path) -> None:
    """Write a model file atomically (temp file, fsync, rename)."""
    arrays = model_arrays(model)
    arrays["format_version"] = np.array(FORMAT_VERSION, dtype=np.int64)
    arrays["kind"] = np.array("handstudio-model", dtype="U32")
    write_npz_atomic(Path(path), arrays)


def load_model(path) -> HandModel:
    """Read and validate a model file; a bad file raises HandStudioError naming it."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except FileNotFoundError:
        raise HandStudioError(f"{path}: no such model file") from None
    except Exception as exc:  # zip errors, bad headers, object arrays
        raise HandStudioError(f"{path}: not a readable HandStudio model file "
                              f"({npz_problem(path, exc)})") from None
    problem = kind_problem(data, "handstudio-model")
    if problem is not None:
        hint = ("; `handstudio export RESULT --format model --out MODEL.npz` writes its model"
                if str(data.get("kind", "")) == "handstudio-fit" else "")
        raise HandStudioError(f"{path}: {problem}{hint}")
    version = int(data.get("format_version", -1))
    if version != FORMAT_VERSION:
        raise HandStudioError(f"{path}: model format version {version} is not supported "
                              f"(this HandStudio reads version {FORMAT_VERSION})")
    model = model_from_arrays(data, path)
    return model


def validate_model(model: HandModel, path="model") -> None:
    """Check shapes, indices and finiteness; raise HandStudioError with what is wrong."""
    K, M, _ = model.V.shape if model.V.ndim == 3 else (None, None, None)
    if K is None or model.V.shape[2] != 3 or K < 1:
        raise HandStudioError(f"{path}: V must have shape (K, M, 3), got {model.V.shape}")
    B = model.L.shape[1] if model.L.ndim == 3 else -1
    checks = [
        (model.L.shape == (K, B, 3), f"L must have shape (K={K}, B, 3), got {model.L.shape}"),
        (model.faces.ndim == 2 and model.faces.shape[1] == 3, "faces must be (T, 3)"),
        (model.faces.size > 0 and model.faces.min() >= 0 and model.faces.max() < M,
         "faces index vertices out of range"),
        (model.weights.shape == (M, B), f"weights must be (M={M}, B={B}), got {model.weights.shape}"),
        (model.parents.shape == (B,), "parents must have one entry per bone"),
        (model.Q.shape == (B, 3, 3), "Q must be (B, 3, 3)"),
        (len(model.bone_names) == B, "bone_names must have one name per bone"),
        (all(-1 <= p < i for i, p in enumerate(model.parents)),
         "parents must precede their children (parents[b] < b, root -1)"),
        (len(model.dof_names) == len(model.dof_bone) == len(model.dof_axis)
         == len(model.theta_min) == len(model.theta_max), "DOF table columns differ in length"),
        (np.all((model.dof_bone >= -1) & (model.dof_bone < B)), "dof_bone out of range"),
        (np.all((model.dof_axis >= 0) & (model.dof_axis < 6)), "dof_axis out of range"),
        (model.ring_offsets.shape == (B + 1,), "ring_offsets must be (B + 1,)"),
        (model.ring_index.size == 0 or (model.ring_index.min() >= 0
                                        and model.ring_index.max() < M), "ring_index out of range"),
        (model.side in ("right", "left"), f"side must be right or left, got {model.side!r}"),
    ]
    for ok, msg in checks:
        if not ok:
            raise HandStudioError(f"{path}: {msg}")
    for name in ("V", "L", "weights", "Q"):
        if not np.all(np.isfinite(getattr(model, name))):
            raise HandStudioError(f"{path}: {name} contains NaN or infinite values")
