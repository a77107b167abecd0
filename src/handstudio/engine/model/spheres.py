"""Collision spheres along the bones of a hand: the geometry of the interpenetration term
(engine.solve.priors.collision_prior) that keeps fingers in contact from passing through
each other or through the palm, as sphere-mesh hand trackers do.

Every bone b with one child c and a joint DOF of its own or of a parent in its finger
(the five metacarpals, the phalanges; not the wrist, whose children fan out) is a segment
from joint b to joint c of the skeleton L(beta). A segment carries n spheres at fractions
s_k = (k + 1/2) / n of its length; sphere k's centre in pose theta is

    c_k = (1 - s_k) J_b(theta, beta) + s_k J_c(theta, beta)

with J the posed joints (eq. 5-6): a point fixed to bone b, since J_c = A_b [l_c; 1]. Its
radius is `shrink` times the median distance from the segment's axis of the mean mesh's
control vertices skinned mostly to b whose projection falls in the sphere's stretch of the
segment (the finger's half thickness there), times beta_1 (the first shape coefficient is
the hand's overall size; beta_1 = 1 at the mean):

    r_k(beta) = beta_1 r0_k.

A pair of spheres is tested when they lie on different segments that are neither the same
rigid part (no joint DOF between them: the four palm metacarpals and the wrist) nor parent
and child (they share a joint), that are not the thumb's metacarpal and the palm (the
thenar is soft tissue pressed against the palm, which spheres cannot tell apart), and that
do not already overlap in the rest pose (the open hand: fingers side by side at the
knuckles). Its penetration is p = r_i + r_j - |c_i - c_j| (> 0: overlapping).
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np

from handstudio.engine.model.hand_model import HandModel
from handstudio.engine.model.kinematics import posed_joints

SPHERES_PER_SEGMENT = 3
PALM_SPHERES = 4          # spheres along each metacarpal (the palm is longer than a phalanx)
SHRINK = 0.85             # radius = SHRINK x the median skin distance from the bone's axis
REST_MARGIN_M = 5e-4      # pairs closer than this to touching in the rest pose are not tested


@dataclass(frozen=True, eq=False)
class CollisionSpheres:
    """The spheres of a model (module docstring).

    joint_a, joint_b : (S,) int64   the segment's joints (bone b and its child c)
    s                : (S,) float   position along the segment, 0 at joint_a
    radius0          : (S,) float   radius at beta_1 = 1 (m)
    segment          : (S,) int64   the bone b the sphere belongs to
    pairs            : (P, 2) int64 the sphere pairs tested, i < j
    """

    joint_a: np.ndarray
    joint_b: np.ndarray
    s: np.ndarray
    radius0: np.ndarray
    segment: np.ndarray
    pairs: np.ndarray

    @property
    def n_spheres(self) -> int:
        return int(len(self.s))

    def centres(self, joints: np.ndarray) -> np.ndarray:
        """(S, 3) sphere centres from posed joints (B, 3)."""
        s = self.s[:, None]
        return (1.0 - s) * joints[self.joint_a] + s * joints[self.joint_b]

    def radii(self, beta) -> np.ndarray:
        """(S,) radii for shape beta (K,): beta_1 r0."""
        return float(np.asarray(beta, float).reshape(-1)[0]) * self.radius0

    def penetrations(self, joints: np.ndarray, beta) -> np.ndarray:
        """(P,) r_i + r_j - |c_i - c_j| of every tested pair (> 0: overlapping)."""
        c = self.centres(joints)
        r = self.radii(beta)
        i, j = self.pairs[:, 0], self.pairs[:, 1]
        return r[i] + r[j] - np.linalg.norm(c[i] - c[j], axis=1)


def _rigid_part(model: HandModel) -> np.ndarray:
    """(B,) int64: the bone each bone moves rigidly with (itself if it has a joint DOF,
    else its parent's part): bones of one part never move relative to each other."""
    has_dof = np.zeros(model.n_bones, bool)
    b = np.asarray(model.dof_bone)
    has_dof[b[b >= 0]] = True
    part = np.arange(model.n_bones)
    for k in range(model.n_bones):              # parents come before children
        p = int(model.parents[k])
        if p >= 0 and not has_dof[k]:
            part[k] = part[p]
    return part


_CACHE: dict = {}
_CACHE_SIZE = 16


def collision_spheres(model: HandModel) -> CollisionSpheres:
    """The model's CollisionSpheres (module docstring), built from its mean mesh V[0],
    skeleton L[0] and skin weights; cached per model content."""
    h = hashlib.sha1()
    for a in (model.V[0], model.L[0], model.weights, model.parents, model.dof_bone):
        h.update(np.ascontiguousarray(a).tobytes())
    key = h.hexdigest()
    sph = _CACHE.get(key)
    if sph is None:
        sph = _build(model)
        if len(_CACHE) >= _CACHE_SIZE:
            _CACHE.pop(next(iter(_CACHE)))
        _CACHE[key] = sph
    return sph


def _build(model: HandModel) -> CollisionSpheres:
    V, L, W = model.V[0], model.L[0], model.weights
    parents = np.asarray(model.parents)
    children = [np.flatnonzero(parents == b) for b in range(model.n_bones)]
    part = _rigid_part(model)
    owner = np.argmax(W, axis=1)
    ja, jb, ss, rr, seg = [], [], [], [], []
    for b in range(model.n_bones):
        if parents[b] < 0 or len(children[b]) != 1:
            continue                             # the wrist (root) and the tips
        c = int(children[b][0])
        a_pt, b_pt = L[b], L[c]
        axis = b_pt - a_pt
        length = float(np.linalg.norm(axis))
        if length < 1e-6:
            continue
        e = axis / length
        mine = np.flatnonzero(owner == b)
        if len(mine) == 0:
            continue
        d = V[mine] - a_pt
        t = d @ e / length
        radial = np.linalg.norm(d - np.outer(d @ e, e), axis=1)
        n = PALM_SPHERES if part[b] == part[0] else SPHERES_PER_SEGMENT
        for k in range(n):
            lo, hi = k / n, (k + 1) / n
            sel = (t >= lo) & (t < hi)
            if sel.sum() < 3:
                sel = np.abs(t - (k + 0.5) / n) < 0.5
            if sel.sum() < 3:
                continue
            ja.append(b)
            jb.append(c)
            ss.append((k + 0.5) / n)
            rr.append(SHRINK * float(np.median(radial[sel])))
            seg.append(b)
    ja, jb = np.array(ja, np.int64), np.array(jb, np.int64)
    ss, rr, seg = np.array(ss), np.array(rr), np.array(seg, np.int64)
    sph = CollisionSpheres(ja, jb, ss, rr, seg, np.zeros((0, 2), np.int64))
    # the pairs: different segments, not one rigid part, not parent and child, apart at rest
    J0 = posed_joints(model, model.zero_pose(), model.default_beta())
    c0 = sph.centres(J0)
    r0 = sph.radii(model.default_beta())
    S = len(ss)
    i, j = np.triu_indices(S, 1)
    si, sj = seg[i], seg[j]
    keep = (si != sj) & (part[si] != part[sj])
    keep &= (parents[si] != sj) & (parents[sj] != si)
    # the thenar (the thumb's metacarpal) is flesh against the palm: spheres do not tell
    # it from the palm's, and open hands fitted to real frames press them 2-5 mm together
    palm = part[0]
    thumb_base = [b for b in range(model.n_bones)
                  if part[b] != palm and part[parents[b]] == palm and parents[b] >= 0
                  and str(model.bone_names[b]).startswith("thumb")]
    for tb in thumb_base:
        keep &= ~(((si == tb) & (part[sj] == palm)) | ((sj == tb) & (part[si] == palm)))
    gap = np.linalg.norm(c0[i] - c0[j], axis=1) - r0[i] - r0[j]
    keep &= gap > REST_MARGIN_M
    pairs = np.stack([i[keep], j[keep]], axis=1).astype(np.int64)
    return CollisionSpheres(ja, jb, ss, rr, seg, pairs)
