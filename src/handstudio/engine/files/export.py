"""Exporters: a fitted hand as rigged glTF 2.0 (.glb), posed meshes (OBJ / PLY), fitted
parameters (JSON / CSV) and the model file.

The rigged hand is the paper's "baked" model (docs/method.md Discussion: the model can be baked
into a plain LBS mesh, the control mesh subdivided a few times):

    vertices  X = A V(beta)            A = limit_mesh_operator(level) (N, M): the control
                                       mesh subdivided `level` times, every vertex on the
                                       exact Loop limit surface, eq. (8); rest pose
    normals   exact limit-surface normals at those vertices
    weights   alpha~ = A alpha         (rows of A are convex combinations, so rows of
                                       alpha~ sum to 1); the 4 largest kept, renormalised
    skeleton  one glTF node per bone, hierarchy = model.parents; local rest transform
              T_b = H_{pi_b}^{-1} H_b, H_b = [[Q_b, L(beta)_b], [0, 1]], eq. (3)
    skin      inverse bind matrices = inverse of each joint's world rest transform

Axes (glTF is metres, +Y up, right-handed, a viewer looks along -Z): the engine works in the
OpenCV camera frame (x right, y down, z forward). The glTF file holds everything in glTF
axes: vertex positions and normals are F x with F = diag(1, -1, -1), a rotation of 180 deg
about x, and the skeleton hangs below a node "camera_to_gltf" whose rotation is that same
F. So a hand the camera saw with its fingers up stands upright in Blender / three.js, seen
from the camera's side; an importer that applies the skin reproduces the fitted pose.

Node tree:  "hand" (mesh + skin, no transform, a scene root)
            "camera_to_gltf" (rotation 180 deg about x)
              "global" (theta's global rotation and translation; identity at rest)
                bone 0 (root) ... bones, parents as in the model
The nodes' TRS are the rest (bind) pose. A fitted pose of one frame is written as a
one-keyframe animation (STEP) of the bones' rotations and the global node's rotation and
translation (pose_as="animation", the default), or set directly as the nodes' TRS
(pose_as="nodes"); either way the inverse bind matrices stay those of the rest pose.

OBJ / PLY posed meshes stay in the engine's camera frame (metres, OpenCV axes) so they
overlay the frames' point clouds: the posed limit mesh A P(theta, beta) with P the posed
control vertices of eq. (7), and the exact limit normals of the posed surface, written by
the one OBJ and PLY writers (engine.formats.obj, engine.formats.ply).

What `handstudio export` writes from a fit result, a project subject or a model (an
ExportSource) are rows of the format table (engine.formats.table), kind "export": glb,
obj, ply, json, csv, model; export(src, fmt, out) dispatches on them.

All writers are atomic: a temp file beside the target, fsync, os.replace.
"""
from __future__ import annotations

import csv
import io
import json
import math
import os
import struct
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from handstudio.engine.core import guard
from handstudio.engine.core.atomic_file import atomic_write, atomic_write_bytes
from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.core.memory import release_free_memory
from handstudio.engine.files.bake_kernels import bake_points_kernel, skin_top_kernel
from handstudio.engine.files.export_source import ExportSource, source_from_result
from handstudio.engine.files.project import file_kind, load_project, project_subject_source
from handstudio.engine.fit.result import error_stats, load_result
from handstudio.engine.formats.table import TABLE, Format, register
from handstudio.engine.model.hand_model import HandModel, load_model, save_model
from handstudio.engine.model.kinematics import (forward_kinematics, pose_vertices, rest_transforms,
                                                rodrigues, shape_mesh)
from handstudio.engine.surface.loop import LoopSurface, split_faces, surface_for

__all__ = [
    "DEFAULT_LEVEL", "MAX_LEVEL", "N_INFLUENCES", "GLTF_FROM_ENGINE", "FORMATS",
    "BakedHand", "bake_hand", "baked_skin_weights", "rigid_groups", "posed_limit_mesh",
    "ExportSource", "source_from_result", "load_export_source",
    "glb_bytes", "write_glb", "write_posed_mesh", "parameters_dict", "parameters_csv",
    "write_parameters_json", "write_parameters_csv", "export",
]

DEFAULT_LEVEL = 2
MAX_LEVEL = 5
N_INFLUENCES = 4
GLTF_FROM_ENGINE = np.diag([1.0, -1.0, -1.0])     # 180 deg about x: OpenCV camera -> glTF

_ARRAY_BUFFER = 34962
_ELEMENT_ARRAY_BUFFER = 34963
_FLOAT, _USHORT, _UINT = 5126, 5123, 5125


# ---------------------------------------------------------------------------------------
# baking the limit surface
# ---------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class BakedHand:
    """The limit surface of V(beta) baked to a subdivided LBS mesh (rest pose, engine axes).

    vertices : (N, 3) float   A V(beta), on the limit surface
    normals  : (N, 3) float   unit limit-surface normals, outward
    faces    : (F, 3) int64   counter-clockwise seen from outside
    joints   : (N, 4) int64   bone indices of the 4 largest baked weights (0 where unused)
    weights  : (N, 4) float   their weights, descending, rows sum to 1
    level    : int            subdivision level
    operator : (N, M) scipy.sparse   A, built on first use (the bake itself never forms it:
                              at level 5 it holds ~30 M nonzeros)
    """

    vertices: np.ndarray
    normals: np.ndarray
    faces: np.ndarray
    joints: np.ndarray
    weights: np.ndarray
    level: int
    surface: LoopSurface = field(default=None, repr=False)   # the model's limit surface

    @cached_property
    def operator(self):
        return self.surface.limit_mesh_operator(self.level)[0]


def _check_level(level) -> int:
    try:
        level = int(level)
    except (TypeError, ValueError):
        raise HandStudioError(f"subdivision level must be an integer, got {level!r}") from None
    if not 0 <= level <= MAX_LEVEL:
        raise HandStudioError(f"subdivision level must be in 0..{MAX_LEVEL}, got {level}")
    return level


def _limit_operator(model: HandModel, level: int):
    surf = surface_for(model)
    A, F, f0, b0 = surf.limit_mesh_operator(_check_level(level))
    return surf, A, F, f0, b0


def rigid_groups(model: HandModel) -> np.ndarray:
    """(B,) for each bone the nearest ancestor-or-self that has a joint DOF (or is a root).

    A bone without DOFs has R_b = I, so its skinning transform A_b = G_b H_b^{-1} equals
    its parent's for every pose (eq. 6): its skin weight can move to that ancestor without
    changing eq. (7). (The template's finger metacarpals and tips are such bones.)
    """
    has_dof = np.zeros(model.n_bones, bool)
    db = np.asarray(model.dof_bone)
    has_dof[db[db >= 0]] = True
    g = np.arange(model.n_bones)
    for b, p in enumerate(model.parents):          # parents precede children
        if p >= 0 and not has_dof[b]:
            g[b] = g[p]
    return g


def baked_skin_weights(A, weights: np.ndarray, n: int = N_INFLUENCES, parents=None,
                       groups=None):
    """Skin weights of the baked vertices: alpha~ = A alpha reduced to n influences.

    A (N, M) sparse with convex rows, weights (M, B). 1. alpha~ = A alpha. 2. With
    `groups` (B,) (rigid_groups), weights of bones that move rigidly with an ancestor are
    summed onto it (exact). 3. The n largest are kept; 4. each dropped weight goes to its
    nearest kept ancestor when `parents` is given and one is kept (a bone's motion is its
    parent's plus its own joint), the rest is spread by renormalising.
    Returns (joints (N, n) int64, w (N, n) float), decreasing weight, rows sum to 1;
    unused slots have joint 0 and weight 0. (The reduction, row by row:
    engine.files.bake_kernels.skin_top_kernel.)
    """
    Wb = np.ascontiguousarray(np.asarray(A @ np.asarray(weights, float)), dtype=float)
    return _reduce_skin(Wb, n, parents, groups)


def _reduce_skin(Wb: np.ndarray, n: int, parents, groups):
    """baked_skin_weights' steps 2-4 on limit weights Wb (N, B) (skin_top_kernel)."""

    N, B = Wb.shape
    g = np.arange(B, dtype=np.int64) if groups is None else np.asarray(groups, np.int64)
    par = np.zeros(0, np.int64) if parents is None else np.asarray(parents, np.int64)
    n_keep = min(n, B)
    joints = np.empty((N, n_keep), np.int64)
    w = np.empty((N, n_keep))
    if skin_top_kernel(Wb, g, par, n_keep, joints, w):
        raise HandStudioError("a baked vertex has no skin weight (the model's weights are empty)")
    if n_keep < n:
        pad = n - n_keep
        joints = np.pad(joints, ((0, 0), (0, pad)))
        w = np.pad(w, ((0, 0), (0, pad)))
    return joints, w


BAKE_CHUNK = 1 << 14          # vertices per call of the bake kernels (bounded temporaries)
BAKE_THREADS = 2              # at most this many threads bake chunks side by side


def _cpus() -> int:
    """CPUs this process may run on."""

    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def _bake(model: HandModel, beta, level: int, out: dict, faces_dtype=np.int64, chunk=BAKE_CHUNK):
    """Bake V(beta)'s limit surface at `level` a chunk of vertices at a time.

    Per chunk: the vertices' surface coordinates (LoopSurface.slot_coordinates), their
    limit points, unit normals and limit skin weights from one stencil each
    (bake_kernels.bake_points_kernel: A V and A alpha without A), the weights reduced as
    baked_skin_weights; then out["store"](a, b, X, normals, joints, w) puts the rows
    a..b where the caller wants them (float64 arrays, or glTF-ready float32 ones).
    Returns (coarse, mid) of LoopSurface.limit_mesh_parts (the faces are
    split_faces(coarse, mid); level 0: the control faces and None), in `faces_dtype`.
    """

    surf = surface_for(model)
    level = _check_level(level)
    V1 = np.ascontiguousarray(surf.refine(shape_mesh(model, beta)), dtype=float)
    W1 = np.ascontiguousarray(surf.refine(np.asarray(model.weights, float)), dtype=float)
    args = surf._kernel_args()
    groups, parents = rigid_groups(model), np.asarray(model.parents)
    # the kernels loaded (a call on no points: numba's first load is ~50 MB) and the
    # topology's temporaries handed back before the outputs are filled
    bake_points_kernel(np.zeros(0, np.int64), level, *args, V1, W1, np.zeros((0, 3)),
                       np.zeros((0, 3)), np.zeros((0, W1.shape[1])))
    _reduce_skin(np.zeros((0, W1.shape[1])), N_INFLUENCES, parents, groups)
    coarse, mid, slot = surf.limit_mesh_parts(level, dtype=faces_dtype)
    release_free_memory()         # the topology's temporaries (~60 MB at level 5)
    N = len(slot)
    out["allocate"](N)

    def work(a):
        b = min(N, a + chunk)
        X, nrm, Wb = np.empty((b - a, 3)), np.empty((b - a, 3)), np.empty((b - a, W1.shape[1]))
        bake_points_kernel(slot[a:b], level, *args, V1, W1, X, nrm, Wb)
        joints, w = _reduce_skin(Wb, N_INFLUENCES, parents, groups)
        out["store"](a, b, X, nrm, joints, w)

    starts = range(0, N, chunk)
    threads = min(BAKE_THREADS, _cpus(), len(starts))
    if threads > 1:       # the kernels release the GIL; the chunks' rows are disjoint

        with ThreadPoolExecutor(threads, thread_name_prefix="bake") as pool:
            for _ in pool.map(work, starts):
                pass
    else:
        for a in starts:
            work(a)
    return coarse, mid


def bake_hand(model: HandModel, beta=None, level: int = DEFAULT_LEVEL) -> BakedHand:
    """Bake the limit surface of V(beta) (rest pose) to a level-`level` LBS mesh."""
    arr = {}

    def allocate(N):
        arr.update(X=np.empty((N, 3)), n=np.empty((N, 3)),
                   j=np.empty((N, N_INFLUENCES), np.int64), w=np.empty((N, N_INFLUENCES)))

    def store(a, b, X, nrm, joints, w):
        arr["X"][a:b], arr["n"][a:b], arr["j"][a:b], arr["w"][a:b] = X, nrm, joints, w

    coarse, mid = _bake(model, beta, level, {"allocate": allocate, "store": store})
    F = np.asarray(coarse, np.int64) if mid is None else split_faces(coarse, mid)
    return BakedHand(vertices=arr["X"], normals=arr["n"], faces=F,
                     joints=arr["j"], weights=arr["w"], level=int(level),
                     surface=surface_for(model))


def posed_limit_mesh(model: HandModel, theta, beta=None, level: int = DEFAULT_LEVEL):
    """The limit surface of the posed control mesh, eq. (7)-(8), as a level-`level` mesh.

    theta (D,) (None = rest pose), beta (K,) -> (vertices (N, 3), normals (N, 3) unit,
    faces (F, 3)), camera frame, metres.
    """
    surf, A, F, f0, b0 = _limit_operator(model, level)
    theta = model.zero_pose() if theta is None else theta
    P = pose_vertices(model, theta, beta)
    X = np.asarray(A @ P)
    normals = surf.evaluate(f0, b0, P).normals
    return X, normals, np.asarray(F, np.int64)


# ---------------------------------------------------------------------------------------
# what an export reads: a fit result, a project subject, or a bare model
# ---------------------------------------------------------------------------------------
def load_export_source(path, subject: str | None = None, allow_outside: bool | None = None) -> ExportSource:
    """Open a fit result (.npz from `handstudio fit`), a project (.hsproj) or a model file.

    For a project, `subject` names the subject (default: the only one with a shape, or the
    only subject); allow_outside as engine.files.project.load_project. A bare model exports
    its mean shape in the rest pose. The file is looked at through engine.core.guard (a
    FIFO or device is refused, not read).
    """

    path = Path(path)
    if path.is_dir():
        raise HandStudioError(f"{path}: is a folder, not a fit result or project file")
    guard.regular_file(path, "fit result, project or model file")
    kind = file_kind(path, strict=True)
    if kind == "project":
        return project_subject_source(load_project(path, allow_outside), subject, name=str(path))
    if subject is not None:
        raise HandStudioError(f"{path}: is not a project; a subject can only be chosen in a project")
    if kind == "result":
        return source_from_result(load_result(path), name=str(path))
    if kind == "model":
        m = load_model(path)
        return ExportSource(model=m, beta=m.default_beta(), name=str(path))
    raise HandStudioError(f"{path}: not a HandStudio fit result, project or model file")


# ---------------------------------------------------------------------------------------
# glTF 2.0
# ---------------------------------------------------------------------------------------
def _quat(R: np.ndarray) -> list:
    """Unit quaternion [x, y, z, w] (glTF order, w >= 0) of a rotation matrix (3, 3)."""

    q = Rotation.from_matrix(np.asarray(R, float)).as_quat()
    if q[3] < 0:
        q = -q
    q = q / np.linalg.norm(q)
    return [float(x) for x in q]


def _global_matrix(theta) -> np.ndarray:
    """[[R(theta[0:3]), theta[3:6]], [0, 1]], the root's virtual parent of eq. (5)."""

    M = np.eye(4)
    if theta is not None:
        M[:3, :3] = rodrigues(theta[0:3])
        M[:3, 3] = theta[3:6]
    return M


def _local_transforms(model: HandModel, theta, beta):
    """(global (4, 4), local (B, 4, 4)): each bone's transform relative to its parent node
    (the root's parent is the global node) for pose theta (None = rest: local = T_b)."""
    if theta is None:
        _, T = rest_transforms(model, beta)
        return np.eye(4), T
    pose = forward_kinematics(model, theta, beta)
    Mg = _global_matrix(theta)
    G = pose.G
    par = np.where(model.parents >= 0, model.parents, 0)
    Gp = np.where((model.parents >= 0)[:, None, None], G[par], Mg[None])
    local = np.linalg.solve(Gp, G)              # Gp^{-1} G_b, (B, 4, 4)
    return Mg, local


class _Blob:
    """The GLB binary chunk: buffer views appended with 4-byte alignment. It keeps the
    arrays themselves (no byte copies); `pieces` yields them for writing."""

    def __init__(self):
        self.parts, self.size, self.views, self.accessors = [], 0, [], []

    def add(self, arr: np.ndarray, ctype: int, atype: str, target=None, minmax=False) -> int:
        import pygltflib as g

        if not isinstance(arr, _SplitFaces):
            arr = np.ascontiguousarray(arr)
        pad = (-self.size) % 4
        if pad:
            self.parts.append(b"\0" * pad)
            self.size += pad
        self.views.append(g.BufferView(buffer=0, byteOffset=self.size, byteLength=arr.nbytes,
                                       target=target))
        self.parts.append(arr)
        self.size += arr.nbytes
        count = arr.shape[0]
        acc = g.Accessor(bufferView=len(self.views) - 1, byteOffset=0, componentType=ctype,
                         count=int(count), type=atype)
        if minmax:
            flat = arr.reshape(count, -1)
            acc.min = [float(x) for x in flat.min(0)]
            acc.max = [float(x) for x in flat.max(0)]
        self.accessors.append(acc)
        return len(self.accessors) - 1

    @property
    def padded_size(self) -> int:
        return self.size + (-self.size) % 4

    def pieces(self):
        """The chunk's bytes, piece by piece (bytes or memoryviews of the arrays)."""
        for p in self.parts:
            if isinstance(p, bytes):
                yield p
            elif isinstance(p, _SplitFaces):
                for c in p.chunks():
                    yield memoryview(c).cast("B")
            else:
                yield memoryview(p.reshape(-1)).cast("B")
        pad = (-self.size) % 4
        if pad:
            yield b"\0" * pad

    def bytes(self) -> bytes:
        return b"".join(self.pieces())


def _glb_pieces(doc, blob: _Blob):
    """A GLB file piece by piece (as pygltflib's GLTF2.save_to_bytes frames it: the JSON
    chunk padded with spaces to 4 bytes, then the BIN chunk), without joining the arrays."""

    json_blob = doc.gltf_to_json(separators=(",", ":"), indent=None).encode("utf-8")
    json_blob += b" " * (-(12 + len(json_blob)) % 4)
    n_bin = blob.padded_size
    yield b"glTF" + struct.pack("<III", 2, 12 + 8 + len(json_blob) + 8 + n_bin, len(json_blob))
    yield b"JSON"
    yield json_blob
    yield struct.pack("<I", n_bin) + b"BIN\0"
    yield from blob.pieces()


def _baked_gltf_arrays(model: HandModel, beta, level: int) -> dict:
    """The baked hand's vertex arrays as the GLB holds them (glTF axes, float32, uint16
    joints, uint16/uint32 indices), filled a chunk of vertices at a time from _bake: no
    full-size float64 array is made."""
    Fm = GLTF_FROM_ENGINE
    arr = {}

    def allocate(N):
        arr.update(pos=np.empty((N, 3), np.float32), nrm=np.empty((N, 3), np.float32),
                   jnt=np.empty((N, N_INFLUENCES), np.uint16),
                   wgt=np.empty((N, N_INFLUENCES), np.float32))

    def store(a, b, X, normals, joints, w):
        arr["pos"][a:b] = X @ Fm.T
        nrm = normals @ Fm.T
        arr["nrm"][a:b] = nrm / np.linalg.norm(nrm, axis=1, keepdims=True)
        w32 = w.astype(np.float32)
        w32[:, 0] += np.float32(1.0) - w32.sum(1, dtype=np.float32)   # exact float32 sums
        arr["wgt"][a:b] = w32
        arr["jnt"][a:b] = joints

    coarse, mid = _bake(model, beta, level, {"allocate": allocate, "store": store},
                        faces_dtype=np.uint32)
    if mid is None or len(arr["pos"]) < 65535:
        F = coarse if mid is None else split_faces(coarse, mid)
        small = len(arr["pos"]) < 65535
        arr["tri"] = F.astype(np.uint16 if small else np.uint32).reshape(-1)
        arr["idx_ctype"] = _USHORT if small else _UINT
    else:
        arr["tri"], arr["idx_ctype"] = _SplitFaces(coarse, mid), _UINT
    return arr


class _SplitFaces:
    """The flat uint32 index array split_faces(coarse, mid).ravel() of a big mesh, made a
    block of coarse faces at a time while it is written (never held whole: 28 MB at
    level 5)."""

    BLOCK = 1 << 15

    def __init__(self, coarse, mid):
        self.coarse, self.mid = coarse, mid
        self.shape = (12 * len(coarse),)
        self.dtype = np.dtype(np.uint32)
        self.nbytes = self.shape[0] * self.dtype.itemsize

    def chunks(self):
        for a in range(0, len(self.coarse), self.BLOCK):
            b = a + self.BLOCK
            yield split_faces(self.coarse[a:b], self.mid[a:b]).astype(self.dtype,
                                                                       copy=False).reshape(-1)


def _gltf_document(model: HandModel, beta=None, theta=None, level: int = DEFAULT_LEVEL,
                   pose_as: str = "animation", name: str = "hand", extras: dict | None = None,
                   baked: dict | None = None):
    """(pygltflib GLTF2 without its binary blob, the _Blob of its one buffer). `baked`:
    _baked_gltf_arrays' dict made elsewhere (benchmarks.export's previous bake)."""
    import pygltflib as g

    if pose_as not in ("animation", "nodes"):
        raise HandStudioError(f"pose_as must be 'animation' or 'nodes', got {pose_as!r}")
    beta = model.default_beta() if beta is None else np.asarray(beta, float)
    B = model.n_bones
    if B > 65535:
        raise HandStudioError(f"the model has {B} bones; glTF JOINTS_0 holds at most 65535")
    Fm = GLTF_FROM_ENGINE
    if baked is None:
        baked = _baked_gltf_arrays(model, beta, level)
    pos, nrm, jnt, w32 = baked["pos"], baked["nrm"], baked["jnt"], baked["wgt"]
    tri, idx_ctype = baked["tri"], baked["idx_ctype"]

    # rest transforms: world of bone b in glTF = F H_b; inverse bind = (F H_b)^{-1}
    H, T = rest_transforms(model, beta)
    F4 = np.eye(4)
    F4[:3, :3] = Fm
    ibm = np.linalg.inv(F4[None] @ H)
    ibm_cm = np.ascontiguousarray(np.transpose(ibm, (0, 2, 1))).astype(np.float32)  # column-major

    blob = _Blob()
    a_pos = blob.add(pos, _FLOAT, "VEC3", _ARRAY_BUFFER, minmax=True)
    a_nrm = blob.add(nrm, _FLOAT, "VEC3", _ARRAY_BUFFER)
    a_jnt = blob.add(jnt, _USHORT, "VEC4", _ARRAY_BUFFER)
    a_wgt = blob.add(w32, _FLOAT, "VEC4", _ARRAY_BUFFER)
    a_idx = blob.add(tri, idx_ctype, "SCALAR", _ELEMENT_ARRAY_BUFFER)
    a_ibm = blob.add(ibm_cm.reshape(B, 16), _FLOAT, "MAT4")

    MESH, AXES, GLOBAL, BONE0 = 0, 1, 2, 3
    rest_local = T
    Mg, posed_local = _local_transforms(model, theta, beta) if theta is not None else (None, None)
    use_nodes = theta is not None and pose_as == "nodes"
    loc = posed_local if use_nodes else rest_local
    children = [[] for _ in range(B)]
    roots = []
    for b, p in enumerate(model.parents):
        (children[p] if p >= 0 else roots).append(BONE0 + b)
    nodes = [g.Node(name=name, mesh=0, skin=0),
             g.Node(name="camera_to_gltf", rotation=[1.0, 0.0, 0.0, 0.0], children=[GLOBAL]),
             g.Node(name="global", children=roots)]
    if use_nodes:
        nodes[GLOBAL].rotation = _quat(Mg[:3, :3])
        nodes[GLOBAL].translation = [float(x) for x in Mg[:3, 3]]
    for b in range(B):
        nodes.append(g.Node(name=model.bone_names[b], translation=[float(x) for x in loc[b, :3, 3]],
                            rotation=_quat(loc[b, :3, :3]), children=children[b] or None))
    for n in nodes:
        if n.children == []:
            n.children = None

    animations = []
    if theta is not None and pose_as == "animation":
        a_time = blob.add(np.zeros(1, np.float32), _FLOAT, "SCALAR", minmax=True)
        samplers, channels = [], []

        def channel(node, path, values, atype):
            acc = blob.add(np.asarray(values, np.float32).reshape(1, -1), _FLOAT, atype)
            samplers.append(g.AnimationSampler(input=a_time, output=acc, interpolation="STEP"))
            channels.append(g.AnimationChannel(
                sampler=len(samplers) - 1, target=g.AnimationChannelTarget(node=node, path=path)))

        channel(GLOBAL, "translation", Mg[:3, 3], "VEC3")
        channel(GLOBAL, "rotation", _quat(Mg[:3, :3]), "VEC4")
        for b in range(B):
            channel(BONE0 + b, "rotation", _quat(posed_local[b, :3, :3]), "VEC4")
        animations.append(g.Animation(name="fitted pose", samplers=samplers, channels=channels))

    material = g.Material(name="skin", doubleSided=False,
                          pbrMetallicRoughness=g.PbrMetallicRoughness(
                              baseColorFactor=[0.85, 0.64, 0.54, 1.0], metallicFactor=0.0,
                              roughnessFactor=0.6))
    prim = g.Primitive(attributes=g.Attributes(POSITION=a_pos, NORMAL=a_nrm, JOINTS_0=a_jnt,
                                               WEIGHTS_0=a_wgt),
                       indices=a_idx, material=0, mode=4)
    info = {"generator": "HandStudio", "units": "m",
            "axes": "glTF +Y up; engine camera frame (OpenCV x right, y down, z forward) "
                    "rotated 180 deg about x (node camera_to_gltf)",
            "subdivision_level": int(level), "beta": [float(x) for x in beta],
            "bone_names": list(model.bone_names), "dof_names": list(model.dof_names),
            "pose": None if theta is None else [float(x) for x in theta],
            "pose_as": None if theta is None else pose_as}
    info.update(extras or {})
    doc = g.GLTF2(
        asset=g.Asset(version="2.0", generator="HandStudio (Khamis et al. 2015 hand model)"),
        scene=0, scenes=[g.Scene(name=name, nodes=[MESH, AXES])], nodes=nodes,
        meshes=[g.Mesh(name=name, primitives=[prim])],
        skins=[g.Skin(name="skeleton", inverseBindMatrices=a_ibm,
                      joints=[BONE0 + b for b in range(B)], skeleton=GLOBAL)],
        materials=[material], accessors=blob.accessors, bufferViews=blob.views,
        buffers=[g.Buffer(byteLength=blob.padded_size)], animations=animations or [],
        extras={"handstudio": info})
    return doc, blob


def glb_bytes(model: HandModel, beta=None, theta=None, level: int = DEFAULT_LEVEL,
              pose_as: str = "animation", name: str = "hand", extras: dict | None = None) -> bytes:
    """The rigged, baked hand as a GLB file's bytes (see the module docstring).

    beta (K,) (default the mean shape); theta (D,) a pose to include (None: rest only);
    level: subdivision level of the baked mesh; pose_as "animation" | "nodes".
    """
    doc, blob = _gltf_document(model, beta, theta, level, pose_as, name, extras)
    return b"".join(_glb_pieces(doc, blob))


def write_glb(path, model: HandModel, beta=None, theta=None, level: int = DEFAULT_LEVEL,
              pose_as: str = "animation", extras: dict | None = None) -> Path:
    """Write the rigged hand as .glb atomically (streamed: the arrays are written as they
    are, never joined into one bytes object). Returns the path."""
    doc, blob = _gltf_document(model, beta, theta, level, pose_as, Path(path).stem or "hand",
                               extras)

    def write(fh):
        for piece in _glb_pieces(doc, blob):
            fh.write(piece)

    atomic_write(path, write)
    return Path(path)


# ---------------------------------------------------------------------------------------
# OBJ / PLY
# ---------------------------------------------------------------------------------------
def write_posed_mesh(path, model: HandModel, beta=None, theta=None, level: int = DEFAULT_LEVEL,
                     fmt: str | None = None, comment: str = "") -> Path:
    """Write the posed limit mesh (theta None = rest pose) as OBJ or PLY (the format
    table's mesh writers: engine.formats.obj, engine.formats.ply), atomically."""
    path = Path(path)
    fmt = (fmt or path.suffix.lstrip(".")).lower()
    row = TABLE.named(fmt, "mesh")
    if row is None:
        raise HandStudioError(f"{path}: posed meshes are written as "
                              f"{' or '.join(TABLE.names('mesh', writes=True))}, not {fmt!r}")
    X, N, F = posed_limit_mesh(model, theta, beta, level)
    row.write(path, X, F, N, comment)
    return path


# ---------------------------------------------------------------------------------------
# parameters
# ---------------------------------------------------------------------------------------
def _frame_stats(src: ExportSource, i: int) -> dict:
    if src.distances is None or i >= len(src.distances):
        return {}
    s = error_stats([src.distances[i]])
    return {k: s[k] for k in ("rmse_mm", "mae_mm", "n_points") if k in s}


def parameters_dict(src: ExportSource) -> dict:
    """Fitted parameters as plain JSON data: beta, per-frame theta by DOF name, errors."""
    m = src.model
    names = list(m.dof_names)
    frames = []
    for i in range(src.n_frames):
        fr = {"frame": i, "source": src.sources[i] if i < len(src.sources) else "",
              "theta": {n: float(v) for n, v in zip(names, src.thetas[i])}}
        if src.init_thetas is not None and i < len(src.init_thetas):
            fr["init_theta"] = {n: float(v) for n, v in zip(names, src.init_thetas[i])}
        fr.update(_frame_stats(src, i))
        frames.append(fr)
    out = {"kind": "handstudio-parameters", "format_version": 1,
           "units": {"translation": "m", "angles": "rad", "errors": "mm"},
           "axes": "camera frame, OpenCV: x right, y down, z forward",
           "side": m.side, "K": m.K, "beta": [float(x) for x in src.beta],
           "dof_names": names, "theta_min": [float(x) for x in m.theta_min],
           "theta_max": [float(x) for x in m.theta_max], "frames": frames}
    if src.distances is not None:
        out["errors"] = error_stats(src.distances)
    if src.report:
        keep = ("iterations", "seconds", "init", "energy", "stopped", "converged", "terms")
        out["fit"] = {k: src.report[k] for k in keep if k in src.report}
    return _finite_json(out)


def _finite_json(x):
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: _finite_json(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_finite_json(v) for v in x]
    return x


def parameters_csv(src: ExportSource) -> str:
    """One row per frame: frame, source, the DOFs by name, beta_1..beta_K, rmse_mm, mae_mm,
    n_points (empty when the input has no residuals)."""
    m = src.model
    buf = io.StringIO()
    wr = csv.writer(buf, lineterminator="\n")
    betas = [f"beta_{k + 1}" for k in range(m.K)]
    wr.writerow(["frame", "source", *m.dof_names, *betas, "rmse_mm", "mae_mm", "n_points"])
    for i in range(src.n_frames):
        st = _frame_stats(src, i)
        wr.writerow([i, src.sources[i] if i < len(src.sources) else "",
                     *[repr(float(v)) for v in src.thetas[i]], *[repr(float(b)) for b in src.beta],
                     *(repr(st[k]) if k in st else "" for k in ("rmse_mm", "mae_mm")),
                     st.get("n_points", "")])
    return buf.getvalue()


def write_parameters_json(path, src: ExportSource) -> Path:
    atomic_write_bytes(path, (json.dumps(parameters_dict(src), indent=1, allow_nan=False) + "\n")
                       .encode("utf-8"))
    return Path(path)


def write_parameters_csv(path, src: ExportSource) -> Path:
    if src.n_frames == 0:
        raise HandStudioError(f"{src.name or 'input'}: has no fitted poses to write as CSV")
    atomic_write_bytes(path, parameters_csv(src).encode("utf-8"))
    return Path(path)


# ---------------------------------------------------------------------------------------
# one entry point
# ---------------------------------------------------------------------------------------
def export(src: ExportSource, fmt: str, out, frame: int | None = 0, level: int = DEFAULT_LEVEL,
           rest: bool = False, pose_as: str = "animation") -> Path:
    """Write `src` as `fmt` (one of FORMATS: the format table's kind "export") to `out`.

    glb: the baked rigged hand; with rest=False and fitted poses, frame `frame`'s pose as a
    one-keyframe animation. obj/ply: the posed limit mesh of frame `frame` (rest pose if
    rest or no poses). json/csv: all frames' parameters. model: the model file.
    """
    fmt = str(fmt).lower()
    row = TABLE.named(fmt, "export")
    if row is None:
        raise HandStudioError(f"unknown export format {fmt!r}; choose from "
                              f"{', '.join(TABLE.names('export'))}")
    level = _check_level(level)
    return row.write(out, src, frame=frame, level=level, rest=rest, pose_as=pose_as)


def _pose(src: ExportSource, frame, rest: bool):
    """The pose an export shows: frame `frame`'s fitted pose (D,), or None for the rest
    pose (rest, or no poses); a frame that does not exist raises."""
    if rest:
        return None
    if src.n_frames > 0:
        return src.theta(0 if frame is None else frame)
    if frame not in (None, 0):
        src.theta(frame)                       # raises: no poses
    return None


def _export_glb(out, src: ExportSource, frame=0, level=DEFAULT_LEVEL, rest=False,
                pose_as="animation") -> Path:
    theta = _pose(src, frame, rest)
    extras = {"frame": None if theta is None else int(frame or 0),
              "frame_source": (src.sources[int(frame or 0)]
                               if theta is not None and int(frame or 0) < len(src.sources) else None)}
    return write_glb(out, src.model, src.beta, theta, level, pose_as, extras)


def _export_mesh(fmt: str):
    def write(out, src: ExportSource, frame=0, level=DEFAULT_LEVEL, rest=False, pose_as=None) -> Path:
        theta = _pose(src, frame, rest)
        note = (f"HandStudio posed limit mesh, level {level}, metres, camera frame (OpenCV: "
                f"x right, y down, z forward); "
                + ("rest pose" if theta is None else f"frame {int(frame or 0)}"))
        return write_posed_mesh(out, src.model, src.beta, theta, level, fmt, note)
    return write


def _export_model(out, src: ExportSource, **_) -> Path:
    out = Path(out)
    save_model(src.model, out)
    return out


for _row in (Format("glb", "export", "Rigged hand glTF", (".glb",), write=_export_glb),
             Format("obj", "export", "Posed mesh OBJ", (".obj",), write=_export_mesh("obj")),
             Format("ply", "export", "Posed mesh PLY", (".ply",), write=_export_mesh("ply")),
             Format("json", "export", "Parameters JSON", (".json",),
                    write=lambda out, src, **_: write_parameters_json(out, src)),
             Format("csv", "export", "Parameters CSV", (".csv",),
                    write=lambda out, src, **_: write_parameters_csv(out, src)),
             Format("model", "export", "Model file", (".npz",), write=_export_model)):
    register(_row)
FORMATS = TABLE.names("export")
