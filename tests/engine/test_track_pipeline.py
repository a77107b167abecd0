"""The tracker's two-core and early-stopping parts (issue 26): the warm-started step's
convergence test against the step before it (Tracker(tol=None)), SearchAhead (the next
frame's search on a second thread while this frame solves), track_recording with and
without it, and the background refinement in a child process against the same on a thread.
Correctness only: every frame answered, in order, poses within tolerance; nothing here
depends on timing."""
from __future__ import annotations

import numpy as np
import pytest

from handstudio.engine.fit.tracking import SearchAhead, SearchedFrame, Tracker, track_recording
from handstudio.engine.model.kinematics import forward_kinematics
from handstudio.engine.model.template import load_template
from tests.engine.test_track_sequence import OPTS, make_recording

N = 12


@pytest.fixture(scope="module")
def model():
    return load_template()


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    folder = tmp_path_factory.mktemp("pipe") / "take"
    make_recording(folder, n_frames=N, seed=1)
    return folder


@pytest.fixture(scope="module")
def frames(recording):
    from handstudio.engine.formats.recording import open_recording

    rec = open_recording(recording)
    return [rec.frame(i, OPTS) for i in range(N)]


def _joints(model, st):
    return forward_kinematics(model, st.theta, st.beta).joints


def _serial(model, frames, **kw):
    tr = Tracker(model, max_points=300, **kw)
    try:
        return [tr.step(f, index=i) for i, f in enumerate(frames)]
    finally:
        tr.close()


@pytest.fixture(scope="module")
def old_step(model, frames):
    return _serial(model, frames, tol=None)


@pytest.fixture(scope="module")
def new_step(model, frames):
    return _serial(model, frames)


def test_the_convergence_test_keeps_the_old_steps_poses_with_fewer_trials(model, old_step,
                                                                          new_step):
    # planted defects seen failing: TRACK_TOL = 0.95 (the step stops after its first trial:
    # joints 3.5 mm off) and max_rejections not passed on to the LM (no fewer trials)
    assert [s.iterations for s in old_step[1:]] == [6] * (N - 1)    # every trial, as before
    assert sum(s.iterations for s in new_step[1:]) < sum(s.iterations for s in old_step[1:])
    for a, b in zip(old_step[1:], new_step[1:]):
        d = np.linalg.norm(_joints(model, a) - _joints(model, b), axis=1)
        assert d.max() < 3e-3, d.max()            # joints within 3 mm of the old step's
        assert b.mae_mm < a.mae_mm + 0.3
    assert np.median([s.mae_mm for s in new_step[1:]]) <= 1.05 * np.median(
        [s.mae_mm for s in old_step[1:]]) + 0.05


def test_search_ahead_answers_every_frame_in_order_close_to_the_serial_tracker(
        model, frames, new_step):
    # planted defects seen failing: track() without the last pending frame (one frame
    # lost); submit() searching against the pose of the first frame only (poses drift)
    tr = Tracker(model, max_points=300)
    idx = [10 + 3 * i for i in range(N)]
    try:
        with SearchAhead(tr) as ahead:
            out = list(ahead.track(zip(idx, frames)))
    finally:
        tr.close()
    assert [i for i, _ in out] == idx and [s.index for _, s in out] == idx
    assert tr.frame_count == N
    for (_, s), ref in zip(out[1:], new_step[1:]):
        assert not s.reinitialised
        d = np.linalg.norm(_joints(model, s) - _joints(model, ref), axis=1)
        assert d.max() < 5e-3, d.max()
        assert s.mae_mm < ref.mae_mm + 0.5


def test_searched_frames_found_with_an_older_beta_are_searched_again(model, frames):
    # planted defect seen failing: step() using a SearchedFrame's correspondences whatever
    # its beta_version (the assertion on the faces below)
    tr = Tracker(model, max_points=300)
    try:
        tr.step(frames[0])
        sf = tr.search(frames[1], tr.theta)
        assert isinstance(sf, SearchedFrame) and sf.faces is not None
        assert len(sf.faces) == len(sf.data.points[0]) == 300
        stale = SearchedFrame(sf.frame, sf.data, np.zeros_like(sf.faces),
                              np.full_like(sf.barys, 1 / 3), sf.beta_version - 1)
        a = tr.step(stale)
        tr2 = Tracker(model, max_points=300)
        tr2.step(frames[0])
        b = tr2.step(frames[1])
        tr2.close()
        assert np.allclose(a.theta, b.theta, atol=1e-9)     # searched afresh, as serially
        # no pose to search against: no correspondences, the step searches itself
        assert tr.search(frames[2]).faces is None
    finally:
        tr.close()


def test_track_recording_pipelined_tracks_the_same_frames_as_serially(model, recording):
    # planted defect seen failing: the last searched frame not tracked after the loop
    a = track_recording(model, recording, options=OPTS, max_points=300, prefetch="none",
                        pipeline=True)
    b = track_recording(model, recording, options=OPTS, max_points=300, prefetch="none",
                        pipeline=False)
    assert a.report["pipeline"] is True and b.report["pipeline"] is False
    assert list(a.indices) == list(b.indices) == list(range(N)) and a.complete
    assert a.report["frames_tracked"] + a.report["frames_without_hand"] == N
    ja = [forward_kinematics(model, t, a.beta).joints for t in a.thetas]
    jb = [forward_kinematics(model, t, b.beta).joints for t in b.thetas]
    assert max(np.linalg.norm(x - y, axis=1).max() for x, y in zip(ja, jb)) < 5e-3
    # at the recording's timestamps there is no pipeline (frames may be dropped)
    c = track_recording(model, recording, options=OPTS, max_points=300, prefetch="none",
                        realtime=True, indices=[0, 1, 2])
    assert c.report["pipeline"] is False


def _keyframe_run(model, frames, refine_in):
    tr = Tracker(model, max_points=300, refine_beta=True, keyframe_every=2, max_keyframes=3,
                 refine_in=refine_in)
    try:
        assert tr.refine_in == refine_in and tr.refinement_ready()
        for f in frames[:6]:
            tr.step(f)
            if tr._worker is not None:
                tr._worker.join()          # each refinement awaited: the same run everywhere
        return tr.finish_refinement(), tr.beta_version, tr.refine_error
    finally:
        tr.close()


def test_refinement_in_a_process_gives_the_thread_s_beta(model, frames):
    # planted defect seen failing: the child answering with the beta it was sent
    bp, vp, ep = _keyframe_run(model, frames, "process")
    bt, vt, et = _keyframe_run(model, frames, "thread")
    assert ep is None and et is None
    assert vp == vt >= 2
    assert np.allclose(bp, bt, atol=1e-9) and not np.allclose(bp, model.default_beta())


def test_refine_in_is_checked(model):
    from handstudio.engine.core.errors import HandStudioError

    with pytest.raises(HandStudioError, match="refine_in"):
        Tracker(model, refine_in="gpu")
    assert Tracker(model).refinement_ready()            # nothing to wait for
