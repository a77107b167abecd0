"""A z-buffer rasteriser for triangle meshes seen by a depth camera (numba).

Used by engine.data.synth to find what a virtual depth camera sees of a hand: for every pixel
centre (u, v) (0-based, the camera's pixel-centre convention) the nearest triangle covering
it, with the triangle's perspective-correct barycentric coordinates there, i.e. the point
where the pixel's ray meets the (flat) triangle.

    zbuffer(uv (N, 2), z (N,), faces (F, 3), width, height, cull=True)
        -> depth (H, W) float64 (inf where empty), face (H, W) int64 (-1 where empty),
           bary (H, W, 2) float64 (weights of the face's 2nd and 3rd corner)

uv are the vertices' projected pixel coordinates (with lens distortion already applied by
Camera.project, so a distorted camera bends the triangles' edges only to first order:
triangles are small), z their depths (m, > 0). Back-face culling (cull=True) drops
triangles that are wound clockwise in the image: with y down and the mesh counter-clockwise
seen from outside, those face away from the camera. The mesh may be closed; the z-buffer
resolves occlusion.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = ["zbuffer"]


@njit(cache=True)
def _zbuffer_kernel(uv, z, faces, width, height, cull, zbuf, fbuf, bbuf):
    eps = -1e-12
    for f in range(faces.shape[0]):
        a, b, c = faces[f, 0], faces[f, 1], faces[f, 2]
        za, zb, zc = z[a], z[b], z[c]
        if za <= 0.0 or zb <= 0.0 or zc <= 0.0:
            continue
        x0, y0 = uv[a, 0], uv[a, 1]
        x1, y1 = uv[b, 0], uv[b, 1]
        x2, y2 = uv[c, 0], uv[c, 1]
        area = (x1 - x0) * (y2 - y0) - (x2 - x0) * (y1 - y0)
        if area == 0.0 or not math.isfinite(area):
            continue
        # image y points down: a triangle counter-clockwise from outside and facing the
        # camera has area < 0 in (u, v); cull the ones with area > 0 (facing away)
        if cull and area > 0.0:
            continue
        umin = max(0, int(math.ceil(min(x0, min(x1, x2)))))
        umax = min(width - 1, int(math.floor(max(x0, max(x1, x2)))))
        vmin = max(0, int(math.ceil(min(y0, min(y1, y2)))))
        vmax = min(height - 1, int(math.floor(max(y0, max(y1, y2)))))
        if umin > umax or vmin > vmax:
            continue
        inv = 1.0 / area
        for py in range(vmin, vmax + 1):
            for px in range(umin, umax + 1):
                l1 = ((px - x0) * (y2 - y0) - (x2 - x0) * (py - y0)) * inv
                l2 = ((x1 - x0) * (py - y0) - (px - x0) * (y1 - y0)) * inv
                l0 = 1.0 - l1 - l2
                if l0 < eps or l1 < eps or l2 < eps:
                    continue
                # perspective-correct weights: screen weights / depth, renormalised
                w0, w1, w2 = l0 / za, l1 / zb, l2 / zc
                s = w0 + w1 + w2
                d = 1.0 / s
                if d < zbuf[py, px]:
                    zbuf[py, px] = d
                    fbuf[py, px] = f
                    bbuf[py, px, 0] = w1 * d
                    bbuf[py, px, 1] = w2 * d


def zbuffer(uv, z, faces, width: int, height: int, cull: bool = True):
    """Nearest triangle per pixel centre; see the module docstring for shapes."""
    uv = np.ascontiguousarray(uv, dtype=np.float64)
    z = np.ascontiguousarray(z, dtype=np.float64)
    faces = np.ascontiguousarray(faces, dtype=np.int64)
    zbuf = np.full((height, width), np.inf)
    fbuf = np.full((height, width), -1, dtype=np.int64)
    bbuf = np.zeros((height, width, 2))
    _zbuffer_kernel(uv, z, faces, int(width), int(height), bool(cull), zbuf, fbuf, bbuf)
    return zbuf, fbuf, bbuf
