"""A reader of the GLB files engine.files.export writes, for the tests and benchmarks only
(moved out of the exporter: production code never reads a GLB back).

    read_glb_arrays(data) -> plain numpy arrays of the mesh, skin, nodes and animation
    skin_glb_vertices(arrays, animated=True) -> linear blend skinning from those arrays
    world_matrices(node_parent, node_local) -> each node's world transform
    accessor_array(doc, blob, i) -> accessor i of a pygltflib document as an array

The skinning is computed from the file's own arrays (its inverse bind matrices, node
transforms and first animation key), so a test comparing it with the engine's posed
mesh checks the file as an importer (Blender, three.js) would see it.
"""
from __future__ import annotations

import numpy as np

from handstudio.engine.core.errors import HandStudioError

_FLOAT, _USHORT, _UINT = 5126, 5123, 5125


def _quat(R: np.ndarray) -> list:
    """Unit quaternion [x, y, z, w] (glTF order) of a rotation matrix (3, 3)."""
    from scipy.spatial.transform import Rotation

    return [float(x) for x in Rotation.from_matrix(np.asarray(R, float)).as_quat()]


def accessor_array(doc, data: bytes, i: int) -> np.ndarray:
    acc = doc.accessors[i]
    view = doc.bufferViews[acc.bufferView]
    dt = {_FLOAT: np.float32, _USHORT: np.uint16, _UINT: np.uint32, 5121: np.uint8}[acc.componentType]
    ncomp = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT4": 16}[acc.type]
    start = (view.byteOffset or 0) + (acc.byteOffset or 0)
    a = np.frombuffer(data, dt, count=acc.count * ncomp, offset=start)
    return a.reshape(acc.count, ncomp) if ncomp > 1 else a



def read_glb_arrays(data: bytes) -> dict:
    """Read back what write_glb wrote (for checks and the app): plain numpy arrays.

    Returns positions (N, 3), normals (N, 3), joints (N, 4), weights (N, 4), indices
    (F, 3), inverse_bind (J, 4, 4) (row-major), joint_nodes (J,), node_parent (n_nodes,)
    (-1 for roots), node_local (n_nodes, 4, 4) rest TRS, animation {node: {path: values}}
    (first keyframe of the first animation), extras.
    """
    import pygltflib as g

    try:
        doc = g.GLTF2.load_from_bytes(data)
        blob = doc.binary_blob()
        prim = doc.meshes[0].primitives[0]
        skin = doc.skins[0]
    except Exception as exc:  # noqa: BLE001
        raise HandStudioError(f"not a readable GLB ({exc})") from None
    out = {
        "positions": accessor_array(doc, blob, prim.attributes.POSITION).astype(float),
        "normals": accessor_array(doc, blob, prim.attributes.NORMAL).astype(float),
        "joints": accessor_array(doc, blob, prim.attributes.JOINTS_0).astype(np.int64),
        "weights": accessor_array(doc, blob, prim.attributes.WEIGHTS_0).astype(float),
        "indices": accessor_array(doc, blob, prim.indices).astype(np.int64).reshape(-1, 3),
        "inverse_bind": np.transpose(
            accessor_array(doc, blob, skin.inverseBindMatrices).astype(float).reshape(-1, 4, 4),
            (0, 2, 1)),
        "joint_nodes": np.array(skin.joints, np.int64),
        "extras": doc.extras or {},
    }
    n = len(doc.nodes)
    parent = -np.ones(n, np.int64)
    local = np.tile(np.eye(4), (n, 1, 1))
    for i, node in enumerate(doc.nodes):
        for c in node.children or []:
            parent[c] = i
        local[i] = _trs_matrix(node.translation, node.rotation, node.scale, node.matrix)
    out["node_parent"], out["node_local"] = parent, local
    anim = {}
    if doc.animations:
        a = doc.animations[0]
        for ch in a.channels:
            vals = accessor_array(doc, blob, a.samplers[ch.sampler].output).astype(float)
            anim.setdefault(ch.target.node, {})[ch.target.path] = vals.reshape(-1)[:4 if ch.target.path == "rotation" else 3]
    out["animation"] = anim
    return out


def _trs_matrix(t=None, r=None, s=None, matrix=None) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    if matrix is not None:
        return np.array(matrix, float).reshape(4, 4).T
    M = np.eye(4)
    if r is not None:
        M[:3, :3] = Rotation.from_quat(np.asarray(r, float)).as_matrix()
    if s is not None:
        M[:3, :3] = M[:3, :3] * np.asarray(s, float)[None]
    if t is not None:
        M[:3, 3] = t
    return M


def world_matrices(parent: np.ndarray, local: np.ndarray) -> np.ndarray:
    n = len(parent)
    W = np.zeros_like(local)
    done = np.zeros(n, bool)

    def get(i):
        if not done[i]:
            W[i] = local[i] if parent[i] < 0 else get(parent[i]) @ local[i]
            done[i] = True
        return W[i]

    for i in range(n):
        get(i)
    return W


def skin_glb_vertices(arrays: dict, animated: bool = True) -> np.ndarray:
    """Linear blend skinning computed from a GLB's own arrays (read_glb_arrays):
    p = sum_j w_j W_j IBM_j x with W_j the joints' world matrices (after the first keyframe
    of the animation when `animated`). Returns (N, 3) in glTF axes."""
    local = arrays["node_local"].copy()
    if animated:
        for node, ch in arrays["animation"].items():
            local[node] = _trs_matrix(ch.get("translation", local[node][:3, 3]),
                                      ch.get("rotation", _quat(local[node][:3, :3])))
    W = world_matrices(arrays["node_parent"], local)
    Jm = W[arrays["joint_nodes"]] @ arrays["inverse_bind"]          # (J, 4, 4)
    X = np.c_[arrays["positions"], np.ones(len(arrays["positions"]))]
    out = np.zeros((len(X), 3))
    for k in range(arrays["joints"].shape[1]):
        Mk = Jm[arrays["joints"][:, k]]                              # (N, 4, 4)
        out += arrays["weights"][:, k, None] * np.einsum("nij,nj->ni", Mk[:, :3, :], X)
    return out
