"""Depth-camera intrinsics, named presets, and back-projection of depth pixels to 3D.

Camera frame as OpenCV / the Kinect SDKs: x right, y down, z forward (metres).
A pixel (u, v) = (column, row) with depth z (metres along the optical axis) is

    x = xn(u, v) * z,   y = yn(u, v) * z

where (xn, yn) are the *undistorted* normalised image coordinates of that pixel. Without
distortion xn = (u - cx) / fx, yn = (v - cy) / fy. With distortion coefficients
(k1, k2, p1, p2, k3) the pixel is first undistorted by fixed-point iteration of the
camera's forward model (`distortion_model`), with r2 = x^2 + y^2 and
f = 1 + k1 r2 + k2 r2^2 + k3 r2^3:

    "brown_conrady"   xd = x f + 2 p1 x y + p2 (r2 + 2 x^2)
                      yd = y f + p1 (r2 + 2 y^2) + 2 p2 x y
                      (OpenCV's model; libfreenect2's Kinect v2 IR camera; RealSense
                      "Brown Conrady", e.g. D400 depth)
    "modified_brown_conrady", "inverse_brown_conrady"
                      x' = x f, y' = y f, then
                      xd = x' + 2 p1 x' y' + p2 (r2 + 2 x'^2)
                      yd = y' + 2 p2 x' y' + p1 (r2 + 2 y'^2)
                      (RealSense's two other models, e.g. SR300/SR305 depth: librealsense
                      2.59's rs2_project_point_to_pixel applies this forward map to both,
                      and its rs2_deproject_pixel_to_point inverts it for "Inverse Brown
                      Conrady" by the same fixed-point iteration)

The per-pixel (xn, yn) grid is computed once per camera and cached (`Camera.rays()`), so a
depth frame back-projects with two multiplications per pixel.

Presets (`PRESETS`, `camera_preset(name)`):
    "kinect2"        512 x 424, mm. fx = fy = 365.456, c = (254.878, 205.395),
                     k1 = 0.0905474, k2 = -0.26819, k3 = 0.0950862: the factory IR
                     intrinsics of one Kinect v2 as libfreenect2's getIrCameraParams()
                     reports them, the values widely used when no device is attached.
                     Each device's own values differ slightly; the live source reads them.
    "kinect2-pinhole" the same without distortion (e.g. for frames libfreenect2's
                     Registration.undistortDepth already undistorted).
    "sr305"          Intel RealSense SR305, 640 x 480, 0.125 mm units,
                     f = 476.007, c = (313.683, 242.755) (examples/sr305-right-open-hand).
    "realsense-d435" Intel RealSense D435 depth stream at 640 x 480, 1 mm units; typical
                     factory values fx = fy = 383.0, c = (320.0, 240.0) (approximate:
                     each unit's calibration differs by a few pixels).
"""
from __future__ import annotations

import functools
import math
from dataclasses import asdict, dataclass

import numpy as np

from handstudio.engine.core.errors import HandStudioError

# how distortion coefficients apply (module docstring); the RealSense names map onto these
DISTORTION_MODELS = ("brown_conrady", "modified_brown_conrady", "inverse_brown_conrady")


FOCAL_RANGE_PX = (1.0, 1e6)       # a depth camera's focal length in pixels


@dataclass(frozen=True)
class Camera:
    """Pinhole depth camera with optional lens distortion.

    width, height : int           image size in pixels
    fx, fy        : float         focal lengths in pixels
    cx, cy        : float         principal point in pixels (0-based, pixel centres)
    distortion    : (k1, k2, p1, p2, k3) or None
    depth_unit_m  : float         metres per stored depth count (1e-3 for mm)
    name          : str           a label (preset name or "custom")
    distortion_model : str        how `distortion` applies (DISTORTION_MODELS; module
                                  docstring); ignored without distortion
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: tuple | None = None
    depth_unit_m: float = 1e-3
    name: str = "custom"
    distortion_model: str = "brown_conrady"

    def __post_init__(self):
        if self.distortion_model not in DISTORTION_MODELS:
            raise HandStudioError(f"camera: distortion_model must be one of "
                                  f"{', '.join(DISTORTION_MODELS)}, got {self.distortion_model!r}")
        for key in ("width", "height"):
            value = getattr(self, key)
            if not isinstance(value, (int, np.integer)) or isinstance(value, bool) \
                    or not 1 <= int(value) <= 16384:
                raise HandStudioError(f"camera: {key} must be an integer in 1..16384, got {value!r}")
            object.__setattr__(self, key, int(value))
        for key in ("fx", "fy", "cx", "cy", "depth_unit_m"):
            value = getattr(self, key)
            try:
                value = float(value)
            except (TypeError, ValueError):
                raise HandStudioError(f"camera: {key} must be a number, got {value!r}") from None
            if not math.isfinite(value):
                raise HandStudioError(f"camera: {key} must be finite, got {value!r}")
            object.__setattr__(self, key, value)
        if self.fx <= 0 or self.fy <= 0:
            raise HandStudioError(f"camera: focal lengths must be positive, got fx={self.fx}, fy={self.fy}")
        lo, hi = FOCAL_RANGE_PX
        if not (lo <= self.fx <= hi and lo <= self.fy <= hi):
            raise HandStudioError(f"camera: focal lengths must be {lo:g}..{hi:g} pixels, got "
                                  f"fx={self.fx:g}, fy={self.fy:g}")
        if not (abs(self.cx) <= 10 * self.width and abs(self.cy) <= 10 * self.height):
            raise HandStudioError(f"camera: principal point ({self.cx:g}, {self.cy:g}) is far "
                                  f"outside the {self.width} x {self.height} image")
        if not 0 < self.depth_unit_m <= 1.0:
            raise HandStudioError(f"camera: depth_unit_m must be in (0, 1] metres, got {self.depth_unit_m}")
        if self.distortion is not None:
            try:
                d = tuple(float(x) for x in self.distortion)
            except (TypeError, ValueError):
                raise HandStudioError(
                    f"camera: distortion must be 5 numbers (k1, k2, p1, p2, k3), got {self.distortion!r}") from None
            if len(d) != 5 or not all(math.isfinite(x) for x in d):
                raise HandStudioError(
                    f"camera: distortion must be 5 finite numbers (k1, k2, p1, p2, k3), got {self.distortion!r}")
            object.__setattr__(self, "distortion", None if not any(d) else d)

    # -- geometry -----------------------------------------------------------------------
    @property
    def shape(self) -> tuple:
        """(height, width): the shape of this camera's depth images."""
        return (self.height, self.width)

    def rays(self) -> np.ndarray:
        """(H, W, 2) float64 undistorted normalised coordinates (xn, yn) of every pixel (cached)."""
        return _rays(self.width, self.height, self.fx, self.fy, self.cx, self.cy, self.distortion,
                     self._model())

    def _model(self) -> str:
        """The forward model's family: "brown_conrady" or "modified"."""
        return "brown_conrady" if self.distortion_model == "brown_conrady" else "modified"

    def undistort_pixels(self, uv: np.ndarray) -> np.ndarray:
        """(N, 2) pixel coordinates (u, v) -> (N, 2) undistorted normalised (xn, yn)."""
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        xd = (uv[:, 0] - self.cx) / self.fx
        yd = (uv[:, 1] - self.cy) / self.fy
        if self.distortion is None:
            return np.stack([xd, yd], axis=1)
        return np.stack(_undistort(xd, yd, self.distortion, self._model()), axis=1)

    def back_project(self, depth_m: np.ndarray) -> np.ndarray:
        """(H, W) depth in metres -> (H, W, 3) camera-frame points (x = xn z, y = yn z, z)."""
        depth_m = np.asarray(depth_m)
        if depth_m.shape != self.shape:
            raise HandStudioError(f"depth image has shape {depth_m.shape}, camera {self.name} expects {self.shape}")
        r = self.rays()
        out = np.empty(self.shape + (3,), dtype=np.float64)
        np.multiply(r[..., 0], depth_m, out=out[..., 0])
        np.multiply(r[..., 1], depth_m, out=out[..., 1])
        out[..., 2] = depth_m
        return out

    def back_project_pixels(self, u: np.ndarray, v: np.ndarray, z: np.ndarray) -> np.ndarray:
        """Integer pixels u (N,), v (N,) with depths z (N,) metres -> (N, 3) points."""
        r = self.rays().reshape(-1, 2)[np.asarray(v) * self.width + np.asarray(u)]   # (N, 2)
        z = np.asarray(z, dtype=np.float64)
        out = np.empty((z.shape[0], 3))
        np.multiply(r[:, 0], z, out=out[:, 0])
        np.multiply(r[:, 1], z, out=out[:, 1])
        out[:, 2] = z
        return out

    def project(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) camera-frame points -> (N, 2) pixel coordinates (u, v), distortion applied."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        with np.errstate(divide="ignore", invalid="ignore"):
            x = p[:, 0] / p[:, 2]
            y = p[:, 1] / p[:, 2]
        if self.distortion is not None:
            x, y = _distort(x, y, self.distortion, self._model())
        return np.stack([self.fx * x + self.cx, self.fy * y + self.cy], axis=1)

    # -- (de)serialisation ---------------------------------------------------------------
    def to_dict(self) -> dict:
        d = asdict(self)
        d["distortion"] = list(self.distortion) if self.distortion is not None else None
        if self.distortion_model == "brown_conrady":
            del d["distortion_model"]   # the default: files stay as they were before the field
        return d

    @staticmethod
    def from_dict(d, where="camera") -> "Camera":
        """Inverse of to_dict; `where` names the file for error messages."""
        if not isinstance(d, dict):
            raise HandStudioError(f"{where}: camera must be a JSON object, got {type(d).__name__}")
        known = {"width", "height", "fx", "fy", "cx", "cy", "distortion", "depth_unit_m", "name",
                 "distortion_model"}
        unknown = set(d) - known
        if unknown:
            raise HandStudioError(f"{where}: camera has unknown fields {sorted(unknown)}")
        missing = {"width", "height", "fx", "fy", "cx", "cy"} - set(d)
        if missing:
            raise HandStudioError(f"{where}: camera is missing {', '.join(sorted(missing))}")
        kwargs = {k: d[k] for k in known if k in d}
        try:
            return Camera(**kwargs)
        except HandStudioError as e:
            raise HandStudioError(f"{where}: {e}") from None

    def with_(self, **changes) -> "Camera":
        """A copy with some fields changed (validated again)."""
        d = self.to_dict()
        d.update(changes)
        return Camera(**d)


def _distort(x, y, dist, model="brown_conrady"):
    """Forward distortion of undistorted normalised coordinates (module docstring)."""
    k1, k2, p1, p2, k3 = dist
    r2 = x * x + y * y
    radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    if model == "brown_conrady":
        xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        return xd, yd
    xq, yq = x * radial, y * radial
    return (xq + 2 * p1 * xq * yq + p2 * (r2 + 2 * xq * xq),
            yq + 2 * p2 * xq * yq + p1 * (r2 + 2 * yq * yq))


def _undistort(xd, yd, dist, model="brown_conrady", iterations=20):
    """Invert _distort by fixed-point iteration (as OpenCV's undistortPoints and
    librealsense's rs2_deproject_pixel_to_point)."""
    k1, k2, p1, p2, k3 = dist
    x, y = xd.copy(), yd.copy()
    for _ in range(iterations):
        r2 = x * x + y * y
        radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        if model == "brown_conrady":
            dx = 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
            dy = p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        else:
            xq, yq = x * radial, y * radial
            dx = 2 * p1 * xq * yq + p2 * (r2 + 2 * xq * xq)
            dy = 2 * p2 * xq * yq + p1 * (r2 + 2 * yq * yq)
        x = (xd - dx) / radial
        y = (yd - dy) / radial
    return x, y


@functools.lru_cache(maxsize=16)
def _rays(width, height, fx, fy, cx, cy, distortion, model="brown_conrady"):
    u = np.arange(width, dtype=np.float64)
    v = np.arange(height, dtype=np.float64)
    xd = np.broadcast_to((u - cx) / fx, (height, width))
    yd = np.broadcast_to(((v - cy) / fy)[:, None], (height, width))
    if distortion is not None:
        x, y = _undistort(np.array(xd), np.array(yd), distortion, model)
    else:
        x, y = xd, yd
    out = np.ascontiguousarray(np.stack([x, y], axis=-1))
    out.setflags(write=False)
    return out


PRESETS = {
    "kinect2": Camera(512, 424, 365.456, 365.456, 254.878, 205.395,
                      (0.0905474, -0.26819, 0.0, 0.0, 0.0950862), 1e-3, "kinect2"),
    "kinect2-pinhole": Camera(512, 424, 365.456, 365.456, 254.878, 205.395, None, 1e-3, "kinect2-pinhole"),
    "sr305": Camera(640, 480, 476.007, 476.007, 313.683, 242.755, None, 1.25e-4, "sr305"),
    "realsense-d435": Camera(640, 480, 383.0, 383.0, 320.0, 240.0, None, 1e-3, "realsense-d435"),
}


def camera_preset(name: str) -> Camera:
    """The named preset (see module docstring); HandStudioError lists the names otherwise."""
    try:
        return PRESETS[str(name).strip().lower()]
    except KeyError:
        raise HandStudioError(f"unknown camera preset {name!r}; known: {', '.join(sorted(PRESETS))}") from None


def parse_intrinsics(text: str, width: int | None = None, height: int | None = None,
                     depth_unit_m: float | None = None, base: str | Camera = "kinect2") -> Camera:
    """A camera from a string: a preset name, or "fx,fy,cx,cy" (optionally followed by
    ",width,height" and then ",k1,k2,p1,p2,k3").

    Unspecified fields (size, depth unit) come from `base` (a preset name or Camera);
    a custom "fx,fy,cx,cy" string drops the base's distortion unless it lists its own.
    """
    text = str(text).strip()
    base_cam = base if isinstance(base, Camera) else camera_preset(base)
    if text.lower() in PRESETS:
        cam = camera_preset(text)
        changes = {}
    else:
        parts = [p for p in text.replace(";", ",").replace(" ", ",").split(",") if p]
        try:
            nums = [float(p) for p in parts]
        except ValueError:
            raise HandStudioError(
                f"camera intrinsics {text!r}: expected a preset ({', '.join(sorted(PRESETS))}) "
                "or numbers 'fx,fy,cx,cy[,width,height[,k1,k2,p1,p2,k3]]'") from None
        if len(nums) not in (4, 6, 11):
            raise HandStudioError(
                f"camera intrinsics {text!r}: expected 4, 6 or 11 numbers "
                f"'fx,fy,cx,cy[,width,height[,k1,k2,p1,p2,k3]]', got {len(nums)}")
        cam = base_cam
        changes = dict(fx=nums[0], fy=nums[1], cx=nums[2], cy=nums[3], distortion=None, name="custom")
        if len(nums) >= 6:
            if nums[4] != int(nums[4]) or nums[5] != int(nums[5]):
                raise HandStudioError(f"camera intrinsics {text!r}: width and height must be integers")
            changes.update(width=int(nums[4]), height=int(nums[5]))
        if len(nums) == 11:
            changes["distortion"] = tuple(nums[6:11])
    if width is not None:
        changes["width"] = width
    if height is not None:
        changes["height"] = height
    if depth_unit_m is not None:
        changes["depth_unit_m"] = depth_unit_m
    return cam.with_(**changes) if changes else cam
