"""Numba kernels of engine.data.depth (single passes over the depth image).

Each has a plain numpy/scipy counterpart in engine.data.depth (`*_reference`) that the tests
compare against and the benchmark uses as its baseline.
"""
from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def surface_mask_nb(z, min_depth, max_depth, flying_abs, flying_rel):
    """(valid, keep) of engine.data.depth.surface_mask in one pass over the image."""
    H, W = z.shape
    valid = np.zeros((H, W), dtype=np.bool_)
    for i in range(H):
        for j in range(W):
            d = z[i, j]
            valid[i, j] = d > min_depth and d < max_depth
    keep = valid.copy()
    for i in range(H):
        for j in range(W):
            if not valid[i, j]:
                continue
            d = z[i, j]
            td = flying_abs + flying_rel * d
            if j + 1 < W and valid[i, j + 1]:
                e = z[i, j + 1]
                t = min(td, flying_abs + flying_rel * e)
                if abs(e - d) > t:
                    keep[i, j] = False
                    keep[i, j + 1] = False
            if i + 1 < H and valid[i + 1, j]:
                e = z[i + 1, j]
                t = min(td, flying_abs + flying_rel * e)
                if abs(e - d) > t:
                    keep[i, j] = False
                    keep[i + 1, j] = False
    return valid, keep


@njit(cache=True, nogil=True)
def component_stats_nb(labels, z, n):
    """Per label 0..n: pixel count, sum of z, sum of z^2 (float64)."""
    count = np.zeros(n + 1, dtype=np.int64)
    sz = np.zeros(n + 1)
    szz = np.zeros(n + 1)
    H, W = labels.shape
    for i in range(H):
        for j in range(W):
            k = labels[i, j]
            if k > 0:
                d = np.float64(z[i, j])
                count[k] += 1
                sz[k] += d
                szz[k] += d * d
    return count, sz, szz


@njit(cache=True, nogil=True)
def grid_dijkstra_nb(node_id, gi, gj, pts, zs, sources, thr_abs, thr_rel, stride, limit):
    """Geodesic distances on the 8-connected node grid.

    node_id : (h, w) int64, -1 where there is no node
    gi, gj  : (n,) int64 grid row and column of each node
    pts     : (n, 3) node positions; zs (n,) their depths
    sources : (S,) node indices with distance 0
    Two neighbouring nodes are linked (3-D distance) if their depths differ by at most
    (thr_abs + thr_rel * min z) * stride. Distances beyond `limit` are left at inf.
    """
    h, w = node_id.shape
    n = pts.shape[0]
    dist = np.full(n, np.inf)
    # binary min-heap of (key, node) in two arrays, lazy deletion
    cap = 8 * n + sources.shape[0] + 1
    hk = np.empty(cap)
    hv = np.empty(cap, dtype=np.int64)
    size = 0
    for s in sources:
        dist[s] = 0.0
        size = _push(hk, hv, size, 0.0, s)
    di = (-1, -1, -1, 0, 0, 1, 1, 1)
    dj = (-1, 0, 1, -1, 1, -1, 0, 1)
    while size > 0:
        d = hk[0]
        k = hv[0]
        size = _pop(hk, hv, size)
        if d > dist[k]:
            continue
        i0 = gi[k]
        j0 = gj[k]
        for t in range(8):
            i = i0 + di[t]
            j = j0 + dj[t]
            if i < 0 or j < 0 or i >= h or j >= w:
                continue
            m = node_id[i, j]
            if m < 0:
                continue
            if abs(zs[m] - zs[k]) > (thr_abs + thr_rel * min(zs[m], zs[k])) * stride:
                continue
            dx = pts[m, 0] - pts[k, 0]
            dy = pts[m, 1] - pts[k, 1]
            dz = pts[m, 2] - pts[k, 2]
            nd = d + np.sqrt(dx * dx + dy * dy + dz * dz)
            if nd < dist[m] and nd <= limit:
                dist[m] = nd
                size = _push(hk, hv, size, nd, m)
    return dist


@njit(cache=True, nogil=True, inline="always")
def _push(hk, hv, size, key, val):
    i = size
    hk[i] = key
    hv[i] = val
    while i > 0:
        parent = (i - 1) >> 1
        if hk[parent] <= hk[i]:
            break
        hk[parent], hk[i] = hk[i], hk[parent]
        hv[parent], hv[i] = hv[i], hv[parent]
        i = parent
    return size + 1


@njit(cache=True, nogil=True, inline="always")
def _pop(hk, hv, size):
    size -= 1
    hk[0] = hk[size]
    hv[0] = hv[size]
    i = 0
    while True:
        a = 2 * i + 1
        if a >= size:
            break
        b = a + 1
        c = b if b < size and hk[b] < hk[a] else a
        if hk[i] <= hk[c]:
            break
        hk[c], hk[i] = hk[i], hk[c]
        hv[c], hv[i] = hv[i], hv[c]
        i = c
    return size


@njit(cache=True, nogil=True)
def _root(parent, a):
    while parent[a] != a:
        parent[a] = parent[parent[a]]
        a = parent[a]
    return a


@njit(cache=True, nogil=True)
def label_stats_nb(keep, z):
    """4-connected components of `keep` numbered 1..n in raster order of their first pixel
    (scipy.ndimage.label's numbering), and per label 0..n the pixel count, sum of z and
    sum of z^2: (labels (H, W) int32, n, count, sz, szz). Two passes, union-find."""
    H, W = keep.shape
    lab = np.zeros((H, W), dtype=np.int32)
    parent = np.zeros(H * W // 2 + W + 2, dtype=np.int32)
    nxt = 1
    for i in range(H):
        for j in range(W):
            if not keep[i, j]:
                continue
            a = np.int64(lab[i, j - 1]) if j > 0 else 0
            b = np.int64(lab[i - 1, j]) if i > 0 else 0
            if a == 0 and b == 0:
                if nxt >= parent.size:                 # (more runs than a checkerboard has)
                    bigger = np.zeros(parent.size * 2, dtype=np.int32)
                    for t in range(parent.size):     # (a loop: a slice assignment's
                        bigger[t] = parent[t]        # shape check costs seconds to compile)
                    parent = bigger
                parent[nxt] = nxt
                lab[i, j] = nxt
                nxt += 1
            elif a == 0 or b == 0 or a == b:
                lab[i, j] = a if a != 0 else b
            else:
                ra, rb = _root(parent, a), _root(parent, b)
                if ra < rb:
                    parent[rb] = ra
                elif rb < ra:
                    parent[ra] = rb
                lab[i, j] = a
    final = np.zeros(nxt, dtype=np.int32)
    n = 0
    count = np.zeros(nxt, dtype=np.int64)
    sz = np.zeros(nxt)
    szz = np.zeros(nxt)
    for i in range(H):
        for j in range(W):
            k = np.int64(lab[i, j])
            if k == 0:
                continue
            r = _root(parent, k)
            f = final[r]
            if f == 0:
                n += 1
                f = n
                final[r] = f
            lab[i, j] = f
            d = np.float64(z[i, j])
            count[f] += 1
            sz[f] += d
            szz[f] += d * d
    return lab, n, count[:n + 1], sz[:n + 1], szz[:n + 1]


# The warm-up's list (the depth pipeline's kernels a fit of depth images calls): (kernel, the kernels it calls,
# the argument types of every call a fit makes) in the notation of
# engine.fit.kernel_warmup.parse_signature; engine.fit.kernel_warmup compiles them by these types.
WARMUP_KERNELS = (
    (surface_mask_nb, (), ("f4:2C, f4*4",)),
    (_root, (), ("i4:1C, i8",)),
    (label_stats_nb, (_root,), ("b:2C, f4:2C",)),
    (grid_dijkstra_nb, (), (
        "i8:2C, i8:1A, i8:1A, f8:2C, f8:1C, i8:1C, f8*4",)),
)
