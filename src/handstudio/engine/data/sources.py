"""Live frame sources: a small interface, a threaded base class, replay of a recorded
folder, a recorder, and the Kinect v2 through pylibfreenect2.

    src = ReplaySource("examples/sr305-right-open-hand", loop=True)
    src.start()
    frame = src.wait_for_frame(timeout=2.0)      # or poll src.latest() from a GUI timer
    ...
    src.stop()
    if src.error: print(src.error)               # a source that died says why; start() again

Threads are plain `threading` threads (the engine never imports Qt); a GUI polls
`latest()` or registers a listener and forwards to its own thread. A new source is one
subclass of `ThreadedSource` implementing `_open()`, `_grab()` and `_close()`; `_grab()`
returns a `Sample` (depth image and/or Frame) or None at the end of the stream. Simpler
still, `CallbackSource(render, camera, frame_rate)` paces any render(i, t) -> depth
function: the synthetic live source (a moving synthetic hand) is one such function.

Two ways to consume a source: the newest sample (`latest()`, `wait_for_sample(after)`:
a consumer slower than the source skips samples, as a live tracker must), or every sample
in order (`queue_size=N`: `next_sample()`; the source waits while N samples are queued,
as tracking a recording frame by frame must).

Where the source's work runs: `ProcessSource(SourceSpec(...))` runs any of these sources
in a child process of its own (spawned) and hands its samples over a pipe, so decoding,
segmentation (engine.data.depth, NumPy code that holds the interpreter lock) and the
synthetic render never hold the lock of the process that consumes them (a tracker, the
window). `SequenceSource` plays samples prepared beforehand (e.g. a synthetic sequence
rendered once) at their timestamps, looping, at no cost per frame; `LoopingSource` plays a
periodic source live for one period and from memory after that.
"""
from __future__ import annotations

import multiprocessing as mp
import queue
import signal
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.data.camera import Camera
from handstudio.engine.data.depth import DepthOptions, depth_to_frame
from handstudio.engine.data.frame import Frame
from handstudio.engine.formats.recording import RecordingWriter, open_recording
from handstudio.engine.formats.sequence import FrameSequence

KINECT_INSTALL_HINT = (
    "Kinect v2 support needs the libfreenect2 driver and its Python binding pylibfreenect2: "
    "build and install libfreenect2 (https://github.com/OpenKinect/libfreenect2, then set "
    "LIBFREENECT2_INSTALL_PREFIX), then `pip install handstudio[kinect]` (or `pip install "
    "pylibfreenect2`)")


@dataclass(frozen=True)
class Sample:
    """One grabbed observation: depth (H, W) float32 metres (or None), the Frame made from
    it (or None if processing failed or there is no depth), a timestamp in seconds, and
    the processing error message if any."""

    depth: np.ndarray | None
    frame: Frame | None
    timestamp: float
    frame_error: str | None = None
    index: int | None = None      # the frame's index in its recording (replays), else None


class FrameSource:
    """The interface every source offers (see ThreadedSource for the implementation)."""

    name: str = "source"

    def start(self) -> None: ...
    def stop(self) -> None: ...
    def latest(self) -> Frame | None: ...
    def latest_depth(self) -> np.ndarray | None: ...

    @property
    def error(self) -> str | None: ...

    @property
    def is_running(self) -> bool: ...


class ThreadedSource(FrameSource):
    """A source that grabs on a background thread.

    options    : DepthOptions for depth -> Frame (replace live with set_options(), e.g. a
                 box around the template's current pose)
    queue_size : 0 (default): consumers take the newest sample (latest(),
                 wait_for_sample()); N > 0: every sample also goes through a queue of N
                 that next_sample() reads in order, and the source waits while it is full
                 (nothing is skipped)
    Subclasses implement _open() (may raise HandStudioError), _grab() -> Sample | None
    (None: the stream ended normally; raising: the stream failed) and _close().
    """

    _END = object()          # queued after the last sample

    def __init__(self, name: str = "source", options: DepthOptions | None = None,
                 queue_size: int = 0):
        self.name = name
        self.options = options or DepthOptions()
        self.camera: Camera | None = None
        self._lock = threading.Lock()
        self._cond = threading.Condition(self._lock)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._error: str | None = None
        self._sample: Sample | None = None
        self._frame: Frame | None = None
        self._count = 0
        self._finished = False
        self._listeners = []
        self.queue_size = int(queue_size)
        self._samples_q = queue.Queue(self.queue_size) if self.queue_size > 0 else None

    # -- public -------------------------------------------------------------------------
    def start(self) -> None:
        """Start (or restart after an error or the end of the stream) the grabbing thread."""
        if self.is_running:
            return
        self._stop.clear()
        with self._lock:
            self._error = None
            self._finished = False
        if self._samples_q is not None:
            self._samples_q = queue.Queue(self.queue_size)
        self._thread = threading.Thread(target=self._run, name=f"handstudio-{self.name}", daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 5.0) -> None:
        """Ask the thread to stop and wait for it (at most `timeout` seconds)."""
        self._stop.set()
        t = self._thread
        if t is not None and t is not threading.current_thread():
            t.join(timeout)
        with self._cond:
            self._cond.notify_all()

    def latest(self) -> Frame | None:
        """The most recent successfully processed Frame, or None."""
        with self._lock:
            return self._frame

    def latest_sample(self) -> Sample | None:
        with self._lock:
            return self._sample

    def latest_depth(self) -> np.ndarray | None:
        with self._lock:
            return None if self._sample is None else self._sample.depth

    @property
    def error(self) -> str | None:
        """Why the source stopped (None while it runs fine or after a normal end)."""
        with self._lock:
            return self._error

    @property
    def frame_error(self) -> str | None:
        """Why the latest depth image gave no Frame (e.g. no hand found), else None."""
        with self._lock:
            return None if self._sample is None else self._sample.frame_error

    @property
    def is_running(self) -> bool:
        t = self._thread
        return t is not None and t.is_alive()

    @property
    def finished(self) -> bool:
        """True once a finite stream (a replay without loop) has delivered every frame."""
        with self._lock:
            return self._finished

    @property
    def frame_count(self) -> int:
        with self._lock:
            return self._count

    def set_options(self, options: DepthOptions) -> None:
        self.options = options

    def add_listener(self, callback) -> None:
        """callback(sample: Sample), called on the source's thread after every grab."""
        self._listeners.append(callback)

    def remove_listener(self, callback) -> None:
        if callback in self._listeners:
            self._listeners.remove(callback)

    def wait_for_frame(self, timeout: float = 5.0, after: int | None = None) -> Frame | None:
        """Block until a sample newer than number `after` (default: the current count)
        arrives, the source stops, or `timeout` passes; returns latest() (may be None)."""
        deadline = time.monotonic() + timeout
        with self._cond:
            target = (self._count if after is None else after) + 1
            while self._count < target and (self._thread is not None and self._thread.is_alive()):
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                self._cond.wait(min(left, 0.05))
            return self._frame

    def wait_for_sample(self, after: int, timeout: float = 5.0) -> tuple:
        """(number, Sample) of the newest sample once its number (1, 2, ...: frame_count
        when it arrived) is above `after`; (number, None) if none came within `timeout` or
        the source stopped. A consumer that passes the number it last took skips the
        samples between (number - after - 1 of them) and never takes one twice."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while self._count <= after:
                if self._thread is None or not self._thread.is_alive():
                    break
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                self._cond.wait(min(left, 0.05))
            if self._count > after and self._sample is not None:
                return self._count, self._sample
            return self._count, None

    def next_sample(self, timeout: float | None = None) -> Sample | None:
        """The next sample in order (queue_size > 0 only); None at the end of the stream,
        after stop() or an error (see .error), or when `timeout` seconds pass first."""
        if self._samples_q is None:
            raise HandStudioError(f"{self.name}: next_sample needs a source made with queue_size > 0")
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            try:
                item = self._samples_q.get(timeout=0.05)
            except queue.Empty:
                if not self.is_running and self._samples_q.empty():
                    return None
                if deadline is not None and time.monotonic() > deadline:
                    return None
                continue
            return None if item is self._END else item

    # -- for subclasses -----------------------------------------------------------------
    def _open(self) -> None:
        pass

    def _grab(self) -> Sample | None:
        raise NotImplementedError

    def _close(self) -> None:
        pass

    def _stopping(self) -> bool:
        return self._stop.is_set()

    def _wait_until(self, t0: float, t_rel: float, speed: float = 1.0) -> bool:
        """Sleep until monotonic time t0 + t_rel / speed (no wait for speed 0 or inf);
        False if stop() was called meanwhile."""
        if speed > 0 and np.isfinite(speed):
            wait = t0 + t_rel / speed - time.monotonic()
            if wait > 0 and self._stop.wait(wait):
                return False
        return not self._stop.is_set()

    def _process(self, depth: np.ndarray, timestamp: float, source: str) -> Sample:
        """Depth (H, W) metres -> Sample with the Frame from depth_to_frame(self.options)."""
        try:
            frame = depth_to_frame(depth, self.camera, self.options, timestamp=timestamp, source=source)
            return Sample(depth, frame, timestamp)
        except HandStudioError as e:
            return Sample(depth, None, timestamp, str(e))

    # -- the thread -----------------------------------------------------------------------
    def _run(self):
        try:
            self._open()
            while not self._stop.is_set():
                sample = self._grab()
                if sample is None:
                    if not self._stop.is_set():
                        with self._lock:
                            self._finished = True
                    break
                if self._samples_q is not None and not self._enqueue(sample):
                    break
                with self._cond:
                    self._sample = sample
                    if sample.frame is not None:
                        self._frame = sample.frame
                    self._count += 1
                    self._cond.notify_all()
                for cb in list(self._listeners):
                    try:
                        cb(sample)
                    except Exception as e:  # noqa: BLE001 - a listener must not kill the source
                        with self._lock:
                            self._error = f"{self.name}: listener failed: {type(e).__name__}: {e}"
                        self._stop.set()
        except HandStudioError as e:
            with self._lock:
                self._error = str(e)
        except Exception as e:  # noqa: BLE001 - report, never crash the host
            with self._lock:
                self._error = f"{self.name} stopped: {type(e).__name__}: {e}"
        finally:
            try:
                self._close()
            except Exception as e:  # noqa: BLE001
                with self._lock:
                    if self._error is None:
                        self._error = f"{self.name}: closing failed: {type(e).__name__}: {e}"
            if self._samples_q is not None:
                try:
                    self._samples_q.put_nowait(self._END)
                except queue.Full:        # the consumer stopped reading: it has stop()ped
                    pass
            with self._cond:
                self._cond.notify_all()

    def _enqueue(self, sample) -> bool:
        """Put `sample` on the queue, waiting while it is full; False if stop() came first."""
        while not self._stop.is_set():
            try:
                self._samples_q.put(sample, timeout=0.05)
                return True
            except queue.Full:
                continue
        return False


class ReplaySource(ThreadedSource):
    """Replays a recording at its own timestamps, optionally looping.

    recording : a recording folder or RealSense .bag/.db3 path (opened by
                engine.formats.recording.open_recording), or any FrameSequence
                (engine.formats.sequence: a recording, a RealSense file, a dataset sequence)
    speed     : 2.0 plays twice as fast; 0 or inf plays as fast as frames load
    loop      : start over at the end (else the source finishes: finished == True)
    indices   : the frames to play (in that order; default all); Sample.index is the frame's
                index in the recording, Sample.timestamp its time from the first frame played
    queue_size: see ThreadedSource (e.g. speed=0 and a queue: every frame, prefetched)
    """

    def __init__(self, recording, options: DepthOptions | None = None, loop: bool = False,
                 speed: float = 1.0, indices=None, queue_size: int = 0):
        self._recording_arg = recording
        name = Path(recording).name if isinstance(recording, (str, Path)) else recording.name
        super().__init__(f"replay {name}", options, queue_size=queue_size)
        self.loop, self.speed = loop, float(speed)
        self.indices = None if indices is None else [int(i) for i in indices]
        self.recording: FrameSequence | None = None

    def _open(self):
        r = self._recording_arg
        self.recording = open_recording(r) if isinstance(r, (str, Path)) else r
        if len(self.recording) == 0:
            raise HandStudioError(f"{self.recording.path}: the recording has no frames")
        order = list(range(len(self.recording))) if self.indices is None else self.indices
        if not order:
            raise HandStudioError(f"{self.recording.path}: no frames selected to replay")
        bad = [i for i in order if not 0 <= i < len(self.recording)]
        if bad:
            raise HandStudioError(f"{self.recording.path}: frame {bad[0]} does not exist (the "
                                  f"recording has frames 0..{len(self.recording) - 1})")
        self._order = order
        self.camera = self.recording.camera
        self._i = 0
        self._t0 = time.monotonic()
        self._offset = 0.0

    def _grab(self):
        rec, order = self.recording, self._order
        ts = np.asarray(rec.timestamps, float)
        if self._i >= len(order):
            if not self.loop:
                return None
            period = (ts[order[-1]] - ts[order[0]]) + (1.0 / rec.frame_rate)
            self._offset += period
            self._i = 0
        i = order[self._i]
        t_rel = float(ts[i] - ts[order[0]]) + self._offset
        if not self._wait_until(self._t0, t_rel, self.speed):
            return None
        self._i += 1
        if rec.kind == "depth":
            s = self._process(rec.depth(i), t_rel, rec.frame_ref(i))
            return Sample(s.depth, s.frame, s.timestamp, s.frame_error, i)
        return Sample(None, rec.frame(i).with_(timestamp=t_rel), t_rel, None, i)


class CallbackSource(ThreadedSource):
    """Frames made by a function, paced at frame_rate: the base of generated sources
    (e.g. the synthetic live hand: render(i, t) returns its virtual Kinect's depth).

    render     : callable(i: int, t: float seconds) -> (H, W) depth in metres (processed
                 with depth_to_frame(options) through `camera`), a Frame, or None (= end)
    camera     : Camera of the depth images (may be None if render returns Frames)
    n_frames   : stop after this many (None: until stop())
    """

    def __init__(self, render, camera: Camera | None, frame_rate: float = 30.0,
                 options: DepthOptions | None = None, n_frames: int | None = None,
                 name: str = "generated", speed: float = 1.0):
        super().__init__(name, options)
        if not frame_rate > 0:
            raise HandStudioError(f"frame_rate must be positive, got {frame_rate}")
        self.render, self.frame_rate, self.n_frames, self.speed = render, float(frame_rate), n_frames, speed
        self.camera = camera

    def _open(self):
        self._i = 0
        self._t0 = time.monotonic()

    def _grab(self):
        if self.n_frames is not None and self._i >= self.n_frames:
            return None
        t = self._i / self.frame_rate
        if not self._wait_until(self._t0, t, self.speed):
            return None
        out = self.render(self._i, t)
        self._i += 1
        if out is None:
            return None
        if isinstance(out, Frame):
            return Sample(None, out.with_(timestamp=t), t)
        return self._process(np.asarray(out, dtype=np.float32), t, f"{self.name} #{self._i - 1}")


class Recorder:
    """Writes the samples of a running source to a recording folder.

        rec = Recorder(folder, source)   # attaches as a listener; depth if the source has it
        ...
        rec.close()                      # detaches and writes camera.json
    """

    def __init__(self, folder, source: ThreadedSource | None = None, kind: str = "auto",
                 frame_rate: float = 30.0, side: str = "right", group: str | None = None):
        self.folder = Path(folder)
        self.kind, self.frame_rate, self.side, self.group = kind, frame_rate, side, group
        self.writer: RecordingWriter | None = None
        self.source = None
        self.error: str | None = None
        self._lock = threading.Lock()
        if source is not None:
            self.attach(source)

    def attach(self, source: ThreadedSource) -> None:
        self.source = source
        source.add_listener(self.write)

    def write(self, sample: Sample) -> None:
        """Store one sample (called on the source's thread)."""
        with self._lock:
            if self.writer is None:
                kind = self.kind
                if kind == "auto":
                    kind = "depth" if sample.depth is not None else "points"
                cam = self.source.camera if self.source is not None else None
                if cam is None and sample.frame is not None:
                    cam = sample.frame.camera
                self.writer = RecordingWriter(self.folder, kind, cam, self.frame_rate, self.side, self.group)
            w = self.writer
            if w.kind == "depth":
                if sample.depth is None:
                    raise HandStudioError(f"{self.folder}: depth recording got a sample without depth")
                w.add_depth(sample.depth, sample.timestamp)
            elif sample.frame is not None:
                w.add_points(sample.frame, sample.timestamp)

    def __len__(self):
        return 0 if self.writer is None else len(self.writer)

    def close(self) -> None:
        if self.source is not None:
            self.source.remove_listener(self.write)
        with self._lock:
            if self.writer is not None:
                self.writer.close()


# ---------------------------------------------------------------------------------------
# prepared samples; a source in a process of its own
# ---------------------------------------------------------------------------------------
class SequenceSource(ThreadedSource):
    """Samples prepared beforehand (e.g. a synthetic sequence rendered once), played at
    their timestamps like a replay (speed, loop as ReplaySource) at no cost per frame.

    samples    : list of Sample (their timestamps in seconds, increasing)
    camera     : the Camera of their depth images / frames (or None)
    frame_rate : the gap from the last sample back to the first when looping is 1 / it
    """

    def __init__(self, samples, camera: Camera | None = None, name: str = "sequence",
                 loop: bool = True, speed: float = 1.0, frame_rate: float = 30.0,
                 queue_size: int = 0):
        super().__init__(name, None, queue_size=queue_size)
        self.samples = list(samples)
        if not self.samples:
            raise HandStudioError(f"{name}: no samples to play")
        self.camera, self.loop, self.speed = camera, bool(loop), float(speed)
        self.frame_rate = float(frame_rate)

    def _open(self):
        self._i = 0
        self._t0 = time.monotonic()
        self._offset = 0.0

    def _grab(self):
        seq = self.samples
        if self._i >= len(seq):
            if not self.loop:
                return None
            self._offset += seq[-1].timestamp - seq[0].timestamp + 1.0 / self.frame_rate
            self._i = 0
        s = seq[self._i]
        t_rel = s.timestamp - seq[0].timestamp + self._offset
        if not self._wait_until(self._t0, t_rel, self.speed):
            return None
        self._i += 1
        frame = None if s.frame is None else s.frame.with_(timestamp=t_rel)
        return Sample(s.depth, frame, t_rel, s.frame_error, s.index)


class LoopingSource(ThreadedSource):
    """A source whose stream repeats after `period` samples (a periodic synthetic motion:
    SyntheticLiveSource(loop_keys=...)), played live for its first period and from memory
    after that: `inner` (made with queue_size > 0, so no sample is skipped) delivers the
    first `period` samples as they come and is then stopped; the same samples play again,
    looping, at their timestamps, with no work per frame (no render, no segmentation).

    send_depth: forwarded to `inner` (a ProcessSource) and the depth images kept with the
    samples (a recorder needs them; without it only the points are kept).
    """

    def __init__(self, inner: ThreadedSource, period: int, frame_rate: float = 30.0,
                 name: str | None = None):
        super().__init__(name or inner.name, inner.options)
        if inner.queue_size < 1:
            raise HandStudioError(f"{inner.name}: LoopingSource needs a source with queue_size > 0")
        if int(period) < 1 or not frame_rate > 0:
            raise HandStudioError(f"LoopingSource: period must be >= 1 and frame_rate > 0")
        self.inner, self.period, self.frame_rate = inner, int(period), float(frame_rate)
        self.cache: list = []

    @property
    def send_depth(self) -> bool:
        return bool(getattr(self.inner, "send_depth", False))

    @send_depth.setter
    def send_depth(self, on: bool) -> None:
        if hasattr(self.inner, "send_depth"):
            self.inner.send_depth = bool(on)

    def truth(self):
        t = getattr(self.inner, "truth", None)
        return None if t is None else t()

    def _open(self):
        self.cache = []
        self._i = 0
        self._t0 = None
        self.inner.start()

    def _grab(self):
        if len(self.cache) < self.period:
            s = self.inner.next_sample()
            if s is None:
                if self._stop.is_set():
                    return None
                if self.inner.error:
                    raise HandStudioError(self.inner.error)
                return None
            self.camera = self.inner.camera
            if self._t0 is None:
                self._t0 = time.monotonic() - s.timestamp
            self.cache.append(s if self.send_depth else
                              Sample(None, s.frame, s.timestamp, s.frame_error, s.index))
            if len(self.cache) == self.period:
                self.inner.stop()
            return s
        k, i = divmod(self._i, self.period)
        self._i += 1
        s = self.cache[i]
        span = self.period / self.frame_rate
        t = s.timestamp + (k + 1) * span
        if not self._wait_until(self._t0, t):
            return None
        frame = None if s.frame is None else s.frame.with_(timestamp=t)
        return Sample(s.depth, frame, t, s.frame_error, s.index)

    def _close(self):
        self.inner.stop()


SOURCE_KINDS = ("replay", "synthetic", "realsense", "kinect2")


@dataclass(frozen=True)
class SourceSpec:
    """A source in plain data, for build_source (and a child process) to open.

    kind : "replay"     args: path (a recording folder, .bag or .db3), loop, speed, indices
           "synthetic"  args: engine.data.synth.SyntheticLiveSource's keyword arguments
                        (group, seed, camera preset name, frame_rate, noise_mm, n_frames,
                        key_seconds, loop_keys)
           "realsense"  args: serial, filters
           "kinect2"    args: serial, pipeline
    """

    kind: str
    args: dict = field(default_factory=dict)


def build_source(spec: SourceSpec, options: DepthOptions | None = None,
                 queue_size: int = 0) -> ThreadedSource:
    """The source `spec` describes (not started)."""
    a = dict(spec.args)
    if spec.kind == "replay":
        return ReplaySource(a.pop("path"), options, queue_size=queue_size, **a)
    if spec.kind == "synthetic":
        from handstudio.engine.data.synth import SyntheticLiveSource

        src = SyntheticLiveSource(options=options, **a)
    elif spec.kind == "realsense":
        from handstudio.engine.data.realsense import RealSenseSource

        src = RealSenseSource(options=options, **a)
    elif spec.kind == "kinect2":
        src = Kinect2Source(options=options, **a)
    else:
        raise HandStudioError(f"unknown source kind {spec.kind!r} (choose from "
                              f"{', '.join(SOURCE_KINDS)})")
    if queue_size:
        src.queue_size = int(queue_size)
        src._samples_q = queue.Queue(src.queue_size)
    return src


def source_child_main(spec: SourceSpec, options, data, control, send_depth: bool) -> None:
    """A ProcessSource's child: open `spec`'s source and send its samples on `data` (a
    multiprocessing Connection) as ("sample", dict) until the stream ends ("end"), fails
    ("error", message) or `control` says ("stop",); ("options", DepthOptions) replaces the
    depth options. The first message is ("ready", camera dict or None, name) or ("error",
    message). Ctrl-C is ignored here (the parent decides); SIGTERM ends the child."""

    def on_term(_signum, _frame):
        raise SystemExit(143)

    try:
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.signal(signal.SIGTERM, on_term)
    except (ValueError, OSError):     # not the main thread (a test calling this directly)
        pass

    def fail(exc) -> None:
        text = str(exc) if isinstance(exc, HandStudioError) else \
            f"{spec.kind} source: {type(exc).__name__}: {exc}"
        try:
            data.send(("error", text))
        except OSError:
            pass

    try:
        src = build_source(spec, options)
        src._open()
    except Exception as exc:  # noqa: BLE001 - reported to the parent, never a traceback
        fail(exc)
        return

    def listen() -> None:
        while True:
            try:
                msg = control.recv()
            except (EOFError, OSError):
                msg = ("stop",)
            if msg[0] == "options":
                src.set_options(msg[1])
                continue
            src._stop.set()
            return

    threading.Thread(target=listen, name="source-control", daemon=True).start()
    camera = src.camera
    try:
        data.send(("ready", None if camera is None else camera.to_dict(), src.name))
        truth = getattr(src, "truth", None)
        while not src._stop.is_set():
            sample = src._grab()
            if sample is None:
                break
            fr = sample.frame
            msg = {"timestamp": float(sample.timestamp), "frame_error": sample.frame_error,
                   "index": sample.index,
                   "depth": sample.depth if send_depth else None,
                   "points": None if fr is None else fr.points,
                   "normals": None if fr is None else fr.normals,
                   "pixels": None if fr is None else fr.pixels,
                   "source": "" if fr is None else fr.source}
            if src.camera is not camera:          # a RealSense filter changed the image size
                camera = src.camera
                msg["camera"] = None if camera is None else camera.to_dict()
            if truth is not None:
                msg["truth"] = truth()[0]
            data.send(("sample", msg))
        data.send(("end",))
    except (BrokenPipeError, EOFError):
        pass                                      # the parent went away
    except Exception as exc:  # noqa: BLE001
        fail(exc)
    finally:
        try:
            src._close()
        except Exception:  # noqa: BLE001 - the child is ending anyway
            pass


class ProcessSource(ThreadedSource):
    """`spec`'s source (SourceSpec) run in a spawned child process of its own; its samples
    come over a pipe to this source's thread, which only receives them (a few tens of
    microseconds of interpreter time a frame). The child decodes, segments or renders with
    its own interpreter lock, so a tracker or a window in this process never waits for
    that work.

    send_depth : also pass the depth images (a recorder needs them; 1-2 MB a frame)
    queue_size : as ThreadedSource (every sample in order; the child waits while it is full)
    The camera is set once the child has opened the source; set_options() is forwarded
    to the child; truth() gives the synthetic source's pose behind the latest sample.
    A child that fails says why in .error, as a thread would.
    """

    START_TIMEOUT_S = 120.0       # spawning, imports and opening the source in the child

    def __init__(self, spec: SourceSpec, options: DepthOptions | None = None,
                 send_depth: bool = False, queue_size: int = 0, name: str | None = None):
        super().__init__(name or spec.kind, options, queue_size=queue_size)
        self.spec, self.send_depth = spec, bool(send_depth)
        self._proc = self._data = self._control = None
        self._truth = None

    def truth(self):
        """(theta (D,) or None) of the latest sample, for a synthetic source."""
        with self._lock:
            return None if self._truth is None else np.array(self._truth)

    def set_options(self, options: DepthOptions) -> None:
        super().set_options(options)
        ctl = self._control
        if ctl is not None:
            try:
                ctl.send(("options", options))
            except OSError:
                pass

    def _open(self):
        ctx = mp.get_context("spawn")
        data_r, data_w = ctx.Pipe(duplex=False)
        ctl_r, ctl_w = ctx.Pipe(duplex=False)
        proc = ctx.Process(target=source_child_main,
                           args=(self.spec, self.options, data_w, ctl_r, self.send_depth),
                           name=f"handstudio-source-{self.spec.kind}", daemon=True)
        proc.start()
        data_w.close()
        ctl_r.close()
        self._proc, self._data, self._control = proc, data_r, ctl_w
        msg = self._receive(self.START_TIMEOUT_S)
        if msg is None:
            if self._stop.is_set():
                return
            raise HandStudioError(f"{self.name}: the source process did not start "
                                  f"(exit code {proc.exitcode})")
        if msg[0] == "error":
            raise HandStudioError(msg[1])
        _, cam, name = msg
        self.camera = None if cam is None else Camera.from_dict(cam)
        self.name = name

    def _receive(self, timeout: float | None):
        """The child's next message; None if it ended, stop() was called or `timeout` passed."""
        deadline = None if timeout is None else time.monotonic() + timeout
        conn, proc = self._data, self._proc
        while not self._stop.is_set():
            try:
                if conn.poll(0.05):
                    return conn.recv()
            except (EOFError, OSError):
                return None
            if not proc.is_alive():
                try:
                    return conn.recv() if conn.poll(0) else None
                except (EOFError, OSError):
                    return None
            if deadline is not None and time.monotonic() > deadline:
                return None
        return None

    def _grab(self):
        if self._data is None:
            return None
        msg = self._receive(None)
        if msg is None:
            if self._stop.is_set():
                return None
            raise HandStudioError(f"{self.name}: the source process ended unexpectedly "
                                  f"(exit code {self._proc.exitcode})")
        if msg[0] == "end":
            return None
        if msg[0] == "error":
            raise HandStudioError(msg[1])
        d = msg[1]
        if "camera" in d:
            self.camera = None if d["camera"] is None else Camera.from_dict(d["camera"])
        if "truth" in d:
            with self._lock:
                self._truth = d["truth"]
        frame = None
        if d["points"] is not None:
            frame = Frame(d["points"], d["normals"], self.camera, d["pixels"], d["timestamp"],
                          d["source"])
        return Sample(d["depth"], frame, d["timestamp"], d["frame_error"], d["index"])

    def _close(self):
        proc, ctl, conn = self._proc, self._control, self._data
        self._proc = self._control = self._data = None
        if proc is None:
            return
        try:
            ctl.send(("stop",))
        except OSError:
            pass
        deadline = time.monotonic() + 3.0
        while proc.is_alive() and time.monotonic() < deadline:
            try:                            # a child blocked on a full pipe must get out
                while conn.poll(0.02):
                    conn.recv()
            except (EOFError, OSError):
                proc.join(0.05)
        if proc.is_alive():
            proc.terminate()
            proc.join(2.0)
        if proc.is_alive():
            proc.kill()
            proc.join(1.0)
        for c in (ctl, conn):
            try:
                c.close()
            except OSError:
                pass


# ---------------------------------------------------------------------------------------
# Kinect v2
# ---------------------------------------------------------------------------------------
def _import_pylibfreenect2():
    try:
        import pylibfreenect2  # noqa: F401
    except ImportError as e:
        raise HandStudioError(f"{KINECT_INSTALL_HINT} (import failed: {e})") from None
    except Exception as e:  # noqa: BLE001 - e.g. the binding is there but libfreenect2.so is not
        raise HandStudioError(f"{KINECT_INSTALL_HINT} (pylibfreenect2 failed to load: {type(e).__name__}: {e})") from None
    return pylibfreenect2


def kinect_available() -> str | None:
    """None if pylibfreenect2 imports, else the message saying what to install."""
    try:
        _import_pylibfreenect2()
        return None
    except HandStudioError as e:
        return str(e)


class Kinect2Source(ThreadedSource):
    """Kinect v2 depth through pylibfreenect2 (a thin adapter; import is lazy).

    serial     : device serial, or None for the first device
    pipeline   : "auto" (OpenGL, then OpenCL, then CPU), "cpu", "opengl", "opencl", "cuda"
    undistort  : use libfreenect2's Registration.undistortDepth and a pinhole camera;
                 else the raw depth with the device's distortion coefficients
    timeout_s  : no frame for this long = the device stopped (reported via .error)
    module     : the pylibfreenect2 module to use (tests inject a stand-in)

    Depth arrives as float32 millimetres (0 = no reading) and is converted to metres.
    """

    PIPELINES = {"cpu": "CpuPacketPipeline", "opengl": "OpenGLPacketPipeline",
                 "opencl": "OpenCLPacketPipeline", "cuda": "CudaPacketPipeline"}

    def __init__(self, serial: str | None = None, pipeline: str = "auto",
                 options: DepthOptions | None = None, undistort: bool = True,
                 timeout_s: float = 2.0, module=None):
        super().__init__("kinect2", options)
        if pipeline != "auto" and pipeline not in self.PIPELINES:
            raise HandStudioError(f"unknown Kinect v2 pipeline {pipeline!r} (auto, {', '.join(self.PIPELINES)})")
        self.serial, self.pipeline_name = serial, pipeline
        self.undistort, self.timeout_s = undistort, float(timeout_s)
        self._module = module
        self._device = None
        self._listener = None
        self._t0 = None

    def _make_pipeline(self, lib):
        names = (["opengl", "opencl", "cpu"] if self.pipeline_name == "auto" else [self.pipeline_name])
        errors = []
        for n in names:
            cls = getattr(lib, self.PIPELINES[n], None)
            if cls is None:
                errors.append(f"{n}: not built into pylibfreenect2")
                continue
            try:
                return cls()
            except Exception as e:  # noqa: BLE001
                errors.append(f"{n}: {e}")
        raise HandStudioError("Kinect v2: no usable packet pipeline (" + "; ".join(errors) + ")")

    def _open(self):
        lib = self._module if self._module is not None else _import_pylibfreenect2()
        fn = lib.Freenect2()
        if fn.enumerateDevices() == 0:
            raise HandStudioError("no Kinect v2 found: is it plugged into a USB 3 port and powered, "
                                  "and does libfreenect2's Protonect see it?")
        serial = self.serial if self.serial is not None else fn.getDeviceSerialNumber(0)
        shown = serial.decode(errors="replace") if isinstance(serial, bytes) else str(serial)
        pipeline = self._make_pipeline(lib)
        device = fn.openDevice(serial, pipeline=pipeline)
        if device is None:
            raise HandStudioError(f"Kinect v2 {shown}: could not open the device (in use by another program?)")
        self._fn, self._device = fn, device
        listener = lib.SyncMultiFrameListener(lib.FrameType.Ir | lib.FrameType.Depth)
        device.setIrAndDepthFrameListener(listener)
        self._listener = listener
        if hasattr(device, "startStreams"):
            ok = device.startStreams(rgb=False, depth=True)
        else:
            ok = device.start()
        if ok is False:
            raise HandStudioError(f"Kinect v2 {shown}: the device did not start streaming")
        ir = device.getIrCameraParams()      # valid after start()
        dist = tuple(float(getattr(ir, k, 0.0)) for k in ("k1", "k2", "p1", "p2", "k3"))
        raw_cam = Camera(512, 424, ir.fx, ir.fy, ir.cx, ir.cy, dist, 1e-3, f"kinect2 {shown}")
        self._registration = None
        if self.undistort:
            self._registration = lib.Registration(ir, device.getColorCameraParams())
            self._undistorted = lib.Frame(512, 424, 4)
            self.camera = raw_cam.with_(distortion=None)
        else:
            self.camera = raw_cam
        self._serial = shown
        self._t0 = time.monotonic()

    def _grab(self):
        listener = self._listener
        has_new = getattr(listener, "hasNewFrame", None)
        if has_new is not None:
            deadline = time.monotonic() + self.timeout_s
            while not has_new():
                if self._stop.wait(0.002):
                    return None
                if time.monotonic() > deadline:
                    raise HandStudioError(f"Kinect v2 {self._serial} stopped sending depth frames "
                                          f"(none for {self.timeout_s:g} s): unplugged or the USB link dropped? "
                                          "Start the source again to reconnect.")
        frames = listener.waitForNewFrame()
        try:
            depth = frames["depth"]
            if self._registration is not None:
                self._registration.undistortDepth(depth, self._undistorted)
                mm = self._undistorted.asarray(np.float32)
            else:
                mm = depth.asarray()
            z = np.array(mm, dtype=np.float32, copy=True).reshape(424, 512) * np.float32(1e-3)
        finally:
            listener.release(frames)
        z[~np.isfinite(z)] = 0
        ts = time.monotonic() - self._t0
        return self._process(z, ts, f"kinect2 {self._serial}")

    def _close(self):
        dev, self._device = self._device, None
        if dev is not None:
            try:
                dev.stop()
            finally:
                dev.close()
