"""Where a tracked source's work runs and how the tracker takes its frames: a source in a
child process (engine.data.sources.ProcessSource), prepared samples (SequenceSource), the
newest-sample and in-order ways to consume a source, the synthetic hand's periodic motion,
and engine.fit.tracking.LiveTracking's counts. Correctness only, never timing."""
from __future__ import annotations

import threading

import numpy as np
import pytest

from handstudio.engine.core.cancel import CancelToken
from handstudio.engine.data.sources import (ProcessSource, ReplaySource, Sample,
                                            SequenceSource, SourceSpec, build_source)
from handstudio.engine.fit.tracking import LiveTracking, Tracker
from handstudio.engine.formats.recording import open_recording
from handstudio.engine.model.template import load_template
from tests.engine.test_track_sequence import OPTS, make_recording


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    folder = tmp_path_factory.mktemp("src") / "take"
    make_recording(folder, n_frames=10)
    return folder


def _drain(src):
    src.start()
    got = []
    while True:
        s = src.next_sample(timeout=120)
        if s is None:
            break
        got.append(s)
    src.stop()
    return got


def test_a_replay_in_a_child_process_delivers_the_same_frames_in_order(recording):
    sel = [0, 2, 3, 7, 9]
    here = _drain(ReplaySource(recording, options=OPTS, speed=0, indices=sel, queue_size=2))
    there = _drain(ProcessSource(SourceSpec("replay", {"path": str(recording), "speed": 0,
                                                       "indices": sel}),
                                 options=OPTS, queue_size=2, send_depth=True))
    assert [s.index for s in there] == [s.index for s in here] == sel
    for a, b in zip(here, there):
        np.testing.assert_array_equal(a.frame.points, b.frame.points)
        np.testing.assert_array_equal(a.frame.normals, b.frame.normals)
        np.testing.assert_array_equal(a.frame.pixels, b.frame.pixels)
        np.testing.assert_array_equal(a.depth, b.depth)
        assert a.timestamp == b.timestamp and a.frame.source == b.frame.source
    rec = open_recording(recording)
    assert there[0].frame.camera == rec.camera


def test_a_child_that_cannot_open_its_source_says_why(tmp_path):
    src = ProcessSource(SourceSpec("replay", {"path": str(tmp_path / "none.db3")}), options=OPTS,
                        queue_size=1)
    assert _drain(src) == []
    assert src.error is not None and "none.db3" in src.error and "\n" not in src.error
    with pytest.raises(Exception, match="unknown source kind"):
        build_source(SourceSpec("zebra"))


def test_stopping_a_process_source_ends_its_child(recording):
    src = ProcessSource(SourceSpec("replay", {"path": str(recording), "loop": True}),
                        options=OPTS)
    src.start()
    n, s = src.wait_for_sample(0, timeout=120)
    assert s is not None and s.frame is not None
    proc = src._proc
    src.stop()
    assert not src.is_running and src.error is None
    assert proc is not None and not proc.is_alive()


def test_the_newest_sample_is_taken_once_and_skipped_ones_are_counted():
    samples = [Sample(None, None, i / 30.0, index=i) for i in range(5)]
    src = SequenceSource(samples, loop=False, speed=0, queue_size=0)
    src.start()
    src._thread.join(30)
    n, s = src.wait_for_sample(0, timeout=1)
    assert n == 5 and s.index == 4                 # the newest: four were skipped
    n2, s2 = src.wait_for_sample(n, timeout=0.05)
    assert n2 == 5 and s2 is None                  # nothing newer: never the same one again


def test_a_periodic_synthetic_motion_loops_without_a_jump():
    src = build_source(SourceSpec("synthetic", {"frame_rate": 30.0, "key_seconds": 0.2,
                                                "loop_keys": 2}), OPTS)
    assert src.loop_frames == 12
    src._open()
    thetas = []
    for _ in range(src.loop_frames + 1):
        src._grab()
        thetas.append(src.truth()[0])
    np.testing.assert_allclose(thetas[-1], thetas[0], atol=1e-12)   # one period later
    assert not np.allclose(thetas[6], thetas[0])


def test_live_tracking_counts_add_up_and_each_answer_carries_its_own_frame(recording):
    """A source replaying faster than the tracker keeps up: the tracker drops frames; every
    answer holds the frame it tracked (the recording frame named by its index) and its fit."""
    model = load_template()
    rec = open_recording(recording)
    frames = [rec.frame(i, OPTS) for i in range(len(rec))]
    samples = [Sample(None, f, 0.0, index=i) for i, f in enumerate(frames)]
    samples.insert(3, Sample(None, None, 0.0, "no hand"))          # a frame without a hand
    samples = [Sample(None, s.frame, k / 30.0, s.frame_error, s.index)
               for k, s in enumerate(samples)]
    src = SequenceSource(samples, loop=False, speed=4.0)
    answers = []
    tracker = Tracker(model, max_points=200)
    live = LiveTracking(tracker, src, on_result=answers.append)
    src.start()
    th = threading.Thread(target=live.run, kwargs={"cancel": CancelToken()})
    th.start()
    th.join(300)
    tracker.close()
    c = live.counts()
    assert c["tracked"] + c["dropped"] + c["no_hand"] == c["delivered"] == src.frame_count
    assert c["tracked"] == len(answers) >= 1 and live.latest() is answers[-1]
    assert [a.tracked for a in answers] == list(range(1, len(answers) + 1))
    assert all(b.number > a.number for a, b in zip(answers, answers[1:]))
    for a in answers:
        sub = tracker.prepare(frames[a.index])       # the points tracked: that frame's
        np.testing.assert_array_equal(a.frame.points, sub.points)
        assert a.state.index == a.index and len(a.frame.points) == 200


def test_live_tracking_stops_when_cancelled(recording):
    model = load_template()
    rec = open_recording(recording)
    samples = [Sample(None, rec.frame(0, OPTS), i / 30.0) for i in range(3)]
    src = SequenceSource(samples, loop=True, speed=1.0)
    token = CancelToken()
    live = LiveTracking(Tracker(model, max_points=200), src,
                        on_result=lambda tf: token.cancel())
    src.start()
    th = threading.Thread(target=live.run, kwargs={"cancel": token})
    th.start()
    th.join(300)
    src.stop()
    assert not th.is_alive() and live.counts()["tracked"] == 1
    assert live.latest().index == live.latest().number     # no recording index: the number
    assert isinstance(live.latest().frame.points, np.ndarray)


def test_a_looping_source_plays_one_period_live_then_the_same_frames_from_memory():
    from handstudio.engine.data.sources import LoopingSource

    inner = build_source(SourceSpec("synthetic", {"frame_rate": 30.0, "key_seconds": 0.2,
                                                  "loop_keys": 2}), OPTS, queue_size=2)
    src = LoopingSource(inner, period=inner.loop_frames)
    got = []
    src.add_listener(got.append)
    src.start()
    while len(got) < 2 * src.period + 3 and src.is_running:
        src.wait_for_frame(timeout=1.0)
    src.stop()
    assert src.error is None and not inner.is_running and len(src.cache) == src.period == 12
    first, second = got[:12], got[12:24]
    for a, b in zip(first, second):                 # the same frames, one period later
        np.testing.assert_array_equal(a.frame.points, b.frame.points)
        assert b.timestamp == pytest.approx(a.timestamp + 12 / 30.0)
        assert b.frame.timestamp == b.timestamp
    ts = [s.timestamp for s in got]
    assert all(t1 > t0 for t0, t1 in zip(ts, ts[1:]))
    assert all(s.depth is None for s in got[12:])  # (no recorder: no depth kept)
