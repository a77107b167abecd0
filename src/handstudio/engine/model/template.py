"""The template hand (K = 1) and its mirror image, docs/method.md section 5 "Template".

`load_template("right")` reads src/handstudio/resources/template_right.npz, which `python -m
tools.build_template` derives from src/handstudio/resources/source/right.glb (the W3C webxr-input-profiles
"generic-hand", MIT; notice in src/handstudio/resources/LICENSE-template.md).  `load_template("left")` is
`mirror_model` of the right hand.

What the template holds (see the build script for how each piece is made):
    faces, V[0]   the welded, closed genus-0 control mesh (1,159 vertices, 2,314 triangles,
                  counter-clockwise seen from outside); V[0] are control vertices solved so
                  that the Loop *limit surface* passes through the source mesh's vertices.
    L[0]          rest joint positions = the glTF joint nodes' world translations (m).
    Q             joint frames: local -Z along the bone towards the tip, local +Y out of the
                  palm side, X = Y x Z (src/handstudio/engine/model/joint_limits.py gives the DOF meanings).
    weights       JOINTS_0 / WEIGHTS_0 of the source, averaged over welded vertices.
    DOF table     src/handstudio/engine/model/joint_limits.py, with anatomical limits and their sources.
    rings C_b     eq. (15)-(16), vertex rings around each joint.

Mirroring (right <-> left), S = diag(-1, 1, 1), a reflection of world x:
    V_k -> V_k S, L_k -> L_k S (every basis component, the offsets too, since S is linear),
    faces: winding reversed (a reflection turns counter-clockwise into clockwise),
    Q_b -> S Q_b S F with F = diag(1, -1, -1) (a rotation by pi about local X).
S Q_b S alone is a rotation (det +1) and, since S R_x(t) S = R_x(t) but S R_y(t) S =
R_y(-t), it would keep flexion but flip the sense of abduction.  The extra F (F R_x(t) F =
R_x(t), F R_y(t) F = R_y(-t), F R_z(t) F = R_z(-t)) undoes that flip, so for every joint
DOF the *same* angle gives the mirror-image pose, the DOF table and its limits are
identical on both hands, and positive abduction means "towards the little finger" on
either hand.  On the left hand the bone therefore runs along local +Z and local +Y points
out of the back of the hand.  The global DOFs live in world coordinates: the mirror of a
right-hand pose (r, t) is the left-hand pose (rx, -ry, -rz, -tx, ty, tz)
(`mirror_pose`).  Skin weights, rings and names are unchanged; mirroring twice is the
identity.
"""
from __future__ import annotations

import functools
from dataclasses import replace
from importlib import resources as _resources

import numpy as np

from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.model.hand_model import HandModel, load_model

TEMPLATE_FILES = {"right": "template_right.npz"}
_S = np.diag([-1.0, 1.0, 1.0])
_F = np.diag([1.0, -1.0, -1.0])


def template_path(side: str = "right"):
    """Location of the shipped right-hand template file (an importlib Traversable)."""
    if side != "right":
        raise HandStudioError(f"template: only the right hand is stored (got side={side!r}); "
                              "use load_template('left') for its mirror")
    return _resources.files("handstudio.resources").joinpath(TEMPLATE_FILES["right"])


@functools.lru_cache(maxsize=2)
def _load_cached(side: str) -> HandModel:
    if side == "right":
        with _resources.as_file(template_path("right")) as p:
            return load_model(p)
    return mirror_model(_load_cached("right"))


def load_template(side: str = "right") -> HandModel:
    """The template hand (K = 1) for side "right" or "left" (the mirror of the right).

    Cached: repeated calls return the same (frozen) HandModel; do not modify its arrays
    in place (use dataclasses.replace / HandModel.with_basis for variants).
    """
    if side not in ("right", "left"):
        raise HandStudioError(f"template: side must be 'right' or 'left', got {side!r}")
    return _load_cached(side)


def mirror_model(model: HandModel) -> HandModel:
    """The mirror-image hand (right <-> left), see the module docstring.

    Works for any K: V (K, M, 3) and L (K, B, 3) have x negated, faces (T, 3) reversed,
    Q (B, 3, 3) -> S Q S F.  DOF table, weights, rings and names are kept.
    """
    V = model.V * np.array([-1.0, 1.0, 1.0])
    L = model.L * np.array([-1.0, 1.0, 1.0])
    faces = model.faces[:, ::-1].copy()
    Q = np.einsum("ij,bjk,kl->bil", _S, model.Q, _S @ _F)   # S Q_b S F for every bone b
    meta = dict(model.meta)
    if meta.get("mirrored_from"):
        meta.pop("mirrored_from")
    else:
        meta["mirrored_from"] = model.side
    side = "left" if model.side == "right" else "right"
    return replace(model, V=V, L=L, faces=faces, Q=Q, side=side, meta=meta)


def mirror_pose(theta: np.ndarray) -> np.ndarray:
    """The pose of the mirrored model that gives the mirror image of pose `theta`.

    theta : (..., D). Joint angles are unchanged (see module docstring); the global
    rotation vector r -> (rx, -ry, -rz) (S R(r) S = R(S r det S)) and translation
    t -> (-tx, ty, tz).
    """
    theta = np.array(theta, dtype=float, copy=True)
    theta[..., 1:4] *= -1.0          # ry, rz, tx
    return theta


def mesh_facts(faces: np.ndarray, n_vertices: int, vertices: np.ndarray | None = None) -> dict:
    """Topological facts of a triangle mesh.

    faces : (T, 3) int, vertices : (M, 3) float or None.
    Returns a dict: n_vertices, n_faces, n_edges, euler (V - E + F over used vertices),
    closed (every edge has two faces), edge_manifold (no edge with more than two faces),
    oriented (every directed edge occurs once, so neighbouring faces agree),
    vertex_manifold (the faces around every vertex form one fan), manifold (all of them),
    unused_vertices, degenerate_faces, and if vertices are given signed_volume (m^3;
    > 0 means the faces are counter-clockwise seen from outside: normals point out).
    """
    faces = np.asarray(faces, dtype=np.int64)
    T = len(faces)
    directed = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    degenerate = int(np.sum((faces[:, 0] == faces[:, 1]) | (faces[:, 1] == faces[:, 2])
                            | (faces[:, 2] == faces[:, 0])))
    und = np.sort(directed, axis=1)
    uedges, ucount = np.unique(und, axis=0, return_counts=True)
    dedges, dcount = np.unique(directed, axis=0, return_counts=True)
    closed = bool(np.all(ucount == 2))
    edge_manifold = bool(np.all(ucount <= 2))
    oriented = bool(np.all(dcount == 1))
    used = np.unique(faces)
    # vertex fans: at each corner (a, b, c) of vertex a, the link goes b -> c; the fan is one
    # cycle iff following "next" from any neighbour visits all of a's neighbours.
    vertex_manifold = closed and oriented and degenerate == 0
    if vertex_manifold:
        corners = np.concatenate([faces[:, [0, 1, 2]], faces[:, [1, 2, 0]], faces[:, [2, 0, 1]]])
        order = np.argsort(corners[:, 0], kind="stable")
        corners = corners[order]
        starts = np.searchsorted(corners[:, 0], np.arange(n_vertices + 1))
        for v in used:
            fan = corners[starts[v]:starts[v + 1]]
            nxt = dict(zip(fan[:, 1].tolist(), fan[:, 2].tolist()))
            if len(nxt) != len(fan):
                vertex_manifold = False
                break
            start = cur = int(fan[0, 1])
            steps, ok = 0, False
            while steps <= len(fan):
                cur = nxt.get(cur)
                steps += 1
                if cur is None:
                    break
                if cur == start:
                    ok = steps == len(fan)
                    break
            if not ok:
                vertex_manifold = False
                break
    facts = {
        "n_vertices": int(n_vertices), "n_faces": int(T), "n_edges": int(len(uedges)),
        "euler": int(len(used) - len(uedges) + T), "closed": closed,
        "edge_manifold": edge_manifold, "oriented": oriented,
        "vertex_manifold": bool(vertex_manifold),
        "manifold": bool(closed and edge_manifold and oriented and vertex_manifold),
        "unused_vertices": int(n_vertices - len(used)), "degenerate_faces": degenerate,
    }
    if vertices is not None:
        facts["signed_volume"] = signed_volume(vertices, faces)
    return facts


def signed_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Volume enclosed by a closed mesh (m^3), positive for outward (CCW) orientation."""
    v = np.asarray(vertices, float)[np.asarray(faces)]
    return float(np.einsum("ij,ij->i", v[:, 0], np.cross(v[:, 1], v[:, 2])).sum() / 6.0)


__all__ = ["load_template", "mirror_model", "mirror_pose", "mesh_facts", "signed_volume",
           "template_path"]
