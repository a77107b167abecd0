"""Live sources (engine.data.sources, engine.data.realsense: the synthetic hand, a replayed
recording, a RealSense camera, a Kinect v2) shown as they come, recorded (to the RealSense
SDK's .db3 or a recording folder), captured into subjects, and tracked (engine.fit.tracking
on app.workers.TrackWorker).

Where the work runs (benchmarks.live_tracking measures it): the source in a child process of
its own (engine.data.sources.ProcessSource: decoding, segmentation and the synthetic render
never hold this process's interpreter lock; the synthetic hand's periodic motion is rendered
for one period and then played from memory, engine.data.sources.LoopingSource), the tracker on a thread taking the newest frame
whenever it is free (engine.fit.tracking.LiveTracking), and the window drawing, every
POLL_MS, the newest tracked answer: its frame's points and its fit together, so the hand
drawn is always the fit of the points drawn beside it.
"""
from __future__ import annotations

import collections
import time
from pathlib import Path

import numpy as np
from PySide6 import QtCore, QtWidgets

from handstudio.app import session as sess
from handstudio.app import workers
from handstudio.engine.core.errors import HandStudioError

POLL_MS = 30               # live sources are polled this often (they run at up to ~30 Hz)
SOURCE_IN_PROCESS = True   # live sources run in a child process (False: a thread here)
SYNTHETIC_FRAME_RATE = 30.0
SYNTHETIC_LOOP_KEYS = 4    # the synthetic hand's motion repeats after 4 key poses (6 s): it
                           # is rendered for that long, then played from memory (LoopingSource)
RATE_WINDOW_S = 2.0        # the dock's rates are over the last this many seconds
DRAW_DUTY = 0.5            # while tracking, drawing takes at most this share of the time: a
                           # draw of d seconds waits d (1 / DRAW_DUTY - 1) before the next,
                           # so a slow (software OpenGL) view leaves the CPUs to the tracker
STATUS_EVERY_S = 0.25      # the dock's text is rewritten at most this often


def replay_filter() -> str:
    """The replay dialog's filters: the format table's recordings (a folder by its
    camera.json, RealSense files)."""
    from handstudio.engine.formats.table import TABLE

    files = " ".join(f"*{x}" for x in TABLE.suffixes("recording"))
    return (f"Recordings ({' '.join(TABLE.patterns('recording'))});;"
            f"RealSense recordings ({files})")


def make_source(key: str, path=None, parent=None, serial=None, in_process=None):
    """An engine source for `key`: "synthetic", "realsense" (the camera with `serial`, or
    the first), "replay" of a recording (a folder, a .bag or .db3; asked for when `path`
    is None: a RealSense file or a folder's camera.json) or "kinect2"; None when the file
    dialog was cancelled. in_process (default SOURCE_IN_PROCESS): run it in a child
    process (engine.data.sources.ProcessSource) rather than on a thread of this one."""
    from handstudio.engine.data.sources import ProcessSource, SourceSpec, build_source

    options = sess.DEFAULT_DEPTH_OPTIONS
    in_process = SOURCE_IN_PROCESS if in_process is None else in_process
    if key == "kinect2":
        from handstudio.engine.data.sources import kinect_available

        missing = kinect_available()
        if missing is not None:
            raise HandStudioError(missing)
        spec, name = SourceSpec("kinect2", {}), "kinect2"
    elif key == "realsense":
        from handstudio.engine.data.realsense import realsense_available

        missing = realsense_available()
        if missing is not None:
            raise HandStudioError(missing)
        spec, name = SourceSpec("realsense", {"serial": serial}), "realsense"
    elif key == "replay":
        from handstudio.engine.formats.recording import open_recording

        if path is None:
            path, _ = QtWidgets.QFileDialog.getOpenFileName(parent, "Recording to replay", "",
                                                            replay_filter())
            if not path:
                return None
        p = Path(path)
        if p.name == "camera.json":
            p = p.parent
        open_recording(p)                    # a bad recording says so now, not in the child
        spec, name = SourceSpec("replay", {"path": str(p), "loop": True}), f"replay {p.name}"
    elif key == "synthetic":
        from handstudio.engine.data.sources import LoopingSource

        spec = SourceSpec("synthetic", {"frame_rate": SYNTHETIC_FRAME_RATE,
                                        "loop_keys": SYNTHETIC_LOOP_KEYS})
        name = "synthetic man"
        period = int(round(SYNTHETIC_LOOP_KEYS * 1.5 * SYNTHETIC_FRAME_RATE))
        inner = (ProcessSource(spec, options=options, name=name, queue_size=4) if in_process
                 else build_source(spec, options, queue_size=4))
        return LoopingSource(inner, period, SYNTHETIC_FRAME_RATE, name=name)
    else:
        raise HandStudioError(f"unknown live source {key!r}")
    if in_process:
        return ProcessSource(spec, options=options, name=name)
    return build_source(spec, options)


def make_recorder(path, source):
    """A recorder attached to `source`: the RealSense SDK's (engine.data.realsense.
    SDKRecorder) for a .db3 file, else a recording folder (engine.data.sources.Recorder)."""
    p = Path(path)
    if hasattr(source, "send_depth"):
        source.send_depth = True            # a ProcessSource passes its depth images on
    if p.suffix.lower() == ".db3":
        from handstudio.engine.data.realsense import SDKRecorder

        return SDKRecorder(p, source)
    if p.exists() and (not p.is_dir() or any(p.iterdir())):
        raise HandStudioError(f"{p}: exists; record to a new (or empty) folder or a new .db3")
    from handstudio.engine.data.sources import Recorder

    return Recorder(p, source, kind="depth")


class Rates:
    """Events per second over the last RATE_WINDOW_S seconds, from running counts."""

    def __init__(self, window_s: float = RATE_WINDOW_S):
        self.window_s = window_s
        self.history = collections.deque()

    def add(self, t: float, counts: dict) -> dict:
        """Record counts at time t; returns {name: per second} over the window."""
        h = self.history
        h.append((t, dict(counts)))
        while len(h) > 2 and t - h[1][0] >= self.window_s:
            h.popleft()
        t0, c0 = h[0]
        dt = t - t0
        return {k: ((v - c0.get(k, 0)) / dt if dt > 0 else 0.0) for k, v in counts.items()}


class LiveController(QtCore.QObject):
    """The running source (`source`), its newest frame shown every POLL_MS, and the
    tracker (`tracker`, a TrackWorker) while the Live panel's "Track" is on: then the
    newest tracked answer (`shown_track`, an engine.fit.tracking.TrackedFrame) is what
    is drawn, its points and its fitted hand together."""

    def __init__(self, state, *, panel, scene, view, dataset, warn, parent=None):
        super().__init__(parent)
        self.state, self.panel, self.scene, self.view = state, panel, scene, view
        self.dataset, self.warn = dataset, warn
        self.parent_widget = parent
        self.source = None
        self.recorder = None
        self.tracker = None
        self.last_frame = None
        self.last_track = None              # the newest answer's numbers (dict)
        self.newest_track = None            # the newest TrackedFrame received
        self.shown_track = None             # ...and the one drawn
        self.frames_shown = self.tracked_count = 0
        self.started_time = None
        self.rates = Rates()
        self._status_time = 0.0
        self._next_draw = 0.0
        self.poll_timer = QtCore.QTimer(self, interval=POLL_MS, timeout=self._poll)
        self.panel.start_requested.connect(self.start)
        self.panel.stop_requested.connect(self.stop)
        self.panel.capture_requested.connect(self.capture)
        self.panel.track_toggled.connect(self._on_track_toggled)
        self.panel.refresh_requested.connect(self.refresh_devices)

    def refresh_devices(self) -> list:
        """List the RealSense cameras in the panel (or say what to install)."""
        from handstudio.engine.data.realsense import list_devices, realsense_available

        missing = realsense_available()
        devices = [] if missing else list_devices()
        self.panel.set_devices(devices, "pyrealsense2 is not installed" if missing else None)
        return devices

    def start(self, key: str, path=None) -> bool:
        """Start a live source and show its segmented cloud as it comes; with the panel's
        "Record to" set, record it there while it runs."""
        self.stop()
        try:
            src = make_source(key, path, self.parent_widget, serial=self.panel.selected_serial())
            if src is None:
                return False
            target = self.panel.record_path()
            self.recorder = make_recorder(target, src) if target else None
            src.start()
        except HandStudioError as exc:
            self.recorder = None
            self.warn("Could not start the live source", str(exc))
            self.panel.set_status(str(exc))
            return False
        self.source, self.last_frame = src, None
        self.frames_shown = 0
        self.started_time = time.perf_counter()
        self.rates = Rates()
        self.panel.select_source(key)
        self.panel.set_running(True)
        self.panel.set_status(f"{src.name}: starting...")
        self.poll_timer.start()
        if self.panel.tracking():
            self._start_tracker()
        return True

    def stop(self) -> None:
        self.poll_timer.stop()
        self._stop_tracker()
        src = self.source
        if src is not None:
            src.stop()
            self.source = None
            # the panel said "NAME: N points, R fps shown": not true any more
            self.panel.set_status(f"Stopped {src.name} ({self.frames_shown} frames shown)")
        rec, self.recorder = self.recorder, None
        if rec is not None:
            rec.close()                  # what was recorded is kept, whatever stopped it
            where = getattr(rec, "path", None) or getattr(rec, "folder", "")
            self.state.status.say(f"Recorded {len(rec)} frames to {where}")
        self.panel.set_running(False)
        self.scene.clear_override("track")

    def _poll(self) -> None:
        src = self.source
        if src is None:
            return
        if src.error:
            msg = src.error
            self.stop()
            self.panel.set_status(f"Stopped: {msg}")
            self.warn("Live source stopped", msg)
            return
        fr = src.latest()
        fresh = fr is not None and fr is not self.last_frame
        if fresh:
            self.last_frame = fr
        tf = self.newest_track if self.tracker is not None else None
        if tf is not None:
            if tf is not self.shown_track and time.perf_counter() >= self._next_draw:
                self._draw_tracked(tf)
        elif fresh:
            self._draw_frame(fr)
        self._show_status()

    def _look_first(self, points) -> None:
        if self.frames_shown == 1:
            # the source's first frame: look at it from the camera (the view was on the
            # template at the origin; the live cloud, 0.5 m or more away, was out of it)
            self.scene.frame_on_points(points=points)

    def _draw_frame(self, fr) -> None:
        """The source's newest frame alone (not tracking, or no answer yet)."""
        self.frames_shown += 1
        self.state.show_frame(fr, live=True)
        self.view.show_cloud(fr.points, render=False)
        self.view.show_segments("correspondences", None, None, render=False)
        self._look_first(fr.points)
        self.view.render()

    def _draw_tracked(self, tf) -> None:
        """A tracked answer: its frame's points and its fitted hand, drawn in one update."""
        t0 = time.perf_counter()
        self.frames_shown += 1
        self.shown_track = tf
        self.state.show_frame(tf.frame, live=True)
        self.view.show_segments("correspondences", None, None, render=False)
        self._look_first(tf.frame.points)
        self.scene.set_override("track", np.asarray(tf.state.theta), np.asarray(tf.state.beta))
        t1 = time.perf_counter()
        self._next_draw = t1 + (t1 - t0) * (1.0 / DRAW_DUTY - 1.0)

    def capture(self) -> bool:
        """Add the newest live frame to the current subject (or "Live capture")."""
        st = self.state
        if self.source is None or self.last_frame is None:
            return False
        si = self.dataset.current_subject()
        if si is None:
            si = st.add_subjects([sess.SubjectEntry(sess.LIVE_SUBJECT, [])])[0]
        entry = st.subjects[si]
        entry.frames.append(sess.FrameRef(f"capture {len(entry.frames) + 1}",
                                          frame=self.last_frame))
        st.frames_added(si)
        st.select(si, len(entry.frames) - 1)           # (the live frame stays shown)
        st.status.say(f"Captured a frame into {entry.name} ({len(entry.frames)} frames)")
        return True

    # ---- the dock's numbers ------------------------------------------------------------
    def counts(self) -> dict:
        """shown (frames drawn), source (samples the source delivered) and, while tracking,
        the tracker's delivered / tracked / dropped / no_hand counts."""
        out = {"shown": self.frames_shown,
               "source": self.source.frame_count if self.source is not None else 0}
        live = None if self.tracker is None else self.tracker.live
        if live is not None:
            out.update(live.counts())
        return out

    def _show_status(self, force: bool = False) -> None:
        src = self.source
        now = time.perf_counter()
        rates = self.rates.add(now, self.counts())
        if not force and now - self._status_time < STATUS_EVERY_S:
            return
        self._status_time = now
        fr = self.last_frame
        what = f"{len(fr.points)} points" if fr is not None else "waiting for a frame"
        self.panel.set_status(f"{src.name}: {what}, {rates['source']:.1f} frames/s from the "
                              f"source, {rates['shown']:.1f} shown/s"
                              + (f", tracked {self.tracked_count}" if self.tracker else ""))
        if self.tracker is None:
            self.panel.set_track_status("")
            return
        self.panel.set_track_status(track_text(rates, self.last_track, self.tracker))

    # ---- tracking ------------------------------------------------------------------
    def _on_track_toggled(self, on: bool) -> None:
        if on and self.source is not None:
            self._start_tracker()
        elif not on:
            self._stop_tracker()

    def _start_tracker(self) -> None:
        if self.tracker is not None:
            return
        si = self.dataset.current_subject()
        beta = None if si is None else self.state.subjects[si].fitted_beta
        t = workers.TrackWorker(self.state.model, self.source, beta)
        t.progress.connect(self._on_tracked)
        t.errored.connect(self._on_track_failed)
        self.tracker, self.tracked_count = t, 0
        self.newest_track = self.shown_track = self.last_track = None
        self.panel.set_track_status("Tracking: finding the hand...")
        workers.start(t)

    def _stop_tracker(self) -> None:
        if self.tracker is not None:
            workers.stop(self.tracker)
            self.tracker = None
        self.newest_track = self.shown_track = None
        self.panel.set_track_status("")
        self.scene.clear_override("track")                 # the full level again

    def _on_tracked(self, tf) -> None:
        """A tracked answer (TrackedFrame) from the worker: kept; the poll draws the newest."""
        if self.tracker is None:
            return
        self.tracked_count += 1
        self.newest_track = tf
        st = tf.state
        self.last_track = {"theta": st.theta, "beta": st.beta, "rmse_mm": st.rmse_mm,
                           "mae_mm": st.mae_mm, "iterations": st.iterations,
                           "seconds": st.seconds, "reinitialised": st.reinitialised,
                           "reinit_cause": st.reinit_cause, "lost": st.lost,
                           "found_after": st.found_after, "frame_index": tf.index,
                           "number": tf.number, "beta_version": st.beta_version}

    def _on_track_failed(self, message: str) -> None:
        self.panel.set_track_status(f"Tracking stopped: {message.splitlines()[0]}")


def track_text(rates: dict, last: dict | None, worker) -> str:
    """The dock's tracking lines: rates (shown, tracked, dropped per second), the current
    RMSE, and the newest loss of the hand (frame, cause, frames until found again)."""
    lines = [f"Tracking: {rates.get('tracked', 0.0):.1f} frames/s tracked, "
             f"{rates.get('dropped', 0.0):.1f} dropped/s, {rates.get('shown', 0.0):.1f} shown/s"]
    if last is None:
        lines.append("finding the hand...")
        return "\n".join(lines)
    lines[0] += f"; RMSE {last['rmse_mm']:.2f} mm"
    tracker = worker.tracker
    events = list(tracker.events) if tracker is not None else []
    if events:
        ev = events[-1]
        kind = "initialised" if ev["cause"] == "first frame" else "re-initialised"
        head = f"{kind.capitalize()} at frame {ev['frame']} ({ev['cause']})"
        if ev["found_after"] is None:
            lost_for = max(int(last["frame_index"]) - ev["frame"], 0)
            lines.append(f"{head}: hand not found yet ({lost_for} frames)")
        elif ev["found_after"] == 0:
            lines.append(f"{head}: found on that frame")
        else:
            lines.append(f"{head}: found again after {ev['found_after']} frames")
        n_re = sum(1 for e in events if e["cause"] != "first frame")
        if n_re:
            lines.append(f"{n_re} re-initialisation(s) so far")
    return "\n".join(lines)
