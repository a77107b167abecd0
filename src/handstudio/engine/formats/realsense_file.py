"""RealSense recordings read without the SDK: `.bag` (ROS1, what RealSense Viewer and the
SDK wrote until 2.55) and `.db3` (ROS2 SQLite, what SDK 2.56+ writes).

    rec = read_realsense("capture.db3")       # a FrameSequence: len, depth(i), frame(i)
    rec.camera                                # the depth stream's intrinsics, model, unit
    frames = [rec.frame(i) for i in range(0, len(rec), 10)]

Layout (librealsense/src/media/readme.md, file version 3/4; checked against files that
pyrealsense2 2.59 writes and plays back). Every topic starts /device_0/sensor_S/...; the
depth stream is Depth_0:

    ROS1 .bag (rosbag 2.0, message definitions inside)
      /file_version                                std_msgs/UInt32 (3)
      /device_0/info                               diagnostic_msgs/KeyValue, one per field
      /device_0/sensor_S/Depth_0/info              realsense_msgs/StreamInfo (fps, encoding)
      /device_0/sensor_S/Depth_0/info/camera_info  sensor_msgs/CameraInfo: K = [fx 0 ppx
                                                   0 fy ppy 0 0 1], D = 5 coefficients,
                                                   distortion_model = the SDK's model name
      /device_0/sensor_S/option/Depth Units/value  std_msgs/Float32, metres per count
      /device_0/sensor_S/Depth_0/image/data        sensor_msgs/Image "mono16" (Z16)
    ROS2 .db3 (SQLite tables topics, messages; CDR payloads)
      /device_0/info, .../Depth_0/info             std_msgs/String "key=value;key=value"
      .../Depth_0/camera_info                      std_msgs/String "width=..;height=..;fx=..;
                                                   ppx=..;fy=..;ppy=..;model=..;coeffs=a,b,c,d,e"
      .../option/Depth_Units/value                 std_msgs/String "0.000125"
      .../Depth_0/image/data/compressedDepth       sensor_msgs/CompressedImage "16UC1;
                                                   compressedDepth png": a 12-byte header,
                                                   then a 16-bit PNG (also read: raw
                                                   .../image/data Images, "; zstd; " payloads)
      .../Depth_0/image/metadata                   std_msgs/String "Frame number=..;..."

Timestamps are the recording's own: each frame's capture timestamp as the SDK gives it to
frame.get_timestamp() (ROS2: the metadata's "timestamp", ROS1: the image header's stamp;
milliseconds of the stream's clock), in seconds from the first depth frame; where a file
lacks them (a ROS1 bag with compressed chunks, whose headers cannot be read without
decompressing every frame) the message times, when the SDK received each frame, which is
what RealSense playback paces by (meta["timestamps"] says which). The distortion model names map onto
engine.data.camera.DISTORTION_MODELS; "Ftheta" and "Kannala Brandt4" (fisheye streams) are
refused. Files are untrusted: sizes are checked against the stream's width x height before
pixels are decoded, compressed ROS1 chunks are decompressed to at most MAX_CHUNK_BYTES, and
every failure is a HandStudioError naming the file.
"""
from __future__ import annotations

import bz2
import io
import re
import sqlite3
import struct
import threading
from dataclasses import dataclass, field, replace
from pathlib import Path
from urllib.parse import quote

import numpy as np
from PIL import Image

from handstudio.engine.core import guard
from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.data.camera import Camera
from handstudio.engine.data.depth import depth_counts_to_metres
from handstudio.engine.formats.depth_image import depth_counts16
from handstudio.engine.formats.sequence import FrameSequence
from handstudio.engine.formats.table import Format, register

SUFFIXES = (".bag", ".db3")
MAX_CHUNK_BYTES = 256 << 20        # a ROS1 chunk larger than this decompressed is refused
FRAME_SEP = "#"                   # "capture.db3#12": frame 12 of a recording (projects)
RS2_MODELS = {"none": None, "brown conrady": "brown_conrady",
              "modified brown conrady": "modified_brown_conrady",
              "inverse brown conrady": "inverse_brown_conrady", "plumb_bob": "brown_conrady"}
_DEPTH_TOPIC = re.compile(r"^/device_(\d+)/sensor_(\d+)/Depth_(\d+)/image/data(/compressed\w*)?$")
_STREAM_INFO_MSG = "uint32 fps\nstring encoding\nbool is_recommended\n"


def is_realsense_file(path) -> bool:
    """True for a regular file named *.bag or *.db3."""
    p = Path(path)
    return p.suffix.lower() in SUFFIXES and p.is_file()


def realsense_camera(where: str, width, height, fx, fy, ppx, ppy, model: str, coeffs,
                     depth_unit_m: float, name: str = "realsense") -> Camera:
    """A Camera from the SDK's intrinsics (rs2_intrinsics fields, the model's name as the SDK
    prints it, e.g. "Brown Conrady") and depth scale; HandStudioError naming `where`."""
    key = str(model).strip().lower().replace("_", " ") if model is not None else "none"
    if key == "plumb bob":
        key = "plumb_bob"
    coeffs = [float(c) for c in (coeffs if coeffs is not None else [])]
    if key not in RS2_MODELS:
        if not any(coeffs):
            key = "none"        # e.g. a fisheye model name with zero coefficients
        else:
            raise HandStudioError(f"{where}: distortion model {model!r} is not supported "
                                  f"(supported: None, Brown Conrady, Modified Brown Conrady, "
                                  f"Inverse Brown Conrady)")
    dist_model = RS2_MODELS[key]
    dist = None
    if dist_model is not None and any(coeffs):
        if len(coeffs) < 5:
            raise HandStudioError(f"{where}: expected 5 distortion coefficients, got {len(coeffs)}")
        dist = tuple(coeffs[:5])
    try:
        return Camera(int(width), int(height), float(fx), float(fy), float(ppx), float(ppy), dist,
                      float(depth_unit_m), name, dist_model or "brown_conrady")
    except (HandStudioError, TypeError, ValueError) as e:
        raise HandStudioError(f"{where}: bad depth stream intrinsics ({e})") from None


def _kv(text: str) -> dict:
    """"a=1;b=2" -> {"a": "1", "b": "2"} (the ROS2 layout's strings)."""
    out = {}
    for part in str(text).split(";"):
        if part:
            k, _, v = part.partition("=")
            out[k.strip()] = v.strip()
    return out


@dataclass(frozen=True, eq=False)
class RealSenseRecording(FrameSequence):
    """A RealSense recording (module docstring): a FrameSequence (engine.formats.sequence)
    of depth frames.

    path       : Path of the .bag / .db3 file
    camera     : Camera of the depth stream (intrinsics, distortion model, depth unit)
    frame_rate : the stream's nominal fps
    timestamps : (F,) float seconds from the first depth frame (message times)
    device     : {"Name": ..., "Serial Number": ..., ...} as recorded
    container  : "ros1" or "ros2"
    """

    path: Path
    camera: Camera
    frame_rate: float
    timestamps: np.ndarray = field(repr=False)
    device: dict = field(default_factory=dict, repr=False)
    container: str = "ros2"
    side: str = "right"
    group: str | None = None
    kind: str = "depth"
    meta: dict = field(default_factory=dict, repr=False)
    _refs: tuple = field(default=(), repr=False)           # per frame: where its message is
    _io: object = field(default=None, repr=False)          # the shared open file

    @property
    def name(self) -> str:
        return self.path.name

    def __len__(self) -> int:
        return len(self._refs)

    def frame_ref(self, i: int) -> str:
        """"FILE#i": how projects and results name frame i."""
        return f"{self.path}{FRAME_SEP}{self.meta.get('indices', range(len(self)))[i]}"

    def depth(self, i: int) -> np.ndarray:
        """(H, W) float32 metres of depth frame i."""
        if not -len(self) <= i < len(self):
            raise HandStudioError(f"{self.path}: frame {i} out of range (0..{len(self) - 1})")
        raw = self._io.read_depth(self._refs[i], self.camera, self.frame_label(i))
        return depth_counts_to_metres(raw, self.camera.depth_unit_m, where=self.frame_label(i))

    def _take(self, idx) -> "RealSenseRecording":
        base = np.asarray(self.meta.get("indices", np.arange(len(self))))
        meta = dict(self.meta, indices=[int(x) for x in base[idx]])
        return replace(self, timestamps=np.asarray(self.timestamps)[idx],
                       _refs=tuple(self._refs[int(i)] for i in idx), meta=meta)


# ---------------------------------------------------------------------------------------
# reading
# ---------------------------------------------------------------------------------------
def read_realsense(path) -> RealSenseRecording:
    """Open a RealSense .bag or .db3 recording (module docstring); HandStudioError if the
    file is not one or holds no depth stream."""
    path = Path(path)
    fh, size = guard.open_regular(path, "RealSense recording")   # regular files only
    with fh:
        head = fh.read(16)
    if size == 0:
        raise HandStudioError(f"{path}: file is empty")
    with guard.memory_guard(path):
        if head.startswith(b"#ROSBAG V2.0"):
            return _Ros1(path).open()
        if head.startswith(b"SQLite format 3\x00"):
            return _Ros2(path).open()
    kind = "ROS1 .bag" if path.suffix.lower() == ".bag" else "ROS2 .db3"
    raise HandStudioError(f"{path}: not a RealSense recording (expected a {kind} file: "
                          f"'#ROSBAG V2.0' or SQLite header)")


_CACHE: dict = {}
_CACHE_LOCK = threading.Lock()


def read_realsense_cached(path) -> RealSenseRecording:
    """read_realsense, reusing the last few opened files while they are unchanged (a
    project names each frame "FILE#i": its frames open the file once)."""
    p = Path(path).resolve()
    try:
        st = p.stat()
    except OSError:
        return read_realsense(path)
    key = (str(p), st.st_size, st.st_mtime_ns)
    with _CACHE_LOCK:
        rec = _CACHE.get(key)
    if rec is None:
        rec = read_realsense(p)
        with _CACHE_LOCK:
            if len(_CACHE) >= 4:
                _CACHE.pop(next(iter(_CACHE)))
            _CACHE[key] = rec
    return rec


def frame_in_recording(ref) -> tuple:
    """(recording, index) for a frame reference "FILE.bag#i" / "FILE.db3#i" of a RealSense
    recording, else (None, -1)."""
    text = str(ref)
    head, sep, tail = text.rpartition(FRAME_SEP)
    if sep and Path(head).suffix.lower() in SUFFIXES and tail.isdigit():
        rec = read_realsense_cached(head)
        i = int(tail)
        if i >= len(rec):
            raise HandStudioError(f"{head}: has {len(rec)} frames, no frame {i}")
        return rec, i
    return None, -1


def _typestore(ros1: bool):
    try:
        from rosbags.typesys import Stores, get_types_from_msg, get_typestore
    except ImportError:
        raise HandStudioError("reading RealSense recordings needs the rosbags package: "
                              "pip install rosbags") from None
    ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    if ros1:
        ts.register(get_types_from_msg(_STREAM_INFO_MSG, "realsense_msgs/msg/StreamInfo"))
    return ts


def _pick_depth_topic(names, where):
    """The first depth image topic (lowest device, sensor, stream) of a topic list."""
    found = sorted((tuple(int(g) for g in m.groups()[:3]), n) for n in names
                   if (m := _DEPTH_TOPIC.match(n)))
    if not found:
        raise HandStudioError(f"{where}: the recording has no depth stream "
                              f"(no /device_N/sensor_N/Depth_N/image/data topic)")
    (dev, sensor, stream), topic = found[0]
    return topic, f"/device_{dev}/sensor_{sensor}", f"/device_{dev}/sensor_{sensor}/Depth_{stream}"


def _decode_image(msg, camera: Camera, where: str) -> np.ndarray:
    """sensor_msgs Image (mono16 / 16UC1 / Z16) -> (H, W) uint16."""
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    if (h, w) != camera.shape:
        raise HandStudioError(f"{where}: image is {w} x {h}, the stream {camera.width} x {camera.height}")
    enc = str(msg.encoding).lower()
    if enc not in ("mono16", "16uc1", "z16"):
        raise HandStudioError(f"{where}: depth encoding {msg.encoding!r} is not 16-bit depth")
    data = np.asarray(msg.data, dtype=np.uint8)
    if step < 2 * w or data.size < step * h:
        raise HandStudioError(f"{where}: image data is {data.size} bytes, need {step} x {h} "
                              f"(step >= {2 * w})")
    rows = data[:step * h].reshape(h, step)[:, :2 * w]
    return np.ascontiguousarray(rows).view(">u2" if msg.is_bigendian else "<u2").astype(np.uint16)


def _png_size(data: bytes):
    if len(data) < 24 or bytes(data[:8]) != b"\x89PNG\r\n\x1a\n" or bytes(data[12:16]) != b"IHDR":
        return None
    return struct.unpack(">II", bytes(data[16:24]))


def _decode_compressed(msg, camera: Camera, where: str) -> np.ndarray:
    """sensor_msgs CompressedImage (compressedDepth PNG, PNG or zstd raw) -> (H, W) uint16."""
    fmt = str(msg.format)
    data = memoryview(np.ascontiguousarray(msg.data, dtype=np.uint8)).cast("B")
    n = camera.width * camera.height
    if "; zstd" in fmt:
        try:
            from backports import zstd  # Python < 3.14 (a dependency of rosbags)
        except ImportError:                   # pragma: no cover - Python 3.14
            from compression import zstd
        try:
            raw = zstd.ZstdDecompressor().decompress(bytes(data), max_length=2 * n + 1)
        except Exception as e:  # noqa: BLE001 - any corrupt payload
            raise HandStudioError(f"{where}: zstd depth payload does not decode ({e})") from None
        if len(raw) != 2 * n:
            raise HandStudioError(f"{where}: depth payload is {len(raw)} bytes, need {2 * n}")
        return np.frombuffer(raw, "<u2").reshape(camera.shape).copy()
    if "compresseddepth" in fmt.lower():
        data = data[12:]                      # compressed_depth_image_transport's ConfigHeader
    size = _png_size(data)
    if size is None:
        raise HandStudioError(f"{where}: compressed depth is not a PNG (format {fmt!r})")
    if size != (camera.width, camera.height):
        raise HandStudioError(f"{where}: PNG is {size[0]} x {size[1]}, the stream "
                              f"{camera.width} x {camera.height}")
    fast = _png16_unfiltered(data, camera)
    if fast is not None:
        return fast

    try:
        with Image.open(io.BytesIO(bytes(data))) as im:
            im.load()
            a = np.array(im)
    except Exception as e:  # noqa: BLE001 - Pillow raises many types on corrupt data
        raise HandStudioError(f"{where}: depth PNG does not decode ({type(e).__name__}: {e})") from None
    if a.shape != camera.shape:
        raise HandStudioError(f"{where}: depth PNG has shape {a.shape}, expected {camera.shape}")
    return a.astype(np.uint16, copy=False)


def _png16_unfiltered(data: bytes, camera: Camera):
    """The SDK's own depth PNGs (16-bit grey, not interlaced, every row filter 0: the SDK
    writes them so) decoded by inflating alone (ISA-L's inflate when the isal package is
    installed: about 3x zlib's speed on these frames, the larger part of reading one); None
    for any other PNG (Pillow decodes those)."""
    try:
        from isal import isal_zlib as zlib
    except ImportError:                                   # pragma: no cover - isal is a dependency
        import zlib
    h, w = camera.height, camera.width
    if bytes(data[24:29]) != bytes([16, 0, 0, 0, 0]):    # bit depth, colour, comp., filter, interlace
        return None
    idat, pos = [], 8
    while pos + 8 <= len(data):
        n = int.from_bytes(data[pos:pos + 4], "big")
        kind = bytes(data[pos + 4:pos + 8])
        if kind == b"IDAT":
            idat.append(data[pos + 8:pos + 8 + n])
        elif kind == b"IEND":
            break
        pos += 12 + n
    need = h * (1 + 2 * w)
    try:
        d = zlib.decompressobj()
        raw = d.decompress(idat[0] if len(idat) == 1 else b"".join(idat), need + 1)
    except zlib.error:
        return None
    if len(raw) != need:
        return None
    if np.frombuffer(raw, np.uint8)[::1 + 2 * w].any():  # a filtered row: leave it to Pillow
        return None
    # big-endian samples after each row's filter byte, byte-swapped in one pass
    return np.ndarray((h, w), dtype=">u2", buffer=raw, offset=1, strides=(1 + 2 * w, 2)).astype(np.uint16)


class _Ros2:
    """ROS2 SQLite (.db3) reader: one read-only connection, used under a lock."""

    def __init__(self, path: Path):
        self.path = path
        self.lock = threading.Lock()
        self.conn = None

    def _connect(self):
        if self.conn is None:
            uri = f"file:{quote(str(self.path.resolve()))}?mode=ro&immutable=1"
            self.conn = sqlite3.connect(uri, uri=True, check_same_thread=False)
        return self.conn

    _WORDS = {int: "an integer", str: "text", bytes: "a blob"}

    def _query(self, sql, args=(), types=()):
        """The rows of `sql`; `types` (one Python type per column: int, str, bytes) are
        checked, since SQLite stores any value in any column (a NULL or text id of a
        damaged file would otherwise fail later without naming the file)."""
        try:
            rows = self._connect().execute(sql, args).fetchall()
        except sqlite3.Error as e:
            raise HandStudioError(f"{self.path}: not a readable ROS2 recording ({e})") from None
        if types:
            cols = [c.strip().split()[-1] for c in
                    re.match(r"\s*SELECT\s+(.*?)\s+FROM", sql, re.S | re.I).group(1).split(",")]
            table = re.search(r"FROM\s+(\w+)", sql, re.I).group(1)
            for row in rows:
                for v, t, c in zip(row, types, cols):
                    if not isinstance(v, t) or (t is int and isinstance(v, bool)):
                        got = "NULL" if v is None else self._WORDS.get(type(v), type(v).__name__)
                        raise HandStudioError(f"{self.path}: not a readable ROS2 recording (a "
                                              f"{table} row's {c} is {got}, not "
                                              f"{self._WORDS[t]})")
        return rows

    def open(self) -> RealSenseRecording:
        where = str(self.path)
        ts = _typestore(ros1=False)
        with self.lock:
            topics = {int(i): (str(n), str(t)) for i, n, t in
                      self._query("SELECT id, name, type FROM topics", (), (int, str, str))}
        by_name = {n: (i, t) for i, (n, t) in topics.items()}
        image_topic, sensor, stream = _pick_depth_topic(by_name, where)

        def first_string(name):
            if name not in by_name:
                return None
            tid, typ = by_name[name]
            rows = self._locked("SELECT data FROM messages WHERE topic_id = ? ORDER BY id LIMIT 1",
                                (tid,), (bytes,))
            if not rows:
                return None
            return self._des(ts, rows[0][0], typ, name)

        def string_value(name):
            m = first_string(name)
            return None if m is None else str(getattr(m, "data", ""))

        intr = string_value(stream + "/camera_info")
        units = string_value(sensor + "/option/Depth_Units/value")
        info = _kv(string_value(stream + "/info") or "")
        device = _kv(string_value("/device_0/info") or "")
        if intr is not None:
            k = _kv(intr)
            try:
                cam_args = (k["width"], k["height"], k["fx"], k["fy"], k["ppx"], k["ppy"],
                            k.get("model", "None"),
                            [c for c in k.get("coeffs", "").split(",") if c.strip()])
            except KeyError as e:
                raise HandStudioError(f"{where}: depth camera_info lacks {e}") from None
        else:                                  # only the per-frame CameraInfo (plumb_bob)
            m = first_string(stream + "/image/camera_info")
            if m is None:
                raise HandStudioError(f"{where}: no intrinsics for the depth stream")
            K = np.asarray(m.k, float)
            cam_args = (m.width, m.height, K[0], K[4], K[2], K[5], m.distortion_model, list(m.d))
        unit = _float(units, where, "depth units") if units is not None else None
        tid, typ = by_name[image_topic]
        rows = self._locked("SELECT id, timestamp FROM messages WHERE topic_id = ? ORDER BY timestamp, id",
                            (tid,), (int, int))
        if not rows:
            raise HandStudioError(f"{where}: the depth stream has no frames")
        if unit is None:                       # fall back to the first frame's metadata
            md = by_name.get(stream + "/image/metadata")
            if md is not None:
                r = self._locked("SELECT data FROM messages WHERE topic_id = ? ORDER BY id LIMIT 1",
                                 (md[0],), (bytes,))
                if r:
                    u = _kv(self._des(ts, r[0][0], md[1], stream).data).get("depth_units")
                    unit = _float(u, where, "depth units") if u else None
        if unit is None or unit <= 0:
            raise HandStudioError(f"{where}: the recording does not say its depth units")
        name = device.get("Name", "realsense")
        camera = realsense_camera(where, *cam_args, unit, name=name)
        t = np.array([r[1] for r in rows], dtype=np.float64) * 1e-9
        t, source = self._frame_times(ts, by_name.get(stream + "/image/metadata"), rows, t)
        fps = _float(info.get("fps", "30"), where, "fps") or 30.0
        refs = tuple((int(r[0]), typ) for r in rows)
        self.ts, self.image_topic = ts, image_topic
        return RealSenseRecording(self.path, camera, fps, t - t[0], device, "ros2",
                                  meta={"topic": image_topic, "encoding": info.get("encoding"),
                                        "timestamps": source,
                                        "file_version": _file_version(first_string("/file_version"))},
                                  _refs=refs, _io=self)

    def _frame_times(self, ts, md, rows, t_msg):
        """(seconds, "frame timestamps") from each frame's metadata message (same message
        time as the frame), else (the message times, "message times")."""
        if md is None:
            return t_msg, "message times"
        found = {}
        for stamp, data in self._locked("SELECT timestamp, data FROM messages WHERE topic_id = ?",
                                        (md[0],), (int, bytes)):
            try:
                v = float(_kv(ts.deserialize_cdr(bytes(data), md[1]).data).get("timestamp", "nan"))
            except Exception:  # noqa: BLE001 - a bad metadata message: use message times
                return t_msg, "message times"
            found.setdefault(int(stamp), v)
        t = np.array([found.get(int(r[1]), np.nan) for r in rows], dtype=np.float64) * 1e-3
        if not np.isfinite(t).all():
            return t_msg, "message times"
        return t, "frame timestamps"

    def _locked(self, sql, args=(), types=()):
        with self.lock:
            return self._query(sql, args, types)

    def _des(self, ts, data, typ, where):
        try:
            return ts.deserialize_cdr(bytes(data), typ)
        except Exception as e:  # noqa: BLE001 - rosbags raises several types on bad data
            raise HandStudioError(f"{self.path}: message on {where} does not decode "
                                  f"({type(e).__name__}: {e})") from None

    def read_depth(self, ref, camera: Camera, where: str) -> np.ndarray:
        mid, typ = ref
        rows = self._locked("SELECT data FROM messages WHERE id = ?", (mid,), (bytes,))
        if not rows:
            raise HandStudioError(f"{where}: message {mid} is missing")
        msg = self._des(self.ts, rows[0][0], typ, where)
        if typ.endswith("CompressedImage"):
            return _decode_compressed(msg, camera, where)
        return _decode_image(msg, camera, where)


class _Ros1:
    """ROS1 bag reader (rosbags), one open reader used under a lock."""

    def __init__(self, path: Path):
        self.path = path
        self.lock = threading.Lock()
        self.reader = None

    def _open_reader(self):
        try:
            from rosbags.rosbag1 import Reader
        except ImportError:
            raise HandStudioError("reading RealSense .bag files needs the rosbags package: "
                                  "pip install rosbags") from None
        r = Reader(self.path)
        try:
            r.open()
        except Exception as e:  # noqa: BLE001 - ReaderError, AssertionError, struct.error ...
            raise HandStudioError(f"{self.path}: not a readable ROS1 bag ({type(e).__name__}: {e})") from None
        for pos, chunk in list(r.chunks.items()):   # bound what a chunk may decompress to
            r.chunks[pos] = chunk._replace(decompressor=_bounded(chunk.decompressor, self.path))
        return r

    def _messages(self, conns, start=None, stop=None):
        try:
            yield from self.reader.messages(conns, start=start, stop=stop)
        except HandStudioError:
            raise
        except Exception as e:  # noqa: BLE001 - corrupt chunks and records
            raise HandStudioError(f"{self.path}: damaged bag ({type(e).__name__}: {e})") from None

    def open(self) -> RealSenseRecording:
        where = str(self.path)
        ts = _typestore(ros1=True)
        self.reader = r = self._open_reader()
        conns = {}
        for c in r.connections:
            conns.setdefault(c.topic, []).append(c)
        image_topic, sensor, stream = _pick_depth_topic(conns, where)

        def messages(topic):
            out = []
            with self.lock:
                for c, _, raw in self._messages(conns.get(topic, [])):
                    out.append(self._des(ts, raw, c.msgtype, topic))
            return out

        device = {str(m.key): str(m.value) for m in messages("/device_0/info") if hasattr(m, "key")}
        info = messages(stream + "/info")
        cinfo = messages(stream + "/info/camera_info")
        units = messages(sensor + "/option/Depth Units/value")
        if not cinfo:
            raise HandStudioError(f"{where}: no intrinsics for the depth stream "
                                  f"({stream}/info/camera_info)")
        m = cinfo[0]
        K = np.asarray(m.K, float)
        if not units:
            raise HandStudioError(f"{where}: the recording does not say its depth units "
                                  f"({sensor}/option/Depth Units/value)")
        unit = float(units[0].data)
        camera = realsense_camera(where, m.width, m.height, K[0], K[4], K[2], K[5],
                                  m.distortion_model, list(np.asarray(m.D, float)), unit,
                                  name=device.get("Name", "realsense"))
        fps = float(getattr(info[0], "fps", 30) or 30) if info else 30.0
        refs, times = [], []
        seen = {}
        for c in conns[image_topic]:
            for entry in r.indexes.get(c.id, []):
                k = seen.get(entry.time, 0)
                seen[entry.time] = k + 1
                refs.append((entry.time, k, c.msgtype))
                times.append(entry.time)
        if not refs:
            raise HandStudioError(f"{where}: the depth stream has no frames")
        order = np.argsort(np.array(times, dtype=np.int64), kind="stable")
        refs = tuple(refs[i] for i in order)
        t = np.array([ref[0] for ref in refs], dtype=np.float64) * 1e-9
        stamps = self._header_stamps(conns[image_topic], refs)
        source = "message times" if stamps is None else "frame timestamps"
        t = t if stamps is None else stamps
        self.ts, self.conns = ts, conns[image_topic]
        version = messages("/file_version")
        return RealSenseRecording(self.path, camera, fps, t - t[0], device, "ros1",
                                  meta={"topic": image_topic, "timestamps": source,
                                        "encoding": getattr(info[0], "encoding", None) if info else None,
                                        "file_version": _file_version(version[0] if version else None)},
                                  _refs=refs, _io=self)

    def _header_stamps(self, conns, refs):
        """(F,) seconds: the images' header stamps, read straight from uncompressed chunks
        (a few bytes per frame); None if a chunk is compressed or a record is not where
        the index says."""
        r = self.reader
        entries = {}
        for c in conns:
            for e in r.indexes.get(c.id, []):
                entries.setdefault(e.time, []).append(e)
        out = np.empty(len(refs))
        with open(self.path, "rb") as fh:
            for i, (t, k, _) in enumerate(refs):
                e = entries[t][k]
                chunk = r.chunks[e.chunk_pos]
                if not getattr(chunk.decompressor, "uncompressed", False):
                    return None
                fh.seek(chunk.datapos + e.offset)
                head = fh.read(4)
                if len(head) < 4:
                    return None
                (hlen,) = struct.unpack("<I", head)
                header = fh.read(hlen)
                if len(header) != hlen or b"op=\x02" not in header:
                    return None
                body = fh.read(16)
                if len(body) < 16:
                    return None
                _, _seq, sec, nsec = struct.unpack("<IIII", body)
                out[i] = sec + nsec * 1e-9
        return out

    def _des(self, ts, raw, typ, where):
        try:
            return ts.deserialize_ros1(raw, typ)
        except Exception as e:  # noqa: BLE001
            raise HandStudioError(f"{self.path}: message on {where} does not decode "
                                  f"({type(e).__name__}: {e})") from None

    def read_depth(self, ref, camera: Camera, where: str) -> np.ndarray:
        t, k, typ = ref
        with self.lock:
            got = [raw for _, _, raw in self._messages(self.conns, start=t, stop=t + 1)]
        if len(got) <= k:
            raise HandStudioError(f"{where}: message at {t} ns is missing")
        return _decode_image(self._des(self.ts, got[k], typ, where), camera, where)


def _bounded(decompress, path):
    """A chunk decompressor that refuses output beyond MAX_CHUNK_BYTES."""

    def run(data: bytes) -> bytes:
        if decompress is bz2.decompress:
            d = bz2.BZ2Decompressor()
            out = d.decompress(data, max_length=MAX_CHUNK_BYTES)
            done = d.eof
        else:
            try:
                import lz4.frame
            except ImportError:                      # pragma: no cover - rosbags needs lz4
                lz4 = None
            if lz4 is not None and decompress is lz4.frame.decompress:
                d = lz4.frame.LZ4FrameDecompressor()
                out = d.decompress(data, max_length=MAX_CHUNK_BYTES)
                done = d.eof
            else:
                out, done = decompress(data), True
        if not done or len(out) > MAX_CHUNK_BYTES:
            raise HandStudioError(f"{path}: a bag chunk decompresses to more than "
                                  f"{MAX_CHUNK_BYTES >> 20} MiB")
        return out

    from rosbags.rosbag1.reader import decompressors
    run.uncompressed = decompress is decompressors.get("none")
    return run


def _float(text, where, what) -> float:
    try:
        v = float(text)
    except (TypeError, ValueError):
        raise HandStudioError(f"{where}: {what} {text!r} is not a number") from None
    if not np.isfinite(v):
        raise HandStudioError(f"{where}: {what} {text!r} is not finite")
    return v


def _file_version(msg):
    if msg is None:
        return None
    try:
        return int(getattr(msg, "data"))
    except (TypeError, ValueError):
        return None


# ---------------------------------------------------------------------------------------
# writing a RealSense Viewer style ROS1 bag (no SDK needed)
# ---------------------------------------------------------------------------------------
def write_bag(path, camera: Camera, depths, timestamps=None, device_name: str = "HandStudio",
              serial: str = "0", fps: int = 30, compression: str | None = None) -> Path:
    """Write depth frames as a ROS1 .bag in the layout RealSense Viewer records (module
    docstring): file version 3, one depth stream, static topics at time 1 ns (ROS1's
    smallest valid time), frames at their timestamps.

    camera     : the stream's Camera (its distortion model is written under the SDK's name)
    depths     : iterable of (H, W) float metres
    timestamps : (F,) seconds (default i / fps)
    compression: None, "lz4" or "bz2" (chunk compression)
    """
    from rosbags.rosbag1 import Writer

    ts = _typestore(ros1=True)
    M = ts.types
    path = Path(path)
    if path.exists():
        path.unlink()
    names = {"brown_conrady": "Brown Conrady", "modified_brown_conrady": "Modified Brown Conrady",
             "inverse_brown_conrady": "Inverse Brown Conrady"}
    model = "None" if camera.distortion is None else names[camera.distortion_model]
    coeffs = np.zeros(5) if camera.distortion is None else np.asarray(camera.distortion, float)
    Time, Header, KV = M["builtin_interfaces/msg/Time"], M["std_msgs/msg/Header"], M["diagnostic_msgs/msg/KeyValue"]
    depths = list(depths)
    if timestamps is None:
        timestamps = np.arange(len(depths)) / float(fps)
    writer = Writer(path)
    if compression:
        writer.set_compression(Writer.CompressionFormat[compression.upper()])
    with writer as w:
        def put(topic, typ, t_ns, msg):
            if topic not in conns:
                conns[topic] = w.add_connection(topic, typ, typestore=ts)
            w.write(conns[topic], int(t_ns), ts.serialize_ros1(msg, typ))
        conns = {}
        put("/file_version", "std_msgs/msg/UInt32", 1, M["std_msgs/msg/UInt32"](data=3))
        for k, v in (("Name", device_name), ("Serial Number", serial)):
            put("/device_0/info", "diagnostic_msgs/msg/KeyValue", 1, KV(key=k, value=v))
        put("/device_0/sensor_0/info", "diagnostic_msgs/msg/KeyValue", 1, KV(key="Name", value="Stereo Module"))
        put("/device_0/sensor_0/Depth_0/info", "realsense_msgs/msg/StreamInfo", 1,
            M["realsense_msgs/msg/StreamInfo"](fps=int(fps), encoding="mono16", is_recommended=True))
        zero = Time(sec=0, nanosec=0)
        ci = M["sensor_msgs/msg/CameraInfo"](
            header=Header(seq=0, stamp=zero, frame_id=""), height=camera.height, width=camera.width,
            distortion_model=model, D=coeffs,
            K=np.array([camera.fx, 0, camera.cx, 0, camera.fy, camera.cy, 0, 0, 1.0]),
            R=np.zeros(9), P=np.zeros(12), binning_x=0, binning_y=0,
            roi=M["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0,
                                                      do_rectify=False))
        put("/device_0/sensor_0/Depth_0/info/camera_info", "sensor_msgs/msg/CameraInfo", 1, ci)
        put("/device_0/sensor_0/option/Depth Units/value", "std_msgs/msg/Float32", 1,
            M["std_msgs/msg/Float32"](data=float(camera.depth_unit_m)))
        for i, (z, t) in enumerate(zip(depths, timestamps)):
            z = np.asarray(z, dtype=np.float64)
            if z.shape != camera.shape:
                raise HandStudioError(f"{path}: frame {i} is {z.shape}, the camera {camera.shape}")
            data = depth_counts16(z, camera.depth_unit_m, f"{path}: frame {i}").astype("<u2").tobytes()
            t_ns = 1_000_000 + int(round(float(t) * 1e9))
            ms = 1000.0 * float(t)
            stamp = Time(sec=int(ms // 1000), nanosec=int(round((ms / 1000.0 - int(ms // 1000)) * 1e9)) % 10**9)
            img = M["sensor_msgs/msg/Image"](
                header=Header(seq=i, stamp=stamp, frame_id=""), height=camera.height,
                width=camera.width, encoding="mono16", is_bigendian=0, step=2 * camera.width,
                data=np.frombuffer(data, np.uint8))
            put("/device_0/sensor_0/Depth_0/image/data", "sensor_msgs/msg/Image", t_ns, img)
            put("/device_0/sensor_0/Depth_0/image/metadata", "diagnostic_msgs/msg/KeyValue", t_ns,
                KV(key="timestamp_domain", value="System Time"))
    return path


register(Format("realsense", "recording", "RealSense recording", SUFFIXES,
                read=read_realsense, detect=is_realsense_file))
