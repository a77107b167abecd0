"""Intel RealSense cameras through the SDK's Python wheel, pyrealsense2 (imported lazily):
the connected devices, a live depth source, and recording any source to the SDK's own
format (.db3, through a software_device and the SDK's recorder).

    for d in list_devices(): print(d["name"], d["serial"])
    src = RealSenseSource(filters=("spatial", "temporal"))
    src.start(); frame = src.wait_for_frame(); src.stop()

The live source streams the depth sensor's default (native) profile with the device's own
intrinsics, distortion model and depth scale (what the SDK reports for the stream; after a
decimation filter, what it reports for the filtered frames). Optional SDK filters, applied
in this order: "decimation", "spatial", "temporal" (rs.decimation_filter, rs.spatial_filter,
rs.temporal_filter with the SDK's default settings). A device that stops delivering frames
(unplugged, USB link lost) ends the source with a message in `error`; frames already
delivered (and recorded, by any Recorder attached) are kept.

Needs `pip install pyrealsense2` (or handstudio[realsense]) and, on Linux, the libusb
runtime (Debian/Ubuntu: `sudo apt-get install libusb-1.0-0`); without them every entry point
raises a HandStudioError saying so (`realsense_available()` returns that message).
Recordings (.bag, .db3) are read without the SDK: engine.formats.realsense_file.
"""
from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np

from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.data.camera import Camera
from handstudio.engine.data.depth import DepthOptions
from handstudio.engine.data.sources import Sample, ThreadedSource
from handstudio.engine.formats.realsense_file import realsense_camera

INSTALL_HINT = ("RealSense cameras need Intel's SDK for Python, pyrealsense2: `pip install "
                "pyrealsense2` (or `pip install handstudio[realsense]`), and on Linux the libusb "
                "library it loads (Debian/Ubuntu: `sudo apt-get install libusb-1.0-0`)")
FILTERS = ("decimation", "spatial", "temporal")
_RS_MODEL = {"brown_conrady": "brown_conrady", "modified_brown_conrady": "modified_brown_conrady",
             "inverse_brown_conrady": "inverse_brown_conrady"}


def import_pyrealsense2():
    """The pyrealsense2 module; HandStudioError naming the package and the apt library."""
    try:
        import pyrealsense2 as rs
    except ModuleNotFoundError as e:
        raise HandStudioError(f"{INSTALL_HINT} (not installed: {e})") from None
    except ImportError as e:
        what = "libusb-1.0 is missing" if "libusb" in str(e) else "it failed to load"
        raise HandStudioError(f"{INSTALL_HINT} ({what}: {e})") from None
    return rs


def realsense_available() -> str | None:
    """None if pyrealsense2 loads, else the message saying what to install."""
    try:
        import_pyrealsense2()
        return None
    except HandStudioError as e:
        return str(e)


def _info(dev, rs, key, default=""):
    try:
        return str(dev.get_info(key)) if dev.supports(key) else default
    except RuntimeError:
        return default


def list_devices(module=None) -> list:
    """The connected RealSense devices: [{"name", "serial", "product_line", "firmware",
    "usb"}, ...] (empty if none; HandStudioError if the SDK is missing)."""
    rs = module if module is not None else import_pyrealsense2()
    ctx = rs.context()
    out = []
    for dev in ctx.query_devices():
        ci = rs.camera_info
        out.append({"name": _info(dev, rs, ci.name), "serial": _info(dev, rs, ci.serial_number),
                    "product_line": _info(dev, rs, ci.product_line),
                    "firmware": _info(dev, rs, ci.firmware_version),
                    "usb": _info(dev, rs, ci.usb_type_descriptor)})
    return out


def camera_from_profile(rs, profile, depth_scale: float, name: str = "realsense") -> Camera:
    """A Camera from a pyrealsense2 video stream profile and the sensor's depth scale."""
    intr = profile.as_video_stream_profile().get_intrinsics()
    model = str(intr.model).split(".")[-1].replace("_", " ")
    return realsense_camera(name, intr.width, intr.height, intr.fx, intr.fy, intr.ppx, intr.ppy,
                            model, list(intr.coeffs), depth_scale, name=name)


def rs_intrinsics(rs, camera: Camera):
    """pyrealsense2.intrinsics of a Camera (inverse of camera_from_profile)."""
    intr = rs.intrinsics()
    intr.width, intr.height = camera.width, camera.height
    intr.fx, intr.fy, intr.ppx, intr.ppy = camera.fx, camera.fy, camera.cx, camera.cy
    if camera.distortion is None:
        intr.model = rs.distortion.brown_conrady
        intr.coeffs = [0.0] * 5
    else:
        intr.model = getattr(rs.distortion, _RS_MODEL[camera.distortion_model])
        intr.coeffs = [float(c) for c in camera.distortion]
    return intr


class SoftwareCamera:
    """A pyrealsense2.software_device with one Z16 depth stream of `camera`: frames pushed
    with push(depth_m, timestamp_s) come out of it like a camera's (the tests' stand-in for
    a device, and the way SDKRecorder writes any source to the SDK's format)."""

    def __init__(self, camera: Camera, fps: int = 30, name: str = "HandStudio software camera",
                 serial: str = "0", module=None):
        rs = module if module is not None else import_pyrealsense2()
        self.rs, self.camera = rs, camera
        self.device = rs.software_device()
        self.sensor = self.device.add_sensor("Depth")
        vs = rs.video_stream()
        vs.type, vs.index, vs.uid = rs.stream.depth, 0, 0
        vs.width, vs.height, vs.fps, vs.bpp = camera.width, camera.height, int(fps), 2
        vs.fmt = rs.format.z16
        vs.intrinsics = rs_intrinsics(rs, camera)
        self.profile = self.sensor.add_video_stream(vs, True)
        self.sensor.add_read_only_option(rs.option.depth_units, float(camera.depth_unit_m))
        self.device.register_info(rs.camera_info.name, name)
        self.device.register_info(rs.camera_info.serial_number, str(serial))
        self.count = 0

    def push(self, depth_m: np.ndarray, timestamp_s: float) -> None:
        """Emit one depth frame ((H, W) metres; 0 / NaN = no reading) at timestamp_s."""
        rs, cam = self.rs, self.camera
        z = np.asarray(depth_m, dtype=np.float64)
        if z.shape != cam.shape:
            raise HandStudioError(f"software camera: frame {z.shape}, camera {cam.shape}")
        counts = np.rint(np.where(np.isfinite(z) & (z > 0), z, 0) / cam.depth_unit_m)
        f = rs.software_video_frame()
        f.pixels = np.ascontiguousarray(np.minimum(counts, 65535).astype(np.uint16))
        f.bpp, f.stride = 2, 2 * cam.width
        f.timestamp = 1000.0 * float(timestamp_s)
        f.domain = rs.timestamp_domain.system_time
        f.frame_number = self.count
        f.profile = self.profile.as_video_stream_profile()
        f.depth_units = float(cam.depth_unit_m)
        self.sensor.on_video_frame(f)
        self.count += 1


def _depth_sensor(dev, where: str):
    for s in dev.query_sensors():
        if s.is_depth_sensor():
            return s
    raise HandStudioError(f"{where}: has no depth sensor")


def _native_profile(rs, sensor, where: str):
    """The depth sensor's default Z16 depth profile (else its largest at 30 fps, else its
    largest): the camera's native resolution, as the SDK recommends it."""
    profs = [p for p in sensor.get_stream_profiles()
             if p.stream_type() == rs.stream.depth and p.format() == rs.format.z16]
    if not profs:
        raise HandStudioError(f"{where}: the depth sensor offers no Z16 depth stream")
    default = [p for p in profs if p.is_default()]
    if default:
        return default[0]

    def size(p):
        v = p.as_video_stream_profile()
        return v.width() * v.height()
    at30 = [p for p in profs if p.fps() == 30]
    return max(at30 or profs, key=size)


class RealSenseSource(ThreadedSource):
    """Live depth from a RealSense camera (module docstring).

    serial    : the device's serial number, or None for the first device
    filters   : names from FILTERS to apply (SDK post-processing), in FILTERS order
    timeout_s : no frame for this long = the device stopped (reported in .error)
    device    : a pyrealsense2 device to use instead of looking one up (e.g. a
                SoftwareCamera's device)
    module    : the pyrealsense2 module (tests may inject one)
    """

    def __init__(self, serial: str | None = None, filters=(), options: DepthOptions | None = None,
                 timeout_s: float = 2.0, device=None, module=None):
        super().__init__("realsense", options)
        unknown = [f for f in filters if f not in FILTERS]
        if unknown:
            raise HandStudioError(f"unknown RealSense filter(s) {', '.join(unknown)} "
                                  f"(choose from {', '.join(FILTERS)})")
        self.serial, self.timeout_s = serial, float(timeout_s)
        self.filters = tuple(f for f in FILTERS if f in filters)
        self._device, self._module = device, module
        self._sensor = None
        self._removed = threading.Event()

    def _open(self):
        rs = self._module if self._module is not None else import_pyrealsense2()
        self._rs = rs
        dev = self._device
        self._ctx = None
        if dev is None:
            self._ctx = rs.context()
            devs = list(self._ctx.query_devices())
            if self.serial is not None:
                devs = [d for d in devs if _info(d, rs, rs.camera_info.serial_number) == str(self.serial)]
            if not devs:
                which = f"with serial {self.serial} " if self.serial else ""
                raise HandStudioError(f"no RealSense camera {which}found: is it plugged into a USB 3 "
                                      f"port (`handstudio devices` lists what the SDK sees)?")
            dev = devs[0]
            self._ctx.set_devices_changed_callback(self._on_devices_changed)
        self._dev = dev
        self._removed.clear()
        name = _info(dev, rs, rs.camera_info.name, "RealSense")
        serial = _info(dev, rs, rs.camera_info.serial_number, "?")
        self._shown = f"{name} {serial}"
        self._serial_seen = serial
        self.name = f"realsense {serial}"
        sensor = _depth_sensor(dev, self._shown)
        profile = _native_profile(rs, sensor, self._shown)
        self._scale = float(sensor.as_depth_sensor().get_depth_scale())
        self.camera = camera_from_profile(rs, profile, self._scale, name=self._shown)
        self._blocks = [getattr(rs, f + "_filter")() for f in self.filters]
        self._cameras = {}
        self._queue = rs.frame_queue(4)
        sensor.open(profile)
        try:
            sensor.start(self._queue)
        except Exception:
            sensor.close()
            raise
        self._sensor = sensor
        self._t0 = None

    def _on_devices_changed(self, info):
        try:
            if info.was_removed(self._dev):
                self._removed.set()
        except Exception:  # noqa: BLE001 - a callback must not throw into the SDK
            pass

    def _stopped_message(self, why: str) -> str:
        return (f"RealSense {self._shown} stopped sending depth frames ({why}): unplugged or the USB "
                f"link dropped? The {self.frame_count} frame(s) received are kept; start the source "
                f"again to reconnect.")

    def _grab(self):
        deadline = time.monotonic() + self.timeout_s
        while True:
            if self._stop.is_set():
                return None
            if self._removed.is_set():
                raise HandStudioError(self._stopped_message("the device was removed"))
            try:
                fr = self._queue.wait_for_frame(100)
                break
            except RuntimeError:
                if time.monotonic() > deadline:
                    raise HandStudioError(self._stopped_message(
                        f"none for {self.timeout_s:g} s")) from None
        for block in self._blocks:
            fr = block.process(fr)
        vp = fr.profile.as_video_stream_profile()
        key = (vp.width(), vp.height())
        cam = self._cameras.get(key)
        if cam is None:
            cam = self._cameras[key] = camera_from_profile(self._rs, fr.profile, self._scale,
                                                           name=self._shown)
        self.camera = cam
        counts = np.asanyarray(fr.get_data())
        ts_ms = float(fr.get_timestamp())
        if self._t0 is None:
            self._t0 = ts_ms
        z = counts.astype(np.float32) * np.float32(self._scale)
        return self._process(z, (ts_ms - self._t0) * 1e-3, f"{self.name} #{fr.get_frame_number()}")

    def _close(self):
        s, self._sensor = self._sensor, None
        if s is not None:
            try:
                s.stop()
            finally:
                s.close()


class SDKRecorder:
    """Writes the depth samples of a running source to a RealSense .db3 recording through
    the SDK's recorder (the format RealSense Viewer and SDK 2.56+ read), so any source -
    a RealSense, a Kinect v2, a replay, the synthetic hand - records to the SDK's format.

        rec = SDKRecorder("capture.db3", source)   # attaches as a listener
        ...
        rec.close()                                # finishes the file

    The stream's intrinsics, distortion and depth unit are the source's camera; each
    frame keeps the source's timestamp. Samples without depth are skipped (and counted in
    `skipped`).
    """

    def __init__(self, path, source: ThreadedSource | None = None, fps: int = 30, module=None):
        self.path = Path(path)
        if self.path.suffix.lower() != ".db3":
            raise HandStudioError(f"{self.path}: the SDK records to .db3 files (SDK 2.56+)")
        if self.path.exists():
            raise HandStudioError(f"{self.path}: exists; choose a new file to record to")
        self.fps, self._module = int(fps), module
        self.source = None
        self.error: str | None = None
        self.written = self.skipped = 0
        self._lock = threading.Lock()
        self._cam = self._recorder = self._sensor = None
        self.closed = False
        if source is not None:
            self.attach(source)

    def attach(self, source: ThreadedSource) -> None:
        self.source = source
        source.add_listener(self.write)

    def _start(self, camera: Camera):
        rs = self._module if self._module is not None else import_pyrealsense2()
        name = getattr(self.source, "name", "HandStudio")
        self._cam = SoftwareCamera(camera, self.fps, name=f"HandStudio ({name})", module=rs)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._recorder = rs.recorder(str(self.path), self._cam.device)
        sensor = self._recorder.query_sensors()[0]
        sensor.open(sensor.get_stream_profiles()[0])
        sensor.start(lambda frame: None)
        self._sensor = sensor

    def write(self, sample: Sample) -> None:
        """Record one sample (called on the source's thread)."""
        with self._lock:
            if self.closed:
                return
            if sample.depth is None:
                self.skipped += 1
                return
            camera = self.source.camera if self.source is not None else None
            if camera is None and sample.frame is not None:
                camera = sample.frame.camera
            if camera is None:
                raise HandStudioError(f"{self.path}: the source has no camera to record with")
            if self._cam is None:
                self._start(camera)
            elif camera.shape != self._cam.camera.shape:
                raise HandStudioError(f"{self.path}: the source changed resolution mid-recording "
                                      f"({self._cam.camera.shape} -> {camera.shape})")
            self._cam.push(sample.depth, sample.timestamp)
            self.written += 1

    def __len__(self):
        return self.written

    def close(self) -> None:
        """Detach and finish the file (the SDK writes it when its recorder is released)."""
        if self.source is not None:
            self.source.remove_listener(self.write)
        with self._lock:
            if self.closed:
                return
            self.closed = True
            s, self._sensor = self._sensor, None
            if s is not None:
                try:
                    s.stop()
                finally:
                    s.close()
            self._recorder = None
            self._cam = None
