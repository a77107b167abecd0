"""Build src/handstudio/resources/template_right.npz from src/handstudio/resources/source/right.glb (reproducible).

    python -m tools.build_template [--source src/handstudio/resources/source/right.glb]
                                   [--out src/handstudio/resources/template_right.npz] [--quiet]

Run from the repository root.  Same source -> same arrays every run (no dates, no
randomness without a fixed seed); the metadata records the source's sha256 instead of a
build date.  Steps (numbers as in the module's functions):

1. read the glTF (pygltflib): POSITION, indices, JOINTS_0, WEIGHTS_0 (honouring accessor
   component types, strides and `normalized`), the joint nodes and inverse bind matrices;
   check the bind pose is the rest pose (joint world matrix @ IBM = I), so the positions are
   used as stored (metres).
2. weld vertices with identical positions (1,360 -> 1,159), check a closed, oriented,
   vertex-manifold mesh with Euler characteristic 2 and positive signed volume (the winding
   is reversed if the volume comes out negative); average the skin weights of merged glTF
   vertices and renormalise the rows.
3. skeleton from the joint names (wrist; thumb metacarpal..tip; index, middle, ring, pinky
   metacarpal..tip), rest positions = joint world translations, frames Q_b = joint world
   rotations turned by pi about local Z (WebXR +Y is out of the back of the hand; ours is
   out of the palm so that positive rotation about X is flexion); the conventions are
   verified numerically here and the build fails if they do not hold.
4. DOF table and limits: src/handstudio/engine/model/joint_limits.py.
5. rings C_b (eq. 15-16), see `joint_rings`.
6. control vertices V = A^-1 V_source with A = engine.surface.loop.limit_matrix, so the
   limit surface interpolates the source vertices; the limit surface's distance to the
   source mesh is measured both ways and stored in meta["limit_to_source_mm"].
"""
from __future__ import annotations

import argparse
import hashlib
import json
import sys
from pathlib import Path

import numpy as np
import scipy.sparse.linalg as spla
from scipy.spatial.transform import Rotation

from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.model.hand_model import HandModel, save_model, validate_model
from handstudio.engine.model.joint_limits import CITATION, LIMIT_SOURCES, dof_table
from handstudio.engine.model.template import mesh_facts

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_SOURCE = ROOT / "src" / "handstudio" / "resources" / "source" / "right.glb"
DEFAULT_OUT = ROOT / "src" / "handstudio" / "resources" / "template_right.npz"

FINGERS = ("index", "middle", "ring", "pinky")
BONE_NAMES = (("wrist",)
              + ("thumb-metacarpal", "thumb-phalanx-proximal", "thumb-phalanx-distal",
                 "thumb-tip")
              + tuple(f"{f}-finger-{p}" for f in FINGERS
                      for p in ("metacarpal", "phalanx-proximal", "phalanx-intermediate",
                                "phalanx-distal", "tip")))

# WebXR frame -> template frame: rotate by pi about local Z (x -> -x, y -> -y).
_REAXIS = np.diag([-1.0, -1.0, 1.0])

AXIS_CONVENTION = (
    "Q[b][:, j] is local axis j of bone b in world coordinates (right hand). Local -Z runs "
    "along the bone from its joint towards its child (finger tip); local +Y points out of "
    "the palm side of the segment; X = Y x Z (radial for the fingers). The source's WebXR "
    "joint frames (-Z along the bone, +Y out of the back of the hand) are turned by pi about "
    "Z. DOF axis 0 (X) = flexion, positive curls towards the palm; axis 1 (Y) = "
    "abduction/deviation, positive towards local -X (ulnar for wrist and fingers, dorsal "
    "for the thumb). Two-DOF joints compose R_y(abd) R_x(flex). Zero = the rest pose.")


# ---------------------------------------------------------------------------------------
# 1. reading the glTF
# ---------------------------------------------------------------------------------------
_COMPONENT = {5120: np.int8, 5121: np.uint8, 5122: np.int16, 5123: np.uint16,
              5125: np.uint32, 5126: np.float32}
_NCOMP = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT4": 16}


def _accessor(gltf, blob: bytes, index: int, path) -> np.ndarray:
    """Accessor `index` as an (count, ncomp) float64 / int array (normalized ints -> [0,1])."""
    a = gltf.accessors[index]
    if a.bufferView is None or a.sparse is not None:
        raise HandStudioError(f"{path}: accessor {index} is sparse or has no buffer view")
    bv = gltf.bufferViews[a.bufferView]
    dtype = np.dtype(_COMPONENT[a.componentType]).newbyteorder("<")
    n = _NCOMP[a.type]
    start = (bv.byteOffset or 0) + (a.byteOffset or 0)
    stride = bv.byteStride or dtype.itemsize * n
    raw = np.frombuffer(blob, dtype=np.uint8, count=bv.byteLength, offset=bv.byteOffset or 0)
    rows = np.lib.stride_tricks.as_strided(
        np.frombuffer(blob, dtype=np.uint8, offset=start),
        shape=(a.count, dtype.itemsize * n), strides=(stride, 1))
    if (a.byteOffset or 0) + (a.count - 1) * stride + dtype.itemsize * n > len(raw):
        raise HandStudioError(f"{path}: accessor {index} runs past its buffer view")
    arr = np.ascontiguousarray(rows).view(dtype).reshape(a.count, n)
    if a.normalized and dtype.kind in "iu":
        arr = np.maximum(arr.astype(float) / np.iinfo(dtype).max, -1.0)
    return arr


def _node_matrix(node) -> np.ndarray:
    if node.matrix is not None:
        return np.asarray(node.matrix, float).reshape(4, 4).T   # glTF is column-major
    m = np.eye(4)
    if node.rotation is not None:
        m[:3, :3] = Rotation.from_quat(node.rotation).as_matrix()   # x y z w
    if node.scale is not None:
        m[:3, :3] = m[:3, :3] * np.asarray(node.scale, float)
    if node.translation is not None:
        m[:3, 3] = node.translation
    return m


def _world_matrices(gltf) -> list:
    parent = {}
    for i, n in enumerate(gltf.nodes):
        for c in n.children or []:
            parent[c] = i
    cache = {}

    def world(i):
        if i not in cache:
            local = _node_matrix(gltf.nodes[i])
            cache[i] = local if i not in parent else world(parent[i]) @ local
        return cache[i]
    return [world(i) for i in range(len(gltf.nodes))]


def read_source(path) -> dict:
    """Step 1: the skinned mesh and joints of a WebXR generic-hand glTF.

    Returns positions (N, 3), faces (T, 3), joints (N, 4) indices into `joint_names`,
    weights (N, 4), joint_names (J,), joint_world (J, 4, 4) world matrices of the joint
    nodes, joint_rotation (J, 3, 3), joint_translation (J, 3), and bind_error (max |world @
    IBM - I| over the joints).
    """
    import pygltflib

    path = Path(path)
    try:
        gltf = pygltflib.GLTF2().load(str(path))
        blob = gltf.binary_blob()
    except Exception as exc:
        raise HandStudioError(f"{path}: cannot read glTF ({exc})") from None
    if blob is None or len(gltf.meshes) != 1 or len(gltf.skins) != 1:
        raise HandStudioError(f"{path}: expected one binary glTF with one mesh and one skin")
    prim_list = gltf.meshes[0].primitives
    if len(prim_list) != 1 or (prim_list[0].mode not in (None, 4)):
        raise HandStudioError(f"{path}: expected one triangle primitive")
    prim = prim_list[0]
    at = prim.attributes
    if None in (at.POSITION, at.JOINTS_0, at.WEIGHTS_0, prim.indices):
        raise HandStudioError(f"{path}: the primitive lacks POSITION, JOINTS_0, WEIGHTS_0 "
                              "or indices")
    positions = _accessor(gltf, blob, at.POSITION, path).astype(float)
    faces = _accessor(gltf, blob, prim.indices, path).astype(np.int64).reshape(-1, 3)
    joints = _accessor(gltf, blob, at.JOINTS_0, path).astype(np.int64)
    weights = _accessor(gltf, blob, at.WEIGHTS_0, path).astype(float)
    skin = gltf.skins[0]
    world = _world_matrices(gltf)
    joint_world = np.array([world[j] for j in skin.joints])
    ibm = _accessor(gltf, blob, skin.inverseBindMatrices, path).reshape(-1, 4, 4)
    ibm = np.transpose(ibm, (0, 2, 1)).astype(float)                  # column-major -> rows
    bind_error = float(np.abs(joint_world @ ibm - np.eye(4)).max())
    mesh_nodes = [i for i, n in enumerate(gltf.nodes) if n.mesh == 0]
    # A skinned mesh is placed by its joints (glTF 2.0 ignores the mesh node's transform);
    # positions are in the bind space, which is world space when joint_world @ IBM = I.
    rot = joint_world[:, :3, :3]
    scale = np.linalg.norm(rot, axis=1)                               # column norms
    rotation = np.array([Rotation.from_matrix(r / s).as_matrix() for r, s in zip(rot, scale)])
    return {
        "positions": positions, "faces": faces, "joints": joints, "weights": weights,
        "joint_names": tuple(gltf.nodes[j].name for j in skin.joints),
        "joint_world": joint_world, "joint_rotation": rotation,
        "joint_translation": joint_world[:, :3, 3].copy(), "joint_scale_error":
        float(np.abs(scale - 1).max()), "bind_error": bind_error,
        "mesh_node_transform_error": float(max(
            [np.abs(world[i] - np.eye(4)).max() for i in mesh_nodes] or [0.0])),
    }


# ---------------------------------------------------------------------------------------
# 2. welding, topology checks, skin weights
# ---------------------------------------------------------------------------------------
def weld(positions: np.ndarray, faces: np.ndarray):
    """Merge vertices with identical positions, keeping first-occurrence order.

    Returns (V (M, 3), faces (T, 3) into V, owner (N,) welded index of each input vertex).
    """
    _, first, inverse = np.unique(positions, axis=0, return_index=True, return_inverse=True)
    inverse = inverse.reshape(-1)
    order = np.argsort(first, kind="stable")         # unique rows by first occurrence
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    owner = rank[inverse]
    V = positions[first[order]]
    return V, owner[faces], owner


def check_mesh(V: np.ndarray, faces: np.ndarray, path="mesh"):
    """Closed oriented 2-manifold with Euler characteristic 2; fix the winding if the
    signed volume is negative. Returns (faces, facts)."""
    facts = mesh_facts(faces, len(V), V)
    if not facts["manifold"] or facts["euler"] != 2 or facts["unused_vertices"]:
        raise HandStudioError(f"{path}: welded mesh is not a closed genus-0 2-manifold: {facts}")
    if facts["signed_volume"] < 0:
        faces = faces[:, ::-1].copy()
        facts = mesh_facts(faces, len(V), V)
    return faces, facts


def welded_weights(owner, joints, weights, n_welded, joint_to_bone) -> np.ndarray:
    """(M, B) skin weights: per welded vertex the mean of its glTF vertices' weight rows,
    each row renormalised to sum 1."""
    N = len(owner)
    B = int(max(joint_to_bone) + 1)
    dense = np.zeros((N, B))
    np.add.at(dense, (np.repeat(np.arange(N), joints.shape[1]),
                      np.asarray(joint_to_bone)[joints].reshape(-1)), weights.reshape(-1))
    out = np.zeros((n_welded, B))
    np.add.at(out, owner, dense)
    out /= np.bincount(owner, minlength=n_welded)[:, None]
    out[out < 1e-7] = 0.0                      # float32 crumbs of the exporter
    out /= out.sum(axis=1, keepdims=True)
    return out


# ---------------------------------------------------------------------------------------
# 3. skeleton
# ---------------------------------------------------------------------------------------
def parents_from_names(names) -> np.ndarray:
    """wrist -> *-metacarpal -> proximal -> [intermediate] -> distal -> tip."""
    index = {n: i for i, n in enumerate(names)}
    chain = ("metacarpal", "phalanx-proximal", "phalanx-intermediate", "phalanx-distal", "tip")
    parents = np.full(len(names), -1, dtype=np.int64)
    for i, n in enumerate(names):
        if n == "wrist":
            continue
        cut = n.index("-finger-") + len("-finger-") if "-finger-" in n else n.index("-") + 1
        prefix, part = n[:cut], n[cut:]
        k = chain.index(part)
        earlier = [prefix + c for c in chain[:k] if prefix + c in index]
        parents[i] = index[earlier[-1]] if earlier else index["wrist"]
    return parents


def children_of(parents) -> list:
    return [[c for c in range(len(parents)) if parents[c] == b] for b in range(len(parents))]


def bone_directions(L, parents) -> np.ndarray:
    """(B, 3) unit direction of each bone: to its (mean) child; tips continue the parent."""
    kids = children_of(parents)
    d = np.zeros_like(L)
    for b in range(len(L)):
        if kids[b]:
            d[b] = L[kids[b]].mean(axis=0) - L[b]
        else:
            d[b] = L[b] - L[parents[b]]
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def verify_conventions(L, Q, parents, names) -> dict:
    """Check the frame conventions numerically; raise if they do not hold.

    (a) bone direction in the joint frame is close to -Z, (b) local +Y of every finger
    segment points to the palm side (along the palm normal n = radial x distal, right
    hand), (c) a positive rotation about local X moves the child joint towards the palm
    (fingers, wrist: along n; thumb: closer to the little finger's MCP), (d) a positive
    rotation about local Y of a finger moves its child ulnarwards.
    Returns the figures for the metadata.
    """
    index = {n: i for i, n in enumerate(names)}
    kids = children_of(parents)
    distal = L[index["middle-finger-phalanx-proximal"]] - L[index["wrist"]]
    radial = L[index["index-finger-phalanx-proximal"]] - L[index["pinky-finger-phalanx-proximal"]]
    palm = np.cross(radial, distal)
    palm /= np.linalg.norm(palm)
    out = {"palm_normal_world": np.round(palm, 4).tolist()}
    worst_dir, worst_y = 1.0, 1.0
    for b in range(len(names)):
        if not kids[b]:
            continue
        c = kids[b][0] if b else index["middle-finger-metacarpal"]
        d = Q[b].T @ (L[c] - L[b])
        d /= np.linalg.norm(d)
        worst_dir = min(worst_dir, -d[2])
        if names[b].startswith("thumb") or b == 0:
            continue
        worst_y = min(worst_y, float(Q[b][:, 1] @ palm))
    out["min_cos_bone_vs_minus_z"] = round(float(worst_dir), 4)
    out["min_cos_finger_y_vs_palm_normal"] = round(float(worst_y), 4)
    if worst_dir < 0.9 or worst_y < 0.8:
        raise HandStudioError(f"joint frames do not follow the expected convention: {out}")
    pinky_mcp = L[index["pinky-finger-phalanx-proximal"]]
    t = 0.2
    for b in range(len(names)):
        if not kids[b] or names[b].endswith("metacarpal") and not names[b].startswith("thumb"):
            continue
        c = kids[b][0] if b else index["middle-finger-phalanx-proximal"]
        for axis in (0, 1):
            R = Q[b] @ Rotation.from_rotvec(t * np.eye(3)[axis]).as_matrix() @ Q[b].T
            moved = L[b] + R @ (L[c] - L[b])
            disp = moved - L[c]
            if axis == 0:
                if names[b].startswith("thumb"):
                    ok = np.linalg.norm(moved - pinky_mcp) < np.linalg.norm(L[c] - pinky_mcp)
                else:
                    ok = disp @ palm > 0
                if not ok:
                    raise HandStudioError(f"positive flexion of {names[b]} does not curl "
                                          "towards the palm")
            elif not names[b].startswith("thumb") and not disp @ radial < 0:
                raise HandStudioError(f"positive abduction of {names[b]} is not ulnar")
    out["flexion_check"] = "positive rotation about local X curls every joint towards the palm"
    return out


# ---------------------------------------------------------------------------------------
# 5. rings C_b around the joints, eq. (15)-(16)
# ---------------------------------------------------------------------------------------
def joint_rings(V, L, parents, weights, names, Q, sectors=12, min_size=6, min_weight=0.3):
    """For each bone b, the vertices C_b around its joint l_b, eq. (15)-(16).

    The ring is the surface's cross-section by the plane through l_b perpendicular to the
    bone direction d_b: candidates are the vertices whose skin weights on the bones local
    to the joint (b, its parent, its children) sum to at least `min_weight` (this keeps the
    neighbouring fingers out); around the bone axis the candidates are split into
    `sectors` equal angular sectors, and from each sector the vertex closest to the plane
    is taken if it lies within h_b = max(3 mm, 0.25 x the shorter adjacent segment).  So each
    ring encircles its joint.  Tips (no weight, no DOFs) get the ring of the finger pad
    around the tip joint (their parent's weights), the wrist the cross-section through
    the wrist joint (wrist and metacarpal weights).
    Returns (ring_index (R,), ring_offsets (B + 1,)).
    """
    d = bone_directions(L, parents)
    kids = children_of(parents)
    rings = []
    for b in range(len(L)):
        local = [b] + ([int(parents[b])] if parents[b] >= 0 else []) + kids[b]
        cand = np.flatnonzero(weights[:, local].sum(axis=1) >= min_weight)
        seg = [np.linalg.norm(L[c] - L[b]) for c in kids[b]]
        if parents[b] >= 0:
            seg.append(np.linalg.norm(L[b] - L[parents[b]]))
        h = max(3e-3, 0.25 * float(min(seg)))
        x = V[cand] - L[b]
        s = x @ d[b]
        e1 = Q[b][:, 0] - (Q[b][:, 0] @ d[b]) * d[b]
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(d[b], e1)
        sector = np.floor((np.arctan2(x @ e2, x @ e1) + np.pi) / (2 * np.pi) * sectors)
        sector = np.clip(sector.astype(int), 0, sectors - 1)
        ring = []
        for k in range(sectors):
            inside = np.flatnonzero((sector == k) & (np.abs(s) < h))
            if len(inside):
                ring.append(int(cand[inside[np.argmin(np.abs(s[inside]))]]))
        if len(ring) < min_size:
            raise HandStudioError(f"bone {names[b]}: joint ring has only {len(ring)} vertices")
        rings.append(np.sort(np.array(ring, np.int64)))
    offsets = np.concatenate([[0], np.cumsum([len(r) for r in rings])]).astype(np.int64)
    return np.concatenate(rings).astype(np.int64), offsets


# ---------------------------------------------------------------------------------------
# 6. control vertices and the limit surface's distance to the source
# ---------------------------------------------------------------------------------------
def solve_control_vertices(faces, V_source):
    """Control vertices whose Loop limit positions are the source vertices: A V = V_src."""
    from handstudio.engine.surface.loop import limit_matrix

    A = limit_matrix(faces, len(V_source)).tocsc()
    V = spla.splu(A).solve(np.ascontiguousarray(V_source))
    residual = float(np.abs(A @ V - V_source).max())
    return V, residual


def limit_distance_mm(V_ctrl, faces, V_source, weights=None, level=4, n_samples=200_000,
                      seed=0) -> dict:
    """Distance between the Loop limit surface of V_ctrl and the source triangle mesh (mm).

    Limit-mesh vertices (level-`level` subdivision moved onto the limit surface) to their
    closest points on the source mesh, and `n_samples` area-uniform samples of the source
    (fixed seed) plus its vertices to the closest points on the limit mesh (libigl AABB
    point-mesh distance).
    """
    import igl

    from handstudio.engine.surface.loop import surface_for

    Aop, LF = surface_for(faces, len(V_ctrl)).limit_mesh_operator(level)[:2]
    LV = Aop @ V_ctrl
    LV = np.ascontiguousarray(LV, float)
    LF = np.ascontiguousarray(LF, np.int64)
    Fs = np.ascontiguousarray(faces, np.int64)
    Vs = np.ascontiguousarray(V_source, float)
    d1 = np.sqrt(igl.point_mesh_squared_distance(LV, Vs, Fs)[0])
    rng = np.random.default_rng(seed)
    tri = Vs[Fs]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    f = rng.choice(len(Fs), size=n_samples, p=area / area.sum())
    r1, r2 = rng.random(n_samples), rng.random(n_samples)
    flip = r1 + r2 > 1
    r1[flip], r2[flip] = 1 - r1[flip], 1 - r2[flip]
    pts = tri[f, 0] + r1[:, None] * (tri[f, 1] - tri[f, 0]) + r2[:, None] * (tri[f, 2] - tri[f, 0])
    pts = np.concatenate([pts, Vs])
    d2 = np.sqrt(igl.point_mesh_squared_distance(pts, LV, LF)[0])
    mm = 1e3
    extra = {}
    if weights is not None:   # split by the dominant skin bone: wrist stump (bone 0) vs rest
        w1 = np.argmax(Aop @ weights, axis=1) == 0
        ws = np.einsum("qk,qkb->qb", np.stack([1 - r1 - r2, r1, r2], 1), weights[Fs[f]])
        w2 = np.concatenate([np.argmax(ws, axis=1) == 0, np.argmax(weights, axis=1) == 0])
        extra = {"max_wrist_region": round(float(max(d1[w1].max(), d2[w2].max()) * mm), 6),
                 "max_outside_wrist_region": round(float(max(d1[~w1].max(), d2[~w2].max())
                                                         * mm), 6)}
    return {**extra,
        "mean": round(float(np.concatenate([d1, d2]).mean() * mm), 6),
        "max": round(float(max(d1.max(), d2.max()) * mm), 6),
        "limit_to_source_mean": round(float(d1.mean() * mm), 6),
        "limit_to_source_max": round(float(d1.max() * mm), 6),
        "source_to_limit_mean": round(float(d2.mean() * mm), 6),
        "source_to_limit_max": round(float(d2.max() * mm), 6),
        "method": (f"Loop limit mesh at subdivision level {level} ({len(LV)} vertices moved "
                   "onto the limit surface) vs the welded source triangle mesh, both ways: "
                   "limit vertices -> closest source point, and "
                   f"{n_samples} area-uniform source samples (seed {seed}) plus the source "
                   "vertices -> closest limit-mesh point (igl.point_mesh_squared_distance); "
                   "mean over all those distances, max = the larger one-sided maximum; "
                   "regions by the dominant skin bone (wrist = the cut forearm stump)"),
    }


# ---------------------------------------------------------------------------------------
# the whole build
# ---------------------------------------------------------------------------------------
def build(source=DEFAULT_SOURCE, measure=True) -> tuple:
    """Steps 1-6. Returns (HandModel, report dict)."""
    source = Path(source)
    data = read_source(source)
    if data["bind_error"] > 1e-5:
        raise HandStudioError(f"{source}: bind pose differs from the rest pose "
                              f"(|world @ IBM - I| = {data['bind_error']:.2e})")
    # 2. weld + topology + weights
    Vsrc, faces, owner = weld(data["positions"], data["faces"])
    faces, facts = check_mesh(Vsrc, faces, source)
    jnames = data["joint_names"]
    if sorted(jnames) != sorted(BONE_NAMES):
        raise HandStudioError(f"{source}: joints {jnames} are not the 25 WebXR hand joints")
    joint_to_bone = [BONE_NAMES.index(n) for n in jnames]
    W = welded_weights(owner, data["joints"], data["weights"], len(Vsrc), joint_to_bone)
    # 3. skeleton
    order = [jnames.index(n) for n in BONE_NAMES]
    L = data["joint_translation"][order]
    Q = data["joint_rotation"][order] @ _REAXIS
    parents = parents_from_names(BONE_NAMES)
    conv = verify_conventions(L, Q, parents, BONE_NAMES)
    # 4. DOFs
    dof_names, dof_bone, dof_axis, lo, hi, dof_src = dof_table(BONE_NAMES)
    # 5. rings
    ring_index, ring_offsets = joint_rings(Vsrc, L, parents, W, BONE_NAMES, Q)
    # 6. control vertices
    V_ctrl, residual = solve_control_vertices(faces, Vsrc)
    sha = hashlib.sha256(source.read_bytes()).hexdigest()
    meta = {
        "name": "HandStudio template (right hand)",
        "source": {"file": source.name, "sha256": sha,
                   "origin": "W3C immersive-web webxr-input-profiles, generic-hand right.glb",
                   "licence": "MIT, Copyright (c) 2019 Amazon (handstudio/resources/LICENSE-template.md)"},
        "builder": "python -m tools.build_template",
        "units": "m",
        "source_vertices": int(len(data["positions"])),
        "source_checks": {
            "bind_pose_error": float(f"{data['bind_error']:.3e}"),
            "joint_scale_error": float(f"{data['joint_scale_error']:.3e}"),
            "mesh_node_transform_error": data["mesh_node_transform_error"],
            "note": "joint world matrix @ inverse bind matrix = I, so the stored positions "
                    "are the rest pose in world coordinates (glTF ignores a skinned mesh "
                    "node's own transform; here it is the identity anyway)"},
        "mesh": {k: facts[k] for k in ("n_vertices", "n_faces", "n_edges", "euler",
                                       "closed", "manifold")},
        "signed_volume_m3": round(facts["signed_volume"], 12),
        "control_vertices": "solved so the Loop limit positions equal the welded source "
                            "vertices (limit_matrix(faces, M) @ V = V_source)",
        "limit_residual_m": float(f"{residual:.3e}"),
        "axis_convention": AXIS_CONVENTION,
        "convention_checks": conv,
        "joint_limits": CITATION,
        "joint_limit_sources": LIMIT_SOURCES,
        "dof_sources": dict(zip(dof_names, dof_src)),
        "rings": "per joint, the vertex closest to the plane through the joint "
                 "perpendicular to its bone in each of 12 angular sectors around the bone "
                 "(within max(3 mm, 0.25 x the shorter adjacent segment) of the plane), among "
                 "vertices weighted >= 0.3 to the joint's own, parent and child bones; "
                 "tips: the "
                 "finger pad around the tip joint (tools/build_template.py joint_rings)",
        "skin_weights": "source JOINTS_0/WEIGHTS_0 averaged over welded vertices, rows "
                        "renormalised",
    }
    model = HandModel(
        faces=faces.astype(np.int64), V=V_ctrl[None].astype(float), L=L[None].astype(float),
        weights=W, bone_names=BONE_NAMES, parents=parents, Q=Q,
        dof_names=dof_names, dof_bone=np.array(dof_bone, np.int64),
        dof_axis=np.array(dof_axis, np.int64), theta_min=np.array(lo, float),
        theta_max=np.array(hi, float), ring_index=ring_index, ring_offsets=ring_offsets,
        side="right", meta=meta)
    if measure:
        meta["limit_to_source_mm"] = limit_distance_mm(V_ctrl, faces, Vsrc, W)
    validate_model(model, "template")
    report = {"M": int(len(Vsrc)), "T": int(len(faces)), "B": len(BONE_NAMES),
              "D": len(dof_names), "residual_m": residual, "sha256": sha,
              "ring_sizes": np.diff(ring_offsets).tolist(),
              "limit_to_source_mm": meta.get("limit_to_source_mm"),
              "bind_error": data["bind_error"], "conventions": conv}
    return model, report


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tools.build_template", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--source", default=str(DEFAULT_SOURCE), help="the source right.glb")
    ap.add_argument("--out", default=str(DEFAULT_OUT), help="the template .npz to write")
    ap.add_argument("--quiet", action="store_true", help="print nothing")
    args = ap.parse_args(argv)
    try:
        model, report = build(args.source)
    except HandStudioError as exc:
        print(f"build_template: {exc}", file=sys.stderr)
        return 1
    save_model(model, args.out)
    if not args.quiet:
        d = report["limit_to_source_mm"]
        print(f"wrote {args.out}: M={report['M']} control vertices, T={report['T']} "
              f"triangles, B={report['B']} bones, D={report['D']} DOFs")
        print(f"limit surface vs source mesh: mean {d['mean']:.4f} mm, max {d['max']:.4f} mm "
              f"(limit->source mean {d['limit_to_source_mean']:.4f} / max "
              f"{d['limit_to_source_max']:.4f}; source->limit mean "
              f"{d['source_to_limit_mean']:.4f} / max {d['source_to_limit_max']:.4f})")
        print(f"max in the wrist-stump region {d['max_wrist_region']:.4f} mm, elsewhere "
              f"{d['max_outside_wrist_region']:.4f} mm")
        print(f"limit positions reproduce the source vertices to {report['residual_m']:.2e} m")
        print("ring sizes:", report["ring_sizes"])
        print(json.dumps(report["conventions"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
