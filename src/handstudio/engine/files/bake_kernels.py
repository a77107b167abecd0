"""Compiled (numba) per-vertex kernels of the baked glTF hand (engine.files.export).

* `bake_points_kernel`: for Q surface coordinates, the limit-surface point, its unit normal
  and the limit of a per-vertex attribute (the skin weights), from ONE stencil per point
  (engine.surface.limit_kernels._point_weights): the same numbers as
  LoopSurface.evaluate(...).points / .normals and as the stencil applied to the attribute,
  without the (Q, M) limit operator or a (Q, S) stencil array in memory.
* `skin_top_kernel`: baked_skin_weights' reduction of each row of limit weights to n
  influences (rigid groups summed, the n largest kept, dropped weights handed to the
  nearest kept ancestor, renormalised), row by row, with no (Q, B) temporaries.

Both release the GIL and work on whatever rows they are given, so the caller can feed
them a chunk at a time.
"""
from __future__ import annotations

import numpy as np
from numba import njit

from handstudio.engine.surface.limit_kernels import _gather, _point_weights
from handstudio.engine.surface.loop import LoopSurface

_CC2 = LoopSurface.CHILD_CORNERS2


@njit(cache=True, nogil=True, inline="always")
def _slot_uv(slot, level):
    """(face0, v, w) of limit-mesh vertex slot 3 f + c at `level`, compiled: the numbers of
    LoopSurface.slot_coordinates (the corner's integer barycentrics carried up the splits,
    finest first, then divided by 2**level)."""
    f = slot // 3
    c = slot - 3 * f
    l0 = 1 if c == 0 else 0
    l1 = 1 if c == 1 else 0
    l2 = 1 if c == 2 else 0
    for lv in range(level):
        k = (f >> (2 * lv)) & 3
        n0 = l0 * _CC2[k, 0, 0] + l1 * _CC2[k, 1, 0] + l2 * _CC2[k, 2, 0]
        n1 = l0 * _CC2[k, 0, 1] + l1 * _CC2[k, 1, 1] + l2 * _CC2[k, 2, 1]
        n2 = l0 * _CC2[k, 0, 2] + l1 * _CC2[k, 1, 2] + l2 * _CC2[k, 2, 2]
        l0, l1, l2 = n0, n1, n2
    scale = float(2 ** level)
    return f >> (2 * level), l1 / scale, l2 / scale


@njit(cache=True, nogil=True)
def bake_points_kernel(slot, level, patch_idx, patch_val, patch_rot, C, exps, tabs, tab_off,
                       max_level, V1, A1, P, Nrm, Aout):
    """For the limit-mesh vertices with slots (Q,) at `level` (LoopSurface.limit_mesh_faces;
    their surface coordinates as LoopSurface.slot_coordinates): points P (Q, 3), unit
    normals Nrm (Q, 3) for level-1 control points V1 (M1, 3), and the attribute Aout
    (Q, C) = the stencil applied to A1 (M1, C) (its limit values)."""
    width = patch_idx.shape[1]
    oi = np.empty(width, np.int64); ow = np.empty(width)
    odw = np.empty((width, 2)); od2 = np.empty((width, 3))
    b = np.empty(12); bs = np.empty(12); bt = np.empty(12)
    bss = np.empty(12); bst = np.empty(12); btt = np.empty(12)
    m = np.empty(15); ms = np.empty(15); mt = np.empty(15)
    mss = np.empty(15); mst = np.empty(15); mtt = np.empty(15)
    nc = A1.shape[1]
    for q in range(slot.shape[0]):
        f, v, w = _slot_uv(slot[q], level)
        n = _point_weights(f, v, w, patch_idx, patch_val, patch_rot,
                           C, exps, tabs, tab_off, max_level, np.int64(1), oi, ow, odw, od2,
                           b, bs, bt, bss, bst, btt, m, ms, mt, mss, mst, mtt)
        px, py, pz, ux, uy, uz, vx, vy, vz = _gather(n, oi, ow, odw, V1)
        P[q, 0] = px; P[q, 1] = py; P[q, 2] = pz
        nx = uy * vz - uz * vy
        ny = uz * vx - ux * vz
        nz = ux * vy - uy * vx
        ln = (nx * nx + ny * ny + nz * nz) ** 0.5
        if ln > 0:
            nx /= ln; ny /= ln; nz /= ln
        Nrm[q, 0] = nx; Nrm[q, 1] = ny; Nrm[q, 2] = nz
        for k in range(nc):
            Aout[q, k] = 0.0
        for i in range(n):
            j = oi[i]
            wi = ow[i]
            if wi != 0.0:
                for k in range(nc):
                    Aout[q, k] += wi * A1[j, k]


@njit(cache=True, nogil=True)
def skin_top_kernel(Wb, groups, parents, n_keep, joints, w):
    """Reduce each row of Wb (Q, B) (limit skin weights, any sign) to n_keep influences.

    groups (B,): the bone each bone's weight is summed onto (identity: no grouping);
    parents (B,): the parent of each bone (-1: root), or an empty array for no hand-over.
    The n_keep largest (ties: the lower bone index, as a stable sort) are kept; with
    parents, each dropped weight (bones from the last to the first) goes to its parent if
    that one is kept, else up to the parent's own parent, and so on; the kept weights are
    then sorted (decreasing, stable) and divided by their sum; unused slots get joint 0.
    Writes joints (Q, n_keep), w (Q, n_keep); returns the number of rows whose kept
    weights sum to <= 0 (none were written meaningfully)."""
    Q, B = Wb.shape
    row = np.empty(B)
    dropped = np.empty(B)
    kept = np.empty(B, np.bool_)
    slot_of = np.empty(B, np.int64)
    top = np.empty(n_keep, np.int64)
    tw = np.empty(n_keep)
    hand_over = parents.shape[0] == B and n_keep < B
    bad = 0
    for q in range(Q):
        for k in range(B):
            row[k] = 0.0
        for k in range(B):
            x = Wb[q, k]
            if x < 0.0:
                x = 0.0
            row[groups[k]] += x
        # the n_keep largest, ties to the lower index (a stable sort of -row)
        for k in range(B):
            kept[k] = False
            slot_of[k] = -1
        for s in range(n_keep):
            best = -1
            for k in range(B):
                if slot_of[k] < 0 and (best < 0 or row[k] > row[best]):
                    best = k
            top[s] = best
            tw[s] = row[best]
            slot_of[best] = s
            kept[best] = row[best] > 0.0
        if hand_over:
            for k in range(B):
                dropped[k] = 0.0 if kept[k] else row[k]
            for k in range(B - 1, -1, -1):
                p = parents[k]
                if p < 0 or not dropped[k] > 0.0:
                    continue
                if kept[p]:
                    tw[slot_of[p]] += dropped[k]
                else:
                    dropped[p] += dropped[k]
                dropped[k] = 0.0
            # stable sort of the kept slots by decreasing weight (insertion sort)
            for s in range(1, n_keep):
                x = tw[s]
                j = top[s]
                r = s - 1
                while r >= 0 and tw[r] < x:
                    tw[r + 1] = tw[r]
                    top[r + 1] = top[r]
                    r -= 1
                tw[r + 1] = x
                top[r + 1] = j
        tot = 0.0
        for s in range(n_keep):
            tot += tw[s]
        if not tot > 0.0:
            bad += 1
            tot = 1.0
        for s in range(n_keep):
            v = tw[s] / tot
            w[q, s] = v
            joints[q, s] = top[s] if v > 0.0 else 0
    return bad
