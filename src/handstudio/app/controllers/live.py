"""Live sources (engine.data.sources, engine.data.realsense: the synthetic hand, a replayed
recording, a RealSense camera, a Kinect v2) shown as they come, recorded (to the RealSense
SDK's .db3 or a recording folder), captured into subjects, and tracked (engine.fit.tracking
on app.workers.TrackWorker)."""
from __future__ import annotations

import time

import numpy as np
from PySide6 import QtCore, QtWidgets

from handstudio.app import session as sess
from handstudio.app import workers
from handstudio.engine.core.errors import HandStudioError

POLL_MS = 30               # live sources are polled this often (they run at up to ~30 Hz)


REPLAY_FILTER = "Recordings (*.bag *.db3 camera.json);;RealSense recordings (*.bag *.db3)"


def make_source(key: str, path=None, parent=None, serial=None):
    """An engine source for `key`: "synthetic", "realsense" (the camera with `serial`, or
    the first), "replay" of a recording (a folder, a .bag or .db3; asked for when `path`
    is None: a RealSense file or a folder's camera.json) or "kinect2"; None when the file
    dialog was cancelled."""
    options = sess.DEFAULT_DEPTH_OPTIONS
    if key == "kinect2":
        from handstudio.engine.data.sources import Kinect2Source, kinect_available

        missing = kinect_available()
        if missing is not None:
            raise HandStudioError(missing)
        return Kinect2Source(options=options)
    if key == "realsense":
        from handstudio.engine.data.realsense import RealSenseSource, realsense_available

        missing = realsense_available()
        if missing is not None:
            raise HandStudioError(missing)
        return RealSenseSource(serial=serial, options=options)
    if key == "replay":
        from pathlib import Path

        from handstudio.engine.data.recording import open_recording
        from handstudio.engine.data.sources import ReplaySource

        if path is None:
            path, _ = QtWidgets.QFileDialog.getOpenFileName(parent, "Recording to replay", "",
                                                            REPLAY_FILTER)
            if not path:
                return None
        p = Path(path)
        if p.name == "camera.json":
            p = p.parent
        return ReplaySource(open_recording(p), options=options, loop=True)
    if key == "synthetic":
        from handstudio.engine.data.synth import SyntheticLiveSource

        return SyntheticLiveSource(frame_rate=15.0, options=options)
    raise HandStudioError(f"unknown live source {key!r}")


def make_recorder(path, source):
    """A recorder attached to `source`: the RealSense SDK's (engine.data.realsense.
    SDKRecorder) for a .db3 file, else a recording folder (engine.data.sources.Recorder)."""
    from pathlib import Path

    p = Path(path)
    if p.suffix.lower() == ".db3":
        from handstudio.engine.data.realsense import SDKRecorder

        return SDKRecorder(p, source)
    if p.exists() and (not p.is_dir() or any(p.iterdir())):
        raise HandStudioError(f"{p}: exists; record to a new (or empty) folder or a new .db3")
    from handstudio.engine.data.sources import Recorder

    return Recorder(p, source, kind="depth")


class LiveController(QtCore.QObject):
    """The running source (`source`), its newest frame shown every POLL_MS, and the
    tracker (`tracker`, a TrackWorker) while the Live panel's "Track" is on."""

    def __init__(self, state, *, panel, scene, view, dataset, warn, parent=None):
        super().__init__(parent)
        self.state, self.panel, self.scene, self.view = state, panel, scene, view
        self.dataset, self.warn = dataset, warn
        self.parent_widget = parent
        self.source = None
        self.recorder = None
        self.tracker = None
        self.last_frame = None
        self.last_track = None
        self.frames_shown = self.tracked_count = 0
        self.started_time = None
        self._track_busy = False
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
        src, view = self.source, self.view
        if src is None:
            return
        if src.error:
            msg = src.error
            self.stop()
            self.panel.set_status(f"Stopped: {msg}")
            self.warn("Live source stopped", msg)
            return
        fr = src.latest()
        if fr is None or fr is self.last_frame:
            return
        self.last_frame = fr
        self.frames_shown += 1
        self.state.show_frame(fr, live=True)
        view.show_cloud(fr.points, render=False)
        view.show_segments("correspondences", None, None, render=False)
        if self.frames_shown == 1:
            # the source's first frame: look at it from the camera (the view was on the
            # template at the origin; the live cloud, 0.5 m or more away, was out of it)
            self.scene.frame_on_points(points=fr.points)
        if self.tracker is not None and not self._track_busy and len(fr.points) >= 10:
            self._track_busy = True
            self.tracker.request.emit(fr)
        view.render()
        rate = self.frames_shown / max(time.perf_counter() - self.started_time, 1e-6)
        self.panel.set_status(f"{src.name}: {len(fr.points)} points, {rate:.1f} fps shown"
                              + (f", tracked {self.tracked_count}" if self.tracker else ""))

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
        t = workers.TrackWorker(self.state.model, beta)
        t.progress.connect(self._on_tracked)
        t.frame_failed.connect(self._on_track_failed)
        self.tracker, self._track_busy, self.tracked_count = t, False, 0
        workers.start(t, run=False)

    def _stop_tracker(self) -> None:
        if self.tracker is not None:
            workers.stop(self.tracker)
            self.tracker = None
        self._track_busy = False
        self.scene.clear_override("track")                 # the full level again

    def _on_tracked(self, d: dict) -> None:
        self._track_busy = False
        if self.tracker is None:
            return
        self.tracked_count += 1
        self.last_track = d
        self.scene.set_override("track", np.asarray(d["theta"]), np.asarray(d["beta"]))

    def _on_track_failed(self, message: str) -> None:
        self._track_busy = False
        self.panel.set_status(f"Tracking: {message.splitlines()[0]}")
