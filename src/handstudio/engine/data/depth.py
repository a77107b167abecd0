"""From a depth image to a hand: depth counts to metres, back-projection, flying-pixel
removal, hand segmentation, subsampling to a point budget, and normals from the depth
image. (Depth image files, 16-bit PNG and NPY: engine.formats.depth_image.)

Everything is vectorised over pixels; the only full-image work is a handful of
elementwise operations and one connected-component labelling (scipy.ndimage.label; the
numba backend's label_stats_nb numbers components the same way).
Normals are computed only at the points that survive subsampling, by central
differences of the back-projected neighbours in the depth grid.

Pipeline of `depth_to_frame(depth_m, camera, options)`:
    1. valid   = min_depth < z < max_depth (NaN and 0 are "no reading").
    2. edges   = pixels with a 4-neighbour whose depth differs by more than
                 flying_abs_m + flying_rel * z: flying pixels at depth discontinuities and
                 the one-pixel rims on both sides of every silhouette are removed, which
                 also cuts the image into depth-continuous surfaces.
    3. labels  = 4-connected components of valid & ~edges.
    4. segment (options.segmentation):
       "auto"  components that come within merge_gap_m of each other in 3D are joined
               first, and a small piece within merge_piece_gap_m of a larger component (a
               finger curled in front of the palm or pointing at the camera, the pieces of
               a hand around a held object: the edge removal of step 2 cuts them apart);
               then the
               nearest component whose physical area can hold a hand; if it is
               longer than a hand (hand + forearm, or arm + body), its principal axis is
               found and the end whose cross-section is wider (spread fingers, palm) is
               kept up to `hand_length_m` along the axis.
       "seed"  the component at seed_pixel (u, v) or at the projection of seed_point
               (x, y, z), cut to a sphere of seed_radius_m around the seed's 3D point.
       "box"   points inside the axis-aligned box [box_min, box_max] (e.g. the template's
               current posed bounding box plus a margin, `box_around`, or a cube around
               a 3-D centre, `box_at`).
       "none"  every surviving pixel.
    5. subsample to max_points ("random": uniform without replacement; "voxel": one point
       per cube of side sqrt(area / max_points), then random), deterministic for rng_seed.
    6. normals by central differences over +-normal_step pixels (one-sided where a
       neighbour is missing or across an edge), oriented towards the camera; points
       without a usable neighbour pair are dropped.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra
from scipy.spatial import cKDTree

from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.data.camera import Camera
from handstudio.engine.data.frame import Frame

PLAUSIBLE_DEPTH_M = (0.05, 12.0)   # median valid depth outside this: wrong depth unit


# ---------------------------------------------------------------------------------------
# depth counts
# ---------------------------------------------------------------------------------------
def depth_counts_to_metres(raw: np.ndarray, unit_m: float, where: str = "depth image") -> np.ndarray:
    """(H, W) counts -> (H, W) float32 metres, checked: integer or float counts, finite
    (NaN: no reading), non-negative, and a median depth that is plausible for the unit
    (engine.formats.depth_image.load_depth_image reads files through this)."""
    if not (np.issubdtype(raw.dtype, np.integer) or np.issubdtype(raw.dtype, np.floating)) \
            or raw.dtype == np.bool_:
        raise HandStudioError(f"{where}: depth must be integer or float, got dtype {raw.dtype}")
    if not (np.isfinite(unit_m) and 0 < unit_m <= 1):
        raise HandStudioError(f"{where}: depth unit must be in (0, 1] metres, got {unit_m}")
    if np.issubdtype(raw.dtype, np.unsignedinteger):         # counts from 16-bit files: >= 0
        z = np.multiply(raw, np.float32(unit_m), dtype=np.float32)
    else:
        z = raw.astype(np.float32, copy=True)
        bad = ~np.isfinite(z)
        if bad.any():
            z[bad] = 0
        if (z < 0).any():
            raise HandStudioError(f"{where}: depth image has negative values (min {float(z.min()):g})")
        z *= np.float32(unit_m)
    # the plausibility check needs a median, not an exact one: every 4th row and column
    # (a 16th of the pixels; all of them if that sample has no reading)
    sample = z[::4, ::4] if z.ndim == 2 else z
    vals = sample[sample > 0]
    if vals.size == 0:
        vals = z[z > 0]
        if vals.size == 0:
            raise HandStudioError(f"{where}: depth image has no valid pixels (all zero or NaN)")
    med = float(np.median(vals))
    lo, hi = PLAUSIBLE_DEPTH_M
    if med < lo:
        raise HandStudioError(
            f"{where}: median depth {med:.4g} m is implausibly small for a depth unit of {unit_m:g} m per "
            "count; is the image stored in metres (or another unit) but read with the wrong depth unit?")
    if med > hi:
        raise HandStudioError(
            f"{where}: median depth {med:.4g} m is implausibly large for a depth unit of {unit_m:g} m per "
            "count; is the image stored in finer units (e.g. 0.125 mm or 0.1 mm) than the depth unit given?")
    return z


# ---------------------------------------------------------------------------------------
# options
# ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class DepthOptions:
    """Parameters of depth_to_frame (see the module docstring for the pipeline)."""

    min_depth_m: float = 0.1
    max_depth_m: float = 4.5
    flying_abs_m: float = 0.01        # edge threshold: abs + rel * depth
    flying_rel: float = 0.02
    segmentation: str = "auto"        # "auto" | "seed" | "box" | "none"
    seed_pixel: tuple | None = None   # (u, v)
    seed_point: tuple | None = None   # (x, y, z) metres, camera frame
    seed_radius_m: float = 0.13
    box_min: tuple | None = None      # (3,) metres
    box_max: tuple | None = None
    hand_length_m: float = 0.20       # auto: kept length along the arm from the hand's end
    min_hand_area_m2: float = 0.002   # auto: smallest component (one-sided area) considered
    merge_gap_m: float = 0.03         # auto: components this close in 3D are one surface
                                      # (0: off) ...
    merge_piece_gap_m: float = 0.05   # ... and a piece (a quarter of the other's pixels or
                                      # less: a finger) this close
    max_points: int | None = 2000
    subsample: str = "random"         # "random" | "voxel"
    rng_seed: int = 0
    normal_step: int = 2              # pixels
    backend: str = "numba"            # "numba" kernels, or "numpy" (the plain reference)

    def with_(self, **changes) -> "DepthOptions":
        return replace(self, **changes)


def box_around(points: np.ndarray, margin_m: float = 0.03) -> tuple:
    """(box_min, box_max) of an (N, 3) point set (e.g. the posed template) grown by margin_m."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    return tuple(p.min(axis=0) - margin_m), tuple(p.max(axis=0) + margin_m)


def box_at(center, half_size=0.12) -> tuple:
    """(box_min, box_max) of a cube (or box, for a (3,) half_size) around a 3-D centre in metres."""
    c = np.asarray(center, dtype=np.float64).reshape(3)
    h = np.broadcast_to(np.asarray(half_size, dtype=np.float64), (3,))
    return tuple(c - h), tuple(c + h)


# ---------------------------------------------------------------------------------------
# pipeline
# ---------------------------------------------------------------------------------------
def depth_to_frame(depth_m: np.ndarray, camera: Camera, options: DepthOptions | None = None,
                   timestamp: float = 0.0, source: str = "depth") -> Frame:
    """(H, W) depth in metres -> segmented, subsampled Frame with normals and pixels.

    Raises HandStudioError (naming `source`) if the image does not match the camera or
    nothing is left after segmentation.
    """
    o = options or DepthOptions()
    z = _check_depth(depth_m, camera, source)
    valid, keep = surface_mask(z, o)
    mask = segment_mask(z, camera, o, valid=valid, keep=keep, where=source)
    flat = np.flatnonzero(mask)
    if flat.size == 0:
        raise HandStudioError(f"{source}: no points left after segmentation ({o.segmentation})")
    flat = _subsample(flat, z, camera, o)
    v, u = np.divmod(flat, camera.width)
    pts, nrm, ok = _normals_at(z, valid, camera, u, v, o)
    if not ok.any():
        raise HandStudioError(f"{source}: no point has depth neighbours to estimate a normal")
    return Frame(points=pts[ok], normals=nrm[ok], camera=camera,
                 pixels=np.stack([u[ok], v[ok]], axis=1).astype(np.int32),
                 timestamp=timestamp, source=source)


def depth_to_points(depth_m: np.ndarray, camera: Camera, options: DepthOptions | None = None,
                    source: str = "depth") -> Frame:
    """Every valid, non-edge pixel as a point (no segmentation, no subsampling, no normals)."""
    o = (options or DepthOptions()).with_(segmentation="none", max_points=None)
    z = _check_depth(depth_m, camera, source)
    _, keep = surface_mask(z, o)
    v, u = np.nonzero(keep)
    return Frame(points=camera.back_project_pixels(u, v, z[v, u].astype(np.float64)), camera=camera,
                 pixels=np.stack([u, v], axis=1).astype(np.int32), source=source)


def _check_depth(depth_m, camera, where):
    z = np.asarray(depth_m)
    if z.shape != camera.shape:
        raise HandStudioError(f"{where}: depth image has shape {z.shape}, camera {camera.name} expects {camera.shape}")
    if not np.issubdtype(z.dtype, np.floating):
        raise HandStudioError(f"{where}: depth must be float metres, got {z.dtype} "
                              "(convert counts with depth_counts_to_metres)")
    return z.astype(np.float32, copy=False)


def surface_mask(z: np.ndarray, o: DepthOptions) -> tuple:
    """(valid, keep): (H, W) bool pixels with a reading in range, and those not on a depth edge.

    A pixel is an edge (flying pixel or silhouette rim) if one of its 4-neighbours with a
    reading differs from it by more than flying_abs_m + flying_rel * depth (the smaller of
    the two pixels' thresholds).
    """
    if o.backend == "numba":
        from handstudio.engine.data.depth_kernels import surface_mask_nb
        return surface_mask_nb(np.ascontiguousarray(z, dtype=np.float32), np.float32(o.min_depth_m),
                               np.float32(o.max_depth_m), np.float32(o.flying_abs_m),
                               np.float32(o.flying_rel))
    return surface_mask_reference(z, o)


def surface_mask_reference(z: np.ndarray, o: DepthOptions) -> tuple:
    """Plain numpy surface_mask (the benchmark's baseline and the tests' reference)."""
    valid = (z > o.min_depth_m) & (z < o.max_depth_m)
    zz = np.where(valid, z, np.float32(np.nan))
    thr = np.float32(o.flying_abs_m) + np.float32(o.flying_rel) * zz
    edge = np.zeros(z.shape, dtype=bool)
    with np.errstate(invalid="ignore"):
        dh = np.abs(zz[:, 1:] - zz[:, :-1])          # NaN where either is invalid -> False
        jump_h = dh > np.fmin(thr[:, 1:], thr[:, :-1])
        dv = np.abs(zz[1:, :] - zz[:-1, :])
        jump_v = dv > np.fmin(thr[1:, :], thr[:-1, :])
    edge[:, 1:] |= jump_h
    edge[:, :-1] |= jump_h
    edge[1:, :] |= jump_v
    edge[:-1, :] |= jump_v
    return valid, valid & ~edge


_FOUR = ndimage.generate_binary_structure(2, 1)


def segment_mask(z: np.ndarray, camera: Camera, o: DepthOptions, valid=None, keep=None,
                 where: str = "depth") -> np.ndarray:
    """(H, W) bool mask of the hand's pixels (see the module docstring, step 4)."""
    if keep is None:
        valid, keep = surface_mask(z, o)
    mode = o.segmentation
    if mode == "none":
        return keep
    if mode == "box":
        return _segment_box(z, camera, o, keep, where)
    stats = None
    if o.backend == "numba":        # labels and the components' statistics in one pass
        from handstudio.engine.data.depth_kernels import label_stats_nb
        labels, n, count, sz, szz = label_stats_nb(np.ascontiguousarray(keep),
                                                   np.ascontiguousarray(z, dtype=np.float32))
        stats = (count, sz, szz)
    else:
        labels, n = ndimage.label(keep, structure=_FOUR)
    if n == 0:
        raise HandStudioError(f"{where}: no depth readings between {o.min_depth_m} and {o.max_depth_m} m")
    if mode == "seed":
        return _segment_seed(z, camera, o, labels, where)
    if mode == "auto":
        if o.merge_gap_m > 0:
            labels, n, stats = merge_near_components(labels, n, z, camera, o.merge_gap_m,
                                                     stats, o.merge_piece_gap_m)
        return _segment_auto(z, camera, o, labels, n, where, stats)
    raise HandStudioError(f"unknown segmentation mode {mode!r} (auto, seed, box, none)")


MERGE_MIN_PIXELS = 20        # components smaller than this (specks) are left as they are
MERGE_SAMPLES = 400          # points per component in the proximity test
MERGE_NEAREST = 12           # components considered, nearest (mean depth) first


MERGE_PIECE = 0.25           # a piece: at most this share of the other component's pixels


def merge_near_components(labels: np.ndarray, n: int, z: np.ndarray, camera: Camera,
                          gap_m: float, stats=None, piece_gap_m: float = 0.0) -> tuple:
    """Join the components of `labels` (H, W) int (1..n, 0 none) that come within gap_m of
    each other in 3D: among the MERGE_NEAREST nearest components of at least
    MERGE_MIN_PIXELS pixels, two whose (up to MERGE_SAMPLES evenly taken) points have a
    pair closer than gap_m are one component (union-find, so chains join too), and so are
    two of which the smaller has at most MERGE_PIECE of the larger's pixels and a pair
    closer than piece_gap_m (a finger cut off its hand; two large surfaces, an arm and a
    body, need the smaller gap). stats: the
    components' (count, sum z, sum z^2) if known. Returns (labels (H, W) renumbered 1..n'
    in raster order of first pixel, n', (count, sum z, sum z^2) per label 0..n'; the inputs
    themselves when nothing joins)."""

    lab = labels.ravel()
    zf = z.ravel().astype(np.float64)
    if stats is None:
        count = np.bincount(lab, minlength=n + 1)
        sz = np.bincount(lab, weights=zf, minlength=n + 1)
    else:
        count, sz = np.asarray(stats[0]), np.asarray(stats[1])
    big = np.flatnonzero(count >= MERGE_MIN_PIXELS)
    big = big[big > 0]
    parent = np.arange(n + 1)

    def root(a):
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    if len(big) > 1:
        big = big[np.argsort(sz[big] / count[big])][:MERGE_NEAREST]
        order = np.argsort(lab, kind="stable")
        start = np.searchsorted(lab[order], big)
        pts, trees, lo, hi = {}, {}, {}, {}
        for k, s0 in zip(big, start):
            flat = order[s0:s0 + count[k]]
            flat = flat[np.linspace(0, len(flat) - 1, min(len(flat), MERGE_SAMPLES)).astype(int)]
            v, u = np.divmod(flat, camera.width)
            p = camera.back_project_pixels(u, v, zf[flat])
            reach = max(gap_m, piece_gap_m)
            pts[k], lo[k], hi[k] = p, p.min(0) - reach, p.max(0) + reach
            trees[k] = cKDTree(p)
        for a_i, a in enumerate(big):
            for b in big[a_i + 1:]:
                if root(a) == root(b) or np.any(hi[a] < lo[b]) or np.any(hi[b] < lo[a]):
                    continue
                piece = min(count[a], count[b]) <= MERGE_PIECE * max(count[a], count[b])
                gap = max(gap_m, piece_gap_m) if piece else gap_m
                d, _ = trees[a].query(pts[b], k=1, distance_upper_bound=gap)
                if np.isfinite(d).any():
                    ra, rb = root(a), root(b)
                    parent[max(ra, rb)] = min(ra, rb)
    roots = np.array([root(k) for k in range(n + 1)])
    if np.array_equal(roots, np.arange(n + 1)):
        if stats is None:
            stats = (count, sz, np.bincount(lab, weights=zf * zf, minlength=n + 1))
        return labels, n, stats
    # renumber 1..n' in raster order of each merged component's first pixel
    keep_ids = np.unique(roots[1:])
    new = np.zeros(n + 1, np.int64)
    new[keep_ids] = np.arange(1, len(keep_ids) + 1)
    new = new[roots]
    out = new[lab].reshape(labels.shape).astype(np.int32)
    m = int(new.max())
    o = out.ravel()
    return (out, m, (np.bincount(o, minlength=m + 1),
                     np.bincount(o, weights=zf, minlength=m + 1),
                     np.bincount(o, weights=zf * zf, minlength=m + 1)))


def _segment_box(z, camera, o, keep, where):
    if o.box_min is None or o.box_max is None:
        raise HandStudioError(f"{where}: box segmentation needs box_min and box_max")
    lo = np.asarray(o.box_min, dtype=np.float64).reshape(3)
    hi = np.asarray(o.box_max, dtype=np.float64).reshape(3)
    r = camera.rays()
    m = keep & (z >= lo[2]) & (z <= hi[2])
    v, u = np.nonzero(m)
    zz = z[v, u]
    x = r[v, u, 0] * zz
    y = r[v, u, 1] * zz
    inside = (x >= lo[0]) & (x <= hi[0]) & (y >= lo[1]) & (y <= hi[1])
    out = np.zeros_like(keep)
    out[v[inside], u[inside]] = True
    return out


def _segment_seed(z, camera, o, labels, where):
    if o.seed_pixel is not None:
        u0, v0 = (int(round(float(c))) for c in o.seed_pixel)
        seed3 = None
    elif o.seed_point is not None:
        seed3 = np.asarray(o.seed_point, dtype=np.float64).reshape(3)
        u0, v0 = (int(round(float(c))) for c in camera.project(seed3[None])[0])
    else:
        raise HandStudioError(f"{where}: seed segmentation needs seed_pixel or seed_point")
    H, W = z.shape
    # the labelled pixel nearest to the seed within a small window
    k, uk, vk = 0, u0, v0
    for rad in (0, 2, 5, 10, 20):
        ua, ub = max(u0 - rad, 0), min(u0 + rad + 1, W)
        va, vb = max(v0 - rad, 0), min(v0 + rad + 1, H)
        if ua >= ub or va >= vb:
            continue
        win = labels[va:vb, ua:ub]
        if win.any():
            vv, uu = np.nonzero(win)
            i = np.argmin((vv + va - v0) ** 2 + (uu + ua - u0) ** 2)
            vk, uk = vv[i] + va, uu[i] + ua
            k = labels[vk, uk]
            break
    if seed3 is None:
        if k == 0:
            raise HandStudioError(f"{where}: no depth reading near seed pixel ({u0}, {v0})")
        seed3 = camera.back_project_pixels(np.array([uk]), np.array([vk]), np.array([float(z[vk, uk])]))[0]
    region = labels == k if k else labels > 0
    v, u = np.nonzero(region)
    p = camera.back_project_pixels(u, v, z[v, u].astype(np.float64))
    near = np.einsum("ni,ni->n", p - seed3, p - seed3) < o.seed_radius_m ** 2
    out = np.zeros(z.shape, dtype=bool)
    out[v[near], u[near]] = True
    if not out.any():
        raise HandStudioError(f"{where}: no points within {o.seed_radius_m} m of the seed")
    return out


def _segment_auto(z, camera, o, labels, n, where, stats=None):
    # physical (one-sided) area and mean depth of every component
    lab = labels.ravel()
    zf = z.ravel()
    if stats is not None:
        count, sz, szz = stats
    elif o.backend == "numba":
        from handstudio.engine.data.depth_kernels import component_stats_nb
        count, sz, szz = component_stats_nb(labels, z, n)
    else:
        count = np.bincount(lab, minlength=n + 1)
        szz = np.bincount(lab, weights=zf * zf, minlength=n + 1)
        sz = np.bincount(lab, weights=zf, minlength=n + 1)
    area = szz / (camera.fx * camera.fy)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean_z = sz / count
    area[0] = 0
    cand = np.flatnonzero(area >= o.min_hand_area_m2)
    if cand.size == 0:
        cand = np.array([int(np.argmax(area))])
        if area[cand[0]] == 0:
            raise HandStudioError(f"{where}: nothing hand-sized in the depth image")
    cand = cand[np.argsort(mean_z[cand])][:3]          # nearest first
    first = None
    for k in cand:
        flat = np.flatnonzero(lab == k)
        v, u = np.divmod(flat, camera.width)
        p = camera.back_project_pixels(u, v, zf[flat].astype(np.float64))
        keep = _hand_end(p, o.hand_length_m)
        if _plausible_hand(p[keep], u[keep], v[keep], camera, min_length=CLOSED_HAND_MIN_M,
                           min_area=min(o.min_hand_area_m2, HAND_AREA_M2[0])):
            return _to_mask(flat[keep], z.shape)
        if first is None:
            first = flat[keep]
        sel = _hand_by_geodesic(z, camera, o, labels == k, u, v, p)
        if sel is not None:
            return _to_mask(flat[sel], z.shape)
    return _to_mask(first, z.shape)


def _to_mask(flat, shape):
    out = np.zeros(shape[0] * shape[1], dtype=bool)
    out[flat] = True
    return out.reshape(shape)


def _extents(p):
    """Spans of an (N, 3) cloud along its principal axes (robust percentiles), descending."""
    p = p[::max(1, p.shape[0] // 4000)]
    q = p - p.mean(axis=0)
    _, vecs = np.linalg.eigh(q.T @ q)
    t = q @ vecs[:, ::-1]
    lo, hi = np.percentile(t, [1, 99], axis=0)
    return hi - lo


HAND_LENGTH_M = (0.10, 0.26)  # a whole hand's extent along its longest axis ...
HAND_AREA_M2 = (0.003, 0.025)  # ... and its one-sided area
CLOSED_HAND_MIN_M = 0.06      # a closed hand's extent (a fist or a grip: 6-10 cm) and area
                              # (DepthOptions.min_hand_area_m2: a held object hides part of
                              # it), accepted where the arm was cut at its wrist (_hand_end)


def _plausible_hand(p, u, v, camera, border_px=2, pixel_stride=1, min_length=HAND_LENGTH_M[0],
                    min_area=HAND_AREA_M2[0]):
    """Does this region look like a whole hand: hand-sized, not cut by the image border.

    p (N, 3) points of pixels (u, v), sampled every pixel_stride pixels; min_length the
    shortest extent along its longest axis that passes (m), min_area the smallest one-sided
    area (m^2)."""
    if p.shape[0] < 50 / pixel_stride ** 2:
        return False
    e = _extents(p)
    area = float(np.sum(p[:, 2] ** 2)) * pixel_stride ** 2 / (camera.fx * camera.fy)
    touches = (u.min() < border_px or v.min() < border_px or u.max() >= camera.width - border_px
               or v.max() >= camera.height - border_px)
    return ((not touches) and min_length <= e[0] <= HAND_LENGTH_M[1] and 0.035 <= e[1] <= 0.24
            and min_area <= area <= HAND_AREA_M2[1])


def _hand_by_geodesic(z, camera, o, comp, u, v, p):
    """Find a hand at a geodesic extremity of a large component (e.g. hand + arm + body).

    On a grid of nodes every `s` pixels (about 4 mm apart) linked to their 8 neighbours
    by 3-D distance where the surface is continuous, geodesic extrema are found as the
    farthest points from the component's centre, with non-maximum suppression.
    The region within hand_length_m geodesically of each extremum is a hand candidate;
    the nearest plausible one wins. Returns a boolean selection over the component's
    pixels (u, v), or None.
    """
    z_med = float(np.median(p[:, 2]))
    s = int(np.clip(round(0.004 * camera.fx / z_med), 1, 8))
    H, W = z.shape
    sub = comp[::s, ::s]
    hs, ws = sub.shape
    node_id = -np.ones(sub.shape, dtype=np.int64)
    vv, uu = np.nonzero(sub)
    n_nodes = vv.size
    if n_nodes < 20:
        return None
    node_id[vv, uu] = np.arange(n_nodes)
    zs = z[::s, ::s][vv, uu].astype(np.float64)
    pts = camera.back_project_pixels(uu * s, vv * s, zs)
    centre = int(np.argmin(np.linalg.norm(pts - pts.mean(axis=0), axis=1)))
    if o.backend == "numba":
        from handstudio.engine.data.depth_kernels import grid_dijkstra_nb

        def geodesic(sources, limit=np.inf):
            return grid_dijkstra_nb(node_id, vv, uu, pts, zs, np.asarray(sources, dtype=np.int64),
                                    o.flying_abs_m, o.flying_rel, float(s), float(limit))
    else:
        geodesic = _scipy_geodesic(node_id, vv, uu, pts, zs, o, s)
    # geodesic extrema by non-maximum suppression: the farthest live node from the
    # centre is a candidate; everything within hand_length_m of it is suppressed; a
    # candidate whose neighbourhood holds a farther (earlier suppressed) node is no tip.
    dist0 = geodesic([centre])
    alive = np.isfinite(dist0)
    best, best_z = None, np.inf
    for _ in range(8):
        dd = np.where(alive, dist0, -1.0)
        e = int(np.argmax(dd))
        if dd[e] < 0.5 * o.hand_length_m:
            break
        de = geodesic([e], o.hand_length_m)
        region = np.isfinite(de)
        alive &= ~region
        if np.max(np.where(np.isfinite(dist0[region]), dist0[region], -1.0)) > dist0[e] + 1e-9:
            continue
        pr = pts[region]
        if _plausible_hand(pr, uu[region] * s, vv[region] * s, camera, border_px=s + 1, pixel_stride=s):
            zr = float(np.mean(pr[:, 2]))
            if zr < best_z:
                best, best_z = region, zr
    if best is None:
        return None
    # back to full resolution: a pixel belongs to the hand if a node within one node
    # step of it does (3 x 3 dilation on the node grid, nearest-node upsampling)
    grid = np.zeros(sub.shape, dtype=bool)
    grid[vv[best], uu[best]] = True
    grid = _dilate3(grid)
    gv = np.minimum((v + s // 2) // s, hs - 1)
    gu = np.minimum((u + s // 2) // s, ws - 1)
    return grid[gv, gu]


def _dilate3(m: np.ndarray) -> np.ndarray:
    """3 x 3 binary dilation (outside the grid counts as False): as
    ndimage.binary_dilation(m, np.ones((3, 3))), by shifted ORs (faster on small grids)."""
    rows = m.copy()
    rows[1:] |= m[:-1]
    rows[:-1] |= m[1:]
    out = rows.copy()
    out[:, 1:] |= rows[:, :-1]
    out[:, :-1] |= rows[:, 1:]
    return out


def _scipy_geodesic(node_id, vv, uu, pts, zs, o, s):
    """The reference geodesic: the same node graph as grid_dijkstra_nb, solved by scipy."""

    hs, ws = node_id.shape
    n_nodes = pts.shape[0]
    rows, cols = [], []
    for dv, du in ((0, 1), (1, 0), (1, 1), (1, -1)):
        v2, u2 = vv + dv, uu + du
        inside = (v2 < hs) & (u2 >= 0) & (u2 < ws)
        a = np.flatnonzero(inside)
        b = node_id[v2[a], u2[a]]
        ok = b >= 0
        rows.append(a[ok])
        cols.append(b[ok])
    rows = np.concatenate(rows)
    cols = np.concatenate(cols)
    thr = (o.flying_abs_m + o.flying_rel * np.minimum(zs[rows], zs[cols])) * s
    cont = np.abs(zs[rows] - zs[cols]) <= thr
    rows, cols = rows[cont], cols[cont]
    d = np.maximum(np.linalg.norm(pts[rows] - pts[cols], axis=1), 1e-9)
    g = coo_matrix((d, (rows, cols)), shape=(n_nodes, n_nodes)).tocsr()

    def geodesic(sources, limit=np.inf):
        return dijkstra(g, directed=False, indices=sources, min_only=True, limit=limit)
    return geodesic


def _hand_end(p: np.ndarray, hand_length: float) -> np.ndarray:
    """Boolean (N,) of the points of an arm-like cloud that belong to the hand.

    Along the principal axis t, the cloud's two ends are compared by the spread of the
    points across the axis within 0.4 hand lengths of each end: the hand (spread fingers,
    palm) is wider than the forearm. Points within hand_length of the wider end are kept.
    """
    ps = p[::max(1, p.shape[0] // 4000)]              # statistics on <= ~8000 samples
    c = ps.mean(axis=0)
    q = ps - c
    _, vecs = np.linalg.eigh(q.T @ q)
    axis, across = vecs[:, 2], vecs[:, 1]
    t = q @ axis
    t_lo, t_hi = np.percentile(t, [0.5, 99.5])
    if t_hi - t_lo <= hand_length * 1.15:
        return np.ones(p.shape[0], dtype=bool)
    s = q @ across
    slab = 0.4 * hand_length

    def width(sel):
        if sel.sum() < 10:
            return 0.0
        lo, hi = np.percentile(s[sel], [3, 97])
        return hi - lo

    w_lo = width(t < t_lo + slab)
    w_hi = width(t > t_hi - slab)
    # distance from the hand's end along the axis (statistics samples, then every point)
    if w_lo >= w_hi:
        d_s, d = t - t_lo, (p - c) @ axis - t_lo
    else:
        d_s, d = t_hi - t, t_hi - (p - c) @ axis
    return d < _wrist_cut(d_s, s, hand_length, t_hi - t_lo)


WRIST_BIN_M = 0.01           # _wrist_cut's bins along the arm
WRIST_MIN_M = 0.06           # the hand is at least this long (a fist seen end on: shorter)
WRIST_ARM_M = (0.22, 0.30)   # where along the arm its width is read
WRIST_MARGIN = 1.15          # the wrist: the first bin no wider than this x the arm


def _wrist_cut(d, s, hand_length: float, span: float) -> float:
    """How far from the hand's end to cut an arm-like cloud: at the wrist, the first 1 cm
    bin past WRIST_MIN_M whose width across the arm (s, 3-97 percentiles) has fallen to
    the forearm's (the median width of the bins WRIST_ARM_M from the end, as far as the
    arm is seen, at least 2 cm of it, x WRIST_MARGIN),
    one bin into it; hand_length when the arm is not seen far enough, is not clearly
    narrower than the hand (an arm joined to the body), or no bin qualifies. A closed hand
    is half as long as an open one: a fixed length keeps ~10 cm of forearm with a fist.
    d (n,) distances from the hand's end, s (n,) the coordinates across the axis."""
    if span < WRIST_ARM_M[0] + 2 * WRIST_BIN_M:
        return hand_length
    n_bins = int(WRIST_ARM_M[1] / WRIST_BIN_M)
    b = np.floor(d / WRIST_BIN_M).astype(np.int64)
    widths = np.full(n_bins, np.nan)
    for k in range(n_bins):
        sel = b == k
        if sel.sum() >= 10:
            lo, hi = np.percentile(s[sel], [3, 97])
            widths[k] = hi - lo
    a0, a1 = int(WRIST_ARM_M[0] / WRIST_BIN_M), n_bins
    arm = widths[a0:a1]
    if np.isnan(arm).all():
        return hand_length
    w_arm = float(np.nanmedian(arm))
    w_hand = float(np.nanmax(widths[:int(WRIST_MIN_M / WRIST_BIN_M) + 6]))
    if not (np.isfinite(w_hand) and w_arm < 0.75 * w_hand):
        return hand_length
    for k in range(int(WRIST_MIN_M / WRIST_BIN_M), int(hand_length / WRIST_BIN_M)):
        if np.isfinite(widths[k]) and widths[k] <= WRIST_MARGIN * w_arm:
            return (k + 1) * WRIST_BIN_M
    return hand_length


def _subsample(flat, z, camera, o):
    n_max = o.max_points
    if n_max is None or flat.size <= n_max:
        return flat
    rng = np.random.default_rng(o.rng_seed)
    if o.subsample == "voxel":
        v, u = np.divmod(flat, camera.width)
        p = camera.back_project_pixels(u, v, z.ravel()[flat].astype(np.float64))
        area = float(np.sum(p[:, 2] ** 2)) / (camera.fx * camera.fy)
        size = np.sqrt(area / n_max)
        keys = np.floor(p / size).astype(np.int64)
        keys -= keys.min(axis=0)
        dims = keys.max(axis=0) + 1
        key = (keys[:, 0] * dims[1] + keys[:, 1]) * dims[2] + keys[:, 2]
        order = rng.permutation(flat.size)           # a random representative per voxel
        _, first = np.unique(key[order], return_index=True)
        flat = np.sort(flat[order[first]])
        if flat.size <= n_max:
            return flat
    elif o.subsample != "random":
        raise HandStudioError(f"unknown subsample method {o.subsample!r} (random, voxel)")
    pick = rng.choice(flat.size, size=n_max, replace=False)
    return flat[np.sort(pick)]


def _normals_at(z, valid, camera, u, v, o):
    """Points (N, 3), camera-facing normals (N, 3) and a usable flag (N,) at pixels (u, v)."""
    H, W = z.shape
    s = max(int(o.normal_step), 1)
    r = camera.rays()
    z0 = z[v, u].astype(np.float64)
    p0 = np.stack([r[v, u, 0] * z0, r[v, u, 1] * z0, z0], axis=1)

    def neighbour(du, dv):
        uu = np.clip(u + du, 0, W - 1)
        vv = np.clip(v + dv, 0, H - 1)
        zn = z[vv, uu].astype(np.float64)
        thr = (o.flying_abs_m + o.flying_rel * z0) * s
        ok = valid[vv, uu] & (np.abs(zn - z0) <= thr) & ((uu != u) | (vv != v))
        pn = np.stack([r[vv, uu, 0] * zn, r[vv, uu, 1] * zn, zn], axis=1)
        return pn, ok

    def tangent(pa, oka, pb, okb):
        both = (oka & okb)[:, None]
        t = np.where(both, pb - pa, np.where(okb[:, None], pb - p0, p0 - pa))
        return t, oka | okb

    pl, okl = neighbour(-s, 0)
    pr, okr = neighbour(s, 0)
    pu, oku = neighbour(0, -s)
    pd, okd = neighbour(0, s)
    tu, ok_u = tangent(pl, okl, pr, okr)
    tv, ok_v = tangent(pu, oku, pd, okd)
    n = np.cross(tu, tv)
    norm = np.linalg.norm(n, axis=1)
    ok = ok_u & ok_v & (norm > 1e-12)
    n = n / np.where(norm > 0, norm, 1.0)[:, None]
    flip = np.einsum("ni,ni->n", n, p0) > 0
    n[flip] *= -1
    return p0, n, ok
