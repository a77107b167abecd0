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

What is derived from a model and costly to build (its Loop limit surface, kinematic
chain, finger paths, sample stencils) it holds in `HandModel.cache` (a `ModelCache`),
built on first use by the module that knows how (engine.surface.loop.surface_for,
engine.model.kinematics, engine.fit.ik, engine.fit.fast_init): no process-wide cache.

The file format (.npz, numeric arrays only, loaded with allow_pickle=False) is versioned by
`format_version`; strings are stored as fixed-width unicode arrays, metadata as a JSON
string. See docs/project-format.md, "The model file".
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from handstudio.engine.core import guard
from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.core.memo import Memo
from handstudio.engine.core.npz import check_kind, open_npz, write_npz_atomic

FORMAT_VERSION = 1
N_GLOBAL = 6


class ModelCache:
    """What one HandModel derives from itself, built on first use (engine.core.memo.Memo):

    topology : entries that depend only on the control mesh (faces, M), the skeleton's
               tree (parents), the DOF table's bones and axes and the side: the limit
               surface, the kinematic chain, the IK's finger paths, the fingertips'
               surface coordinates. Shared with the copies `HandModel.with_basis` makes
               (they keep all of these).
    basis    : entries that depend on the basis (V, L, weights) too; this model's own.

    A model made any other way (dataclasses.replace, a load, a pickle) starts empty."""

    __slots__ = ("topology", "basis")

    def __init__(self, topology: Memo | None = None):
        self.topology = Memo() if topology is None else topology
        self.basis = Memo()

    def __reduce__(self):
        return (ModelCache, ())

    def __repr__(self) -> str:
        return f"ModelCache(topology={len(self.topology)}, basis={len(self.basis)})"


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
    cache: ModelCache = field(default_factory=ModelCache, init=False, repr=False,
                              compare=False)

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
        """A copy with new Upsilon = (V, L, weights); it shares this model's topology
        cache (ModelCache) when it has as many vertices and bones."""
        new = replace(self, V=np.asarray(V, float), L=np.asarray(L, float),
                      weights=self.weights if weights is None else np.asarray(weights, float),
                      meta=dict(self.meta if meta is None else meta))
        if new.V.shape[1:] == self.V.shape[1:] and new.L.shape[1:] == self.L.shape[1:]:
            object.__setattr__(new, "cache", ModelCache(self.cache.topology))
        return new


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


# what each stored array may be: (dtype kinds, number of dimensions)
_ARRAY_SPECS = {"faces": ("iu", 2), "V": ("fiu", 3), "L": ("fiu", 3), "weights": ("fiu", 2),
                "parents": ("iu", 1), "Q": ("fiu", 3), "dof_bone": ("iu", 1),
                "dof_axis": ("iu", 1), "theta_min": ("fiu", 1), "theta_max": ("fiu", 1),
                "ring_index": ("iu", 1), "ring_offsets": ("iu", 1),
                "bone_names": ("U", 1), "dof_names": ("U", 1)}
MODEL_MEMBERS = tuple(_ARRAY_SPECS) + ("side", "meta_json")


def read_model_arrays(z, where, prefix: str = "") -> dict:
    """The model's members of an open guard.NpzArchive `z` (only those; each header's
    dtype kind and number of dimensions checked before its data is read)."""
    missing = [k for k in _ARRAY_SPECS if prefix + k not in z]
    if missing:
        raise HandStudioError(f"{where}: model arrays lack {', '.join(missing)}")
    out = {}
    for k, (kinds, ndim) in _ARRAY_SPECS.items():
        shape, dtype = z.header(prefix + k)
        if dtype.kind not in kinds:
            want = {"iu": "integers", "fiu": "numbers", "U": "strings"}[kinds]
            raise HandStudioError(f"{where}: model {k} must be {want}, got dtype {dtype}")
        if len(shape) != ndim:
            raise HandStudioError(f"{where}: model {k} must have {ndim} dimension(s), got shape {shape}")
        out[k] = z.array(prefix + k, what=f"model {k}")
    out["side"] = z.string(prefix + "side", 64, "model side") if prefix + "side" in z else "right"
    out["meta_json"] = (z.string(prefix + "meta_json", 16 << 20, "model metadata")
                        if prefix + "meta_json" in z else "{}")
    return out


def model_from_arrays(data: dict, where, prefix: str = "") -> HandModel:
    """Inverse of `model_arrays`, validated; HandStudioError names `where` and the problem."""
    missing = [k for k in ARRAY_FIELDS + ("bone_names", "dof_names") if prefix + k not in data]
    if missing:
        raise HandStudioError(f"{where}: model arrays lack {', '.join(missing)}")
    meta = guard.parse_json(str(data.get(prefix + "meta_json", "{}")), where, "model metadata")
    if not isinstance(meta, dict):
        raise HandStudioError(f"{where}: model metadata must be a JSON object")
    for k, (kinds, ndim) in _ARRAY_SPECS.items():
        a = np.asarray(data[prefix + k])
        if a.dtype.kind not in kinds or a.ndim != ndim:
            raise HandStudioError(f"{where}: model {k} has dtype {a.dtype} and shape {a.shape}; "
                                  f"expected {ndim}-D {'integers' if kinds == 'iu' else 'numbers' if kinds == 'fiu' else 'strings'}")
    g = lambda k, t: np.asarray(data[prefix + k]).astype(t)  # noqa: E731
    side = data.get(prefix + "side", "right")
    side = str(side.reshape(()).item() if isinstance(side, np.ndarray) and side.size == 1 else side)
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
            side=side, meta=meta)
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
    """Read and validate a model file; a bad file raises HandStudioError naming it.

    Read through engine.core.guard (MODEL_LIMITS): only the model's own members are read,
    each header checked before its data."""
    path = Path(path)
    with guard.memory_guard(path):
        with open_npz(path, guard.MODEL_LIMITS, "HandStudio model file", "no such model file") as z:
            version = check_kind(z, "handstudio-model", path)
            if version != FORMAT_VERSION:
                raise HandStudioError(f"{path}: model format version {version} is not supported "
                                      f"(this HandStudio reads version {FORMAT_VERSION})")
            data = read_model_arrays(z, path)
        return model_from_arrays(data, path)


def validate_model(model: HandModel, path="model") -> None:
    """Check the model as a whole: shapes, index ranges, finite values, the DOF table (six
    global DOFs first, then joint DOFs of existing bones about x, y or z), joint limits
    (no NaN, min <= max, finite for joints), joint frames Q_b (rotations), skin weights
    (non-negative, rows summing to about 1). Raises HandStudioError with what is wrong."""
    K, M, _ = model.V.shape if model.V.ndim == 3 else (None, None, None)
    if K is None or model.V.shape[2] != 3 or K < 1 or M < 3:
        raise HandStudioError(f"{path}: V must have shape (K, M, 3), got {model.V.shape}")
    B = model.L.shape[1] if model.L.ndim == 3 else -1
    dof = [np.asarray(getattr(model, k)) for k in ("dof_bone", "dof_axis", "theta_min", "theta_max")]
    if any(a.ndim != 1 for a in dof):
        raise HandStudioError(f"{path}: the DOF table's columns must be 1-D arrays")
    for k in ("faces", "parents", "dof_bone", "dof_axis", "ring_index", "ring_offsets"):
        if not np.issubdtype(np.asarray(getattr(model, k)).dtype, np.integer):
            raise HandStudioError(f"{path}: {k} must be integers")
    checks = [
        (model.L.shape == (K, B, 3) and B >= 1, f"L must have shape (K={K}, B, 3), got {model.L.shape}"),
        (model.faces.ndim == 2 and model.faces.shape[1] == 3, "faces must be (T, 3)"),
        (model.faces.size > 0 and model.faces.min() >= 0 and model.faces.max() < M,
         "faces index vertices out of range"),
        (model.weights.shape == (M, B), f"weights must be (M={M}, B={B}), got {model.weights.shape}"),
        (model.parents.shape == (B,), "parents must have one entry per bone"),
        (model.Q.shape == (B, 3, 3), "Q must be (B, 3, 3)"),
        (len(model.bone_names) == B, "bone_names must have one name per bone"),
        (all(-1 <= p < i for i, p in enumerate(model.parents)) and model.parents[0] == -1,
         "parents must precede their children (parents[b] < b, root -1)"),
        (len(model.dof_names) == len(model.dof_bone) == len(model.dof_axis)
         == len(model.theta_min) == len(model.theta_max), "DOF table columns differ in length"),
        (len(model.dof_bone) >= N_GLOBAL and np.array_equal(model.dof_bone[:N_GLOBAL], [-1] * N_GLOBAL)
         and np.array_equal(model.dof_axis[:N_GLOBAL], np.arange(N_GLOBAL)),
         "the DOF table must start with the six global DOFs (bone -1, axes 0..5)"),
        (np.all((model.dof_bone[N_GLOBAL:] >= 0) & (model.dof_bone[N_GLOBAL:] < B)), "dof_bone out of range"),
        (np.all((model.dof_axis[N_GLOBAL:] >= 0) & (model.dof_axis[N_GLOBAL:] < 3)),
         "dof_axis out of range (a joint DOF turns about x, y or z: 0, 1 or 2)"),
        (model.ring_offsets.shape == (B + 1,), "ring_offsets must be (B + 1,)"),
        (model.ring_offsets.size == 0 or (model.ring_offsets[0] == 0
                                          and np.all(np.diff(model.ring_offsets) >= 0)
                                          and model.ring_offsets[-1] == model.ring_index.size),
         "ring_offsets must rise from 0 to the length of ring_index"),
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
    lo, hi = np.asarray(model.theta_min, float), np.asarray(model.theta_max, float)
    if np.isnan(lo).any() or np.isnan(hi).any():
        raise HandStudioError(f"{path}: joint limits contain NaN")
    if np.any(lo > hi):
        i = int(np.flatnonzero(lo > hi)[0])
        raise HandStudioError(f"{path}: joint limits of {model.dof_names[i]!r} are swapped "
                              f"(min {lo[i]:g} > max {hi[i]:g})")
    rot = np.r_[0:3, N_GLOBAL:len(lo)]
    if not (np.all(np.isfinite(lo[rot])) and np.all(np.isfinite(hi[rot]))
            and np.all(np.abs(lo[rot]) <= 2 * np.pi + 1e-9) and np.all(np.abs(hi[rot]) <= 2 * np.pi + 1e-9)):
        raise HandStudioError(f"{path}: rotation limits must be finite angles within +-2 pi rad")
    QtQ = np.einsum("bji,bjk->bik", model.Q, model.Q)
    if np.abs(QtQ - np.eye(3)).max() > 1e-4 or np.linalg.det(model.Q).min() < 0.999:
        bad = int(np.argmax(np.abs(QtQ - np.eye(3)).reshape(B, -1).max(axis=1)
                            + (np.linalg.det(model.Q) < 0.999)))
        raise HandStudioError(f"{path}: joint frame Q of bone {model.bone_names[bad]!r} is not a "
                              "rotation (columns must be orthonormal, right-handed)")
    if model.weights.min() < -1e-9:
        raise HandStudioError(f"{path}: skin weights must not be negative "
                              f"(min {float(model.weights.min()):g})")
    rows = model.weights.sum(axis=1)
    if rows.min() < 0.5 or rows.max() > 2.0:
        raise HandStudioError(f"{path}: skin weights of each vertex must sum to about 1 "
                              f"(row sums {float(rows.min()):.3g}..{float(rows.max()):.3g})")
