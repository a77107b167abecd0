"""Tracking in the window (app.controllers.live, app.workers.TrackWorker): a replayed
recording in a child process, the tracker beside it, the view drawing each tracked answer's
points with its own fit, and the dock's counts, rates and re-initialisations. Correctness
only (benchmarks.live_tracking measures the rates)."""
from __future__ import annotations

import numpy as np
import pytest

from handstudio.app.controllers.live import track_text
from handstudio.engine.data.sources import ProcessSource
from tests.engine.test_track_sequence import make_recording


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    folder = tmp_path_factory.mktemp("live") / "take"
    make_recording(folder, n_frames=30, seed=5)
    return folder


def _track(window, qtbot, recording, n: int = 3):
    window.live_panel.track_check.setChecked(True)
    assert window.live.start("replay", path=recording)
    assert isinstance(window.live.source, ProcessSource)        # the source's own process
    qtbot.waitUntil(lambda: window.live.shown_track is not None
                    and window.live.shown_track.tracked >= n, timeout=180000)


def test_the_drawn_hand_is_the_fit_of_the_points_drawn_beside_it(window, qtbot, recording,
                                                                  warnings):
    from handstudio.engine.model.kinematics import pose_vertices

    _track(window, qtbot, recording)
    for _ in range(2):                      # two different answers, each drawn whole
        tf = window.live.shown_track
        np.testing.assert_array_equal(window.view.layer_points("cloud"), tf.frame.points)
        assert window.frame is tf.frame and len(tf.frame.points) == 500
        np.testing.assert_array_equal(window.scene.shown_theta, tf.state.theta)
        np.testing.assert_array_equal(window.scene.shown_beta, tf.state.beta)
        A = window.scene._draw_surface(None)[0]
        expect = A @ pose_vertices(window.model, tf.state.theta, tf.state.beta)
        np.testing.assert_allclose(window.view.layer_points("hand"), expect, atol=1e-9)
        qtbot.waitUntil(lambda: window.live.shown_track is not tf, timeout=120000)
    window.live.stop()
    assert window.live.tracker is None and window.scene.override is None
    assert not warnings


def test_tracked_dropped_and_without_hand_add_up_and_the_dock_says_so(window, qtbot,
                                                                      recording, warnings):
    _track(window, qtbot, recording, n=4)
    worker = window.live.tracker
    qtbot.waitUntil(lambda: "frames/s tracked" in window.live_panel.track_status.text()
                    and "RMSE" in window.live_panel.track_status.text(), timeout=60000)
    text = window.live_panel.track_status.text()
    assert "Initialised at frame" in text and "(first frame)" in text
    counts = window.live.counts()
    assert counts["shown"] >= 1 and counts["tracked"] >= 4
    window.live.stop()
    c = worker.live.counts()
    assert c["tracked"] + c["dropped"] + c["no_hand"] == c["delivered"]
    assert window.live.tracked_count <= c["tracked"]              # (answers still in flight)
    assert c["delivered"] <= worker.source.frame_count
    assert not window.live_panel.track_status.isVisible()
    assert not warnings


class _Worker:
    def __init__(self, events):
        self.tracker = type("T", (), {"events": events})()


def test_the_dock_tells_when_and_why_the_hand_was_lost_and_when_it_was_found():
    rates = {"tracked": 27.04, "dropped": 2.96, "shown": 25.0}
    last = {"rmse_mm": 1.234, "frame_index": 45}
    first = {"frame": 0, "cause": "first frame", "found_after": 0}
    lost = {"frame": 40, "cause": "lost: MAE 15.2 mm > 12 mm", "found_after": None}
    text = track_text(rates, last, _Worker([first, lost]))
    assert text.splitlines()[0] == ("Tracking: 27.0 frames/s tracked, 3.0 dropped/s, "
                                    "25.0 shown/s; RMSE 1.23 mm")
    assert ("Re-initialised at frame 40 (lost: MAE 15.2 mm > 12 mm): hand not found yet "
            "(5 frames)") in text
    lost["found_after"] = 2
    text = track_text(rates, last, _Worker([first, lost]))
    assert "found again after 2 frames" in text and "1 re-initialisation(s) so far" in text
    text = track_text(rates, last, _Worker([first]))
    assert "Initialised at frame 0 (first frame): found on that frame" in text
    assert "finding the hand" in track_text(rates, None, _Worker([]))
